"""The CLI frame: discovery, errors, progress on terminals only, clean interrupts."""
from __future__ import annotations

import io
import subprocess
import sys

import pytest

from reflectlab.core import cli
from reflectlab.core.cli.terminal import TerminalProgress, parse_vector3
from reflectlab.core.errors import Cancelled, FormatError


def test_every_documented_command_is_there():
    text = cli.build_parser().format_help()
    for name in ("import-scan", "light-position", "light-color", "fit", "synth", "render", "demo"):
        assert name in text


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "reflectlab.core.cli", "--version"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and "reflectlab" in out.stdout


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_draws_on_a_terminal_and_stays_quiet_when_piped():
    tty, pipe = _Tty(), io.StringIO()
    for stream in (tty, pipe):
        bar = TerminalProgress("work", stream=stream)
        bar(0.0, "start")
        bar(1.0, "done")
        bar.close()
    assert "work [" in tty.getvalue() and "100.0%" in tty.getvalue()
    assert pipe.getvalue() == ""


def test_interrupt_and_cancel_exit_130_with_a_message(monkeypatch, capsys):
    def boom(args):
        raise KeyboardInterrupt

    def cancelled(args):
        raise Cancelled("cancelled by the user")

    parser = cli.build_parser()
    for func in (boom, cancelled):
        monkeypatch.setattr(cli, "build_parser", lambda: _with_func(parser, func))
        assert cli.main(["demo"]) == 130
    err = capsys.readouterr().err
    assert "interrupted; nothing was written" in err and "cancelled by the user" in err


def _with_func(parser, func):
    parser.set_defaults(func=func)
    for action in parser._subparsers._group_actions:
        for sub in action.choices.values():
            sub.set_defaults(func=func)
    return parser


def test_core_errors_become_one_line_messages(tmp_path, capsys):
    assert cli.main(["fit", str(tmp_path / "nope"), "--region", "m.png", "--light", "l.json", "-o", "x.json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("reflectlab: error: ") and "Traceback" not in err


def test_parse_vector3():
    assert parse_vector3("1, 2,3") == [1.0, 2.0, 3.0]
    with pytest.raises(FormatError, match="three numbers"):
        parse_vector3("1,2,nan")


def _eager_parser():
    """The parser as it was built before the lazy loading: every command module imported and registered."""
    import argparse
    import importlib
    import pkgutil

    parser = argparse.ArgumentParser(
        prog="reflectlab", description="ReflectLab: reflectance measurement that accounts for interreflection.")
    parser.add_argument("--version", action="version", version=f"reflectlab {cli.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(cli.__path__), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            importlib.import_module(f"{cli.__name__}.{info.name}").register(sub)
    return parser, sub


def test_the_command_table_lists_every_module_with_its_own_help():
    import argparse
    import importlib

    _, sub = _eager_parser()
    assert [(a.dest, a.help) for a in sub._choices_actions] == [(name, help) for name, _, help in cli.COMMANDS]
    for module in {module for _, module, _ in cli.COMMANDS}:
        one = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(f"{cli.__name__}.{module}").register(one)
        assert sorted(one.choices) == sorted(name for name, m, _ in cli.COMMANDS if m == module), module


def _help_of(parser, argv, capsys):
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(argv)
    assert stop.value.code == 0
    return capsys.readouterr().out


def test_lazy_help_is_the_eager_help_for_the_top_and_every_command(capsys):
    eager, _ = _eager_parser()
    assert _help_of(cli.build_parser(), ["--help"], capsys) == _help_of(eager, ["--help"], capsys)
    for name, _, _ in cli.COMMANDS:
        lazy = cli.build_parser()
        assert _help_of(lazy, [name, "--help"], capsys) == _help_of(eager, [name, "--help"], capsys), name
        # after loading, the top-level listing keeps its order and its lines
        assert lazy.format_help() == eager.format_help(), name


def test_a_chosen_command_parses_its_own_arguments():
    args = cli.build_parser().parse_args(["demo", "-o", "somewhere"])
    assert args.command == "demo" and args.output == "somewhere"
    from reflectlab.core.cli import cmd_demo
    assert args.func is cmd_demo.run


def test_help_and_version_import_no_command_module_nor_the_heavy_libraries():
    probe = (
        "import sys\n"
        "from reflectlab.core import cli\n"
        "for argv in (['--help'], ['--version']):\n"
        "    try:\n"
        "        cli.main(argv)\n"
        "    except SystemExit as exc:\n"
        "        assert exc.code == 0, exc.code\n"
        "heavy = ('scipy', 'trimesh', 'embreex', 'cv2', 'numpy')\n"
        "print('LOADED', sorted(m for m in sys.modules if m.split('.')[0] in heavy or '.cli.cmd_' in m))\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert f"reflectlab {cli.__version__}" in out.stdout and "light-position" in out.stdout
    assert out.stdout.splitlines()[-1] == "LOADED []"
