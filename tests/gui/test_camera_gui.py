"""Issue 16 in the workstation: the wizard's camera page and the device panel's exposure bracket (pytest-qt, real
X window, against the virtual digitizer).

The camera page is walked on a virtual lab whose camera has an S-shaped tone curve, white balance off by
15 %, colour crosstalk and a dark level (the camera of tests/test_camera_calibration.py) at 224x168: the
cylinders, the ColorChecker, the white plate until the working range is covered; the calibration file
keeps the camera.  The skip path and an HDR bracket from the device panel run at 160x120.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QWizard

from reflectlab.app.calibration_wizard import PAGE_CAMERA, PAGE_PLATE, PAGE_SUMMARY
from layout_checks import clipped_texts
from screenshots import SHOTS
from wizard_walk import (LONG_MS, PLATE_MM, click, connect, idle, make_window, next_page, open_wizard,
                         save_page, scan_cylinders)

CAMERA = {"response": {"model": "s_curve", "gamma": 2.2, "contrast": 4.0, "pivot": 0.45},
          "white_balance": [1.15, 1.0, 0.85],
          "crosstalk": [[0.86, 0.10, 0.04], [0.07, 0.86, 0.07], [0.03, 0.12, 0.85]],
          "dark_level": 0.01}


def _to_camera_page(qtbot, window):
    wiz = open_wizard(qtbot, window)
    connect(qtbot, wiz)
    next_page(qtbot, wiz)
    page = wiz.currentPage()
    click(qtbot, page.place_button)
    scan_cylinders(qtbot, wiz, timeout_ms=LONG_MS)
    assert not wiz.state.problems, wiz.state.problems
    click(qtbot, page.solve_button)
    qtbot.waitUntil(lambda: idle(wiz) and wiz.state.light_result is not None, timeout=LONG_MS)
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_CAMERA
    return wiz, wiz.currentPage()


@pytest.fixture
def camera_lab(qtbot, app_settings, tmp_path):
    window = make_window(qtbot, app_settings, tmp_path, (224, 168), camera=CAMERA)
    yield window
    window.close()


def test_the_camera_page_fits_the_chart_and_the_file_keeps_the_camera(qtbot, camera_lab, tmp_path):
    w = camera_lab
    wiz, page = _to_camera_page(qtbot, w)
    st = wiz.state
    assert "Optional" in page.subTitle() and "linear" in page.subTitle()
    assert wiz.button(QWizard.NextButton).isEnabled()          # optional: Next skips it
    assert "no camera calibration yet" in page.result_label.text()
    # the chart, placed in the virtual lab and scanned; the fit runs in a worker with progress
    click(qtbot, page.place_button)
    assert w.device_panel.lab.placement == "colorchecker"
    fractions = []
    page.progress.setValue = (lambda orig: lambda v: (fractions.append(v), orig(v))[1])(page.progress.setValue)
    click(qtbot, page.scan_button)
    qtbot.waitUntil(lambda: len(st.run.charts) == 1, timeout=LONG_MS)
    assert page.task is not None and page.cancel_button.isEnabled()   # the fit runs, and can be cancelled
    qtbot.waitUntil(lambda: idle(wiz) and st.run.camera is not None, timeout=LONG_MS)
    del page.progress.setValue
    assert any(0 < v < 1000 for v in fractions), fractions
    cam = st.run.camera
    r = cam.residuals
    print(f"\ncamera page: mean Delta E00 {r['delta_e00_mean']:.3f}, largest {r['delta_e00_max']:.3f}, "
          f"white balance {cam.white_balance}")
    assert r["delta_e00_mean"] < 1.0 and r["delta_e00_max"] < 3.0
    text = page.result_label.text()
    assert f"mean ΔE00 {r['delta_e00_mean']:.2f}" in text and f"largest {r['delta_e00_max']:.2f}" in text
    assert "white balance" in text and "evenly lit" in text
    summary = page.summary.toPlainText()
    assert "white balance under this lamp" in summary and "crosstalk" in summary
    # the camera's white balance [1.15, 1, 0.85] times the lamp's colour (one lamp cannot tell them apart)
    assert cam.white_balance[0] > 1.0 > cam.white_balance[2]
    assert w.session.scans[st.run.charts[0][0]].kind == "chart"
    assert "camera fitted from 1 chart scan" in w.log_view.toPlainText()
    assert not clipped_texts(page), clipped_texts(page)
    save_page(wiz, "wizard_3_camera.png")
    # a fit cancelled mid-way keeps the camera fitted before
    click(qtbot, page.fit_button)
    assert page.task is not None
    click(qtbot, page.cancel_button)
    qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
    assert st.run.camera is cam and "cancelled" in page.message.text(), page.message.text()

    # the plates, measured through the camera
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_PLATE
    plate_page = wiz.currentPage()
    for k in (2, 3, 4, 1, 5):
        if wiz.button(QWizard.NextButton).isEnabled():
            break
        n = len(st.plates)
        plate_page.plate_spin.setValue(PLATE_MM[k])
        click(qtbot, plate_page.place_button)
        click(qtbot, plate_page.scan_button)
        qtbot.waitUntil(lambda: len(st.plates) == n + 1 and idle(wiz), timeout=LONG_MS)
        qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
    assert wiz.button(QWizard.NextButton).isEnabled(), plate_page.advice.text() + plate_page.fit_label.text()
    assert all(p.camera_sha256 == cam.sha256() and p.recorded_scan is not None for p in st.plates)
    assert all(w.session.scans[p.name].scan.meta.camera_calibration is None for p in st.plates)  # as recorded
    # the second round (decisions.md section 7): back on the camera page, Fit again uses the fitted L(r);
    # the plates follow the new camera on the light-colour page
    first_L = st.attenuation.attenuation
    click(qtbot, wiz.button(QWizard.BackButton))
    assert wiz.currentId() == PAGE_CAMERA
    click(qtbot, page.fit_button)
    qtbot.waitUntil(lambda: idle(wiz) and st.run.camera is not cam, timeout=LONG_MS)
    cam = st.run.camera
    assert "lit by the calibrated L(r)" in page.result_label.text() and st.run.plates_stale
    assert "measured again" in page.message.text()
    next_page(qtbot, wiz)
    qtbot.waitUntil(lambda: idle(wiz) and st.attenuation is not None, timeout=LONG_MS)
    assert not st.run.plates_stale and all(p.camera_sha256 == cam.sha256() for p in st.plates)
    lo, hi = st.working_range_mm
    rr = np.linspace(lo, hi, 20)
    change = np.max(np.abs(st.attenuation.attenuation.L(rr) / first_L.L(rr) - 1))
    from reflectlab.core.lab.resources import scene_path
    from reflectlab.core.lab.scene import load_scene

    truth = load_scene(scene_path("lab")).light.attenuation

    def shape_error(att):   # L(r)'s shape against the lamp's (the camera's matrix sets the scale)
        q = att.L(rr) / truth.L(rr)
        return float(np.max(np.abs(q / q.mean(axis=0) - 1)))

    print(f"L(r) through the camera fitted with L(r): {100 * change:.3f} % from the first round's; shape within "
          f"{100 * shape_error(first_L):.3f} % (round 1), {100 * shape_error(st.attenuation.attenuation):.3f} % "
          "(round 2) of the lamp's")
    assert shape_error(st.attenuation.attenuation) < 0.01
    assert change < 0.02
    assert wiz.button(QWizard.NextButton).isEnabled()
    r = cam.residuals
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_SUMMARY
    summary_page = wiz.currentPage()
    assert "Camera calibration" in summary_page.text.toPlainText()
    path = tmp_path / "calibration.json"
    summary_page.path_edit.setText(str(path))
    click(qtbot, wiz.button(QWizard.FinishButton))
    qtbot.waitUntil(lambda: not wiz.isVisible(), timeout=10000)
    doc = json.loads(path.read_text())
    assert doc["camera"]["format"] == "reflectlab.camera"
    assert doc["camera"]["residuals"]["delta_e00_mean"] == pytest.approx(r["delta_e00_mean"])
    kinds = [s["kind"] for s in doc["scans"]]
    assert kinds.count("chart") == 1 and kinds.count("cylinders") == 1 and kinds.count("plate") == len(st.plates)


@pytest.fixture
def small_lab(qtbot, app_settings, tmp_path):
    window = make_window(qtbot, app_settings, tmp_path, (160, 120))
    yield window
    window.close()


def test_the_camera_page_is_skipped_for_a_linear_camera(qtbot, small_lab):
    w = small_lab
    wiz, page = _to_camera_page(qtbot, w)
    assert not clipped_texts(page), clipped_texts(page)
    click(qtbot, page.skip_button)
    assert wiz.currentId() == PAGE_PLATE
    assert wiz.state.run.camera is None and not wiz.state.run.charts
    assert "no camera calibration (the camera's images taken as linear)" in w.log_view.toPlainText()
    # back again: still skippable with Next, nothing fitted
    click(qtbot, wiz.button(QWizard.BackButton))
    assert wiz.currentId() == PAGE_CAMERA and wiz.button(QWizard.NextButton).isEnabled()
    wiz.close()


def test_a_bracket_scan_from_the_device_panel(qtbot, small_lab):
    w = small_lab
    panel = w.device_panel
    assert panel.bracket_combo.currentText().startswith("off")
    assert [panel.bracket_combo.itemData(i) for i in range(panel.bracket_combo.count())] == [None, 2, 3, 4, 5, 6, 7, 8]
    # a sharp highlight (n = 300) that clips at the default exposure: the bracket steps down
    assert panel.place("place sharp_highlight.json").startswith("ok")
    qtbot.mouseClick(panel.connect_button, Qt.LeftButton)
    qtbot.waitUntil(lambda: w.device.connected and not w.device.busy, timeout=LONG_MS)
    panel.bracket_combo.setCurrentIndex(panel.bracket_combo.findData(3))
    assert panel.bracket() == 3
    w.device_dock.raise_()   # the Device tab, as the user sees it: nothing cut
    qtbot.waitUntil(lambda: panel.bracket_combo.isVisible(), timeout=10000)
    assert not clipped_texts(panel), clipped_texts(panel)
    SHOTS.mkdir(parents=True, exist_ok=True)
    from PySide6.QtWidgets import QScrollArea

    w.device_dock.findChild(QScrollArea).horizontalScrollBar().setValue(0)   # the dock scrolls sideways
    w.device_dock.grab().save(str(SHOTS / "device_panel_bracket.png"))
    n = len(w.session.scans)
    qtbot.mouseClick(panel.scan_button, Qt.LeftButton)
    qtbot.waitUntil(lambda: len(w.session.scans) == n + 1 and not w.device.busy, timeout=LONG_MS)
    name = w.current_scan
    scan = w.session.scans[name].scan
    assert scan.image.dtype == np.float32 and scan.noise_sigma is not None   # the merge: linear float
    exps = scan.meta.extra["hdr"]["exposures"]
    assert 2 <= len(exps) <= 3 and exps[1] < exps[0], exps
    assert scan.meta.extra["hdr"]["plan"]["direction"] == "down"
    log = w.log_view.toPlainText()
    words = f"HDR bracket of {len(exps)} exposures (" + ", ".join(f"{e:g}" for e in exps) + ")"
    print(f"\n{words}")
    assert words in log, log[-1500:]
    assert f"scan {name} received" in log
    # off again: one exposure, codes
    panel.bracket_combo.setCurrentIndex(0)
    qtbot.mouseClick(panel.scan_button, Qt.LeftButton)
    qtbot.waitUntil(lambda: len(w.session.scans) == n + 2 and not w.device.busy, timeout=LONG_MS)
    assert w.session.scans[w.current_scan].scan.image.dtype == np.uint8
