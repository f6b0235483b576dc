"""Benchmark: the calibration wizard's computations on 640x480 scans of the virtual lab.

What the wizard runs in workers after each scan, timed on the scans it gets:

* finding the cylinders: ``segment_cylinders`` (surfaces split at depth jumps,
  a cylinder fit per surface) and ``observe_cylinders`` (fits, streak detection,
  endpoint proposal), as the light-position page runs them after a scan, the
  scan's normals computed once for both;
* solving: ``estimate_light_position`` (streak method, with those normals);
* a plate scan: the L(r) samples of its usable pixels (``plate_samples``), and the
  fall-off fit over three plate scans (``fit_attenuation``).

Each time is printed as a ratio to a baseline measured in the same run on the
same scan: ``normals_from_grid`` of the cylinder scan (the per-pixel plane fits
every step starts from), so that a loaded machine shows up as a larger
baseline, not as a false regression.  Memory: the peak of Python allocations
(tracemalloc) during the cylinder step.

Run: ``python benchmarks/bench_calibration.py``
"""
from __future__ import annotations

import tracemalloc

import numpy as np

from reflectlab.core.method.light_color import plate_samples
from reflectlab.core.method.cylinder_segmentation import segment_cylinders
from reflectlab.core.surface.grid_mesh import normals_from_grid
from reflectlab.core.method.light_color import fit_attenuation
from reflectlab.core.method.light_position import estimate_light_position, observe_cylinders
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import synthesize
from timing import best_of

OVERRIDES = {"digitizer": {"width_px": 640, "height_px": 480}, "render": {"bounces": 1, "samples": 16}}


def main() -> int:
    cyl = synthesize(load_scene(scene_path("calib_cylinders"), overrides=OVERRIDES)).scan
    plates = [synthesize(load_scene(scene_path(f"plate_{k}"), overrides=OVERRIDES)).scan for k in (2, 3, 4)]
    t_base, _ = best_of(lambda: normals_from_grid(cyl.points_mm, cyl.valid(), cyl.viewpoint_mm))

    def find():
        segs = segment_cylinders(cyl)
        return segs, observe_cylinders(cyl, segs.masks, names=segs.names, normals=segs.normals)

    t_find, (segs, _obs) = best_of(find, repeats=2)
    # memory in a separate run: tracemalloc slows every allocation, so it is not timed
    tracemalloc.start()
    find()
    peak_mb = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    t_solve, res = best_of(lambda: estimate_light_position(cyl, segs.masks, names=segs.names, normals=segs.normals),
                           repeats=2)
    P = res.position_mm
    t_plate, _ = best_of(lambda: plate_samples(plates[0], P))
    t_fit, _ = best_of(lambda: fit_attenuation(plates, P), repeats=2)
    err = float(np.linalg.norm(P - np.array([-131.8, -41.4, -112.8])))
    print(f"baseline normals_from_grid of the 640x480 cylinder scan: {t_base:.3f} s")
    for name, t in (("find the cylinders (segment + observe)", t_find), ("solve the light position", t_solve),
                    ("one plate scan's L(r) samples", t_plate), ("fall-off fit, 3 plate scans", t_fit)):
        print(f"{name:42s} {t:7.3f} s  = {t / t_base:6.2f} x baseline")
    print(f"peak Python allocations while finding the cylinders: {peak_mb:.0f} MiB")
    print(f"light position {err:.2f} mm from the virtual lab's truth ({len(segs)} cylinders found)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
