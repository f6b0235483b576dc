"""The scan's own geometry kept across regions and refits (separation.ScanGeometry, issue 15 item 5).

What a region's fit needs from the scan alone (mask, pitch, normals, the shadow test's mesh and
this light's shadow flags) is computed once per scan and kept; these tests check that what is
kept is exactly what would be computed afresh, whichever region asked first, and that a changed
scan is never served another scan's geometry.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from analytic_lab import Cyl, Lab, Plane, render

from reflectlab.core.errors import Cancelled
from reflectlab.core.method import separation as sep
from reflectlab.core.method.reflectance import fit_prepared, fit_reflectance
from reflectlab.core.method.separation import (forget_scan_geometries, prepare_region, prepare_scan,
                                               region_normals, scan_geometry, scan_normals, shadowed_pixels)
from reflectlab.core.model.fit_result import FitSettings
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.scan import Scan
from reflectlab.core.progress import CancelToken


@pytest.fixture(autouse=True)
def _fresh():
    forget_scan_geometries()
    yield
    forget_scan_geometries()


def shadow_scene():
    """A white board with a thin cylinder in front of it casting a shadow, and the cylinder itself."""
    lab = Lab(width=200, height=150, fov_y_deg=24.0, exposure=2.5, seed=5, range_noise_mm=0.02,
              objects=[Plane((0, 0, -650), (0, 0, 1), 150, Rd=(0.7, 0.7, 0.7), Rs=(0.1, 0.1, 0.1), n=50),
                       Cyl((-40, -150, -560), (0, 1, 0), 8, 300, Rd=(0.5, 0.5, 0.5), Rs=(0, 0, 0))])
    scan, labels, _, _ = render(lab)
    light = Light(np.array(lab.light), None, Attenuation(lab.kq, lab.kl, lab.kc))
    return scan, labels, light


def copy_of(scan: Scan) -> Scan:
    return dataclasses.replace(scan, points_mm=scan.points_mm.copy(), image=scan.image.copy(),
                               meta=dataclasses.replace(scan.meta))


def assert_same_prep(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f.name
        else:
            assert x == y, f.name


def test_normals_do_not_depend_on_which_region_asked_first():
    scan, labels, _ = shadow_scene()
    valid = scan.valid()
    geo = scan_geometry(scan)
    board = np.argwhere((labels == 1) & valid)
    left = board[board[:, 1] < 110]
    right = board[board[:, 1] >= 90]                    # overlaps the left part in columns 90-109
    nl, rl = geo.normals_at(scan, left[:, 0], left[:, 1])
    nr, rr = geo.normals_at(scan, right[:, 0], right[:, 1])
    # each part afresh, with the same reference point: the kept values are those
    for part, n_kept, r_kept in ((left, nl, rl), (right, nr, rr)):
        n, r = region_normals(scan.points_mm, valid, scan.viewpoint_mm, part[:, 0], part[:, 1],
                              pitch=geo.pitch, ref_mm=geo.ref_mm)
        assert np.array_equal(n, n_kept, equal_nan=True) and np.array_equal(r, r_kept)
    # and the whole scan's at once (the compensation's scan_normals before it was kept) agree bit for bit
    vv, uu = np.nonzero(valid)
    n_all, r_all = region_normals(scan.points_mm, valid, scan.viewpoint_mm, vv, uu)
    whole = scan_normals(scan)
    assert np.array_equal(whole.normals[vv, uu], n_all, equal_nan=True)
    assert np.array_equal(whole.reliable[vv, uu], r_all)
    assert np.array_equal(whole.normals[left[:, 0], left[:, 1]], nl, equal_nan=True)
    assert whole.pitch == geo.pitch and np.array_equal(whole.valid, valid)


def test_a_region_prepared_after_others_or_after_prepare_scan_is_prepared_as_afresh():
    scan, labels, light = shadow_scene()
    board, cyl = labels == 1, labels == 2
    args = (light.position_mm, light.attenuation)
    fresh = prepare_region(scan, board, *args)
    assert fresh.shadowed.sum() > 100                   # the cylinder's shadow on the board
    forget_scan_geometries()
    prepare_region(scan, cyl, *args)                    # another region first: its pixels kept
    half = board.copy()
    half[:, 100:] = False
    prepare_region(scan, half, *args)                   # part of the board: its normals and shadow flags kept
    assert_same_prep(prepare_region(scan, board, *args), fresh)
    forget_scan_geometries()
    geo = prepare_scan(scan)
    assert geo._has_normal[geo.valid].all() and geo._scene_built
    assert_same_prep(prepare_region(scan, board, *args), fresh)
    # a copy of the scan (same content, other arrays) shares the geometry
    assert scan_geometry(copy_of(scan)) is geo
    assert_same_prep(prepare_region(copy_of(scan), board, *args), fresh)


def test_the_whole_scans_shadow_mesh_finds_the_shadows_of_the_regions_box_cut():
    scan, labels, light = shadow_scene()
    prep = prepare_region(scan, labels == 1, light.position_mm, light.attenuation)
    lit = prep.measured & prep.reliable & (prep.cos_alpha > 0)
    pts = scan.points_mm[prep.v[lit], prep.u[lit]].astype(np.float64)
    old = shadowed_pixels(scan, pts, prep.normals[lit], light.position_mm, scan_geometry(scan).pitch)
    assert old.sum() > 100
    # the box cut's mesh and the whole scan's (strided from row and column 0) agree on this scene
    assert np.array_equal(prep.shadowed[lit], old)
    assert not prep.shadowed[~lit].any()


def test_a_changed_scan_gets_its_own_geometry_and_another_light_its_own_shadows():
    scan, labels, light = shadow_scene()
    board = labels == 1
    args = (light.position_mm, light.attenuation)
    first = prepare_region(scan, board, *args)
    changed = copy_of(scan)
    cyl = labels == 2
    changed.points_mm[cyl] = np.nan                     # the blocker no longer measured: no shadow
    assert scan_geometry(changed) is not scan_geometry(scan)
    moved = prepare_region(changed, board, *args)
    assert first.shadowed.sum() > 100 and not moved.shadowed.any()
    # in place too: the digest is of the content, not of the object
    scan.points_mm[cyl] = np.nan
    assert not prepare_region(scan, board, *args).shadowed.any()
    # a light elsewhere: its own flags, not the kept ones of the first light
    scan2, labels2, light2 = shadow_scene()
    geo = scan_geometry(scan2)
    a = prepare_region(scan2, labels2 == 1, light2.position_mm, light2.attenuation)
    other = np.asarray(light2.position_mm, float) + np.array([150.0, 0.0, 0.0])
    b = prepare_region(scan2, labels2 == 1, other, light2.attenuation)
    assert len(geo._shadow_maps) == 2
    forget_scan_geometries()
    b_fresh = prepare_region(scan2, labels2 == 1, other, light2.attenuation)
    assert np.array_equal(b.shadowed, b_fresh.shadowed) and not np.array_equal(a.shadowed, b.shadowed)


def test_the_cache_is_bounded_and_prepare_scan_can_be_cancelled():
    scan, _, _ = shadow_scene()
    scans = [copy_of(scan) for _ in range(sep.SCAN_GEOMETRIES_KEPT + 1)]
    for i, s in enumerate(scans):
        s.points_mm[0, 0, 0] = np.float32(i)            # distinct contents
        scan_geometry(s)
    assert len(sep._SCAN_GEOMETRIES) == sep.SCAN_GEOMETRIES_KEPT
    assert sep.scan_digest(scans[0]) not in sep._SCAN_GEOMETRIES
    token = CancelToken()
    token.cancel()
    forget_scan_geometries()
    with pytest.raises(Cancelled):
        prepare_scan(scan, cancel=token)
    # nothing half-done is served wrongly: the next fit completes what is missing
    assert sep.scan_digest(scan) in sep._SCAN_GEOMETRIES


def test_fits_agree_cold_and_kept():
    scan, labels, light = shadow_scene()
    st = FitSettings()
    cold = fit_reflectance(scan, labels == 1, light, st, budget=False)
    kept = fit_reflectance(scan, labels == 1, light, st, budget=False)
    assert np.array_equal(cold.Rd, kept.Rd) and np.array_equal(cold.class_map, kept.class_map)
    forget_scan_geometries()
    prepare_scan(scan)
    again = fit_prepared(prepare_region(scan, labels == 1, light.position_mm, light.attenuation), st)
    assert np.array_equal(cold.Rd, again.Rd) and np.array_equal(cold.Rs, again.Rs) and cold.n == again.n


def test_the_detections_one_partition_statistics_equal_numpys():
    # _median and _clean_level's quartile read two neighbouring order statistics from a partition at
    # one position (numpy's at two positions took 8x as long); the values must be numpy's exactly
    rng = np.random.default_rng(7)
    for n in list(range(1, 40)) + [1000, 1001, 24_601, 49_216]:
        for x in (rng.normal(size=n), np.round(rng.normal(size=n), 1)):      # with ties too
            assert sep._median(x) == np.median(x)
            centre, spread = sep._clean_level(x)
            q25 = np.percentile(x, 25)
            low = np.sort(x)[:min(int(np.floor(0.25 * (n - 1))) + 1, n - 1)]
            below = q25 - low[low < q25]
            s_ref = np.median(below) / 0.476 if below.size >= 5 else 0.0
            assert spread == pytest.approx(s_ref, rel=1e-12, abs=1e-15)
            assert centre == pytest.approx(q25 + 0.674 * s_ref, rel=1e-12, abs=1e-15)
