"""``reflectlab render``: render a scan's own surface with measured materials (METHOD §6)."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..errors import FormatError, GeometryError
from ..io.imageio import encode_intensity, read_mask, write_png
from ..io.jsonio import atomic_write_bytes
from ..model.light_file import load_light
from ..limits import check_samples
from ..model.material import load_material
from ..render.preview_settings import PREVIEW_MAX_SAMPLES, PREVIEW_SAMPLES
from ..pipelines.preview import material_index, preview_frames, preview_metrics
from ..render.render import render_points, scan_render_scene
from ..io.scan_io import load_scan, npy_bytes
from .terminal import TerminalProgress


def register(sub) -> None:
    p = sub.add_parser(
        "render",
        help="render a scan's surface with materials, direct light and interreflection",
        description="Render the scan's own mesh seen from its viewpoint with the given materials and light: "
        "direct light by eq. (1) with shadows plus interreflection (physical reading of METHOD section 6, "
        "or the paper's eq. (7)). A material with a mask applies to that mask's pixels, one without a mask "
        "to all remaining pixels; pixels with no material render black.",
    )
    p.add_argument("scan", metavar="SCAN", help="scan folder")
    p.add_argument("--material", action="append", required=True, metavar="MATERIAL.json[:MASK.png]",
                   help="a material file, optionally with the mask of the pixels it covers (repeatable)")
    p.add_argument("--light", required=True, metavar="LIGHT.json", help="light file with position and attenuation")
    p.add_argument("--bounces", type=int, help="orders of interreflection (default 1; 3 with --preview)")
    p.add_argument("--samples", type=int, help="Monte Carlo samples per pixel (default 32; see --preview)")
    p.add_argument("--mode", choices=("physical", "paper"), default="physical",
                   help="physical reading of METHOD section 6 (default) or the paper's eq. (7)")
    p.add_argument("--k", type=float, help="eq. (7)'s coefficient k, 1/mm^2 (only with --mode paper; "
                   "without it the geometric factor cos/(pi d^2) is used)")
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed (default 0)")
    p.add_argument("--preview", action="store_true",
                   help="render as the workstation's preview does: the fast progressive renderer (interreflection "
                   "on coarse receivers, refined frame by frame), printing the photo-vs-render figures of every "
                   f"frame; --samples is then the last frame's directions per receiver (default {PREVIEW_MAX_SAMPLES}, "
                   f"the first frame has {PREVIEW_SAMPLES}) and --bounces defaults to 3")
    p.add_argument("-o", "--output", required=True, metavar="RENDER.png",
                   help="rendered image, encoded like the scan (encoding, exposure, bit depth)")
    p.add_argument("--linear-out", metavar="RENDER.npy",
                   help="also write the linear total intensity as an H x W x 3 float32 .npy")
    p.set_defaults(func=run)


def _split_spec(spec: str):
    """``material.json[:mask.png]`` -> (material path, mask path or None)."""
    cut = spec.lower().find(".json:")
    if cut < 0:
        return Path(spec), None
    return Path(spec[:cut + 5]), Path(spec[cut + 6:])


def material_regions(specs, shape):
    """(mask or None, Material) pairs from ``--material`` specs (masks checked against the scan)."""
    regions = []
    owner = []
    unmasked = None
    taken = np.zeros(shape, dtype=bool)
    for spec in specs:
        mat_path, mask_path = _split_spec(spec)
        material = load_material(mat_path)
        if not material.name:
            material.name = mat_path.stem
        if mask_path is None:
            if unmasked is not None:
                raise FormatError(f"materials {unmasked} and {mat_path} both have no mask; only one material "
                                  "may cover the remaining pixels: give the others a mask (MATERIAL.json:MASK.png)")
            unmasked = mat_path
            regions.append((None, material))
            continue
        mask = read_mask(mask_path, shape, "material mask")
        clash = mask & taken
        if clash.any():
            other = next(p for p, m in owner if (m & clash).any())
            raise FormatError(f"the masks of {other} and {mask_path} overlap in {int(clash.sum())} pixels; "
                              "a pixel can have only one material")
        taken |= mask
        owner.append((mask_path, mask))
        regions.append((mask, material))
    return regions


def pixel_materials(specs, shape):
    """Materials and the (H, W) index map they cover, from ``--material`` specs (core.pipelines.preview's rule)."""
    index, materials = material_index(material_regions(specs, shape), shape)
    return materials, index


def run(args: argparse.Namespace) -> int:
    if args.bounces is None:
        args.bounces = 3 if args.preview else 1
    if args.samples is None:
        args.samples = PREVIEW_MAX_SAMPLES if args.preview else 32
    if args.preview and args.mode != "physical":
        raise FormatError("--preview renders the physical reading: leave out --mode paper (and --k)")
    if args.bounces < 0:
        raise FormatError(f"--bounces must be 0 or more, found {args.bounces}")
    check_samples(args.samples, "--samples")
    if args.k is not None and args.mode != "paper":
        raise FormatError("--k is the coefficient of the paper's eq. (7): use it with --mode paper")
    if args.mode == "paper" and args.bounces > 1:
        raise FormatError("--mode paper is the paper's single-bounce eq. (7): use --bounces 0 or 1, "
                          "or --mode physical for more bounces")
    if not str(args.output).lower().endswith(".png"):
        raise FormatError(f"the output {args.output} must be a .png file")
    scan = load_scan(args.scan)
    light = load_light(args.light)
    attenuation = light.require_attenuation(args.light)
    if args.preview:
        return _run_preview(args, scan, light)
    materials, index = pixel_materials(args.material, scan.shape)

    t0 = time.perf_counter()
    eye = scan.viewpoint_mm
    try:
        setup = scan_render_scene(scan, index, materials, light.position_mm, attenuation)
    except GeometryError:
        raise FormatError(f"scan {args.scan} has no surface to render (no neighbouring measured pixels)") from None
    mesh, vn, vertex_material, scene = setup.mesh, setup.vertex_normals, setup.vertex_material, setup.scene
    pv = mesh.pixel_of_vertex
    with TerminalProgress("render") as bar:
        res = render_points(scene, mesh.vertices_mm, vn, vertex_material, eye, bounces=args.bounces,
                            samples=args.samples, mode=args.mode, k=args.k, seed=args.seed, progress=bar)
    h, w = scan.shape
    total = np.zeros((h, w, 3))
    total[pv[:, 0], pv[:, 1]] = res.total
    if scan.is_float:
        # an HDR scan holds linear intensity beyond full scale: the PNG is 16-bit linear with the scan's
        # saturation level (the shortest exposure's clip) as full scale; --linear-out keeps the floats
        codes = encode_intensity(total * scan.meta.exposure / float(scan.meta.saturation_level), 65535, "linear")
    else:
        codes = encode_intensity(total * scan.meta.exposure, scan.max_code, scan.meta.encoding)
    write_png(args.output, codes)
    if args.linear_out:
        atomic_write_bytes(args.linear_out, npy_bytes(total.astype(np.float32)))
    seconds = time.perf_counter() - t0
    rendered = vertex_material >= 0
    print(f"rendered {args.output}: {w}x{h} px, {int(rendered.sum())} pixels shaded, mode {args.mode}, "
          f"{args.bounces} bounce(s) x {args.samples} samples, {seconds:.1f} s "
          f"({res.rays_cast / max(res.seconds, 1e-9) / 1e6:.2f} M rays/s)")
    for i, m in enumerate(materials):
        sel = vertex_material == i
        if sel.any():
            d = res.direct[sel].mean(axis=0)
            ind = res.indirect[sel].mean(axis=0)
            print(f"  {m.name or i}: {int(sel.sum())} px, mean direct {np.round(d, 4).tolist()}, "
                  f"mean indirect {np.round(ind, 4).tolist()}")
        else:
            print(f"  {m.name or i}: no measured pixels")
    black = int(scan.valid().sum() - rendered.sum())
    if black:
        print(f"  {black} measured pixels have no material (or no normal) and render black")
    compared = np.zeros((h, w), dtype=bool)
    compared[pv[rendered, 0], pv[rendered, 1]] = True
    print("  " + _figures(preview_metrics(scan, total, codes, compared)))
    return 0


def _figures(m: dict) -> str:
    return (f"photo vs render over {m['pixels']} pixels: RMSE {m['rmse_linear']:.4g} linear ({m['rmse_codes']:.2f} "
            f"codes), max {m['max_linear']:.4g} linear ({m['max_codes']:.0f} codes)")


def _run_preview(args: argparse.Namespace, scan, light) -> int:
    """``--preview``: core.pipelines.preview.preview_frames, the workstation's procedure, frame by frame."""
    regions = material_regions(args.material, scan.shape)
    samples = min(PREVIEW_SAMPLES, int(args.samples))
    last = None
    for frame in preview_frames(scan, regions, light, bounces=args.bounces, samples=samples,
                                max_samples=args.samples, seed=args.seed):
        m = frame.metrics
        print(f"frame {m['samples']} samples/receiver, {m['receivers']} receivers, {m['seconds']:.2f} s: "
              + _figures(m), flush=True)
        last = frame
    write_png(args.output, last.codes)
    if args.linear_out:
        atomic_write_bytes(args.linear_out, npy_bytes(last.total.astype(np.float32)))
    h, w = scan.shape
    print(f"rendered {args.output}: {w}x{h} px, {int(last.rendered.sum())} pixels shaded, preview renderer, "
          f"{args.bounces} bounce(s), {last.metrics['samples']} samples per receiver")
    return 0
