"""``reflectlab ports``: list the serial ports a digitizer could be on."""
from __future__ import annotations

import argparse
import json

from ..digitizer.discovery import find_ports, list_candidate_ports, parse_usb_id


def register(sub) -> None:
    p = sub.add_parser(
        "ports",
        help="list candidate serial ports for the digitizer",
        description="List the serial ports the operating system reports, with their USB vendor:product id and "
        "serial number. A digitizer is best found by those (reflectlab scan --usb VVVV:PPPP[/SERIAL]), since "
        "the port name can change when the cable is replugged.",
    )
    p.add_argument("--usb", metavar="VVVV:PPPP[/SERIAL]", help="only ports with this USB id (and serial number)")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of a table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.usb:
        ident, _, serial_number = args.usb.partition("/")
        vid, pid = parse_usb_id(ident)
        ports = find_ports(vid, pid, serial_number or None)
    else:
        ports = list_candidate_ports()
    if args.json:
        print(json.dumps({"format": "reflectlab.ports", "version": 1, "ports": [p.to_dict() for p in ports]},
                         indent=2))
        return 0
    if not ports:
        print("no serial ports found" + (f" matching {args.usb}" if args.usb else "")
              + "; a virtual digitizer is reached at the pty path or socket:// URL that "
              "'reflectlab digitizer-sim' prints")
        return 0
    print(f"{'port':<24} {'usb id':<10} {'serial':<16} description")
    for p in ports:
        print(f"{p.device:<24} {p.usb_id or '-':<10} {p.serial_number or '-':<16} {p.description}")
    return 0
