"""Picking and selection stay correct on a HiDPI screen (device pixel ratio 2).

The pick and selection tests of the photo and 3D views are run again in a
child process with ``QT_SCALE_FACTOR=2``, which gives every window a device
pixel ratio of 2 under Xvfb, so logical (Qt) and device (VTK) pixels differ.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _run(args, env):
    return subprocess.run([sys.executable, *args], cwd=HERE.parents[1], env=env, capture_output=True, text=True,
                          timeout=300)


def test_pick_and_selection_tests_pass_at_device_pixel_ratio_2():
    env = dict(os.environ, QT_SCALE_FACTOR="2")
    probe = _run(["-c", "from PySide6.QtWidgets import QApplication, QWidget\n"
                        "app = QApplication([])\nw = QWidget(); w.show(); app.processEvents()\n"
                        "print(w.devicePixelRatioF())\nw.close()"], env)
    assert probe.returncode == 0, probe.stderr
    assert float(probe.stdout.strip().splitlines()[-1]) == 2.0
    out = _run(["-m", "pytest", "-q", "-p", "no:cacheprovider",
                str(HERE / "test_surface_view.py"), str(HERE / "test_photo_view.py"),
                "-k", "picks or click or box_drag or lasso or brush or drag_selects"], env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert " passed" in out.stdout and "failed" not in out.stdout
