"""Interreflection compensation in the workstation (issue 8), driven with real clicks (pytest-qt, X window).

The scene is the concave corner (two matte grey plates at 90 degrees, each lit by
the other everywhere) synthesised at 160x120 with its own render settings
(3 bounces, 64 samples); the light is the scene's true light, so that the figures
measure the compensation, not the light calibration.  The regions are lassoed in
the photo view around the plates' masks eroded by 3 pixels.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt
from scipy import ndimage

from reflectlab.app.main_window import MainWindow
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.model.session import Session
from reflectlab.core.lab.synth import synthesize
from reflectlab.widgets.photo_view import HEAT_ANCHORS
from screenshots import SHOTS  # noqa: E402  (docs/screenshots only with REFLECTLAB_SCREENSHOTS)

W, H = 160, 120


@pytest.fixture(scope="module")
def corner():
    res = synthesize(load_scene(scene_path("corner"), overrides={"digitizer": {"width_px": W, "height_px": H}}))
    lt = res.truth["light"]
    light = Light(np.asarray(lt["position_mm"], float), None,
                  Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc"))), {})
    truth = {o["name"]: np.asarray(o["material"]["Rd"], float) for o in res.truth["objects"]}
    return res, light, truth


@pytest.fixture
def window(qtbot, app_settings, tmp_path):
    w = MainWindow(settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(w)
    w.resize(1500, 950)
    w.show()
    qtbot.waitExposed(w)
    w.activateWindow()
    qtbot.waitActive(w)
    yield w
    w.close()


def outline(mask: np.ndarray, erode_px: int = 3, points: int = 60):
    m = ndimage.binary_erosion(mask, iterations=erode_px).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(contours, key=len)[:, 0, :].astype(float)
    idx = np.linspace(0, len(c) - 1, points).astype(int)
    return [(float(u), float(v)) for u, v in c[idx]]


def lasso(qtbot, w, uv_points):
    pv = w.photo_view
    pts = [pv.image_to_widget(u, v) for u, v in uv_points]
    qtbot.mousePress(pv.canvas, Qt.LeftButton, Qt.NoModifier, pts[0])
    for p in pts[1:]:
        qtbot.mouseMove(pv.canvas, p)
    qtbot.mouseRelease(pv.canvas, Qt.LeftButton, Qt.NoModifier, pts[-1])


def click(qtbot, widget):
    qtbot.mouseClick(widget, Qt.LeftButton)


def toggle(qtbot, check):
    """Click a check box on its indicator (a plain mouseClick lands on the label's centre, which also works,
    but the indicator is where a user clicks)."""
    qtbot.mouseClick(check, Qt.LeftButton, Qt.NoModifier, QPoint(8, check.height() // 2))


def wait_idle(qtbot, w, timeout_ms=60000):
    qtbot.waitUntil(lambda: not w.tasks.tasks, timeout=timeout_ms)


def setup_corner(qtbot, w, corner):
    """The corner scan, the true light, two matte regions lassoed in the photo view."""
    res, light, truth = corner
    name = w.add_scan(res.scan, "object", "corner")
    w.session.set_light(light)
    wait_idle(qtbot, w)
    qtbot.keyClick(w, Qt.Key_L)                         # lasso
    ids = []
    for i, obj in enumerate(res.object_names):
        if i:
            qtbot.keyClick(w, Qt.Key_N, Qt.ControlModifier | Qt.ShiftModifier)   # new region
        lasso(qtbot, w, outline(res.labels == i + 1))
        rid = w.active_region
        w.session.rename_region(rid, obj)
        assert w.fit_panel.highlight_check.isChecked()
        toggle(qtbot, w.fit_panel.highlight_check)      # matte plates: no highlight to fit
        assert w.session.regions[rid].settings.highlight is False
        ids.append(rid)
    return name, ids


def rd_error(fit, truth_rd):
    return np.abs(np.asarray(fit.Rd) / truth_rd - 1)


def test_compensation_switch_plot_overlay_cancel_errors_save(qtbot, window, corner, tmp_path):
    w = window
    res, light, truth = corner
    scan_name, ids = setup_corner(qtbot, w, corner)
    names = res.object_names
    for rid, obj in zip(ids, names):
        m = w.session.regions[rid].mask
        truth_m = res.labels == names.index(obj) + 1
        assert m.sum() > 0.6 * truth_m.sum() and (m & ~truth_m).sum() == 0

    # 1. detection only (the switch off): Fit all fits each region on its own
    assert not w.fit_panel.compensation_enabled()
    click(qtbot, w.fit_panel.fit_all_button)
    wait_idle(qtbot, w)
    plain = {rid: w.session.regions[rid].fit for rid in ids}
    assert all(f is not None for f in plain.values()), w.log_view.toPlainText()
    for rid, obj in zip(ids, names):
        assert np.all(rd_error(plain[rid], truth[obj]) > 0.05), (obj, plain[rid].Rd)
    assert scan_name not in w.session.compensations

    # 2. the switch on: Fit all runs the compensation over both regions in a worker
    toggle(qtbot, w.fit_panel.compensate_check)
    assert w.fit_panel.compensation_enabled() and w.fit_panel.bounces_spin.value() == 3
    t0 = time.perf_counter()
    click(qtbot, w.fit_panel.fit_all_button)
    assert w.tasks.running("compensation"), "the compensation must run in a worker"
    wait_idle(qtbot, w)
    seconds = time.perf_counter() - t0
    rec = w.session.compensations.get(scan_name)
    assert rec is not None, w.log_view.toPlainText()
    loop = rec.summary["compensation"]
    print(f"\ncompensated fit of the {W}x{H} corner: {seconds:.1f} s in the GUI, {loop['iterations']} iterations, "
          f"changes {loop['change_per_iteration']}")
    assert loop["converged"] and loop["iterations"] <= 10 and loop["bounces"] == 3
    comp = {rid: w.session.regions[rid].fit for rid in ids}
    for rid, obj in zip(ids, names):
        e_plain, e_comp = rd_error(plain[rid], truth[obj]), rd_error(comp[rid], truth[obj])
        print(f"{obj}: Rd error detection only {100 * e_plain.max():.2f}% -> compensated {100 * e_comp.max():.2f}%")
        assert np.all(e_comp < 0.01) and np.all(e_comp < e_plain), (obj, comp[rid].Rd)
        entry = w.session.compensation_of(rid)
        # the loop's iteration 0 is the detection-only fit; the panel's plain fit also carries its budget's
        # corrections (the normals' errors-in-variables and smoothing bias, core/method/fit_budget.py), below
        # 1e-3 here
        np.testing.assert_allclose(entry["initial"]["Rd"], plain[rid].Rd, rtol=1e-3)
    assert rec.summary["surroundings"]["source"].startswith("none")      # nothing else in the room
    # the results text: detection only -> compensated, the loop's figures and the limits
    w._select_region(ids[0])
    qtbot.wait(100)
    text = w.fit_panel.results.toPlainText()
    assert "detection only → compensated" in text and "detection on before compensation" in text
    # the detection-only column is the loop's iteration 0 (within 1e-3 of the plain fit, checked above)
    ini, fin = w.session.compensation_of(ids[0])["initial"]["Rd"], comp[ids[0]].Rd
    assert (f"[{', '.join(f'{x:.3f}' for x in ini)}] → [{', '.join(f'{x:.3f}' for x in fin)}]") in text
    assert f"{loop['iterations']} iterations" in text and "converged" in text
    # the honest state, word for word as the CLI and the JSON have it (issue 12)
    assert loop["status"].startswith("converged after") and loop["status"] in text
    assert "± is the combined 1σ of:" in text and "render_noise" in text
    assert "light from surfaces the digitizer did not see" in text
    assert "limits" in w.log_view.toPlainText()
    # the convergence plot holds every iteration's change and the tolerance line
    cp = w.fit_panel.convergence_plot
    k, ch = cp.series["change"]
    np.testing.assert_allclose(ch, loop["change_per_iteration"])
    np.testing.assert_array_equal(k, np.arange(1, loop["iterations"] + 1))
    assert cp.tolerance == pytest.approx(1e-4)
    assert {f"region_{n}" for n in names} <= set(cp.series)
    assert ch[0] > ch[-1]

    # 3. the overlay: heat-map colours in the regions, nowhere else (photo view), tinted vertices (3D view)
    w._select_region(None)
    qtbot.wait(100)
    before = w.photo_view.grab_image().astype(int)
    toggle(qtbot, w.fit_panel.overlay_check)
    assert w.act_ir_overlay.isChecked()
    qtbot.wait(100)
    after = w.photo_view.grab_image().astype(int)
    heat = w.photo_view.heatmap()
    assert heat is not None and "interreflection / observed" in heat[2] and "%" in heat[2]
    values = heat[0]
    union = w.session.regions[ids[0]].mask | w.session.regions[ids[1]].mask
    assert np.array_equal(np.isfinite(values), union)
    # the corner: the interreflection is a large share everywhere and grows towards the edge
    assert np.nanmin(values) > 1.0 and np.nanmean(values) > 10.0 and np.nanmax(values) < 60.0
    m0, m1 = w.session.regions[ids[0]].mask, w.session.regions[ids[1]].mask
    dist = np.where(m0, ndimage.distance_transform_edt(~m1), ndimage.distance_transform_edt(~m0))
    near, far = union & (dist < 10), union & (dist > 30)
    assert near.sum() > 100 and far.sum() > 100
    assert np.median(values[near]) > 1.3 * np.median(values[far])
    changed = np.abs(after - before).sum(axis=2) > 40
    legend = w.photo_view.heat_legend.geometry()
    changed[legend.top():legend.bottom() + 1, legend.left():legend.right() + 1] = False
    inside = np.zeros(changed.shape, bool)
    vv, uu = np.nonzero(union)
    for v, u in zip(vv, uu):                   # widget pixels of the region pixels (whole pixels only)
        p0, p1 = w.photo_view.image_to_widget(u - 0.5, v - 0.5), w.photo_view.image_to_widget(u + 0.5, v + 0.5)
        inside[max(p0.y(), 0):max(p1.y(), 0), max(p0.x(), 0):max(p1.x(), 0)] = True
    grown = ndimage.binary_dilation(inside, iterations=2)
    assert changed[inside].mean() > 0.9, "the heat map must cover the regions"
    assert changed[~grown].mean() < 0.001, "the heat map must not colour anything outside the regions"
    # and its colours are the heat scale's (close to the blend of the scale over the photo)
    shown = after[inside & changed]
    assert shown.std(axis=0).max() > 5 and w.photo_view.heat_legend.isVisible()
    assert w.photo_view.heat_legend.text().startswith("interreflection / observed")
    sv_cols = w.surface_view.vertex_colors()
    pv_pix = w._meshes[scan_name][3]
    in_reg = union[pv_pix[:, 0], pv_pix[:, 1]]
    base = w._meshes[scan_name][2].astype(int)
    diff3d = np.abs(sv_cols.astype(int) - base).sum(axis=1)
    assert (diff3d[in_reg] > 20).mean() > 0.95 and (diff3d[~in_reg] == 0).all()
    assert any("interreflection" in t for t in w.surface_view.legend_labels())

    # the picture for the README: the overlay in both views, the convergence plot, the results
    w._select_region(ids[0])
    w.fit_panel.plots.setCurrentWidget(cp)
    qtbot.wait(400)
    SHOTS.mkdir(parents=True, exist_ok=True)
    shot = w.screenshot()
    cv2.imwrite(str(SHOTS / "compensation.png"), shot[:, :, ::-1])
    assert shot.std() > 10

    # 4. cancel mid-compensation: the previous (compensated) fits stay
    w.fit_panel.bounces_spin.setValue(2)
    click(qtbot, w.fit_panel.fit_all_button)
    qtbot.waitUntil(lambda: "iteration" in w.progress_label.text(), timeout=30000)
    assert w.tasks.running("compensation")
    click(qtbot, w.cancel_button)
    wait_idle(qtbot, w)
    assert all(w.session.regions[rid].fit is comp[rid] for rid in ids)
    assert w.session.compensations[scan_name] is rec
    assert "cancelled: the previous fits are kept" in w.log_view.toPlainText()

    # 5. a highlight asked of a plate that shows none: fitted, Rs and n reported undetermined with the reason
    #    (issue 12: measured, not refused); then matte again, and the loop's record is that refit's
    w._select_region(ids[1])
    toggle(qtbot, w.fit_panel.highlight_check)           # ask for a highlight the plate does not have
    assert w.session.regions[ids[1]].settings.highlight
    click(qtbot, w.fit_panel.fit_button)                 # Fit region: compensates all regions of the scan
    wait_idle(qtbot, w)
    f1 = w.session.regions[ids[1]].fit
    assert f1.undetermined is not None and "no highlight" in f1.undetermined["reason"]
    # the panel is redrawn in later event-loop turns (main_window._on_fit_changed): wait for it
    qtbot.waitUntil(lambda: "undetermined: the region shows no highlight" in w.fit_panel.results.toPlainText(),
                    timeout=15000)
    assert "failed" not in w.log_view.toPlainText().split("cancelled: the previous fits are kept")[-1]
    # the honest state of a region the compensation carried without a lobe (issue 12): its fit is current
    # (not "fit again"), and its budget states Rd only -- no render-noise row of 0 for Rs and n
    assert not any(w.session.regions[rid].fit_stale for rid in ids)
    text = w.fit_panel.results.toPlainText()
    assert "fit again" not in text, text
    assert set(f1.budget.parameters) == {"Rd"} and np.isnan(f1.n_sigma)
    toggle(qtbot, w.fit_panel.highlight_check)
    click(qtbot, w.fit_panel.fit_button)
    wait_idle(qtbot, w)
    rec = w.session.compensations[scan_name]
    loop = rec.summary["compensation"]
    comp = {rid: w.session.regions[rid].fit for rid in ids}
    # a stated surroundings material without a file says what to do
    w.fit_panel.surroundings_combo.setCurrentText("stated")
    click(qtbot, w.fit_panel.fit_all_button)
    assert "no material is loaded" in w.log_view.toPlainText() and not w.tasks.tasks
    w.fit_panel.surroundings_combo.setCurrentText("fitted")

    # 6. save and reopen: compensated fits, the loop's record and the estimate come back
    folder = tmp_path / "corner.rlsession"
    assert w.save_session_to(folder)
    doc = json.loads((folder / "session.json").read_text())
    assert doc["compensations"][0]["scan"] == scan_name and doc["compensations"][0]["map"]
    qtbot.keyClick(w, Qt.Key_N, Qt.ControlModifier)
    assert not w.session.scans and w.photo_view.heatmap() is None
    assert w.open_session(folder)
    wait_idle(qtbot, w)
    back = w.session
    rb = back.compensations[scan_name]
    assert rb.summary["compensation"]["iterations"] == loop["iterations"]
    assert rb.summary["compensation"]["change_per_iteration"] == loop["change_per_iteration"]
    assert rb.summary["surroundings"] == rec.summary["surroundings"]
    np.testing.assert_array_equal(rb.interreflection_map, rec.interreflection_map)
    for rid in ids:
        np.testing.assert_allclose(back.regions[rid].fit.Rd, comp[rid].Rd)
        assert back.regions[rid].settings.highlight is False
        assert back.compensation_of(rid) == w.session.compensation_of(rid)
    w._select_region(ids[0])
    qtbot.wait(100)
    assert "detection only → compensated" in w.fit_panel.results.toPlainText()
    np.testing.assert_allclose(w.fit_panel.convergence_plot.series["change"][1], loop["change_per_iteration"])
    assert w.photo_view.heatmap() is not None     # the overlay is still on and shows the reopened estimate
    # a plain fit afterwards replaces the compensated one: the region leaves the record
    toggle(qtbot, w.fit_panel.compensate_check)
    assert not w.fit_panel.compensation_enabled()
    click(qtbot, w.fit_panel.fit_button)
    wait_idle(qtbot, w)
    assert back.compensation_of(ids[0]) is None and back.compensation_of(ids[1]) is not None
    qtbot.wait(200)            # the panel is redrawn a few event-loop turns after the fit arrives
    assert "detection only → compensated" not in w.fit_panel.results.toPlainText()


def test_session_format_keeps_compensation_and_reads_older_sessions(tmp_path, corner):
    """The session's optional "compensations" entry round-trips; a session without it still loads."""
    from reflectlab.core.method.compensation import CompensationSettings
    from reflectlab.core.pipelines.measure import RegionInput, measure
    from reflectlab.core.model.fit_result import FitSettings

    res, light, truth = corner
    s = Session()
    name = s.add_scan(res.scan, "object", "corner")
    s.set_light(light)
    regions = [s.add_region(name, name=n, mask=ndimage.binary_erosion(res.labels == i + 1, iterations=2))
               for i, n in enumerate(res.object_names)]
    for r in regions:
        s.set_settings(r.id, FitSettings(highlight=False))
    m = measure(res.scan, [RegionInput(r.name, r.mask, r.settings) for r in regions], light, compensate=True,
                compensation=CompensationSettings(bounces=1, max_iterations=3), scan_name=name,
                region_ids=[r.id for r in regions])
    out = m.result
    events = []
    s.compensation_changed.connect(events.append)
    s.set_compensation(m.record, {r.id: rr.fit for r, rr in zip(regions, m.regions)})
    assert events == [name]
    folder = s.save(tmp_path / "s.rlsession")
    back = Session.load(folder)
    rec = back.compensations[name]
    assert rec.summary["region_ids"] == [r.id for r in regions]
    assert rec.summary["compensation"]["bounces"] == 1
    assert rec.summary["compensation"]["history"][0]["regions"][0]["Rd"] == \
        np.asarray(out.regions[0].initial.Rd).tolist()
    np.testing.assert_array_equal(rec.interreflection_map, out.interreflection_map)
    assert back.regions[regions[0].id].settings.highlight is False
    # an older session (no "compensations" key) loads without one
    doc = json.loads((folder / "session.json").read_text())
    del doc["compensations"]
    (folder / "session.json").write_text(json.dumps(doc))
    assert Session.load(folder).compensations == {}
    # a map of the wrong shape is refused with the file named
    doc["compensations"] = [{"scan": name, "summary": {}, "map": "regions/bad.npy"}]
    np.save(folder / "regions" / "bad.npy", np.zeros((3, 3, 3), np.float32))
    (folder / "session.json").write_text(json.dumps(doc))
    with pytest.raises(Exception, match="bad.npy has shape"):
        Session.load(folder)


def test_results_text_says_stopped_and_shows_the_flags(corner):
    """A loop that stopped without meeting the tolerance and a flagged region read as such in the panel."""
    from reflectlab.app.fit_panel import fit_summary_html
    from reflectlab.core.method.compensation import CompensationSettings, fit_regions, status_text
    from reflectlab.core.pipelines.measure import compensation_record
    from reflectlab.core.model.fit_result import FitSettings

    res, light, truth = corner
    masks = [ndimage.binary_erosion(res.labels == i + 1, iterations=2) for i in range(len(res.object_names))]
    out = fit_regions(res.scan, masks, light, FitSettings(highlight=False), names=list(res.object_names),
                      compensation=CompensationSettings(bounces=1, samples=16, max_iterations=1))
    assert not out.converged and out.stop_reason == "iteration limit"
    rec = compensation_record("corner", [1, 2], out)
    loop = rec.summary["compensation"]
    assert loop["status"] == status_text(loop) and loop["status"].startswith("stopped after 1 iteration")
    entry = dict(rec.summary["regions"]["1"])
    entry["flags"] = ["left_plate: the cosine-fit RMS / Rd rose on compensation from [0.0100] to [0.0300]"]
    text = fit_summary_html("left_plate", out.regions[0].fit, compensation=entry, summary=rec.summary)
    assert "stopped after 1 iteration, last change" in text and "not converged" in text
    assert "converged after" not in text
    assert "rose on compensation" in text
