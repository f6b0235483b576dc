"""Benchmark (issue 15 item 4): a whole light calibration in the wizard, at full quality, timed.

The workstation on the built-in virtual digitizer as ``reflectlab-gui`` starts it: the
virtual lab's scenes as shipped (640x480, 3 bounces, 64 samples per pixel), the serial
line at 921600 baud with the compressed transfer the driver negotiates, a fine scan's
busy time as the simulator's default. The wizard is walked as a user walks it
(tests/gui/wizard_walk.py: connect, the three cylinders scanned, one endpoint re-picked
in the 3D view, the light solved, the plate at successive distances until the working
range is covered, saved), with the same accuracy checks as the GUI tests (P within 1 mm,
L(r) within 1 %).

Printed: each step's end in wall time from the start and its share, and the CPU time of
this process (the virtual digitizer renders its scans in this process's threads, so its
rendering is in the figure), with the load average, and the goal (under 4 minutes end to
end). Reported, not asserted: the figure depends on the machine. The baseline in the same
run is one shipped 640x480 scene rendered outside the GUI (what one virtual scan costs
before it reaches the line), so that a loaded machine shows as a larger baseline.

Needs a display and pytest-qt (the test extra); runs in a few minutes::

    nice python -m pytest -s -p no:cacheprovider benchmarks/bench_wizard.py

(pytest-xvfb starts an X server; on a desktop the windows appear on the screen.)
"""
from __future__ import annotations

import importlib.util
import os
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "gui"))
sys.path.insert(0, str(HERE.parent / "tests"))


def _gui_fixtures():
    """tests/gui/conftest.py loaded under its own name (a plain ``import conftest`` finds tests/conftest.py)."""
    spec = importlib.util.spec_from_file_location("reflectlab_gui_conftest", HERE.parent / "tests" / "gui" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_gui = _gui_fixtures()
# the GUI tests' fixtures: the process settings, the leak check, a temporary settings file
gui_process, no_leftovers, app_settings = _gui.gui_process, _gui.no_leftovers, _gui.app_settings

from wizard_walk import SCENES, walk_whole_wizard  # noqa: E402

GOAL_S = 240.0
# the suite's 300 s hang guard (pyproject) is for tests; a whole wizard on a loaded machine takes longer
pytestmark = pytest.mark.timeout(3600)


def _baseline_scan_s() -> tuple[float, float]:
    """Wall and CPU seconds of one shipped scene (the cylinders) rendered outside the GUI."""
    from reflectlab.core.lab.resources import scene_path
    from reflectlab.core.lab.scene import load_scene
    from reflectlab.core.lab.synth import synthesize

    t, c = time.perf_counter(), time.process_time()
    synthesize(load_scene(scene_path("calib_cylinders")))
    return time.perf_counter() - t, time.process_time() - c


def test_wizard_at_full_quality(qtbot, app_settings, tmp_path):  # noqa: F811
    from reflectlab.app.device_panel import VirtualBench
    from reflectlab.app.main_window import MainWindow

    base_wall, base_cpu = _baseline_scan_s()
    bench = VirtualBench(scene="calib_cylinders", scene_dir=SCENES)   # as shipped: 921600 baud, full quality
    window = MainWindow(bench=bench, settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(window)
    window.resize(1300, 900)
    window.show()
    qtbot.waitExposed(window)
    marks: list = []
    try:
        walk_whole_wizard(qtbot, window, tmp_path / "calibration.json", marks=marks)
    finally:
        window.close()   # stops the virtual digitizer with the window
    _, t0, c0 = marks[0]
    total = marks[-1][1] - t0
    print(f"\nwizard at full quality (640x480, 3 bounces, 64 spp, {bench.baud} baud; load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}); baseline: one shipped scene rendered outside "
          f"the GUI {base_wall:.1f} s wall, {base_cpu:.1f} s CPU")
    prev = t0
    for label, t, c in marks[1:]:
        print(f"  {t - t0:7.1f} s  (+{t - prev:6.1f} s, CPU {c - c0:7.1f} s)  {label}")
        prev = t
    print(f"  end to end {total:.1f} s = {total / 60:.2f} min ({total / base_wall:.1f}x the baseline scene); "
          f"goal under {GOAL_S / 60:.0f} min: {'met' if total < GOAL_S else 'NOT met'}")
