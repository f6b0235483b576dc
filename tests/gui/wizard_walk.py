"""Driving the calibration wizard as a user would (clicks on its buttons, waits on what the page shows).

Shared by tests/gui/test_calibration_wizard.py (the warning paths, one step at a time),
tests/gui/test_camera_gui.py (the camera page) and tests/gui/test_day_in_lab.py, whose day in the
lab starts with :func:`walk_whole_wizard`: the whole wizard, with the light's accuracy checked
against the virtual lab's truth, and the calibration it saves used for the rest of the day.

Every wait polls a condition with a long bound (the tests share two cores with other work); none sleeps.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from PySide6.QtCore import QPoint, Qt
from PySide6.QtWidgets import QWizard

from reflectlab.app.calibration_wizard import PAGE_CAMERA, PAGE_CONNECT, PAGE_CYLINDERS, PAGE_PLATE, PAGE_SUMMARY
from reflectlab.app.device_panel import VirtualBench, scan_source_for
from reflectlab.app.main_window import MainWindow
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from screenshots import SHOTS

SCENES = Path(__file__).resolve().parents[1] / "scenes"
#: the virtual lab's light (resources/scenes/lab.json, the base of every shipped scene)
TRUE_P = np.array([-131.8, -41.4, -112.8])
#: the shipped plate_K scenes' distances from the lamp (mm), placed as plate-at placements
PLATE_MM = {1: 250, 2: 410, 3: 570, 4: 730, 5: 890}
FAST_BAUD = 12_000_000
#: the bound of a wait for a scan or a solve: it only catches a hang (a loaded machine is several times slower)
LONG_MS = 240000


def make_window(qtbot, app_settings, tmp_path, size, scene="calib_cylinders", camera=None):
    """The workstation on the virtual lab's ``scene``, scanned at ``size`` (a camera model if given)."""
    bench = VirtualBench(scene=scene, scan_source=scan_source_for(width_px=size[0], height_px=size[1], bounces=1,
                                                                  samples=16, camera=camera),
                         baud=FAST_BAUD, scan_seconds=0.3, scene_dir=SCENES)
    window = MainWindow(bench=bench, settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(window)
    window.resize(1300, 900)
    window.show()
    qtbot.waitExposed(window)
    return window


def open_wizard(qtbot, window):
    window.act_wizard.trigger()   # Calibrate > Calibration wizard
    wiz = window.wizard
    assert wiz is not None
    qtbot.waitExposed(wiz)
    return wiz


def click(qtbot, button):
    assert button.isVisible() and button.isEnabled(), button.text()
    qtbot.mouseClick(button, Qt.LeftButton)


def next_page(qtbot, wiz):
    """Next, once the page allows it (a device settling after a connect keeps it disabled for a moment)."""
    button = wiz.button(QWizard.NextButton)
    qtbot.waitUntil(lambda: button.isVisible() and button.isEnabled(), timeout=60000)
    click(qtbot, button)


def idle(wiz):
    page = wiz.currentPage()
    return getattr(page, "task", None) is None and not wiz.device.busy


def connect(qtbot, wiz):
    click(qtbot, wiz.pages[0].connect_button)
    qtbot.waitUntil(lambda: wiz.pages[0].isComplete(), timeout=60000)


def scan_cylinders(qtbot, wiz, timeout_ms=LONG_MS):
    page = wiz.currentPage()
    n = len(wiz.session.scans)
    click(qtbot, page.scan_button)
    qtbot.waitUntil(lambda: len(wiz.session.scans) == n + 1, timeout=timeout_ms)
    qtbot.waitUntil(lambda: idle(wiz) and bool(wiz.state.segments), timeout=timeout_ms)


def page_image(wiz) -> np.ndarray:
    from PySide6.QtGui import QImage

    img = wiz.grab().toImage().convertToFormat(QImage.Format_RGB888)
    w, h = img.width(), img.height()
    buf = np.frombuffer(img.constBits(), np.uint8, count=img.bytesPerLine() * h).reshape(h, img.bytesPerLine())
    return buf[:, : 3 * w].reshape(h, w, 3).copy()


def save_page(wiz, name) -> np.ndarray:
    SHOTS.mkdir(parents=True, exist_ok=True)
    arr = page_image(wiz)
    import cv2

    cv2.imwrite(str(SHOTS / name), arr[:, :, ::-1])
    return arr


def to_plates(qtbot, window):
    """Open the wizard, connect, scan and solve the cylinders, skip the camera: the plate page."""
    wiz = open_wizard(qtbot, window)
    connect(qtbot, wiz)
    next_page(qtbot, wiz)
    page = wiz.currentPage()
    click(qtbot, page.place_button)
    scan_cylinders(qtbot, wiz)
    click(qtbot, page.solve_button)
    qtbot.waitUntil(lambda: idle(wiz) and wiz.state.light_result is not None, timeout=LONG_MS)
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_CAMERA
    click(qtbot, wiz.currentPage().skip_button)   # a linear camera: no camera calibration
    assert wiz.currentId() == PAGE_PLATE
    return wiz, wiz.currentPage()


def scan_plate(qtbot, wiz, page, k):
    """Place the plate at PLATE_MM[k] (``None``: where it stands) and scan it; waits for the plate's result."""
    n = len(wiz.state.plates)
    if k is not None:
        page.plate_spin.setValue(PLATE_MM[k])
    click(qtbot, page.place_button)
    click(qtbot, page.scan_button)
    try:
        qtbot.waitUntil(lambda: len(wiz.state.plates) == n + 1 and idle(wiz), timeout=LONG_MS)
    except Exception:
        raise AssertionError(f"no plate scan arrived: {page.message.text()!r}; log: "
                             f"{wiz.main.log_view.toPlainText()[-1500:]}") from None


def _mark(marks, label: str) -> None:
    """Record when (wall clock and this process's CPU, seconds) the walk reached ``label``, if asked to."""
    if marks is not None:
        marks.append((label, time.perf_counter(), time.process_time()))


def walk_whole_wizard(qtbot, w, path: Path, marks: list | None = None):
    """The whole wizard on the workstation ``w`` (connected or not), as a user walks it, saving to ``path``.

    Checks on the way: the cylinders' fits, an endpoint re-picked by clicks in the 3D view, the light
    position within 1 mm of the virtual lab's and L(r) within 1 % of its truth over the working range
    (640x480 scans), the plate distances proposed until the range is covered, Back keeping what was done,
    the summary, the saved file and what the workstation took from it.

    ``marks``, if a list, receives ``(step, wall s, CPU s)`` as each step ends (benchmarks/bench_wizard.py).

    Returns
    -------
    the wizard's state (after Finish: the wizard is closed).
    """
    _mark(marks, "start")
    wiz = open_wizard(qtbot, w)
    # 1. connect; with the workstation connected at start the wizard opens on the next step, and Back shows it
    assert wiz.pages[0].port_edit.text() == w.bench.address   # the virtual digitizer's port is filled in
    if w.device.connected:
        if wiz.currentId() != PAGE_CONNECT:
            assert wiz.currentId() == PAGE_CYLINDERS, wiz.currentId()
            click(qtbot, wiz.button(QWizard.BackButton))
        assert wiz.currentId() == PAGE_CONNECT
        qtbot.waitUntil(wiz.pages[0].isComplete, timeout=60000)
    else:
        connect(qtbot, wiz)
    qtbot.waitUntil(lambda: "VD-910" in wiz.pages[0].identity_label.text(), timeout=60000)
    _mark(marks, "connected")
    img = save_page(wiz, "wizard_1_connect.png")
    assert img.std() > 5
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_CYLINDERS
    assert not wiz.button(QWizard.NextButton).isEnabled()   # nothing solved yet

    # 2. light position
    page = wiz.currentPage()
    click(qtbot, page.place_button)
    scan_cylinders(qtbot, wiz)
    _mark(marks, "cylinders scanned and segmented")
    st = wiz.state
    assert len(st.segments) == 3 and not st.problems, st.problems
    assert page.table.rowCount() == 3
    for row in range(3):
        assert float(page.table.item(row, 2).text()) < 0.2       # fit RMS, mm
        assert page.table.item(row, 6).text() == "ok"
    assert w.session.scans[st.cylinder_scan_name].kind == "cylinders"
    assert len(w.session.regions_of(st.cylinder_scan_name, "cylinder")) == 3
    # re-pick cylinder 1's endpoints in the 3D view: clicks at the detected ends
    view = page.view
    qtbot.waitUntil(lambda: view.has_mesh(), timeout=60000)
    page.table.selectRow(0)
    click(qtbot, page.repick_button)
    ends = np.asarray(st.observations[0].endpoints.points_mm, float)
    # a little inside the streak, so that the click lands on the cylinder
    mid = ends.mean(axis=0)
    targets = ends + 0.1 * (mid - ends)
    for x, y in view.world_to_widget(targets):
        qtbot.mouseClick(view.canvas, Qt.LeftButton, pos=QPoint(int(round(x)), int(round(y))))
    assert 0 in st.picks and len(st.picks[0]) == 2, page.message.text()
    assert page.table.item(0, 5).text() == "picked by you"
    rid = st.region_ids[0]
    assert len(w.session.regions[rid].endpoints_px) == 2
    click(qtbot, page.solve_button)
    qtbot.waitUntil(lambda: idle(wiz) and st.light_result is not None, timeout=LONG_MS)
    _mark(marks, "light position solved (after one re-pick)")
    err_mm = np.linalg.norm(st.light_result.position_mm - TRUE_P)
    print(f"\nwizard light position {st.light_result.position_mm} mm, {err_mm:.2f} mm from the truth, "
          f"1 sigma {st.light_result.uncertainty_mm} mm")
    assert err_mm < 1.0
    assert "P = [" in page.result_label.text() and "±" in page.result_label.text()
    assert w.session.light is not None
    qtbot.waitUntil(lambda: _yellow_px(view.screenshot()) > 50, timeout=30000)  # the light drawn in the 3D view
    save_page(wiz, "wizard_2_light_position.png")
    assert wiz.button(QWizard.NextButton).isEnabled()
    next_page(qtbot, wiz)
    # the camera page is optional: this lab's images are linear, Next with no chart scan skips it
    assert wiz.currentId() == PAGE_CAMERA
    assert "Optional" in wiz.currentPage().subTitle() and wiz.button(QWizard.NextButton).isEnabled()
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_PLATE

    # 3. light colour: the plate at successive distances until the range is covered
    page = wiz.currentPage()
    lo, hi = st.working_range_mm
    assert 300 < lo < hi < 900, st.working_range_mm
    advice_before = page.advice.text()
    assert "not covered" in advice_before or "missing" in advice_before.lower()
    scanned = []
    for k in (2, 3, 4, 1, 5):
        if wiz.button(QWizard.NextButton).isEnabled():
            break
        scan_plate(qtbot, wiz, page, k)
        qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
        scanned.append(k)
        _mark(marks, f"plate at {PLATE_MM[k]} mm scanned and sampled")
        if len(scanned) == 1:
            save_page(wiz, "wizard_3a_one_plate.png")
            # one distance: no fit yet, but its L(r) samples are plotted at once
            assert st.attenuation is None and "three" in page.fit_label.text()
            assert "samples_G" in page.plot.series and "fit_G" not in page.plot.series
    assert wiz.button(QWizard.NextButton).isEnabled(), page.advice.text() + page.fit_label.text()
    assert st.coverage.complete and st.attenuation is not None
    # the fitted L(r) against the virtual lab's truth over the working range
    truth = load_scene(scene_path("lab")).light.attenuation
    r = np.linspace(lo, hi, 50)
    rel = np.abs(st.attenuation.attenuation.L(r) / truth.L(r) - 1.0)
    print(f"plates {scanned}: L(r) within {100 * rel.max():.3f} % of the truth over r = {lo:.0f}-{hi:.0f} mm")
    assert rel.max() < 0.01
    assert "kq" in page.fit_label.text()
    assert len(page.plot.series) > 0
    save_page(wiz, "wizard_3b_light_colour.png")
    assert len(w.session.scans_of("plate")) == len(scanned)

    # going back keeps what was done
    click(qtbot, wiz.button(QWizard.BackButton))
    assert wiz.currentId() == PAGE_CAMERA
    click(qtbot, wiz.button(QWizard.BackButton))
    assert wiz.currentId() == PAGE_CYLINDERS and st.light_result is not None
    assert page.table.rowCount() == len(scanned)
    next_page(qtbot, wiz)
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_PLATE and st.attenuation is not None and len(st.plates) == len(scanned)
    next_page(qtbot, wiz)

    # 4. summary: save and finish
    assert wiz.currentId() == PAGE_SUMMARY
    page = wiz.currentPage()
    page.lamp_edit.setText("virtual halogen, bench 1")
    page.path_edit.setText(str(path))
    text = page.text.toPlainText()
    assert "P = [" in text and "kq" in text and "VD-910" in text and "virtual halogen" in text
    save_page(wiz, "wizard_4_summary.png")
    click(qtbot, wiz.button(QWizard.FinishButton))
    qtbot.waitUntil(lambda: not wiz.isVisible(), timeout=30000)
    _mark(marks, "calibration saved, wizard closed")
    doc = json.loads(Path(path).read_text())
    assert doc["format"] == "reflectlab.calibration"
    assert len(doc["attenuation"]["r_bins_mm"]) == len(doc["attenuation"]["L_bins"]) > 50
    # the workstation's log has what the wizard did, and its views show the last scan it made
    log = w.log_view.toPlainText()
    assert f"calibration wizard: scan {st.cylinder_scan_name} received" in log
    assert "calibration wizard: light position [" in log and "calibration wizard: fall-off fitted" in log
    assert w.current_scan == st.plates[-1].name
    assert w.settings.get("calibration/path") == str(path)
    assert w.session.light.attenuation is not None
    return st


def check_an_old_calibration_from_another_digitizer_is_warned_about(w, path: Path, tmp_path: Path) -> None:
    """The wizard's file at ``path``, dated back and from another serial number, loaded into the connected ``w``:
    both are said, and its L(r) samples and curves are in the fit panel's plot."""
    from reflectlab.core.model.calibration import load_calibration

    doc = json.loads(Path(path).read_text())
    cal = load_calibration(path)
    assert cal.lamp == "virtual halogen, bench 1"
    doc["created_utc"] = "2026-01-02T03:04:05Z"
    doc["digitizer"]["serial_number"] = "OTHER-7"
    old = tmp_path / "old_calibration.json"
    old.write_text(json.dumps(doc))
    warnings = w.load_calibration(old)
    assert any("days" in x for x in warnings) and any("OTHER-7" in x for x in warnings), warnings
    assert "OTHER-7" in w.log_view.toPlainText()
    np.testing.assert_allclose(w.session.light.position_mm, cal.light.position_mm)
    # the loaded calibration's L(r) samples and fitted curves are in the fit panel's plot
    assert "samples_G" in w.fit_panel.falloff_plot.series and "fit_G" in w.fit_panel.falloff_plot.series


def _yellow_px(s3d: np.ndarray) -> int:
    """Pixels of the 3D view's light glyphs (yellow sphere, planes, rays)."""
    return int(((s3d[..., 0] > 180) & (s3d[..., 1] > 150) & (s3d[..., 2] < 120)).sum())
