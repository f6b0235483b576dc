"""Reflectance fit (METHOD §5) against the analytic lab's truth."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from analytic_lab import Cyl, Lab, Plane, render

from reflectlab.core.cli import main
from reflectlab.core.errors import FitError, FormatError
from reflectlab.core.surface.grid_mesh import normals_from_grid
from reflectlab.core.io.imageio import read_image, write_mask
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.material import load_material
from reflectlab.core.method.reflectance import fit_prepared, fit_reflectance
from reflectlab.core.model.fit_result import FitSettings, class_map_path, save_fit
from reflectlab.core.io.scan_io import save_scan
from reflectlab.core.method.separation import prepare_region, region_normals
from reflectlab.core.model.fit_result import DIFFUSE, HIGHLIGHT, INTERREFLECTION, SATURATED, UNUSABLE

RD = np.array([0.81, 0.84, 0.88])
RS = np.array([0.084, 0.192, 0.112])
N_TRUE = 103.0


def contamination(amp):
    """A smooth reddish bump growing toward the right rim of cylinder 1 (a red neighbour's light)."""
    def extra(x, normals, labels):
        g = amp * np.exp((x[..., 0] - 60.0) / 12.0) * (labels == 1)
        return g[..., None] * np.array([1.0, 0.35, 0.3])
    return extra


def cylinder_scene(seed=0, amp=0.0, exposure=2.5, size=(240, 180), Rs=RS, n=N_TRUE):
    lab = Lab(width=size[0], height=size[1], fov_y_deg=20.0,
              objects=[Cyl((0, -100, -600), (0, 1, 0), 60, 200, Rd=tuple(RD), Rs=tuple(Rs), n=n)],
              exposure=exposure, range_noise_mm=0.05, intensity_noise=0.002, seed=seed)
    scan, labels, normals, _ = render(lab, extra=contamination(amp) if amp else None)
    light = Light(np.array(lab.light), None, Attenuation(lab.kq, lab.kl, lab.kc))
    return scan, labels == 1, light


@pytest.fixture(scope="module")
def clean():
    return cylinder_scene(seed=0)


@pytest.fixture(scope="module")
def contaminated():
    return cylinder_scene(seed=0, amp=0.12)


def rel(a, b):
    return np.abs(np.asarray(a) / np.asarray(b) - 1)


# ----------------------------------------------------------------------------- acceptance
def test_detection_removes_the_interreflection_bias(contaminated):
    scan, region, light = contaminated
    prep = prepare_region(scan, region, light.position_mm, light.attenuation)
    paper_no = fit_prepared(prep, FitSettings(estimator="paper", interreflection_detection=False))
    paper_det = fit_prepared(prep, FitSettings(estimator="paper"))
    default_det = fit_prepared(prep, FitSettings())
    bias = paper_no.Rd / RD - 1
    assert bias[0] > 0.04 and np.all(bias > 0.01), bias          # biased upward, most in red
    assert np.all(rel(paper_det.Rd, RD) < 0.01), paper_det.Rd / RD - 1
    assert np.all(rel(default_det.Rd, RD) < 0.01), default_det.Rd / RD - 1
    assert default_det.counts["interreflection"] > 0.1 * default_det.counts["diffuse_only"]


def test_no_contamination_flags_under_two_percent(clean):
    scan, region, light = clean
    fit = fit_reflectance(scan, region, light)
    assert fit.counts["interreflection"] < 0.02 * fit.counts["diffuse_only"], fit.counts
    assert np.all(rel(fit.Rd, RD) < 0.005)


def test_default_estimator_meets_n_and_rs(clean):
    scan, region, light = clean
    fit = fit_reflectance(scan, region, light)
    assert rel(fit.n, N_TRUE) < 0.10, fit.n
    assert np.all(rel(fit.Rs, RS) < 0.05), fit.Rs / RS - 1
    # the stated uncertainties are finite and cover the error within a few sigma
    assert np.all(np.isfinite(fit.Rs_sigma)) and np.isfinite(fit.n_sigma)
    assert abs(fit.n - N_TRUE) < 5 * fit.n_sigma + 0.02 * N_TRUE


def test_default_estimator_beats_the_papers():
    err = {"paper": [], "default": []}
    for seed in (1, 2, 3):
        scan, region, light = cylinder_scene(seed=seed, size=(200, 150))
        prep = prepare_region(scan, region, light.position_mm, light.attenuation)
        for est in err:
            f = fit_prepared(prep, FitSettings(estimator=est))
            err[est].append((rel(f.n, N_TRUE), np.max(rel(f.Rs, RS)), np.max(rel(f.Rd, RD))))
    e_p, e_d = np.array(err["paper"]), np.array(err["default"])
    # On beta-binned means (issue 12) the paper's n is close; the least squares is still better on average
    assert e_d[:, 0].mean() < e_p[:, 0].mean(), (e_d, e_p)      # n, over the seeds
    assert np.all(e_p[:, 0] < 0.05), e_p                          # ... and the paper's is meaningful
    assert np.all(e_d[:, 1] < e_p[:, 1]), (e_d, e_p)           # Rs, every seed
    assert e_d[:, 2].mean() <= e_p[:, 2].mean() + 1e-4         # Rd no worse


# ----------------------------------------------------------------------------- classes and counts
def test_counts_partition_the_region_and_match_the_class_map(contaminated):
    scan, region, light = contaminated
    fit = fit_reflectance(scan, region, light)
    c, cm = fit.counts, fit.class_map
    assert c["region"] == int(region.sum()) == c["unusable"] + c["diffuse_only"] + c["highlight"]
    assert c["diffuse_used"] == int((cm == DIFFUSE).sum())
    assert c["highlight_used"] == int((cm == HIGHLIGHT).sum())
    assert c["interreflection"] == int((cm == INTERREFLECTION).sum())
    assert c["saturated"] == int((cm == SATURATED).sum())
    assert c["unusable"] == int((cm == UNUSABLE).sum())
    assert np.all(cm[~region] == 0)
    # flagged pixels sit where the contamination is (toward x = +60 mm)
    x = scan.points_mm[..., 0]
    assert np.nanmedian(x[cm == INTERREFLECTION]) > np.nanmedian(x[cm == DIFFUSE]) + 10
    px = fit.pixels
    assert px.cos_alpha.shape == (c["region"],) and px.I_over_L.shape == (c["region"], 3)
    assert np.all(np.isnan(px.Is_over_L[px.cls != HIGHLIGHT]))


def test_saturated_highlight_pixels_are_excluded():
    scan, region, light = cylinder_scene(seed=4, exposure=2.5, Rs=(0.6, 0.7, 0.6), n=60.0)
    fit = fit_reflectance(scan, region, light)
    assert fit.counts["saturated"] > 50
    assert np.all(scan.saturated()[fit.class_map == SATURATED])
    assert not np.any(scan.saturated()[(fit.class_map == HIGHLIGHT) | (fit.class_map == DIFFUSE)])
    assert rel(fit.n, 60.0) < 0.10 and np.all(rel(fit.Rs, (0.6, 0.7, 0.6)) < 0.05), (fit.n, fit.Rs)


def test_shadowed_pixels_are_unusable():
    # a thin cylinder in front casts a shadow on a white board
    lab = Lab(width=200, height=150, fov_y_deg=24.0, exposure=2.5, seed=5, range_noise_mm=0.02,
              objects=[Plane((0, 0, -650), (0, 0, 1), 150, Rd=(0.7, 0.7, 0.7), Rs=(0.1, 0.1, 0.1), n=50),
                       Cyl((-40, -150, -560), (0, 1, 0), 8, 300, Rd=(0.5, 0.5, 0.5), Rs=(0, 0, 0))])
    scan, labels, normals, img = render(lab)
    region = labels == 1
    light = Light(np.array(lab.light), None, Attenuation(lab.kq, lab.kl, lab.kc))
    prep = prepare_region(scan, region, light.position_mm, light.attenuation)
    truth = (img[prep.v, prep.u].sum(axis=1) == 0)          # no direct light reached them
    assert truth.sum() > 100
    ok = prep.reliable
    assert not np.any(prep.shadowed & ~truth & ok)           # no false shadows
    # The single-view mesh lacks the blocker's unseen back, so the cast shadow is narrower
    # than the truth by a few pixels at each edge; its core is found.
    t_img = np.zeros(labels.shape, np.uint8)
    t_img[prep.v[truth], prep.u[truth]] = 1
    core = cv2.erode(t_img, np.ones((9, 9), np.uint8))[prep.v, prep.u].astype(bool)
    assert core.sum() > 50 and np.mean(prep.shadowed[core & ok]) > 0.98
    fit = fit_prepared(prep)
    assert np.all(fit.class_map[prep.v[prep.shadowed], prep.u[prep.shadowed]] == UNUSABLE)
    # the missed shadow edges are far below the cosine curve: made unusable, not averaged into Rd
    missed = truth & ~prep.shadowed
    assert missed.sum() > 50 and np.all(fit.pixels.cls[missed] == UNUSABLE)
    assert fit.counts["below_curve"] > 0
    assert np.all(rel(fit.Rd, 0.7) < 0.01), fit.Rd


def test_region_normals_equal_the_plane_fit_on_planes_and_near_holes():
    lab = Lab(width=120, height=90, objects=[Plane((0, 0, -600), (0.3, 0.1, 1), 200),
                                             Plane((45, 0, -420), (0, 0, 1), 12)], range_noise_mm=0.0)
    scan, labels, normals, _ = render(lab)
    valid = scan.valid()
    valid[40:43, 20:30] = False
    g = normals_from_grid(scan.points_mm, valid, scan.viewpoint_mm)
    v, u = np.nonzero(valid)
    n, reliable = region_normals(scan.points_mm, valid, scan.viewpoint_mm, v, u)
    assert np.array_equal(reliable, g.reliable[v, u])
    ok = reliable
    assert np.max(np.linalg.norm(n[ok] - normals[v, u][ok], axis=1)) < 1e-4
    assert np.max(np.linalg.norm(n[ok] - g.normals[v, u][ok], axis=1)) < 1e-4


def test_region_normals_are_unbiased_on_curved_surfaces():
    lab = Lab(width=240, height=180, objects=[Cyl((0, -100, -600), (0, 1, 0), 60, 200)])
    scan, labels, normals, _ = render(lab)
    valid = scan.valid()
    v, u = np.nonzero(labels == 1)
    n, reliable = region_normals(scan.points_mm, valid, scan.viewpoint_mm, v, u)
    g = normals_from_grid(scan.points_mm, valid, scan.viewpoint_mm)
    view = scan.viewpoint_mm - scan.points_mm[v, u]
    cos_view = np.einsum("ij,ij->i", normals[v, u], view / np.linalg.norm(view, axis=1)[:, None])
    sel = reliable & (cos_view > 0.6) & (cos_view < 0.75)
    mine = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n[sel], normals[v, u][sel]), -1, 1)))
    plane = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", g.normals[v, u][sel], normals[v, u][sel]), -1, 1)))
    assert np.median(plane) > 0.05 and np.median(mine) < 0.3 * np.median(plane), (np.median(mine), np.median(plane))


def test_refit_on_a_prepared_region_matches(clean):
    scan, region, light = clean
    prep = prepare_region(scan, region, light.position_mm, light.attenuation)
    a = fit_prepared(prep, FitSettings(beta_threshold_deg=15))
    b = fit_reflectance(scan, region, light, FitSettings(beta_threshold_deg=15), budget=False)
    assert np.allclose(a.Rd, b.Rd) and a.n == pytest.approx(b.n) and a.counts == b.counts
    # with the budget, the values differ from the plain fit by exactly the corrections it records
    c = fit_reflectance(scan, region, light, FitSettings(beta_threshold_deg=15), prepared=prep)
    assert c.n == pytest.approx(a.n + float(c.budget.corrections["n"]["normals_bias"]))
    np.testing.assert_allclose(c.Rd, a.Rd + c.budget.corrections["Rd"]["normals_bias"])
    assert a.counts["highlight"] < fit_prepared(prep).counts["highlight"]


def test_save_fit_writes_material_and_class_map(clean, tmp_path):
    scan, region, light = clean
    fit = fit_reflectance(scan, region, light)
    mat = save_fit(fit, tmp_path / "white.json", name="white")
    back = load_material(tmp_path / "white.json")
    assert np.allclose(back.Rd, fit.Rd) and back.n == pytest.approx(fit.n) and back.name == "white"
    doc = json.loads((tmp_path / "white.json").read_text())
    assert doc["class_map"] == "white.classes.png" and doc["counts"] == fit.counts
    assert doc["settings"]["estimator"] == "default" and "uncertainty" in doc and "residuals" in doc
    cm = read_image(class_map_path(tmp_path / "white.json"))
    assert np.array_equal(cm, fit.class_map)
    assert mat.document["class_map"] == "white.classes.png"


# ----------------------------------------------------------------------------- API errors
def test_api_errors(clean):
    scan, region, light = clean
    with pytest.raises(FitError, match="selects no pixel"):
        fit_reflectance(scan, np.zeros_like(region), light)
    with pytest.raises(FitError, match="masks must match the scan pixel for pixel"):
        fit_reflectance(scan, np.ones((3, 4), bool), light)
    with pytest.raises(FormatError, match="no attenuation"):
        fit_reflectance(scan, region, Light(light.position_mm))
    for bad in (0.0, 90.0, -5.0, float("nan")):
        with pytest.raises(FitError, match="between 0 and 90 degrees"):
            fit_reflectance(scan, region, light, FitSettings(beta_threshold_deg=bad))
    with pytest.raises(FitError, match="unknown estimator"):
        fit_reflectance(scan, region, light, FitSettings(estimator="best"))


# ----------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def cli_files(tmp_path_factory, clean):
    scan, region, light = clean
    root = tmp_path_factory.mktemp("fit")
    save_scan(scan, root / "scan")
    write_mask(root / "region.png", region)
    light.save(root / "light.json")
    Light(light.position_mm).save(root / "no_att.json")
    write_mask(root / "empty.png", np.zeros_like(region))
    write_mask(root / "small.png", np.ones((10, 10), bool))
    # a few pixels far from the highlight: too few diffuse pixels
    few = np.zeros_like(region)
    v, u = np.nonzero(region)
    few[v[:20], u[:20]] = True
    write_mask(root / "few.png", few)
    # a region without highlight
    prep = prepare_region(scan, region, light.position_mm, light.attenuation)
    nohl = np.zeros_like(region)
    sel = prep.beta_deg > 30
    nohl[prep.v[sel], prep.u[sel]] = True
    write_mask(root / "nohl.png", nohl)
    # the same scan with the highlight clipped
    sat = scan.image.copy()
    hl = prep.beta_deg <= 22
    sat[prep.v[hl], prep.u[hl]] = 255
    from reflectlab.core.model.scan import Scan
    save_scan(Scan(scan.points_mm, sat, scan.viewpoint_mm, scan.meta), root / "sat_scan")
    return root


def test_cli_fit_writes_material(cli_files, capsys):
    r = cli_files
    out = r / "out" / "material.json"
    assert main(["fit", str(r / "scan"), "--region", str(r / "region.png"), "--light", str(r / "light.json"),
                 "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "diffuse-only" in text and "n = " in text and "material.classes.png" in text
    doc = json.loads(out.read_text())
    assert set(doc) >= {"Rd", "Rs", "n", "counts", "uncertainty", "residuals", "settings"}
    assert (r / "out" / "material.classes.png").exists()
    assert np.all(rel(doc["Rd"], RD) < 0.01)
    assert main(["fit", str(r / "scan"), "--region", str(r / "region.png"), "--light", str(r / "light.json"),
                 "--estimator", "paper", "--no-interreflection-detection", "--beta-threshold", "15",
                 "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["settings"] == {**doc["settings"], "estimator": "paper", "interreflection_detection": False,
                               "beta_threshold_deg": 15.0}
    assert doc["counts"]["interreflection"] == 0


@pytest.mark.parametrize("case, message", [
    (dict(region="empty.png"), "the region mask selects no pixel"),
    (dict(region="small.png"), "is 10x10 pixels but the scan is 240x180"),
    (dict(light="no_att.json"), "has a light position but no attenuation: run 'reflectlab light-color"),
    (dict(region="few.png"), "unsaturated diffuse-only pixels .* at least 30 are needed: enlarge the region"),
    (dict(beta="95"), "beta threshold must be between 0 and 90 degrees"),
    (dict(beta="0"), "beta threshold must be between 0 and 90 degrees"),
])
def test_cli_fit_errors(cli_files, capsys, case, message):
    import re
    r = cli_files
    out = r / "err" / "material.json"
    argv = ["fit", str(r / case.get("scan", "scan")), "--region", str(r / case.get("region", "region.png")),
            "--light", str(r / case.get("light", "light.json")), "--beta-threshold", case.get("beta", "20"),
            "-o", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("reflectlab: error: ")
    assert re.search(message, err), err
    assert not out.exists()


@pytest.mark.parametrize("case", [
    ((-131.8, -41.4, -112.8), 35, (0.81, 0.84, 0.88), 0.002),
    ((300.0, 0.0, -200.0), 30, (0.5, 0.4, 0.3), 0.004),
    ((-400.0, -100.0, 0.0), 25, (0.9, 0.9, 0.9), 0.01),
])
def test_clean_cylinders_are_rarely_flagged_even_on_their_dim_side(case):
    # Normal errors change cos(alpha) by tan(alpha) d_theta: the detection's
    # model tolerance must grow towards grazing light, or the dim side of a
    # clean cylinder is flagged (3.5 % of its diffuse pixels before that rule).
    from scipy import ndimage

    from analytic_lab import Cyl, Lab, render
    from reflectlab.core.model.light_model import Attenuation, Light

    light, radius, rd, noise = case
    lab = Lab(width=640, height=480, fov_y_deg=20, light=light, exposure=2.5, range_noise_mm=0.05,
              intensity_noise=noise, seed=3, objects=[Cyl((0, -80, -620), (0, 1, 0), radius, 160, Rd=rd,
                                                          Rs=(0.1, 0.1, 0.1), n=100)])
    scan, labels, _, _ = render(lab)
    fit = fit_reflectance(scan, ndimage.binary_erosion(labels == 1, iterations=3),
                          Light(np.array(light), None, Attenuation(lab.kq, lab.kl, lab.kc)), FitSettings())
    assert fit.counts["interreflection"] < 0.02 * fit.counts["diffuse_only"]
    assert np.all(np.abs(fit.Rd / np.array(rd) - 1) < 0.005)


@pytest.mark.parametrize("case, reason", [
    (dict(region="nohl.png"), "the region shows no highlight"),
    (dict(scan="sat_scan"), "highlight pixels of the region are saturated: n and Rs cannot be fitted; lower the "
                            "exposure"),
])
def test_cli_fit_without_a_usable_highlight_fits_rd_and_says_rs_n_undetermined(cli_files, capsys, case, reason):
    r = cli_files
    out = r / "undet" / "material.json"
    argv = ["fit", str(r / case.get("scan", "scan")), "--region", str(r / case.get("region", "region.png")),
            "--light", str(r / "light.json"), "-o", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "Rs, n: undetermined" in text and reason in text
    doc = json.loads(out.read_text())
    assert doc["undetermined"]["parameters"] == ["Rs", "n"] and reason in doc["undetermined"]["reason"]
    assert doc["uncertainty"]["Rs"] is None and doc["uncertainty"]["n"] is None
    assert doc["Rs"] == [0.0, 0.0, 0.0] and doc["n"] == 1.0          # no lobe rendered
    assert np.all(rel(doc["Rd"], RD) < 0.01)
    assert load_material(out).Rs.sum() == 0


def test_kept_shadow_scene_follows_the_scan_content():
    # the shadow test keeps its scene between calls (by a digest of the grid it cuts): the same
    # scan again gives the same shadows, and a scan changed in place is never served the old scene
    lab = Lab(width=160, height=120, fov_y_deg=24.0, exposure=2.5, seed=5, range_noise_mm=0.02,
              objects=[Plane((0, 0, -650), (0, 0, 1), 150, Rd=(0.7, 0.7, 0.7), Rs=(0.1, 0.1, 0.1), n=50),
                       Cyl((-40, -150, -560), (0, 1, 0), 8, 300, Rd=(0.5, 0.5, 0.5), Rs=(0, 0, 0))])
    scan, labels, _, _ = render(lab)
    region = labels == 1
    light = Light(np.array(lab.light), None, Attenuation(lab.kq, lab.kl, lab.kc))
    first = prepare_region(scan, region, light.position_mm, light.attenuation)
    again = prepare_region(scan, region, light.position_mm, light.attenuation)
    assert first.shadowed.sum() > 50
    assert np.array_equal(first.shadowed, again.shadowed)
    scan.points_mm[labels == 2] = np.nan                     # the blocker removed from the same arrays
    without = prepare_region(scan, region, light.position_mm, light.attenuation)
    assert without.shadowed.sum() < 0.1 * first.shadowed.sum()
