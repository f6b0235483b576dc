"""Radiometric calibration of the digitizer's colour camera from a colour chart (``camera.json``).

Every reflectance ReflectLab reports assumes an image linear in radiance per
channel.  A camera gives ``code = f(dark + K x)``: a tone curve ``f`` shared by
the channels, a dark level and a 3x3 mixing ``K`` (its white balance and colour
crosstalk); see :mod:`reflectlab.core.lab.camera_model`.  This module measures the
inverse, ``x = C (f^-1(code) - dark)``, from scans of a chart of known linear
reflectance (:mod:`reflectlab.core.method.color_chart`), and applies it.

The fit
-------
The chart is lit by the lab's point light, so by eq. (1) a matte patch pixel's
radiance is ``rho_patch * L(r) * cos(alpha)`` (the diffuse term; the patches are
matte).  ``alpha`` and ``r`` come from the scan's geometry: the board's fitted
plane (its normal, not the noisy per-pixel points) and the light position P of
the light file; ``L(r)`` from its attenuation (a light file without one: ``L``
taken constant over the board, and the result says so).  Each channel's
irradiance shape ``g_c = L_c(r) cos(alpha)`` is normalised to mean 1 over the
chart, so the lamp's colour and overall level go into ``C`` (the white-plate
calibration of L(r) that follows absorbs what is left per channel).  Unknowns:
``f^-1(v) = t(v)^2.2`` with ``t`` a monotone cubic through 16 knots over the
codes (exact for a 2.2 power law, an S curve to 0.3 %), the dark level
(3) and ``C`` (9), fitted together by least squares over the patch pixels
(relative residuals, saturated pixels left out), with a small curvature penalty
on ``f^-1`` so that knots between the patches' codes stay smooth.  Several chart
scans (other exposures) add their pixels with their exposure as a known factor.

Reported: the mean and largest CIEDE2000 difference between the fitted and the
reference patch colours, the RMS of the fitted patch reflectances relative to the
reference and of the code residuals, and 1-sigma uncertainties
from a bootstrap over each patch's pixels (the matrix, the white balance, the
linearised value of every patch).  ``K = C^-1`` is also reported as the camera's
white balance under this lamp (row sums relative to green; the lamp's colour and
the camera's gains cannot be told apart with one lamp) and its crosstalk (rows
scaled to sum to 1).

The document (format ``"reflectlab.camera"``, version 1), see ``docs/formats.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..errors import CalibrationError
from ..io.jsonio import to_jsonable
from ..model.camera import CameraCalibration, code_bits
from ..progress import CancelToken, ProgressFn, check, report

#: Knots of the inverse response.
RESPONSE_KNOTS = 16
#: Bins of irradiance per patch and scan in which pixels are averaged for the fit.
BINS_PER_PATCH = 6



# -- the fit ------------------------------------------------------------------------------------------
@dataclass
class _ChartPixels:
    codes: np.ndarray      # (N, 3) float codes
    target: np.ndarray     # (N, 3) rho * g * exposure
    irradiance: np.ndarray  # (N, 3) g * exposure
    patch: np.ndarray      # (N,) patch index
    scan: np.ndarray       # (N,) scan index


def _irradiance_shape(points_mm, normal, point_mm, light) -> np.ndarray:
    """g_c = cos(alpha) L_c(r) at the pixels' points projected onto the board's plane (un-normalised)."""
    P = np.asarray(light.position_mm, float)
    X = points_mm - ((points_mm - point_mm) @ normal)[:, None] * normal
    d = P - X
    r = np.linalg.norm(d, axis=1)
    cos_a = (d @ normal) / r
    if light.attenuation is not None:
        return cos_a[:, None] * light.attenuation.L(r)
    return np.repeat(cos_a[:, None], 3, axis=1)


class _Model:
    """The camera's forward model, fitted to the codes (see the module docstring).

    ``code / max_code = F(u)``, ``u = s ** (1 / 2.2)``, ``s = dark + K @ target``: ``F`` a
    monotone cubic (PCHIP) through knots at ``u_k = k / (K - 1)`` with ``F(0) = 0`` and
    ``F(1) = 1``.  The fixed exponent makes a typical camera curve nearly straight in ``u``
    (a pure 2.2 gamma exactly), the cubic takes the rest.  The residuals are in codes, where
    the sensor's noise is nearly zero-mean (an inverse curve applied to noisy codes is
    biased at the dark end).
    """

    GAMMA = 2.2

    def __init__(self, knots: int = RESPONSE_KNOTS) -> None:
        self.ku = np.linspace(0.0, 1.0, knots)
        self.h = np.diff(self.ku)
        self.n_theta = knots - 2  # increments of F, the last one fixed (the scale is F(1) = 1)

    def knots_F(self, theta):
        inc = np.exp(np.concatenate([theta, [0.0]]))
        F = np.concatenate([[0.0], np.cumsum(inc)])
        return F / F[-1]

    def F(self, theta, u):
        from scipy.interpolate import PchipInterpolator

        return PchipInterpolator(self.ku, self.knots_F(theta), extrapolate=True)(np.clip(u, 0.0, 1.0))

    def slopes(self, theta):
        return np.diff(self.knots_F(theta)) / self.h

    def unpack(self, p):
        k = self.n_theta
        return p[:k], p[k:k + 9].reshape(3, 3), p[k + 9:k + 12]

    def predict_v(self, p, target):
        theta, K, dark = self.unpack(p)
        s = np.clip(dark + target @ K.T, 0.0, None)
        return self.F(theta, s ** (1.0 / self.GAMMA))

    def inverse_signal(self, theta, v):
        """Raw signal s with F(s^(1/2.2)) = v (F inverted on a dense grid; flat stretches map to their start)."""
        u = np.linspace(0.0, 1.0, 8193)
        Fu = np.maximum.accumulate(self.F(theta, u))
        Fv, first = np.unique(Fu, return_index=True)
        return np.interp(np.clip(v, 0.0, 1.0), Fv, u[first]) ** self.GAMMA


def _bins(codes, irr, patch, scan, idx, per_patch: int = BINS_PER_PATCH):
    """Pixels ``idx`` averaged in ``per_patch`` bins of irradiance per (scan, patch): codes, irr, patch, scan, count."""
    key = scan[idx] * 100000 + patch[idx]
    order = np.lexsort((irr[idx, 1], key))
    idx = idx[order]
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], key.size]
    out = []
    for a, b in zip(starts, ends):
        for part in np.array_split(np.arange(a, b), min(per_patch, b - a)):
            j = idx[part]
            out.append((codes[j].mean(axis=0), irr[j].mean(axis=0), patch[j[0]], scan[j[0]], j.size))
    c, i, p, s, n = zip(*out)
    return np.array(c), np.array(i), np.array(p), np.array(s), np.array(n, float)


def _fit(model: _Model, v, target, p0, reg: float, max_nfev: int, weight=None):
    from scipy.optimize import least_squares

    k = model.n_theta
    w = np.ones((len(v), 1)) if weight is None else np.sqrt(np.asarray(weight, float) / np.mean(weight))[:, None]

    def resid(p):
        pred = model.predict_v(p, target)
        curv = reg * np.diff(model.slopes(p[:k]))
        return np.concatenate([((pred - v) * w).ravel(), curv])

    # MINPACK (QR) rather than trf: its SVD took over a second per step on this loaded 2-core machine
    sol = least_squares(resid, p0, method="lm", x_scale="jac", max_nfev=max_nfev)
    return sol.x, sol


def _affine_start(s_obs, target):
    """K and dark with ``s_obs = dark + K @ target`` by linear least squares."""
    A = np.concatenate([target, np.ones((len(target), 1))], axis=1)
    X, *_ = np.linalg.lstsq(A, s_obs, rcond=None)
    return X[:3].T, X[3]


def fit_camera_calibration(scans: Sequence, light, chart=None, *, locate: str = "auto", bootstrap: int = 20,
                           max_pixels_per_patch: int = 150, seed: int = 0, now=None, locations=None,
                           progress: Optional[ProgressFn] = None,
                           cancel: Optional[CancelToken] = None) -> CameraCalibration:
    """Fit the camera's inverse response, dark level and colour matrix from chart scans.

    Parameters
    ----------
    scans : sequence of Scan, the chart scanned (at one or several exposures), raw codes.
    light : Light, the lab's light position P (and attenuation, if calibrated).
    chart : ColorChart, default the classic ColorChecker.
    locate : "auto", "mcc" or "geometry" (:func:`~reflectlab.core.method.color_chart.locate_patches`).
    bootstrap : int, refits for the uncertainties (0: none).
    max_pixels_per_patch : int, pixels per patch and scan the fit uses (a random subset).
    seed : int, for the subsets and the bootstrap.
    locations : list of PatchLocation, optional, one per scan (found before: skips the search).

    The result's attribute ``locations`` holds the patch locations used (not saved).

    Raises
    ------
    CalibrationError
        Too few usable patches, a scan of another bit depth, a fit that does not converge.
    """
    from ..model.calibration import utc_stamp
    from .color_chart import delta_e00, linear_srgb_to_lab, load_chart, locate_patches

    chart = load_chart() if chart is None else chart
    if not scans:
        raise CalibrationError("no chart scan given: scan the colour chart under the lab's lamp")
    max_code = scans[0].max_code
    rng = np.random.default_rng(seed)
    codes, target, irr, patch_of, scan_of, notes = [], [], [], [], [], []
    locate_notes, used_locations = [], []
    if light.attenuation is None:
        notes.append("the light file has no attenuation: L(r) taken constant over the board; calibrate the light "
                     "(reflectlab calibrate --camera ...) and fit the camera again with it")
    for si, scan in enumerate(scans):
        check(cancel)
        report(progress, 0.3 * si / len(scans), f"locating the patches in chart scan {si + 1}")
        if scan.max_code != max_code:
            raise CalibrationError(f"chart scan {si + 1} is {code_bits(scan.max_code)}-bit, scan 1 is "
                                   f"{code_bits(max_code)}-bit: calibrate one bit depth at a time")
        if scan.meta.camera_calibration is not None:
            raise CalibrationError(f"chart scan {si + 1} ({scan.meta.scan_id}) is already linearised by a camera "
                                   "calibration; give the chart scans as the camera recorded them")
        loc = locations[si] if locations is not None else locate_patches(scan, chart, method=locate)
        used_locations.append(loc)
        locate_notes.append({"scan_id": scan.meta.scan_id, "method": loc.method, "notes": loc.notes})
        sat = scan.saturated()
        for k, mask in enumerate(loc.masks):
            m = mask & ~sat
            vv, uu = np.nonzero(m)
            if vv.size == 0:
                continue
            if vv.size > max_pixels_per_patch:
                pick = rng.choice(vv.size, max_pixels_per_patch, replace=False)
                vv, uu = vv[pick], uu[pick]
            g = _irradiance_shape(scan.points_mm[vv, uu].astype(np.float64), loc.board_normal, loc.board_point_mm,
                                  light)
            keep = g[:, 1] > 0
            codes.append(scan.image[vv, uu][keep].astype(np.float64))
            irr.append(g[keep] * float(scan.meta.exposure))
            patch_of.append(np.full(int(keep.sum()), k))
            scan_of.append(np.full(int(keep.sum()), si))
    if not codes:
        raise CalibrationError("no unsaturated patch pixels in the chart scans: lower the exposure")
    codes = np.concatenate(codes)
    irr = np.concatenate(irr)
    irr /= irr.mean(axis=0)
    patch_of = np.concatenate(patch_of)
    scan_of = np.concatenate(scan_of)
    seen = np.unique(patch_of)
    if seen.size < 12:
        raise CalibrationError(f"only {seen.size} of the {chart.patch_count} patches have unsaturated pixels: "
                               "lower the exposure so that the white patch stays below saturation")
    # pixels averaged in bins of irradiance within each patch and scan (the forward model's residuals are
    # in codes, so a bin's mean code is compared with the mean of its predictions; the bins keep the
    # irradiance's spread across a patch and make the fit cheap)
    pix_codes, pix_irr, pix_patch, pix_scan = codes, irr, patch_of, scan_of
    codes, irr, patch_of, scan_of, weight = _bins(pix_codes, pix_irr, pix_patch, pix_scan, np.arange(len(pix_codes)))
    target = chart.reflectance[patch_of] * irr
    v = codes / max_code
    model = _Model()
    report(progress, 0.35, "fitting the response and the colour matrix")
    # start: a gamma-2.2 curve, dark and K by linear least squares on the signal it implies
    theta0 = np.zeros(model.n_theta)
    K0, d0 = _affine_start(v ** model.GAMMA, target)
    reg = 1e-3 * math.sqrt(len(pix_codes))
    p, sol = _fit(model, v, target, np.concatenate([theta0, K0.ravel(), d0]), reg, 400, weight)
    if not np.all(np.isfinite(p)) or abs(np.linalg.det(model.unpack(p)[1])) < 1e-12:
        raise CalibrationError("the camera fit did not converge: check that the chart is lit by the lamp alone")
    check(cancel)
    inv_code = np.linspace(0.0, float(max_code), max_code + 1 if max_code == 255 else 1025)

    def outputs(params):
        th, K, dk = model.unpack(params)
        C = np.linalg.inv(K)
        kappa = float((C @ np.ones(3))[1])
        rows = K @ np.ones(3)
        sig = model.inverse_signal(th, v)
        est = (sig - dk) @ C.T / irr
        rho_hat = np.array([np.median(est[patch_of == k], axis=0) for k in seen])
        return C / kappa, rows / rows[1], K / rows[:, None], rho_hat, model.inverse_signal(th, inv_code / max_code)

    Cn, wb, xt, rho_seen, inv_sig = outputs(p)
    theta, K, dark = model.unpack(p)
    rho_hat = np.full((chart.patch_count, 3), np.nan)
    rho_hat[seen] = rho_seen
    ok = np.isfinite(rho_hat).all(axis=1)
    de = np.full(chart.patch_count, np.nan)
    de[ok] = delta_e00(linear_srgb_to_lab(np.clip(rho_hat[ok], 0, None)), linear_srgb_to_lab(chart.reflectance[ok]))
    code_rms = float(np.sqrt(np.average((model.predict_v(p, target) - v) ** 2, weights=np.repeat(
        weight[:, None], 3, axis=1))) * max_code)
    rel = rho_seen / chart.reflectance[seen] - 1

    # bootstrap over each patch's pixels
    boots = []
    pixel_groups = [np.flatnonzero(pix_patch == k) for k in seen]
    for b in range(int(bootstrap)):
        check(cancel)
        report(progress, 0.4 + 0.55 * b / max(1, bootstrap), f"bootstrap {b + 1}/{bootstrap}")
        idx = np.concatenate([g[rng.integers(0, g.size, g.size)] for g in pixel_groups])
        bc, bi, bp, _, bw = _bins(pix_codes, pix_irr, pix_patch, pix_scan, idx)
        pb, _ = _fit(model, bc / max_code, chart.reflectance[bp] * bi, p, reg, 60, bw)
        boots.append(pb)
    unc = {"bootstrap": int(bootstrap)}
    if boots:
        outs = [outputs(pb) for pb in boots]
        unc["color_matrix_sigma"] = np.std([o[0] for o in outs], axis=0, ddof=1)
        unc["white_balance_sigma"] = np.std([o[1] for o in outs], axis=0, ddof=1)
        unc["crosstalk_sigma"] = np.std([o[2] for o in outs], axis=0, ddof=1)
        lin_sigma = np.std([o[3] for o in outs], axis=0, ddof=1) / np.maximum(np.abs(rho_seen), 1e-12)
        unc["linear_relative_sigma_per_patch"] = lin_sigma
        unc["linear_relative_sigma_median"] = float(np.median(lin_sigma))
        unc["linear_relative_sigma_max"] = float(np.max(lin_sigma))
        unc["inverse_response_sigma"] = np.std([o[4] for o in outs], axis=0, ddof=1)
    worst = int(np.nanargmax(de))
    residuals = {"delta_e00_mean": float(np.nanmean(de)), "delta_e00_max": float(np.nanmax(de)),
                 "delta_e00_worst_patch": f"{worst + 1} {chart.patch_names[worst]}",
                 "delta_e00_per_patch": de, "rms_relative": float(np.sqrt(np.mean(rel ** 2))),
                 "code_rms": code_rms,
                 "patches_used": int(seen.size), "pixels_used": int(len(v)),
                 "reflectance_fitted": rho_hat, "optimizer": {"nfev": int(sol.nfev), "status": int(sol.status)}}
    dg = scans[0].meta
    report(progress, 1.0, "done")
    result = CameraCalibration(int(max_code), inv_code, inv_sig, dark, Cn, wb, xt,
                             (float(codes.min()), float(codes.max())), to_jsonable(residuals), to_jsonable(unc),
                             chart.name, utc_stamp(now), {"model": dg.device, "serial_number": dg.serial_number},
                             [s.meta.scan_id for s in scans],
                             notes + [f"scan {d['scan_id']}: patches located by {d['method']} ("
                                      + "; ".join(d["notes"]) + ")" for d in locate_notes])
    result.locations = used_locations
    return result


def fit_camera_and_attenuation(chart_scans: Sequence, plate_scans: Sequence, light_position_mm, *, rounds: int = 2,
                               chart=None, locate: str = "auto", bootstrap: int = 20, plate_regions=None, seed: int = 0,
                               progress: Optional[ProgressFn] = None, cancel: Optional[CancelToken] = None):
    """The camera calibration and the light's L(r) together (each needs the other).

    The chart's irradiance shape needs L(r), and L(r) from the white plate needs
    linear images.  Round 1 fits the camera with L constant over the board, linearises the
    plate scans through it and fits L(r); every further round refits the camera with that
    L(r) and L(r) with the new camera.  The coupling is weak (L varies a few per cent over
    the board), so two rounds settle it: the change of the camera's linearised patch values
    from round to round is recorded in the result's notes.

    Parameters
    ----------
    chart_scans, plate_scans : sequences of Scan (raw codes; the plate scans are not changed).
    light_position_mm : (3,) P (from the cylinders: a geometric estimate, unaffected by the tone curve).
    rounds : int >= 1.
    Other parameters as :func:`fit_camera_calibration` (``plate_regions``: as
    :func:`~reflectlab.core.method.light_color.fit_attenuation`'s ``regions``).

    Returns
    -------
    (CameraCalibration, AttenuationFit)
    """
    import copy

    from .light_color import fit_attenuation
    from ..model.light_model import Light

    P = np.asarray(light_position_mm, float).reshape(3)
    attenuation = None
    camera = fit = None
    previous = locations = None
    changes = []
    for k in range(max(1, int(rounds))):
        check(cancel)
        last = k == max(1, int(rounds)) - 1
        camera = fit_camera_calibration(chart_scans, Light(P, None, attenuation), chart, locate=locate,
                                        bootstrap=bootstrap if last else 0, seed=seed, cancel=cancel,
                                        locations=locations)
        locations = camera.locations
        doc = camera.to_dict()
        plates = []
        for s in plate_scans:
            c = copy.copy(s)
            c.meta = copy.copy(s.meta)
            c.meta.camera_calibration = doc
            plates.append(c)
        fit = fit_attenuation(plates, P, regions=plate_regions, cancel=cancel)
        attenuation = fit.attenuation
        rho = np.asarray(camera.residuals["reflectance_fitted"], float)
        if previous is not None:
            changes.append(float(np.nanmedian(np.abs(rho / previous - 1))))
        previous = rho
        report(progress, (k + 1) / max(1, int(rounds)), f"camera and light, round {k + 1}")
    if changes:
        camera.notes.append(f"fitted together with L(r) in {len(changes) + 1} rounds; the last round changed the "
                            f"fitted patch reflectances by {100 * changes[-1]:.2f} % (median over patches and channels)")
    return camera, fit
