"""``reflectlab report``: the measurement report (HTML page, PDF, JSON) of fitted materials."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import FormatError
from ..render.preview_settings import PREVIEW_BOUNCES, PREVIEW_SAMPLES
from .terminal import TerminalProgress


def register(sub) -> None:
    p = sub.add_parser(
        "report",
        help="write the measurement report (one HTML page, a PDF, report.json) of fitted materials",
        description="A report to file in a lab notebook: the materials with their uncertainties (and budget), "
        "the calibration used (P, L(r) with its curve, age, digitizer), the pixel class map, the fit plots, the "
        "photo against a render of the fitted materials, and the provenance (SHA-256 of every input, software "
        "versions, this command line). From a saved session (--session) or from files (--scan, --material "
        "MATERIAL.json:MASK.png, --light). Contents: docs/formats.md, 'Measurement report'.",
    )
    src = p.add_argument_group("from a saved session")
    src.add_argument("--session", metavar="SESSION", help="session folder or .zip saved by the workstation")
    src.add_argument("--scan-name", metavar="NAME",
                     help="the session's scan to report (default: the one with the most fitted regions)")
    files = p.add_argument_group("from files")
    files.add_argument("--scan", metavar="SCAN", help="scan folder the materials were fitted on")
    files.add_argument("--material", action="append", default=[], metavar="MATERIAL.json[:MASK.png]",
                       help="a material file written by 'reflectlab fit', with the region mask it was fitted on "
                       "(repeatable); with the scan, the mask and --light the fit plots are drawn (the fit is "
                       "re-run with the settings the file records). A materials.json of several regions is given "
                       "without a mask (its class maps mark the regions)")
    p.add_argument("--light", metavar="LIGHT.json",
                   help="calibration file (shows its age, digitizer, lamp and the L(r) samples) or light file; "
                   "with --session, a calibration file adds those facts to the session's light")
    p.add_argument("--render", metavar="RENDER.npy",
                   help="a render to compare with the photo: 'reflectlab render ... --linear-out RENDER.npy' "
                   "(default: the session's preview, else a render made for the report)")
    p.add_argument("--render-samples", type=int, default=PREVIEW_SAMPLES, metavar="S",
                   help="directions per receiver of the render made for the report (the workstation's preview "
                   f"renderer, one frame; default {PREVIEW_SAMPLES}; 0: no render)")
    p.add_argument("--bounces", type=int, default=PREVIEW_BOUNCES, metavar="N",
                   help=f"interreflection bounces of the render made for the report (default {PREVIEW_BOUNCES})")
    p.add_argument("--no-pdf", action="store_true", help="write the HTML page only (no report.pdf)")
    p.add_argument("--title", default="", help="the report's title (default: the material names and the scan)")
    p.add_argument("-o", "--output", required=True, metavar="FOLDER", help="folder to write the report into")
    p.set_defaults(func=run)


def _split_spec(spec: str):
    """``MATERIAL.json[:MASK.png]`` -> (material path, mask path or None)."""
    cut = spec.lower().find(".json:")
    if cut < 0:
        return spec, None
    return spec[:cut + 5], spec[cut + 6:]


def inputs_from_args(args: argparse.Namespace):
    """The :class:`~reflectlab.core.io.export.report.ReportInputs` the arguments describe."""
    from ..io.export.provenance import command_line
    from ..io.export.report import inputs_from_files

    invocation = command_line(getattr(args, "command_line", None))
    if args.render_samples < 0:
        raise FormatError(f"--render-samples must be 0 or more, found {args.render_samples}")
    if args.bounces < 0:
        raise FormatError(f"--bounces must be 0 or more, found {args.bounces}")
    if args.session:
        if args.scan or args.material:
            raise FormatError("--session reports the session's own scans and fits: leave out --scan and --material "
                              "(or report files without --session)")
        return _session_inputs(args, invocation)
    if args.scan_name:
        raise FormatError("--scan-name chooses a scan of a session: use it with --session")
    if not args.material:
        raise FormatError("nothing to report: give --session SESSION, or --material MATERIAL.json[:MASK.png] "
                          "(with --scan SCAN and --light LIGHT.json for the fit plots and the render)")
    regions = [("", *_split_spec(spec)) for spec in args.material]
    return inputs_from_files(regions, scan=args.scan, light=args.light, render=args.render,
                             render_samples=args.render_samples, render_bounces=args.bounces,
                             invocation=invocation, title=args.title)


def _session_inputs(args, invocation: str):
    from ..model.calibration import CALIBRATION_FORMAT, load_calibration
    from ..io.export.report import inputs_from_session
    from ..io.jsonio import read_json
    from ..io.scan_io import load_npy
    from ..model.session import Session

    session = Session.load(args.session)
    calibration = None
    if args.light:
        doc = read_json(args.light, "calibration file")
        if not (isinstance(doc, dict) and doc.get("format") == CALIBRATION_FORMAT):
            raise FormatError(f"{args.light} is not a calibration file: with --session the light is the session's "
                              "own; --light adds a calibration file's facts (age, digitizer, L(r) samples)")
        calibration = load_calibration(args.light)
    inputs = inputs_from_session(session, args.scan_name, calibration=calibration, calibration_path=args.light,
                                 invocation=invocation, render_samples=args.render_samples)
    inputs.render_bounces = args.bounces
    inputs.title = args.title
    if args.render:
        render = load_npy(args.render, "render")
        if render.shape != inputs.scan.shape + (3,):
            raise FormatError(f"the render {args.render} has shape {render.shape}; it must be the scan's "
                              f"H x W x 3 ({inputs.scan.shape[0]} x {inputs.scan.shape[1]} x 3)")
        inputs.render_linear, inputs.render_origin = render, f"given ({Path(args.render).name})"
        inputs.inputs.append(("render", args.render))
    return inputs


def run(args: argparse.Namespace) -> int:
    from ..pipelines.report import write_report

    inputs = inputs_from_args(args)
    with TerminalProgress("report") as bar:
        result = write_report(args.output, inputs, formats=("html",) if args.no_pdf else ("html", "pdf"),
                              progress=bar)
    print_summary(result)
    return 0


def print_summary(result) -> None:
    """What was written, and what the report could not show (so a user sees it without opening the page)."""
    doc = result.document
    for m in doc["materials"]:
        if not m["plots"]:
            print(f"note: no fit plots for {m['name']}: " + (m.get("plots_note") or "give the scan, its region mask "
                                                              "(MATERIAL.json:MASK.png) and --light"))
    if doc["comparison"].get("omitted"):
        print(f"note: no photo vs render: {doc['comparison']['omitted']}")
    for w in (doc.get("warnings") or []) + ((doc.get("calibration") or {}).get("warnings") or []):
        print(f"warning: {w}")
    names = [result.files[k] for k in ("html", "pdf", "json", "classes_csv") if result.files.get(k)]
    print(f"wrote {result.folder}/: " + ", ".join(names) + f" and {len(result.files['figures'])} figures")
