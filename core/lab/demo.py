"""The whole method on the virtual lab, end to end (``reflectlab demo``).

Synthesises the calibration scans (three cylinders; the white plate at five
distances) and the paper's experiment (a white cylinder touching a red one on
a table, METHOD §7), then runs light position -> light colour -> reflectance
fit with and without interreflection detection, and compares every estimate
with the virtual lab's truth.  The demo plays the user only where a person
would act: it selects the regions (cylinder masks, the white cylinder's
interior) from the virtual lab's object labels, as a user would by brushing
them in the workstation.

Synthesised scans are cached in the output folder by a hash of their scene
and render settings, so a second run only re-estimates.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
from scipy import ndimage

from ..errors import FormatError
from ..method.light_color import fit_attenuation
from ..model.light_model import Attenuation, Light
from ..model.light_file import load_light
from ..method.light_position import estimate_light_position
from ..progress import CancelToken, ProgressFn, check, report, sub_progress
from ..method.reflectance import fit_reflectance
from ..model.fit_result import FitSettings, ReflectanceFit, save_fit
from .resources import scene_path
from ..io.scan_io import load_scan
from .scene import load_scene
from .synth import load_labels, load_truth, save_synth, synthesize

PathLike = Union[str, os.PathLike]

PLATES = ("plate_1", "plate_2", "plate_3", "plate_4", "plate_5")
#: The fits of the paper's table: (label, estimator, detection).
FITS = (
    ("paper, no detection", "paper", False),
    ("paper, detection", "paper", True),
    ("default, no detection", "default", False),
    ("default, detection", "default", True),
)
#: The paper's published figures (METHOD §7), printed beside ours.
PAPER_TABLE = {
    "Rd without detection": [0.852, 0.902, 0.936],
    "Rd with detection": [0.809, 0.844, 0.884],
    "Rd measured alone": [0.813, 0.841, 0.881],
    "Rs": [0.084, 0.192, 0.112],
    "n": 103,
    "counts": {"region": 1448, "diffuse_only": 652, "highlight": 796, "interreflection": 302},
}


@dataclass
class DemoReport:
    """Everything the demo estimated, beside the truth.

    Attributes
    ----------
    out_dir : Path
    light_truth_mm : (3,)
    light_streak, light_paper : LightPositionResult
    attenuation_truth : Attenuation
    attenuation_fit : AttenuationFit
    L_error_max_relative : (3,) largest |L_fit / L_true - 1| over the calibrated range
    fits : dict label -> ReflectanceFit on the paper scene (3 bounces)
    alone : ReflectanceFit of the white cylinder alone (no interreflection possible)
    no_bounce : ReflectanceFit on the paper scene rendered without interreflection
    truth_material : dict with Rd, Rs, n of the white cylinder
    seconds : dict step -> wall time
    """

    out_dir: Path
    light_truth_mm: np.ndarray
    light_streak: object
    light_paper: object
    attenuation_truth: Attenuation
    attenuation_fit: object
    L_error_max_relative: np.ndarray
    fits: dict
    alone: ReflectanceFit
    no_bounce: ReflectanceFit
    truth_material: dict
    seconds: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The report as JSON-able data (written to ``demo_report.json``)."""
        def fit_doc(f: ReflectanceFit) -> dict:
            d = f.to_dict()
            return {k: d[k] for k in ("Rd", "Rs", "n", "uncertainty", "counts", "undetermined") if k in d}

        return {
            "format": "reflectlab.demo-report", "version": 1,
            "light": {
                "truth_mm": self.light_truth_mm.tolist(),
                "streak_mm": np.asarray(self.light_streak.position_mm).tolist(),
                "streak_error_mm": float(np.linalg.norm(self.light_streak.position_mm - self.light_truth_mm)),
                "streak_uncertainty_mm": np.asarray(self.light_streak.uncertainty_mm).tolist(),
                "paper_mm": np.asarray(self.light_paper.position_mm).tolist(),
                "paper_error_mm": float(np.linalg.norm(self.light_paper.position_mm - self.light_truth_mm)),
            },
            "attenuation": {
                "truth": self.attenuation_truth.to_dict(),
                "fit": self.attenuation_fit.attenuation.to_dict(),
                "range_mm": np.asarray(self.attenuation_fit.range_mm).tolist(),
                "L_error_max_relative": self.L_error_max_relative.tolist(),
            },
            "truth_material": self.truth_material,
            "fits": {k: fit_doc(v) for k, v in self.fits.items()},
            "alone": fit_doc(self.alone),
            "no_interreflection": fit_doc(self.no_bounce),
            "paper_table": PAPER_TABLE,
            "seconds": self.seconds,
        }


def _scene_key(name: str, overrides: dict) -> str:
    scene = load_scene(scene_path(name))
    blob = json.dumps({"scene": scene.document, "overrides": overrides}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def synthesized_scan(name: str, out_dir: Path, *, bounces: Optional[int] = None,
                     progress: Optional[ProgressFn] = None, cancel: Optional[CancelToken] = None) -> Path:
    """The scan folder of shipped scene ``name``, synthesised unless cached.

    The cache key is a hash of the scene document and the render overrides.
    """
    overrides = {"bounces": bounces}
    key = _scene_key(name, overrides)
    suffix = "" if bounces is None else f"-b{bounces}"
    folder = out_dir / "scans" / f"{name}{suffix}"
    stamp = folder / "synth_key.txt"
    if stamp.is_file() and stamp.read_text().strip() == key:
        return folder
    result = synthesize(load_scene(scene_path(name)), bounces=bounces, progress=progress, cancel=cancel)
    save_synth(result, folder)
    stamp.write_text(key + "\n")
    return folder


def object_region(folder: Path, name: str, erode_px: int = 3) -> np.ndarray:
    """The pixels of object ``name``, eroded by ``erode_px`` (a user's brush stays off the silhouette)."""
    truth = load_truth(folder)
    labels = load_labels(folder)
    for obj in truth["objects"]:
        if obj["name"] == name:
            mask = labels == int(obj["label"])
            return ndimage.binary_erosion(mask, iterations=erode_px) if erode_px else mask
    raise FormatError(f"{folder} has no object {name!r}")


def run_demo(out_dir: PathLike, *, progress: Optional[ProgressFn] = None,
             cancel: Optional[CancelToken] = None) -> DemoReport:
    """Run the whole method on the virtual lab; see the module docstring.

    Parameters
    ----------
    out_dir : path-like
        Folder for the scans, ``light.json``, the material files and
        ``demo_report.json``.
    progress, cancel : see :mod:`reflectlab.core.progress`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict = {}
    scenes = [("calib_cylinders", None), *[(p, None) for p in PLATES], ("paper_pair", None),
              ("paper_pair", 0), ("paper_pair_alone", None)]
    folders = {}
    t0 = time.perf_counter()
    for i, (name, bounces) in enumerate(scenes):
        check(cancel)
        part = sub_progress(progress, 0.7 * i / len(scenes), 0.7 * (i + 1) / len(scenes))
        report(part, 0.0, f"synthesising {name}")
        folders[(name, bounces)] = synthesized_scan(name, out, bounces=bounces, progress=part, cancel=cancel)
    seconds["synthesise"] = time.perf_counter() - t0

    # 1. Light position from the three cylinders (METHOD §3).
    t0 = time.perf_counter()
    calib = folders[("calib_cylinders", None)]
    calib_scan = load_scan(calib)
    truth = load_truth(calib)
    light_truth = np.asarray(truth["light"]["position_mm"], float)
    names = [o["name"] for o in truth["objects"]]
    masks = [object_region(calib, n, erode_px=1) for n in names]
    report(progress, 0.72, "light position")
    streak = estimate_light_position(calib_scan, masks, method="streak", names=names, cancel=cancel)
    paper = estimate_light_position(calib_scan, masks, method="paper", names=names, cancel=cancel)
    seconds["light position"] = time.perf_counter() - t0

    # 2. Light colour from the white plate at five distances (METHOD §4).
    t0 = time.perf_counter()
    report(progress, 0.8, "light colour")
    plate_scans = [load_scan(folders[(p, None)]) for p in PLATES]
    att_fit = fit_attenuation(plate_scans, streak.position_mm, cancel=cancel)
    att_true = Attenuation(**{k: truth["light"]["attenuation"][k] for k in ("kq", "kl", "kc")})
    r = np.linspace(att_fit.range_mm[0], att_fit.range_mm[1], 200)
    L_err = np.abs(att_fit.attenuation.L(r) / att_true.L(r) - 1).max(axis=0)
    light = streak.to_light()
    light.attenuation = att_fit.attenuation
    light.document["attenuation"] = att_fit.to_dict()
    light.save(out / "light.json")
    light = load_light(out / "light.json")
    seconds["light colour"] = time.perf_counter() - t0

    # 3. Reflectance of the white cylinder (METHOD §5).
    t0 = time.perf_counter()
    pair = folders[("paper_pair", None)]
    pair_scan = load_scan(pair)
    region = object_region(pair, "white_cylinder")
    fits = {}
    for j, (label, estimator, detection) in enumerate(FITS):
        check(cancel)
        report(progress, 0.85 + 0.03 * j, f"fit: {label}")
        settings = FitSettings(estimator=estimator, interreflection_detection=detection)
        fits[label] = fit_reflectance(pair_scan, region, light, settings, cancel=cancel)
    save_fit(fits["default, detection"], out / "white_cylinder.material.json", name="white_cylinder")
    alone_folder = folders[("paper_pair_alone", None)]
    alone = fit_reflectance(load_scan(alone_folder), object_region(alone_folder, "white_cylinder"), light,
                            FitSettings(), cancel=cancel)
    nob_folder = folders[("paper_pair", 0)]
    no_bounce = fit_reflectance(load_scan(nob_folder), object_region(nob_folder, "white_cylinder"), light,
                                FitSettings(), cancel=cancel)
    seconds["fit"] = time.perf_counter() - t0
    mat = next(o for o in load_truth(pair)["objects"] if o["name"] == "white_cylinder")["material"]
    rep = DemoReport(out, light_truth, streak, paper, att_true, att_fit, L_err, fits, alone, no_bounce,
                     {k: mat[k] for k in ("Rd", "Rs", "n")}, seconds)
    from ..io.jsonio import atomic_write_json

    atomic_write_json(out / "demo_report.json", rep.to_dict())
    report(progress, 1.0, "done")
    return rep


def _rgb(v) -> str:
    return "[" + ", ".join(f"{x:.3f}" for x in np.asarray(v, float)) + "]"


def _pct(est, true) -> str:
    e = 100 * (np.asarray(est, float) / np.asarray(true, float) - 1)
    return "[" + ", ".join(f"{x:+.1f}%" for x in e) + "]"


def format_report(rep: DemoReport) -> str:
    """The demo's figures as a text table shaped like the paper's."""
    t = rep.truth_material
    lines = []
    add = lines.append
    s, p = rep.light_streak, rep.light_paper
    add("Light position (mm), digitizer frame, E = [0, 0, 20]")
    add(f"  truth                  {_rgb(rep.light_truth_mm)}")
    add(f"  streak least squares   {_rgb(s.position_mm)}  error {np.linalg.norm(s.position_mm - rep.light_truth_mm):.2f} mm"
        f"  (1 sigma {_rgb(s.uncertainty_mm)})")
    add(f"  paper, three planes    {_rgb(p.position_mm)}  error {np.linalg.norm(p.position_mm - rep.light_truth_mm):.2f} mm"
        f"  (1 sigma {_rgb(p.uncertainty_mm)})")
    add(f"  paper's own figure     [-131.800, -41.400, -112.800]")
    a, at = rep.attenuation_fit.attenuation, rep.attenuation_truth
    add("")
    add(f"Light colour L(r) = 1/(kq r^2 + kl r + kc), r in mm, from {len(PLATES)} plate scans "
        f"covering r = {rep.attenuation_fit.range_mm[0]:.0f}-{rep.attenuation_fit.range_mm[1]:.0f} mm")
    for k in ("kq", "kl", "kc"):
        add(f"  {k}  fitted [{', '.join(f'{x:.3e}' for x in getattr(a, k))}]"
            f"   truth [{', '.join(f'{x:.3e}' for x in getattr(at, k))}]")
    add(f"  largest |L_fit/L_true - 1| over the range: {_pct_abs(rep.L_error_max_relative)}")
    add("")
    add("White cylinder (region of uniform reflectance), paper's scene with interreflection (3 bounces)")
    add(f"  {'':28s} {'Rd':24s} {'Rd error':24s} {'Rs':24s} {'n':>7s}")
    notes = []
    for label, f in rep.fits.items():
        if f.undetermined is not None:
            add(f"  {label:28s} {_rgb(f.Rd):24s} {_pct(f.Rd, t['Rd']):24s} {'Rs, n undetermined (*)':>32s}")
            notes.append(f"  (*) {label}: {f.undetermined['reason']}")
            continue
        unstable = (f.residuals.get("paper_bins") or {}).get("n_unstable")
        add(f"  {label:28s} {_rgb(f.Rd):24s} {_pct(f.Rd, t['Rd']):24s} {_rgb(f.Rs):24s} {f.n:7.1f}"
            + ("  (n unstable)" if unstable else ""))
    add(f"  {'measured alone':28s} {_rgb(rep.alone.Rd):24s} {_pct(rep.alone.Rd, t['Rd']):24s} "
        f"{_rgb(rep.alone.Rs):24s} {rep.alone.n:7.1f}")
    add(f"  {'truth':28s} {_rgb(t['Rd']):24s} {'':24s} {_rgb(t['Rs']):24s} {float(t['n']):7.1f}")
    lines.extend(notes)
    add("  paper's table (real lamp): Rd without detection [0.852, 0.902, 0.936], with [0.809, 0.844, 0.884],")
    add("  alone [0.813, 0.841, 0.881]; Rs [0.084, 0.192, 0.112], n 103")
    c = rep.fits["default, detection"].counts
    add("")
    add(f"Pixels: region {c['region']} -> diffuse-only {c['diffuse_only']}, highlight {c['highlight']}, "
        f"interreflection {c['interreflection']}, saturated {c['saturated']}, unusable {c['unusable']}")
    add("  (paper: 1448 -> 652 diffuse-only, 796 highlight, 302 interreflection)")
    nb = rep.no_bounce.counts
    cand = nb["diffuse_only"]  # counts flagged pixels too (see core/method/reflectance.py)
    add(f"Without interreflection (0 bounces): {nb['interreflection']} of {cand} diffuse pixels flagged "
        f"({100 * nb['interreflection'] / max(cand, 1):.2f}%)")
    add("")
    add("Time: " + ", ".join(f"{k} {v:.1f} s" for k, v in rep.seconds.items()))
    return "\n".join(lines)


def _pct_abs(v) -> str:
    return "[" + ", ".join(f"{100 * x:.2f}%" for x in np.asarray(v, float)) + "]"
