"""Closing the workstation while a fit of a large region runs: it exits cleanly within 5 s.

The scan is a 640x480 analytic cylinder scan (tests/analytic_lab.py) with a
region of every cylinder pixel (~170k; the fit takes about 0.5 s on a quiet
machine, longer on a loaded one), and the window closes as soon as the fit has
reported its first progress, so the fit is still running (asserted); the
autouse fixture of tests/gui/conftest.py then checks that no thread, timer or
window is left behind.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from analytic_lab import render, white_cylinder_lab
from reflectlab.app.main_window import MainWindow
from reflectlab.core.model.light_model import Attenuation, Light


@pytest.fixture(scope="module")
def big_scan():
    lab = white_cylinder_lab(640, 480, seed=3)
    scan, labels, _, _ = render(lab)
    light = Light(np.array(lab.light, float), None, Attenuation(lab.kq, lab.kl, lab.kc))
    return scan, labels == 1, light


def test_closing_mid_fit_exits_within_5_s(qtbot, app_settings, tmp_path, big_scan):
    scan, region_mask, light = big_scan
    w = MainWindow(settings=app_settings, autosave_dir=tmp_path / "a", confirm_close=False)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    name = w.session.add_scan(scan, kind="object", name="big")
    w.session.set_light(light)
    region = w.session.add_region(name, "material", "cylinder", region_mask)
    assert region.pixel_count > 100_000
    # let the mesh of the shown scan arrive first, so that the fit is what runs at the close
    qtbot.waitUntil(lambda: not w.tasks.tasks, timeout=30000)
    w.fit_region(region.id)
    fits = w.tasks.running("fit")
    assert len(fits) == 1, w.log_view.toPlainText()
    fit_task = fits[0]
    qtbot.waitUntil(lambda: w.progress_bar.value() > 0 or not fit_task.is_running(), timeout=10000)
    assert fit_task.is_running(), "the fit ended before the close: make the region larger"
    t0 = time.perf_counter()
    w.close()
    seconds = time.perf_counter() - t0
    print(f"\nclosed mid-fit in {seconds:.2f} s")
    assert seconds < 5.0
    assert not w.isVisible()
    assert not fit_task.is_running(), "the fit thread outlived the window"
    assert fit_task.token.cancelled, "closing did not cancel the fit"
    print(f"fit task ended with: {fit_task.error or 'a result (it finished before the cancel was seen)'}")
