"""Coverage of the uncertainty budget at a small scale (issue 12; the full study is
benchmarks/bench_coverage.py, 20 seeds at full size).

Each test runs a few fixed seeds of sensor and range noise and counts how often the
2-sigma interval holds the truth.  Thresholds are set from the binomial law so that
an honest budget (coverage about 95 %) passes with a wide margin and a budget that
misses its sources fails: with 8 cases, at most 2 misses (an honest 95 % budget has
more than 2 misses with probability 0.6 %; the issue's n, 0 % covered, misses all 8).
The seeds are fixed, so a result is deterministic.
"""
from __future__ import annotations

import numpy as np
import pytest

from analytic_lab import Cyl, Lab, render
from coverage_lab import Trial, add_fit, add_light, analytic_cylinders, analytic_plates, calibrated_light, summary

from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.method.reflectance import fit_reflectance

TRUE = dict(Rd=(0.6, 0.5, 0.42), Rs=(0.15, 0.2, 0.12), n=70.0)


def drawn_light(lab: Lab, rng) -> Light:
    """The light as a calibration would state it: P and (kq, kl, kc) drawn from their stated covariances."""
    cov_p = np.diag([0.06, 0.16, 0.22]) ** 2
    P = np.asarray(lab.light) + rng.multivariate_normal(np.zeros(3), cov_p)
    coef = np.stack([lab.kq, lab.kl, lab.kc], 1)
    # a relative L error of about 0.05 %: kc +- 0.05 %, kl and kq a few tenths of a percent
    sd = np.abs(coef) * np.array([3e-3, 1e-3, 5e-4])
    cov_a = np.array([np.diag(s ** 2) for s in sd])
    coef = coef + rng.standard_normal(coef.shape) * sd
    return Light(P, cov_p, Attenuation(coef[:, 0], coef[:, 1], coef[:, 2]), {"attenuation": {"covariance": cov_a.tolist()}})


@pytest.fixture(scope="module")
def fit_trials():
    trials = []
    for seed in range(8):
        lab = Lab(width=160, height=120, fov_y_deg=20.0, objects=[Cyl((0, -100, -600), (0, 1, 0), 60, 200, **TRUE)],
                  exposure=2.5, range_noise_mm=0.05, intensity_noise=0.002, seed=seed)
        scan, labels, _, _ = render(lab)
        t = Trial()
        add_fit(t, fit_reflectance(scan, labels == 1, drawn_light(lab, np.random.default_rng(50 + seed))), **TRUE)
        trials.append(t)
    return trials


@pytest.mark.parametrize("parameter", ["Rd", "Rs", "n"])
def test_fit_intervals_hold_the_truth(fit_trials, parameter):
    s = summary(fit_trials)[parameter]
    misses = round((1 - s["coverage_2sigma"]) * s["cases"])
    assert misses <= max(2, s["cases"] // 8), s
    assert s["median_abs_z"] < 1.3, s            # not merely wide: about 0.67 for an honest sigma
    useful = {"Rd": 0.003, "Rs": 0.03, "n": 0.03}[parameter]
    assert s["median_sigma"] < useful, s        # and still useful


def test_statistical_term_alone_does_not_cover_n(fit_trials):
    # the failure the issue measured: the fit's own covariance treats the normals as exact
    s = summary(fit_trials, statistical_only=True)["n"]
    assert s["coverage_2sigma"] < 0.75, s


@pytest.fixture(scope="module")
def light_trials():
    trials = []
    for seed in range(3):
        cyl_scan, masks = analytic_cylinders(seed)
        light, total = calibrated_light(cyl_scan, masks, analytic_plates(seed, size=(120, 90)))
        t = Trial()
        truth = Lab()
        add_light(t, light, total, np.asarray(truth.light), Attenuation(truth.kq, truth.kl, truth.kc), 560.0)
        trials.append(t)
    return trials


@pytest.mark.parametrize("parameter", ["P", "L"])
def test_light_intervals_hold_the_truth(light_trials, parameter):
    s = summary(light_trials)[parameter]          # 9 cases: 3 axes / channels x 3 seeds
    misses = round((1 - s["coverage_2sigma"]) * s["cases"])
    assert misses <= 2, s
    assert s["median_abs_z"] < 1.3, s
    if parameter == "P":
        assert s["median_sigma"] < 0.5, s        # mm


@pytest.fixture(scope="module")
def small_fit():
    """A fit of the analytic cylinder (160x120) with its prepared region and the light it used."""
    from reflectlab.core.method.reflectance import FitSettings, fit_prepared
    from reflectlab.core.method.separation import prepare_region

    lab = Lab(width=160, height=120, fov_y_deg=20.0, objects=[Cyl((0, -100, -600), (0, 1, 0), 60, 200, **TRUE)],
              exposure=2.5, range_noise_mm=0.05, intensity_noise=0.002, seed=3)
    scan, labels, _, _ = render(lab)
    light = drawn_light(lab, np.random.default_rng(53))
    prep = prepare_region(scan, labels == 1, light.position_mm, light.attenuation)
    return scan, labels == 1, light, prep, fit_prepared(prep, FitSettings())


def test_the_lobe_carries_the_error_of_rd(small_fit):
    # The joint highlight fit takes s = I/L - Rd cos(alpha) with Rd exact; the budget's diffuse_baseline
    # term propagates Rd's statistical sigma through it.  Against the lobe refitted with each channel's
    # Rd moved by its sigma (the same fit, run again), to the linearisation's accuracy.
    from reflectlab.core.method.fit_budget import baseline_coupling
    from reflectlab.core.method.reflectance import joint_highlight
    from reflectlab.core.model.fit_result import HIGHLIGHT

    scan, region, light, prep, fit = small_fit
    pred = baseline_coupling(prep, fit)
    hl = np.asarray(fit.pixels.cls) == HIGHLIGHT
    L = prep.L[hl]

    def lobe(rd):
        s = (prep.intensity[hl] - L * rd * prep.cos_alpha[hl][:, None]) / L
        n, rs, *_ = joint_highlight(s, L, prep.cos_beta[hl], n_start=fit.n)
        return np.r_[rs, n]

    base = lobe(np.asarray(fit.Rd, float))
    var = np.zeros(4)
    for c in range(3):
        d = np.zeros(3)
        d[c] = fit.Rd_sigma[c]
        var += (lobe(np.asarray(fit.Rd, float) + d) - base) ** 2
    assert np.allclose(pred[3:], np.sqrt(var), rtol=0.03), (pred, np.sqrt(var))
    assert np.all(pred[:3] == 0) and np.all(pred[3:] > 0)
    # and it is not negligible beside the statistical term of the lobe (about half of it here)
    assert pred[6] > 0.2 * fit.n_sigma, (pred, fit.n_sigma)


def test_the_normals_bootstrap_draws_from_the_data(small_fit):
    # A constant seed made every measurement of a similar region draw the same noise fields, so the
    # 16-replicate term's sampling error was one error shared by all of them (12-16 % low for Rs on
    # the virtual lab's white cylinder).  Seeded from the data: the same scan gives the same budget,
    # another scan of the same object other draws.
    from dataclasses import replace

    from reflectlab.core.method.fit_budget import data_seed, reflectance_budget
    from reflectlab.core.method.reflectance import FitSettings, fit_prepared

    scan, region, light, prep, fit = small_fit
    a = np.arange(12.0)
    b = a.copy()
    b[5] = np.nextafter(b[5], 99.0)
    assert data_seed(a) == data_seed(a.copy()) and data_seed(a) != data_seed(b)
    st = FitSettings()
    one = reflectance_budget(fit, scan, region, prep, light, st, fit_prepared, replicates=4)
    again = reflectance_budget(fit, scan, region, prep, light, st, fit_prepared, replicates=4)
    assert np.array_equal(one.sources("n")["normals"].sigma, again.sources("n")["normals"].sigma)
    # the same points, one pixel's intensity changed by 1e-9 (relative): with the same draws the term
    # would move by about that much; with other draws, by the sampling error of 4 replicates (tens of %)
    bumped = replace(prep, intensity=prep.intensity.copy())
    bumped.intensity[np.nonzero(prep.measured)[0][0]] *= 1.0 + 1e-9
    other = reflectance_budget(fit, scan, region, bumped, light, st, fit_prepared, replicates=4)
    s1, s2 = float(one.sources("n")["normals"].sigma), float(other.sources("n")["normals"].sigma)
    assert abs(s2 / s1 - 1.0) > 1e-3, (s1, s2)
    assert "diffuse_baseline" in one.sources("n") and "diffuse_baseline" in one.sources("Rs")



def test_the_virtual_lab_digitizes_each_scene_with_its_own_noise():
    # digitize draws its noise from the seed alone: with one seed for a trial's scenes (all 320x240) the
    # cylinders', the plates' and the target's scans carried the same noise fields, so the light's and the
    # target's errors were correlated (the light check's real spread of n: 0.063 shared, 0.045 separate)
    from coverage_lab import VirtualLab, scan_seed

    names = (VirtualLab.CALIB, *VirtualLab.PLATES, "paper_pair", "paper_pair_alone")
    seeds = {scan_seed(n, s) for n in names for s in (0, 1, 100, 2039, 3199)}
    assert len(seeds) == len(names) * 5
    assert scan_seed("plate_1", 7) == scan_seed("plate_1", 7)
