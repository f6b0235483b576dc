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
