"""Triangle mesh and robust normals from an organised range grid.

The digitizer's grid is organised: pixel ``(v, u)`` neighbours ``(v, u+1)`` and
``(v+1, u)``.  Triangles join neighbouring valid pixels, except across a depth
jump (an edge much longer than the grid's angular pitch allows at that range).
Normals come from a plane fitted to each pixel's neighbourhood, restricted to
neighbours on the same surface, which averages range noise out.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class GridMesh:
    """A triangle mesh built from a range grid.

    Attributes
    ----------
    vertices_mm : (N, 3) float64
    faces : (M, 3) int64, indices into ``vertices_mm``, counter-clockwise as
        seen from the viewpoint.
    pixel_of_vertex : (N, 2) int64, ``[v, u]`` of each vertex.
    vertex_of_pixel : (H, W) int64, vertex index or -1.
    """

    vertices_mm: np.ndarray
    faces: np.ndarray
    pixel_of_vertex: np.ndarray
    vertex_of_pixel: np.ndarray


def angular_pitch(points_mm: np.ndarray, viewpoint_mm: np.ndarray, valid: np.ndarray) -> float:
    """Median angle (radians) between horizontally neighbouring pixels, seen from E.

    The grid's angular resolution: neighbour spacing divided by range.
    """
    p = np.asarray(points_mm, dtype=np.float64)
    eye = np.asarray(viewpoint_mm, dtype=np.float64)

    def lengths(a, b, ok):
        # only the pairs used: the gathers are cheaper than norms over the whole grid
        x, y = a[ok], b[ok]
        d, r = x - y, y - eye
        return np.sqrt(np.einsum("ij,ij->i", d, d)), np.sqrt(np.einsum("ij,ij->i", r, r))

    ok = valid[:, 1:] & valid[:, :-1]
    d, rng = lengths(p[:, 1:], p[:, :-1], ok)
    if d.size == 0:
        ok = valid[1:, :] & valid[:-1, :]
        d, rng = lengths(p[1:], p[:-1], ok)
    if d.size == 0:
        return float("nan")
    return float(np.median(d / np.maximum(rng, 1e-9)))


def _edge_ok(pa, pb, va, vb, eye, pitch, jump_ratio):
    ok = va & vb
    with np.errstate(invalid="ignore"):
        # |x| as sqrt(x . x) by einsum: a third of np.linalg.norm's time over a whole grid
        d = pa - pb
        length = np.sqrt(np.einsum("...i,...i->...", d, d))
        m = 0.5 * (pa + pb) - eye
        rng = np.sqrt(np.einsum("...i,...i->...", m, m))
        ok &= length <= jump_ratio * pitch * rng
    return ok


def mesh_from_grid(points_mm: np.ndarray, valid: np.ndarray, viewpoint_mm, jump_ratio: float = 10.0) -> GridMesh:
    """Triangulate the valid pixels of a range grid.

    Parameters
    ----------
    points_mm : (H, W, 3) array
    valid : (H, W) bool
    viewpoint_mm : (3,) array
        The viewpoint E, used to scale the depth-jump test with range.
    jump_ratio : float
        An edge longer than ``jump_ratio`` grid pitches at its range is a
        depth jump and gets no triangle (10 keeps surfaces up to about 84
        degrees from facing the digitizer).

    Returns
    -------
    GridMesh
    """
    eye = np.asarray(viewpoint_mm, dtype=np.float64)
    p = points_mm.astype(np.float64)
    h, w = valid.shape
    pitch = angular_pitch(points_mm, eye, valid)
    vertex_of_pixel = np.full((h, w), -1, dtype=np.int64)
    vv, uu = np.nonzero(valid)
    vertex_of_pixel[vv, uu] = np.arange(vv.size)
    vertices = p[vv, uu]
    if not np.isfinite(pitch) or vv.size < 3:
        return GridMesh(vertices, np.zeros((0, 3), np.int64), np.stack([vv, uu], 1), vertex_of_pixel)

    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    va, vb, vc, vd = valid[:-1, :-1], valid[:-1, 1:], valid[1:, :-1], valid[1:, 1:]
    ab = _edge_ok(a, b, va, vb, eye, pitch, jump_ratio)
    ac = _edge_ok(a, c, va, vc, eye, pitch, jump_ratio)
    bd = _edge_ok(b, d, vb, vd, eye, pitch, jump_ratio)
    cd = _edge_ok(c, d, vc, vd, eye, pitch, jump_ratio)
    bc = _edge_ok(b, c, vb, vc, eye, pitch, jump_ratio)
    ad = _edge_ok(a, d, va, vd, eye, pitch, jump_ratio)
    ia, ib = vertex_of_pixel[:-1, :-1], vertex_of_pixel[:-1, 1:]
    ic, id_ = vertex_of_pixel[1:, :-1], vertex_of_pixel[1:, 1:]
    # Split each quad along b-c when both its triangles survive that way,
    # otherwise along a-d, so that a quad with one bad corner keeps a triangle.
    t1 = ab & ac & bc          # a, c, b
    t2 = bc & bd & cd          # b, c, d
    t3 = ab & bd & ad          # a, d, b
    t4 = ac & cd & ad          # a, c, d
    use_bc = t1 | t2
    use_ad = ~use_bc & (t3 | t4)
    # Image rows grow downwards, so (a, c, b) is counter-clockwise as seen
    # from a viewpoint in front of the grid.
    faces = [
        np.stack([ia[t1], ic[t1], ib[t1]], 1),
        np.stack([ib[t2], ic[t2], id_[t2]], 1),
        np.stack([ia[use_ad & t3], id_[use_ad & t3], ib[use_ad & t3]], 1),
        np.stack([ia[use_ad & t4], ic[use_ad & t4], id_[use_ad & t4]], 1),
    ]
    faces = np.concatenate(faces, 0).astype(np.int64)
    return GridMesh(vertices, faces, np.stack([vv, uu], 1).astype(np.int64), vertex_of_pixel)


@dataclass
class GridNormals:
    """Per-pixel normals of a range grid.

    Attributes
    ----------
    normals : (H, W, 3) float64, unit, facing the viewpoint; NaN where unknown.
    plane_rms_mm : (H, W) float64, RMS distance of the neighbourhood from its plane.
    neighbour_count : (H, W) int, neighbours used (including the pixel).
    reliable : (H, W) bool, enough same-surface neighbours on every side for an
        unbiased normal (away from depth jumps and holes).
    """

    normals: np.ndarray
    plane_rms_mm: np.ndarray
    neighbour_count: np.ndarray
    reliable: np.ndarray


def normals_from_grid(points_mm: np.ndarray, valid: np.ndarray, viewpoint_mm, radius_px: int = 3,
                      jump_ratio: float = 10.0) -> GridNormals:
    """Normals robust to range noise, by a plane fit over a (2r+1)^2 window.

    Only neighbours on the same surface count: a neighbour is used if it is
    valid and within ``jump_ratio`` grid pitches per pixel of offset from the
    centre (at the centre's range), so windows never straddle a depth jump.

    Parameters
    ----------
    points_mm : (H, W, 3)
    valid : (H, W) bool
    viewpoint_mm : (3,)
    radius_px : int
        Window half-size in pixels; 3 (7x7) suits range noise of a few
        hundredths of a millimetre at a 0.3-1 mm pitch.
    jump_ratio : float

    Returns
    -------
    GridNormals
    """
    eye = np.asarray(viewpoint_mm, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    pitch = angular_pitch(points_mm, eye, valid)
    H, W = valid.shape
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if rows.size == 0:
        return GridNormals(np.full((H, W, 3), np.nan), np.full((H, W), np.nan), np.zeros((H, W), dtype=np.int64),
                           np.zeros((H, W), dtype=bool))
    # Only the box of the measured pixels: outside it every window is empty (same figures, less work).
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    valid = valid[box]
    p = np.where(valid[..., None], np.asarray(points_mm)[box].astype(np.float64), 0.0)
    h, w = valid.shape
    rng = np.linalg.norm(p - eye, axis=2)
    # The sums are kept per component as contiguous (h, w) planes: the same additions in the same order
    # as on (h, w, 3) and (h, w, 3, 3) arrays, but each a contiguous pass (the strided updates of the
    # interleaved layout were most of a 640x480 scan's normals time).
    n = np.zeros((h, w))
    s1 = [np.zeros((h, w)) for _ in range(3)]
    s2 = {ab: np.zeros((h, w)) for ab in _UPPER}
    side = [np.zeros((h, w), dtype=np.int32) for _ in range(4)]  # neighbours left, right, up, down
    r = int(radius_px)
    pad = r
    pc = [np.ascontiguousarray(p[..., c]) for c in range(3)]
    ppc = [np.pad(c, ((pad, pad), (pad, pad))) for c in pc]
    vp = np.pad(valid, ((pad, pad), (pad, pad)))
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            qv = vp[pad + dv:pad + dv + h, pad + du:pad + du + w] & valid
            d = [ppc[c][pad + dv:pad + dv + h, pad + du:pad + du + w] - pc[c] for c in range(3)]
            limit = jump_ratio * pitch * rng * max(abs(dv), abs(du), 1)
            # |d| as np.linalg.norm computes it (the same rounding)
            use = qv & (np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) <= limit)
            du_ = [np.where(use, dc, 0.0) for dc in d]
            n += use
            for c in range(3):
                s1[c] += du_[c]
            # The upper triangle of the outer product (the matrix is symmetric).
            for a, b in _UPPER:
                s2[a, b] += du_[a] * du_[b]
            if du < 0:
                side[0] += use
            if du > 0:
                side[1] += use
            if dv < 0:
                side[2] += use
            if dv > 0:
                side[3] += use
    s1 = np.stack(s1, axis=-1)
    s2 = np.stack([np.stack([s2[min(a, b), max(a, b)] for b in range(3)], axis=-1) for a in range(3)], axis=-2)
    side = np.stack(side, axis=-1)
    normals = np.full((h, w, 3), np.nan)
    rms = np.full((h, w), np.nan)
    ok = valid & (n >= 3)
    cnt = n[ok][:, None, None]
    mean = s1[ok] / cnt[:, :, 0]
    cov = s2[ok] / cnt - mean[:, :, None] * mean[:, None, :]
    evals, evecs = np.linalg.eigh(cov)
    nrm = evecs[:, :, 0]
    to_eye = eye - p[ok]
    flip = np.einsum("ij,ij->i", nrm, to_eye) < 0
    nrm[flip] *= -1
    normals[ok] = nrm
    rms[ok] = np.sqrt(np.maximum(evals[:, 0], 0.0))
    full = (2 * r + 1) ** 2
    reliable = ok & (n >= 0.6 * full) & (side.min(axis=2) >= 0.6 * r * (2 * r + 1))
    # A pixel of a degenerate (collinear) neighbourhood has no defined plane.
    deg = np.zeros((h, w), dtype=bool)
    deg[ok] = evals[:, 1] <= 1e-12
    reliable &= ~deg

    def whole(a, fill):
        out = np.full((H, W) + a.shape[2:], fill, dtype=a.dtype)
        out[box] = a
        return out

    return GridNormals(whole(normals, np.nan), whole(rms, np.nan), whole(n.astype(np.int64), 0),
                       whole(reliable, False))


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def face_ring_normals(mesh: GridMesh, viewpoint_mm) -> np.ndarray:
    """(N, 3) area-weighted mean normal of each vertex's triangles, facing the viewpoint.

    Zero for a vertex without triangles.
    """
    eye = np.asarray(viewpoint_mm, dtype=np.float64)
    acc = np.zeros_like(mesh.vertices_mm, dtype=np.float64)
    if len(mesh.faces):
        tri = mesh.vertices_mm[mesh.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        for c in range(3):
            np.add.at(acc, mesh.faces[:, c], fn)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    ring = np.where(norm > 0, acc / np.where(norm > 0, norm, 1.0), 0.0)
    ring[np.einsum("ij,ij->i", ring, eye - mesh.vertices_mm) < 0] *= -1
    return ring


def vertex_normals(mesh: GridMesh, grid_normals: GridNormals, viewpoint_mm) -> np.ndarray:
    """(N, 3) unit normals of a grid mesh's vertices, facing the viewpoint.

    Each vertex takes its pixel's plane-fit normal; a pixel without one (too
    few same-surface neighbours) takes the area-weighted mean of its faces'
    normals (:func:`face_ring_normals`), so that every vertex of a rendered
    mesh has a normal.
    """
    pv = mesh.pixel_of_vertex
    vn = np.array(grid_normals.normals[pv[:, 0], pv[:, 1]], dtype=np.float64)
    missing = ~np.isfinite(vn).all(axis=1)
    if missing.any() and len(mesh.faces):
        vn[missing] = face_ring_normals(mesh, viewpoint_mm)[missing]
    return vn
