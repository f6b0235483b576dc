"""The headless ``reflectlab`` command.

Each subcommand lives in a module ``cmd_<name>.py`` of this package that
defines ``register(subparsers)`` (adding its parser and setting
``func=run``), and has a line in :data:`COMMANDS` (its name, module and
one-line help).  The modules import most of the core (scipy, trimesh, embreex,
OpenCV: seconds), so only the chosen command's module is imported, when the
command line names it; ``reflectlab --help`` and ``--version`` import none.
Errors the core raises on purpose (:class:`ReflectLabError`) become a
one-line ``reflectlab: error: ...`` message and exit status 2 (as does an
input nested too deeply, RecursionError); a refusal by the system (OSError:
a full disk, no permission; MemoryError) exit status 3; Ctrl-C exits with
130.  None leaves a half-written output (every write is atomic).
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Optional, Sequence

from .. import __version__
from ..errors import Cancelled, ReflectLabError


#: Every command: (name, module of this package, one-line help), in the order ``--help`` lists them.
#: The help is the one the module's ``register`` gives (tests/test_cli.py checks the two agree).
COMMANDS = (
    ("batch", "cmd_batch",
     "fit (and export) the regions of many scans listed in a manifest; resumable"),
    ("calibrate", "cmd_calibrate",
     "calibrate the light (position and attenuation) from a cylinder scan and white-plate scans"),
    ("calibration-info", "cmd_calibrate",
     "print a calibration file's summary and warnings (age, another digitizer)"),
    ("calibrate-camera", "cmd_calibrate_camera",
     "fit the camera's response curve, white balance and colour matrix from colour-chart scans"),
    ("demo", "cmd_demo",
     "run the whole method on the virtual lab and print the paper's table beside the truth"),
    ("digitizer-sim", "cmd_digitizer_sim",
     "serve the virtual digitizer on a pseudo-terminal or TCP"),
    ("export", "cmd_export",
     "write a material (and light, mesh, report) as OBJ/MTL, glTF, MaterialX, USD or a VTK scene"),
    ("fit", "cmd_fit",
     "fit the reflectance (Rd, Rs, n) of a region of uniform reflectance"),
    ("import", "cmd_import",
     "make a scan folder from a Stanford range-grid PLY, an organised PCD or an E57 structured scan"),
    ("import-scan", "cmd_import_scan",
     "make a scan folder from an .npy point grid and an RGB image"),
    ("light-color", "cmd_light_color",
     "fit the light's colour and attenuation kq, kl, kc from white-plate scans"),
    ("light-position", "cmd_light_position",
     "locate the lamp from a scan of three or more glossy cylinders (METHOD section 3)"),
    ("ports", "cmd_ports",
     "list candidate serial ports for the digitizer (or another backend's devices)"),
    ("render", "cmd_render",
     "render a scan's surface with materials, direct light and interreflection"),
    ("report", "cmd_report",
     "write the measurement report (one HTML page, a PDF, report.json) of fitted materials"),
    ("scan", "cmd_scan",
     "acquire one scan from the digitizer"),
    ("synth", "cmd_synth",
     "synthesise a digitizer scan from a virtual-lab scene file"),
)


class _LazySubParsersAction(argparse._SubParsersAction):
    """Subcommands whose parsers are placeholders until the command line names one.

    Each command starts as an empty parser carrying only its name and one-line
    help (all ``reflectlab --help`` shows).  When argparse reaches the command
    name, the command's module is imported and its ``register`` replaces the
    placeholders of that module's commands with the real parsers, in the same
    places, before the command's own arguments are parsed.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._modules: dict[str, str] = {}   # command name -> module not imported yet

    def add_placeholder(self, name: str, module: str, help: str) -> None:
        self.add_parser(name, help=help)
        self._modules[name] = module

    def __call__(self, parser, namespace, values, option_string=None):
        module = self._modules.get(values[0])
        if module is not None:
            self._load(module)
        super().__call__(parser, namespace, values, option_string)

    def _load(self, module: str) -> None:
        names = [n for n, m in self._modules.items() if m == module]
        places = {a.dest: i for i, a in enumerate(self._choices_actions) if a.dest in names}
        # defaults set on a placeholder (set_defaults) stay set on the real parser
        defaults = {n: self._name_parser_map.pop(n)._defaults for n in names}
        for n in names:
            del self._modules[n]
        self._choices_actions = [a for a in self._choices_actions if a.dest not in names]
        importlib.import_module(f"{__package__}.{module}").register(self)
        real = {a.dest: a for a in self._choices_actions if a.dest in names}
        if set(real) != set(names):
            raise RuntimeError(f"{module}.register added {sorted(real)}, COMMANDS lists {sorted(names)}")
        rest = [a for a in self._choices_actions if a.dest not in names]
        for n in sorted(names, key=places.__getitem__):
            rest.insert(places[n], real[n])
        self._choices_actions = rest
        for n, values in defaults.items():
            self._name_parser_map[n].set_defaults(**values)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command (each command's module imported when the command is parsed)."""
    parser = argparse.ArgumentParser(
        prog="reflectlab",
        description="ReflectLab: reflectance measurement that accounts for interreflection.",
    )
    parser.add_argument("--version", action="version", version=f"reflectlab {__version__}")
    parser.register("action", "lazy_parsers", _LazySubParsersAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", action="lazy_parsers")
    for name, module, help in COMMANDS:
        sub.add_placeholder(name, module, help)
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
