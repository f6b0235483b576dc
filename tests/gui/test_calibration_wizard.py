"""The calibration wizard walked as a user would, against the virtual digitizer (pytest-qt, real X window).

The whole walk uses 640x480 scans (one bounce, 16 samples; the cylinders do not
light each other) on a 12 Mbaud pty, so a scan's transfer takes about 4 s.
The warning paths use 160x120 scans and scene files of deliberately bad
set-ups (tests/scenes/).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt
from PySide6.QtWidgets import QWizard

from reflectlab.app.calibration_wizard import PAGE_CAMERA, PAGE_CYLINDERS, PAGE_PLATE, PAGE_SUMMARY
from reflectlab.app.device_panel import VirtualBench, scan_source_for
from reflectlab.app.main_window import MainWindow
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from screenshots import SHOTS  # noqa: E402  (docs/screenshots only with REFLECTLAB_SCREENSHOTS)

SCENES = Path(__file__).resolve().parents[1] / "scenes"
TRUE_P = np.array([-131.8, -41.4, -112.8])
#: the shipped plate_K scenes' distances from the lamp (mm), placed as plate-at placements
PLATE_MM = {1: 250, 2: 410, 3: 570, 4: 730, 5: 890}
FAST_BAUD = 12_000_000


def make_window(qtbot, app_settings, tmp_path, size, scene="calib_cylinders"):
    bench = VirtualBench(scene=scene, scan_source=scan_source_for(width_px=size[0], height_px=size[1], bounces=1,
                                                                  samples=16),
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
    click(qtbot, wiz.button(QWizard.NextButton))


def idle(wiz):
    page = wiz.currentPage()
    return getattr(page, "task", None) is None and not wiz.device.busy


def connect(qtbot, wiz):
    click(qtbot, wiz.pages[0].connect_button)
    qtbot.waitUntil(lambda: wiz.pages[0].isComplete(), timeout=20000)


def scan_cylinders(qtbot, wiz, timeout_ms=120000):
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


@pytest.fixture
def lab(qtbot, app_settings, tmp_path):
    window = make_window(qtbot, app_settings, tmp_path, (640, 480))
    yield window
    window.close()


def test_whole_wizard_gets_the_light_within_1_mm_and_L_within_1_percent(qtbot, lab, tmp_path):
    w = lab
    wiz = open_wizard(qtbot, w)
    # 1. connect
    assert wiz.pages[0].port_edit.text() == w.bench.address   # the virtual digitizer's port is filled in
    connect(qtbot, wiz)
    assert "VD-910" in wiz.pages[0].identity_label.text()
    img = save_page(wiz, "wizard_1_connect.png")
    assert img.std() > 5
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_CYLINDERS
    assert not wiz.button(QWizard.NextButton).isEnabled()   # nothing solved yet

    # 2. light position
    page = wiz.currentPage()
    click(qtbot, page.place_button)
    scan_cylinders(qtbot, wiz)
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
    qtbot.waitUntil(lambda: view.has_mesh(), timeout=10000)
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
    qtbot.waitUntil(lambda: idle(wiz) and st.light_result is not None, timeout=60000)
    err_mm = np.linalg.norm(st.light_result.position_mm - TRUE_P)
    print(f"\nwizard light position {st.light_result.position_mm} mm, {err_mm:.2f} mm from the truth, "
          f"1 sigma {st.light_result.uncertainty_mm} mm")
    assert err_mm < 1.0
    assert "P = [" in page.result_label.text() and "±" in page.result_label.text()
    assert w.session.light is not None
    qtbot.wait(300)
    s3d = view.screenshot()
    # the light (yellow sphere, planes, rays) is drawn in the 3D view
    yellow = (s3d[..., 0] > 180) & (s3d[..., 1] > 150) & (s3d[..., 2] < 120)
    assert yellow.sum() > 50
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
        page.plate_spin.setValue(PLATE_MM[k])
        click(qtbot, page.place_button)
        n = len(st.plates)
        click(qtbot, page.scan_button)
        qtbot.waitUntil(lambda: len(st.plates) == n + 1 and idle(wiz), timeout=120000)
        qtbot.waitUntil(lambda: idle(wiz), timeout=60000)
        scanned.append(k)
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
    path = tmp_path / "calibration.json"
    page.path_edit.setText(str(path))
    text = page.text.toPlainText()
    assert "P = [" in text and "kq" in text and "VD-910" in text and "virtual halogen" in text
    save_page(wiz, "wizard_4_summary.png")
    click(qtbot, wiz.button(QWizard.FinishButton))
    qtbot.waitUntil(lambda: not wiz.isVisible(), timeout=5000)
    doc = json.loads(path.read_text())
    assert doc["format"] == "reflectlab.calibration"
    assert len(doc["attenuation"]["r_bins_mm"]) == len(doc["attenuation"]["L_bins"]) > 50
    # the workstation's log has what the wizard did, and its views show the last scan it made
    log = w.log_view.toPlainText()
    assert f"calibration wizard: scan {st.cylinder_scan_name} received" in log
    assert "calibration wizard: light position [" in log and "calibration wizard: fall-off fitted" in log
    assert w.current_scan == st.plates[-1].name
    assert w.settings.get("calibration/path") == str(path)
    assert w.session.light.attenuation is not None

    # a later session loads it and is told when it is old or the digitizer differs
    from reflectlab.core.model.calibration import load_calibration

    cal = load_calibration(path)
    np.testing.assert_allclose(cal.light.position_mm, st.light_result.position_mm)
    assert cal.lamp == "virtual halogen, bench 1"
    doc["created_utc"] = "2026-01-02T03:04:05Z"
    doc["digitizer"]["serial_number"] = "OTHER-7"
    old = tmp_path / "old_calibration.json"
    old.write_text(json.dumps(doc))
    warnings = w.load_calibration(old)
    assert any("days" in x for x in warnings) and any("OTHER-7" in x for x in warnings), warnings
    assert "OTHER-7" in w.log_view.toPlainText()
    # the loaded calibration's L(r) samples and fitted curves are in the fit panel's plot
    assert "samples_G" in w.fit_panel.falloff_plot.series and "fit_G" in w.fit_panel.falloff_plot.series


@pytest.fixture
def small_lab(qtbot, app_settings, tmp_path):
    window = make_window(qtbot, app_settings, tmp_path, (160, 120))
    yield window
    window.close()


def _to_cylinders(qtbot, window, scene: str):
    wiz = open_wizard(qtbot, window)
    connect(qtbot, wiz)
    next_page(qtbot, wiz)
    page = wiz.currentPage()
    # what the user does by hand at the bench: this lab-control command puts the bad layout there
    assert window.bench.control(f"place {scene}").startswith("ok")  # a scene file of the bench's scene folder
    scan_cylinders(qtbot, wiz)
    return wiz, page


def test_near_parallel_cylinders_are_measured_by_the_streak_model(qtbot, small_lab):
    # Issue 12: the three planes of near-parallel cylinders meet in a line, but the streaks'
    # intensities still determine the light: the full streak model measures it, and says why.
    wiz, page = _to_cylinders(qtbot, small_lab, "calib_parallel.json")
    assert len(wiz.state.segments) == 3 and not wiz.state.problems
    click(qtbot, page.solve_button)
    qtbot.waitUntil(lambda: idle(wiz), timeout=60000)
    msg = page.message.text()
    res = wiz.state.light_result
    assert res is not None, msg
    assert res.method == "streak-model" and "full streak model" in msg, msg
    err = np.asarray(res.position_mm) - np.array([-131.8, -41.4, -112.8])
    # Within 2 mm of the lab's light at this small size, and inside its stated 2-sigma on every axis:
    # the streak centres lie where L(r) cos^n(beta) peaks, not cos(beta) (the model's centre shift);
    # without it x was 0.40 mm off at a stated 1-sigma of 0.13 mm (now 0.27 mm).
    assert np.linalg.norm(err) < 2.0, (err, res.uncertainty_mm)
    assert np.all(np.abs(err) <= 2.0 * np.asarray(res.uncertainty_mm)), (err, res.uncertainty_mm)
    assert wiz.button(QWizard.NextButton).isEnabled()
    save_page(wiz, "wizard_parallel_streak_model.png")
    wiz.close()


def test_a_cylinder_without_highlight_is_named(qtbot, small_lab):
    wiz, page = _to_cylinders(qtbot, small_lab, "calib_no_highlight.json")
    st = wiz.state
    assert len(st.segments) == 3
    assert list(st.problems) == [1], st.problems          # the middle one (left to right) is matte
    assert "cylinder 2 shows no highlight" in page.message.text()
    assert page.table.item(1, 6).text().startswith("cylinder 2 shows no highlight")
    assert not page.solve_button.isEnabled()
    assert not wiz.button(QWizard.NextButton).isEnabled()
    wiz.close()


def _to_plates(qtbot, window):
    wiz = open_wizard(qtbot, window)
    connect(qtbot, wiz)
    next_page(qtbot, wiz)
    page = wiz.currentPage()
    click(qtbot, page.place_button)
    scan_cylinders(qtbot, wiz)
    click(qtbot, page.solve_button)
    qtbot.waitUntil(lambda: idle(wiz) and wiz.state.light_result is not None, timeout=60000)
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_CAMERA
    click(qtbot, wiz.currentPage().skip_button)   # a linear camera: no camera calibration
    assert wiz.currentId() == PAGE_PLATE
    return wiz, wiz.currentPage()


def _scan_plate(qtbot, wiz, page, k):
    n = len(wiz.state.plates)
    if k is not None:
        page.plate_spin.setValue(PLATE_MM[k])
    click(qtbot, page.place_button)
    click(qtbot, page.scan_button)
    try:
        qtbot.waitUntil(lambda: len(wiz.state.plates) == n + 1 and idle(wiz), timeout=60000)
    except Exception:
        raise AssertionError(f"no plate scan arrived: {page.message.text()!r}; log: "
                             f"{wiz.main.log_view.toPlainText()[-1500:]}") from None


def test_too_few_plate_distances_say_which_is_missing(qtbot, small_lab):
    wiz, page = _to_plates(qtbot, small_lab)
    _scan_plate(qtbot, wiz, page, 3)
    _scan_plate(qtbot, wiz, page, 4)
    st = wiz.state
    assert st.attenuation is None and not st.coverage.complete
    advice = page.advice.text()
    assert "mm" in advice and ("three" in advice or "not covered" in advice), advice
    assert not wiz.button(QWizard.NextButton).isEnabled()
    from layout_checks import clipped_texts

    assert not clipped_texts(page.table), clipped_texts(page.table)  # "plate_at_410mm", not "plate_at_410m..."
    save_page(wiz, "wizard_warning_plates.png")
    # the missing distance completes it
    _scan_plate(qtbot, wiz, page, 2)
    qtbot.waitUntil(lambda: idle(wiz), timeout=60000)
    assert len(st.coverage.distinct_distances_mm) >= 3 and st.attenuation is not None
    # redo: a scan taken out again (it stays in the session) brings the refusal back
    page.table.selectRow(1)
    click(qtbot, page.remove_button)
    qtbot.waitUntil(lambda: idle(wiz), timeout=60000)
    assert len(st.plates) == 2 and st.attenuation is None
    assert len(small_lab.session.scans_of("plate")) == 3
    assert not wiz.button(QWizard.NextButton).isEnabled()
    wiz.close()


def test_the_proposed_plate_distance_is_one_click_away_and_shared_with_the_device_tab(qtbot, small_lab):
    wiz, page = _to_plates(qtbot, small_lab)
    panel = small_lab.device_panel
    target = wiz.state.coverage.target_mm
    assert target is not None and page.proposed_button.isVisible()
    assert f"{target:.0f} mm" in page.proposed_button.text() and f"{target:.0f} mm" in page.advice.text()
    click(qtbot, page.proposed_button)
    assert panel.lab.placement == f"plate_at_{target:g}mm"
    assert panel.plate_spin.value() == pytest.approx(target) and page.plate_spin.value() == pytest.approx(target)
    assert f"{target:.0f} mm from the lamp" in panel.placement_label.text()
    assert "mm from the digitizer" in panel.placement_label.text()
    # one state: the device tab's distance is the wizard's, both ways, also when given from the digitizer
    panel.plate_spin.setValue(700)
    assert page.plate_spin.value() == 700
    page.plate_spin.setValue(450)
    assert panel.plate_spin.value() == 450
    eye = panel.plate_eye_spin.value()
    panel.plate_eye_spin.setValue(eye + 100)
    assert page.plate_spin.value() > 450 + 50
    # the proposed placement scans: its pixels lie around the proposed distance; the page's progress
    # strip shows the scan's progress (the same job as the status bar's), not 0 %
    assert page.progress.text() == ""  # idle: no "0 %" before anything runs
    shown = []
    original = page.progress.setValue
    page.progress.setValue = lambda v: (shown.append((v, page.progress.text())), original(v))[1]
    _scan_plate(qtbot, wiz, page, None)
    page.progress.setValue = original
    assert max(v for v, _ in shown) > 0, shown
    assert any(t.endswith(" %") and t != "0 %" for _, t in shown[1:]), shown
    qtbot.waitUntil(lambda: page.progress.text() == "", timeout=10000)  # idle again once the scan is in
    med = wiz.state.plates[-1].summary()[0]
    assert abs(med - page.plate_spin.value()) < 60, med
    wiz.close()


def test_device_lost_mid_scan_keeps_the_scans_and_reconnects(qtbot, small_lab):
    w = small_lab
    wiz, page = _to_plates(qtbot, w)
    _scan_plate(qtbot, wiz, page, 2)
    assert len(wiz.state.plates) == 1
    page.plate_spin.setValue(PLATE_MM[3])
    click(qtbot, page.place_button)
    w.bench.lab.job().join(60.0)
    click(qtbot, page.scan_button)
    qtbot.waitUntil(lambda: w.device.state in ("scanning", "transferring"), timeout=20000)
    w.bench.control("unplug")
    qtbot.waitUntil(lambda: page.reconnect_button.isVisible(), timeout=30000)
    msg = page.message.text()
    assert "stopped answering" in msg and "kept (1 plate scan)" in msg and "Reconnect" in msg, msg
    assert len(wiz.state.plates) == 1 and len(w.session.scans_of("plate")) == 1
    save_page(wiz, "wizard_warning_device_lost.png")
    w.bench.control("plug")
    click(qtbot, page.reconnect_button)
    qtbot.waitUntil(lambda: w.device.connected and not w.device.busy, timeout=30000)
    qtbot.waitUntil(lambda: not page.reconnect_button.isVisible(), timeout=5000)
    _scan_plate(qtbot, wiz, page, 3)
    assert len(wiz.state.plates) == 2
    wiz.close()


def test_cancelling_the_wizard_keeps_the_scans_and_resumes(qtbot, small_lab):
    w = small_lab
    wiz, page = _to_plates(qtbot, w)
    _scan_plate(qtbot, wiz, page, 2)
    click(qtbot, wiz.button(QWizard.CancelButton))
    qtbot.waitUntil(lambda: w.wizard is None, timeout=5000)
    assert len(w.session.scans_of("cylinders")) == 1 and len(w.session.scans_of("plate")) == 1
    assert w.scan_sink is None
    # scans made after the wizard closed go to the session as usual
    wiz = open_wizard(qtbot, w)
    qtbot.waitUntil(lambda: wiz.currentId() == PAGE_PLATE, timeout=5000)   # resumes on the plate page
    assert len(wiz.state.plates) == 1 and wiz.state.light_result is not None
    wiz.close()


def test_a_later_session_starts_from_the_saved_calibration_and_warns(qtbot, app_settings, tmp_path):
    """A calibration made 40 days ago with another digitizer: loaded at start, warned about twice."""
    import datetime as dt

    from reflectlab.core.model.calibration import Calibration
    from reflectlab.core.model.light_model import Attenuation, Light

    made = (dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=40)).strftime("%Y-%m-%dT%H:%M:%SZ")
    att = Attenuation(np.array([4e-7, 6e-7, 7e-7]), np.array([1.8e-3, 1.9e-3, 2.1e-3]), np.array([2.3, 1.8, 1.8]))
    light = Light(TRUE_P.copy(), np.eye(3) * 0.04, att, {})
    cal = Calibration(light, made, {"model": "ReflectLab VD-910 (virtual)", "serial_number": "OTHER-7",
                                    "firmware": "sim-1.0"}, "lamp A", {"method": "streak"}, {}, [], (400.0, 700.0))
    path = tmp_path / "calibration.json"
    cal.save(path)
    app_settings.set("calibration/path", str(path))
    window = make_window(qtbot, app_settings, tmp_path, (160, 120))
    try:
        assert window.session.light is not None
        np.testing.assert_allclose(window.session.light.position_mm, TRUE_P)
        np.testing.assert_allclose(window.session.light.attenuation.kq, att.kq)
        log = window.log_view.toPlainText()
        assert f"calibration loaded from {path}" in log and "40 days ago" in log, log
        assert "OTHER-7" not in log   # no digitizer connected yet: nothing to compare
        assert not window.session.dirty   # a loaded calibration is not an unsaved change
        qtbot.mouseClick(window.device_panel.connect_button, Qt.LeftButton)
        qtbot.waitUntil(lambda: window.device.connected and not window.device.busy, timeout=20000)
        qtbot.waitUntil(lambda: "OTHER-7" in window.log_view.toPlainText(), timeout=5000)
        assert "recalibrate with the connected one" in window.log_view.toPlainText()
        # a damaged file: a clear error, the session's light untouched
        bad = tmp_path / "bad.json"
        bad.write_text('{"format": "reflectlab.calibration", "version": 1}')
        assert window.load_calibration(bad) == []
        assert "created_utc" in window.log_view.toPlainText()
        np.testing.assert_allclose(window.session.light.position_mm, TRUE_P)
    finally:
        window.close()


def test_closing_the_workstation_with_the_wizard_open_leaves_nothing_behind(qtbot, small_lab):
    w = small_lab
    wiz = open_wizard(qtbot, w)
    connect(qtbot, wiz)
    next_page(qtbot, wiz)
    click(qtbot, wiz.currentPage().place_button)
    click(qtbot, wiz.currentPage().scan_button)   # closed mid-scan
    qtbot.waitUntil(lambda: w.device.busy, timeout=5000)
    w.close()
    qtbot.waitUntil(lambda: not w.tasks.tasks, timeout=10000)
    assert w.wizard is None or not w.wizard.isVisible()


def test_scanning_the_cylinders_again_redoes_the_step_and_the_plates_follow(qtbot, small_lab):
    w = small_lab
    wiz, page = _to_plates(qtbot, w)
    _scan_plate(qtbot, wiz, page, 3)
    st = wiz.state
    first_P = st.light_position_mm.copy()
    first_scan = st.cylinder_scan_name
    click(qtbot, wiz.button(QWizard.BackButton))
    click(qtbot, wiz.button(QWizard.BackButton))   # past the camera page
    assert wiz.currentId() == PAGE_CYLINDERS
    cyl_page = wiz.currentPage()
    cyl_page.table.selectRow(0)
    click(qtbot, cyl_page.repick_button)          # a pick begun, then the cylinders scanned again
    click(qtbot, cyl_page.place_button)
    scan_cylinders(qtbot, wiz)
    assert st.cylinder_scan_name != first_scan and st.light_result is None and st.picks == {}
    assert cyl_page._picking is None and st.working_range_mm is None
    assert not wiz.button(QWizard.NextButton).isEnabled()
    cyl_page.method_combo.setCurrentText("paper")      # a solve that moves P a little
    click(qtbot, cyl_page.solve_button)
    qtbot.waitUntil(lambda: idle(wiz) and st.light_result is not None, timeout=60000)
    assert st.light_result.method == "paper" and not np.allclose(st.light_position_mm, first_P)
    next_page(qtbot, wiz)
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_PLATE
    qtbot.waitUntil(lambda: idle(wiz), timeout=60000)
    # the plate scan is kept and measured again from the new light position
    assert len(st.plates) == 1 and np.allclose(st.plates_light_mm, st.light_position_mm)
    assert st.working_range_mm is not None and st.coverage is not None
    assert len(w.session.scans_of("cylinders")) == 2      # the first cylinder scan stays in the session
    assert np.linalg.norm(st.light_position_mm - first_P) < 5.0
    wiz.close()


def test_the_wizard_and_reflectlab_calibrate_give_the_same_numbers(qtbot, small_lab, tmp_path, capsys):
    """Issue 13: one procedure.  The scans the wizard made, given to the CLI, give the same P, kq, kl, kc and
    uncertainties, bit for bit (both run core/pipelines/calibrate.py)."""
    from reflectlab.core.model.calibration import load_calibration
    from reflectlab.core.cli import main
    from reflectlab.core.io.scan_io import save_scan

    w = small_lab
    wiz, page = _to_plates(qtbot, w)
    for k in (2, 3, 4, 1, 5):
        if wiz.button(QWizard.NextButton).isEnabled():
            break
        _scan_plate(qtbot, wiz, page, k)
        qtbot.waitUntil(lambda: idle(wiz), timeout=60000)
    assert wiz.button(QWizard.NextButton).isEnabled(), page.advice.text() + page.fit_label.text()
    next_page(qtbot, wiz)
    summary = wiz.currentPage()
    wizard_file = tmp_path / "wizard.json"
    summary.path_edit.setText(str(wizard_file))
    click(qtbot, summary.save_button)
    assert wizard_file.is_file(), summary.message.text()
    st = wiz.state
    # the same scans, as folders, through the command line
    folders = []
    for name in [st.cylinder_scan_name] + [p.name for p in st.plates]:
        save_scan(w.session.scans[name].scan, tmp_path / "scans" / name)
        folders.append(str(tmp_path / "scans" / name))
    cli_file = tmp_path / "cli.json"
    code = main(["calibrate", "--cylinders", folders[0], *sum((["--plate", f] for f in folders[1:]), []),
                 "-o", str(cli_file)])
    assert code == 0, capsys.readouterr()
    a, b = load_calibration(wizard_file), load_calibration(cli_file)
    np.testing.assert_array_equal(a.light.position_mm, b.light.position_mm)
    np.testing.assert_array_equal(a.light.position_covariance_mm2, b.light.position_covariance_mm2)
    for k in ("kq", "kl", "kc"):
        np.testing.assert_array_equal(getattr(a.light.attenuation, k), getattr(b.light.attenuation, k))
    assert a.attenuation["uncertainty"] == b.attenuation["uncertainty"]
    assert a.attenuation["covariance"] == b.attenuation["covariance"]
    assert a.working_range_mm == b.working_range_mm and a.coverage == b.coverage
    assert a.attenuation["r_bins_mm"] == b.attenuation["r_bins_mm"]
    # and the workstation's light is that calibration's
    np.testing.assert_array_equal(w.session.light.position_mm, b.light.position_mm)
    np.testing.assert_array_equal(w.session.light.attenuation.kq, b.light.attenuation.kq)
    wiz.close()
