"""The headless ``reflectlab`` command.

Each subcommand lives in a module ``cmd_<name>.py`` of this package that
defines ``register(subparsers)`` (adding its parser and setting
``func=run``).  Modules are discovered, so adding a command touches no other
file.  Errors the core raises on purpose (:class:`ReflectLabError`) become a
one-line ``reflectlab: error: ...`` message and exit status 2; Ctrl-C exits
with 130 and leaves no half-written output (every write is atomic).
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from typing import Optional, Sequence

from .. import __version__
from ..errors import Cancelled, ReflectLabError


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every discovered subcommand."""
    parser = argparse.ArgumentParser(
        prog="reflectlab",
        description="ReflectLab: reflectance measurement that accounts for interreflection.",
    )
    parser.add_argument("--version", action="version", version=f"reflectlab {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            importlib.import_module(f"{__name__}.{info.name}").register(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``reflectlab`` console command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    # the command as typed, for the provenance a report records
    args.command_line = ["reflectlab", *(sys.argv[1:] if argv is None else argv)]
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except Cancelled as exc:
        print(f"\nreflectlab: {exc}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("\nreflectlab: interrupted; nothing was written for the unfinished step", file=sys.stderr)
        return 130
    except ReflectLabError as exc:
        print(f"reflectlab: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
