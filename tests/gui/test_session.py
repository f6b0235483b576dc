"""The Qt-free session model: events, atomic versioned persistence, autosave generations."""
from __future__ import annotations

import json

import numpy as np
import pytest

from reflectlab.core.errors import FormatError
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.method.reflectance import fit_reflectance
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.model.session import AutosaveStore, Preview, Session, Signal


@pytest.fixture(scope="module")
def pair():
    """The paper's pair at 96x72 (one bounce): scan, labels, true light."""
    from reflectlab.core.lab.resources import scene_path
    from reflectlab.core.lab.scene import load_scene
    from reflectlab.core.lab.synth import synthesize

    res = synthesize(load_scene(scene_path("paper_pair"), overrides={
        "digitizer": {"width_px": 120, "height_px": 90}, "render": {"bounces": 1, "samples": 8}}))
    t = res.truth["light"]
    light = Light(np.asarray(t["position_mm"], float), None,
                  Attenuation(*(np.asarray(t["attenuation"][k], float) for k in ("kq", "kl", "kc"))), {})
    return res.scan, res.labels, light


def test_signal_connect_emit_disconnect():
    sig, got = Signal(), []
    sig.connect(got.append)
    sig.connect(got.append)  # connecting twice calls once
    sig.emit(3)
    sig.disconnect(got.append)
    sig.emit(4)
    assert got == [3]


def test_events_and_round_trip_with_fit(tmp_path, pair):
    scan, labels, light = pair
    s = Session()
    seen = []
    for name in ("scans_changed", "regions_changed", "region_changed", "fit_changed", "light_changed", "dirty_changed"):
        getattr(s, name).connect(lambda *a, n=name: seen.append(n))
    name = s.add_scan(scan, "object", "paper_pair")
    assert name == "paper_pair-1" and s.dirty
    s.set_light(light)
    region = s.add_region(name, name="white")
    s.set_region_mask(region.id, labels == 1)
    fit = fit_reflectance(scan, labels == 1, light, FitSettings())
    s.set_fit(region.id, fit)
    s.set_preview(Preview(name, np.ones(scan.shape + (3,), np.float32), np.zeros(scan.shape + (3,), np.uint8),
                          {"rmse_codes": 1.5}))
    for ev in ("scans_changed", "regions_changed", "region_changed", "fit_changed", "light_changed", "dirty_changed"):
        assert ev in seen
    folder = s.save(tmp_path / "m.rlsession")
    assert not s.dirty and s.path == folder
    doc = json.loads((folder / "session.json").read_text())
    assert doc["format"] == "reflectlab.session" and doc["version"] == 1
    back = Session.load(folder)
    r = back.regions[region.id]
    assert r.name == "white" and np.array_equal(r.mask, labels == 1)
    np.testing.assert_allclose(r.fit.Rd, fit.Rd)
    assert r.fit.n == pytest.approx(fit.n)
    assert r.fit.counts == fit.counts
    np.testing.assert_array_equal(r.fit.class_map, fit.class_map)
    np.testing.assert_allclose(r.fit.pixels.I_over_L, fit.pixels.I_over_L)
    np.testing.assert_array_equal(back.scans[name].scan.image, scan.image)
    assert back.previews[name].metrics["rmse_codes"] == 1.5
    np.testing.assert_allclose(back.light.attenuation.kq, light.attenuation.kq)
    # a zip archive holds the same session
    z = s.save(tmp_path / "m.zip", remember=False)
    assert Session.load(z).regions[region.id].fit.n == pytest.approx(fit.n)
    # a new region id never collides with a loaded one
    assert back.add_region(name).id > region.id


def test_newer_version_is_refused_with_a_clear_message(tmp_path, pair):
    scan, _, _ = pair
    s = Session()
    s.add_scan(scan)
    folder = s.save(tmp_path / "new.rlsession")
    doc = json.loads((folder / "session.json").read_text())
    doc["version"] = 7
    (folder / "session.json").write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="version 7, written by a newer ReflectLab.*update ReflectLab"):
        Session.load(folder)
    with pytest.raises(FormatError, match="not a ReflectLab session"):
        Session.load(tmp_path)


def test_save_is_atomic_when_writing_fails(tmp_path, pair, monkeypatch):
    scan, labels, _ = pair
    s = Session()
    name = s.add_scan(scan)
    s.add_region(name, mask=labels == 1)
    folder = s.save(tmp_path / "a.rlsession")
    s.add_region(name, mask=labels == 2)

    import reflectlab.core.model.session as mod

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(mod, "atomic_write_json", broken)
    with pytest.raises(OSError):
        s.save(folder)
    monkeypatch.undo()
    assert len(Session.load(folder).regions) == 1  # the previous save is intact
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_autosave_keeps_two_generations_and_recovers_past_a_broken_one(tmp_path, pair):
    scan, labels, _ = pair
    store = AutosaveStore(tmp_path / "auto")
    s = Session()
    name = s.add_scan(scan)
    r = s.add_region(name, mask=labels == 1)
    store.save(s)
    s.set_region_mask(r.id, labels == 2)
    store.save(s)
    assert [p.name for p in store.available()] == ["autosave-1", "autosave-2"]
    rec = store.recover()
    assert np.array_equal(rec.regions[r.id].mask, labels == 2) and rec.dirty
    # a crash that corrupted the newest generation: the older one is recovered
    (store.available()[0] / "session.json").write_text("{ truncated")
    rec = store.recover()
    assert np.array_equal(rec.regions[r.id].mask, labels == 1)
    store.clear()
    assert store.available() == []
    with pytest.raises(FormatError, match="no autosave"):
        store.recover()
