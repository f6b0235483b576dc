"""``reflectlab calibrate`` and ``reflectlab calibration-info``: the light calibration file, headless.

``calibrate`` runs the whole light calibration from scan folders through
:func:`reflectlab.core.pipelines.calibrate.calibrate` (the procedure the
calibration wizard runs page by page): the cylinders are found and fitted without
masks, the light position is estimated, the working range of r is taken from the
cylinder scan, the plate scans' coverage of it is checked, the attenuation is
fitted, and the calibration file (``reflectlab.calibration`` v1) is written.

``calibration-info`` prints a calibration file's summary and its warnings (age,
another digitizer).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..model.calibration import calibration_warnings, load_calibration
from ..pipelines.calibrate import calibrate, scan_placement
from ..model.camera import load_camera_calibration
from ..io.scan_io import load_scan
from .cmd_light_position import weak_direction_note
from .terminal import TerminalProgress


def register(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate the light (position and attenuation) from a cylinder scan and white-plate scans",
        description="Calibrate the lamp in one go: find the three (or more) cylinders in the cylinder scan (no "
        "masks needed), locate the light, check that the plate scans cover the distances from the lamp at which "
        "objects sit (the working range, from the cylinder scan), fit the attenuation kq, kl, kc per channel "
        "and write the calibration file that later sessions load.",
    )
    p.add_argument("--cylinders", required=True, metavar="SCAN_FOLDER",
                   help="scan folder of three or more glossy cylinders with non-parallel axes, standing apart")
    p.add_argument("--plate", action="append", required=True, metavar="SCAN",
                   help="scan folder of the white plate; give one per distance from the lamp (three or more)")
    p.add_argument("--lamp", default="", metavar="TEXT", help="what the lamp is (type, bulb, notes)")
    p.add_argument("--method", choices=("streak", "paper"), default="streak",
                   help="light-position method: streak (default, whole streaks) or paper (three planes)")
    p.add_argument("--beta-threshold", type=float, default=None, metavar="DEG",
                   help="exclude plate pixels with beta <= DEG untested (the paper's separation); default: test each "
                   "plate scan for a specular lobe and exclude only where one is detected")
    p.add_argument("--allow-partial-coverage", action="store_true",
                   help="write the calibration even if the plate scans leave part of the working range uncovered")
    p.add_argument("--camera", metavar="camera.json",
                   help="camera calibration (reflectlab calibrate-camera): the cylinder and plate scans are linearised "
                   "through it (unless they carry their own) and it is kept in the calibration file, from which later "
                   "fits reuse it")
    p.add_argument("-o", "--output", required=True, metavar="CALIBRATION.json", help="calibration file to write")
    p.set_defaults(func=run)

    q = sub.add_parser(
        "calibration-info",
        help="print a calibration file's summary and warnings (age, another digitizer)",
        description="Print what a calibration file holds (P, kq, kl, kc with uncertainties, residuals, date, lamp, "
        "digitizer) and warn when it is old or was made with another digitizer.",
    )
    q.add_argument("file", metavar="FILE", help="calibration file")
    q.add_argument("--digitizer-serial", metavar="S", help="serial number of the connected digitizer")
    q.add_argument("--digitizer-model", metavar="M", help="model of the connected digitizer")
    q.add_argument("--digitizer-firmware", metavar="F", help="firmware of the connected digitizer")
    q.add_argument("--max-age-days", type=float, default=30.0, metavar="DAYS",
                   help="warn when the calibration is older (default 30)")
    q.set_defaults(func=run_info)


def run(args: argparse.Namespace) -> int:
    cyl_scan = load_scan(args.cylinders)
    plates = [load_scan(p) for p in args.plate]
    camera = load_camera_calibration(args.camera) if args.camera else None
    placements = [scan_placement(args.cylinders, cyl_scan)] + [scan_placement(p, s) for p, s in zip(args.plate, plates)]
    with TerminalProgress("calibrate") as bar:
        cal, steps = calibrate(cyl_scan, plates, cylinder_name=str(args.cylinders),
                               plate_names=[str(p) for p in args.plate], placements=placements, method=args.method,
                               beta_t_deg=args.beta_threshold, allow_partial_coverage=args.allow_partial_coverage,
                               lamp=args.lamp, camera=camera, camera_source=args.camera or "", progress=bar)
    for note in steps.notes:
        print(note)
    cal.save(args.output)
    segs = steps.cylinders.segmentation
    print(f"found {len(segs)} cylinders: " + "; ".join(
        f"{s.name} {s.pixel_count} pixels, radius {s.fit.radius_mm:.2f} mm, fit RMS {s.fit.rms_residual_mm:.3f} mm"
        for s in segs))
    for s in segs.skipped:
        print(f"  skipped a {s.pixel_count}-pixel surface at pixel ({s.centroid_uv[0]:.0f}, {s.centroid_uv[1]:.0f}): "
              f"{s.reason}")
    for line in cal.summary_lines():
        print(line)
    lp = steps.light_result
    note = weak_direction_note(lp.covariance_mm2, lp.position_mm, cyl_scan.viewpoint_mm)
    if note:
        print(note)
    if not steps.coverage.complete:
        print(f"warning: {steps.coverage.advice}")
    print(f"wrote {args.output}")
    return 0


def run_info(args: argparse.Namespace) -> int:
    cal = load_calibration(args.file)
    for line in cal.summary_lines():
        print(line)
    given = {"model": args.digitizer_model or "", "serial_number": args.digitizer_serial or "",
             "firmware": args.digitizer_firmware or ""}
    device = given if any(given.values()) else None
    warnings = calibration_warnings(cal, digitizer=device, max_age_days=args.max_age_days)
    for w in warnings:
        print(f"warning: {w}")
    if not warnings:
        print("no warnings" + (" (digitizer not compared: give --digitizer-serial)" if device is None else ""))
    return 0
