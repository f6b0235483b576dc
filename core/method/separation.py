"""Per-pixel geometry of a region, component separation and interreflection
detection (METHOD §5.1).

:func:`prepare_region` does the costly, settings-independent part once (normals,
angles of eq. (1), L(r), the shadow test); a GUI keeps the returned
:class:`PreparedRegion` and refits with other thresholds in milliseconds.  What of that
depends on the scan alone (its mask, pitch, normals, the shadow test's mesh and one light's
shadow flags) is kept per scan by :class:`ScanGeometry` (:func:`scan_geometry`,
:func:`prepare_scan`), so another region of the same scan pays for its own pixels only.

Pixel classes (the class map, ``uint8``)
---------------------------------------
0 outside the region; 1 diffuse-only, used for Rd; 2 highlight (beta <= beta_t),
used for n and Rs; 3 diffuse-only flagged as interreflection; 4 saturated (any
channel at the saturation level; of either component); 5 unusable: no measured
point, no reliable normal (depth jump, hole, rim), grazing light
(cos alpha < ``min_cos_alpha``, which includes facing away), grazing view
(N . v < ``min_cos_view``), or in the shadow of the light (a segment from the
point to P hits the scan's own mesh).

Interreflection detection (the rule and its tolerance)
------------------------------------------------------
On the unsaturated diffuse-only pixels, I / L(r) = Rd cos(alpha) through the
origin.  Interreflection only *adds* light, so contamination is one-sided: a
pixel below the cosine curve is below it because of noise only.  With the
noise model "sensor noise constant in intensity" the residual of channel k is
``e = I - Rd L cos(alpha)``, standardised as ``z = e / sigma_k`` where
``sigma_k`` is the RMS of the *negative* residuals of the kept pixels (the side
that cannot be contaminated; for Gaussian noise it equals sigma).

A pixel is flagged when, in any channel (a coloured neighbour raises one
channel most, so channels are not averaged), either

* its own ``z > k`` (``k = tolerance_sigma``, default 3), or
* at a spatial scale s (``scales_px``, default one window of radius 8 px:
  17x17; smaller windows follow narrower contamination but also the normals'
  correlated noise, which lifted the false-flag rate on clean cylinders from
  0.3-0.6 % to 1.6-2 %), the mean
  relative excess ``e / (Rd L cos alpha)`` over the kept diffuse pixels of the
  window around it is above the clean level by more than
  ``max(k * sigma_s, min_relative_excess, tan(alpha) * normal_tolerance)``
  (a normal off by d_theta changes cos(alpha) by the fraction tan(alpha) d_theta,
  so the model is least certain towards grazing light; ``normal_tolerance`` is
  0.25 degrees).  The clean level and sigma_s of
  each scale come from the lowest quarter of the window means (contamination
  only raises windows, so the lowest quarter is clean; this holds even while
  Rd is still biased high by weak contamination, which would shift every
  residual).  ``min_relative_excess`` (0.5 %) is the tolerance of the model
  itself: residual systematic errors (normals on curved surfaces seen
  obliquely, the calibration of L) leave smooth residual patterns of a few
  tenths of a percent that a large window would otherwise flag; contamination
  below 0.5 % of the diffuse signal cannot bias Rd by more than 0.5 % even if
  it covered the whole region.

The second test catches the pixels whose extra light is too small to flag one by
one but that would still bias the mean: interreflection varies smoothly over a
surface, so averaging over a window lowers the detectable contamination by up to
the square root of the window's pixel count (about 17x at radius 8).  After each
pass Rd is refitted on the kept pixels and the residuals recomputed; flags only
accumulate (the first passes, with Rd still biased high, flag too little, never
too much), until no new pixel is flagged.  Without contamination, the expected
false-flag rate is a few tenths of a percent.  The sigmas are robust (1.4826 x
the median of the negative values), and a pixel far *below* the curve
(``z < -dark_sigma``, 6) is not contamination but light the model does not
know is missing (a shadow the single-view mesh cannot cast, e.g. from the
unseen back of a thin object): it is made unusable and counted as
``below_curve`` (part of ``unusable``).
"""
from __future__ import annotations

import functools
import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from ..errors import FitError
from ..surface.grid_mesh import angular_pitch, mesh_from_grid
from ..model.light_model import Attenuation
from ..surface.phong import shading_geometry
from ..progress import check, report
from ..model.fit_result import DIFFUSE, HIGHLIGHT, SATURATED, UNUSABLE
from ..model.scan import Scan



@dataclass
class PreparedRegion:
    """Settings-independent per-pixel data of a region (flat arrays over its pixels).

    Attributes
    ----------
    shape : (H, W) of the scan.
    v, u : (N,) int, pixel rows and columns of the region's pixels.
    measured : (N,) bool, the pixel has a 3D point.
    reliable : (N,) bool, the normal is reliable (see ``normals_from_grid``).
    normals : (N, 3), unit, facing the viewpoint (NaN where unknown).
    r_mm, cos_alpha, cos_beta, cos_view : (N,) geometry of eq. (1); cos_view = N . v.
    shadowed : (N,) bool, the segment to the light is blocked by the scan's mesh.
    intensity : (N, 3) linear intensity (scan.intensity()).
    saturated : (N,) bool, any channel at the saturation level.
    L : (N, 3) L(r) from the light's attenuation.
    noise_floor : float, quantisation sigma in intensity units.
    scan_id : str
    clipped : (N, 3) bool, optional: the channels at the saturation level (censored: the
        true intensity is at least ``clip_intensity``); ``None``: taken from ``saturated``.
    clip_intensity : float, the intensity of the saturation level (divided by the exposure).
    """

    shape: tuple
    v: np.ndarray
    u: np.ndarray
    measured: np.ndarray
    reliable: np.ndarray
    normals: np.ndarray
    r_mm: np.ndarray
    cos_alpha: np.ndarray
    cos_beta: np.ndarray
    cos_view: np.ndarray
    shadowed: np.ndarray
    intensity: np.ndarray
    saturated: np.ndarray
    L: np.ndarray
    noise_floor: float
    scan_id: str
    clipped: Optional[np.ndarray] = None
    clip_intensity: float = float("inf")

    @property
    def size(self) -> int:
        return int(self.v.size)

    @property
    def beta_deg(self) -> np.ndarray:
        return np.degrees(np.arccos(np.clip(self.cos_beta, -1.0, 1.0)))


# --------------------------------------------------------------------------- normals
def _sg_kernels(radius_px: int):
    """Savitzky-Golay (cubic) first-derivative kernels d/du, d/dv over a square window."""
    k = np.arange(-radius_px, radius_px + 1, dtype=np.float64)
    U, V = np.meshgrid(k, k)
    cols = [np.ones_like(U), U, V, U * U, U * V, V * V, U ** 3, U * U * V, U * V * V, V ** 3]
    pinv = np.linalg.pinv(np.stack([c.ravel() for c in cols], 1))
    return pinv[1].reshape(U.shape), pinv[2].reshape(U.shape)


@functools.lru_cache(maxsize=8)
def _sg_separable(radius_px: int):
    """The kernels of :func:`_sg_kernels` as sums of separable terms ((kernel along u, along v), ...).

    Each is of rank 2 (u (a + b u^2 + c v^2) and its transpose), so two passes of 1-D
    filters replace a (2r+1)^2 correlation.
    """
    out = []
    for k in _sg_kernels(int(radius_px)):
        left, sv, right = np.linalg.svd(k)
        out.append(tuple((np.ascontiguousarray(sv[i] * right[i]), np.ascontiguousarray(left[:, i]))
                         for i in range(sv.size) if sv[i] > 1e-12 * sv[0]))
    return tuple(out)


def sg_tangents(p: np.ndarray, radius_px: int):
    """Tangents d(point)/du, d(point)/dv of an (H, W, 3) grid by the cubic Savitzky-Golay filters.

    The same as ``cv2.filter2D`` with :func:`_sg_kernels` (correlation, zero outside the grid),
    computed as sums of separable filters.  Returns (tu, tv), each (H, W, 3) float64.
    """
    p = np.ascontiguousarray(p, dtype=np.float64)
    res = []
    for terms in _sg_separable(int(radius_px)):
        acc = None
        for kx, ky in terms:
            r = cv2.sepFilter2D(p, cv2.CV_64F, kx, ky, borderType=cv2.BORDER_CONSTANT)
            acc = r if acc is None else acc + r
        res.append(acc)
    return res[0], res[1]


def _norms(x: np.ndarray) -> np.ndarray:
    """|x| along the last axis, as sqrt(x . x) by einsum (a third of ``np.linalg.norm``'s time)."""
    return np.sqrt(np.einsum("...i,...i->...", x, x))


def region_normals(points_mm: np.ndarray, valid: np.ndarray, viewpoint_mm, v: np.ndarray, u: np.ndarray,
                   radius_px: int = 3, jump_ratio: float = 10.0, pitch: Optional[float] = None,
                   smooth_radius_px: int = 6, ref_mm=None):
    """Per-pixel normals at the pixels (v, u) only: curvature-unbiased where possible.

    Two estimators:

    * Where the (2s+1)^2 window (s = ``smooth_radius_px``, 13x13) is fully valid
      and jump-free, the normal is the cross product of the grid's tangents
      d(point)/du and d(point)/dv, estimated by cubic Savitzky-Golay filters.
      The plane fit of :func:`~reflectlab.core.surface.grid_mesh.normals_from_grid` is
      biased on curved surfaces seen obliquely (the window's samples crowd on
      one side of the centre under perspective): 0.15-0.6 degrees at view angles
      of 45-70 degrees on a 60 mm cylinder, which biases Rd by 0.5-3 % there;
      the cubic fit removes this to below 0.02 degrees, and over its 13x13
      window it has less noise than the 7x7 plane fit (0.19 against 0.25
      degrees median at 0.05 mm range noise and a 0.9 mm pitch).
      "Jump-free" means every neighbouring-pixel edge in the window is shorter
      than half the depth-jump limit of ``normals_from_grid``, so by the
      triangle inequality no neighbour could fail its jump test.
    * Elsewhere (near holes, rims, depth jumps) exactly the plane fit and the
      reliability rule of ``normals_from_grid`` (radius ``radius_px``), computed
      neighbour by neighbour for these pixels only.

    Whole-image ``normals_from_grid`` costs about a second at 640x480; this
    costs tens of milliseconds for 1e5 pixels.

    ``ref_mm``: the point the coordinates are taken relative to (float64 arithmetic on
    differences to it); by default the mean of the measured points around the pixels.  A
    normal's value depends on it only by rounding, but a caller that fills one scan's normals
    a few regions at a time (:class:`ScanGeometry`) passes the same point every time, so that
    each pixel's normal is the same whichever region asked for it first.

    Returns
    -------
    normals : (N, 3), unit, facing the viewpoint, NaN where undefined
    reliable : (N,) bool
    """
    eye = np.asarray(viewpoint_mm, dtype=np.float64)
    h, w = valid.shape
    r = int(radius_px)
    s = int(smooth_radius_px)
    if pitch is None:
        pitch = angular_pitch(points_mm, eye, valid)
    n_pix = v.size
    normals = np.full((n_pix, 3), np.nan)
    reliable = np.zeros(n_pix, dtype=bool)
    if n_pix == 0 or not np.isfinite(pitch):
        return normals, reliable
    mr = max(r, s) + 1
    v0, v1 = max(int(v.min()) - mr, 0), min(int(v.max()) + mr + 1, h)
    u0, u1 = max(int(u.min()) - mr, 0), min(int(u.max()) + mr + 1, w)
    ok = valid[v0:v1, u0:u1] & np.isfinite(points_mm[v0:v1, u0:u1]).all(axis=2)
    if ref_mm is not None:
        ref = np.asarray(ref_mm, dtype=np.float64).reshape(3)
    else:
        ref = np.nanmean(points_mm[v0:v1, u0:u1][ok], axis=0).astype(np.float64) if ok.any() else np.zeros(3)
    p = np.where(ok[..., None], points_mm[v0:v1, u0:u1].astype(np.float64) - ref, 0.0)
    ch, cw = ok.shape
    lv, lu = v - v0, u - u0
    pc = p[lv, lu]
    rng = _norms(pc + ref - eye)

    # -- smooth path: full, jump-free windows
    eh = np.where(ok[:, 1:] & ok[:, :-1], _norms(p[:, 1:] - p[:, :-1]), np.inf)
    ev = np.where(ok[1:, :] & ok[:-1, :], _norms(p[1:] - p[:-1]), np.inf)
    m = np.zeros((ch, cw))
    m[:, :-1] = np.maximum(m[:, :-1], eh)
    m[:, 1:] = np.maximum(m[:, 1:], eh)
    m[:-1, :] = np.maximum(m[:-1, :], ev)
    m[1:, :] = np.maximum(m[1:, :], ev)
    m[~ok] = np.inf
    k = 2 * s + 1
    # Outside the crop counts as a jump: windows reaching past it take the exact path.
    m_max = cv2.dilate(np.where(np.isfinite(m), m, 1e30).astype(np.float32), np.ones((k, k), np.uint8),
                       borderType=cv2.BORDER_CONSTANT, borderValue=1e30)
    fast = (m_max[lv, lu].astype(np.float64) * 1.0001 <= 0.5 * jump_ratio * pitch * rng) & ok[lv, lu]
    if fast.any():
        # correlation: the kernel's weight at offset (dv, du) multiplies p[v+dv, u+du].
        tu, tv = sg_tangents(p, s)
        tu, tv = tu[lv[fast], lu[fast]], tv[lv[fast], lu[fast]]
        nrm = np.cross(tu, tv)
        ln = np.linalg.norm(nrm, axis=1)
        good = ln > 1e-12
        nrm = nrm / np.where(good, ln, 1.0)[:, None]
        flip = np.einsum("ij,ij->i", nrm, (eye - ref) - pc[fast]) < 0
        nrm[flip] *= -1
        nrm[~good] = np.nan
        normals[fast] = nrm
        reliable[fast] = good
    slow = ~fast & ok[lv, lu]
    if slow.any():
        nrm, rel = _exact_normals(p, ok, lv[slow], lu[slow], rng[slow], pitch, r, jump_ratio, eye - ref)
        normals[slow] = nrm
        reliable[slow] = rel
    return normals, reliable


def _normals_from_cov(cov: np.ndarray, to_eye: np.ndarray):
    evals, evecs = np.linalg.eigh(cov)
    nrm = evecs[:, :, 0]
    flip = np.einsum("ij,ij->i", nrm, to_eye) < 0
    nrm[flip] *= -1
    return nrm, evals[:, 1] > 1e-12


#: Pixels of :func:`_exact_normals` handled together: its per-offset arrays stay in the cache.
EXACT_NORMALS_BLOCK = 8192
#: The distinct entries of a symmetric 3x3 matrix, in the order :func:`_exact_normals` sums them.
_SYM_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _exact_normals(p, ok, lv, lu, rng, pitch, r, jump_ratio, eye_local):
    """Neighbour-by-neighbour plane fit (the rule of ``normals_from_grid``).

    The sums over each pixel's (2r+1)^2 neighbours are accumulated one offset at a time over
    blocks of pixels, coordinate by coordinate (no (pixels, neighbours, 3) arrays and no batched
    3x3 products: a third of the time, the same normals).
    """
    ch, cw = ok.shape
    n_pix = lv.size
    normals = np.full((n_pix, 3), np.nan)
    reliable = np.zeros(n_pix, dtype=bool)
    if n_pix == 0:
        return normals, reliable
    pT = np.ascontiguousarray(p.reshape(-1, 3).T)          # (3, H W): one contiguous row per coordinate
    ok_flat = ok.reshape(-1)
    for i0 in range(0, n_pix, EXACT_NORMALS_BLOCK):
        sl = slice(i0, i0 + EXACT_NORMALS_BLOCK)
        normals[sl], reliable[sl] = _exact_normals_block(pT, ok_flat, ch, cw, lv[sl], lu[sl], rng[sl], pitch, r,
                                                         jump_ratio, eye_local)
    return normals, reliable


def _exact_normals_block(pT, ok_flat, ch, cw, lv, lu, rng, pitch, r, jump_ratio, eye_local):
    """:func:`_exact_normals` of one block of pixels; ``pT`` (3, H W) the crop's points."""
    n_pix = lv.size
    pc = pT[:, lv * cw + lu]
    cnt = np.zeros(n_pix)
    s1 = np.zeros((3, n_pix))
    s2 = np.zeros((len(_SYM_PAIRS), n_pix))
    side = np.zeros((4, n_pix))                 # neighbours used left, right, above, below
    for dv in range(-r, r + 1):
        qv = lv + dv
        in_v = (qv >= 0) & (qv < ch)
        rows = np.clip(qv, 0, ch - 1) * cw
        for du in range(-r, r + 1):
            qu = lu + du
            flat = rows + np.clip(qu, 0, cw - 1)
            d = np.take(pT, flat, axis=1)
            d -= pc
            dist = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            use = (in_v & (qu >= 0) & (qu < cw) & ok_flat[flat]
                   & (dist <= rng * (jump_ratio * pitch * max(abs(dv), abs(du), 1))))
            w = use.astype(np.float64)
            d *= w
            cnt += w
            s1 += d
            for k, (i, j) in enumerate(_SYM_PAIRS):
                s2[k] += d[i] * d[j]
            if du:
                side[0 if du < 0 else 1] += w
            if dv:
                side[2 if dv < 0 else 3] += w
    normals = np.full((n_pix, 3), np.nan)
    reliable = np.zeros(n_pix, dtype=bool)
    good = cnt >= 3
    if good.any():
        c = cnt[good]
        mean = s1[:, good] / c
        cov = np.empty((c.size, 3, 3))
        for k, (i, j) in enumerate(_SYM_PAIRS):
            cov[:, i, j] = s2[k, good] / c - mean[i] * mean[j]
            cov[:, j, i] = cov[:, i, j]
        nrm, nondeg = _normals_from_cov(cov, eye_local - pc[:, good].T)
        normals[good] = nrm
        full = (2 * r + 1) ** 2
        rel = (c >= 0.6 * full) & (side[:, good].min(axis=0) >= 0.6 * r * (2 * r + 1)) & nondeg
        reliable[good] = rel
    return normals, reliable


# --------------------------------------------------------------------------- shadows
#: The last few shadow-test scenes, keyed by the digest of everything their mesh is built from
#: (the grid's points and mask as cut and strided, the viewpoint): a refit of the same region, or
#: another region whose box cuts the same grid, skips the mesh and the Embree build -- about 0.15 s
#: of a 1e5-pixel region, most of it embreex copying the triangles one by one.  Content-keyed, so a
#: scan changed in place (or a new scan in the same memory) can never be served a stale scene.
#: These are :func:`shadowed_pixels`' box cuts (the compensation's shadow tests); a region's fit
#: (:func:`prepare_region`) casts against the whole scan's scene of its :class:`ScanGeometry`.
_SHADOW_SCENES: "OrderedDict[bytes, tuple]" = OrderedDict()
_SHADOW_SCENES_KEPT = 4
_SHADOW_LOCK = threading.Lock()


def _build_shadow_scene(grid_points: np.ndarray, grid_valid: np.ndarray, viewpoint_mm):
    """(Embree scene, origin) of the mesh of a grid, or None when it has no triangle (not cached)."""
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    eye = np.asarray(viewpoint_mm, dtype=np.float64).reshape(3)
    mesh = mesh_from_grid(np.ascontiguousarray(grid_points), np.ascontiguousarray(grid_valid, dtype=bool), eye)
    if mesh.faces.shape[0] == 0:
        return None
    origin = mesh.vertices_mm.min(axis=0)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=scene, vertices=(mesh.vertices_mm - origin).astype(np.float32),
                 indices=mesh.faces.astype(np.int32))
    # commit (build the BVH) here, before the scene is shared: a query is read-only after it
    scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32),
              dists=np.array([1e-3], np.float32), query="OCCLUDED")
    return scene, origin


def _shadow_scene(grid_points: np.ndarray, grid_valid: np.ndarray, viewpoint_mm):
    """(Embree scene, origin) of the mesh of a strided grid cut, or None when it has no triangle; cached."""
    pts = np.ascontiguousarray(grid_points)
    ok = np.ascontiguousarray(grid_valid, dtype=bool)
    eye = np.asarray(viewpoint_mm, dtype=np.float64).reshape(3)
    h = hashlib.blake2b(digest_size=20)
    for part in (np.array(pts.shape, np.int64), np.array([pts.dtype.num], np.int64), pts, ok, eye):
        h.update(memoryview(np.ascontiguousarray(part)).cast("B"))
    key = h.digest()
    with _SHADOW_LOCK:
        hit = _SHADOW_SCENES.get(key)
        if hit is not None:
            _SHADOW_SCENES.move_to_end(key)
            return hit
    entry = _build_shadow_scene(pts, ok, eye)
    with _SHADOW_LOCK:
        _SHADOW_SCENES[key] = entry
        _SHADOW_SCENES.move_to_end(key)
        while len(_SHADOW_SCENES) > _SHADOW_SCENES_KEPT:
            _SHADOW_SCENES.popitem(last=False)
    return entry


def forget_shadow_scenes() -> None:
    """Drop the kept shadow-test scenes (:func:`shadowed_pixels` builds the next ones again)."""
    with _SHADOW_LOCK:
        _SHADOW_SCENES.clear()


def shadowed_pixels(scan: Scan, points_mm: np.ndarray, normals: np.ndarray, light_mm, pitch: float,
                    stride_px: int = 2, cancel=None, valid: Optional[np.ndarray] = None) -> np.ndarray:
    """Whether the segment from each point to the light hits the scan's own mesh.

    The mesh is the scan's grid mesh, cut to the pixels whose points lie in the
    axis-aligned box spanned by the queried points and the light (nothing
    outside it can block a segment between them), and built on every
    ``stride_px``-th row and column: a shadow edge is then placed to within two
    pixels, while building the ray-tracing structure costs a quarter (the
    chord error of a 1 mm grid on a 50 mm radius is 0.003 mm, far below the
    ray offset).  Each ray starts 2 grid pitches at its range (at least
    0.05 mm) off the surface along the normal, so that the point's own
    triangles and range noise do not shadow it.  The built scene is kept for
    the next call that cuts the same grid (see ``_shadow_scene``).

    ``valid``: ``scan.valid()`` when the caller has it already (it is not recomputed).

    Returns
    -------
    (N,) bool
    """
    light = np.asarray(light_mm, dtype=np.float64)
    n_pts = points_mm.shape[0]
    out = np.zeros(n_pts, dtype=bool)
    if n_pts == 0:
        return out
    lo = np.minimum(points_mm.min(axis=0), light)
    hi = np.maximum(points_mm.max(axis=0), light)
    pad = 0.02 * float(np.max(hi - lo)) + 1.0
    pts = scan.points_mm
    valid = scan.valid() if valid is None else valid
    with np.errstate(invalid="ignore"):
        inbox = valid & np.all((pts >= lo - pad) & (pts <= hi + pad), axis=2)
    if inbox.sum() < 3:
        return out
    rows = np.nonzero(inbox.any(axis=1))[0]
    cols = np.nonzero(inbox.any(axis=0))[0]
    r0, r1 = max(rows[0] - 1, 0), min(rows[-1] + 2, inbox.shape[0])
    c0, c1 = max(cols[0] - 1, 0), min(cols[-1] + 2, inbox.shape[1])
    # dilate by one pixel so that triangles crossing the box boundary survive
    sub_valid = cv2.dilate(inbox[r0:r1, c0:c1].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    sub_valid &= valid[r0:r1, c0:c1]
    st = max(int(stride_px), 1)
    built = _shadow_scene(pts[r0:r1:st, c0:c1:st], sub_valid[::st, ::st], scan.viewpoint_mm)
    if built is None:
        return out
    scene, origin = built
    return _occluded(scene, origin, points_mm, normals, light, scan.viewpoint_mm, pitch, cancel)


def _occluded(scene, origin, points_mm, normals, light, viewpoint_mm, pitch, cancel=None) -> np.ndarray:
    """The shadow rays of :func:`shadowed_pixels` against a built scene: (N,) bool, blocked."""
    eye = np.asarray(viewpoint_mm, dtype=np.float64)
    n_pts = points_mm.shape[0]
    out = np.zeros(n_pts, dtype=bool)
    rng = _norms(points_mm - eye)
    eps = np.maximum(2.0 * pitch * rng, 0.05)
    start = points_mm + normals * eps[:, None]
    to_l = light - start
    dist = _norms(to_l)
    dirs = to_l / np.maximum(dist, 1e-12)[:, None]
    chunk = 200_000
    for i in range(0, n_pts, chunk):
        check(cancel)
        sl = slice(i, i + chunk)
        hit = scene.run((start[sl] - origin).astype(np.float32), dirs[sl].astype(np.float32),
                        dists=dist[sl].astype(np.float32), query="OCCLUDED")
        out[sl] = np.asarray(hit) >= 0
    return out


# --------------------------------------------------------------------------- preparation
@dataclass
class ScanNormals:
    """:func:`region_normals` of every measured pixel of a scan (:func:`scan_normals`).

    Attributes
    ----------
    normals : (H, W, 3), unit, facing the viewpoint; NaN where unmeasured or undefined.
    reliable : (H, W) bool
    pitch : float, the grid's angular pitch (:func:`~reflectlab.core.surface.grid_mesh.angular_pitch`).
    valid : (H, W) bool, ``scan.valid()``.
    """

    normals: np.ndarray
    reliable: np.ndarray
    pitch: float
    valid: np.ndarray


def scan_normals(scan: Scan, cancel=None) -> ScanNormals:
    """The normals of every measured pixel of ``scan``, by :func:`region_normals` (kept: :func:`scan_geometry`).

    The same values as :func:`region_normals` over all measured pixels at once; those a fit of a
    region of the scan computed already are not computed again, and the next fit reads these.
    """
    return scan_geometry(scan).all_normals(scan, cancel=cancel)


# --------------------------------------------------------------------------- the scan's own geometry
def scan_digest(scan: Scan) -> bytes:
    """A digest of everything a scan's geometry is computed from: its points, mask and viewpoint.

    SHA-1 for speed (1.7 ms for a 640x480 grid, blake2b 2.6 ms), not for security: the key of a
    cache within one process, where a collision would need someone to aim for it.
    """
    h = hashlib.sha1()
    pts = np.ascontiguousarray(scan.points_mm)
    h.update(np.array(pts.shape + (pts.dtype.num,), np.int64).tobytes())
    h.update(memoryview(pts).cast("B"))
    if scan.mask is not None:
        h.update(b"mask")
        h.update(np.ascontiguousarray(scan.mask, dtype=bool).view(np.uint8).tobytes())
    h.update(np.asarray(scan.viewpoint_mm, dtype=np.float64).tobytes())
    return h.digest()


#: The light positions whose per-pixel shadow flags a :class:`ScanGeometry` keeps (a session's light
#: rarely changes; two, so that a recalibrated light and the previous one do not evict each other).
SHADOW_MAPS_KEPT = 2


class ScanGeometry:
    """What the fit of any region of one scan needs from the scan alone, computed once and kept.

    The region's fit depends on the scan through its measured mask, its angular pitch, the
    normals (each pixel's from its own neighbourhood), the shadow test's mesh of the whole
    scan and, for one light position, each pixel's shadow flag.  None of these depends on the
    region, so the second and every later region of a scan, and every refit, read them
    instead of computing them again.  Normals and shadow flags are filled per pixel as regions
    ask for them (the first region pays for its own pixels only) or all at once by
    :meth:`prepare` (a workstation does it in a worker when the scan arrives).

    Get one with :func:`scan_geometry` (a bounded cache keyed by :func:`scan_digest`); the
    object never holds the scan itself, and every method that needs the points takes a scan
    whose digest is this one's.  Thread-safe: results are computed outside the lock and
    written under it (two threads computing the same pixel write the same value).

    Attributes
    ----------
    key : bytes, :func:`scan_digest` of the scan.
    shape : (H, W)
    valid : (H, W) bool, ``scan.valid()`` (read-only).
    pitch : float, :func:`~reflectlab.core.surface.grid_mesh.angular_pitch` of the grid.
    ref_mm : (3,) float64, the mean measured point: the fixed reference of the normals.
    """

    #: The shadow test's mesh is built on every ``SHADOW_STRIDE_PX``-th row and column from the
    #: grid's first (see :func:`shadowed_pixels` for why a stride of 2 costs no accuracy).
    SHADOW_STRIDE_PX = 2

    def __init__(self, scan: Scan, key: bytes):
        self.key = key
        self.shape = tuple(scan.shape)
        self.eye = np.asarray(scan.viewpoint_mm, dtype=np.float64).reshape(3).copy()
        self.valid = scan.valid()
        self.valid.setflags(write=False)
        self.pitch = float(angular_pitch(scan.points_mm, self.eye, self.valid))
        # the same reference as region_normals' default over the whole scan, so that the whole
        # scan's normals (scan_normals, the compensation's) are exactly those computed before
        self.ref_mm = (np.nanmean(scan.points_mm[self.valid], axis=0).astype(np.float64) if self.valid.any()
                       else np.zeros(3))
        h, w = self.shape
        self._normals = np.full((h, w, 3), np.nan)
        self._reliable = np.zeros((h, w), dtype=bool)
        self._has_normal = np.zeros((h, w), dtype=bool)
        self._scene = None
        self._scene_built = False
        self._shadow_maps: "OrderedDict[bytes, tuple]" = OrderedDict()
        self._lock = threading.Lock()
        self._scene_lock = threading.Lock()      # one build of the scene, the other threads wait for it

    def _check(self, scan: Scan) -> None:
        if tuple(scan.shape) != self.shape:
            raise ValueError(f"a {scan.shape} scan is not the {self.shape} scan of this geometry")

    # -- normals
    def normals_at(self, scan: Scan, v: np.ndarray, u: np.ndarray):
        """:func:`region_normals` at measured pixels (v, u), computed for those not asked before.

        Returns
        -------
        normals : (N, 3), reliable : (N,) bool
        """
        self._check(scan)
        v = np.asarray(v)
        u = np.asarray(u)
        with self._lock:
            miss = ~self._has_normal[v, u]
        if miss.any():
            vm, um = v[miss], u[miss]
            nm, rl = region_normals(scan.points_mm, self.valid, self.eye, vm, um, pitch=self.pitch,
                                    ref_mm=self.ref_mm)
            with self._lock:
                self._normals[vm, um] = nm
                self._reliable[vm, um] = rl
                self._has_normal[vm, um] = True
        with self._lock:
            return self._normals[v, u], self._reliable[v, u]

    def all_normals(self, scan: Scan, cancel=None, rows_per_pass: int = 96) -> ScanNormals:
        """The normals of every measured pixel (:func:`scan_normals`), computed in bands of rows.

        The bands let a worker be cancelled between them; each band's normals are the same as
        the whole scan's at once (fixed reference, full windows: see ``region_normals``).
        """
        self._fill_normals(scan, cancel, rows_per_pass)
        with self._lock:
            return ScanNormals(self._normals.copy(), self._reliable.copy(), self.pitch, np.array(self.valid))

    def _fill_normals(self, scan: Scan, cancel=None, rows_per_pass: int = 96) -> None:
        self._check(scan)
        h, w = self.shape
        step = max(int(rows_per_pass), 1)
        for r0 in range(0, h, step):
            check(cancel)
            with self._lock:
                todo = self.valid[r0:r0 + step] & ~self._has_normal[r0:r0 + step]
            vv, uu = np.nonzero(todo)
            if vv.size:
                self.normals_at(scan, vv + r0, uu)

    # -- the shadow test
    def shadow_scene(self, scan: Scan):
        """(Embree scene, origin) of the whole scan's strided grid mesh, or None without a triangle; built once."""
        self._check(scan)
        with self._scene_lock:
            if not self._scene_built:
                st = self.SHADOW_STRIDE_PX
                self._scene = _build_shadow_scene(scan.points_mm[::st, ::st], self.valid[::st, ::st], self.eye)
                self._scene_built = True
            return self._scene

    def shadowed_at(self, scan: Scan, v: np.ndarray, u: np.ndarray, points_mm: np.ndarray, normals: np.ndarray,
                    light_mm, cancel=None, keep_light: bool = True) -> np.ndarray:
        """Whether the segment from each point (pixel (v, u)) to the light hits the scan's mesh.

        The rays of :func:`shadowed_pixels` (start 2 pitches off the surface along the normal), cast
        against the whole scan's mesh.  With ``keep_light`` the flags are kept per pixel for this
        light position and served to the next region: ``normals`` must then be this geometry's
        (:meth:`normals_at`), on which the rays depend; other normals pass ``keep_light=False``.

        The mesh is the whole scan's on rows and columns 0, 2, 4, ... rather than the region's box
        cut from its own first row and column (:func:`shadowed_pixels`): a pixel's flag no longer
        depends on the region it was selected in, and one mesh serves every region.  A shadow
        edge may move by a pixel where the strided grid is offset by one against the old cut.
        """
        light = np.asarray(light_mm, dtype=np.float64).reshape(3)
        v = np.asarray(v)
        u = np.asarray(u)
        n = v.size
        if n == 0:
            return np.zeros(0, dtype=bool)
        lkey = light.tobytes()
        with self._lock:
            entry = self._shadow_maps.get(lkey) if keep_light else None
            if entry is not None:
                self._shadow_maps.move_to_end(lkey)
                miss = ~entry[1][v, u]
            else:
                miss = np.ones(n, dtype=bool)
        out = np.zeros(n, dtype=bool)
        if entry is not None and not miss.all():
            with self._lock:
                out[~miss] = entry[0][v[~miss], u[~miss]]
        if miss.any():
            out[miss] = self._cast(scan, points_mm[miss], normals[miss], light, cancel)
            if keep_light:
                with self._lock:
                    entry = self._shadow_maps.get(lkey)
                    if entry is None:
                        entry = (np.zeros(self.shape, bool), np.zeros(self.shape, bool))
                        self._shadow_maps[lkey] = entry
                        while len(self._shadow_maps) > SHADOW_MAPS_KEPT:
                            self._shadow_maps.popitem(last=False)
                    entry[0][v[miss], u[miss]] = out[miss]
                    entry[1][v[miss], u[miss]] = True
        return out

    def _cast(self, scan: Scan, points_mm: np.ndarray, normals: np.ndarray, light: np.ndarray, cancel) -> np.ndarray:
        out = np.zeros(points_mm.shape[0], dtype=bool)
        built = self.shadow_scene(scan)
        if built is None or out.size == 0:
            return out
        scene, origin = built
        return _occluded(scene, origin, points_mm, normals, light, self.eye, self.pitch, cancel)

    def prepare(self, scan: Scan, cancel=None) -> None:
        """Compute everything that depends on the scan alone: every measured pixel's normal and the shadow scene."""
        self._fill_normals(scan, cancel=cancel)
        check(cancel)
        self.shadow_scene(scan)


#: The last few scans' geometries, by :func:`scan_digest`: about 10 MB each at 640x480 (the normals
#: in float64, the masks, the shadow maps, Embree's scene of about 75k triangles).
_SCAN_GEOMETRIES: "OrderedDict[bytes, ScanGeometry]" = OrderedDict()
SCAN_GEOMETRIES_KEPT = 3
_GEOMETRY_LOCK = threading.Lock()


def scan_geometry(scan: Scan) -> ScanGeometry:
    """The kept :class:`ScanGeometry` of ``scan`` (by content), created on first use."""
    key = scan_digest(scan)
    with _GEOMETRY_LOCK:
        geo = _SCAN_GEOMETRIES.get(key)
        if geo is not None:
            _SCAN_GEOMETRIES.move_to_end(key)
            return geo
    geo = ScanGeometry(scan, key)
    with _GEOMETRY_LOCK:
        # another thread may have created it meanwhile: keep the first, so both share its work
        geo = _SCAN_GEOMETRIES.setdefault(key, geo)
        _SCAN_GEOMETRIES.move_to_end(key)
        while len(_SCAN_GEOMETRIES) > SCAN_GEOMETRIES_KEPT:
            _SCAN_GEOMETRIES.popitem(last=False)
    return geo


def prepare_scan(scan: Scan, cancel=None) -> ScanGeometry:
    """Compute and keep the scan-only part of every region's fit (:meth:`ScanGeometry.prepare`).

    For a workstation to call in a worker when a scan arrives or is opened: the fit of a region
    of it then pays for the region's own work only.  Raises ``Cancelled`` through ``cancel``.
    """
    geo = scan_geometry(scan)
    geo.prepare(scan, cancel=cancel)
    return geo


def forget_scan_geometries() -> None:
    """Drop the kept :class:`ScanGeometry` objects (the next fit of a region computes its scan's again)."""
    with _GEOMETRY_LOCK:
        _SCAN_GEOMETRIES.clear()


def prepare_region(scan: Scan, region: np.ndarray, light_position_mm, attenuation: Attenuation,
                   shadows: bool = True, progress=None, cancel=None,
                   scan_normals: Optional["ScanNormals"] = None) -> PreparedRegion:
    """Per-pixel geometry, intensities and L(r) of a region of a scan.

    Parameters
    ----------
    scan : Scan
    region : (H, W) bool, the user's region of uniform reflectance.
    light_position_mm : (3,)
    attenuation : Attenuation
    shadows : bool
        Run the shadow test against the scan's mesh (default True).
    scan_normals : ScanNormals, optional
        :func:`scan_normals` of this scan, when the caller needs the whole scan's normals
        anyway (the interreflection compensation): the region's are read from it instead of
        computed again (the same estimator, per pixel).

    The scan's own part (its mask, angular pitch, the normals, the shadow test's mesh of the whole
    scan and each pixel's shadow flag for this light) is kept by :func:`scan_geometry`, so another
    region of the same scan, or a refit, computes only what is new; :func:`prepare_scan` computes
    it ahead, when the scan arrives.

    Raises
    ------
    FitError
        Empty region, wrong size, or no measured point in it.
    """
    region = np.asarray(region)
    h, w = scan.shape
    if region.shape != (h, w):
        raise FitError(f"the region mask is {region.shape[1] if region.ndim > 1 else '?'}x{region.shape[0]} "
                       f"pixels but the scan is {w}x{h}: masks must match the scan pixel for pixel")
    region = region.astype(bool)
    v, u = np.nonzero(region)
    if v.size == 0:
        raise FitError("the region mask selects no pixel: select the region of uniform reflectance to measure")
    # the scan's own geometry (mask, pitch, normals, the shadow test's mesh, this light's shadow
    # flags): kept across regions and refits of this scan
    sgeo = scan_geometry(scan)
    valid = sgeo.valid
    measured = valid[v, u]
    if not measured.any():
        raise FitError(f"the region's {v.size} pixels hold no measured 3D point: select a part of the object "
                       "that the digitizer measured")
    check(cancel)
    report(progress, 0.05, "normals")
    eye = scan.viewpoint_mm
    normals = np.full((v.size, 3), np.nan)
    reliable = np.zeros(v.size, dtype=bool)
    if scan_normals is not None:
        pitch = scan_normals.pitch
        normals[measured] = scan_normals.normals[v[measured], u[measured]]
        reliable[measured] = scan_normals.reliable[v[measured], u[measured]]
    else:
        pitch = sgeo.pitch
        nm, rl = sgeo.normals_at(scan, v[measured], u[measured])
        normals[measured] = nm
        reliable[measured] = rl
    pts = np.where(measured[:, None], scan.points_mm[v, u].astype(np.float64), 0.0)
    light = np.asarray(light_position_mm, dtype=np.float64).reshape(3)
    nrm0 = np.where(np.isfinite(normals), normals, 0.0)
    geo = shading_geometry(pts, nrm0, light, eye)
    cos_view = np.einsum("ij,ij->i", nrm0, geo.v)
    check(cancel)
    report(progress, 0.4, "shadow test")
    shadowed = np.zeros(v.size, dtype=bool)
    if shadows:
        lit_side = measured & reliable & (geo.cos_alpha > 0)
        # a caller's own normals (scan_normals=) give other rays than the geometry's: not kept
        shadowed[lit_side] = sgeo.shadowed_at(scan, v[lit_side], u[lit_side], pts[lit_side], nrm0[lit_side], light,
                                             cancel=cancel, keep_light=scan_normals is None)
    report(progress, 0.9, "intensities")
    intensity = scan.intensity()[v, u] if v.size > 0.25 * h * w else _intensity_at(scan, v, u)
    # the region's pixels only (Scan.saturated() compares the whole image: 3 ms at 640x480)
    clipped = scan.image[v, u] >= scan.meta.saturation_level
    saturated = clipped.any(axis=1) if clipped.ndim == 2 else clipped
    L = attenuation.L(geo.r_mm)
    floor = 1.0 / (scan.codes_per_unit * float(scan.meta.exposure) * np.sqrt(12.0))
    report(progress, 1.0, "region prepared")
    return PreparedRegion((h, w), v, u, measured, reliable, normals, geo.r_mm, geo.cos_alpha, geo.cos_beta,
                          cos_view, shadowed, intensity, saturated, L, float(floor), scan.meta.scan_id,
                          clipped, float(scan.saturation_intensity()))


def _intensity_at(scan: Scan, v: np.ndarray, u: np.ndarray) -> np.ndarray:
    # Decode only the region's pixels (a full-image decode is wasted on a small region).
    return scan.linear(scan.image[v, u])


# --------------------------------------------------------------------------- classes
def base_classes(prep: PreparedRegion, beta_t_deg: float, min_cos_alpha: float = 0.15,
                 min_cos_view: float = 0.6) -> np.ndarray:
    """Class per region pixel before detection: DIFFUSE, HIGHLIGHT, SATURATED or UNUSABLE."""
    if not (0.0 < float(beta_t_deg) < 90.0) or not np.isfinite(beta_t_deg):
        raise FitError(f"the beta threshold must be between 0 and 90 degrees (exclusive), got {beta_t_deg}")
    usable = (prep.measured & prep.reliable & ~prep.shadowed & (prep.cos_alpha >= min_cos_alpha)
              & (prep.cos_view >= min_cos_view))
    cls = np.full(prep.size, UNUSABLE, dtype=np.uint8)
    high = prep.cos_beta >= np.cos(np.radians(beta_t_deg))
    cls[usable & high] = HIGHLIGHT
    cls[usable & ~high] = DIFFUSE
    cls[usable & prep.saturated] = SATURATED
    return cls


@dataclass
class Detection:
    """Outcome of :func:`detect_interreflection` on the diffuse candidates."""

    flagged: np.ndarray          # (M,) bool over the candidates
    dark: np.ndarray             # (M,) bool: far below the curve (z < -dark_sigma): unmodelled shadow
    sigma: np.ndarray            # (3,) noise sigma in intensity units
    iterations: int
    Rd: np.ndarray               # (3,) WLS Rd of the kept pixels at convergence


def wls_rd(intensity, L, cos_alpha):
    """Least-squares Rd through the origin of I = Rd L cos(alpha), constant noise in I."""
    a = L * cos_alpha[:, None]
    return (a * intensity).sum(axis=0) / np.maximum((a * a).sum(axis=0), 1e-300)


def _masked_rd_t(aI: np.ndarray, aa: np.ndarray, keep: Optional[np.ndarray]) -> np.ndarray:
    """:func:`wls_rd` of the ``keep`` pixels from the products a I and a a ((3, M), a = L cos alpha); all for None."""
    if keep is None:
        return aI.sum(axis=1) / np.maximum(aa.sum(axis=1), 1e-300)
    w = keep.astype(np.float64)
    # einsum, not a matrix product: OpenBLAS runs (3, M) x (M,) on all cores, and its spinning helper
    # thread then takes the core the compensation's other threads need
    return np.einsum("cm,m->c", aI, w) / np.maximum(np.einsum("cm,m->c", aa, w), 1e-300)


def _negative_rms(x: np.ndarray, keep: Optional[np.ndarray] = None) -> float:
    # Robust sigma of the negative half: median |x| of a half-normal is 0.6745 sigma.  The
    # median, not the RMS, so that a few deep negatives (an unmodelled shadow edge) do not inflate it.
    # ``keep``: only those of x (one gather instead of two).
    neg = x[x < 0] if keep is None else x[keep & (x < 0)]
    return float(1.4826 * _median(-neg)) if neg.size >= 5 else float("nan")


def _median(x: np.ndarray) -> float:
    """``np.median`` of a finite 1-D array (the same value: the middle one, or the mean of the two
    middle ones), from one partition and without its general-purpose overhead.

    The lower middle value of an even count is the largest below the upper one, read after a
    partition at the upper one: numpy's partition at two positions (as ``np.median`` does it) took
    8x as long at 25k values (0.22 against 0.027 ms).
    """
    n = x.size
    k = n // 2
    part = np.partition(x, k)
    if n % 2:
        return float(part[k])
    return float((part[:k].max() + part[k]) / 2.0)


def _clean_level(x: np.ndarray):
    """Centre and sigma of the clean part of window means, from their lower quartile.

    Contamination only raises windows, so the lowest quarter is clean (unless
    contamination covers over three quarters of the region).  For a normal
    distribution the 25th percentile is centre - 0.674 sigma and the values
    below it lie a median 0.476 sigma under it.
    """
    # np.percentile(x, 25) (linear interpolation) from one partition at lo, whose lower part holds
    # every value below it; the next order statistic is the smallest above lo (one partition at
    # a single position: 8x faster than numpy's at two)
    pos = 0.25 * (x.size - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, x.size - 1)
    part = np.partition(x, lo)
    if hi != lo:
        x_hi = part[hi:].min()
        q25 = float(part[lo] + (pos - lo) * (x_hi - part[lo]))
    else:
        q25 = float(part[lo])
    low = part[:hi]
    below = q25 - low[low < q25]
    sigma = _median(below) / 0.476 if below.size >= 5 else 0.0
    return q25 + 0.674 * sigma, sigma


def detect_interreflection(prep: PreparedRegion, candidates: np.ndarray, tolerance_sigma: float = 3.0,
                           scales_px=(8,), min_relative_excess: float = 0.005, dark_sigma: float = 6.0,
                           normal_tolerance_deg: float = 0.25, max_iterations: int = 30,
                           cancel=None) -> Detection:
    """Flag diffuse-only pixels that leave the cosine curve upwards (see module docstring).

    Parameters
    ----------
    prep : PreparedRegion
    candidates : (N,) bool over the region's pixels: the unsaturated diffuse-only ones.
    tolerance_sigma : float, k of the k-sigma rule.
    scales_px : window radii of the spatial test; empty for the pixel test only.
    min_relative_excess : the spatial test flags a window only if its mean excess
        over the cosine curve is also above this fraction of Rd L cos(alpha).
    normal_tolerance_deg : systematic uncertainty of the normals; a normal off by
        d_theta changes cos(alpha) by a fraction tan(alpha) d_theta, so the spatial
        test's tolerance at a pixel is at least ``tan(alpha) * d_theta`` (it grows
        towards grazing light, where the model itself is least certain).
    """
    idx = np.nonzero(candidates)[0]
    I, L, c = prep.intensity[idx], prep.L[idx], prep.cos_alpha[idx]
    v, u = prep.v[idx], prep.u[idx]
    m = idx.size
    flagged = np.zeros(m, dtype=bool)
    dark = np.zeros(m, dtype=bool)
    if m == 0:
        return Detection(flagged, flagged.copy(), np.full(3, np.nan), 0, np.full(3, np.nan))
    v0, u0 = int(v.min()), int(u.min())
    gh, gw = int(v.max()) - v0 + 1, int(u.max()) - u0 + 1
    lv, lu = v - v0, u - u0
    k = float(tolerance_sigma)
    tan_a = np.sqrt(np.maximum(1.0 - c * c, 0.0)) / np.maximum(c, 1e-6)
    model_tol = np.maximum(min_relative_excess, tan_a * np.radians(float(normal_tolerance_deg)))
    sigma = np.full(3, prep.noise_floor)
    # Channel-major arrays (3, M), and the products of the WLS sums formed once: each pass only
    # re-weights them by the kept mask.
    a = np.ascontiguousarray((L * c[:, None]).T)
    IT = np.ascontiguousarray(I.T)
    aI, aa = a * IT, a * a
    rd = _masked_rd_t(aI, aa, None)
    ds = float(dark_sigma)
    if scales_px:
        # the grids of the spatial test: every candidate's cell is rewritten each pass (0 when not kept)
        rk = np.zeros((3, gh * gw))
        cnt = np.zeros(gh * gw)
        flat = lv * gw + lu
    it = 0
    for it in range(1, max_iterations + 1):
        check(cancel)
        keep = ~flagged & ~dark
        if keep.sum() < 5:
            break
        rd = _masked_rd_t(aI, aa, keep)
        e = IT - rd[:, None] * a
        sigma = np.array([_negative_rms(e[ch], keep) for ch in range(3)])
        sigma = np.where(np.isfinite(sigma), np.maximum(sigma, prep.noise_floor), prep.noise_floor)
        z = e / sigma[:, None]
        new_dark = ((z[0] < -ds) | (z[1] < -ds) | (z[2] < -ds)) & ~dark
        dark |= new_dark
        keep = ~flagged & ~dark
        new = (z[0] > k) | (z[1] > k) | (z[2] > k)
        if scales_px:
            rel = e / np.maximum(rd[:, None] * a, 1e-300)
            rel[:, ~keep] = 0.0
            rk[:, flat] = rel
            cnt[flat] = keep
            for s in scales_px:
                size = (2 * int(s) + 1, 2 * int(s) + 1)
                sc = cv2.boxFilter(cnt.reshape(gh, gw), cv2.CV_64F, size, normalize=False,
                                   borderType=cv2.BORDER_CONSTANT)
                n_win = sc.reshape(-1)[flat]
                enough = n_win >= 4
                ref = keep & enough
                if ref.sum() < 20:
                    continue
                n_div = np.maximum(n_win, 1.0)
                for ch in range(3):
                    sr = cv2.boxFilter(rk[ch].reshape(gh, gw), cv2.CV_64F, size, normalize=False,
                                       borderType=cv2.BORDER_CONSTANT)
                    excess = sr.reshape(-1)[flat] / n_div
                    centre, spread = _clean_level(excess[ref])
                    new |= enough & (excess > centre + np.maximum(k * spread, model_tol))
        new &= ~dark
        grown = new & ~flagged
        flagged |= new
        if not grown.any() and not new_dark.any():
            break
    keep = ~flagged & ~dark
    if keep.sum() >= 1:
        rd = _masked_rd_t(aI, aa, keep)
    return Detection(flagged, dark, sigma, it, rd)
