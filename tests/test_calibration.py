"""The calibration file, its warnings, the working range and the plate coverage (core/model/calibration.py),
and ``reflectlab calibrate`` / ``reflectlab calibration-info`` end to end on the virtual lab."""
from __future__ import annotations

import datetime as dt
import json
import time

import numpy as np
import pytest

from analytic_lab import Lab, Plane, render
from reflectlab.core.model import calibration as C
from reflectlab.core.model.calibration import (Calibration, calibration_from, calibration_warnings, load_calibration,
    plate_coverage, working_range_mm)
from reflectlab.core.errors import CalibrationError, FormatError
from reflectlab.core.method.light_color import (AttenuationFit, fit_attenuation, plate_pixel_distances_mm,
                                                plate_samples)
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.method.light_position import LightPositionResult

P_TRUE = np.array([-131.8, -41.4, -112.8])
DEVICE = {"model": "ReflectLab virtual digitizer", "serial_number": "VL-0001", "firmware": "sim-1.2"}


def _fake_results():
    """A LightPositionResult and an AttenuationFit with distinct, non-round numbers."""
    cov = np.array([[0.11, 0.01, 0.02], [0.01, 0.23, 0.03], [0.02, 0.03, 0.37]]) / 3.0
    lp = LightPositionResult(P_TRUE + 1 / 3, cov, "streak", 4.2, np.full((3, 3), 40.0), 1.1, "unit", 100, 2,
                             P_TRUE, "test", [], np.array([0.0, 0.0, 20.0]), "scan-a")
    att = Attenuation([4e-7 / 3, 6e-7, 7e-7], [1.8e-3, 1.9e-3 / 7, 2.1e-3], [2.3, 1.8, 1.8 / 9])
    fit = AttenuationFit(att, np.stack([np.diag([1e-18, 1e-12, 1e-6])] * 3), np.full(3, 0.001), np.full(3, 0.01),
                         np.full(3, 0.002), np.full(3, 0.003), np.array([180.0, 1000.0]), [], 5000, 100, 20.0,
                         5.0, 0.002)
    return lp, fit


def _cal(now="2026-11-03T09:12:00Z"):
    lp, fit = _fake_results()
    return calibration_from(lp, fit, digitizer=DEVICE, lamp="halogen 50 W", working_range_mm=(380.5, 690.25),
                            scans=[{"kind": "cylinders", "scan_id": "scan-a", "placement": {"scene": "x"}}],
                            now=now)


# -- file -------------------------------------------------------------------------------
def test_round_trip_full_precision(tmp_path):
    cal = _cal()
    path = tmp_path / "calibration.json"
    cal.save(path)
    doc = json.loads(path.read_text())
    assert doc["format"] == "reflectlab.calibration" and doc["version"] == 1
    assert doc["created_utc"] == "2026-11-03T09:12:00Z"
    back = load_calibration(path)
    assert isinstance(back.light, Light)
    assert np.array_equal(back.light.position_mm, cal.light.position_mm)       # bit for bit
    assert np.array_equal(back.light.position_covariance_mm2, cal.light.position_covariance_mm2)
    for k in ("kq", "kl", "kc"):
        assert np.array_equal(getattr(back.light.attenuation, k), getattr(cal.light.attenuation, k))
    assert back.digitizer == {"model": DEVICE["model"], "serial_number": "VL-0001", "firmware": "sim-1.2"}
    assert back.lamp == "halogen 50 W" and back.working_range_mm == (380.5, 690.25)
    assert back.scans[0]["scan_id"] == "scan-a"
    assert back.light_position["scan_id"] == "scan-a" and back.attenuation["counts"]["used"] == 5000
    assert back.to_dict() == doc
    # The light it holds is a complete light.json document too.
    light_doc = back.light.to_dict()
    assert light_doc["format"] == "reflectlab.light" and "light_position" in light_doc
    assert light_doc["attenuation"]["counts"]["used"] == 5000


def test_every_light_option_takes_a_calibration_file(tmp_path):
    from reflectlab.core.model.light_file import load_light

    cal = _cal()
    path = tmp_path / "calibration.json"
    cal.save(path)
    light = load_light(path)
    np.testing.assert_array_equal(light.position_mm, cal.light.position_mm)
    np.testing.assert_array_equal(light.position_covariance_mm2, cal.light.position_covariance_mm2)
    for k in ("kq", "kl", "kc"):
        np.testing.assert_array_equal(getattr(light.attenuation, k), getattr(cal.light.attenuation, k))
    # other formats still get the light file's message; a damaged calibration file its own
    other = tmp_path / "material.json"
    other.write_text('{"format": "reflectlab.material", "version": 1}')
    with pytest.raises(FormatError, match="is not a light file"):
        load_light(other)
    bad = tmp_path / "bad_calibration.json"
    bad.write_text('{"format": "reflectlab.calibration", "version": 1}')
    with pytest.raises(FormatError, match="created_utc"):
        load_light(bad)


def test_age_days():
    cal = _cal()
    assert cal.age_days("2026-11-13T09:12:00Z") == pytest.approx(10.0)
    assert cal.age_days(dt.datetime(2026, 11, 4, 9, 12, tzinfo=dt.timezone.utc)) == pytest.approx(1.0)
    assert 0 <= _cal(now=None).age_days() < 0.01


def test_newer_version_refused(tmp_path):
    path = tmp_path / "c.json"
    _cal().save(path)
    doc = json.loads(path.read_text())
    doc["version"] = 2
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="version 2, written by a newer ReflectLab.*update ReflectLab"):
        load_calibration(path)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("light"), "lacks the required key 'light'"),
    (lambda d: d.pop("created_utc"), "lacks the required key 'created_utc'"),
    (lambda d: d.update(created_utc="last tuesday"), "is not an ISO 8601 time"),
    (lambda d: d["light"].update(position_mm=[1, 2]), "light.position_mm must be a list of 3 finite numbers"),
    (lambda d: d["light"].pop("kq"), "lacks the required key 'kq'"),
    (lambda d: d["light"].update(position_covariance_mm2=[[1]]), "3x3 matrix"),
    (lambda d: d.update(working_range_mm=[700, 300]), "0 < lo < hi"),
    (lambda d: d["light"].update(kq=[0, 0, 0], kl=[0, 0, 0], kc=[0, 0, 0]), "1/L\\(r\\).* must be positive"),
    (lambda d: d["light"].update(kc=[-5, 1, 1]), "red channel"),
    (lambda d: d.update(digitizer="VL-0001"), "'digitizer' must be an object"),
    (lambda d: d.update(format="reflectlab.light"), "is not a calibration file"),
    (lambda d: d.update(scans={}), "'scans' must be a list"),
])
def test_malformed_files(tmp_path, edit, message):
    path = tmp_path / "c.json"
    _cal().save(path)
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=message):
        load_calibration(path)


def test_not_json_and_missing(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(FormatError, match="is not valid JSON"):
        load_calibration(bad)
    with pytest.raises(FormatError, match="does not exist"):
        load_calibration(tmp_path / "none.json")


# -- warnings ---------------------------------------------------------------------------
def test_warning_age():
    cal = _cal()
    w = calibration_warnings(cal, now="2026-12-14T10:00:00Z")
    assert len(w) == 1
    assert w[0].startswith("calibrated 41 days ago (2026-11-03): lamps age and get moved; recalibrate")
    assert calibration_warnings(cal, now="2026-11-20T00:00:00Z") == []
    assert calibration_warnings(cal, now="2026-11-20T00:00:00Z", max_age_days=10)[0].startswith("calibrated 17 days")


def test_warning_future_date():
    w = calibration_warnings(_cal(), now="2026-10-01T00:00:00Z")
    assert len(w) == 1 and "in the future" in w[0] and "clock" in w[0]


def test_warning_digitizer_serial_and_model():
    cal = _cal()
    now = "2026-11-04T00:00:00Z"
    w = calibration_warnings(cal, digitizer={**DEVICE, "serial_number": "VL-0002"}, now=now)
    assert len(w) == 1 and w[0].startswith("calibrated with VL-0001, connected is VL-0002: ")
    assert "recalibrate" in w[0]
    w = calibration_warnings(cal, digitizer={"model": "Other 3D", "serial_number": "X9", "firmware": "1"}, now=now)
    assert len(w) == 1 and w[0].startswith(f"calibrated with {DEVICE['model']} VL-0001, connected is Other 3D X9")


def test_warning_firmware_softer_and_none():
    cal = _cal()
    now = "2026-11-04T00:00:00Z"
    w = calibration_warnings(cal, digitizer={**DEVICE, "firmware": "sim-1.3"}, now=now)
    assert len(w) == 1 and w[0].startswith("calibrated with firmware sim-1.2, the connected digitizer runs sim-1.3")
    assert "recalibrate" not in w[0].split(":")[0]
    assert calibration_warnings(cal, digitizer=DEVICE, now=now) == []
    assert calibration_warnings(cal, now=now) == []


def test_warning_accepts_an_identity_object():
    from reflectlab.core.digitizer.messages import DeviceInfo

    info = DeviceInfo(1, 0, 1024, 4, DEVICE["model"], "VL-0007", "sim-1.2")
    w = calibration_warnings(_cal(), digitizer=info, now="2026-11-04T00:00:00Z")
    assert len(w) == 1 and "connected is VL-0007" in w[0]


# -- distances and coverage ---------------------------------------------------------------------
def _plate_scan(z, seed=0):
    lab = Lab(objects=[Plane((0, 0, z), (0.3, 0.0, 1.0), 120.0)], width=120, height=90, light=tuple(P_TRUE),
              exposure=2.0, intensity_noise=0.002, seed=seed)
    scan, _, _, _ = render(lab)
    return scan


def test_plate_pixel_distances_match_geometry():
    scan = _plate_scan(-500)
    r = plate_pixel_distances_mm(scan, P_TRUE)
    pts = scan.points_mm[scan.valid()].astype(float)
    full = np.linalg.norm(pts - P_TRUE, axis=1)
    assert r.size > 1000 and r.size <= full.size
    # (the fit projects the points onto the plate plane: r moves by the range noise at most)
    assert full.min() - 0.01 <= r.min() and r.max() <= full.max() + 0.01
    region = np.zeros(scan.shape, bool)
    with pytest.raises(CalibrationError, match="plate scan 1 has no measured plate pixels in its region"):
        plate_pixel_distances_mm(scan, P_TRUE, region=region)


def test_plate_samples_are_L_of_r_before_any_fit():
    """Each 5 mm bin of a plate scan's usable pixels gives L(r) (independent analytic render, Rd = 1)."""
    scan = _plate_scan(-500, seed=3)
    smp = plate_samples(scan, P_TRUE)
    truth = Lab()
    L_true = 1.0 / (np.asarray(truth.kq) * smp.r_bins_mm[:, None] ** 2 + np.asarray(truth.kl) * smp.r_bins_mm[:, None]
                    + np.asarray(truth.kc))
    full = smp.pixel_counts >= 30
    assert full.sum() >= 5 and smp.pixel_counts.sum() == smp.r_mm.size
    np.testing.assert_allclose(smp.L_bins[full], L_true[full], rtol=0.01)
    assert np.all(np.diff(smp.r_bins_mm) > 0)
    np.testing.assert_allclose(smp.r_mm, plate_pixel_distances_mm(scan, P_TRUE))
    with pytest.raises(CalibrationError, match="no measured plate pixels"):
        plate_samples(scan, P_TRUE, region=np.zeros(scan.shape, bool))


def test_working_range():
    scan = _plate_scan(-600)
    pts = scan.points_mm[scan.valid()].astype(float)
    r = np.linalg.norm(pts - P_TRUE, axis=1)
    lo, hi = working_range_mm(scan, P_TRUE)
    assert lo == pytest.approx(0.8 * np.percentile(r, 2)) and hi == pytest.approx(1.25 * np.percentile(r, 98))
    mask = np.zeros(scan.shape, bool)
    mask[40:50, 50:60] = True
    lo2, hi2 = working_range_mm(scan, P_TRUE, [mask])
    assert lo < lo2 < hi2 < hi
    with pytest.raises(FormatError, match="no measured points"):
        working_range_mm(scan, P_TRUE, [np.zeros(scan.shape, bool)])


def _r(lo, hi, n=2000):
    return np.geomspace(lo, hi, n)


def test_coverage_missing_range_and_advice():
    # 8 log-spaced bins over 300-700 mm; the gap 360-470 mm holds the bins 371-412 and 412-458 mm.
    cov = plate_coverage([_r(250, 360), _r(470, 700)], (300, 700))
    assert not cov.complete
    assert len(cov.missing) == 1
    a, b = cov.missing[0]
    assert a == pytest.approx(370.78, abs=0.01) and b == pytest.approx(458.26, abs=0.01)
    assert "place the plate about 410 mm from the lamp" in cov.advice
    assert cov.covered[0][0] == 300 and cov.covered[-1][1] == pytest.approx(700)
    assert cov.advice.startswith(f"r = {a:.0f}-{b:.0f} mm is not covered yet: place the plate about ")
    target = int(cov.advice.split("about ")[1].split(" mm")[0])
    assert a <= target <= b
    assert "three distinct plate distances are needed" not in cov.advice   # the next scan makes the third
    json.dumps(cov.to_dict())


def test_coverage_complete():
    cov = plate_coverage([_r(250, 420), _r(400, 560), _r(540, 720)], (300, 700))
    assert cov.complete and cov.missing == []
    assert cov.advice.startswith("covered: accept")
    assert len(cov.distinct_distances_mm) == 3
    assert cov.to_dict()["complete"] is True


def test_coverage_needs_three_distances():
    # The range is covered by two wide scans only.
    cov = plate_coverage([_r(280, 520), _r(480, 760)], (300, 700))
    assert cov.missing == [] and not cov.complete
    assert "only 2 distinct plate distance(s)" in cov.advice and "three coefficients need three" in cov.advice
    # Two scans at (nearly) one distance count once, as fit_attenuation counts them.
    cov = plate_coverage([_r(280, 760), _r(285, 765)], (300, 700))
    assert len(cov.distinct_distances_mm) == 1 and not cov.complete


def test_coverage_no_scans_and_sparse_bins():
    cov = plate_coverage([], (300, 700))
    assert cov.missing == [(300.0, pytest.approx(700.0))] and cov.covered == []
    assert cov.advice.startswith("no plate scan yet: r = 300-700 mm is not covered yet: place the plate about 460 mm")
    assert "three distinct plate distances are needed, 0 so far" in cov.advice
    # A bin with a few stray pixels is not covered.
    few = np.concatenate([_r(300, 450), np.full(10, 600.0)])
    cov = plate_coverage([few], (300, 700), min_pixels_per_bin=50)
    assert any(a <= 600 <= b for a, b in cov.missing)
    with pytest.raises(FormatError, match="0 < lo < hi"):
        plate_coverage([few], (700, 300))


def test_coverage_agrees_with_fit_attenuation_refusal():
    # Three plate scans at two distinct distances: coverage says incomplete, the fit refuses.
    scans = [_plate_scan(-400, 1), _plate_scan(-405, 2), _plate_scan(-700, 3)]
    ds = [plate_pixel_distances_mm(s, P_TRUE) for s in scans]
    cov = plate_coverage(ds, (min(d.min() for d in ds), max(d.max() for d in ds)), bin_count=4,
                         min_pixels_per_bin=1)
    assert len(cov.distinct_distances_mm) == 2 and not cov.complete
    with pytest.raises(CalibrationError, match="only 2 distinct distance"):
        fit_attenuation(scans, P_TRUE)


def test_calibration_is_a_dataclass_with_the_documented_fields():
    cal = _cal()
    assert isinstance(cal, Calibration)
    for key in ("light", "created_utc", "digitizer", "lamp", "light_position", "attenuation", "scans",
                "working_range_mm"):
        assert hasattr(cal, key)
    assert cal.created_utc.endswith("Z")
    assert any("P = [" in line for line in cal.summary_lines("2026-11-04T00:00:00Z"))
    assert C.digitizer_identity(None) == {"model": "", "serial_number": "", "firmware": ""}


# -- the CLI, end to end on the virtual lab --------------------------------------------------
from reflectlab.core.cli import main  # noqa: E402
from reflectlab.core.lab.resources import scene_path  # noqa: E402
from reflectlab.core.io.scan_io import save_scan  # noqa: E402
from reflectlab.core.lab.scene import load_scene  # noqa: E402
from reflectlab.core.lab.synth import load_truth, save_synth, synthesize  # noqa: E402

SIZE = {"digitizer": {"width_px": 320, "height_px": 240}, "render": {"bounces": 1, "samples": 16}}


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("calib")
    t0 = time.perf_counter()
    save_synth(synthesize(load_scene(scene_path("calib_cylinders"), overrides=SIZE)), root / "cylinders")
    for i in range(1, 6):
        save_synth(synthesize(load_scene(scene_path(f"plate_{i}"), overrides=SIZE)), root / f"plate_{i}")
    # Two cylinders and a plate: segmentation must refuse.
    objs = json.loads(scene_path("calib_cylinders").read_text())["objects"]
    plate = json.loads(scene_path("plate_3").read_text())["objects"][0]
    plate.update(center_mm=[0, 0, -750], normal=[0, 0, 1], size_mm=[400, 300, 8])
    small = {"digitizer": {"width_px": 160, "height_px": 120}, "render": {"bounces": 1, "samples": 16},
             "objects": [objs[0], objs[2], plate]}
    save_synth(synthesize(load_scene(scene_path("calib_cylinders"), overrides=small)), root / "two")
    # Near-parallel axes (the analytic lab, independent of the synthesiser).
    import test_light_position as tlp

    par, _, _, _ = render(tlp.layout_a(axes=[(0, 1, 0), (0, 1, 0), (0.02, 1, 0)]))
    save_scan(par, root / "parallel")
    return root, time.perf_counter() - t0


def _plates(root, which=(1, 2, 3, 4, 5)):
    return sum((["--plate", str(root / f"plate_{i}")] for i in which), [])


def test_cli_calibrate_end_to_end(lab, capsys):
    root, _ = lab
    out = root / "calibration.json"
    # (its time is benchmarks/bench_calibration.py's business: a wall-clock bound here fails under load)
    code = main(["calibrate", "--cylinders", str(root / "cylinders"), *_plates(root), "--lamp", "halogen 50 W",
                 "-o", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "found 3 cylinders" in text and "P = [" in text and "covered: accept" in text
    assert all(f"{c} " in text for c in "RGB") and "resid %" in text
    assert f"wrote {out}" in text
    cal = load_calibration(out)
    truth = load_truth(root / "cylinders")["light"]
    P = np.asarray(truth["position_mm"])
    err = np.linalg.norm(cal.light.position_mm - P)
    assert err < 3.0, err
    true_att = Attenuation(truth["attenuation"]["kq"], truth["attenuation"]["kl"], truth["attenuation"]["kc"])
    lo, hi = cal.working_range_mm
    assert 300 < lo < 450 and 600 < hi < 800        # the cylinders sit about 500 mm from the lamp
    r = np.linspace(lo, hi, 100)
    rel = np.abs(cal.light.attenuation.L(r) / true_att.L(r) - 1.0)
    assert rel.max() < 0.01, rel.max()
    assert cal.lamp == "halogen 50 W"
    assert cal.digitizer["serial_number"] == "VL-0001" and cal.digitizer["model"] == "ReflectLab virtual digitizer"
    assert [s["kind"] for s in cal.scans] == ["cylinders"] + ["plate"] * 5
    assert cal.scans[1]["placement"]["virtual_lab_scene"] == "plate_1.json"
    assert cal.coverage["complete"] is True and len(cal.segmentation["cylinders"]) == 3
    assert cal.light_position["method"] == "streak"
    assert calibration_warnings(cal, digitizer=cal.digitizer) == []


def test_cli_calibration_info(lab, capsys):
    root, _ = lab
    out = root / "info.json"
    _cal(now=None).save(out)
    assert main(["calibration-info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "P = [" in text and "halogen 50 W" in text and "no warnings (digitizer not compared" in text
    assert main(["calibration-info", str(out), "--digitizer-serial", "VL-0002"]) == 0
    text = capsys.readouterr().out
    assert "warning: calibrated with VL-0001, connected is VL-0002" in text
    old = root / "old.json"
    _cal(now="2020-01-01T00:00:00Z").save(old)
    assert main(["calibration-info", str(old), "--digitizer-serial", "VL-0001"]) == 0
    text = capsys.readouterr().out
    assert "warning: calibrated " in text and "days ago (2020-01-01): lamps age and get moved" in text


def test_cli_info_malformed(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "reflectlab.calibration", "version": 1}')
    assert main(["calibration-info", str(bad)]) == 2
    assert "reflectlab: error: calibration file" in capsys.readouterr().err
    bad.write_text('{"format": "reflectlab.calibration", "version": 7}')
    assert main(["calibration-info", str(bad)]) == 2
    assert "version 7, written by a newer ReflectLab" in capsys.readouterr().err


def test_cli_two_cylinders(lab, capsys):
    root, _ = lab
    out = root / "x.json"
    assert main(["calibrate", "--cylinders", str(root / "two"), *_plates(root), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "reflectlab: error: found 2 cylinders in the scan (need 3)" in err
    assert "place all three cylinders in the field of view" in err
    assert not out.exists()


def test_cli_parallel_cylinders(lab, capsys):
    root, _ = lab
    out = root / "x.json"
    assert main(["calibrate", "--cylinders", str(root / "parallel"), *_plates(root), "--method", "paper",
                 "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "so that its axis is not parallel to cylinder" in err and "run without --method paper" in err
    assert not out.exists()
    # issue 12: the default method measures the layout with the full streak model (the lamp of the analytic
    # lab's parallel layout is not the virtual lab plates' lamp, so only the light position is checked here)
    from reflectlab.core.method.light_position import estimate_light_position
    from reflectlab.core.io.scan_io import load_scan
    import test_light_position as tlp

    lab_ = tlp.layout_a(axes=[(0, 1, 0), (0, 1, 0), (0.02, 1, 0)])
    _, labels, _, _ = render(lab_)
    res = estimate_light_position(load_scan(root / "parallel"), [labels == i for i in (1, 2, 3)])
    assert res.method == "streak-model"
    assert np.all(np.abs(res.position_mm - np.asarray(lab_.light)) < 4 * res.uncertainty_mm + 0.1)


def test_cli_incomplete_coverage(lab, capsys):
    root, _ = lab
    out = root / "x.json"
    args = ["calibrate", "--cylinders", str(root / "cylinders"), *_plates(root, (1, 3, 5)), "-o", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "the plate scans do not yet cover the working range" in err
    assert "is not covered yet: place the plate about" in err and "--allow-partial-coverage" in err
    assert not out.exists()
    # Allowed: written, with the advice as a warning.
    assert main(args + ["--allow-partial-coverage"]) == 0
    text = capsys.readouterr().out
    assert "warning: " in text and "is not covered yet" in text
    assert load_calibration(out).coverage["complete"] is False


def test_cli_plate_without_usable_pixels(lab, tmp_path, capsys):
    root, _ = lab
    # A plate scan in which the digitizer measured nothing.
    from reflectlab.core.io.scan_io import load_scan

    empty = load_scan(root / "plate_2")
    empty.points_mm[:] = np.nan
    save_scan(empty, tmp_path / "empty")
    out = tmp_path / "x.json"
    assert main(["calibrate", "--cylinders", str(root / "cylinders"), "--plate", str(root / "plate_1"),
                 "--plate", str(tmp_path / "empty"), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "reflectlab: error: plate scan 2 has no measured plate pixels" in err


def test_cli_other_digitizer_and_missing_folder(lab, tmp_path, capsys):
    root, _ = lab
    from reflectlab.core.io.scan_io import load_scan

    other = load_scan(root / "plate_2")
    other.meta.serial_number = "VL-0042"
    save_scan(other, tmp_path / "other")
    out = tmp_path / "x.json"
    assert main(["calibrate", "--cylinders", str(root / "cylinders"), "--plate", str(tmp_path / "other"),
                 "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "was taken with digitizer VL-0042, the cylinder scan with VL-0001" in err
    assert main(["calibrate", "--cylinders", str(tmp_path / "nope"), "--plate", str(root / "plate_1"),
                 "-o", str(out)]) == 2
    assert "reflectlab: error:" in capsys.readouterr().err and not out.exists()


def test_cli_requires_plates(lab, capsys):
    root, _ = lab
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--cylinders", str(root / "cylinders"), "-o", "x.json"])
    assert exc.value.code == 2
    assert "--plate" in capsys.readouterr().err
