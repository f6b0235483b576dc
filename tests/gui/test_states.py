"""States the workstation shows must follow the session (issue 14, item 5): the tree's endpoint counts, a
calibration region in the fit panel, a reopened compensated scan, the wizard's note on a re-pick."""
from __future__ import annotations

import numpy as np
import pytest

from reflectlab.app.main_window import MainWindow
from reflectlab.core.model.light_model import Light
from reflectlab.core.model.scan import Scan
from reflectlab.core.model.session import CompensationRecord


@pytest.fixture
def window(qtbot, app_settings, tmp_path):
    w = MainWindow(settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    yield w
    w.close()


def _scan(h=24, w=32):
    v, u = np.mgrid[0:h, 0:w]
    pts = np.stack([u - w / 2.0, v - h / 2.0, np.full((h, w), -600.0)], axis=-1).astype(float)
    img = np.full((h, w, 3), 120, np.uint8)
    return Scan(pts, img, np.array([0.0, 0.0, 20.0]))


def _tree_texts(w) -> dict:
    out = {}
    for item in w._all_items(w.tree.invisibleRootItem()):
        out[item.text(0)] = item.text(1)
    return out


def test_the_tree_never_says_0_endpoints(qtbot, window):
    w = window
    name = w.add_scan(_scan(), "cylinders")
    rid = w.session.add_region(name, "cylinder", "cylinder 1", np.ones((24, 32), bool)).id
    w._refresh_tree()
    assert _tree_texts(w)["cylinder 1"] == "at solve"   # a short cell (endpoints); the whole of it in the tooltip
    item = next(i for i in w._all_items(w.tree.invisibleRootItem()) if i.text(0) == "cylinder 1")
    assert item.toolTip(1) == "cylinder 1: 768 px, endpoints: detected at solve"
    # the light carries its light-position report; the session reads it from there (one copy)
    w.session.set_light(Light(np.zeros(3), document={"light_position": {"cylinders": [
        {"name": "cylinder 1", "endpoints_px": [[1, 2], [3, 4]], "endpoints_source": "detected",
         "axis_point_mm": [0, 0, -600], "axis_direction": [0, 1, 0], "radius_mm": 20.0}]}}))
    w._refresh_tree()
    assert _tree_texts(w)["cylinder 1"] == "detected"
    w.session.set_endpoints(rid, [[5.0, 6.0], [7.0, 8.0]])
    assert _tree_texts(w)["cylinder 1"] == "picked"
    # a cylinder region does not offer a material fit
    w._select_region(rid)
    assert "calibration cylinder region" in w.fit_panel.results.toPlainText()
    assert not w.fit_panel.fit_button.isEnabled()


def test_a_compensated_scan_shows_the_switch_as_its_fits_were_made(qtbot, window):
    w = window
    name = w.add_scan(_scan(), "object")
    assert not w.fit_panel.compensation_enabled()
    w.session.compensations[name] = CompensationRecord(name, {"compensation": {"bounces": 2, "iterations": 3},
                                                              "surroundings": {"source": "none"}})
    w.show_scan(name)
    assert w.fit_panel.compensation_enabled()
    assert w.fit_panel.bounces_spin.value() == 2 and w.fit_panel.surroundings_combo.currentText() == "none"


def test_the_hint_follows_the_state(qtbot, window):
    w = window
    assert "calibrate the light" in w.next_step()
    from reflectlab.core.model.light_model import Attenuation, Light

    w.session.set_light(Light(np.array([0.0, 0.0, 0.0]), None, Attenuation([1e-6] * 3, [0.0] * 3, [1.0] * 3)))
    assert "place the object" in w.next_step()
    name = w.add_scan(_scan(), "object")
    assert "select a region" in w.next_step() and "select a region" in w.hint_label.toolTip()
    w.session.add_region(name, "material", "grey", np.ones((24, 32), bool))
    assert "Fit all" in w.next_step()


def test_a_repick_that_leaves_P_in_place_says_why():
    from types import SimpleNamespace

    from reflectlab.app.calibration_light_position import CylinderPage

    page = SimpleNamespace(_last_solved=(np.array([1.0, 2.0, 3.0]), [None, None, None]))
    res = SimpleNamespace(position_mm=np.array([1.0, 2.0, 3.01]), uncertainty_mm=np.array([0.2, 0.2, 0.2]))
    picks = [[[1.0, 2.0], [3.0, 4.0]], None, None]
    note = CylinderPage._change_note(page, res, picks, "streak")
    assert "streak method" in note and "paper method" in note
    moved = SimpleNamespace(position_mm=np.array([4.0, 2.0, 3.0]), uncertainty_mm=np.array([0.2, 0.2, 0.2]))
    assert "P moved 3.00 mm" in CylinderPage._change_note(page, moved, picks, "paper")
    assert CylinderPage._change_note(page, res, [None, None, None], "streak") == ""
