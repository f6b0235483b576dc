"""A measurement day in the workstation (issue 14): connect -> calibrate (the whole calibration wizard) -> scan ->
select -> fit -> preview -> export (every format) -> report -> save -> restart -> reopen, with the window's geometry
checked for clipped text at 1280x800 and 1920x1080 and screenshots written (a temporary folder unless
REFLECTLAB_SCREENSHOTS is set).

The calibration is the wizard's, walked as a user would (tests/gui/wizard_walk.py, with its accuracy checks:
this is the suite's one whole-wizard walk): the cylinders and the white plate are scanned at 640x480, the object
at 160x120 (one bounce, 16 samples), on a 12 Mbaud pty.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication, QMessageBox
from scipy import ndimage

from layout_checks import clipped_texts, overlapping_legends, sideways_scrolled
from reflectlab.app.device_panel import VirtualBench, scan_source_for
from reflectlab.app.main_window import MainWindow
from reflectlab.core.io.export.gltf import read_gltf
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import synthesize
from screenshots import SHOTS
from wizard_walk import (FAST_BAUD, LONG_MS, TRUE_P, check_an_old_calibration_from_another_digitizer_is_warned_about,
                         walk_whole_wizard)

W, H = 160, 120
SOURCE = dict(width_px=W, height_px=H, bounces=1, samples=16)
#: the calibration's scans: the size at which the wizard's light is within 1 mm and L(r) within 1 %
CALIBRATION_SOURCE = dict(width_px=640, height_px=480, bounces=1, samples=16)
SIZES = ((1280, 800), (1920, 1080))


def _labels():
    """The object's true labels (1 white, 2 red) at the object scans' size: where the user's lasso goes."""
    res = synthesize(load_scene(scene_path("paper_pair"), overrides={"digitizer": {"width_px": W, "height_px": H},
                                                                    "render": {"bounces": 1, "samples": 16}}))
    return res.labels


def _bench_source():
    """The virtual lab's scans: the calibration targets at 640x480, anything else (the object) at 160x120."""
    calibration, obj = scan_source_for(**CALIBRATION_SOURCE), scan_source_for(**SOURCE)

    def source(scene: str, progress=None, cancel=None):
        stem = Path(scene).stem
        chosen = calibration if stem.startswith(("calib_", "plate_")) else obj
        return chosen(scene, progress=progress, cancel=cancel)

    source.takes_scene_paths = True
    return source


def _outline(mask, erode_px=3, points=60):
    m = ndimage.binary_erosion(mask, iterations=erode_px).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(contours, key=len)[:, 0, :].astype(float)
    idx = np.linspace(0, len(c) - 1, points).astype(int)
    return [(float(u), float(v)) for u, v in c[idx]]


def _lasso(qtbot, w, uv_points):
    pv = w.photo_view
    pts = [pv.image_to_widget(u, v) for u, v in uv_points]
    qtbot.mousePress(pv.canvas, Qt.LeftButton, Qt.NoModifier, pts[0])
    for p in pts[1:]:
        qtbot.mouseMove(pv.canvas, p)
    qtbot.mouseRelease(pv.canvas, Qt.LeftButton, Qt.NoModifier, pts[-1])


def _idle(qtbot, w, timeout=LONG_MS):
    # generous: the bound only catches a hang; a loaded 2-core CI machine runs a step several times slower
    qtbot.waitUntil(lambda: not w.tasks.tasks and not w.device.busy, timeout=timeout)


def _window(qtbot, app_settings, tmp_path):
    bench = VirtualBench(scene="calib_cylinders", scan_source=_bench_source(), baud=FAST_BAUD, scan_seconds=0.3)
    w = MainWindow(bench=bench, settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(w)
    w.resize(*SIZES[0])
    w.show()
    qtbot.waitExposed(w)
    w.activateWindow()
    qtbot.waitActive(w)
    return w


def _check_layout(qtbot, w, name: str) -> None:
    """Resize, screenshot, and fail on any clipped label/button/legend, a legend over the data, or a panel that
    scrolls sideways; the left docks (Session, Device, Log share the area as tabs) are each brought up."""
    docks = (w.session_dock, w.device_dock, w.log_dock)
    for size in SIZES:
        w.resize(*size)
        QApplication.processEvents()
        qtbot.waitUntil(lambda: (w.width(), w.height()) == size, timeout=30000)
        for dock in docks:
            dock.raise_()
            QApplication.processEvents()
            qtbot.waitUntil(lambda: dock.widget().isVisible(), timeout=30000)
            if dock is w.device_dock:
                SHOTS.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(SHOTS / f"{name}_device_{size[0]}x{size[1]}.png"), w.screenshot()[:, :, ::-1])
            bad = clipped_texts(w) + sideways_scrolled(w)
            if bad:
                cv2.imwrite(str(SHOTS / f"{name}_{dock.windowTitle()}_{size[0]}x{size[1]}_FAILED.png"),
                            w.screenshot()[:, :, ::-1])
            assert not bad, f"clipped at {size} with the {dock.windowTitle()} dock up: {bad}"
        w.session_dock.raise_()
        QApplication.processEvents()
        SHOTS.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(SHOTS / f"{name}_{size[0]}x{size[1]}.png"), w.screenshot()[:, :, ::-1])
        legends = overlapping_legends(w)
        assert not legends, f"legends over the data at {size}: {legends}"
        # the views take most of the window
        views = w.central_area()
        assert views.width() * views.height() > 0.45 * size[0] * size[1], (views.width(), views.height())
    print(f"\nscreenshots of {name}: {SHOTS}")


def test_a_day_in_the_lab(qtbot, app_settings, tmp_path, monkeypatch):
    labels = _labels()
    # nothing in the day asks a question: one that did would block the walk in its modal loop
    asked = []
    monkeypatch.setattr(QMessageBox, "question", lambda *a, **k: asked.append(a[1:3]) or QMessageBox.No)
    w = _window(qtbot, app_settings, tmp_path)
    try:
        assert "calibrate the light" in w.log_view.toPlainText()   # a first start: nothing calibrated yet
        # connect: the virtual digitizer, as a plain start does
        w.connect_at_start()
        qtbot.waitUntil(lambda: w.device.connected and w.device.identity is not None, timeout=60000)
        _idle(qtbot, w)
        # calibrate: the whole wizard (cylinders, light position, camera skipped, plates, summary, Finish)
        calibration = tmp_path / "calibration.json"
        st = walk_whole_wizard(qtbot, w, calibration)
        light = w.session.light
        assert np.linalg.norm(light.position_mm - TRUE_P) < 1.0 and light.attenuation is not None
        # place the object in the virtual lab from the Device tab, and scan it
        w.device_dock.raise_()
        panel = w.device_panel
        panel.object_combo.setCurrentText("paper_pair")
        qtbot.mouseClick(panel.place_object_button, Qt.LeftButton)
        qtbot.waitUntil(lambda: w.bench.placement.startswith("paper_pair"), timeout=30000)
        n_scans = len(w.session.scans)
        qtbot.mouseClick(panel.scan_button, Qt.LeftButton)
        qtbot.waitUntil(lambda: len(w.session.scans) == n_scans + 1, timeout=LONG_MS)
        obj = list(w.session.scans)[-1]
        assert w.session.scans[obj].kind == "object" and w.session.scans[obj].scan.shape == (H, W), obj
        qtbot.waitUntil(lambda: obj in w._meshes and w._surface_scan == obj, timeout=LONG_MS)
        assert "select a region" in w.hint_label.toolTip()
        w.session_dock.raise_()
        # select: white and red by lasso in the photo
        qtbot.keyClick(w, Qt.Key_L)
        _lasso(qtbot, w, _outline(labels == 1))
        white = w.active_region
        w.session.rename_region(white, "white")
        qtbot.keyClick(w, Qt.Key_N, Qt.ControlModifier | Qt.ShiftModifier)
        red = w.active_region
        _lasso(qtbot, w, _outline(labels == 2))
        w.session.rename_region(red, "red")
        # fit
        qtbot.keyClick(w, Qt.Key_F, Qt.ControlModifier | Qt.ShiftModifier)
        _idle(qtbot, w)
        assert w.session.regions[white].fit is not None and w.session.regions[red].fit is not None, \
            w.log_view.toPlainText()
        w._select_region(white)
        _check_layout(qtbot, w, "day_fit")
        # preview
        qtbot.keyClick(w, Qt.Key_R, Qt.ControlModifier)
        _idle(qtbot, w)
        assert obj in w.session.previews
        _check_layout(qtbot, w, "day_preview")
        # export every format from the dialog (File > Export material(s)...)
        out = tmp_path / "export"
        wanted = [("gltf", ".glb", True), ("gltf", ".gltf", False), ("usda", ".usda", True), ("mtlx", ".mtlx", True),
                  ("mtl", ".obj", True), ("vtk", ".vtp", True), ("light", ".json", True), ("report", "", False)]
        for fmt, suffix, combine in wanted:
            w.act_export.trigger()
            dialog = w._export_dialog
            qtbot.waitUntil(dialog.isVisible, timeout=30000)
            dialog.folder_edit.setText(str(out))
            dialog.set_format(fmt, suffix or None)
            (dialog.combine_radio if combine else dialog.separate_radio).setChecked(True)
            assert "Limits" in dialog.info_label.text()
            if fmt == "gltf" and combine:
                cv2.imwrite(str(SHOTS / "export_dialog.png"), _grab(dialog))
                assert not clipped_texts(dialog), clipped_texts(dialog)
            assert dialog.checked_ids() == [white, red]
            dialog.accept()
            _idle(qtbot, w)
            assert not asked, (fmt, suffix, asked)
        names = sorted(p.name for p in out.iterdir())
        scan_file = obj.replace(" ", "_")
        for expected in (f"{scan_file}.glb", "white.gltf", "red.gltf", f"{scan_file}.usda", f"{scan_file}.mtlx",
                         f"{scan_file}.obj", f"{scan_file}.mtl", f"{scan_file}.vtp", f"{scan_file}_light.json",
                         "white_report", "red_report"):
            assert expected in names, (expected, names, w.log_view.toPlainText()[-2000:])
        materials, mesh = read_gltf(out / f"{scan_file}.glb")
        assert [m.name for m in materials] == ["white", "red"] and mesh is not None
        np.testing.assert_allclose(materials[0].Rd, w.session.regions[white].fit.Rd, rtol=1e-6)
        from reflectlab.exporters.vtk_scene import load_scene_parts

        back_light, parts = load_scene_parts(out / f"{scan_file}.vtp")
        assert [m.name for m, _ in parts] == ["white", "red"]
        np.testing.assert_allclose(back_light.position_mm, st.light_result.position_mm)
        assert json.loads((out / "white_report" / "report.json").read_text())["materials"][0]["name"] == "white"
        assert "exported 2 region(s)" in w.log_view.toPlainText()
        # File > Export report: one measurement report of the shown scan (photo, render, both regions)
        w.export_report(tmp_path / "report")
        _idle(qtbot, w)
        rep = json.loads((tmp_path / "report" / "report.json").read_text())
        assert [m["name"] for m in rep["materials"]] == ["white", "red"] and all(m["plots"] for m in rep["materials"])
        assert rep["provenance"]["invocation"] == "GUI session" and "pixels" in rep["comparison"]
        assert (tmp_path / "report" / "report.html").is_file()
        # the report of the day: one A4 page (page objects are /Type /Page; the tree's root is /Pages)
        assert len(re.findall(rb"/Type\s*/Page\b(?!s)", (tmp_path / "report" / "report.pdf").read_bytes())) == 1
        # the context menu of the scan offers the same export, for its fitted regions
        assert w._export_ids_for(("scan", obj)) == [white, red]
        # save
        folder = tmp_path / "day.rlsession"
        assert w.save_session_to(folder)
    finally:
        w.close()

    # restart: the wizard's calibration is loaded again, the digitizer connected, the session reopened
    w = _window(qtbot, app_settings, tmp_path)
    try:
        log = w.log_view.toPlainText()
        assert f"calibration loaded from {calibration}" in log and "calibrate the light" not in log, log
        np.testing.assert_allclose(w.session.light.position_mm, st.light_result.position_mm)
        assert "place the object" in log
        w.connect_at_start()
        qtbot.waitUntil(lambda: w.device.connected and w.device.identity is not None, timeout=60000)
        assert w.open_session(folder)
        _idle(qtbot, w)
        assert w.current_scan == obj and w.active_region in (white, red)
        assert w.session.regions[w.active_region].purpose == "material"
        assert w.fit_panel.fit_button.isEnabled()
        assert "export" in w.hint_label.toolTip().lower()
        qtbot.waitUntil(lambda: obj in w._meshes, timeout=LONG_MS)
        _check_layout(qtbot, w, "day_reopened")
        # a calibration file dated back and from another digitizer: both are said when it is loaded
        check_an_old_calibration_from_another_digitizer_is_warned_about(w, calibration, tmp_path)
    finally:
        w.close()


def _grab(widget) -> np.ndarray:
    from PySide6.QtGui import QImage

    img = widget.grab().toImage().convertToFormat(QImage.Format_RGB888)
    arr = np.frombuffer(img.constBits(), np.uint8, img.sizeInBytes()).reshape(img.height(), img.bytesPerLine())
    return arr[:, :img.width() * 3].reshape(img.height(), img.width(), 3)[:, :, ::-1].copy()


DPR2_SCRIPT = r"""
import sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from PySide6.QtWidgets import QApplication
app = QApplication([])
from layout_checks import clipped_texts, overlapping_legends, sideways_scrolled
from reflectlab.app.main_window import MainWindow
from reflectlab.app.settings import AppSettings
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import synthesize

res = synthesize(load_scene(scene_path("paper_pair"), overrides={"digitizer": {"width_px": 160, "height_px": 120},
                                                                "render": {"bounces": 1, "samples": 16}}))
lt = res.truth["light"]
light = Light(np.asarray(lt["position_mm"], float), None,
              Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc"))), {})
w = MainWindow(settings=AppSettings(sys.argv[2]), autosave_dir=sys.argv[3], confirm_close=False)
w.resize(1280, 800)
w.show()

def pump(seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        app.processEvents()
        time.sleep(0.01)

w.session.set_light(light)
scan = w.add_scan(res.scan, "object")
for label, name in ((1, "white"), (2, "red")):
    rid = w.new_region()
    w.session.set_region_mask(rid, res.labels == label)
    w.session.rename_region(rid, name)
w.fit_all()
end = time.monotonic() + 90
while (w.tasks.tasks or scan not in w._meshes) and time.monotonic() < end:
    pump(0.1)
w._select_region(min(w.session.regions))
pump(1.0)
print("DPR", w.devicePixelRatioF())
print("SIZE", w.width(), w.height())
for dock in (w.session_dock, w.device_dock, w.log_dock):
    dock.raise_()
    pump(0.5)
    for p in clipped_texts(w) + sideways_scrolled(w) + ["legend over data: " + x for x in overlapping_legends(w)]:
        print("PROBLEM", dock.windowTitle(), p)
w.session_dock.raise_()
pump(0.5)
gl = w.surface_view.render_widget()
shot = w.surface_view.screenshot()
print("GL", gl.width(), gl.height(), shot.shape[1], shot.shape[0])
area = w.central_area()
print("CENTRAL", area.width() * area.height() / (w.width() * w.height()))
w.close()
"""


def test_nothing_is_cut_at_device_pixel_ratio_2(tmp_path):
    """The fitted window at 1280x800 logical pixels with QT_SCALE_FACTOR=2 (a HiDPI screen), with each left dock
    up: no text cut, no panel scrolled sideways, no legend on the data, the 3D view rendered at the screen's
    full resolution."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, QT_SCALE_FACTOR="2", QT_API="pyside6")
    out = subprocess.run([sys.executable, "-c", DPR2_SCRIPT, str(Path(__file__).parent), str(tmp_path / "s.ini"),
                          str(tmp_path / "autosave")], capture_output=True, text=True, timeout=240, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.splitlines()
    assert "DPR 2.0" in lines and "SIZE 1280 800" in lines, out.stdout
    problems = [ln for ln in lines if ln.startswith("PROBLEM")]
    assert not problems, problems
    gl = next(ln for ln in lines if ln.startswith("GL")).split()[1:]
    w, h, sw, sh = (int(x) for x in gl)
    assert (sw, sh) == (2 * w, 2 * h), gl   # VTK renders every device pixel
    assert float(next(ln for ln in lines if ln.startswith("CENTRAL")).split()[1]) > 0.45
