"""Mesh and normals from the range grid."""
from __future__ import annotations

import numpy as np

from reflectlab.core.surface.grid_mesh import mesh_from_grid, normals_from_grid

EYE = np.array([0.0, 0.0, 20.0])


def _cylinder_grid(noise_mm=0.0, seed=0):
    h, w, radius = 90, 120, 30.0
    x = np.linspace(-40, 40, w)
    y = np.linspace(30, -30, h)
    xx, yy = np.meshgrid(x, y)
    valid = np.abs(xx) < radius * 0.97
    z = -600 + np.sqrt(np.maximum(radius ** 2 - xx ** 2, 0))
    pts = np.stack([xx, yy, z], -1)
    true_n = np.stack([xx / radius, 0 * xx, (z + 600) / radius], -1)
    pts = pts + np.random.default_rng(seed).normal(0, noise_mm, pts.shape)
    pts[~valid] = np.nan
    return pts.astype(np.float32), valid, true_n


def test_triangles_join_neighbours_and_face_the_viewpoint():
    pts, valid, _ = _cylinder_grid()
    mesh = mesh_from_grid(pts, valid, EYE)
    v, f = mesh.vertices_mm, mesh.faces
    assert len(v) == valid.sum()
    # every quad of valid pixels gives two triangles
    quads = (valid[:-1, :-1] & valid[1:, :-1] & valid[:-1, 1:] & valid[1:, 1:]).sum()
    assert len(f) == 2 * quads
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, EYE - v[f[:, 0]]) > 0)
    assert np.all(mesh.vertex_of_pixel[mesh.pixel_of_vertex[:, 0], mesh.pixel_of_vertex[:, 1]] == np.arange(len(v)))


def test_no_triangles_across_a_depth_jump():
    pts, valid, _ = _cylinder_grid()
    pts[:, 60:] += np.array([0, 0, -100], np.float32)  # right half 100 mm further away
    mesh = mesh_from_grid(pts, valid, EYE)
    cols = mesh.pixel_of_vertex[mesh.faces][:, :, 1]
    straddle = (cols.min(axis=1) < 60) & (cols.max(axis=1) >= 60)
    assert not straddle.any()
    assert len(mesh.faces) > 0


def test_normals_are_robust_to_range_noise():
    pts, valid, true_n = _cylinder_grid(noise_mm=0.05)
    g = normals_from_grid(pts, valid, EYE)
    err = np.degrees(np.arccos(np.clip(np.einsum("...i,...i", g.normals, true_n), -1, 1)))
    assert g.reliable.sum() > 0.8 * valid.sum()
    assert np.median(err[g.reliable]) < 1.0
    assert np.percentile(err[g.reliable], 99) < 3.0
    # facing the viewpoint
    assert np.all(np.einsum("...i,...i", g.normals[g.reliable], EYE - pts[g.reliable]) > 0)


def test_normals_near_a_depth_jump_are_unreliable_not_wrong():
    pts, valid, true_n = _cylinder_grid()
    pts[:, 60:] += np.array([0, 0, -100], np.float32)
    g = normals_from_grid(pts, valid, EYE)
    assert not g.reliable[:, 58:62].any()
    err = np.degrees(np.arccos(np.clip(np.einsum("...i,...i", g.normals, true_n), -1, 1)))
    # even the unreliable ones next to the jump use only their own surface
    assert np.nanmax(err[valid & (np.abs(np.arange(120) - 60) < 3)[None, :]]) < 5.0


def test_vertex_normals_fill_pixels_without_a_plane_fit():
    from reflectlab.core.surface.grid_mesh import vertex_normals

    pts, valid, true_n = _cylinder_grid()
    mesh = mesh_from_grid(pts, valid, EYE)
    g = normals_from_grid(pts, valid, EYE)
    g.normals[10:12, :] = np.nan  # two rows without a fit
    vn = vertex_normals(mesh, g, EYE)
    assert np.isfinite(vn).all()
    pv = mesh.pixel_of_vertex
    err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", vn, true_n[pv[:, 0], pv[:, 1]]), -1, 1)))
    filled = (pv[:, 0] >= 10) & (pv[:, 0] < 12)
    assert np.median(err[filled]) < 1.0 and np.percentile(err[filled], 90) < 3.0
    assert np.all(np.einsum("ij,ij->i", vn, EYE - mesh.vertices_mm) > 0)


def test_a_non_finite_point_inside_valid_counts_as_invalid():
    """The plane fit never lets a NaN point into its sums, as centre or as neighbour (given the pitch)."""
    from reflectlab.core.surface.grid_mesh import angular_pitch

    pts, valid, _ = _cylinder_grid(noise_mm=0.02)
    eye = EYE
    pitch = angular_pitch(pts, eye, valid)
    bad = np.zeros_like(valid)
    bad[20:23, 30] = True
    nan_pts = pts.astype(np.float64).copy()
    nan_pts[bad] = np.nan
    a = normals_from_grid(nan_pts, valid, eye, pitch=pitch)
    b = normals_from_grid(nan_pts, valid & ~bad, eye, pitch=pitch)
    for f in ("normals", "plane_rms_mm", "neighbour_count", "reliable"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert np.isfinite(a.normals[valid & ~bad]).all() and np.isnan(a.normals[bad]).all()
