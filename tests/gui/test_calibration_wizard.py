"""The calibration wizard walked as a user would, against the virtual digitizer (pytest-qt, real X window).

The whole wizard (640x480 scans: the light within 1 mm, L(r) within 1 %) is walked once in the suite, as the
first step of tests/gui/test_day_in_lab.py's day in the lab (the helpers are tests/gui/wizard_walk.py). Here:
the warning paths, the redo and resume paths and the CLI's numbers, on 160x120 scans (one bounce, 16 samples)
on a 12 Mbaud pty, and scene files of deliberately bad set-ups (tests/scenes/).
"""
from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QWizard

from reflectlab.app.calibration_wizard import PAGE_CYLINDERS, PAGE_PLATE
from wizard_walk import (LONG_MS, PLATE_MM, TRUE_P, click, connect, idle, make_window, next_page, open_wizard,
                         save_page, scan_cylinders, scan_plate, to_plates)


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
    qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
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


def test_too_few_plate_distances_say_which_is_missing(qtbot, small_lab):
    wiz, page = to_plates(qtbot, small_lab)
    scan_plate(qtbot, wiz, page, 3)
    scan_plate(qtbot, wiz, page, 4)
    st = wiz.state
    assert st.attenuation is None and not st.coverage.complete
    advice = page.advice.text()
    assert "mm" in advice and ("three" in advice or "not covered" in advice), advice
    assert not wiz.button(QWizard.NextButton).isEnabled()
    from layout_checks import clipped_texts

    assert not clipped_texts(page.table), clipped_texts(page.table)  # "plate_at_410mm", not "plate_at_410m..."
    save_page(wiz, "wizard_warning_plates.png")
    # the missing distance completes it
    scan_plate(qtbot, wiz, page, 2)
    qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
    assert len(st.coverage.distinct_distances_mm) >= 3 and st.attenuation is not None
    # redo: a scan taken out again (it stays in the session) brings the refusal back
    page.table.selectRow(1)
    click(qtbot, page.remove_button)
    qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
    assert len(st.plates) == 2 and st.attenuation is None
    assert len(small_lab.session.scans_of("plate")) == 3
    assert not wiz.button(QWizard.NextButton).isEnabled()
    wiz.close()


def test_the_proposed_plate_distance_is_one_click_away_and_shared_with_the_device_tab(qtbot, small_lab):
    wiz, page = to_plates(qtbot, small_lab)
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
    scan_plate(qtbot, wiz, page, None)
    page.progress.setValue = original
    assert max(v for v, _ in shown) > 0, shown
    assert any(t.endswith(" %") and t != "0 %" for _, t in shown[1:]), shown
    qtbot.waitUntil(lambda: page.progress.text() == "", timeout=10000)  # idle again once the scan is in
    med = wiz.state.plates[-1].summary()[0]
    assert abs(med - page.plate_spin.value()) < 60, med
    wiz.close()


def test_device_lost_mid_scan_keeps_the_scans_and_reconnects(qtbot, small_lab):
    w = small_lab
    wiz, page = to_plates(qtbot, w)
    scan_plate(qtbot, wiz, page, 2)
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
    scan_plate(qtbot, wiz, page, 3)
    assert len(wiz.state.plates) == 2
    wiz.close()


def test_cancelling_the_wizard_keeps_the_scans_and_resumes(qtbot, small_lab):
    w = small_lab
    wiz, page = to_plates(qtbot, w)
    scan_plate(qtbot, wiz, page, 2)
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
    wiz, page = to_plates(qtbot, w)
    scan_plate(qtbot, wiz, page, 3)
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
    qtbot.waitUntil(lambda: idle(wiz) and st.light_result is not None, timeout=LONG_MS)
    assert st.light_result.method == "paper" and not np.allclose(st.light_position_mm, first_P)
    next_page(qtbot, wiz)
    next_page(qtbot, wiz)
    assert wiz.currentId() == PAGE_PLATE
    qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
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
    wiz, page = to_plates(qtbot, w)
    for k in (2, 3, 4, 1, 5):
        if wiz.button(QWizard.NextButton).isEnabled():
            break
        scan_plate(qtbot, wiz, page, k)
        qtbot.waitUntil(lambda: idle(wiz), timeout=LONG_MS)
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
