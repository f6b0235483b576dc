"""Multi-exposure (HDR) scans: exposure/gain in the virtual digitizer, bracket choice, merge, float scans,
``reflectlab scan --bracket``, and the sharp-highlight acceptance of issue 16 (censored fit beside it)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from reflectlab.core.method import hdr
from reflectlab.core.cli import main
from reflectlab.core.digitizer.sim import DigitizerSimulator, TcpTransport, VirtualLab, scan_source_for
from reflectlab.core.errors import FormatError, LimitError
from reflectlab.core.model.scan import Scan, ScanMeta
from reflectlab.core.io.scan_io import load_scan, save_scan

SCENES = Path(__file__).parent / "scenes"
SHARP = SCENES / "sharp_highlight.json"


def _grid(h=24, w=32):
    pts = np.zeros((h, w, 3), np.float32)
    pts[..., 0], pts[..., 1] = np.meshgrid(np.arange(w), np.arange(h))
    pts[..., 2] = -600.0
    return pts


def _bracket(radiance, exposures, read=0.003, shot=2e-5, seed=0, bits=8):
    """Scans of one radiance field (at exposure 1, full scale 1) at ``exposures``, independent noise."""
    rng = np.random.default_rng(seed)
    top = 255 if bits == 8 else 65535
    out = []
    for e in exposures:
        x = radiance * e
        y = np.clip(x + np.sqrt(read ** 2 + shot * x) * rng.standard_normal(x.shape), 0, 1)
        codes = np.rint(y * top).astype(np.uint8 if bits == 8 else np.uint16)
        out.append(Scan(_grid(*radiance.shape[:2]), codes, [0, 0, 20],
                        ScanMeta(device="test", exposure=float(e), saturation_level=top)))
    return out


# -- the virtual digitizer's exposure and gain ---------------------------------------------------------
def test_exposure_and_gain_settings_scale_the_virtual_capture():
    lab = VirtualLab(scan_source_for(48, 36, bounces=0, samples=1), scene="sharp_highlight.json",
                     background=False, scene_dir=SCENES)
    job = lab.job()
    base = job.result.scan
    assert base.meta.exposure == 8.0 and base.meta.extra["capture"]["exposure_setting"] == 1.0
    half = job.for_settings(0.5, 1.0).result.scan
    gain = job.for_settings(0.25, 2.0).result.scan
    assert half.meta.exposure == 4.0 and gain.meta.exposure == 4.0
    assert half.meta.extra["capture"] == {"exposure_setting": 0.5, "gain": 1.0, "scene_exposure": 8.0,
                                          "relative_exposure": 4.0}
    lit = base.valid() & ~base.saturated() & (base.intensity().max(axis=2) > 0.02)
    # the codes really change (about halved) while the radiance, code / exposure, stays
    ratio = half.image[lit].astype(float).sum() / base.image[lit].astype(float).sum()
    assert 0.45 < ratio < 0.55
    assert abs(np.median(half.intensity()[lit] / base.intensity()[lit]) - 1) < 0.03
    assert half.saturated().sum() < base.saturated().sum()
    # the same settings again: the cached capture, bit for bit
    assert job.for_settings(0.5, 1.0).result is job.for_settings(0.5, 1.0).result
    # default settings: the very scan of before (the placement's render)
    assert job.for_settings(1.0, 1.0) is job


def test_a_fixed_scan_source_is_replayed_at_any_setting():
    scan = _bracket(np.full((8, 8, 3), 0.5), [1.0])[0]
    lab = VirtualLab(lambda n: scan, scene="s", background=False)
    got = lab.job().for_settings(2.0, 1.0).result.scan
    assert got is scan and got.meta.exposure == 1.0   # a recording keeps the exposure it was taken with


# -- bracket choice ----------------------------------------------------------------------------------------
def test_bracket_steps_down_until_nothing_clips():
    rad = np.full((24, 32, 3), 0.4)
    rad[10:14, 10:20] = 3.0   # a highlight 3x the clip at exposure 1
    first = _bracket(rad, [1.0])[0]
    plan = hdr.plan_bracket(first, 4, 1.0, (0.0625, 16))
    assert plan.direction == "down" and plan.exposures == [1.0, 0.25, 0.0625, 0.0625][:len(plan.exposures)]
    assert plan.clipped_pixels == 40
    calls = []

    def acquire_one(e):
        calls.append(e)
        return _bracket(rad, [e], seed=len(calls))[0]

    scans, plan = hdr.acquire_bracket(acquire_one, 4, 1.0, (0.0625, 16))
    # 0.25 already clips nothing (3.0 * 0.25 < 1): the acquisition stops there
    assert calls == [1.0, 0.25] and hdr.clipped_pixels(scans[-1]) == 0


def test_bracket_steps_up_for_dark_scenes_and_refuses_bad_requests():
    first = _bracket(np.full((24, 32, 3), 0.03), [1.0])[0]
    plan = hdr.plan_bracket(first, 3, 1.0, (0.0625, 16))
    assert plan.direction == "up" and plan.exposures == [1.0, 4.0, 16.0]
    bright = _bracket(np.full((24, 32, 3), 0.5), [1.0])[0]
    assert hdr.plan_bracket(bright, 3, 1.0).direction == "none"
    with pytest.raises(hdr.HDRError, match="2..8 scans"):
        hdr.plan_bracket(first, 9)
    with pytest.raises(hdr.HDRError, match="outside the device's range"):
        hdr.plan_bracket(first, 3, 40.0)


def test_a_device_that_does_not_record_its_exposure_gets_it_from_the_setting():
    rad = np.full((8, 8, 3), 0.4)
    rad[2:4, 2:4] = 2.5

    def acquire_one(e):
        s = _bracket(rad, [e])[0]
        s.meta.exposure = 1.0        # the device reports 1 at every setting
        return s

    scans, _ = hdr.acquire_bracket(acquire_one, 3, 1.0)
    assert [s.meta.exposure for s in scans] == [1.0, 0.25]
    assert scans[1].meta.extra["hdr_exposure_from"] == "setting"


# -- merge ----------------------------------------------------------------------------------------------
def test_merge_is_accurate_with_honest_noise_and_censors_what_clips_everywhere():
    rng = np.random.default_rng(5)
    rad = rng.uniform(0.05, 3.0, (60, 80, 3))
    rad[0:3, 0:3] = 50.0     # clipped even in the shortest exposure
    scans = _bracket(rad, [1.0, 0.25, 0.0625], read=0.003, shot=2e-5, seed=1)
    merged = hdr.merge_bracket(scans)
    assert merged.is_float and merged.image.dtype == np.float32 and merged.meta.encoding == "linear"
    noise = merged.meta.extra["hdr"]["noise"]
    assert noise["source"] == "estimated from the bracket"
    assert abs(noise["read_sigma"] / 0.003 - 1) < 0.15 and abs(noise["shot_factor"] / 2e-5 - 1) < 0.35
    ok = np.ones(rad.shape, bool)
    ok[0:3, 0:3] = False
    I, sig = merged.intensity(), merged.intensity_sigma()
    rel = np.sqrt(np.mean(((I - rad) / rad)[ok] ** 2))
    assert rel < 0.02
    z = (I - rad)[ok] / sig[ok]
    assert 0.85 < z.std() < 1.15 and abs(z.mean()) < 0.1        # the stated sigma is the actual error
    # a channel clipped in every exposure holds the shortest exposure's clip and counts as saturated
    assert merged.saturated()[0:3, 0:3].all() and merged.saturated().sum() == 9
    assert np.allclose(merged.intensity()[0:3, 0:3], 1.0 / 0.0625)
    assert merged.meta.extra["hdr"]["channels_clipped_in_every_exposure"] == 27
    # weighting beats the shortest exposure alone on the dark end
    short = scans[2].intensity()
    assert np.sqrt(np.mean(((I - rad) / rad)[ok & (rad < 0.3)] ** 2)) < \
        0.5 * np.sqrt(np.mean(((short - rad) / rad)[ok & (rad < 0.3)] ** 2))


def test_merge_takes_a_linearise_callable_and_a_stated_noise_model():
    rad = np.random.default_rng(2).uniform(0.05, 2.0, (30, 40, 3))
    # a gamma-encoded camera: the merge through the declared response and through a given callable agree
    scans = _bracket(rad, [1.0, 0.25])
    for s in scans:
        lin = s.image.astype(float) / 255
        s.image = np.rint(255 * lin ** (1 / 2.2)).astype(np.uint8)
        s.meta.encoding = "gamma:2.2"
    a = hdr.merge_bracket(scans, noise=hdr.NoiseModel(0.003, 2e-5))
    b = hdr.merge_bracket(scans, linearise=lambda c: (np.asarray(c, float) / 255) ** 2.2,
                          noise=hdr.NoiseModel(0.003, 2e-5))
    assert np.allclose(a.image, b.image) and b.meta.extra["hdr"]["linearise"] == "given"
    with pytest.raises(hdr.HDRError, match="distinct exposures"):
        hdr.merge_bracket([scans[0], scans[0]])
    with pytest.raises(hdr.HDRError, match="already merged"):
        hdr.merge_bracket([a, scans[0]])


# -- float scans on disk -----------------------------------------------------------------------------------
def _merged_small():
    rad = np.random.default_rng(3).uniform(0.05, 3.0, (12, 16, 3))
    return hdr.merge_bracket(_bracket(rad, [1.0, 0.25]), noise=hdr.NoiseModel(0.003, 2e-5))


def test_float_scan_round_trip(tmp_path):
    merged = _merged_small()
    save_scan(merged, tmp_path / "m")
    doc = json.loads((tmp_path / "m" / "scan.json").read_text())
    assert doc["version"] == 2 and doc["image"]["file"] == "image.npy" and doc["image"]["dtype"] == "float32"
    assert doc["image"]["noise"]["file"] == "noise.npy" and not (tmp_path / "m" / "image.png").exists()
    back = load_scan(tmp_path / "m")
    assert back.is_float and np.array_equal(back.image, merged.image)
    assert np.array_equal(back.noise_sigma, merged.noise_sigma)
    assert back.meta.saturation_level == merged.meta.saturation_level
    assert back.meta.extra["hdr"]["exposures"] == [1.0, 0.25]


def test_a_session_keeps_a_float_scan(tmp_path):
    from reflectlab.core.model.session import Session

    merged = _merged_small()
    s = Session()
    name = s.add_scan(merged, "object", "obj")
    s.save(tmp_path / "sess", remember=False)
    back = Session.load(tmp_path / "sess").scans[name].scan
    assert back.is_float and np.array_equal(back.image, merged.image)
    assert np.array_equal(back.noise_sigma, merged.noise_sigma)


def test_code_scans_are_still_written_as_version_1(tmp_path):
    scan = _bracket(np.full((8, 8, 3), 0.5), [1.0])[0]
    save_scan(scan, tmp_path / "c")
    assert json.loads((tmp_path / "c" / "scan.json").read_text())["version"] == 1


def _tamper(folder: Path, name: str, array) -> None:
    np.save(folder / name, array, allow_pickle=False)


@pytest.mark.parametrize("attack, message", [
    (lambda d, m: _tamper(d, "image.npy", np.where(np.arange(3) == 1, np.nan, m.image).astype(np.float32)),
     "NaN or infinite"),
    (lambda d, m: _tamper(d, "image.npy", (m.image - 10).astype(np.float32)), "negative values"),
    (lambda d, m: _tamper(d, "noise.npy", np.full(m.image.shape, -1, np.float32)), "noise sigma holds"),
    (lambda d, m: _tamper(d, "image.npy", m.image.astype(np.float64)), "expected float32"),
    (lambda d, m: _tamper(d, "image.npy", np.zeros((13, 16, 3), np.float32)), "has shape"),
    (lambda d, m: (d / "scan.json").write_text((d / "scan.json").read_text().replace('"version": 2', '"version": 1')),
     "needs manifest version 2"),
    (lambda d, m: (d / "scan.json").write_text((d / "scan.json").read_text().replace('"encoding": "linear"',
                                                                                     '"encoding": "srgb"')),
     "encoding must be 'linear'"),
])
def test_hostile_float_scans_are_refused_with_a_clear_error(tmp_path, attack, message):
    merged = _merged_small()
    save_scan(merged, tmp_path / "m")
    attack(tmp_path / "m", merged)
    with pytest.raises(FormatError, match=message):
        load_scan(tmp_path / "m")


def test_an_oversize_float_image_is_refused_before_reading(tmp_path):
    merged = _merged_small()
    save_scan(merged, tmp_path / "m")
    # a header declaring a 64 Mpx x 3 plane over a few bytes of data
    from numpy.lib import format as npformat

    with open(tmp_path / "m" / "image.npy", "wb") as fh:
        npformat.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False, "shape": (80000, 80000, 3)})
        fh.write(b"\0" * 64)
    with pytest.raises((LimitError, FormatError), match="80000"):
        load_scan(tmp_path / "m")


def test_float_scans_are_refused_where_they_cannot_go():
    merged = _merged_small()
    from reflectlab.core.digitizer.payload import scan_to_payload

    with pytest.raises(FormatError, match="not sent over the digitizer link"):
        scan_to_payload(merged)
    with pytest.raises(FormatError, match="encoding must be 'linear'"):
        Scan(merged.points_mm, merged.image, merged.viewpoint_mm, ScanMeta(encoding="srgb"))
    with pytest.raises(FormatError, match="NaN or infinite"):
        Scan(merged.points_mm, np.full(merged.image.shape, np.inf, np.float32), merged.viewpoint_mm)


def test_display_of_a_float_scan_is_its_reference_exposure():
    from reflectlab.core.io.imageio import display_rgb8

    rad = np.random.default_rng(3).uniform(0.05, 3.0, (12, 16, 3))
    scans = _bracket(rad, [1.0, 0.25])
    merged = hdr.merge_bracket(scans, noise=hdr.NoiseModel(0.003, 2e-5))
    rgb = display_rgb8(merged.image)
    assert rgb.dtype == np.uint8 and rgb.shape == merged.image.shape
    # on screen as the first exposure looked (within its noise); clipped where it clipped
    assert np.abs(rgb.astype(int) - scans[0].image.astype(int)).max() <= 4


# -- reflectlab scan --bracket K through the virtual digitizer ---------------------------------------------
def test_scan_bracket_cli_against_the_virtual_digitizer(tmp_path, capsys):
    lab = VirtualLab(scan_source_for(64, 48, bounces=0, samples=1), scene=str(SHARP))
    with DigitizerSimulator(TcpTransport(), lab, baud=3_000_000, fine_scan_s=0.05) as sim:
        assert lab.job().join(60)
        out = tmp_path / "hdr"
        assert main(["scan", "--port", sim.address, "--bracket", "3", "-o", str(out)]) == 0
        text = capsys.readouterr().out
        assert main(["scan", "--port", sim.address, "--bracket", "12", "-o", str(tmp_path / "x")]) == 2
        assert "--bracket must be 2..8" in capsys.readouterr().err
    assert "bracket: 2 exposures 8, 2" in text and "merged: float32 linear" in text
    got = load_scan(out)
    assert got.is_float and got.noise_sigma is not None and got.meta.exposure == 8.0
    assert got.meta.extra["hdr"]["exposures"] == [8.0, 2.0]
    assert [c["exposure_setting"] for c in got.meta.extra["capture"]] == [1.0, 0.25]
    assert not got.saturated().any() and got.intensity().max() * 8.0 > 1.0   # beyond one exposure's clip


# -- acceptance: a sharp highlight (n = 400, Rs = 0.6) ---------------------------------------------------
@pytest.fixture(scope="module")
def sharp():
    from reflectlab.core.model.light_model import Light
    from reflectlab.core.lab.scene import load_scene
    from reflectlab.core.lab.synth import synthesize

    scene = load_scene(SHARP, overrides={"digitizer": {"width_px": 320, "height_px": 240},
                                         "render": {"bounces": 0, "samples": 1}})
    res = synthesize(scene)
    light = Light(scene.light.position_mm, None, scene.light.attenuation, {})
    return res, light


def test_sharp_highlight_hdr_recovers_n_where_a_single_exposure_clips(sharp):
    from reflectlab.core.method.reflectance import fit_reflectance
    from reflectlab.core.model.fit_result import FitSettings

    res, light = sharp
    region = res.labels == 1
    single = res.scan
    assert single.saturated()[region].sum() > 100            # the exposure for the diffuse part clips the lobe
    cap = res.capturer()
    scans, plan = hdr.acquire_bracket(lambda e: cap.capture(e), 4, 1.0)
    merged = hdr.merge_bracket(scans)
    assert not merged.saturated()[region].any()
    fits = {"drop": fit_reflectance(single, region, light, FitSettings(saturated="drop"), budget=False),
            "censored": fit_reflectance(single, region, light, FitSettings(), budget=False),
            "hdr": fit_reflectance(merged, region, light, FitSettings(), budget=False)}
    err = {k: abs(f.n / 400 - 1) for k, f in fits.items()}
    rs_err = {k: float(np.max(np.abs(f.Rs / 0.6 - 1))) for k, f in fits.items()}
    print({k: (round(f.n, 1), np.round(f.Rs, 3).tolist()) for k, f in fits.items()})
    assert err["hdr"] < 0.05 and rs_err["hdr"] < 0.05
    assert fits["censored"].residuals["censored_channels"] > 100
    # dropping the clipped pixels misses the goal; censoring recovers part of it; the bracket reaches it
    # (measured: n 368 / 379 / 395, Rs 0.50 / 0.53-0.55 / 0.60; docs/decisions.md)
    assert err["drop"] > 0.05 and rs_err["drop"] > 0.1
    assert err["hdr"] < err["censored"] < err["drop"] and rs_err["hdr"] < rs_err["censored"] < rs_err["drop"]


def test_censored_highlight_fit_recovers_a_clipped_lobe():
    """The Tobit fit on a lobe whose top third is clipped: unbiased where dropping the clipped pixels is not."""
    from reflectlab.core.method.reflectance import censored_highlight, joint_highlight

    rng = np.random.default_rng(7)
    m = 4000
    beta = np.radians(rng.uniform(0, 12, m))
    cb = np.cos(beta)
    L = np.full((m, 3), 0.3)
    rs, n, sigma = np.array([0.6, 0.5, 0.4]), 300.0, 0.002
    base = L * 0.2 * 0.8
    truth = base + L * rs * (cb ** n)[:, None]
    I = truth + sigma * rng.standard_normal(truth.shape)
    clip = 0.12
    clipped = I >= clip
    I = np.minimum(I, clip)
    assert clipped.any(axis=1).mean() > 0.05
    keep = ~clipped.any(axis=1)
    n0, rs0, *_ = joint_highlight((I[keep] - base[keep]) / L[keep], L[keep], cb[keep], noise_sigma=np.full(3, sigma))
    n1, rs1, n1_sig, rs1_sig, _ = censored_highlight(I, base, L, cb, clipped, np.full(3, sigma), n0, rs0)
    assert abs(n1 / n - 1) < 0.02 and np.all(np.abs(rs1 / rs - 1) < 0.02)
    assert abs(n1 - n) < 3 * n1_sig and np.all(np.abs(rs1 - rs) < 3 * rs1_sig)   # the sigma is honest
    assert abs(n0 / n - 1) > abs(n1 / n - 1) or np.max(np.abs(rs0 / rs - 1)) > np.max(np.abs(rs1 / rs - 1))
