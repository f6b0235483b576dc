"""File ▸ Export report in the workstation: the same report as ``reflectlab report``, written by a worker."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from reflectlab.app.main_window import MainWindow
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.method.reflectance import fit_reflectance
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import synthesize


@pytest.fixture
def window(qtbot, app_settings, tmp_path):
    w = MainWindow(settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(w)
    w.resize(1280, 800)
    w.show()
    qtbot.waitExposed(w)
    yield w
    w.close()


def _menu_action(window, menu_title: str, text: str):
    for top in window.menuBar().actions():
        if top.text().replace("&", "") == menu_title:
            for a in top.menu().actions():
                if a.text().replace("&", "") == text:
                    return a
    raise AssertionError(f"no {menu_title} ▸ {text}")


def test_file_export_report_writes_the_report_of_the_shown_scan(qtbot, window, tmp_path, monkeypatch):
    over = {"digitizer": {"width_px": 160, "height_px": 120}, "render": {"bounces": 0, "samples": 4}}
    res = synthesize(load_scene(scene_path("paper_pair"), overrides=over))
    lt = res.truth["light"]
    light = Light(np.asarray(lt["position_mm"], float), None,
                  Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc"))), {})
    name = window.add_scan(res.scan, "object", "paper_pair")
    window.session.set_light(light)
    mask = ndimage.binary_erosion(res.labels == 1, iterations=2)
    region = window.session.add_region(name, "material", "white", mask)
    window.session.set_fit(region.id, fit_reflectance(res.scan, mask, light, FitSettings()))

    out = tmp_path / "report"
    monkeypatch.setattr("reflectlab.app.main_window.QFileDialog.getExistingDirectory",
                        lambda *a, **k: str(out))
    _menu_action(window, "File", "Export report…").trigger()
    qtbot.waitUntil(lambda: not window.tasks.tasks and (out / "report.json").is_file(), timeout=120000)
    doc = json.loads((out / "report.json").read_text())
    assert doc["provenance"]["invocation"] == "GUI session"
    assert [m["name"] for m in doc["materials"]] == ["white"] and doc["materials"][0]["plots"]
    assert doc["provenance"]["memory_digests"]          # the unsaved session's scan is hashed in memory
    assert (out / "report.html").is_file() and (out / "report.pdf").is_file()
    assert f"report written: {out / 'report.html'}" in window.log_view.toPlainText()


def test_export_report_without_a_fit_says_what_to_do(qtbot, window, tmp_path):
    assert window.export_report(tmp_path / "r") is None
    assert "fit a region" in window.log_view.toPlainText() and "before writing a report" in \
        window.log_view.toPlainText()
    assert not (tmp_path / "r").exists() and not window.tasks.tasks
