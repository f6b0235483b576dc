"""The workstation where there are no pseudo-terminals (Windows): ``tty``, ``pty`` and ``termios`` made
unavailable, every app and widget module still imports, and a plain start serves the virtual digitizer on
TCP and connects to it."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(r"""
    import sys, time, importlib, pkgutil
    # pyserial picks its backend by platform (serialwin32 on Windows, serialposix here, which needs
    # termios): it is loaded first, as Windows would load its own backend; ReflectLab's code after it
    # must do without the POSIX terminal modules.
    import serial
    for name in ("tty", "pty", "termios"):
        sys.modules[name] = None          # 'import tty' now raises ImportError, as on Windows
    import reflectlab.app, reflectlab.widgets
    for pkg in (reflectlab.app, reflectlab.widgets):
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if not info.name.endswith("__main__"):
                importlib.import_module(info.name)
    from reflectlab.app.device_panel import pty_available
    assert not pty_available()
    from PySide6.QtWidgets import QApplication
    app = QApplication([])
    from reflectlab.app.main import build_parser, create_window
    args = build_parser().parse_args(["--sim-size", "32x24", "--sim-quality", "fast",
                                      "--settings", sys.argv[1], "--autosave-dir", sys.argv[2]])
    w = create_window(args, confirm_close=False)
    w.show()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (w.device.connected and not w.device.busy and w.device.identity):
        app.processEvents()
        time.sleep(0.02)
    print("ADDRESS", w.bench.address)
    print("IDENTITY", w.device.identity)
    print("AUTOSAVE", w.autosave.folder if hasattr(w.autosave, "folder") else "")
    w.close()
    app.processEvents()
""")


def test_the_app_imports_and_connects_without_tty_pty_termios(tmp_path):
    env = dict(os.environ, QT_API="pyside6")
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "s.ini"), str(tmp_path / "autosave")],
                         capture_output=True, text=True, timeout=180, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines() if " " in line)
    assert lines["ADDRESS"].startswith("socket://127.0.0.1:"), out.stdout
    assert "serial_number" in lines["IDENTITY"] and "None" != lines["IDENTITY"], out.stdout + out.stderr[-2000:]


def test_the_data_folder_comes_from_qstandardpaths(qtbot):
    from PySide6.QtCore import QStandardPaths

    from reflectlab.app.settings import AppSettings

    where = AppSettings().data_dir()
    assert str(where) == QStandardPaths.writableLocation(QStandardPaths.AppLocalDataLocation)
