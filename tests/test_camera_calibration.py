"""Issue 16 (items 1, 2, 4): the virtual camera, the colour chart, the camera calibration and its use.

The acceptance figures come from one module fixture: the virtual lab with the camera
model on (an S-shaped tone curve, white balance off by 15 %, 3x3 crosstalk, a dark
level, read and shot noise) at 224x168 pixels: four chart scans (a bracket of
exposures), the white plate at five distances and the paper's pair.  The light
position P is the scene's (the cylinder-based estimate is geometric and unaffected
by the tone curve; tests/test_acceptance.py checks it); L(r) is fitted from the plates,
with and without the camera calibration, and the white cylinder's Rd, Rs, n compared
with the truth of truth.json.
"""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from scipy import ndimage

from reflectlab.core.model.calibration import Calibration, load_calibration
from reflectlab.core.method.camera_calibration import fit_camera_and_attenuation
from reflectlab.core.model.camera import (CAMERA_FORMAT, camera_from_document, camera_of_light_file,
    load_camera_calibration)
from reflectlab.core.lab.camera_model import camera_from_dict
from reflectlab.core.cli import main
from reflectlab.core.method.color_chart import (delta_e00, linear_srgb_to_lab, load_chart, locate_patches_geometry,
                                         locate_patches_mcc)
from reflectlab.core.errors import FormatError
from reflectlab.core.method.light_color import fit_attenuation
from reflectlab.core.model.light_model import Light
from reflectlab.core.method.reflectance import fit_reflectance
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.io.scan_io import load_scan, save_scan
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import save_synth, synthesize

CAMERA = {"response": {"model": "s_curve", "gamma": 2.2, "contrast": 4.0, "pivot": 0.45},
          "white_balance": [1.15, 1.0, 0.85],
          "crosstalk": [[0.86, 0.10, 0.04], [0.07, 0.86, 0.07], [0.03, 0.12, 0.85]],
          "dark_level": 0.01}
W, H = 224, 168
CHART_EXPOSURES = (1.4, 2.0, 2.8, 4.0)
PLATES = ("plate_1", "plate_2", "plate_3", "plate_4", "plate_5")


def _synth(name, *, camera=CAMERA, exposure=None, bounces=None, width=W, height=H):
    dg = {"width_px": width, "height_px": height}
    if camera is not None:
        dg["camera"] = camera
    if exposure is not None:
        dg["exposure"] = exposure
    overrides = {"digitizer": dg}
    if bounces is not None:
        overrides["render"] = {"bounces": bounces, "samples": 16}
    return synthesize(load_scene(scene_path(name), overrides))


# -- the camera model -----------------------------------------------------------------------------
def test_an_ideal_camera_gives_the_linear_encodings_codes_bit_for_bit():
    # a linear response, unit gains, no crosstalk and no dark level is the old linear sensor exactly,
    # noise draws included: the camera path changes nothing but what its options say
    ideal = {"response": {"model": "gamma", "gamma": 1.0}}
    plain = _synth("plate_3", camera=None, bounces=0, width=48, height=36)
    cam = _synth("plate_3", camera=ideal, bounces=0, width=48, height=36)
    assert np.array_equal(plain.scan.image, cam.scan.image)
    assert "camera" not in plain.scan.meta.extra["virtual_lab"]
    assert cam.scan.meta.extra["virtual_lab"]["camera"]["response"] == {"model": "gamma", "gamma": 1.0}


def test_response_curves_are_monotone_and_invert():
    for doc in ({"model": "gamma", "gamma": 2.2}, {"model": "s_curve", "gamma": 2.2, "contrast": 4.0, "pivot": 0.45},
                {"model": "table", "signal": [0, 0.2, 1], "value": [0, 0.5, 1]}):
        r = camera_from_dict({"response": doc}).response
        s = np.linspace(0, 1, 1001)
        v = r.apply(s)
        assert v[0] == pytest.approx(0, abs=1e-12) and v[-1] == pytest.approx(1) and np.all(np.diff(v) > 0)
        np.testing.assert_allclose(r.inverse(v), s, atol=1e-9)


@pytest.mark.parametrize("bad, word", [({"crosstalk": [[1, 0, 0], [1, 0, 0], [0, 0, 1]]}, "singular"),
                                       ({"white_balance": [1, 0, 1]}, "white_balance"),
                                       ({"response": {"model": "log"}}, "response model"),
                                       ({"gain": 2}, "unknown keys")])
def test_a_bad_camera_section_is_refused_naming_the_field(bad, word):
    with pytest.raises(FormatError, match=word):
        load_scene(scene_path("plate_1"), {"digitizer": {"camera": bad}})


# -- the chart ------------------------------------------------------------------------------------
def test_the_chart_reference_and_delta_e00():
    chart = load_chart()
    assert chart.patch_count == 24 and "Pascale" in chart.source
    assert chart.patch_names[0] == "dark skin" and chart.patch_names[18].startswith("white")
    assert list(chart.neutral_patches()) == [18, 19, 20, 21, 22, 23]
    # CIEDE2000 test pairs of Sharma, Wu and Dalal (2005), Table 1 (pairs 1, 7, 17)
    lab1 = np.array([[50.0, 2.6772, -79.7751], [50.0, 0.0, 0.0], [50.0, 2.5, 0.0]])
    lab2 = np.array([[50.0, 0.0, -82.7485], [50.0, -1.0, 2.0], [73.0, 25.0, -18.0]])
    np.testing.assert_allclose(delta_e00(lab1, lab2), [2.0425, 2.3669, 27.1492], atol=1e-4)
    np.testing.assert_allclose(linear_srgb_to_lab([1.0, 1.0, 1.0]), [100, 0, 0], atol=1e-3)


def test_the_patches_are_found_in_a_chart_scan():
    res = _synth("colorchecker", bounces=0, width=320, height=240)
    chart = load_chart()
    names = res.object_names
    geo = locate_patches_geometry(res.scan, chart)
    for k, mask in enumerate(geo.masks):
        labels = np.unique(res.labels[mask])
        assert mask.sum() > 100 and labels.tolist() == [names.index(f"colorchecker/{k + 1:02d} {chart.patch_names[k]}")
                                                        + 1]
    assert geo.board_size_mm == pytest.approx(chart.board_size_mm, rel=0.01)
    # cv2.mcc finds the chart in the virtual lab's image too; its patches (from the four corners of its box)
    # lie on the right patches, if less centred than the geometry's (docs/decisions.md)
    mcc = locate_patches_mcc(res.scan, chart)
    assert mcc is not None and mcc.method == "mcc"
    right = sum(np.mean(res.labels[m] == names.index(f"colorchecker/{k + 1:02d} {chart.patch_names[k]}") + 1) > 0.9
                for k, m in enumerate(mcc.masks))
    assert right >= 20


# -- the acceptance ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab():
    charts = [_synth("colorchecker", exposure=e, bounces=0).scan for e in CHART_EXPOSURES]
    plates = [_synth(p, bounces=1).scan for p in PLATES]
    pair = _synth("paper_pair")
    P = load_scene(scene_path("lab")).light.position_mm
    camera, attenuation = fit_camera_and_attenuation(charts, plates, P, locate="geometry", bootstrap=5)
    return {"charts": charts, "plates": plates, "pair": pair, "P": P, "camera": camera, "attenuation": attenuation}


def _white_fit(lab, camera_doc):
    plates = []
    for s in lab["plates"]:
        c = copy.copy(s)
        c.meta = copy.copy(s.meta)
        c.meta.camera_calibration = camera_doc
        plates.append(c)
    att = fit_attenuation(plates, lab["P"]).attenuation
    scan = copy.copy(lab["pair"].scan)
    scan.meta = copy.copy(scan.meta)
    scan.meta.camera_calibration = camera_doc
    region = ndimage.binary_erosion(lab["pair"].labels == 1, iterations=2)
    fit = fit_reflectance(scan, region, Light(lab["P"], None, att), FitSettings())
    truth = next(o for o in lab["pair"].truth["objects"] if o["name"] == "white_cylinder")["material"]
    return fit, truth


def test_without_camera_calibration_the_reflectance_is_several_percent_off(lab):
    fit, truth = _white_fit(lab, None)
    err = fit.Rd / np.asarray(truth["Rd"]) - 1
    print("without camera calibration: Rd error %", np.round(100 * err, 2), "Rs", fit.Rs, "n", fit.n)
    assert np.all(np.abs(err) > 0.05)


def test_with_camera_calibration_rd_within_1_rs_and_n_within_5_percent(lab):
    fit, truth = _white_fit(lab, lab["camera"].to_dict())
    rd = fit.Rd / np.asarray(truth["Rd"]) - 1
    rs = fit.Rs / np.asarray(truth["Rs"]) - 1
    n = fit.n / truth["n"] - 1
    print("with camera calibration: Rd error %", np.round(100 * rd, 2), "Rs %", np.round(100 * rs, 2),
          "n %", round(100 * n, 2))
    assert np.all(np.abs(rd) < 0.01) and np.all(np.abs(rs) < 0.05) and abs(n) < 0.05


def test_the_light_calibration_through_the_camera_is_within_its_goal(lab):
    # L(r) is only known up to a factor per channel (the camera calibration's white balance goes into it);
    # its shape over the calibrated range must be the lamp's within 1 %
    att = lab["attenuation"]
    true = load_scene(scene_path("lab")).light.attenuation
    r = np.linspace(*att.range_mm, 200)
    ratio = att.attenuation.L(r) / true.L(r)
    assert np.all(np.abs(ratio / ratio.mean(axis=0) - 1) < 0.01)


def test_the_calibrate_pipeline_through_the_camera_puts_p_and_l_within_their_goals(lab):
    # End to end as `reflectlab calibrate --camera`: the cylinder scan and the plates taken with the camera on,
    # linearised through the fitted camera, P solved from the streaks and L(r) fitted from the plates
    # (docs/virtual_lab.md, the camera section: the raw cylinder scan puts P 2.5 mm off).  The cylinders at
    # 320x240: at the fixture's 224x168 the linearised streaks leave P 1.2-1.4 mm off (0.5 mm without a camera)
    from reflectlab.core.pipelines.calibrate import calibrate

    cylinders = _synth("calib_cylinders", bounces=1, width=320, height=240).scan
    cal, run = calibrate(cylinders, lab["plates"], camera=lab["camera"], camera_source="the fixture's camera")
    true = load_scene(scene_path("lab")).light
    err = np.linalg.norm(cal.light.position_mm - true.position_mm)
    r = np.linspace(*cal.working_range_mm, 200)
    ratio = cal.light.attenuation.L(r) / true.attenuation.L(r)
    shape = np.abs(ratio / ratio.mean(axis=0) - 1).max(axis=0)
    print("calibrate through the camera: |P - P_true|", round(err, 2), "mm; L(r) shape error %",
          np.round(100 * shape, 3), "over", np.round(cal.working_range_mm))
    assert len(run.notes) == 1 + len(lab["plates"]) and all("linearised" in n for n in run.notes)
    assert camera_from_document(cal.camera).sha256() == lab["camera"].sha256()
    assert err < 1.0 and np.all(shape < 0.01)


def test_the_chart_fit_reports_delta_e00_and_uncertainties(lab):
    cam = lab["camera"]
    res = cam.residuals
    print("\n".join(cam.summary_lines()))
    assert res["delta_e00_mean"] < 1.0 and len(res["delta_e00_per_patch"]) == 24
    assert cam.uncertainty["bootstrap"] == 5 and 0 < cam.uncertainty["linear_relative_sigma_median"] < 0.01
    # the camera's white balance under this lamp: the camera's gains times the lamp's colour (red dimmer)
    assert cam.white_balance[1] == 1.0 and 1.0 < cam.white_balance[0] < 1.15 and 0.75 < cam.white_balance[2] < 0.9
    np.testing.assert_allclose(cam.crosstalk.sum(axis=1), 1.0, atol=1e-9)
    assert cam.crosstalk[0, 0] == pytest.approx(0.85, abs=0.03)


def test_the_camera_document_round_trips_and_bad_ones_are_refused(lab, tmp_path):
    cam = lab["camera"]
    cam.save(tmp_path / "camera.json")
    back = load_camera_calibration(tmp_path / "camera.json")
    assert back.sha256() == cam.sha256()
    codes = lab["pair"].scan.image
    np.testing.assert_array_equal(back.linear_intensity(codes), cam.linear_intensity(codes))
    doc = cam.to_dict()
    for change, word in ((lambda d: d.update(version=99), "version"),
                         (lambda d: d.update(format="reflectlab.light"), "not a camera"),
                         (lambda d: d["inverse_response"]["signal"].reverse(), "non-decreasing"),
                         (lambda d: d.update(color_matrix=[[1, 0, 0], [1, 0, 0], [0, 0, 1]]), "singular"),
                         (lambda d: d.update(max_code=1000), "max_code")):
        bad = json.loads(json.dumps(doc))
        change(bad)
        with pytest.raises(FormatError, match=word):
            camera_from_document(bad)
    with pytest.raises(FormatError, match="16-bit"):
        cam.linear_intensity(codes.astype(np.uint16))


def test_a_scan_carries_its_camera_calibration_and_old_scans_load_unchanged(lab, tmp_path):
    scan = copy.copy(lab["pair"].scan)
    scan.meta = copy.copy(scan.meta)
    save_scan(scan, tmp_path / "plain")
    assert json.loads((tmp_path / "plain" / "scan.json").read_text())["version"] == 1
    plain = load_scan(tmp_path / "plain")
    np.testing.assert_array_equal(plain.intensity(), lab["pair"].scan.intensity())
    scan.meta.camera_calibration = lab["camera"].to_dict()
    save_scan(scan, tmp_path / "cam")
    manifest = json.loads((tmp_path / "cam" / "scan.json").read_text())
    assert manifest["version"] == 2
    assert manifest["image"]["camera_calibration"]["sha256"] == lab["camera"].sha256()
    back = load_scan(tmp_path / "cam")
    np.testing.assert_array_equal(back.image, scan.image)  # the codes stay raw
    np.testing.assert_allclose(back.intensity(), lab["camera"].linear_intensity(scan.image) / scan.meta.exposure)
    manifest["image"]["camera_calibration"]["document"]["dark_signal"] = [0.0, 0.0, 0.0]
    (tmp_path / "cam" / "scan.json").write_text(json.dumps(manifest))
    with pytest.raises(FormatError, match="sha256"):
        load_scan(tmp_path / "cam")


def test_the_calibration_file_keeps_the_camera_and_later_fits_reuse_it(lab, tmp_path):
    from reflectlab.core.model.calibration import utc_stamp

    light = Light(lab["P"], np.eye(3) * 0.01, lab["attenuation"].attenuation)
    cal = Calibration(light, utc_stamp(), {"model": "virtual", "serial_number": "VL-0001", "firmware": ""}, "lamp",
                      {"method": "truth"}, lab["attenuation"].to_dict(), [], (200.0, 1000.0),
                      camera=lab["camera"].to_dict())
    cal.save(tmp_path / "calibration.json")
    back = load_calibration(tmp_path / "calibration.json")
    assert camera_from_document(back.camera).sha256() == lab["camera"].sha256()
    assert camera_of_light_file(tmp_path / "calibration.json").sha256() == lab["camera"].sha256()
    assert any("Delta E00" in line for line in back.summary_lines())
    # the CLI's fit linearises a raw scan through the calibration file's camera
    save_synth(lab["pair"], tmp_path / "pair")
    region = ndimage.binary_erosion(lab["pair"].labels == 1, iterations=2)
    from reflectlab.core.io.imageio import write_mask

    write_mask(tmp_path / "white.png", region)
    assert main(["fit", str(tmp_path / "pair"), "--region", str(tmp_path / "white.png"), "--light",
                 str(tmp_path / "calibration.json"), "-o", str(tmp_path / "white.json")]) == 0
    fitted = json.loads((tmp_path / "white.json").read_text())
    truth = np.asarray(next(o for o in lab["pair"].truth["objects"] if o["name"] == "white_cylinder")["material"]["Rd"])
    assert np.all(np.abs(np.asarray(fitted["Rd"]) / truth - 1) < 0.01)
    bad = json.loads((tmp_path / "calibration.json").read_text())
    bad["camera"]["max_code"] = 7
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(FormatError, match="max_code"):
        load_calibration(tmp_path / "bad.json")


# -- the CLI ------------------------------------------------------------------------------------------
def test_calibrate_camera_and_import_scan_with_camera_through_the_cli(lab, tmp_path, capsys):
    folders = []
    for i, scan in enumerate(lab["charts"][:2]):
        save_scan(scan, tmp_path / f"chart{i}")
        folders.append(str(tmp_path / f"chart{i}"))
    light = Light(lab["P"], None, lab["attenuation"].attenuation)
    light.save(tmp_path / "light.json")
    assert main(["calibrate-camera", *folders, "--light", str(tmp_path / "light.json"), "--locate", "geometry",
                 "--bootstrap", "2", "-o", str(tmp_path / "camera.json")]) == 0
    out = capsys.readouterr().out
    assert "Delta E00" in out and "wrote" in out
    assert json.loads((tmp_path / "camera.json").read_text())["format"] == CAMERA_FORMAT
    # import-scan --camera: raw codes in, the calibration recorded in the manifest
    import cv2

    pair = lab["pair"].scan
    np.save(tmp_path / "xyz.npy", pair.points_mm)
    cv2.imwrite(str(tmp_path / "image.png"), pair.image[..., ::-1])
    vp = ",".join(str(x) for x in pair.viewpoint_mm)
    assert main(["import-scan", "--xyz", str(tmp_path / "xyz.npy"), "--image", str(tmp_path / "image.png"),
                 "--viewpoint", vp, "--exposure", "2", "--camera", str(tmp_path / "camera.json"),
                 "-o", str(tmp_path / "imported")]) == 0
    assert "linearised through" in capsys.readouterr().out
    imported = load_scan(tmp_path / "imported")
    assert imported.meta.camera().sha256() == load_camera_calibration(tmp_path / "camera.json").sha256()
    # bad input: exit 2 with a message, nothing written
    (tmp_path / "broken.json").write_text('{"format": "reflectlab.camera", "version": 1}')
    assert main(["import-scan", "--xyz", str(tmp_path / "xyz.npy"), "--image", str(tmp_path / "image.png"),
                 "--viewpoint", vp, "--camera", str(tmp_path / "broken.json"), "-o", str(tmp_path / "no")]) == 2
    assert "max_code" in capsys.readouterr().err and not (tmp_path / "no").exists()
    assert main(["calibrate-camera", folders[0], "--light", str(tmp_path / "light.json"), "--chart", "nochart",
                 "-o", str(tmp_path / "c2.json")]) == 2
    assert "colorchecker_classic" in capsys.readouterr().err


def test_scan_with_camera_records_it_in_the_manifest(lab, tmp_path, capsys):
    from reflectlab.core.digitizer.sim import DigitizerSimulator, PtyTransport, VirtualLab

    scan = copy.copy(lab["pair"].scan)
    scan.meta = copy.copy(scan.meta)
    lab["camera"].save(tmp_path / "camera.json")
    sim = DigitizerSimulator(PtyTransport(), VirtualLab(lambda n: scan, scene="s"), baud=921600, fine_scan_s=0.05)
    sim.start()
    try:
        assert main(["scan", "--port", sim.address, "--camera", str(tmp_path / "camera.json"),
                     "-o", str(tmp_path / "s")]) == 0
    finally:
        sim.stop()
    assert "linearised through the camera calibration" in capsys.readouterr().out
    got = load_scan(tmp_path / "s")
    np.testing.assert_array_equal(got.image, scan.image)
    assert got.meta.camera().sha256() == lab["camera"].sha256()
    assert json.loads((tmp_path / "s" / "scan.json").read_text())["image"]["camera_calibration"]["sha256"] \
        == lab["camera"].sha256()
