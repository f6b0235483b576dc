"""``reflectlab digitizer-sim``: serve the virtual digitizer on a pseudo-terminal or TCP."""
from __future__ import annotations

import argparse
import signal
from pathlib import Path
import sys
import threading

from ..digitizer.faults import parse_fault_spec
from ..digitizer.sim import (DigitizerSimulator, LabControlServer, PtyTransport, TcpTransport, VirtualLab,
                             scan_source_for)
from ..digitizer.sim.server import is_loopback
from ..errors import FormatError


def register(sub) -> None:
    p = sub.add_parser(
        "digitizer-sim",
        help="serve the virtual digitizer on a pseudo-terminal or TCP",
        description="Run the virtual digitizer: it speaks the device protocol (docs/protocol.md) on a "
        "pseudo-terminal (--pty, prints its path) or on TCP (--tcp HOST:PORT, reached as socket://HOST:PORT), "
        "paced to the baud rate, busy about 2.5 s per scan, and scans the virtual lab. What a person does by "
        "hand (placing the cylinders, moving the white plate, placing the object) goes over a separate, "
        "simulator-only lab-control port (printed, with its per-run token, which every connection must send "
        "first; commands: place SCENE, cylinders, plate K, object NAME, clear, unplug [S], plug, fault SPEC, "
        "status). Scenes are placed by name: the shipped ones, or *.json files of --scene-dir. "
        "Stop with Ctrl-C.",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (the default)")
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve on TCP, e.g. 127.0.0.1:5000")
    p.add_argument("--link", metavar="PATH", help="with --pty: keep a symlink PATH pointing at the current pty "
                   "(a replugged pty gets a new number)")
    p.add_argument("--scene", default="lab", help="scene in front of the digitizer at start (default: lab)")
    p.add_argument("--baud", type=int, default=921600, help="line rate the output is paced to (default 921600)")
    p.add_argument("--fault", metavar="SPEC", help="seeded faults, e.g. corrupt=1e-4,drop=1e-3,seed=7 "
                   "(keys: seed corrupt drop dir stall dead slow)")
    p.add_argument("--control", default="127.0.0.1:0", metavar="HOST:PORT",
                   help="lab-control port (default 127.0.0.1 and a free port; another host needs "
                   "--allow-remote-control)")
    p.add_argument("--allow-remote-control", action="store_true",
                   help="let --control listen on an address other machines can reach (the token is still "
                   "required; a warning is printed)")
    p.add_argument("--scene-dir", metavar="DIR",
                   help="folder of your own scene files the lab-control 'place NAME' may use besides the shipped "
                   "scenes (names only; nothing outside the folder)")
    p.add_argument("--no-compression", action="store_true",
                   help="act as a device without the compressed transfer (no capability bit 3)")
    p.add_argument("--scan-seconds", type=float, default=2.5, metavar="S", help="busy time of a fine scan (default 2.5)")
    p.add_argument("--size", metavar="WxH", help="render the lab at this resolution (default: the scenes' own)")
    p.add_argument("--quality", choices=("full", "fast"), default="full",
                   help="'fast' renders one bounce with 16 samples instead of the scenes' own")
    p.set_defaults(func=run)


def _host_port(text: str, what: str):
    host, sep, port = str(text).rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise FormatError(f"{what} must be HOST:PORT, e.g. 127.0.0.1:5000; got {text!r}")
    return host or "127.0.0.1", int(port)


def run(args: argparse.Namespace) -> int:
    if args.baud <= 0:
        raise FormatError(f"--baud must be positive, found {args.baud}")
    if args.scan_seconds < 0:
        raise FormatError(f"--scan-seconds must be 0 or more, found {args.scan_seconds}")
    fault = parse_fault_spec(args.fault)
    if fault.unplug:
        raise FormatError("--fault unplug=... is for the fault:// URL handler; pull the simulator's cable with "
                          "the lab-control command 'unplug [S]'")
    control_host, control_port = _host_port(args.control, "--control")
    if not is_loopback(control_host) and not args.allow_remote_control:
        raise FormatError(f"--control {args.control} would let other machines drive the virtual lab; use a "
                          "loopback address (127.0.0.1), or add --allow-remote-control if you mean it")
    if args.scene_dir and not Path(args.scene_dir).is_dir():
        raise FormatError(f"--scene-dir {args.scene_dir} is not a folder")
    if args.tcp:
        host, port = _host_port(args.tcp, "--tcp")
        transport = TcpTransport(host, port)
    else:
        transport = PtyTransport(link=args.link)
    width = height = None
    if args.size:
        try:
            width, height = (int(x) for x in args.size.lower().split("x"))
        except ValueError:
            raise FormatError(f"--size must be WxH, e.g. 320x240; got {args.size!r}") from None
        if width < 16 or height < 12:
            raise FormatError(f"--size {args.size} is too small (at least 16x12)")
    fast = args.quality == "fast"
    lab = VirtualLab(scene=args.scene, scan_source=scan_source_for(width, height, bounces=1 if fast else None,
                                                                   samples=16 if fast else None),
                     scene_dir=args.scene_dir)
    sim = DigitizerSimulator(transport, lab, baud=args.baud, fault=fault, fine_scan_s=args.scan_seconds,
                             compression=not args.no_compression)
    try:
        sim.start()
    except OSError as exc:
        lab.close()
        raise FormatError(f"cannot serve on {args.tcp or 'a pseudo-terminal'}: {exc}") from None
    try:
        control = LabControlServer(sim, control_host, control_port, allow_remote=args.allow_remote_control)
    except OSError as exc:
        sim.stop()
        raise FormatError(f"cannot open the lab-control port {args.control}: {exc}") from None
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        kind = "PTY" if transport.kind == "pty" else "TCP"
        print(f"digitizer-sim: serving on {kind} {sim.address} at {args.baud} baud", flush=True)
        print(f"digitizer-sim: lab control (simulator only) on {control.address}", flush=True)
        print(f"digitizer-sim: lab-control token {control.token}", flush=True)
        if not is_loopback(control_host):
            print(f"digitizer-sim: WARNING: the lab-control port listens on {control_host}, reachable from other "
                  "machines; anyone who learns the token can drive the virtual lab", file=sys.stderr, flush=True)
        if args.tcp and not is_loopback(transport.host):
            print(f"digitizer-sim: WARNING: the device port listens on {transport.host}, reachable from other "
                  "machines; the device protocol has no authentication (one host at a time)",
                  file=sys.stderr, flush=True)
        print(f"digitizer-sim: scene {args.scene} placed (rendering in the background)"
              + (f"; faults {args.fault}" if args.fault else ""), flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        control.close()
        sim.stop()
        print("digitizer-sim: stopped", file=sys.stderr, flush=True)
    return 0
