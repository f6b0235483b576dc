"""``reflectlab fit``: reflectance Rd, Rs, n of a uniform region of a scan (METHOD §5).

With one ``--region`` and no ``--compensate`` the fit writes ``material.json``
and its class map, exactly as always.  With several ``--region`` masks, or with
``--compensate`` (interreflection compensation, METHOD §8, see
:mod:`reflectlab.core.method.compensation`), ``-o`` names a ``materials.json``
(format ``reflectlab.materials``: one material per region, in the order of the
masks, named by the masks' file stems; a class map per region and, with
``--compensate``, the per-pixel interreflection estimate beside it).
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from pathlib import Path

from ..method.compensation import CompensationSettings
from ..errors import FitError
from ..io.imageio import read_mask
from ..model.camera import camera_of_light_file, linearise_scan
from ..model.light_file import load_light
from ..model.material import load_material
from ..model.plausibility import REFERENCE_NOTE
from ..pipelines.measure import RegionInput, measure
from ..model.fit_result import FitSettings, class_map_path
from ..io.scan_io import load_scan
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
    p.add_argument("--region", required=True, action="append", metavar="MASK.png",
                   help="mask of a region of uniform reflectance (same size as the scan); repeat for several "
                   "regions (then -o writes materials.json, one material per region)")
    p.add_argument("--light", required=True, metavar="LIGHT.json", help="light file with position and attenuation")
    p.add_argument("--beta-threshold", type=float, default=20.0, metavar="DEG",
                   help="beta_t: pixels with beta <= DEG hold highlight (default 20)")
    p.add_argument("--no-interreflection-detection", action="store_true",
                   help="use every unsaturated diffuse-only pixel (the paper's 'without detection')")
    p.add_argument("--estimator", choices=("default", "paper"), default="default",
                   help="default: least squares (Rd) and a joint fit of Rs and n; paper: eqs. (2)-(6) exactly")
    p.add_argument("--saturated", choices=("censored", "drop"), default="censored",
                   help="saturated highlight pixels: censored observations, the truth at least the clip level "
                   "(default), or dropped (before issue 16; the paper's estimator always drops them)")
    p.add_argument("--name", default="", help="material name to record (one region; several are named by "
                   "their mask files)")
    p.add_argument("--matte", action="append", default=[], metavar="MASK.png",
                   help="a --region that shows no highlight: fit Rd only (Rs = 0); repeatable")
    p.add_argument("--compensate", action="store_true",
                   help="interreflection compensation: render the interreflected light from the fitted materials on "
                   "the scan's mesh, subtract it, refit, until the parameters settle (METHOD section 8)")
    p.add_argument("--bounces", type=int, default=3, metavar="N", help="orders of interreflection to render, 1-3 "
                   "(default 3; with --compensate)")
    p.add_argument("--samples", type=int, default=128, metavar="S",
                   help="directions per receiver of the interreflection render (default 128; with --compensate)")
    p.add_argument("--tolerance", type=float, default=1e-4, metavar="T",
                   help="stop when no parameter changes by more than T relative (default 1e-4; with --compensate)")
    p.add_argument("--max-iterations", type=int, default=10, metavar="K", help="most compensated refits (default 10)")
    p.add_argument("--detection-iterations", type=int, default=0, metavar="K",
                   help="with --compensate, also run the interreflection detection on the compensated scan in the "
                   "first K iterations (default 0: before compensation only); for regions lit by surfaces the "
                   "digitizer did not see, e.g. in the crevice between touching objects")
    p.add_argument("--full-budget", action=argparse.BooleanOptionalAction, default=True,
                   help="with --compensate, also measure the normals' bootstrap and the light position and L(r) "
                   "propagation on the compensated fits (the default; about 20 refits per region, seconds against "
                   "the loop's minutes); --no-full-budget leaves the statistical, render-noise, surroundings and "
                   "unmodelled-light terms only")
    p.add_argument("--surroundings", default="fitted", metavar="fitted|none|MATERIAL.json",
                   help="material of the surfaces outside the regions that light them: fitted from their pixels "
                   "(default), none (they reflect nothing), or a material file stating it")
    p.add_argument("-o", "--output", required=True, metavar="material.json", help="material file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    light = load_light(args.light)
    light.require_attenuation(args.light)
    scan = load_scan(args.scan)
    # a calibration file made with a camera calibration linearises a scan that carries none of its own
    note = linearise_scan(scan, camera_of_light_file(args.light), args.light)
    if note:
        print(note)
    settings = FitSettings(beta_threshold_deg=args.beta_threshold, estimator=args.estimator,
                           interreflection_detection=not args.no_interreflection_detection,
                           saturated=args.saturated)
    if len(args.region) > 1 or args.compensate or args.matte:
        return _run_regions(args, scan, light, settings)
    region = read_mask(args.region[0], scan.shape, "region mask")
    with TerminalProgress("fit") as bar:
        m = measure(scan, [RegionInput(args.name or Path(args.region[0]).stem, region, settings,
                                       Path(args.region[0]).name)], light, progress=bar)
    m.save(args.output, single=True, name=args.name)
    fit = m.regions[0].fit
    c = fit.counts
    print(f"region {c['region']} px: {c['diffuse_only']} diffuse-only, {c['highlight']} highlight, "
          f"{c['interreflection']} interreflection, {c['saturated']} saturated, {c['unusable']} unusable "
          f"(used: {c['diffuse_used']} diffuse, {c['highlight_used']} highlight"
          + (f", {fit.residuals['censored_channels']} saturated highlight channels as censored"
             if fit.residuals.get("censored_channels") else "") + ")")
    setup = (f"estimator {args.estimator}, beta_t {args.beta_threshold:g} deg, "
             f"interreflection detection {'off' if args.no_interreflection_detection else 'on'}")
    if not fit.lobe_determined:
        print(f"{'':3} {'Rd':>16}")
        for k, ch in enumerate("RGB"):
            print(f"{ch:3} {fit.Rd[k]:8.4f} ±{fit.Rd_sigma[k]:6.4f}")
        print(f"Rs, n: undetermined ({setup}): {fit.undetermined['reason']}")
        print("  Rd comes from the diffuse-only pixels (beta > beta_t); the material file records Rs = 0, n = 1 "
              "(no lobe) and lists Rs and n under \"undetermined\"")
    else:
        print(f"{'':3} {'Rd':>16} {'Rs':>16}")
        for k, ch in enumerate("RGB"):
            print(f"{ch:3} {fit.Rd[k]:8.4f} ±{fit.Rd_sigma[k]:6.4f} {fit.Rs[k]:8.4f} ±{fit.Rs_sigma[k]:6.4f}")
        n_unc = f" ±{fit.n_sigma:.1f}" if fit.n_sigma == fit.n_sigma else ""
        print(f"n = {fit.n:.1f}{n_unc}   ({setup})")
    print(f"cosine-fit RMS {', '.join(f'{100 * x:.2f}%' for x in fit.residuals['cosine_fit_rms_relative'])} of Rd")
    pl = fit.to_dict()["plausibility"]
    print(f"reference: {pl['reference']}")
    if fit.residuals.get("paper_bins", {}).get("n_unstable"):
        pb = fit.residuals["paper_bins"]
        print(f"warning: the paper's n is unstable: two halves of the highlight pixels give n = "
              f"{', '.join(f'{x:.0f}' for x in pb.get('n_split_half', []))} ({pb['bins']} beta bins); prefer the "
              "default estimator's n")
    for w in pl["warnings"]:
        print(f"warning: {w}")
    if fit.budget is not None:
        print(budget_text(fit))
    share = fit.residuals.get("lobe_share_at_beta_t")
    if share is not None and np.all(np.isfinite(share)) and np.max(share) > 0.05:
        # The paper's separation assumes no highlight beyond beta_t; the default
        # estimator subtracts the tail, the paper's formulas cannot.
        print(f"note: the highlight still holds {100 * np.max(share):.0f}% of the diffuse signal at beta_t = "
              f"{args.beta_threshold:g} deg (a broad lobe, n = {fit.n:.0f}); consider a larger --beta-threshold")
    print(f"wrote {args.output} and {class_map_path(args.output).name}")
    return 0


def budget_text(fit, indent: str = "") -> str:
    """The fit's uncertainty budget for the terminal: per source, combined, k=2 interval, dominant source.

    ``fit`` is a ReflectanceFit with a budget (a plain fit's, or a compensated region's, which
    :func:`~reflectlab.core.method.compensation.fit_regions` attaches to ``RegionResult.fit``); every
    line starts with ``indent`` (a region's block in a multi-region fit).  Empty without a budget.
    """
    b = fit.budget
    if b is None:
        return ""
    names = ("Rd", "Rs", "n") if getattr(fit.settings, "highlight", True) else ("Rd",)
    out = ["uncertainty budget (1 sigma per source; combined; k=2 interval):"]
    out += ["  " + line for line in b.lines({"Rd": fit.Rd, "Rs": fit.Rs, "n": fit.n}, parameters=names)]
    for name, corr in b.corrections.items():
        for what, amount in corr.items():
            out.append(f"  correction applied to {name} ({what.replace('_', ' ')}): "
                       + ", ".join(f"{x:+.3g}" for x in np.atleast_1d(amount)))
    if "n" in b and "n" in names:
        top = b.dominant("n")
        if top == "interreflection":
            out.append("note: n and Rs are limited by interreflection in the highlight (light from neighbouring "
                       "surfaces); --compensate removes it")
    return "\n".join(indent + line for line in out)


def _run_regions(args: argparse.Namespace, scan, light, settings: FitSettings) -> int:
    """Several regions and/or interreflection compensation: one materials.json."""
    unknown = [m for m in args.matte if m not in args.region]
    if unknown:
        raise FitError(f"--matte {unknown[0]} is not one of the --region masks: name the same file with --region too")
    names = [Path(r).stem for r in args.region]
    if len(set(names)) != len(names):
        raise FitError(f"two --region masks have the same file name ({', '.join(names)}): the materials are named "
                       "by their mask files, so give each region its own name")
    if args.compensate and not 1 <= args.bounces <= 3:
        raise FitError(f"--bounces must be 1, 2 or 3, got {args.bounces}")
    if args.surroundings in ("fitted", "none"):
        surroundings = args.surroundings
    else:
        surroundings = load_material(args.surroundings)
        surroundings.name = surroundings.name or Path(args.surroundings).stem
    inputs = [RegionInput(name, read_mask(r, scan.shape, f"region mask {r}"),
                          replace(settings, highlight=r not in args.matte), Path(r).name)
              for name, r in zip(names, args.region)]
    cs = CompensationSettings(bounces=args.bounces, samples=args.samples, tolerance=args.tolerance,
                              max_iterations=args.max_iterations, surroundings=surroundings,
                              detection_iterations=max(args.detection_iterations, 0),
                              full_budget=bool(getattr(args, "full_budget", True)))
    with TerminalProgress("fit") as bar:
        m = measure(scan, inputs, light, compensate=args.compensate, compensation=cs, progress=bar)
    m.save(args.output, single=False)
    res = m.result
    for r in res.regions:
        f, c = r.fit, r.fit.counts
        for w in f.to_dict()["plausibility"]["warnings"]:
            print(f"warning: {r.name}: {w}")
        print(f"{r.name}: region {c['region']} px, {c['diffuse_used']} diffuse and {c['highlight_used']} highlight used, "
              f"{c['interreflection']} interreflection (before compensation {r.initial.counts['interreflection']})")
        if r.name not in [Path(m).stem for m in args.matte] and not f.lobe_determined:
            print(f"  Rd [{', '.join(f'{x:.4f}' for x in f.Rd)}]  Rs, n undetermined: {f.undetermined['reason']}")
        else:
            print(f"  Rd [{', '.join(f'{x:.4f}' for x in f.Rd)}]  Rs [{', '.join(f'{x:.4f}' for x in f.Rs)}]  "
                  f"n {'matte' if r.name in [Path(m).stem for m in args.matte] else f'{f.n:.1f}'}")
        if res.compensated:
            print(f"  before compensation Rd [{', '.join(f'{x:.4f}' for x in r.initial.Rd)}]; modelled "
                  f"interreflection {', '.join(f'{100 * x:.2f}%' for x in r.mean_relative)} of the signal, remaining "
                  f"excess {', '.join(f'{100 * x:+.2f}%' for x in r.remaining_excess_relative)}")
        if f.budget is not None:
            print(budget_text(f, indent="  "))
    if res.compensated:
        sur = res.surroundings
        mats = "; ".join(f"{m['name']} Rd [{', '.join(f'{x:.3f}' for x in m['Rd'])}] ({m['pixels']} px)"
                         for m in sur["materials"])
        print(f"surroundings ({sur['pixels']} px): {sur['source']}{': ' + mats if mats else ''}")
        print(f"compensation: {res.status()}; change per iteration "
              f"{', '.join(f'{c:.2g}' for c in res.changes)}, {res.seconds:.1f} s")
        if not res.converged:
            print(f"note: the compensation did not converge ({res.stop_reason}); the last materials are written. "
                  "Raise --max-iterations or --samples")
        for r in res.regions:
            for flag in r.flags:
                print(f"warning: {flag}")
    print(f"reference: {REFERENCE_NOTE}")
    print(f"wrote {args.output}")
    return 0
