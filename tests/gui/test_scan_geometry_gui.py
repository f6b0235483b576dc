"""The workstation prepares a shown object scan's own geometry in a worker (issue 15 item 5).

When an object scan is shown, a "scan geometry" task computes what the fit of any of its
regions needs from the scan alone (core.method.separation.prepare_scan), off the GUI thread,
after the scan's 3D mesh; closing the window cancels it and leaves no thread behind (the
autouse fixture of tests/gui/conftest.py checks that).
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from analytic_lab import render, white_cylinder_lab
from reflectlab.app.main_window import MainWindow
from reflectlab.core.method import separation
from reflectlab.core.model.light_model import Attenuation, Light


@pytest.fixture(scope="module")
def small_scan():
    lab = white_cylinder_lab(240, 180, seed=3)
    scan, labels, _, _ = render(lab)
    light = Light(np.array(lab.light, float), None, Attenuation(lab.kq, lab.kl, lab.kc))
    return scan, labels == 1, light


def window(qtbot, app_settings, tmp_path):
    w = MainWindow(settings=app_settings, autosave_dir=tmp_path / "a", confirm_close=False)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    return w


def test_a_shown_object_scan_is_prepared_in_a_worker_once(qtbot, app_settings, tmp_path, small_scan,
                                                          monkeypatch):
    scan, mask, light = small_scan
    separation.forget_scan_geometries()
    calls = []
    original = separation.prepare_scan

    def recording(s, cancel=None):
        calls.append(threading.current_thread() is threading.main_thread())
        return original(s, cancel=cancel)

    monkeypatch.setattr(separation, "prepare_scan", recording)
    w = window(qtbot, app_settings, tmp_path)
    name = w.add_scan(scan, "object", name="cyl")
    qtbot.waitUntil(lambda: bool(calls) and not w.tasks.tasks, timeout=30000)
    assert calls == [False], "prepared once, off the GUI thread"
    geo = separation.scan_geometry(scan)
    assert geo._has_normal[geo.valid].all() and geo._scene_built
    # shown again: not prepared again; a calibration scan is not prepared at all
    w.show_scan(None)
    w.show_scan(name)
    w.add_scan(scan, "plate", name="plate")
    qtbot.waitUntil(lambda: not w.tasks.tasks, timeout=30000)
    assert calls == [False]
    # the fit of a region of it reads the kept geometry: the same fit as from a fresh scan
    w.session.set_light(light)
    region = w.session.add_region(name, "material", "cylinder", mask)
    w.fit_region(region.id)
    qtbot.waitUntil(lambda: not w.tasks.tasks, timeout=60000)
    fit = w.session.regions[region.id].fit
    assert fit is not None, w.log_view.toPlainText()
    separation.forget_scan_geometries()
    from reflectlab.core.pipelines.measure import RegionInput, measure

    fresh = measure(scan, [RegionInput("cylinder", mask, w.session.regions[region.id].settings)], light).regions[0].fit
    assert np.array_equal(fit.Rd, fresh.Rd) and np.array_equal(fit.Rs, fresh.Rs) and fit.n == fresh.n
    w.close()


def test_closing_while_the_geometry_is_prepared_cancels_it(qtbot, app_settings, tmp_path, small_scan,
                                                          monkeypatch):
    scan, _, _ = small_scan
    started, ended = threading.Event(), []

    def slow(s, cancel=None):
        # a preparation that only ends when cancelled (a large scan on a loaded machine)
        started.set()
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            separation.check(cancel)
            time.sleep(0.01)
        ended.append("not cancelled")

    monkeypatch.setattr(separation, "prepare_scan", slow)
    w = window(qtbot, app_settings, tmp_path)
    w.add_scan(scan, "object", name="cyl")
    qtbot.waitUntil(started.is_set, timeout=30000)
    tasks = w.tasks.running("scan geometry")
    assert len(tasks) == 1 and tasks[0].is_running()
    t0 = time.perf_counter()
    w.close()
    assert time.perf_counter() - t0 < 5.0
    assert not tasks[0].is_running() and tasks[0].token.cancelled and not ended
