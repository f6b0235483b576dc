"""Benchmark (issue 15 item 2): the workstation's preview through the fast progressive renderer.

Timing, on 640x480 virtual-lab scans (paper_pair, corner; synthesised once and
cached in benchmarks/.cache/), of core.pipelines.preview.preview_frames -- the procedure
the Preview tab and ``reflectlab render --preview`` run -- with glossy
materials (the truth) and 3 bounces: the CPU time (all threads, as
``time.process_time``) and the wall time of the scene set-up (grid mesh,
normals, BVH: once per scan), of the first frame and of every later frame.
Baseline in the same run: the procedure the workstation ran before (a
per-pixel gather, ``render_points``, 1 bounce x 16 samples, four interleaved
passes) on the same scan (skipped with ``--quick``).

Accuracy, on the camera views (320x240) of the paper's pair and of a crevice
(tests/test_render_fast.py's floor and leaning wall): the last progressive
frame against a per-pixel render (``render_view``, 1024 samples per pixel,
cached), as the worst 5x5 block ``|mean(fast - ref)| / max(mean(ref), 2 % of
the image's 99th percentile)`` (the floor keeps black shadowed table from
dividing by nothing), with and without the refinement next to other surfaces
(lost corners, Ward's distance), and the glossy gather with importance against
per-pixel everywhere (CPU time of the glossy part, pixels gathered).  The
reference's own noise is printed (a second reference with another seed).

    nice python benchmarks/bench_preview.py [--quick] [--max-samples 1024]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

import reflectlab.core.render.render as render
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.material import Material
from reflectlab.core.pipelines.preview import material_index, preview_frames
from reflectlab.core.render.render import render_points, render_progressive, render_view, scan_render_scene
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.io.scan_io import load_scan
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import load_labels, load_truth, save_synth, synthesize

CACHE = Path(__file__).resolve().parent / ".cache"
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def cached_scan(name: str):
    """(scan, regions with the true materials, light) of a 640x480 synthesis of ``name``."""
    folder = CACHE / f"preview_{name}_640"
    if not (folder / "scan.json").exists():
        res = synthesize(load_scene(scene_path(name)), bounces=1, samples=8)
        save_synth(res, folder)
    scan = load_scan(folder)
    truth, labels = load_truth(folder), load_labels(folder)
    regions = [(labels == o["label"], Material(o["material"]["Rd"], o["material"]["Rs"], o["material"]["n"],
                                               o["name"])) for o in truth["objects"]]
    att = truth["light"]["attenuation"]
    light = Light(np.array(truth["light"]["position_mm"]), None, Attenuation(att["kq"], att["kl"], att["kc"]))
    return scan, regions, light


def clock():
    return time.process_time(), time.perf_counter()


def since(t):
    return time.process_time() - t[0], time.perf_counter() - t[1]


def old_preview_cpu(scan, regions, light):
    """CPU and wall s of the workstation's previous preview (per-pixel gather, 1 bounce x 16, 4 passes)."""
    t = clock()
    index, mats = material_index(regions, scan.shape)
    setup = scan_render_scene(scan, index, mats, light.position_mm, light.attenuation)
    pv = setup.mesh.pixel_of_vertex
    for k, g in enumerate([(0, 0), (1, 1), (0, 1), (1, 0)]):
        idx = np.flatnonzero((pv[:, 0] % 2 == g[0]) & (pv[:, 1] % 2 == g[1]))
        render_points(setup.scene, setup.mesh.vertices_mm[idx], setup.vertex_normals[idx],
                      setup.vertex_material[idx], scan.viewpoint_mm, bounces=1, samples=16, seed=k)
    return since(t)


def timing(name: str, max_samples: int, quick: bool) -> None:
    scan, regions, light = cached_scan(name)
    h, w = scan.shape
    print(f"\n{name} scan {w}x{h}, {int(scan.valid().sum())} measured pixels, "
          f"{len(regions)} glossy materials, 3 bounces")
    t = clock()
    index, mats = material_index(regions, scan.shape)
    scan_render_scene(scan, index, mats, light.position_mm, light.attenuation).scene.caster
    setup_cpu, setup_wall = since(t)
    print(f"  scene set-up (grid mesh, normals, BVH; once per scan): CPU {setup_cpu:.2f} s, wall {setup_wall:.2f} s")
    t = clock()
    first = None
    for f in preview_frames(scan, regions, light, max_samples=max_samples):
        cpu, wall = since(t)
        m = f.metrics
        if first is None:
            first = cpu
        print(f"  frame {m['samples']:5d} samples/receiver, {m['receivers']:6d} receivers: CPU {cpu:6.2f} s, "
              f"wall {wall:6.2f} s, photo vs render RMSE {m['rmse_codes']:.2f} codes")
    print(f"  first frame: CPU {first:.2f} s including the set-up, {first - setup_cpu:.2f} s without it")
    if not quick:
        cpu, wall = old_preview_cpu(scan, regions, light)
        print(f"  baseline, the previous preview (per-pixel, 1 bounce x 16 samples): CPU {cpu:.2f} s, wall {wall:.2f} s"
              f"; first frame / baseline = {first / cpu:.3f} (CPU)")


def worst_block(img, ref, mask):
    k = np.ones((5, 5))
    d = np.where(mask, (img - ref).mean(axis=2), 0.0)
    t = np.where(mask, ref.mean(axis=2), 0.0)
    full = ndimage.convolve(mask.astype(float), k, mode="constant") > 24.5
    floor = 25 * 0.02 * np.percentile(ref.mean(axis=2)[mask], 99)
    num, den = ndimage.convolve(d, k, mode="constant"), ndimage.convolve(t, k, mode="constant")
    rel = np.where(full, np.abs(num) / np.maximum(den, floor), 0.0)
    return float(rel.max()), int((rel > 0.015).sum())


def views():
    sc = load_scene(scene_path("paper_pair"), overrides={"digitizer": {"width_px": 320, "height_px": 240}})
    rs, _ = sc.render_scene()
    yield "paper_pair", rs, sc.digitizer.camera(), 3
    from test_render_fast import crevice_scene
    yield "crevice", crevice_scene(), render.PinholeCamera([0, -160, 120], [0, 20, 10], [0, 0, 1], 320, 240, 50), 3


def reference(name, rs, cam, bounces, seed):
    path = CACHE / f"preview_ref_{name}_{cam.width_px}_{bounces}_{seed}.npy"
    if not path.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        np.save(path, render_view(rs, cam, bounces=bounces, samples=1024, seed=seed).total)
    return np.load(path)


def accuracy(max_samples: int) -> None:
    print("\naccuracy of the last frame against a per-pixel render (1024 samples per pixel), 320x240:")
    for name, rs, cam, bounces in views():
        ref, ref2 = reference(name, rs, cam, bounces, 5), reference(name, rs, cam, bounces, 6)
        mask = ref.sum(axis=2) > 0
        noise = worst_block(ref2, ref, mask)
        print(f"  {name}: the reference's own noise (second seed): worst 5x5 block {100 * noise[0]:.2f} %")
        runs = [("fast path", {}), ("without the refinement next to other surfaces",
                                   {"_NEAR_RATIO": 1e9, "lost": False}),
                ("glossy gathered per pixel everywhere", {"_GLOSSY_SHARE": -1.0, "_GLOSSY_SPREAD": -1.0})]
        for label, patch in runs:
            saved = {k: getattr(render, k) for k in patch if k.startswith("_")}
            assign = render._FastView._assign
            glossy = render._FastView._glossy_pass
            spent = [0.0]
            try:
                for k, v in patch.items():
                    if k.startswith("_"):
                        setattr(render, k, v)
                if patch.get("lost") is False:
                    def no_lost(self, sub, step, *args, **kwargs):
                        assign(self, sub, step, *args, **kwargs)
                        self.lost[sub] = False
                    render._FastView._assign = no_lost

                def timed(self, samples, pass_index, own=True):
                    t0 = time.process_time()
                    glossy(self, samples, pass_index, own)
                    spent[0] += time.process_time() - t0

                render._FastView._glossy_pass = timed
                t = clock()
                frames = list(render_progressive(rs, cam, bounces=bounces, samples=64, max_samples=max_samples,
                                                 step=8, seed=1))
                cpu, _ = since(t)
            finally:
                for k, v in saved.items():
                    setattr(render, k, v)
                render._FastView._assign = assign
                render._FastView._glossy_pass = glossy
            worst, over = worst_block(frames[-1].total, ref, mask)
            first, _ = worst_block(frames[0].total, ref, mask)
            print(f"    {label}: last frame worst 5x5 block {100 * worst:.2f} % ({over} blocks > 1.5 %), "
                  f"first frame {100 * first:.2f} %; {frames[-1].receivers} receivers, "
                  f"{frames[-1].glossy_pixels} pixels with their own glossy gather (glossy CPU {spent[0]:.2f} s), "
                  f"all frames CPU {cpu:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the baseline and the accuracy part")
    ap.add_argument("--max-samples", type=int, default=1024)
    ap.add_argument("--scenes", default="paper_pair,corner")
    ap.add_argument("--only", choices=("timing", "accuracy"), help="run one part")
    args = ap.parse_args()
    if args.only != "accuracy":
        for name in args.scenes.split(","):
            timing(name, args.max_samples, args.quick)
    if not args.quick and args.only != "timing":
        accuracy(args.max_samples)


if __name__ == "__main__":
    main()
