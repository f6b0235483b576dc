"""Benchmark: interreflection compensation of two regions at 640x480, against the old loop in the same run.

Issue 15 item 3 asks for a compensated fit of two regions of a 640x480 scan in
at most 6 s of wall time (17-35 s before), with the same accuracy (each
parameter within its 2-sigma); issue 12 item 4 asks that on paper_pair every
compensated parameter of both cylinders lies within its 2-sigma of the truth and
the red cylinder's n within 5 % of 60.

Both loops run in this process on the same scan, regions and true light (so that
the figures measure the compensation, not the light calibration):

* **baseline** -- the loop as it was: the scene and its BVH rebuilt and the
  interreflection traced again every iteration, ~4000 receivers per region and
  no refinement, every flagged pixel let back, converged at a quarter sigma.
  Reached through :class:`~reflectlab.core.method.compensation.CompensationSettings`
  (``BASELINE`` below), not through a copy of the old code.
* **new** -- the defaults: geometry and visibility built once, the paths traced
  once and re-weighted per iteration, coarse receivers refined where the
  interreflection is steep, stopped when a change is far below the sigma.

Printed per scene: both wall and CPU times (of all this process's threads: on a shared
machine the CPU time is the figure that carries over) and their ratios, and per parameter the truth,
both estimates, the new combined 1-sigma, |new - baseline| / sigma and
(new - truth) / sigma; "the same accuracy" is checked as |new - truth| <= |baseline -
truth| + 2 sigma for every parameter (the new loop may be closer to the truth).  Regions are the objects' masks (``--erode`` pixels, default
0, as ``reflectlab synth --object-masks`` writes them).  Scans are synthesised once
and cached (``--cache``, default a folder beside this file that git ignores).

Run: ``python benchmarks/bench_compensation.py [--size 640x480] [--scenes paper_pair corner]``
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from reflectlab.core.method.compensation import CompensationSettings, fit_regions
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.io.scan_io import load_scan
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import load_labels, load_truth, save_synth, synthesize

TARGET_S = 6.0
#: The loop before the geometry/material split (issue 15 item 3): settings, not a copy of the code.
BASELINE = dict(trace="every_iteration", refine_factor=1, receivers_per_region=4000, sigma_fraction=0.25,
                explained_return=False, render_noise_groups=1, surroundings_samples=300)
SCENES = {"paper_pair": (("white_cylinder", "red_cylinder"), True),
          "corner": (("left_plate", "right_plate"), False)}


def scan_of(name: str, size, cache: Path):
    folder = cache / f"{name}_{size[0]}x{size[1]}"
    if not (folder / "truth.json").is_file():
        res = synthesize(load_scene(scene_path(name), overrides={"digitizer": {"width_px": size[0],
                                                                               "height_px": size[1]}}))
        save_synth(res, folder)
    return load_scan(folder), load_truth(folder), load_labels(folder)


def run(name: str, size, cache: Path, erode: int) -> bool:
    scan, truth, labels = scan_of(name, size, cache)
    objs, highlight = SCENES[name]
    index = [o["name"] for o in truth["objects"]]
    masks = []
    for o in objs:
        m = labels == index.index(o) + 1
        masks.append(ndimage.binary_erosion(m, iterations=erode) if erode else m)
    lt = truth["light"]
    light = Light(np.asarray(lt["position_mm"], float), None,
                  Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc"))), {})
    st = FitSettings(highlight=highlight)
    mats = {o["name"]: o["material"] for o in truth["objects"]}
    out = {}
    for label, cs in (("baseline", CompensationSettings(**BASELINE)), ("new", CompensationSettings())):
        t, c = time.perf_counter(), time.process_time()
        res = fit_regions(scan, masks, light, st, names=list(objs), compensation=cs)
        out[label] = (time.perf_counter() - t, res, time.process_time() - c)
    tb, rb, cb = out["baseline"]
    tn, rn, cn = out["new"]
    print(f"\n{name} {size[0]}x{size[1]} (load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}): "
          f"baseline {tb:.1f} s wall, {cb:.1f} s CPU ({rb.iterations} iterations, {rb.traces} traces, "
          f"render {rb.render_seconds:.1f} s), new {tn:.1f} s wall, {cn:.1f} s CPU ({rn.iterations} iterations, "
          f"{rn.traces} traces, render {rn.render_seconds:.1f} s); ratio {tb / tn:.1f}x wall, {cb / cn:.1f}x CPU; "
          f"target <= {TARGET_S:g} s wall")
    print(f"  new: {rn.status()}")
    for label, r in (("baseline", rb), ("new", rn)):
        print(f"  {label} phases: " + ", ".join(f"{k} {v:.1f} s" for k, v in r.phase_seconds.items()))
    same, within = True, True
    print(f"  {'parameter':22s} {'truth':>9s} {'baseline':>9s} {'new':>9s} {'sigma':>8s} {'|new-base|/s':>12s} "
          f"{'(new-truth)/s':>13s}")
    for rb_r, rn_r in zip(rb.regions, rn.regions):
        keys = ("Rd", "Rs", "n") if highlight else ("Rd",)
        for k in keys:
            tv = np.atleast_1d(np.asarray(mats[rn_r.name][k], float))
            bv = np.atleast_1d(np.asarray(getattr(rb_r.fit, k), float))
            nv = np.atleast_1d(np.asarray(getattr(rn_r.fit, k), float))
            sg = np.atleast_1d(rn_r.sigma(k))
            for c in range(len(nv)):
                d_base = abs(nv[c] - bv[c]) / sg[c]
                z = (nv[c] - tv[c]) / sg[c]
                # the same accuracy: no farther from the truth than the baseline, give or take 2 sigma
                same &= abs(nv[c] - tv[c]) <= abs(bv[c] - tv[c]) + 2 * sg[c]
                within &= abs(z) <= 2
                ch = f"[{'RGB'[c]}]" if len(nv) > 1 else ""
                print(f"  {rn_r.name + ' ' + k + ch:22s} {tv[c]:9.4f} {bv[c]:9.4f} {nv[c]:9.4f} {sg[c]:8.4f} "
                      f"{d_base:12.2f} {z:13.2f}")
        for f in rn_r.flags:
            print(f"  flag: {f}")
    if name == "paper_pair":
        red = next(r for r in rn.regions if r.name == "red_cylinder")
        print(f"  red n {red.fit.n:.1f}: {100 * (red.fit.n / 60 - 1):+.1f} % of the truth 60 (goal within 5 %)")
    print(f"  accuracy at least the baseline's (|new - truth| <= |baseline - truth| + 2 sigma, each parameter): "
          f"{'yes' if same else 'NO'}; "
          f"every parameter within 2 sigma of the truth: {'yes' if within else 'NO'}")
    return same


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    ap.add_argument("--erode", type=int, default=0)
    ap.add_argument("--cache", default=str(Path(__file__).resolve().parent / ".cache"))
    a = ap.parse_args()
    size = tuple(int(x) for x in a.size.lower().split("x"))
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    ok = all([run(s, size, cache, a.erode) for s in a.scenes])
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
