"""``reflectlab scan``: acquire one scan from a digitizer into a scan folder (or finish a cut-off one).

The procedure is :func:`reflectlab.core.pipelines.acquire.acquire_into`; this
module only turns the command line into a digitizer (:func:`open_from_args`)
and prints what happened (:func:`print_acquired`).
"""
from __future__ import annotations

import argparse
import sys

from ..digitizer.backend import Digitizer, open_digitizer, plugin_errors
from ..digitizer.errors import LinkError
from ..digitizer.discovery import find_port, parse_usb_id
from ..errors import Cancelled, FormatError
from ..pipelines.acquire import acquire_into
from ..model.camera import load_camera_calibration
from .terminal import TerminalProgress

#: The serial backend's options and their defaults (None on the command line: not given).
SERIAL_DEFAULTS = {"baud": 921600, "timeout": 0.5, "retries": 3, "reconnect": 10.0, "scan_timeout": 600.0,
                   "max_scan_mb": 256.0}


def register(sub) -> None:
    p = sub.add_parser(
        "scan",
        help="acquire one scan from the digitizer",
        description="Connect to the digitizer, apply settings, scan, and fetch the scan (point grid and colour "
        "image) into a scan folder. With the serial backend (the default) ADDRESS is any pyserial URL: a device "
        "path (/dev/ttyUSB0), the pty path that 'reflectlab digitizer-sim --pty' prints, socket://HOST:PORT, or "
        "fault://URL#SPEC for testing; other backends name their devices their own way ('reflectlab ports "
        "--backend NAME' lists them). A scan cut off by a lost link is kept in SCAN_DIR.partial; the same "
        "command with --resume finishes it, fetching only what is missing.",
    )
    add_device_arguments(p)
    p.add_argument("--setting", action="append", default=[], metavar="NAME=VALUE",
                   help="device setting, repeatable: laser_power=0..100, focus_distance_mm=500..2500, "
                   "exposure=0.0625..16, gain=1..8, scan_mode=fine|fast (the serial and virtual backends'; a plug-in "
                   "names its own)")
    p.add_argument("--resume", action="store_true",
                   help="finish the scan cut off by a lost link, kept in SCAN_DIR.partial by an earlier run "
                   "(only the missing bytes are fetched; the device must still hold that scan)")
    p.add_argument("--bracket", type=int, default=None, metavar="K",
                   help="multi-exposure (HDR) scan: up to K scans (2..8, 3-5 usual) at exposures chosen from the "
                   "first one's histogram (shorter until nothing clips, or longer for the dark parts), merged into "
                   "one float32 linear scan with per-pixel noise (docs/formats.md); any backend with an exposure "
                   "setting; not with --resume")
    p.add_argument("--camera", metavar="camera.json",
                   help="camera calibration (reflectlab calibrate-camera, or a calibration file with one) recorded in "
                   "the scan's manifest: the codes stay raw, the calibration linearises them")
    p.add_argument("-o", "--output", required=True, metavar="SCAN_DIR", help="scan folder to write")
    p.set_defaults(func=run)


def add_device_arguments(p: argparse.ArgumentParser) -> None:
    """Which digitizer, and the serial link's options (shared with commands that scan)."""
    p.add_argument("--backend", default="serial", metavar="NAME",
                   help="digitizer backend: serial (default), virtual, or an installed plug-in "
                   "('reflectlab ports --backends' lists them)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", "--device", dest="port", metavar="ADDRESS",
                       help="the device: for serial a port or pyserial URL; for virtual a scene name")
    where.add_argument("--usb", metavar="VVVV:PPPP[/SERIAL]",
                       help="serial backend: find the port by USB id and serial number")
    link = p.add_argument_group("serial backend")
    link.add_argument("--baud", type=int, help="line rate (default 921600)")
    link.add_argument("--timeout", type=float, metavar="S", help="reply timeout per attempt (default 0.5 s)")
    link.add_argument("--retries", type=int, help="extra attempts per request (default 3)")
    link.add_argument("--reconnect", type=float, metavar="S",
                      help="how long to wait for an unplugged device to come back during a transfer (default 10 s; "
                      "0: give up at once and keep the scan for --resume)")
    link.add_argument("--scan-timeout", type=float, metavar="S",
                      help="longest wait for the device to finish scanning (default 600 s)")
    link.add_argument("--max-scan-mb", type=float, metavar="MB",
                      help="largest scan the device may announce, MiB (default 256; a device claiming more is "
                      "refused before anything is allocated)")
    link.add_argument("--no-compression", action="store_true",
                      help="fetch the raw payload even from a device that serves the compressed stream")
    virt = p.add_argument_group("virtual backend")
    virt.add_argument("--scene-dir", metavar="DIR", help="a folder of further scene files placeable by name")


def parse_settings(items) -> dict:
    """``["exposure=2", "scan_mode=fast"]`` -> ``{"exposure": "2", "scan_mode": "fast"}``."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise FormatError(f"--setting must be NAME=VALUE (e.g. exposure=2), got {item!r}")
        out[name.strip()] = value.strip()
    return out


def open_from_args(args: argparse.Namespace) -> Digitizer:
    """The (not yet connected) digitizer the command line names; FormatError for options that do not fit."""
    given = {k: getattr(args, k) for k in SERIAL_DEFAULTS if getattr(args, k, None) is not None}
    if args.backend != "serial":
        misplaced = [f"--{k.replace('_', '-')}" for k in given] + (["--usb"] if args.usb else []) + (
            ["--no-compression"] if args.no_compression else [])
        if misplaced:
            raise FormatError(f"{', '.join(misplaced)} apply to the serial backend, not {args.backend!r}")
        options = {"scene_dir": args.scene_dir} if args.backend == "virtual" and args.scene_dir else {}
        if args.scene_dir and args.backend != "virtual":
            raise FormatError(f"--scene-dir applies to the virtual backend, not {args.backend!r}")
        return open_digitizer(args.backend, args.port, **options)
    if args.scene_dir:
        raise FormatError("--scene-dir applies to the virtual backend (--backend virtual)")
    o = {**SERIAL_DEFAULTS, **given}
    if o["timeout"] <= 0 or o["retries"] < 0 or o["baud"] <= 0 or o["reconnect"] < 0:
        raise FormatError("--timeout and --baud must be positive, --retries and --reconnect 0 or more")
    if not (0 < o["scan_timeout"] < float("inf")) or not (0 < o["max_scan_mb"] <= 4096):
        raise FormatError("--scan-timeout must be positive and --max-scan-mb in (0, 4096]")
    port = args.port
    if args.usb:
        ident, _, serial_number = args.usb.partition("/")
        vid, pid = parse_usb_id(ident)
        port = find_port(vid, pid, serial_number or None)
    return open_digitizer("serial", port, baudrate=o["baud"], timeout_s=o["timeout"], retries=o["retries"],
                          reconnect_timeout_s=o["reconnect"], scan_timeout_s=o["scan_timeout"],
                          max_scan_bytes=int(o["max_scan_mb"] * (1 << 20)), compress=not args.no_compression)


def run(args: argparse.Namespace) -> int:
    settings = parse_settings(args.setting)
    if args.bracket is not None and not 2 <= args.bracket <= 8:
        raise FormatError(f"--bracket must be 2..8 scans (3-5 is usual), got {args.bracket}")
    camera = load_camera_calibration(args.camera) if args.camera else None  # refused before the digitizer is woken
    digitizer = open_from_args(args)
    try:
        with TerminalProgress("scan") as bar:
            done = acquire_into(digitizer, args.output, settings, resume_partial=args.resume,
                                bracket=args.bracket, camera=camera, camera_source=args.camera or "", progress=bar)
    except (KeyboardInterrupt, Cancelled) as exc:
        kept = getattr(exc, "partial_path", None)
        if kept is not None:
            print(f"\nreflectlab: the scan so far is kept in {kept}; the same command with --resume finishes it",
                  file=sys.stderr)
        raise
    finally:
        _close(digitizer)
    print_acquired(done, baud=getattr(args, "baud", None) or SERIAL_DEFAULTS["baud"])
    if done.note:
        print(done.note)
    if done.bracket is not None:
        print_bracket(done)
    return 0


def print_bracket(done) -> None:
    """The exposures of a multi-exposure scan, why they were chosen, and the merge's noise model."""
    scans, plan = done.bracket
    rep = done.scan.meta.extra["hdr"]
    print(f"  bracket: {len(scans)} exposures {', '.join(f'{s.meta.exposure:g}' for s in scans)} "
          f"(planned {', '.join(f'{e:g}' for e in plan.exposures)}: {plan.reason})")
    noise = rep["noise"]
    print(f"  merged: float32 linear, noise read {noise['read_sigma']:.3g} + shot {noise['shot_factor']:.3g} "
          f"({noise['source']}); {rep['channels_clipped_in_every_exposure']} channels clipped in every exposure "
          "(kept as censored)")


def _close(digitizer: Digitizer) -> None:
    """Release the device; a plug-in failing to close must not hide what happened before."""
    try:
        with plugin_errors(digitizer):
            digitizer.close()
    except LinkError as exc:
        print(f"reflectlab: warning: {exc}", file=sys.stderr)


def print_acquired(done, baud: int) -> None:
    """What was scanned, from which device, and what the transfer cost."""
    scan, ident = done.scan, done.identity
    h, w = scan.shape
    how = f" (finished the cut-off scan {done.kept.scan_number})" if done.resumed else ""
    print(f"wrote scan {done.output}: {w}x{h} px, {int(scan.valid().sum())} measured points, "
          f"from {ident.model} #{ident.serial_number}" + (f" (firmware {ident.firmware})" if ident.firmware else "")
          + how)
    stats = done.transfer
    if stats is None:
        return
    seconds = stats.elapsed_s or done.elapsed_s
    line = stats.size_bytes / (baud / 10.0) / seconds if seconds > 0 else float("nan")
    packed = (f"compressed {stats.payload_bytes / stats.size_bytes:.1f}x from {stats.payload_bytes}"
              if stats.encoding != "raw" else "raw")
    kept = (f", {done.kept.received_bytes} of them kept from the cut-off transfer"
            if done.resumed and done.kept.phase == "transfer" else "")
    print(f"  transfer: {stats.size_bytes} bytes ({packed}{kept}) in {seconds:.2f} s "
          f"({100 * line:.1f}% of {baud} baud), "
          f"{stats.gaps_detected} gaps re-requested, {stats.timeouts} timeouts, {stats.reconnects} reconnects, "
          f"SHA-256 verified")
