"""Coverage trials: does the 2-sigma interval of every estimate hold the truth?

One *trial* runs the whole detection-only method on scans with one seed of sensor
and range noise -- light position from three cylinders, L(r) from white plates,
Rd, Rs, n of a target -- and returns, per parameter, the standardised errors
z = (estimate - truth) / (combined 1-sigma) and the 1-sigma values.  Two labs:

* :func:`analytic_trial`: the independent generator ``tests/analytic_lab.py``
  (closed-form scans, direct light only);
* :func:`virtual_trial`: the virtual lab's shipped scenes (``core/lab/synth.py``,
  interreflection included), rendered once and digitized with each seed.

Used by ``benchmarks/bench_coverage.py`` (20+ seeds, full size) and
``tests/test_coverage.py`` (a few seeds, small scans).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import zlib

import numpy as np
from scipy import ndimage

from analytic_lab import Cyl, Lab, Plane, render

from reflectlab.core.method.light_budget import L_relative_sigma, attenuation_budget, attenuation_document
from reflectlab.core.method.light_color import fit_attenuation
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.method.light_position import estimate_light_position
from reflectlab.core.method.reflectance import fit_reflectance

PARAMETERS = ("P", "L", "Rd", "Rs", "n")


@dataclass
class Trial:
    """z and sigma per parameter (lists of cases: 3 axes of P, 3 channels of L, Rd, Rs; 1 for n)."""

    z: dict = field(default_factory=lambda: {p: [] for p in PARAMETERS})
    sigma: dict = field(default_factory=lambda: {p: [] for p in PARAMETERS})   # P in mm, others relative
    #: z with the fit's statistical term alone and without the budget's corrections (about the
    #: sigmas the fit stated before the budget existed), for Rd, Rs, n
    z_stat: dict = field(default_factory=lambda: {p: [] for p in ("Rd", "Rs", "n")})


def calibrated_light(cyl_scan, cyl_masks, plate_scans, names=None):
    """Light position and attenuation with their budgets, as ``reflectlab light-position`` /
    ``light-color`` write them (the attenuation document with covariances and the P Jacobian)."""
    res = estimate_light_position(cyl_scan, cyl_masks, method="streak", names=names)
    fit = fit_attenuation(plate_scans, res.position_mm)
    budget, total, jac = attenuation_budget(fit, plate_scans, res.position_mm, res.covariance_mm2)
    doc = attenuation_document(fit, budget, total, jac)
    light = Light(res.position_mm, res.covariance_mm2, fit.attenuation, {"attenuation": doc})
    return light, total


def add_light(trial: Trial, light: Light, total_cov, P_true, att_true: Attenuation, r_mm: float) -> None:
    """z of P (per axis) and of L at the target's distance ``r_mm`` (per channel)."""
    sig_p = np.sqrt(np.diag(light.position_covariance_mm2))
    trial.z["P"] += list((light.position_mm - P_true) / sig_p)
    trial.sigma["P"] += list(sig_p)
    L_fit = light.attenuation.L(r_mm)
    rel = L_relative_sigma(light.attenuation, total_cov, [r_mm])[0]
    trial.z["L"] += list((L_fit / att_true.L(r_mm) - 1) / rel)
    trial.sigma["L"] += list(rel)


def add_fit(trial: Trial, fit, Rd, Rs, n) -> None:
    """z of Rd, Rs (per channel) and n; sigmas relative to the truth."""
    Rd, Rs = np.asarray(Rd, float), np.asarray(Rs, float)
    trial.z["Rd"] += list((fit.Rd - Rd) / fit.Rd_sigma)
    trial.sigma["Rd"] += list(fit.Rd_sigma / Rd)
    trial.z["Rs"] += list((fit.Rs - Rs) / fit.Rs_sigma)
    trial.sigma["Rs"] += list(fit.Rs_sigma / Rs)
    trial.z["n"].append((fit.n - n) / fit.n_sigma)
    trial.sigma["n"].append(fit.n_sigma / n)
    b = fit.budget
    if b is not None:
        for name, truth in (("Rd", Rd), ("Rs", Rs), ("n", n)):
            value = np.asarray(getattr(fit, name), float) - sum(b.corrections.get(name, {}).values(), 0.0)
            stat = b.sources(name)["statistical"].sigma
            trial.z_stat[name] += list(np.atleast_1d((value - truth) / stat))


def summary(trials, statistical_only: bool = False) -> dict:
    """Per parameter: cases, coverage at 2 sigma, median |z|, median sigma (``statistical_only``:
    coverage and |z| with the fit's statistical term alone, for Rd, Rs, n)."""
    out = {}
    for p in (("Rd", "Rs", "n") if statistical_only else PARAMETERS):
        zs = [t.z_stat[p] if statistical_only else t.z[p] for t in trials]
        z = np.concatenate([np.asarray(x, float) for x in zs]) if trials else np.zeros(0)
        s = np.concatenate([np.asarray(t.sigma[p], float) for t in trials]) if trials else np.zeros(0)
        if z.size == 0:
            continue
        out[p] = {"cases": int(z.size), "coverage_2sigma": float(np.mean(np.abs(z) <= 2.0)),
                  "median_abs_z": float(np.median(np.abs(z))), "median_sigma": float(np.median(s)),
                  "max_abs_z": float(np.max(np.abs(z)))}
    return out


# ----------------------------------------------------------------------------- analytic lab
P_ANALYTIC = (-131.8, -41.4, -112.8)
EYE = np.array([0.0, 0.0, 20.0])
TARGET = dict(Rd=(0.81, 0.84, 0.88), Rs=(0.084, 0.192, 0.112), n=103.0)


def _unit(v):
    v = np.asarray(v, float)
    return tuple(v / np.linalg.norm(v))


def analytic_cylinders(seed, size=(320, 240)):
    axes = [(0, 1, 0), (0.501255, 0.852133, 0.150376), (-0.501255, 0.852133, -0.150376)]
    bases = [(-100, -50, -600), (-45.06, -42.61, -647.52), (100.06, -42.61, -562.48)]
    cyls = [Cyl(b, _unit(a), 15.0, 100.0, (0.35, 0.35, 0.38), (0.8, 0.8, 0.8), 120) for b, a in zip(bases, axes)]
    lab = Lab(objects=cyls, width=size[0], height=size[1], range_noise_mm=0.05, intensity_noise=0.003,
              exposure=3.0, light=P_ANALYTIC, seed=seed)
    scan, labels, _, _ = render(lab)
    return scan, [ndimage.binary_erosion(labels == i + 1) for i in range(3)]


def analytic_plates(seed, size=(160, 120), distances=(250, 400, 550, 700, 900)):
    P = np.asarray(P_ANALYTIC)
    truth = Lab()
    scans = []
    for i, d in enumerate(distances):
        ctr = np.array([-40.0, 0.0, P[2] - 0.95 * d])
        nrm = EYE - ctr
        nrm = nrm / np.linalg.norm(nrm) + np.array([0.7, 0.0, 0.0])
        nrm /= np.linalg.norm(nrm)
        lab = Lab(width=size[0], height=size[1], fov_y_deg=30, look_at=tuple(ctr),
                  objects=[Plane(tuple(ctr), tuple(nrm), 100.0, Rd=(1, 1, 1), Rs=(0.05,) * 3, n=30)],
                  exposure=0.7 / float(truth.L(d).max()), range_noise_mm=0.1, intensity_noise=0.003,
                  seed=1000 * seed + i)
        scans.append(render(lab)[0])
    return scans


def analytic_target(seed, size=(240, 180)):
    lab = Lab(width=size[0], height=size[1], fov_y_deg=20.0,
              objects=[Cyl((0, -100, -600), (0, 1, 0), 60, 200, **TARGET)],
              exposure=2.5, range_noise_mm=0.05, intensity_noise=0.002, seed=seed)
    scan, labels, _, _ = render(lab)
    return scan, labels == 1


def analytic_trial(seed: int, cyl_size=(320, 240), plate_size=(160, 120), target_size=(240, 180)) -> Trial:
    """One trial on the independent generator (module docstring)."""
    t = Trial()
    cyl_scan, masks = analytic_cylinders(seed, cyl_size)
    light, total = calibrated_light(cyl_scan, masks, analytic_plates(seed, plate_size))
    scan, region = analytic_target(seed, target_size)
    fit = fit_reflectance(scan, region, light)
    truth = Lab()
    r_mid = float(np.median(np.linalg.norm(scan.points_mm[region] - np.asarray(P_ANALYTIC), axis=1)))
    add_light(t, light, total, np.asarray(P_ANALYTIC), Attenuation(truth.kq, truth.kl, truth.kc), r_mid)
    add_fit(t, fit, **TARGET)
    return t


# ----------------------------------------------------------------------------- virtual lab
def scan_seed(name: str, seed: int) -> int:
    """The digitizer's seed for scene ``name`` in trial ``seed``: each scene its own noise.

    ``digitize`` draws its noise from the seed alone, so with one seed for every scene of a
    trial the cylinders', the five plates' and the target's scans (all of one size) carried the
    *same* range and sensor noise fields: the light position's error, the attenuation's and the
    target's were correlated, which a lab's separate scans are not, and which the budget (whose
    sources are independent) cannot hold.  On the white cylinder of ``paper_pair_alone`` the
    spread of n over 40 calibrations was 0.063 with the shared fields and 0.054 with separate
    ones (docs/uncertainty.md).  Distinct for seeds below 2^20.
    """
    return ((zlib.crc32(name.encode()) & 0x7FF) << 20) + int(seed)


class VirtualLab:
    """The shipped scenes rendered once (``overrides`` e.g. a smaller digitizer), digitized per seed."""

    CALIB = "calib_cylinders"
    PLATES = ("plate_1", "plate_2", "plate_3", "plate_4", "plate_5")

    def __init__(self, targets=("paper_pair",), overrides=None, bounces=None):
        from reflectlab.core.lab.resources import scene_path
        from reflectlab.core.lab.scene import load_scene
        from reflectlab.core.lab.synth import synthesize

        self.renders = {}
        for name in (self.CALIB, *self.PLATES, *targets):
            scene = load_scene(scene_path(name), overrides)
            res = synthesize(scene, bounces=bounces)
            self.renders[name] = (scene, res)
        self.targets = targets

    def scan(self, name, seed):
        """The render of scene ``name`` digitized with the noise of ``seed`` (:func:`scan_seed`)."""
        from reflectlab.core.lab.synth import digitize

        scene, res = self.renders[name]
        pts, codes = digitize(res.view, scene.digitizer, scan_seed(name, seed))
        return replace(res.scan, points_mm=pts, image=codes)

    def masks(self, name, erode_px):
        scene, res = self.renders[name]
        out = {}
        for i, obj_name in enumerate(res.object_names):
            m = res.labels == i + 1
            out[obj_name] = ndimage.binary_erosion(m, iterations=erode_px) if erode_px else m
        return out

    def truth(self, name):
        return self.renders[name][1].truth

    def calibrate(self, seed: int):
        """(light, total attenuation covariance) from the calibration scenes digitized with ``seed``."""
        cm = self.masks(self.CALIB, 1)
        names = list(cm)
        return calibrated_light(self.scan(self.CALIB, seed), [cm[n] for n in names],
                                [self.scan(p, seed) for p in self.PLATES], names=names)

    def trial(self, seed: int, target: str, calibration=None,
              objects=("white_cylinder", "red_cylinder")) -> Trial:
        """One trial on ``target`` (P and L at its first object's distance, then each object's fit)."""
        t = Trial()
        light, total = calibration if calibration is not None else self.calibrate(seed)
        lt = self.truth(self.CALIB)["light"]
        att_true = Attenuation(*(lt["attenuation"][k] for k in ("kq", "kl", "kc")))
        scan = self.scan(target, seed)
        masks = self.masks(target, 3)
        first = True
        for obj in self.truth(target)["objects"]:
            if obj["name"] not in objects or obj["name"] not in masks:
                continue
            region = masks[obj["name"]]
            if first:
                r_mid = float(np.median(np.linalg.norm(scan.points_mm[region] - light.position_mm, axis=1)))
                add_light(t, light, total, np.asarray(lt["position_mm"], float), att_true, r_mid)
                first = False
            fit = fit_reflectance(scan, region, light)
            m = obj["material"]
            add_fit(t, fit, m["Rd"], m["Rs"], m["n"])
        return t


def normals_spread(lab: VirtualLab, target: str, seed: int, seeds, replicates: int = 200,
                   obj: str = "white_cylinder") -> dict:
    """The normals' bootstrap against the spread the real range noise gives (issue 12).

    With the true light (no light terms) and the intensities of ``seed`` kept, the target's
    points are digitized again with each of ``seeds`` and the whole fit (normals, classes,
    detection, the budget's corrections) redone: the standard deviation of Rs and n over
    those fits is what the normals' noise does to the estimate.  Against it, the budget's
    normals term on the scan of ``seed`` with ``replicates`` replicates (its own sampling
    error about 1/sqrt(2 replicates)).

    Returns
    -------
    dict: ``Rs_real``, ``Rs_bootstrap`` (3 channels, relative to the truth), ``n_real``,
    ``n_bootstrap``, ``fits`` (the number of real fits).
    """
    from reflectlab.core.method.fit_budget import reflectance_budget
    from reflectlab.core.method.reflectance import FitSettings, fit_prepared
    from reflectlab.core.method.separation import prepare_region

    lt = lab.truth(lab.CALIB)["light"]
    att = Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc")))
    light = Light(np.asarray(lt["position_mm"], float), None, att, {})
    m = next(o for o in lab.truth(target)["objects"] if o["name"] == obj)["material"]
    Rs_true = np.asarray(m["Rs"], float)
    region = lab.masks(target, 3)[obj]
    scan = lab.scan(target, seed)
    st = FitSettings()
    prep = prepare_region(scan, region, light.position_mm, att)
    fit = fit_prepared(prep, st)
    bud = reflectance_budget(fit, scan, region, prep, light, st, fit_prepared, replicates=replicates)
    # the term holds the bias correction's own noise (1 + 1/B); the spread of one estimate is without it
    k = np.sqrt(1.0 + 1.0 / replicates)
    rs_b = np.asarray(bud.sources("Rs")["normals"].sigma, float) / k / Rs_true
    n_b = float(bud.sources("n")["normals"].sigma) / k
    rs, n = [], []
    for s in seeds:
        f = fit_reflectance(replace(scan, points_mm=lab.scan(target, s).points_mm), region, light)
        rs.append(np.asarray(f.Rs, float) / Rs_true)
        n.append(float(f.n))
    return {"Rs_real": np.std(rs, axis=0, ddof=1), "Rs_bootstrap": rs_b, "n_real": float(np.std(n, ddof=1)),
            "n_bootstrap": n_b, "fits": len(rs)}


#: The budget's terms that each re-drawn source of :func:`source_spread` corresponds to.
SOURCE_TERMS = {"intensities": ("statistical", "diffuse_baseline"), "light": ("light_position", "attenuation")}


def source_spread(lab: VirtualLab, target: str, seed: int, source: str, draws, obj: str = "white_cylinder") -> dict:
    """One source of the budget against the spread of refits with that source drawn again (issue 12).

    The target's scan of ``seed`` is kept and one source drawn again per refit (plain fits, the
    budget off):

    * ``"intensities"``: the sensor's codes of each seed of ``draws`` with the points of ``seed``,
      the true light; against the budget's ``statistical`` and ``diffuse_baseline`` terms;
    * ``"light"``: the light calibrated from the scans of each seed of ``draws``; against the
      ``light_position`` and ``attenuation`` terms (of the light calibrated with ``seed``).

    The stated terms are those of one fit with its budget on the kept scan.  The real spread's
    relative sampling error is about 1/sqrt(2 (len(draws) - 1)).

    Returns
    -------
    dict: ``real`` and ``stated`` (7,): 1-sigma of Rd (3), Rs (3) relative to the truth and n
    absolute; ``fits`` (the number of refits).  For ``"light"`` also ``stated_rms`` (7,), the
    root-mean-square of the terms each drawn calibration states on the kept scan (one
    calibration's term is one sample of it), ``lobe_calibrations`` (how many of the drawn
    calibrations detected a lobe on a plate: the calibration's own pixel selection, which
    follows P), ``frozen`` (7,), the spread of the budget's kind of refit under the same drawn
    lights (the kept fit's interreflection flags frozen, detection off; the classes by beta made
    again), and ``frozen_minus_real`` (7,), the spread of its paired difference from the real refit.
    """
    lt = lab.truth(lab.CALIB)["light"]
    m = next(o for o in lab.truth(target)["objects"] if o["name"] == obj)["material"]
    truth = np.concatenate([np.asarray(m["Rd"], float), np.asarray(m["Rs"], float), [1.0]])
    region = lab.masks(target, 3)[obj]
    scan = lab.scan(target, seed)
    if source == "intensities":
        att = Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc")))
        light = Light(np.asarray(lt["position_mm"], float), None, att, {})
        variants = ((replace(scan, image=lab.scan(target, s).image), light) for s in draws)
    elif source == "light":
        light = lab.calibrate(seed)[0]
        variants = ((scan, lab.calibrate(s)[0]) for s in draws)
    else:
        raise ValueError(f"source must be one of {sorted(SOURCE_TERMS)}, not {source!r}")
    def stated_of(b):
        var = np.zeros(7)
        for term in SOURCE_TERMS[source]:
            for sl, p in ((slice(0, 3), "Rd"), (slice(3, 6), "Rs"), (slice(6, 7), "n")):
                src = b.sources(p).get(term)
                if src is not None:
                    var[sl] += np.atleast_1d(np.asarray(src.sigma, float)) ** 2
        return var

    kept = fit_reflectance(scan, region, light)
    stated = stated_of(kept.budget)
    vals, each, frozen_vals = [], [], []
    lobes = 0
    if source == "light":
        # the budget's kind of refit under the same drawn lights: the kept fit's interreflection flags
        # frozen, detection off, the normals and the points kept (fit_budget.frozen_region); the
        # highlight/diffuse split by beta_t is made again in each, as in the budget
        from reflectlab.core.method.fit_budget import frozen_region, with_geometry
        from reflectlab.core.method.reflectance import FitSettings, fit_prepared
        from reflectlab.core.method.separation import prepare_region

        st = FitSettings()
        prep = prepare_region(scan, region, light.position_mm, light.attenuation)
        plain = fit_prepared(prep, st)
        frozen = frozen_region(prep, plain)
        eye = np.asarray(scan.viewpoint_mm, float)
        pts = np.where(prep.measured[:, None], scan.points_mm[prep.v, prep.u].astype(np.float64), 0.0)
        fixed = replace(st, interreflection_detection=False)
    for sc, li in variants:
        f = fit_reflectance(sc, region, li, budget=False)
        vals.append(np.concatenate([np.asarray(f.Rd, float), np.asarray(f.Rs, float), [float(f.n)]]))
        if source == "light":
            g = fit_prepared(with_geometry(frozen, pts, prep.normals, li.position_mm, li.attenuation, eye), fixed)
            frozen_vals.append(np.concatenate([np.asarray(g.Rd, float), np.asarray(g.Rs, float), [float(g.n)]]))
            # the term as each drawn calibration states it (on the same scan): it depends on where
            # that calibration's P lies, so one calibration's term is a sample of it
            each.append(stated_of(fit_reflectance(sc, region, li).budget))
            per_scan = (((li.document or {}).get("attenuation") or {}).get("counts") or {}).get("per_scan") or []
            lobes += any(bool((c.get("lobe") or {}).get("detected")) for c in per_scan)
    out = {"real": np.std(vals, axis=0, ddof=1) / truth, "stated": np.sqrt(stated) / truth, "fits": len(vals)}
    if each:
        out["stated_rms"] = np.sqrt(np.mean(each, axis=0)) / truth
        out["lobe_calibrations"] = lobes
        out["frozen"] = np.std(frozen_vals, axis=0, ddof=1) / truth
        out["frozen_minus_real"] = np.std(np.subtract(frozen_vals, vals), axis=0, ddof=1) / truth
    return out
