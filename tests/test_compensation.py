"""Interreflection compensation (issue 8, METHOD §8) on the virtual lab's truth.

Scenes are synthesised at 200x150 (1.5 mm pixels at 620 mm) with the scenes' own
render settings (3 bounces, 64 samples); the fits use the true light so that the
figures measure the compensation, not the light calibration.  Regions are the
objects' masks eroded by 2 pixels (a user's brush stays off the silhouette).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from reflectlab.core.cli import main
from reflectlab.core.method.compensation import (CompensationSettings, MATERIALS_FORMAT, fit_regions, load_materials,
                                          save_materials)
from reflectlab.core.errors import FitError
from reflectlab.core.io.imageio import write_mask
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.material import Material
from reflectlab.core.method.reflectance import fit_reflectance
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.lab.synth import synthesize

SMALL = {"digitizer": {"width_px": 200, "height_px": 150}}
MATTE = FitSettings(highlight=False)


class Lab:
    """A synthesised scene: scan, true light, object masks and true materials."""

    def __init__(self, name: str):
        self.result = synthesize(load_scene(scene_path(name), overrides=SMALL))
        self.scan = self.result.scan
        lt = self.result.truth["light"]
        att = Attenuation(*(np.asarray(lt["attenuation"][k], float) for k in ("kq", "kl", "kc")))
        self.light = Light(np.asarray(lt["position_mm"], float), None, att, {})
        self.truth = {o["name"]: o["material"] for o in self.result.truth["objects"]}
        self.labels = self.result.labels

    def mask(self, name: str) -> np.ndarray:
        i = self.result.object_names.index(name) + 1
        return ndimage.binary_erosion(self.labels == i, iterations=2)

    def rel(self, fit_value, name: str, key: str) -> np.ndarray:
        return np.asarray(fit_value, float) / np.asarray(self.truth[name][key], float) - 1


@pytest.fixture(scope="module")
def pair():
    return Lab("paper_pair")


@pytest.fixture(scope="module")
def corner():
    return Lab("corner")


@pytest.fixture(scope="module")
def dark():
    return Lab("dark_channel")


@pytest.fixture(scope="module")
def pair_result(pair):
    table = Material(pair.truth["table"]["Rd"], pair.truth["table"]["Rs"], pair.truth["table"]["n"], "black table")
    return fit_regions(pair.scan, [pair.mask("white_cylinder"), pair.mask("red_cylinder")], pair.light,
                       FitSettings(), names=["white_cylinder", "red_cylinder"],
                       compensation=CompensationSettings(bounces=3, surroundings=table))


@pytest.fixture(scope="module")
def corner_result(corner):
    return fit_regions(corner.scan, [corner.mask("left_plate"), corner.mask("right_plate")], corner.light, MATTE,
                       names=["left_plate", "right_plate"], compensation=CompensationSettings(bounces=3))


def test_paper_pair_at_3_bounces(pair, pair_result):
    res = pair_result
    assert res.converged and res.stop_reason == "converged" and res.iterations <= 10
    assert res.traces <= 2           # traced once (coarse receivers, then their refinement), re-weighted after
    white, red = res.regions
    assert np.all(np.abs(pair.rel(white.fit.Rd, "white_cylinder", "Rd")) < 0.005), white.fit.Rd
    assert np.all(np.abs(pair.rel(white.fit.Rs, "white_cylinder", "Rs")) < 0.03), white.fit.Rs
    assert np.all(np.abs(pair.rel(red.fit.Rd, "red_cylinder", "Rd")) < 0.01), red.fit.Rd
    # issue 12: every compensated parameter within its 2-sigma of the truth, red n within 5 % of 60
    for r in (white, red):
        for k in ("Rd", "Rs", "n"):
            z = (np.asarray(getattr(r.fit, k), float) - np.asarray(pair.truth[r.name][k], float)) / r.sigma(k)
            assert np.all(np.abs(z) <= 2), (r.name, k, getattr(r.fit, k), r.sigma(k))
        assert not r.flags, r.flags
        assert set(r.budget.sources("Rd")) >= {"statistical", "render_noise", "surroundings_model"}
    assert abs(red.fit.n / 60 - 1) < 0.05, red.fit.n
    # the loop contracts: every change after the first two is smaller than the first
    assert all(c < res.changes[0] for c in res.changes[2:])
    # pixels flagged before compensation come back once their excess is explained
    assert white.fit.counts["interreflection"] < white.initial.counts["interreflection"]
    assert white.fit.counts["diffuse_used"] > white.initial.counts["diffuse_used"]
    # the modelled interreflection is where the truth has it: the red channel most (the red neighbour)
    assert white.mean_relative[0] > white.mean_relative[1] > 0
    assert res.surroundings["source"] == "stated"
    assert np.all(np.abs(white.remaining_excess_relative) < 0.01)


def test_table_strip_does_not_join_the_cylinder_foot(pair):
    """The rim grows over the silhouette's unmarked pixels, not over the table at the cylinders' feet
    (a crease whose normals the grid mixes; joined, the lit table strip shone into the highlight)."""
    from reflectlab.core.method.compensation import _grow_rim
    from reflectlab.core.surface.grid_mesh import angular_pitch

    scan = pair.scan
    eye = np.asarray(scan.viewpoint_mm, float)
    valid = scan.valid()
    table = pair.labels == pair.result.object_names.index("table") + 1
    label = np.where(pair.mask("white_cylinder"), 0, -1)
    from reflectlab.core.method.separation import region_normals
    vv, uu = np.nonzero(valid)
    nrm, _ = region_normals(scan.points_mm, valid, eye, vv, uu, pitch=angular_pitch(scan.points_mm, eye, valid))
    normals = np.zeros(scan.points_mm.shape)
    normals[vv, uu] = nrm
    grown = _grow_rim(label, valid, normals, scan.points_mm, eye, angular_pitch(scan.points_mm, eye, valid), 4)
    added = (grown == 0) & (label < 0)
    assert added.sum() > 0                                  # the eroded silhouette comes back
    assert (added & table).sum() <= 0.02 * added.sum(), (added & table).sum()


def test_corner_compensation_where_detection_fails(corner, corner_result):
    res = corner_result
    assert res.converged and res.iterations <= 10
    for r in res.regions:
        err = corner.rel(r.fit.Rd, r.name, "Rd")
        assert np.all(np.abs(err) < 0.01), (r.name, err)
        # detection alone (the iteration-0 fit, detection on) is biased by more than 5 %
        assert np.all(corner.rel(r.initial.Rd, r.name, "Rd") > 0.05), (r.name, r.initial.Rd)
        assert r.initial.settings.interreflection_detection
        assert np.all(r.mean_relative > 0.05)
        # without detection after compensation every pixel flagged before comes back
        assert r.fit.counts["interreflection"] == 0 < r.initial.counts["interreflection"]
    # the interreflection map covers the regions only
    m = np.isfinite(res.interreflection_map[..., 0])
    assert np.array_equal(m, corner.mask("left_plate") | corner.mask("right_plate"))


def test_dark_channel_within_1_percent_in_every_channel(dark):
    target = dark.mask("target")
    res = fit_regions(dark.scan, [target], dark.light, FitSettings(), names=["target"])
    assert res.converged and res.iterations <= 10
    err = dark.rel(res.regions[0].fit.Rd, "target", "Rd")
    assert np.all(np.abs(err) < 0.01), err
    # without detection the red channel (dark, beside the red box) is biased by several percent
    plain = fit_reflectance(dark.scan, target, dark.light, FitSettings(interreflection_detection=False))
    assert dark.rel(plain.Rd, "target", "Rd")[0] > 0.03
    # the red box is part of the fitted surroundings, with its red colour
    sur = res.surroundings
    assert sur["source"] == "fitted"
    big = max(sur["materials"], key=lambda m: m["pixels"])
    assert big["Rd"][0] > 0.6 and big["Rd"][1] < 0.25 and big["Rd"][2] < 0.2
    # the modelled interreflection is far larger in the dark channel than in the others
    mr = res.regions[0].mean_relative
    assert mr[0] > 3 * mr[1]


def test_a_plate_alone_models_no_interreflection():
    lab = Lab("plate_3")
    name = lab.result.object_names[0]
    res = fit_regions(lab.scan, [lab.mask(name)], lab.light, MATTE, names=[name],
                      compensation=CompensationSettings(bounces=2, samples=32))
    r = res.regions[0]
    # nothing to reflect onto a flat plate: noise bumps of the scan must not reflect its own light
    assert np.all(r.mean_relative < 1e-3), r.mean_relative
    assert res.converged and res.iterations <= 2
    # nothing is modelled, so the pixels the detection flagged (noise, the plate's edge) come back only where
    # their excess is explained: the compensated fit lies between the detection-only and the plain fit
    plain = fit_reflectance(lab.scan, lab.mask(name), lab.light, FitSettings(highlight=False,
                                                                            interreflection_detection=False))
    assert np.all(np.abs(r.fit.Rd / plain.Rd - 1) < 2e-3)
    assert r.fit.counts["interreflection"] <= r.initial.counts["interreflection"]
    assert not r.flags, r.flags


def test_divergence_stops_with_a_clear_message(corner):
    att = corner.light.attenuation
    dim = Light(corner.light.position_mm, None, Attenuation(att.kq * 6, att.kl * 6, att.kc * 6), {})
    with pytest.raises(FitError, match="compensation diverges.*Reflectances above 1.*recalibrate the light"):
        fit_regions(corner.scan, [corner.mask("left_plate"), corner.mask("right_plate")], dim, MATTE,
                    compensation=CompensationSettings(bounces=2, samples=16))


def test_overlapping_regions_are_refused(corner):
    m = corner.mask("left_plate")
    with pytest.raises(FitError, match="overlap in .* pixels"):
        fit_regions(corner.scan, [m, m], corner.light, MATTE, names=["a", "b"])


def test_materials_document(tmp_path, corner_result):
    path = tmp_path / "materials.json"
    save_materials(corner_result, path)
    doc = json.loads(path.read_text())
    assert doc["format"] == MATERIALS_FORMAT and doc["version"] == 1
    assert [m["name"] for m in doc["materials"]] == ["left_plate", "right_plate"]
    comp = doc["compensation"]
    assert comp["iterations"] == len(comp["change_per_iteration"]) == corner_result.iterations
    assert len(comp["history"]) == comp["iterations"] + 1 and comp["history"][0]["change"] is None
    assert "did not see" in comp["limits"]
    assert (tmp_path / comp["interreflection_map"]).is_file()
    for m in doc["materials"]:
        assert (tmp_path / m["class_map"]).is_file()
        assert m["settings"]["highlight"] is False and m["Rs"] == [0.0, 0.0, 0.0]
    mats = load_materials(path)
    assert np.allclose(mats[0].Rd, corner_result.regions[0].fit.Rd)


# ----------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory, corner):
    from reflectlab.core.lab.synth import save_synth

    root = tmp_path_factory.mktemp("comp_cli")
    save_synth(corner.result, root / "scan")
    write_mask(root / "left.png", corner.mask("left_plate"))
    write_mask(root / "right.png", corner.mask("right_plate"))
    write_mask(root / "left_copy.png", corner.mask("left_plate"))
    (root / "other").mkdir()
    write_mask(root / "other" / "left.png", corner.mask("right_plate"))
    corner.light.save(root / "light.json")
    return root


def test_cli_compensate_writes_materials(cli_dir, capsys):
    r = cli_dir
    out = r / "out" / "materials.json"
    argv = ["fit", str(r / "scan"), "--region", str(r / "left.png"), "--region", str(r / "right.png"),
            "--matte", str(r / "left.png"), "--matte", str(r / "right.png"), "--light", str(r / "light.json"),
            "--compensate", "--bounces", "1", "--samples", "16", "-o", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "compensation:" in text and "iterations" in text and "before compensation" in text
    doc = json.loads(out.read_text())
    assert len(doc["materials"]) == 2 and doc["compensation"]["bounces"] == 1
    assert (r / "out" / "materials.left.classes.png").is_file()
    assert (r / "out" / "materials.interreflection.npy").is_file()
    # several regions without --compensate: independent fits, no compensation record
    out2 = r / "out" / "plain.json"
    assert main(argv[:12] + ["-o", str(out2)]) == 0
    doc2 = json.loads(out2.read_text())
    assert doc2["compensation"] is None and doc2["materials"][0]["interreflection"] is None


@pytest.mark.parametrize("extra, message", [
    (["--matte", "right.png"], "--matte .*right.png is not one of the --region masks"),
    (["--region", "other/left.png"], "two --region masks have the same file name"),
    (["--compensate", "--bounces", "5"], "--bounces must be 1, 2 or 3"),
    (["--compensate", "--surroundings", "missing.json"], "missing.json"),
    (["--region", "left_copy.png"], "overlap in .* pixels"),
])
def test_cli_compensate_errors(cli_dir, capsys, extra, message):
    import re
    r = cli_dir
    out = r / "err" / "materials.json"
    extra = [str(r / x) if x.endswith(".png") or x.endswith(".json") else x for x in extra]
    argv = ["fit", str(r / "scan"), "--region", str(r / "left.png"), "--matte", str(r / "left.png"),
            "--light", str(r / "light.json"), *extra, "-o", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("reflectlab: error: ")
    assert re.search(message, err), err
    assert not out.exists()


# ----------------------------------------------------------------------------- honest state and flags (issue 12)
@pytest.fixture(scope="module")
def pair_cli_dir(tmp_path_factory, pair):
    from reflectlab.core.lab.synth import save_synth

    root = tmp_path_factory.mktemp("comp_pair_cli")
    save_synth(pair.result, root / "scan")
    write_mask(root / "white.png", pair.mask("white_cylinder"))
    write_mask(root / "red.png", pair.mask("red_cylinder"))
    pair.light.save(root / "light.json")
    Material([0.9, 0.9, 0.9], [0, 0, 0], 1.0, "white table").save(root / "white_table.json")
    return root


def _pair_argv(r, out, *extra):
    return ["fit", str(r / "scan"), "--region", str(r / "white.png"), "--region", str(r / "red.png"),
            "--light", str(r / "light.json"), "--compensate", "--bounces", "2", "--samples", "32", *extra,
            "-o", str(out)]


def test_cli_reports_stopped_not_converged(pair_cli_dir, capsys):
    """One iteration cannot meet the tolerance: the CLI and the JSON say "stopped after 1 iteration"."""
    out = pair_cli_dir / "stopped" / "materials.json"
    assert main(_pair_argv(pair_cli_dir, out, "--max-iterations", "1")) == 0
    text = capsys.readouterr().out
    assert "compensation: stopped after 1 iteration, last change" in text
    assert "not converged" in text and "converged after" not in text
    comp = json.loads(out.read_text())["compensation"]
    assert comp["converged"] is False and comp["stop_reason"] == "iteration limit"
    assert comp["status"].startswith("stopped after 1 iteration, last change")
    assert comp["change_per_iteration_sigma"] and comp["sigma_fraction"] > 0


def test_cli_converged_only_within_tolerance(pair_cli_dir, capsys):
    out = pair_cli_dir / "conv" / "materials.json"
    assert main(_pair_argv(pair_cli_dir, out)) == 0
    text = capsys.readouterr().out
    comp = json.loads(out.read_text())["compensation"]
    assert comp["converged"] is True and comp["stop_reason"] == "converged"
    assert "compensation: converged after" in text
    # converged means the last change met the tolerance: relative, or a fraction of each parameter's sigma
    last = comp["change_per_iteration"][-1]
    assert last <= comp["tolerance"] or comp["change_per_iteration_sigma"][-1] <= comp["sigma_fraction"]
    # the budget of the compensated materials is written, per source, with the combined sigma
    mat = json.loads(out.read_text())["materials"][0]
    srcs = mat["uncertainty_budget"]["parameters"]["Rd"]["sources"]
    assert {"statistical", "render_noise", "surroundings_model"} <= set(srcs)
    assert mat["uncertainty"]["Rd"] == mat["uncertainty_budget"]["parameters"]["Rd"]["combined"]
    assert "uncertainty budget" in text and "render_noise" in text
    assert "warning:" not in text and not comp.get("flags")


def test_cli_flags_a_compensation_that_makes_the_fit_worse(pair_cli_dir, capsys):
    """A wrong surroundings material (the black table stated white) makes the model add light the scan
    does not show: the residual rises over the detection-only fit, and CLI and JSON say so in words."""
    out = pair_cli_dir / "flagged" / "materials.json"
    assert main(_pair_argv(pair_cli_dir, out, "--surroundings", str(pair_cli_dir / "white_table.json"))) == 0
    text = capsys.readouterr().out
    assert "warning: white:" in text and "rose on compensation" in text
    doc = json.loads(out.read_text())
    flags = doc["materials"][0]["interreflection"]["flags"]
    assert flags and any("cosine-fit RMS / Rd rose on compensation" in f for f in flags)
    assert doc["compensation"]["flags"]["white"] == flags


def test_masks_over_the_table_do_not_light_the_table_as_the_regions(pair):
    """Both regions brushed a few pixels into the table at the cylinders' feet: the table pixels of the
    masks do not take the cylinders' materials in the interreflection model (they are surroundings), and
    n stays where the eroded masks put it (at 640x480 a 3-pixel overshoot gave white n 114, red n 65)."""
    names = pair.result.object_names
    table = pair.labels == names.index("table") + 1
    # the brushed masks (eroded off the silhouettes) run 3 px down into the table at the feet
    white, red = pair.mask("white_cylinder"), pair.mask("red_cylinder")
    white = white | (ndimage.binary_dilation(white, iterations=5) & table)
    red = (red | (ndimage.binary_dilation(red, iterations=5) & table)) & ~white
    assert ((white | red) & table).sum() > 100
    res = fit_regions(pair.scan, [white, red], pair.light, FitSettings(), names=["white_cylinder", "red_cylinder"],
                      compensation=CompensationSettings(bounces=2, samples=32))
    assert res.surroundings["foreign_region_pixels"] >= 0.8 * ((white | red) & table).sum()
    w, r = res.regions
    assert abs(w.fit.n / 103 - 1) < 0.07 and abs(r.fit.n / 60 - 1) < 0.05, (w.fit.n, r.fit.n)
    for x in (w, r):
        assert np.all(np.abs(pair.rel(x.fit.Rd, x.name, "Rd")) < 0.01), (x.name, x.fit.Rd)


def test_cli_default_budget_has_the_plain_fits_sources_and_no_lobe_terms_when_undetermined(cli_dir, capsys):
    """Issue 12: the compensated budget holds the normals' and the light's terms by default (no flag), and a
    region whose lobe is undetermined (the right plate, asked for a highlight it does not show) states no
    Rs / n uncertainty at all: neither a budget nor a 1-sigma (it was listed with zero render noise)."""
    r = cli_dir
    out = r / "full" / "materials.json"
    argv = ["fit", str(r / "scan"), "--region", str(r / "left.png"), "--region", str(r / "right.png"),
            "--matte", str(r / "left.png"), "--light", str(r / "light.json"),
            "--compensate", "--bounces", "1", "--samples", "16", "-o", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    left, right = doc["materials"]
    for m in (left, right):
        srcs = m["uncertainty_budget"]["parameters"]["Rd"]["sources"]
        # the corner has no surroundings and its light no covariance (the light's terms need one, as in a
        # calibrated light-position file), the normals' bootstrap runs on the compensated fit
        assert {"statistical", "render_noise", "normals"} <= set(srcs), set(srcs)
    assert text.count("uncertainty budget") == 2 and "normals" in text
    assert right["undetermined"]["parameters"] == ["Rs", "n"] and "Rs, n undetermined" in text
    assert set(right["uncertainty_budget"]["parameters"]) == {"Rd"}
    assert right["uncertainty"]["Rs"] in (None, [None, None, None]) and right["uncertainty"]["n"] is None
    # --no-full-budget: the compensation's own terms only
    out2 = r / "quick" / "materials.json"
    assert main(argv[:-2] + ["--no-full-budget", "-o", str(out2)]) == 0
    srcs = json.loads(out2.read_text())["materials"][0]["uncertainty_budget"]["parameters"]["Rd"]["sources"]
    assert "normals" not in srcs and "light_position" not in srcs and "render_noise" in srcs
