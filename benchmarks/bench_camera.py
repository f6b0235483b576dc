"""Camera calibration on the virtual lab (issue 16): accuracy and time at a chosen resolution.

    nice python benchmarks/bench_camera.py [--size 640x480] [--bootstrap 20]

With the camera model on (S-shaped tone curve, white balance [1.15, 1, 0.85], 3x3
crosstalk, dark level 0.01, the lab's read and shot noise) it synthesises a bracket of
four chart scans, the white plate at five distances and the paper's pair, and prints

- the white cylinder's Rd, Rs, n errors against truth.json: without camera calibration
  (the codes taken as linear, as the device declares), with ReflectLab's camera
  calibration (fitted together with L(r)), and with cv2.ccm's (OpenCV's colour-correction
  model on the patch means, gamma linearisation, affine 3x4 matrix) -- the comparison
  behind docs/decisions.md section 6;
- the chart fit's mean and largest Delta E00 and its bootstrap uncertainty;
- how the patches were found (cv2.mcc and the geometry) and the time of each step (CPU
  seconds of this process; the calibration's time as a ratio to one chart synthesis in
  the same run).

The light position P is the scene's (the cylinder-based estimate is geometric and is
benchmarked elsewhere).
"""
from __future__ import annotations

import argparse
import copy
import time

import numpy as np
from scipy import ndimage

from reflectlab.core.method.camera_calibration import fit_camera_and_attenuation
from reflectlab.core.method.color_chart import delta_e00, linear_srgb_to_lab, load_chart, locate_patches
from reflectlab.core.method.light_color import fit_attenuation
from reflectlab.core.model.light_model import Light
from reflectlab.core.method.reflectance import fit_reflectance
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import synthesize

CAMERA = {"response": {"model": "s_curve", "gamma": 2.2, "contrast": 4.0, "pivot": 0.45},
          "white_balance": [1.15, 1.0, 0.85],
          "crosstalk": [[0.86, 0.10, 0.04], [0.07, 0.86, 0.07], [0.03, 0.12, 0.85]],
          "dark_level": 0.01}
PLATES = ("plate_1", "plate_2", "plate_3", "plate_4", "plate_5")


def synth(name, w, h, exposure=None, bounces=None):
    dg = {"width_px": w, "height_px": h, "camera": CAMERA}
    if exposure is not None:
        dg["exposure"] = exposure
    ov = {"digitizer": dg}
    if bounces is not None:
        ov["render"] = {"bounces": bounces, "samples": 16}
    return synthesize(load_scene(scene_path(name), ov))


def with_linearisation(scan, camera_doc=None, fn=None):
    c = copy.copy(scan)
    c.meta = copy.copy(scan.meta)
    c.meta.camera_calibration = camera_doc
    if fn is not None:
        # cv2.ccm's model applied to the codes, divided by the exposure like Scan.intensity
        c.intensity = lambda: fn(c.image) / float(c.meta.exposure)
        c.linear = lambda codes: fn(codes) / float(c.meta.exposure)
    return c


def white_errors(plates, pair, P, camera_doc=None, fn=None):
    ps = [with_linearisation(s, camera_doc, fn) for s in plates]
    att = fit_attenuation(ps, P).attenuation
    scan = with_linearisation(pair.scan, camera_doc, fn)
    region = ndimage.binary_erosion(pair.labels == 1, iterations=2)
    fit = fit_reflectance(scan, region, Light(P, None, att), FitSettings())
    t = next(o for o in pair.truth["objects"] if o["name"] == "white_cylinder")["material"]
    return (100 * (fit.Rd / np.asarray(t["Rd"]) - 1), 100 * (fit.Rs / np.asarray(t["Rs"]) - 1),
            100 * (fit.n / t["n"] - 1))


def ccm_linearisation(chart_scan, chart):
    """cv2.ccm fitted on the patch means of one chart scan; returns codes -> linear (gamma 2.2, affine)."""
    import cv2

    loc = locate_patches(chart_scan, chart, method="geometry")
    means = np.array([chart_scan.image[m].astype(float).mean(axis=0) for m in loc.masks]) / chart_scan.max_code
    model = cv2.ccm.ColorCorrectionModel(means[:, None, :].astype(np.float64), cv2.ccm.COLORCHECKER_MACBETH)
    model.setCcmType(cv2.ccm.CCM_AFFINE)
    model.setLinearization(cv2.ccm.LINEARIZATION_GAMMA)
    model.setLinearizationGamma(2.2)
    model.compute()
    M = np.asarray(model.getColorCorrectionMatrix(), float)  # (4, 3): [r, g, b, 1] @ M
    loss = float(model.getLoss())

    def fn(codes):
        x = (np.asarray(codes, float) / chart_scan.max_code) ** 2.2
        return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1) @ M

    est = fn(means * chart_scan.max_code)
    scale = np.median(chart.reflectance[18:21] / est[18:21], axis=0)  # the white-balance cv2.ccm leaves
    de = delta_e00(linear_srgb_to_lab(np.clip(est * scale, 0, None)), linear_srgb_to_lab(chart.reflectance))
    return fn, loss, float(np.mean(de))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--bootstrap", type=int, default=20)
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    P = load_scene(scene_path("lab")).light.position_mm
    chart = load_chart()
    cpu = time.process_time
    t0 = cpu()
    charts = [synth("colorchecker", w, h, e, bounces=0).scan for e in (1.4, 2.0, 2.8, 4.0)]
    t_chart = (cpu() - t0) / 4
    t0 = cpu()
    plates = [synth(p, w, h, bounces=1).scan for p in PLATES]
    pair = synth("paper_pair", w, h)
    print(f"synthesis: {t_chart:.1f} s CPU per chart scan, {cpu() - t0:.1f} s for the plates and the pair ({w}x{h})")

    t0 = cpu()
    loc = locate_patches(charts[1], chart, method="auto")
    t_loc = cpu() - t0
    print(f"patch location (auto) on the exposure-2 chart scan: {loc.method} in {t_loc:.1f} s CPU; "
          + "; ".join(loc.notes))

    t0 = cpu()
    camera, att = fit_camera_and_attenuation(charts, plates, P, locate="geometry", bootstrap=args.bootstrap)
    t_cal = cpu() - t0
    print(f"camera + L(r) calibration: {t_cal:.1f} s CPU ({t_cal / t_chart:.1f} chart syntheses), "
          f"{args.bootstrap} bootstrap refits")
    for line in camera.summary_lines():
        if not line.startswith("  note: scan"):
            print("  " + line)

    fn, loss, de_ccm = ccm_linearisation(charts[1], chart)
    rows = [("no camera calibration", white_errors(plates, pair, P)),
            ("ReflectLab camera calibration", white_errors(plates, pair, P, camera.to_dict())),
            (f"cv2.ccm (gamma 2.2, affine; its loss {loss:.2f}, mean dE00 {de_ccm:.2f} on our reference)",
             white_errors(plates, pair, P, fn=fn))]
    print("white cylinder of paper_pair, error against truth.json:")
    for label, (rd, rs, n) in rows:
        print(f"  {label}:\n    Rd {np.round(rd, 2).tolist()} %  Rs {np.round(rs, 2).tolist()} %  n {n:+.2f} %")


if __name__ == "__main__":
    main()
