"""``reflectlab fit``: reflectance Rd, Rs, n of a uniform region of a scan (METHOD §5)."""
from __future__ import annotations

import argparse

import numpy as np

from ..imageio import read_mask
from ..light_model import load_light
from ..reflectance import FitSettings, class_map_path, fit_reflectance, save_fit
from ..scan_io import load_scan
from .terminal import TerminalProgress


def register(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit the reflectance (Rd, Rs, n) of a region of uniform reflectance",
        description="Separate diffuse-only and highlight pixels by beta_t, drop pixels affected by interreflection "
        "(deviation from the cosine curve), and fit Rd, n and Rs of eq. (1). Writes material.json and, beside "
        "it, the per-pixel class map (material.classes.png: 0 outside, 1 diffuse-only, 2 highlight, "
        "3 interreflection, 4 saturated, 5 unusable).",
    )
    p.add_argument("scan", metavar="SCAN", help="scan folder")
    p.add_argument("--region", required=True, metavar="MASK.png", help="mask of the region (same size as the scan)")
    p.add_argument("--light", required=True, metavar="LIGHT.json", help="light file with position and attenuation")
    p.add_argument("--beta-threshold", type=float, default=20.0, metavar="DEG",
                   help="beta_t: pixels with beta <= DEG hold highlight (default 20)")
    p.add_argument("--no-interreflection-detection", action="store_true",
                   help="use every unsaturated diffuse-only pixel (the paper's 'without detection')")
    p.add_argument("--estimator", choices=("default", "paper"), default="default",
                   help="default: least squares (Rd) and a joint fit of Rs and n; paper: eqs. (2)-(6) exactly")
    p.add_argument("--name", default="", help="material name to record")
    p.add_argument("-o", "--output", required=True, metavar="material.json", help="material file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    light = load_light(args.light)
    light.require_attenuation(args.light)
    scan = load_scan(args.scan)
    region = read_mask(args.region, scan.shape, "region mask")
    settings = FitSettings(beta_threshold_deg=args.beta_threshold, estimator=args.estimator,
                           interreflection_detection=not args.no_interreflection_detection)
    with TerminalProgress("fit") as bar:
        fit = fit_reflectance(scan, region, light, settings, progress=bar)
    save_fit(fit, args.output, name=args.name)
    c = fit.counts
    print(f"region {c['region']} px: {c['diffuse_only']} diffuse-only, {c['highlight']} highlight, "
          f"{c['interreflection']} interreflection, {c['saturated']} saturated, {c['unusable']} unusable "
          f"(used: {c['diffuse_used']} diffuse, {c['highlight_used']} highlight)")
    print(f"{'':3} {'Rd':>16} {'Rs':>16}")
    for k, ch in enumerate("RGB"):
        print(f"{ch:3} {fit.Rd[k]:8.4f} ±{fit.Rd_sigma[k]:6.4f} {fit.Rs[k]:8.4f} ±{fit.Rs_sigma[k]:6.4f}")
    n_unc = f" ±{fit.n_sigma:.1f}" if fit.n_sigma == fit.n_sigma else ""
    print(f"n = {fit.n:.1f}{n_unc}   (estimator {args.estimator}, beta_t {args.beta_threshold:g} deg, "
          f"interreflection detection {'off' if args.no_interreflection_detection else 'on'})")
    print(f"cosine-fit RMS {', '.join(f'{100 * x:.2f}%' for x in fit.residuals['cosine_fit_rms_relative'])} of Rd")
    share = fit.residuals.get("lobe_share_at_beta_t")
    if share is not None and np.all(np.isfinite(share)) and np.max(share) > 0.05:
        # The paper's separation assumes no highlight beyond beta_t; the default
        # estimator subtracts the tail, the paper's formulas cannot.
        print(f"note: the highlight still holds {100 * np.max(share):.0f}% of the diffuse signal at beta_t = "
              f"{args.beta_threshold:g} deg (a broad lobe, n = {fit.n:.0f}); consider a larger --beta-threshold")
    print(f"wrote {args.output} and {class_map_path(args.output).name}")
    return 0
