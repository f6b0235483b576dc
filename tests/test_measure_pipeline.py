"""The measure pipeline (issue 13): one procedure for the CLI, the workstation and batch runs, and
FitSettings' one round trip (to_dict / from_dict, nothing dropped).

The scan is the paper's pair synthesised at 96x72 (one bounce, 16 samples); the light is the true one.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy import ndimage

from reflectlab.core.cli import main
from reflectlab.core.method.compensation import CompensationSettings
from reflectlab.core.errors import FitError, FormatError
from reflectlab.core.io.imageio import write_mask
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.pipelines.measure import RegionInput, measure
from reflectlab.core.method.reflectance import fit_reflectance
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.model.session import Session
from reflectlab.core.lab.synth import save_synth, synthesize


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    res = synthesize(load_scene(scene_path("paper_pair"), overrides={"digitizer": {"width_px": 96, "height_px": 72}}),
                     bounces=1, samples=16, seed=5)
    lt = res.truth["light"]
    light = Light(np.asarray(lt["position_mm"], float), None,
                  Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc"))), {})
    root = tmp_path_factory.mktemp("measure")
    save_synth(res, root / "scan")
    light.save(root / "light.json")
    masks = [ndimage.binary_erosion(res.labels == i, iterations=1) for i in (1, 2)]
    for name, m in zip(("white", "red"), masks):
        write_mask(root / f"{name}.png", m)
    return res.scan, masks, light, root


NON_DEFAULT = FitSettings(beta_threshold_deg=23.5, estimator="paper", interreflection_detection=False,
                          tolerance_sigma=2.5, scales_px=(4, 12), min_cos_alpha=0.2, min_cos_view=0.5,
                          min_diffuse=40, min_highlight=12, highlight=False, min_relative_excess=0.01,
                          saturated="drop")


def test_fit_settings_round_trip_every_field():
    # every field differs from its default, so a field dropped anywhere shows
    default = FitSettings()
    for f in dataclasses.fields(FitSettings):
        assert getattr(NON_DEFAULT, f.name) != getattr(default, f.name), f.name
    d = NON_DEFAULT.to_dict()
    assert set(d) == {f.name for f in dataclasses.fields(FitSettings)}
    assert FitSettings.from_dict(json.loads(json.dumps(d))) == NON_DEFAULT
    assert FitSettings.from_dict({}) == default                       # older documents: the defaults
    with pytest.raises(FormatError, match="unknown setting 'beta_t'"):
        FitSettings.from_dict({"beta_t": 20})
    with pytest.raises(FormatError, match="estimator must be one of default, paper"):
        FitSettings.from_dict({"estimator": "magic"})
    with pytest.raises(FormatError, match="highlight must be true or false"):
        FitSettings.from_dict({"highlight": 1})
    with pytest.raises(FormatError, match="min_diffuse"):
        FitSettings.from_dict({"min_diffuse": 0})
    with pytest.raises(FormatError, match="saturated must be one of censored, drop"):
        FitSettings.from_dict({"saturated": "clip"})


def test_session_keeps_every_fit_setting(small_scan, tmp_path):
    s = Session()
    name = s.add_scan(small_scan, "object", "plane")
    region = s.add_region(name, name="r", mask=np.ones(small_scan.shape, bool))
    s.set_settings(region.id, NON_DEFAULT)
    back = Session.load(s.save(tmp_path / "s.rlsession"))
    assert back.regions[region.id].settings == NON_DEFAULT


def test_measure_is_the_fit_and_the_cli_writes_its_numbers(pair, tmp_path, capsys):
    scan, masks, light, root = pair
    m = measure(scan, [RegionInput("white", masks[0])], light)
    direct = fit_reflectance(scan, masks[0], light, FitSettings())
    f = m.regions[0].fit
    for key in ("Rd", "Rs", "n", "Rd_sigma", "Rs_sigma", "n_sigma"):
        np.testing.assert_array_equal(getattr(f, key), getattr(direct, key), err_msg=key)
    assert m.regions[0].budget is f.budget and f.budget is not None and m.record is None
    assert m.status() == "not compensated"
    assert main(["fit", str(root / "scan"), "--region", str(root / "white.png"), "--light", str(root / "light.json"),
                 "-o", str(tmp_path / "white.json")]) == 0
    doc = json.loads((tmp_path / "white.json").read_text())
    assert doc["Rd"] == np.asarray(f.Rd).tolist() and doc["n"] == f.n
    assert doc["uncertainty"]["Rd"] == np.asarray(f.Rd_sigma).tolist()
    assert FitSettings.from_dict(doc["settings"]) == FitSettings()
    # two regions: the same fits, each with its budget, one materials.json
    assert main(["fit", str(root / "scan"), "--region", str(root / "white.png"), "--region", str(root / "red.png"),
                 "--light", str(root / "light.json"), "-o", str(tmp_path / "materials.json")]) == 0
    mats = json.loads((tmp_path / "materials.json").read_text())["materials"]
    assert mats[0]["Rd"] == doc["Rd"] and mats[0]["uncertainty_budget"] == doc["uncertainty_budget"]


def test_measure_compensated_returns_the_record_and_files_without_times(pair, tmp_path):
    scan, masks, light, _ = pair
    cs = CompensationSettings(bounces=1, samples=16, max_iterations=3)
    regions = [RegionInput("white", masks[0], mask_file="white.png"), RegionInput("red", masks[1])]
    m = measure(scan, regions, light, compensate=True, compensation=cs, scan_name="pair-1", region_ids=[7, 9])
    assert m.compensated and m.record.scan_name == "pair-1"
    summary = m.record.summary
    assert summary["region_ids"] == [7, 9] and set(summary["regions"]) == {"7", "9"}
    entry = summary["regions"]["7"]
    assert entry["name"] == "white" and entry["uncertainty_budget"] is not None
    assert entry["initial"]["Rd"] == np.asarray(m.regions[0].initial.Rd).tolist()
    assert entry["uncertainty"]["Rd"] == np.asarray(m.regions[0].sigma("Rd")).tolist()
    assert m.record.interreflection_map.shape == scan.shape + (3,)
    assert m.regions[0].budget is m.regions[0].compensation.budget
    files = m.save(tmp_path / "a" / "materials.json", timings=False)
    assert [p.name for p in files] == ["materials.white.classes.png", "materials.red.classes.png",
                                       "materials.interreflection.npy", "materials.json"]
    doc = json.loads(files[-1].read_text())
    assert not {"seconds", "render_seconds", "phase_seconds"} & set(doc["compensation"])
    assert doc["materials"][0]["region_mask"] == "white.png"
    # the same inputs again: the same file, bit for bit
    again = measure(scan, regions, light, compensate=True, compensation=cs, scan_name="pair-1", region_ids=[7, 9])
    files2 = again.save(tmp_path / "b" / "materials.json", timings=False)
    for p, q in zip(files, files2):
        assert p.read_bytes() == q.read_bytes(), p.name
    assert "seconds" in json.loads(m.save(tmp_path / "c" / "materials.json")[-1].read_text())["compensation"]


def test_measure_refuses_bad_regions(pair):
    scan, masks, light, _ = pair
    with pytest.raises(FitError, match="no region given"):
        measure(scan, [], light)
    with pytest.raises(FitError, match="names must be unique"):
        measure(scan, [RegionInput("a", masks[0]), RegionInput("a", masks[1])], light)
    with pytest.raises(FitError, match="selects no pixel"):
        measure(scan, [RegionInput("a", np.zeros(scan.shape, bool))], light)
    with pytest.raises(FitError, match="masks must match the scan pixel for pixel"):
        measure(scan, [RegionInput("a", np.ones((3, 3), bool))], light)
    with pytest.raises(FitError, match="overlap in"):
        measure(scan, [RegionInput("a", masks[0]), RegionInput("b", masks[0] | masks[1])], light)
    # overlapping regions may be fitted independently when the caller allows it (the workstation)
    m = measure(scan, [RegionInput("a", masks[0]), RegionInput("b", masks[0])], light, disjoint=False, budget=False)
    np.testing.assert_array_equal(m.regions[0].fit.Rd, m.regions[1].fit.Rd)
