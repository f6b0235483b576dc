"""A measurement day in the workstation (issue 14): connect -> scan -> select -> fit -> preview -> export (every
format) -> save -> restart -> reopen, with the window's geometry checked for clipped text at 1280x800 and
1920x1080 and screenshots written (a temporary folder unless REFLECTLAB_SCREENSHOTS is set).

The lab's light comes from a calibration file (the virtual lab's true light, made today with this digitizer),
loaded at start as a later session would; the virtual digitizer renders 160x120 (one bounce, 16 samples).
"""
from __future__ import annotations

import datetime as dt
import json

import cv2
import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication
from scipy import ndimage

from layout_checks import clipped_texts, overlapping_legends
from reflectlab.app.device_panel import VirtualBench, scan_source_for
from reflectlab.app.main_window import MainWindow
from reflectlab.core.model.calibration import Calibration
from reflectlab.core.io.export.gltf import read_gltf
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import synthesize
from screenshots import SHOTS

W, H = 160, 120
SOURCE = dict(width_px=W, height_px=H, bounces=1, samples=16)
SIZES = ((1280, 800), (1920, 1080))


def _truth():
    res = synthesize(load_scene(scene_path("paper_pair"), overrides={"digitizer": {"width_px": W, "height_px": H},
                                                                    "render": {"bounces": 1, "samples": 16}}))
    lt = res.truth["light"]
    light = Light(np.asarray(lt["position_mm"], float), np.eye(3) * 0.04,
                  Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc"))), {})
    return res.labels, light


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


def _idle(qtbot, w, timeout=240000):
    # generous: the bound only catches a hang; a loaded 2-core CI machine runs a step several times slower
    qtbot.waitUntil(lambda: not w.tasks.tasks and not w.device.busy, timeout=timeout)


def _window(qtbot, app_settings, tmp_path):
    bench = VirtualBench(scene="paper_pair", scan_source=scan_source_for(**SOURCE), scan_seconds=0.3)
    w = MainWindow(bench=bench, settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(w)
    w.resize(*SIZES[0])
    w.show()
    qtbot.waitExposed(w)
    w.activateWindow()
    qtbot.waitActive(w)
    return w


def _check_layout(qtbot, w, name: str) -> None:
    """Resize, screenshot, and fail on any clipped label/button/legend or a legend over the data."""
    for size in SIZES:
        w.resize(*size)
        QApplication.processEvents()
        qtbot.wait(250)
        assert (w.width(), w.height()) == size
        SHOTS.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(SHOTS / f"{name}_{size[0]}x{size[1]}.png"), w.screenshot()[:, :, ::-1])
        bad = clipped_texts(w)
        assert not bad, f"clipped at {size}: {bad}"
        legends = overlapping_legends(w)
        assert not legends, f"legends over the data at {size}: {legends}"
        # the views take most of the window
        views = w.central_area()
        assert views.width() * views.height() > 0.45 * size[0] * size[1], (views.width(), views.height())
    print(f"\nscreenshots of {name}: {SHOTS}")


def test_a_day_in_the_lab(qtbot, app_settings, tmp_path):
    labels, light = _truth()
    made = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    cal = Calibration(light, made, {"model": "ReflectLab VD-910 (virtual)", "serial_number": "VD910-0001",
                                    "firmware": "sim-1.0"}, "lab lamp", {"method": "streak"}, {}, [], (400.0, 800.0))
    cal.save(tmp_path / "calibration.json")
    app_settings.set("calibration/path", str(tmp_path / "calibration.json"))

    w = _window(qtbot, app_settings, tmp_path)
    try:
        log = w.log_view.toPlainText()
        assert "calibration loaded" in log and "calibrate the light" not in log, log
        assert "place the object" in log
        # connect: the virtual digitizer
        w.connect_at_start()
        qtbot.waitUntil(lambda: w.device.connected and w.device.identity is not None, timeout=60000)
        _idle(qtbot, w)
        # scan the object
        qtbot.mouseClick(w.device_panel.scan_button, Qt.LeftButton)
        qtbot.waitUntil(lambda: len(w.session.scans) == 1, timeout=240000)
        obj = next(iter(w.session.scans))
        qtbot.waitUntil(lambda: obj in w._meshes and w._surface_scan == obj, timeout=120000)
        assert "select a region" in w.hint_label.toolTip()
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
        qtbot.wait(300)
        _check_layout(qtbot, w, "day_fit")
        # preview
        qtbot.keyClick(w, Qt.Key_R, Qt.ControlModifier)
        _idle(qtbot, w, 120000)
        assert obj in w.session.previews
        qtbot.wait(300)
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
        np.testing.assert_allclose(back_light.position_mm, light.position_mm)
        assert json.loads((out / "white_report" / "report.json").read_text())["materials"][0]["name"] == "white"
        assert "exported 2 region(s)" in w.log_view.toPlainText()
        # File > Export report: one measurement report of the shown scan (photo, render, both regions)
        w.export_report(tmp_path / "report")
        _idle(qtbot, w, timeout=240000)
        rep = json.loads((tmp_path / "report" / "report.json").read_text())
        assert [m["name"] for m in rep["materials"]] == ["white", "red"] and all(m["plots"] for m in rep["materials"])
        assert rep["provenance"]["invocation"] == "GUI session" and "pixels" in rep["comparison"]
        assert (tmp_path / "report" / "report.html").is_file() and (tmp_path / "report" / "report.pdf").is_file()
        # the context menu of the scan offers the same export, for its fitted regions
        assert w._export_ids_for(("scan", obj)) == [white, red]
        # save
        folder = tmp_path / "day.rlsession"
        assert w.save_session_to(folder)
    finally:
        w.close()

    # restart: the calibration is loaded again, the session reopened where the measurement is
    w = _window(qtbot, app_settings, tmp_path)
    try:
        log = w.log_view.toPlainText()
        assert "calibrate the light" not in log, log
        assert w.open_session(folder)
        _idle(qtbot, w)
        assert w.current_scan == obj and w.active_region in (white, red)
        assert w.session.regions[w.active_region].purpose == "material"
        assert w.fit_panel.fit_button.isEnabled()
        assert "export" in w.hint_label.toolTip().lower()
        qtbot.wait(300)
        _check_layout(qtbot, w, "day_reopened")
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
from layout_checks import clipped_texts, overlapping_legends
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
for p in clipped_texts(w) + ["legend over data: " + x for x in overlapping_legends(w)]:
    print("PROBLEM", p)
gl = w.surface_view.render_widget()
shot = w.surface_view.screenshot()
print("GL", gl.width(), gl.height(), shot.shape[1], shot.shape[0])
area = w.central_area()
print("CENTRAL", area.width() * area.height() / (w.width() * w.height()))
w.close()
"""


def test_nothing_is_cut_at_device_pixel_ratio_2(tmp_path):
    """The fitted window at 1280x800 logical pixels with QT_SCALE_FACTOR=2 (a HiDPI screen): no text cut,
    no legend on the data, the 3D view rendered at the screen's full resolution."""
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
