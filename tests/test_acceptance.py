"""Issue-2 acceptance on the virtual lab's truth: the whole method end to end.

One run of the demo pipeline (synthesis of the calibration scans and the
paper's scene, light position, light colour, fits) is shared by the tests of
this module; each test checks one acceptance figure.
"""
from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from reflectlab.core.cli import cmd_demo, main
from reflectlab.core.lab import demo as demo_module

# The demo renders the whole virtual lab at its full 640x480 (140 s of the module fixture on a quiet
# machine); the suite's 300 s hang guard is too tight for that on a loaded 2-core machine (it timed
# out there), so the guard here is scaled to the module's own work.
pytestmark = pytest.mark.timeout(1800)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One ``reflectlab demo -o DIR`` through the CLI: (the report its run_demo returned, its stdout).

    The command is run as a user runs it; the report object is the one the command printed (caught on
    its way from run_demo to the table), so the figures the tests check are the figures the user saw.
    """
    out = tmp_path_factory.mktemp("demo")
    reports = []

    def run_demo_kept(*args, **kwargs):
        rep = demo_module.run_demo(*args, **kwargs)
        reports.append(rep)
        return rep

    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(stdout):
        mp.setattr(cmd_demo, "run_demo", run_demo_kept)
        code = main(["demo", "-o", str(out)])
    assert code == 0 and len(reports) == 1
    assert reports[0].out_dir == out
    return reports[0], stdout.getvalue()


@pytest.fixture(scope="module")
def demo(demo_run):
    return demo_run[0]


def test_light_position_within_1mm_and_paper_within_3mm(demo):
    truth = demo.light_truth_mm
    assert np.linalg.norm(demo.light_streak.position_mm - truth) < 1.0
    assert np.linalg.norm(demo.light_paper.position_mm - truth) < 3.0
    # the reported uncertainty covers the error
    assert np.all(np.abs(demo.light_streak.position_mm - truth) < 4 * demo.light_streak.uncertainty_mm + 0.05)


def test_light_colour_within_1_percent_over_calibrated_range(demo):
    lo, hi = demo.attenuation_fit.range_mm
    assert lo < 300 and hi > 850
    assert np.all(demo.L_error_max_relative < 0.01)


def test_rd_with_detection_within_1_percent_and_paper_without_biased_up(demo):
    rd = np.asarray(demo.truth_material["Rd"])
    for label in ("default, detection", "paper, detection"):
        err = demo.fits[label].Rd / rd - 1
        assert np.all(np.abs(err) < 0.01), (label, err)
    bias = demo.fits["paper, no detection"].Rd / rd - 1
    assert np.all(bias >= 0.03), bias
    flagged = demo.fits["default, detection"].counts["interreflection"]
    assert flagged > 0.1 * demo.fits["default, detection"].counts["diffuse_only"]


def test_n_and_rs_of_the_default_estimator(demo):
    fit = demo.fits["default, detection"]
    t = demo.truth_material
    assert abs(fit.n / t["n"] - 1) < 0.10
    assert np.all(np.abs(fit.Rs / np.asarray(t["Rs"]) - 1) < 0.05)
    # the paper's eqs. (4)-(6), applied to beta-binned means, read n within 10 % and Rs within 20 % (issue 12;
    # measured by `reflectlab demo`: n 103.8, Rs [0.085, 0.194, 0.113]); without detection the interreflection
    # leaves the subtracted diffuse part too uncertain, and Rs, n are reported undetermined instead of a number
    paper = demo.fits["paper, detection"]
    assert abs(paper.n / t["n"] - 1) < 0.10 and not paper.residuals["paper_bins"]["n_unstable"]
    assert np.all(np.abs(paper.Rs / np.asarray(t["Rs"]) - 1) < 0.20)
    nodet = demo.fits["paper, no detection"]
    assert nodet.undetermined is not None or (abs(nodet.n / t["n"] - 1) < 0.10
                                              and np.all(np.abs(nodet.Rs / np.asarray(t["Rs"]) - 1) < 0.20))


def test_without_interreflection_detection_flags_under_2_percent(demo):
    c = demo.no_bounce.counts
    assert c["interreflection"] < 0.02 * (c["diffuse_only"])
    rd = np.asarray(demo.truth_material["Rd"])
    assert np.all(np.abs(demo.no_bounce.Rd / rd - 1) < 0.01)
    assert np.all(np.abs(demo.alone.Rd / rd - 1) < 0.01)


def test_demo_command_prints_the_table(demo_run):
    demo, out = demo_run
    for text in ("Light position", "streak least squares", "paper, three planes", "kq", "paper, no detection",
                 "default, detection", "measured alone", "truth", "Without interreflection"):
        assert text in out
    assert demo_module.format_report(demo) in out
    assert (demo.out_dir / "light.json").is_file()
    assert (demo.out_dir / "white_cylinder.material.json").is_file()
    assert (demo.out_dir / "demo_report.json").is_file()


def test_second_demo_run_reuses_the_synthesised_scans(demo, monkeypatch):
    # A second run on the same folder only re-estimates: every scene's scan is found by its key.
    def no_synthesis(*args, **kwargs):
        raise AssertionError("a cached scene was synthesised again")

    monkeypatch.setattr(demo_module, "synthesize", no_synthesis)
    scenes = [("calib_cylinders", None), *[(p, None) for p in demo_module.PLATES], ("paper_pair", None),
              ("paper_pair", 0), ("paper_pair_alone", None)]
    made = sorted(p.name for p in (demo.out_dir / "scans").iterdir())
    assert made == sorted(n if b is None else f"{n}-b{b}" for n, b in scenes)
    for name, bounces in scenes:
        folder = demo_module.synthesized_scan(name, demo.out_dir, bounces=bounces)
        assert folder.name in made and folder.parent == demo.out_dir / "scans"
