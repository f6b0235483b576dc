"""The headless ``reflectlab`` command.

Each subcommand lives in a module ``cmd_<name>.py`` of this package that
defines ``register(subparsers)`` (adding its parser and setting
``func=run``).  Modules are discovered, so adding a command touches no other
file.  Errors the core raises on purpose (:class:`ReflectLabError`) become a
one-line ``reflectlab: error: ...`` message and exit status 2 (as does an
input nested too deeply, RecursionError); a refusal by the system (OSError:
a full disk, no permission; MemoryError) exit status 3; Ctrl-C exits with
130.  None leaves a half-written output (every write is atomic).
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
        return EXIT_INPUT
    except RecursionError:
        print("reflectlab: error: an input is nested too deeply to process (a hostile or corrupt file?); "
              "nothing was written for the unfinished step", file=sys.stderr)
        return EXIT_INPUT
    except MemoryError:
        print("reflectlab: error: out of memory: the input or the requested work (--samples, resolution) is "
              "larger than this machine can hold; nothing was written for the unfinished step", file=sys.stderr)
        return EXIT_SYSTEM
    except OSError as exc:
        print(f"reflectlab: error: {os_error_message(exc)}; nothing was written for the unfinished step "
              "(outputs are replaced atomically, earlier files are intact)", file=sys.stderr)
        return EXIT_SYSTEM


#: Exit status of bad input (a malformed file, a refused value, a limit).
EXIT_INPUT = 2
#: Exit status of a refusal by the system: a full disk, no permission, out of memory.
EXIT_SYSTEM = 3


def os_error_message(exc: OSError) -> str:
    """One line for an :class:`OSError`: what failed, on which file, and what to do for the common causes."""
    import errno

    what = exc.strerror or type(exc).__name__
    names = " -> ".join(str(n) for n in (exc.filename, exc.filename2) if n)
    hints = {errno.ENOSPC: "free some space or write elsewhere (-o)",
             errno.EDQUOT: "free some space or write elsewhere (-o)",
             errno.EACCES: "check the permissions or write elsewhere (-o)",
             errno.EPERM: "check the permissions or write elsewhere (-o)",
             errno.EROFS: "the file system is read-only: write elsewhere (-o)"}
    hint = hints.get(exc.errno)
    return (f"{what}" + (f": {names}" if names else "") + (f" ({hint})" if hint else ""))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
