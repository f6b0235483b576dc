"""Light position from three cylinders (METHOD §3) against the analytic lab's truth.

Scenes: three glossy cylinders with non-parallel axes about 600 mm from E,
range noise 0.05 mm, intensity noise, 8-bit; exposure 3 saturates the streaks,
exposure 0.6 does not.  Two light positions on one layout and a second layout.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from analytic_lab import Cyl, Lab, render
from reflectlab.core.cli import main
from reflectlab.core.errors import Cancelled, GeometryError
from reflectlab.core.method.highlight_streak import detect_streak
from reflectlab.core.io.imageio import write_mask
from reflectlab.core.model.light_file import load_light
from reflectlab.core.method.light_position import (estimate_light_position, light_position_paper,
                                            observe_cylinders)
from reflectlab.core.progress import CancelToken
from reflectlab.core.io.scan_io import save_scan

PAPER_LIGHT = (-131.8, -41.4, -112.8)


def _unit(v):
    v = np.asarray(v, float)
    return tuple(v / np.linalg.norm(v))


def layout_a(light=PAPER_LIGHT, exposure=3.0, seed=0, axes=None):
    """Vertical, left-leaning and right-leaning cylinders at different depths (r = 15 mm)."""
    axes = axes or [(0, 1, 0), (0.501255, 0.852133, 0.150376), (-0.501255, 0.852133, -0.150376)]
    bases = [(-100, -50, -600), (-45.06, -42.61, -647.52), (100.06, -42.61, -562.48)]
    mats = [((0.35, 0.35, 0.38), 120), ((0.38, 0.35, 0.33), 120), ((0.33, 0.37, 0.35), 120)]
    cyls = [Cyl(b, _unit(a), 15.0, 100.0, rd, (0.8, 0.8, 0.8), n) for b, a, (rd, n) in zip(bases, axes, mats)]
    return Lab(objects=cyls, width=320, height=240, range_noise_mm=0.05, intensity_noise=0.003,
               exposure=exposure, light=light, seed=seed)


def layout_b(light=(150.0, -20.0, -200.0), exposure=3.0, seed=0):
    """Other radii, materials (n 60-250) and tilts."""
    cyls = [Cyl((-95, -45, -590), _unit((0.35, 1, 0.1)), 20, 95, (0.3, 0.3, 0.3), (0.6, 0.6, 0.6), 250),
            Cyl((5, -55, -630), _unit((0, 1, -0.2)), 18, 110, (0.5, 0.4, 0.4), (0.8, 0.8, 0.8), 60),
            Cyl((100, -45, -570), _unit((-0.55, 1, 0.1)), 22, 95, (0.6, 0.6, 0.5), (0.9, 0.9, 0.9), 150)]
    return Lab(objects=cyls, width=320, height=240, range_noise_mm=0.05, intensity_noise=0.003,
               exposure=exposure, light=light, seed=seed)


_CACHE = {}


def rendered(key, lab):
    if key not in _CACHE:
        scan, labels, _, _ = render(lab)
        _CACHE[key] = (scan, [labels == i + 1 for i in range(len(lab.objects))], np.asarray(lab.light))
    return _CACHE[key]


def test_streak_detection_finds_the_true_peak_angle_saturated_or_not():
    from reflectlab.core.method.light_position import _peak_theta
    for exposure in (3.0, 0.6):
        scan, masks, P = rendered(("a", exposure), layout_a(exposure=exposure))
        obs = observe_cylinders(scan, masks)
        sat = 0
        for o in obs:
            st = o.streak
            sat += int(st.saturated.sum())
            truth = _peak_theta(o.fit, st.s_mm, st.theta_rad, P, scan.viewpoint_mm, 5)
            z = (st.theta_rad - truth) / st.theta_sigma_rad
            assert st.sample_count >= 10
            assert np.sqrt(np.mean(z ** 2)) < 3.0  # centre errors as the fit says (cylinder error included)
            assert np.max(np.abs(st.theta_rad - truth)) < 5e-3  # 0.08 px on a 15 mm cylinder
            ends = st.endpoints.pixels_uv
            assert ends.shape == (2, 2) and np.all(masks[obs.index(o)][np.rint(ends[:, 1]).astype(int),
                                                                     np.rint(ends[:, 0]).astype(int)])
        assert (sat > 20) == (exposure == 3.0)


@pytest.mark.parametrize("key,light,exposure", [
    ("a", PAPER_LIGHT, 3.0),
    ("a", PAPER_LIGHT, 0.6),
    ("a", (-100.0, 50.0, -50.0), 3.0),
])
def test_light_position_within_1mm_streak_and_3mm_paper(key, light, exposure):
    scan, masks, P = rendered((key, light, exposure), layout_a(light=light, exposure=exposure))
    res = estimate_light_position(scan, masks, method="streak")
    err = np.linalg.norm(res.position_mm - P)
    assert err < 1.0, (res.position_mm, P)
    assert np.all(np.abs(res.position_mm - P) < 3.5 * res.uncertainty_mm + 0.05)
    assert np.all(res.uncertainty_mm < 1.0)
    assert res.condition_number < 20 and res.min_plane_angle_deg > 10
    paper = estimate_light_position(scan, masks, method="paper")
    perr = np.linalg.norm(paper.position_mm - P)
    assert perr < 3.0, (paper.position_mm, P)
    assert np.all(np.abs(paper.position_mm - P) < 3 * paper.uncertainty_mm)
    # the streak method is the better one
    assert err < perr


def test_second_layout_other_light_is_within_its_uncertainty():
    scan, masks, P = rendered(("b",), layout_b())
    res = estimate_light_position(scan, masks)
    assert np.linalg.norm(res.position_mm - P) < 1.5
    assert np.all(np.abs(res.position_mm - P) < 3 * res.uncertainty_mm)


def test_uncertainty_is_honest_over_seeds():
    z = []
    for seed in (1, 2, 3):
        scan, masks, P = rendered(("a-seed", seed), layout_a(seed=seed))
        res = estimate_light_position(scan, masks)
        z.append((res.position_mm - P) / res.uncertainty_mm)
        assert np.linalg.norm(res.position_mm - P) < 1.0
    z = np.array(z)
    assert np.all(np.abs(z) < 3.5), z
    # not grossly pessimistic either
    assert np.sqrt(np.mean(z ** 2)) > 0.2, z


def test_result_document_and_light_file(tmp_path):
    scan, masks, P = rendered(("a", PAPER_LIGHT, 3.0), layout_a())
    res = estimate_light_position(scan, masks)
    doc = res.to_dict()
    for key in ("position_mm", "position_covariance_mm2", "position_uncertainty_mm", "condition_number",
                "residual_rms", "cylinders", "method"):
        assert key in doc
    c = doc["cylinders"][0]
    for key in ("axis_point_mm", "axis_direction", "radius_mm", "rms_residual_mm", "point_count", "endpoints_px",
                "endpoints_mm", "endpoints_source", "streak_sample_count", "saturated_sample_count",
                "plane_normal"):
        assert key in c
    assert abs(c["radius_mm"] - 15.0) < 0.05 and c["endpoints_source"] == "detected"
    res.save(tmp_path / "light.json")
    light = load_light(tmp_path / "light.json")
    assert np.allclose(light.position_mm, res.position_mm)
    assert np.allclose(light.position_uncertainty_mm, res.uncertainty_mm)
    assert light.attenuation is None and light.document["light_position"]["method"] == "streak"


def test_user_endpoints_drive_the_paper_planes():
    scan, masks, P = rendered(("a", PAPER_LIGHT, 3.0), layout_a())
    obs = observe_cylinders(scan, masks)
    picks = [np.rint(o.streak.endpoints.pixels_uv) for o in obs]
    res = estimate_light_position(scan, masks, picks, method="paper")
    assert all(c.observation.endpoints.source == "user" for c in res.cylinders)
    # A whole-pixel pick on a 15 mm cylinder is coarse; the reported uncertainty says so.
    assert np.all(np.abs(res.position_mm - P) < 3 * res.uncertainty_mm)


def test_parallel_axes_are_refused_by_the_paper_and_measured_by_the_streak_model():
    lab = layout_a(axes=[(0, 1, 0), (0, 1, 0), (0.02, 1, 0)])
    scan, masks, P = rendered(("parallel",), lab)
    with pytest.raises(GeometryError, match=r"turn cylinder \d so that its axis is not parallel to cylinder \d's"):
        estimate_light_position(scan, masks, method="paper")
    # the streaks' intensities (unsaturated ends) still locate the light along the common axis direction
    res = estimate_light_position(scan, masks)
    assert res.method == "streak-model" and "not parallel" in res.extra["model_reason"]
    assert np.all(np.abs(res.position_mm - P) < 4 * res.uncertainty_mm + 0.1)
    assert np.linalg.norm(res.position_mm - P) < 5.0


def test_fewer_than_three_cylinders_and_cancel():
    scan, masks, _ = rendered(("a", PAPER_LIGHT, 3.0), layout_a())
    with pytest.raises(GeometryError, match="at least three cylinders, got 2"):
        estimate_light_position(scan, masks[:2])
    obs = observe_cylinders(scan, masks)
    with pytest.raises(GeometryError, match="at least three cylinders, got 2"):
        light_position_paper(obs[:2], scan.viewpoint_mm)
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled):
        estimate_light_position(scan, masks, cancel=token)


def test_a_cylinder_without_highlight_is_named():
    lab = layout_a()
    lab.objects[1].Rs = (0.0, 0.0, 0.0)
    scan, masks, _ = rendered(("dull",), lab)
    with pytest.raises(GeometryError, match="cylinder 2 shows no highlight streak.*turn it or move it so that it "
                                            "mirrors the lamp toward the digitizer"):
        estimate_light_position(scan, masks)


# -- CLI -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scan_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("lp")
    scan, masks, P = rendered(("a", PAPER_LIGHT, 3.0), layout_a())
    save_scan(scan, root / "scan")
    for i, m in enumerate(masks):
        write_mask(root / f"c{i + 1}.png", m)
    write_mask(root / "small.png", np.ones((10, 10), bool))
    lab = layout_a()
    lab.objects[1].Rs = (0.0, 0.0, 0.0)
    dull, dmasks, _ = rendered(("dull",), lab)
    save_scan(dull, root / "dull")
    pl = layout_a(axes=[(0, 1, 0), (0, 1, 0), (0.02, 1, 0)])
    par, pmasks, _ = rendered(("parallel",), pl)
    save_scan(par, root / "parallel")
    for i, m in enumerate(pmasks):
        write_mask(root / f"p{i + 1}.png", m)
    return root, P


def _cyl_args(root, prefix="c"):
    return sum((["--cylinder", str(root / f"{prefix}{i}.png")] for i in (1, 2, 3)), [])


def test_cli_writes_light_json(scan_folder, capsys):
    root, P = scan_folder
    out = root / "light.json"
    assert main(["light-position", str(root / "scan"), *_cyl_args(root), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "light position (streak): P = [" in text and "cylinder 3: radius" in text
    doc = json.loads(out.read_text())
    assert doc["format"] == "reflectlab.light"
    assert np.linalg.norm(np.array(doc["position_mm"]) - P) < 1.0
    assert len(doc["position_uncertainty_mm"]) == 3 and len(doc["light_position"]["cylinders"]) == 3


def test_cli_paper_method_with_picked_endpoints(scan_folder, capsys):
    root, P = scan_folder
    obs_px = json.loads((root / "light.json").read_text())["light_position"]["cylinders"]
    args = []
    for i, c in enumerate(obs_px):
        (u1, v1), (u2, v2) = np.rint(c["endpoints_px"]).astype(int)
        args += ["--cylinder", f"{root / f'c{i + 1}.png'}:{u1},{v1},{u2},{v2}"]
    out = root / "light_paper.json"
    assert main(["light-position", str(root / "scan"), *args, "--method", "paper", "-o", str(out)]) == 0
    assert "endpoints (user)" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["light_position"]["method"] == "paper"


@pytest.mark.parametrize("extra,message", [
    (None, "needs at least three --cylinder masks, got 2"),
    ([":1,2,3"], "the mask file is missing"),
    (["X.png:1,2,3"], "must be four numbers U1,V1,U2,V2"),
    (["small.png"], "is 10x10 pixels but the scan is 320x240"),
    (["c3.png:300,5,301,6"], "endpoint (300, 5) of cylinder 3 lies outside its mask"),
])
def test_cli_argument_errors(scan_folder, capsys, extra, message):
    root, _ = scan_folder
    args = ["light-position", str(root / "scan"), "--cylinder", str(root / "c1.png"),
            "--cylinder", str(root / "c2.png")]
    if extra is not None:
        spec = extra[0]
        if not spec.startswith(":"):
            spec = str(root / spec)
        args += ["--cylinder", spec]
    assert main(args + ["-o", str(root / "x.json")]) == 2
    assert message in capsys.readouterr().err


def test_cli_missing_scan(scan_folder, capsys):
    root, _ = scan_folder
    assert main(["light-position", str(root / "nope"), *_cyl_args(root), "-o", str(root / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "reflectlab: error:" in err and "nope" in err


def test_cli_cylinder_without_highlight(scan_folder, capsys):
    root, _ = scan_folder
    from reflectlab.core.io.scan_io import load_scan
    labels_free = load_scan(root / "dull")  # same geometry as the main scan: its masks apply
    assert labels_free.shape == (240, 320)
    assert main(["light-position", str(root / "dull"), *_cyl_args(root), "-o", str(root / "x.json")]) == 2
    assert "cylinder 2 shows no highlight streak" in capsys.readouterr().err


def test_cli_near_parallel_layout(scan_folder, capsys):
    root, _ = scan_folder
    assert main(["light-position", str(root / "parallel"), *_cyl_args(root, "p"), "--method", "paper",
                 "-o", str(root / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "so that its axis is not parallel to cylinder" in err and "run without --method paper" in err
    assert not (root / "x.json").exists()


# -- the virtual lab (core/lab/synth.py), when present --------------------------------------
SCENE = Path(__file__).resolve().parents[1] / "resources" / "scenes" / "calib_cylinders.json"


def test_virtual_lab_calibration_scene():
    # Full resolution: the acceptance figure is for the digitizer's 640x480 grid.
    from reflectlab.core.lab.scene import load_scene
    from reflectlab.core.lab.synth import synthesize
    assert SCENE.exists()
    res = synthesize(load_scene(SCENE), bounces=0)
    P = np.asarray(res.truth["light"]["position_mm"], float)
    masks = [res.labels == i + 1 for i in range(len(res.object_names))]
    out = estimate_light_position(res.scan, masks)
    assert np.linalg.norm(out.position_mm - P) < 1.0
    assert np.all(np.abs(out.position_mm - P) < 3 * out.uncertainty_mm)
    paper = estimate_light_position(res.scan, masks, method="paper")
    assert np.linalg.norm(paper.position_mm - P) < 3.0


def test_weak_direction_note_names_the_loose_direction():
    from reflectlab.core.cli.cmd_light_position import weak_direction_note

    text = weak_direction_note(np.diag([0.1, 0.1, 25.0]), [0, 0, -100], [0, 0, 20])
    assert "+-5.0 mm" in text and "from the digitizer to the lamp" in text and "spread the cylinders" in text
    assert "[1.00, 0.00, 0.00]" in weak_direction_note(np.diag([9.0, 0.1, 0.1]), [0, 0, -100], [0, 0, 20])
    assert weak_direction_note(np.diag([0.1, 0.2, 0.3]), [0, 0, -100], [0, 0, 20]) == ""


def _upper_left_lamp_layout(light, seed=2):
    """Three cylinders (one upright, two tilted about 20 degrees) and a lamp up to the left, near the digitizer."""
    s20, c20 = np.sin(np.radians(20)), np.cos(np.radians(20))
    objs = [Cyl((-110, -60, -620), (0, 1, 0), 12, 110, Rd=(0.3, 0.3, 0.3), Rs=(0.7, 0.7, 0.7), n=150),
            Cyl((-10, -55, -580), (s20, c20, 0), 20, 110, Rd=(0.4, 0.35, 0.3), Rs=(0.7, 0.7, 0.7), n=80),
            Cyl((100, -50, -660), (-s20, c20, 0.15), 16, 110, Rd=(0.3, 0.4, 0.35), Rs=(0.7, 0.7, 0.7), n=200)]
    lab = Lab(width=320, height=240, fov_y_deg=22.0, objects=objs, light=light, exposure=3.0, range_noise_mm=0.1,
              intensity_noise=0.002, seed=seed)
    scan, labels, _, _ = render(lab)
    return scan, [labels == i for i in (1, 2, 3)]


def test_a_layout_that_leaves_the_light_undetermined_is_refused_with_the_loose_direction():
    # The planes pass the angle and conditioning tests but meet metres away, uncertain by metres:
    # an estimate like that must not come back as a light position.
    scan, masks = _upper_left_lamp_layout((-300.0, 150.0, 0.0))
    with pytest.raises(GeometryError, match=r"do not locate the light: .* uncertain by .* along \[") as exc:
        estimate_light_position(scan, masks, method="paper")
    assert "spread the cylinders farther apart" in str(exc.value)
    # the default falls back to the full streak model, whose intensities fix the light along that line
    res = estimate_light_position(scan, masks)
    assert res.method == "streak-model" and "uncertain by" in res.extra["model_reason"]
    assert np.all(np.abs(res.position_mm - np.array([-300.0, 150.0, 0.0])) < 3 * res.uncertainty_mm)


def test_coinciding_planes_of_non_parallel_axes_say_to_move_not_to_turn():
    from reflectlab.core.method.light_position import check_layout

    n = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.999, 0.02]])
    axes = [np.array([0.0, 1.0, 0.0]), np.array([0.34, 0.94, 0.0]), np.array([-0.34, 0.94, 0.0])]
    with pytest.raises(GeometryError, match="although their axes are 40 degrees apart") as exc:
        check_layout(n, ["cylinder 1", "cylinder 2", "cylinder 3"], axes)
    assert "move cylinder 3 sideways or in depth" in str(exc.value)
    with pytest.raises(GeometryError, match="turn cylinder 3 so that its axis is not parallel"):
        check_layout(n, ["cylinder 1", "cylinder 2", "cylinder 3"], [axes[0], axes[1], axes[1]])


def test_the_lobe_fits_closed_form_jacobian_matches_central_differences():
    # The streak centre fit runs on the closed-form derivative; a wrong term would move every light position.
    from reflectlab.core.method.highlight_streak import _lobe_model, _lobe_model_jacobian

    rng = np.random.default_rng(3)
    x = np.linspace(-0.25, 0.25, 80)
    lin = np.column_stack([np.ones_like(x), x, x * x])
    for _ in range(6):
        p = np.concatenate([[rng.normal(0, 0.03), np.log(rng.uniform(4, 5000))], rng.uniform(0.05, 1.0, 3),
                            rng.normal(0, 0.3, 9)])
        J = _lobe_model_jacobian(p, x, lin).reshape(-1, p.size)
        h = 1e-6 * np.maximum(1.0, np.abs(p))
        J_num = np.stack([(_lobe_model(p + h[k] * e, x, lin) - _lobe_model(p - h[k] * e, x, lin)).ravel() / (2 * h[k])
                          for k, e in enumerate(np.eye(p.size))], axis=1)
        assert J.shape == J_num.shape
        assert np.abs(J - J_num).max() < 1e-5 * max(1.0, np.abs(J_num).max())


def test_the_streaks_running_median_is_the_median_of_each_window():
    # The diffuse level under the streak: each sample's window median, NaN readings left out, ties and
    # windows of even count included (the mean of the two middle values).
    from reflectlab.core.method.highlight_streak import _running_median

    rng = np.random.default_rng(5)
    for n in (1, 2, 9, 40, 301):
        theta = np.sort(np.round(rng.uniform(-0.4, 0.4, n), 2))
        g = np.round(rng.normal(1.0, 0.3, n), 1)
        if n > 2:
            g[rng.integers(0, n, 2)] = np.nan
        got = _running_median(theta, g, 0.1)
        for i in range(n):
            win = g[(np.abs(theta - theta[i]) <= 0.1) & ~np.isnan(g)]
            assert (np.isnan(got[i]) and win.size == 0) or got[i] == np.median(win), (n, i)


def test_near_parallel_streak_model_states_a_sigma_that_covers_its_error():
    # Issue 12: on near-parallel cylinders the angles alone leave P loose and the streak model's angle
    # block decides x and z; the lobe's fitted centre lies where L(r) cos^n(beta) peaks, a tenth of a
    # milliradian from where cos(beta) does (light_position._centre_shift).  Without that shift z was
    # 0.86 mm off at a stated 1-sigma of 0.27 mm on this scan (|z| 3.2).
    from scipy import ndimage
    from reflectlab.core.lab.scene import load_scene
    from reflectlab.core.lab.synth import synthesize

    scene = load_scene(Path(__file__).resolve().parent / "scenes" / "calib_parallel.json",
                       {"digitizer": {"width_px": 160, "height_px": 120}})
    res = synthesize(scene, bounces=0)
    P = np.asarray(res.truth["light"]["position_mm"], float)
    masks = [ndimage.binary_erosion(res.labels == i + 1) for i in range(len(res.object_names))]
    out = estimate_light_position(res.scan, masks)
    assert out.method == "streak-model"
    err = out.position_mm - P
    assert np.all(np.abs(err) <= 2.0 * out.uncertainty_mm), (err, out.uncertainty_mm)
    assert np.all(out.uncertainty_mm[[0, 2]] < 0.6), out.uncertainty_mm     # still useful across the line
