"""The uncertainty budget of a reflectance fit (Rd, Rs, n; detection-only path).

Each source is measured on the data, not assumed (``docs/uncertainty.md``):

``statistical`` (type A)
    The fit's own covariance (WLS for Rd, Gauss-Newton for Rs and n) with the
    residual variance never below the sensor noise the detection measured
    (i.e. scaled by max(1, reduced chi-square)); see
    :func:`~reflectlab.core.method.reflectance.fit_prepared`.
``normals`` (type A)
    beta and alpha come from normals estimated from the noisy points, so the
    fit's covariance, which treats them as exact, misses their error.  A
    parametric bootstrap: the region's points are re-noised along their rays at
    the scan's measured range noise (:func:`~reflectlab.core.method.cylinder_segmentation.range_noise_mm`),
    the normals recomputed (:func:`normal_replicates`) and the region refitted
    with the fit's classes (:func:`frozen_region`), ``B`` times; the term is the
    replicates' standard deviation.  (Adding noise of the same size to already
    noisy points leaves the estimator's sensitivity to it unchanged to first
    order, so the spread is the one of the original fit.)  The replicates'
    mean shift from the fit is the errors-in-variables bias (noise in beta widens
    the apparent lobe: n low); it is removed from the values
    (``budget.corrections``) and its own noise added to the term.
    The replicates' random draws are seeded from the region's data
    (:func:`data_seed`): with a constant seed every measurement of a similar
    region drew the same noise fields, so the term's sampling error (18 % at 16
    replicates) and the bias correction's were the same systematic error in all of
    them (on the virtual lab's white cylinder that draw stated Rs's term 12-16 %
    low on every scan).
``diffuse_baseline`` (type A)
    The lobe is fitted to ``s = I/L - Rd cos(alpha)`` with Rd taken as exact, so
    the Gauss-Newton covariance of (Rs, n) leaves out Rd's own statistical error,
    which shifts the lobe's baseline.  Propagated to first order through the joint
    highlight fit (:func:`baseline_coupling`).  Rd's other sources (normals, light)
    are already in the lobe: their refits re-estimate Rd and then the lobe.
``normals_smoothing`` (type B) and the smoothing correction
    The fit's normals are smoothed over 13x13 windows, which biases them on curved
    surfaces seen obliquely (deterministically: the bootstrap cannot see it), and Rd
    with them, and the lobe through its baseline.  The diffuse-only pixels' normals
    are re-estimated over a 9x9 window (:func:`diffuse_normals`; their Rd hardly
    feels the normals' noise) and the refit's change is removed from the values
    (added to ``normals_bias``); the change from 9x9 to 7x7 is the term.  The
    bootstrap, the light's and the attenuation's terms are measured on those
    corrected normals.
``normals_model`` (type B)
    The change when the diffuse-only pixels seen more obliquely than N.v = 0.8 are
    left out (on the corrected normals).
``light_position`` (type A, propagated)
    P moved by sqrt(lambda_i) along each principal axis of its covariance (and
    the attenuation with it by d(kq, kl, kc)/dP when ``light-color`` recorded
    it), the angles and L(r) recomputed with the same normals, the region
    refitted; the term is the root-sum-square of the changes (first order).
    The refits split the pixels by beta_t again (the highlight follows P) but keep
    the fit's interreflection flags (:func:`frozen_region`): under the same 120
    drawn calibrations of the virtual lab such refits spread n by 0.047 where
    real refits (everything redone) spread it by 0.045, paired difference 0.004
    (docs/uncertainty.md, "The light's term, measured again").
``attenuation`` (type A, propagated)
    The same with the attenuation coefficients moved along the principal axes
    of each channel's statistical (kq, kl, kc) covariance (all channels at once,
    each along its own axis i).
``detection`` (type B)
    The change of the result when the detection is made stricter (tolerance
    ``k - 0.5`` sigma and half the minimum relative excess), taken as the
    half-width of a rectangular distribution (divided by sqrt(3)).
``interreflection`` (type B; only where the detection flags more than
    ``EVIDENCE_FRACTION`` of the diffuse-only pixels)
    Rd: contamination below the detection's tolerance stays in the kept pixels
    (rectangular, min_relative_excess x Rd / sqrt(3)).  Rs, n: the neighbours'
    light falls on the highlight too; the change when the lobe is fitted with a
    background linear across the highlight (:func:`lobe_with_background`), as
    the half-width of a rectangular distribution.

The combined 1-sigma is the root-sum-square of the terms (the sources are
independent: sensor noise, range noise, the light calibration, the detection).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

import hashlib

import numpy as np

from .cylinder_segmentation import range_noise_mm
from ..errors import FitError
from ..surface.grid_mesh import angular_pitch
from ..model.light_model import Attenuation, Light
from ..surface.phong import shading_geometry
from scipy.optimize import minimize_scalar

from ..progress import check, report
import cv2

from .separation import PreparedRegion, _exact_normals, region_normals, sg_tangents
from ..model.fit_result import DIFFUSE, HIGHLIGHT, INTERREFLECTION, UNUSABLE
from ..model.uncertainty import UncertaintyBudget

#: Bootstrap replicates of the normals term (the relative error of a standard deviation from B
#: replicates is about 1/sqrt(2(B-1)): 18 % at 16).
NORMALS_REPLICATES = 16
#: The detection is taken as evidence of interreflection in the region when it flags more than
#: this fraction of the diffuse-only pixels (its false-flag rate on clean surfaces is a few tenths
#: of a percent, tests/test_reflectance.py).
EVIDENCE_FRACTION = 0.02
#: The diffuse-only pixels' normals are re-estimated over a (2r+1)^2 window of this radius (9x9; the
#: fit's are 13x13) for the normals' smoothing correction (:func:`reflectance_budget`).
DIFFUSE_NORMALS_RADIUS_PX = 4
#: The normals-model term compares the fit with one whose diffuse-only pixels face the digitizer
#: at least this much (N.v; the fit itself uses down to ``min_cos_view``, 0.6).
FRONTAL_COS_VIEW = 0.8


def _params(fit) -> np.ndarray:
    return np.concatenate([np.asarray(fit.Rd, float), np.asarray(fit.Rs, float), [float(fit.n)]])


def _refit(prep: PreparedRegion, settings, fit_fn) -> Optional[np.ndarray]:
    try:
        return _params(fit_fn(prep, settings))
    except FitError:
        return None


def _warm(fit_fn, fit):
    """``fit_fn`` starting its lobe-tail rounds from ``fit``'s lobe (when it takes ``lobe_start``)."""
    if not getattr(fit.settings, "highlight", True):
        return fit_fn
    start = (np.asarray(fit.Rs, float), float(fit.n))

    def refit(prep, settings):
        try:
            return fit_fn(prep, settings, lobe_start=start)
        except TypeError:
            return fit_fn(prep, settings)
    return refit


def region_range_noise_mm(scan, region: np.ndarray) -> float:
    """The range noise (1 sigma, mm) measured on the region's rows (second differences, MAD)."""
    valid = scan.valid()
    v, u = np.nonzero(region & valid)
    if v.size < 30:
        return range_noise_mm(scan.points_mm, valid, scan.viewpoint_mm)
    sl = (slice(int(v.min()), int(v.max()) + 1), slice(int(u.min()), int(u.max()) + 1))
    return range_noise_mm(scan.points_mm[sl], (valid & region)[sl], scan.viewpoint_mm)


def with_geometry(prep: PreparedRegion, points_mm: np.ndarray, normals: np.ndarray, light_mm,
                  attenuation: Attenuation, eye_mm) -> PreparedRegion:
    """``prep`` with the angles and L(r) recomputed for other normals, light position or attenuation."""
    nrm0 = np.where(np.isfinite(normals), normals, 0.0)
    geo = shading_geometry(points_mm, nrm0, np.asarray(light_mm, float), eye_mm)
    cos_view = np.einsum("ij,ij->i", nrm0, geo.v)
    return replace(prep, normals=normals, r_mm=geo.r_mm, cos_alpha=geo.cos_alpha, cos_beta=geo.cos_beta,
                   cos_view=cos_view, L=attenuation.L(geo.r_mm))


def with_normals(prep: PreparedRegion, normals: np.ndarray, geo, L: np.ndarray) -> PreparedRegion:
    """:func:`with_geometry` for other normals at the same points, light and attenuation.

    ``geo`` (:func:`~reflectlab.core.surface.phong.shading_geometry` of those points, light and
    eye) and ``L`` (L(r) there) do not depend on the normals: only the normals' dot products
    with l, h and v are new -- the same values as :func:`with_geometry`'s, without recomputing
    the directions and L(r) for every bootstrap replicate.
    """
    nrm0 = np.where(np.isfinite(normals), normals, 0.0)
    return replace(prep, normals=normals, r_mm=geo.r_mm, cos_alpha=np.einsum("ij,ij->i", nrm0, geo.l),
                   cos_beta=np.einsum("ij,ij->i", nrm0, geo.h), cos_view=np.einsum("ij,ij->i", nrm0, geo.v), L=L)


def _spread(base: np.ndarray, reps: list) -> np.ndarray:
    good = [r for r in reps if r is not None]
    if len(good) < max(3, len(reps) // 2):
        return np.full(base.shape, np.nan)
    return np.asarray(good).std(axis=0, ddof=1)


def _sigma_points(cov: np.ndarray):
    """(+-) displacements sqrt(lambda_i) e_i of a covariance matrix (positive eigenvalues only)."""
    w, e = np.linalg.eigh(np.asarray(cov, float))
    return [np.sqrt(wi) * e[:, i] for i, wi in enumerate(w) if wi > 0 and np.isfinite(wi)]


def _propagated(base, steps) -> np.ndarray:
    """Root-sum-square of the changes of the refits at the 1-sigma steps (first order)."""
    tot = np.zeros_like(base)
    for p in steps:
        if p is None:
            return np.full(base.shape, np.nan)
        tot += (p - base) ** 2
    return np.sqrt(tot)


def lobe_with_background(s: np.ndarray, L: np.ndarray, cos_beta: np.ndarray, u: np.ndarray, v: np.ndarray,
                         n0: float):
    """Rs and n of ``s = Rs cos^n beta + c0 + cu u + cv v`` (per channel; n shared), weights L^2.

    The lobe fitted together with an additive background linear over the highlight (``u``,
    ``v`` its pixel coordinates): light from neighbouring surfaces varies smoothly across the
    highlight, so the background takes it up instead of the lobe's width.  Given n the model is
    linear; log n is searched within a factor e^1.5 of ``n0``.  Returns (n, Rs (3,)).
    """
    cb = np.clip(cos_beta, 1e-12, 1.0)
    cl = np.log(cb)
    uu = (u - u.mean()) / max(float(np.ptp(u)), 1.0)
    vv = (v - v.mean()) / max(float(np.ptp(v)), 1.0)
    W = L * L

    def solve(logn):
        f = np.exp(np.exp(logn) * cl)
        X = np.stack([f, np.ones_like(f), uu, vv], 1)
        sse, rs = 0.0, np.zeros(3)
        for ch in range(3):
            Xw = X * W[:, ch:ch + 1]
            A = X.T @ Xw
            coef = np.linalg.lstsq(A, Xw.T @ s[:, ch], rcond=None)[0]
            e = s[:, ch] - X @ coef
            sse += float((W[:, ch] * e * e).sum())
            rs[ch] = coef[0]
        return sse, rs

    g0 = np.log(max(n0, 1.0))
    grid = np.linspace(g0 - 1.5, g0 + 1.5, 31)
    vals = [solve(g)[0] for g in grid]
    j = int(np.argmin(vals))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, grid.size - 1)]
    opt = minimize_scalar(lambda g: solve(g)[0], bounds=(lo, hi), method="bounded", options={"xatol": 1e-5})
    logn = float(opt.x) if opt.fun <= vals[j] else float(grid[j])
    return float(np.exp(logn)), solve(logn)[1]


def _background_lobe_change(prep: PreparedRegion, fit) -> Optional[np.ndarray]:
    """(Rd, Rs, n) change when the lobe is fitted with a linear background (:func:`lobe_with_background`)."""
    cls = np.asarray(fit.pixels.cls)
    hl = cls == HIGHLIGHT
    if hl.sum() < 20:
        return None
    L = prep.L[hl]
    s = (prep.intensity[hl] - L * np.asarray(fit.Rd, float) * prep.cos_alpha[hl][:, None]) / L
    n_bg, rs_bg = lobe_with_background(s, L, prep.cos_beta[hl], prep.u[hl].astype(float), prep.v[hl].astype(float),
                                       float(fit.n))
    return np.concatenate([np.zeros(3), rs_bg - np.asarray(fit.Rs, float), [n_bg - float(fit.n)]])


def data_seed(*arrays) -> int:
    """A 64-bit seed from the bytes of ``arrays`` (the same data give the same seed).

    The normals' bootstrap draws its noise fields from it, so that a result is
    reproducible and yet the draws of two measurements are independent: their
    16-replicate sampling errors then average out over measurements instead of
    being one error shared by all of them.
    """
    h = hashlib.blake2b(digest_size=8)
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return int.from_bytes(h.digest(), "little")


def baseline_coupling(prep: PreparedRegion, fit) -> Optional[np.ndarray]:
    """(7,) 1-sigma of (Rd, Rs, n) that Rd's statistical error causes through the lobe's baseline.

    The joint highlight fit (:func:`~reflectlab.core.method.reflectance.joint_highlight`) takes
    ``s = I/L - Rd cos(alpha)`` with Rd exact; an error dRd of channel c shifts that channel's
    residuals (intensity units) by ``-dRd cos(alpha) L``.  Linearised through the fit's normal
    equations (the same J^T J, weights L^2 in s), each channel's ``fit.Rd_sigma`` moves (Rs, n) by
    ``(J^T J)^-1 J^T dy_c``; the channels' Rd errors are independent, so the variances add.
    On the virtual lab's white cylinder (paper_pair_alone, 320x240) this is 0.21 / 0.05 / 0.14 %
    of Rs beside a statistical term of 0.35 / 0.17 / 0.25 %, and 0.13 in n beside 0.26; with
    it the two match the spread of 200 refits with the intensities drawn again.
    Rd's own entry is 0.  None when the region has fewer than 20 highlight pixels.
    """
    hl = np.asarray(fit.pixels.cls) == HIGHLIGHT
    if hl.sum() < 20:
        return None
    B = prep.L[hl] ** 2
    cb = np.clip(prep.cos_beta[hl], 1e-12, 1.0)
    cl, ca = np.log(cb), prep.cos_alpha[hl]
    rs, n = np.asarray(fit.Rs, float), float(fit.n)
    f = cb ** n
    g = f * cl
    JtJ = np.zeros((4, 4))
    for c in range(3):
        JtJ[c, c] = (B[:, c] * f * f).sum()
        JtJ[c, 3] = JtJ[3, c] = rs[c] * (B[:, c] * f * g).sum()
        JtJ[3, 3] += rs[c] ** 2 * (B[:, c] * g * g).sum()
    try:
        inv = np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        return None
    var = np.zeros(4)
    for c in range(3):
        v = np.zeros(4)
        v[c] = -(B[:, c] * f * ca).sum()
        v[3] = -rs[c] * (B[:, c] * g * ca).sum()
        var += (inv @ v * float(fit.Rd_sigma[c])) ** 2
    return np.concatenate([np.zeros(3), np.sqrt(var)])


def _attenuation(coef: np.ndarray) -> Attenuation:
    return Attenuation(coef[:, 0], coef[:, 1], coef[:, 2])


def frozen_region(prep: PreparedRegion, fit) -> PreparedRegion:
    """``prep`` with the fit's interreflection-flagged and below-curve pixels made unreliable.

    Refits of it with the detection off keep the fit's classes, so that a small
    perturbation of the geometry changes the result smoothly (no pixel flips class).
    """
    cls = np.asarray(fit.pixels.cls)
    drop = (cls == INTERREFLECTION) | ((cls == UNUSABLE) & prep.reliable & prep.measured)
    return replace(prep, reliable=prep.reliable & ~drop)


def complete_windows(scan, prep: PreparedRegion, radius_px: int = 6) -> np.ndarray:
    """(N,) bool: the pixel's (2r+1)^2 window is fully measured (the Savitzky-Golay path of the normals)."""
    ok = scan.valid() & np.isfinite(scan.points_mm).all(axis=2)
    k = 2 * int(radius_px) + 1
    cnt = cv2.boxFilter(ok.astype(np.float32), -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return cnt[prep.v, prep.u] >= k * k - 0.5


def normal_replicates(scan, prep: PreparedRegion, sigma_r: float, replicates: int, rng, normals=None,
                      small=None, small_radius_px: int = None):
    """Normals of the region recomputed from points re-noised along their rays (a generator).

    Where a pixel's Savitzky-Golay window is fully measured (the smooth path of
    :func:`~reflectlab.core.method.separation.region_normals`) the re-noised normal is the
    given normal turned by the change of the filtered tangents (two image filters
    per replicate and window size); elsewhere (rims, holes) the normal is recomputed exactly.

    ``normals`` (default ``prep.normals``) are the normals the estimate was made with;
    the pixels of ``small`` ((N,) bool) had theirs from the smaller window of radius
    ``small_radius_px`` (the diffuse-only pixels, :func:`diffuse_normals`), the others from
    the 13x13 window of the fit, and each is re-estimated with its own window.
    """
    s = 6
    eye = np.asarray(scan.viewpoint_mm, float)
    valid = scan.valid()
    pitch = angular_pitch(scan.points_mm, eye, valid)
    m = s + 2
    v0, v1 = max(int(prep.v.min()) - m, 0), min(int(prep.v.max()) + m + 1, scan.shape[0])
    u0, u1 = max(int(prep.u.min()) - m, 0), min(int(prep.u.max()) + m + 1, scan.shape[1])
    box = scan.points_mm[v0:v1, u0:u1].astype(np.float64)
    ok = valid[v0:v1, u0:u1] & np.isfinite(box).all(axis=2)
    ref = box[ok].mean(axis=0)
    p0 = np.where(ok[..., None], box - ref, 0.0)
    ray = np.where(ok[..., None], box - eye, 0.0)
    ray /= np.maximum(np.linalg.norm(ray, axis=2, keepdims=True), 1e-12)
    base_normals = prep.normals if normals is None else np.asarray(normals, float)
    # only the pixels a refit can use need new normals: an unreliable or shadowed pixel is unusable
    # whatever its normal (its reliability and shadow are the fit's, not recomputed)
    meas = prep.measured & np.isfinite(base_normals).all(axis=1) & prep.reliable & ~prep.shadowed
    lv, lu = prep.v - v0, prep.u - u0
    small = np.zeros(prep.v.size, bool) if small is None or small_radius_px is None else np.asarray(small, bool)
    groups = []                     # (radius, pixel indices, their tangents and filtered normal without new noise)
    other = np.zeros(prep.v.size, bool)
    for radius, members in ((s, ~small), (small_radius_px, small)):
        if radius is None or not (meas & members).any():
            continue
        full = complete_windows(scan, prep, radius)
        sg = meas & members & full
        other |= meas & members & ~full
        idx = np.nonzero(sg)[0]
        tu0, tv0 = sg_tangents(p0, radius)
        tu0, tv0 = tu0[lv[idx], lu[idx]], tv0[lv[idx], lu[idx]]
        c0 = np.cross(tu0, tv0)
        n0 = c0 / np.maximum(np.linalg.norm(c0, axis=1), 1e-300)[:, None]
        groups.append((radius, idx, tu0, tv0, n0))
    ov, ou = lv[other], lu[other]
    for _ in range(replicates):
        d = sigma_r * rng.standard_normal(ok.shape)[..., None] * ray
        nrm = base_normals.copy()
        for radius, idx, tu0, tv0, n0 in groups:
            dtu, dtv = sg_tangents(d, radius)
            c = np.cross(tu0 + dtu[lv[idx], lu[idx]], tv0 + dtv[lv[idx], lu[idx]])
            n_sg = c / np.maximum(np.linalg.norm(c, axis=1), 1e-300)[:, None]
            # the normal turned by the same rotation as the filtered one (first order: the difference)
            turned = nrm[idx] + (n_sg - n0)
            nrm[idx] = turned / np.linalg.norm(turned, axis=1, keepdims=True)
        if ov.size:
            # the exact path of region_normals (a window not fully measured never takes its smooth
            # path), on the box: its margin holds every pixel's plane-fit window
            pn = np.where(ok[..., None], p0 + d, 0.0)
            rng_o = np.linalg.norm(pn[ov, ou] + ref - eye, axis=1)
            nm, _ = _exact_normals(pn, ok, ov, ou, rng_o, pitch, 3, 10.0, eye - ref)
            nrm[other] = np.where(np.isfinite(nm), nm, nrm[other])
        yield nrm


def diffuse_normals(scan, prep: PreparedRegion, pixels: np.ndarray, radius_px: int) -> np.ndarray:
    """``prep.normals`` with those of ``pixels`` ((N,) bool) re-estimated over a (2r+1)^2 window.

    :func:`~reflectlab.core.method.separation.region_normals` with ``smooth_radius_px = radius_px``
    (its exact plane-fit path where that window is not whole); a normal it cannot make keeps the fit's.
    """
    nrm = prep.normals.copy()
    idx = np.nonzero(np.asarray(pixels, bool) & prep.measured)[0]
    if idx.size:
        nm, _ = region_normals(scan.points_mm, scan.valid(), scan.viewpoint_mm, prep.v[idx], prep.u[idx],
                               smooth_radius_px=int(radius_px))
        nrm[idx] = np.where(np.isfinite(nm), nm, nrm[idx])
    return nrm


def reflectance_budget(fit, scan, region: np.ndarray, prep: PreparedRegion, light: Light, settings,
                       fit_fn, replicates: int = NORMALS_REPLICATES, seed: int = 0, progress=None,
                       cancel=None) -> UncertaintyBudget:
    """Measure every source of the fit's uncertainty (module docstring) and return the budget.

    Parameters
    ----------
    fit : ReflectanceFit, the fit on ``prep`` with ``settings``.
    scan, region : the scan and region the fit was made on.
    prep : PreparedRegion of the fit.
    light : Light (position covariance and ``document["attenuation"]["covariance"]`` used when present).
    settings : FitSettings of the fit.
    fit_fn : callable(prep, settings) -> ReflectanceFit (``reflectance.fit_prepared``).
    replicates : bootstrap replicates of the normals term.
    """
    base = _params(fit)
    highlight = getattr(settings, "highlight", True)
    fit_fn = _warm(fit_fn, fit)
    b = UncertaintyBudget()
    stat = np.concatenate([fit.Rd_sigma, fit.Rs_sigma, [fit.n_sigma]])
    terms = {"statistical": (stat, "A", "fit covariance (WLS for Rd, Gauss-Newton for Rs, n), residual variance "
                                        "never below the measured sensor noise: max(1, reduced chi-square)")}
    if highlight and settings.estimator == "default":
        coupled = baseline_coupling(prep, fit)
        if coupled is not None:
            terms["diffuse_baseline"] = (coupled, "A",
                                         "Rd's statistical error propagated into the lobe through its baseline "
                                         "s = I/L - Rd cos(alpha), which the joint highlight fit takes as exact "
                                         "(first order, its normal equations)")
    eye = np.asarray(scan.viewpoint_mm, float)
    meas = prep.measured
    pts = np.where(meas[:, None], scan.points_mm[prep.v, prep.u].astype(np.float64), 0.0)
    att = light.require_attenuation()
    # the directions to the light and the eye and L(r), shared by every refit with other normals only
    geo0 = shading_geometry(pts, np.zeros_like(pts), np.asarray(light.position_mm, float), eye)
    L0 = att.L(geo0.r_mm)

    # -- normals: parametric bootstrap at the measured range noise
    report(progress, 0.0, "uncertainty: normals")
    sigma_r = region_range_noise_mm(scan, np.asarray(region, bool))
    frozen = frozen_region(prep, fit)
    fixed = replace(settings, interreflection_detection=False)
    base_frozen = _refit(frozen, fixed, fit_fn)
    if base_frozen is None:
        base_frozen = base
    # -- smoothing of the diffuse-only pixels' normals: the fit's normals are the cubic fit of a 13x13
    # window of the point grid; on a curved surface seen obliquely the window spans much of the
    # curvature and the normal is biased (deterministically, not by the noise: the bootstrap below
    # cannot see it).  Rd from those pixels is biased (0.05 % low on the virtual lab's cylinder at
    # 320x240, 0.006 % with the true normals' error on a 9x9 window) and the lobe with it: s = I/L -
    # Rd cos(alpha) is its baseline (n 0.8 low, Rs 0.25 % high there).  The diffuse-only pixels' Rd
    # hardly feels the normals' noise (a normal's error enters cos(alpha) to second order, averaged
    # over thousands of pixels), so their normals are re-estimated over the smaller window, where
    # that bias is a sixth; the refit's change is the bias removed (a correction), and the change
    # from the smaller window to one smaller still bounds what is left of it (type B).
    cls = np.asarray(fit.pixels.cls)
    dif = (cls == DIFFUSE) & frozen.reliable
    nrm_c = prep.normals
    base_c = base_frozen
    smoothing = np.zeros_like(base)
    if dif.sum() >= settings.min_diffuse:
        nrm4 = diffuse_normals(scan, prep, dif, DIFFUSE_NORMALS_RADIUS_PX)
        res = _refit(with_normals(frozen, nrm4, geo0, L0), fixed, fit_fn)
        if res is not None:
            nrm_c, base_c, smoothing = nrm4, res, res - base_frozen
            nrm3 = diffuse_normals(scan, prep, dif, DIFFUSE_NORMALS_RADIUS_PX - 1)
            res3 = _refit(with_normals(frozen, nrm3, geo0, L0), fixed, fit_fn)
            terms["normals_smoothing"] = (np.abs(res3 - base_c) if res3 is not None else np.abs(smoothing), "B",
                                          f"the diffuse-only pixels' normals taken from a "
                                          f"{2 * DIFFUSE_NORMALS_RADIUS_PX + 1}x{2 * DIFFUSE_NORMALS_RADIUS_PX + 1} "
                                          "window instead of the fit's 13x13 (the change is removed from the "
                                          "values as the normals' smoothing bias); the change with a window "
                                          "smaller still, taken as one standard uncertainty of what remains")
    corrected = with_normals(frozen, nrm_c, geo0, L0)
    # -- normals model: what the smaller window leaves of the obliquity's bias; the change when the
    # diffuse-only pixels are limited to those facing the digitizer (N.v >= FRONTAL_COS_VIEW)
    frontal = corrected.reliable & ((cls != DIFFUSE) | (corrected.cos_view >= FRONTAL_COS_VIEW))
    if (corrected.reliable & ~frontal).any() and (frontal & (cls == DIFFUSE)).sum() >= settings.min_diffuse:
        res = _refit(replace(corrected, reliable=frontal), fixed, fit_fn)
        if res is not None:
            terms["normals_model"] = (np.abs(res - base_c), "B",
                                      f"change when the {int((corrected.reliable & ~frontal & (cls == DIFFUSE)).sum())} "
                                      f"diffuse-only pixels seen more obliquely than N.v = {FRONTAL_COS_VIEW:g} (whose "
                                      "normals are least certain) are left out, taken as one standard uncertainty")
    correction = smoothing.copy()
    if sigma_r > 0 and replicates >= 3:
        # seeded from the data: reproducible, but independent between measurements (data_seed)
        rng = np.random.default_rng([seed, 0xB007, data_seed(pts[meas], prep.intensity[meas])])
        reps = []
        small = dif if nrm_c is not prep.normals else None
        for i, nrm in enumerate(normal_replicates(scan, prep, sigma_r, replicates, rng, normals=nrm_c, small=small,
                                                  small_radius_px=DIFFUSE_NORMALS_RADIUS_PX)):
            check(cancel)
            reps.append(_refit(with_normals(frozen, nrm, geo0, L0), fixed, fit_fn))
            report(progress, 0.6 * (i + 1) / replicates, "uncertainty: normals")
        spread = _spread(base_c, reps)
        good = [r for r in reps if r is not None]
        if np.all(np.isfinite(spread)):
            # Errors in the normals bias the fit (noise in beta widens the apparent lobe: n low);
            # the bias grows with the normals' noise variance, and the replicates carry twice it, so
            # their mean shift from the fit is the fit's own bias (bootstrap bias correction).
            correction = smoothing - (np.mean(good, axis=0) - base_c)
            spread = np.sqrt(spread ** 2 * (1.0 + 1.0 / len(good)))    # plus the correction's own noise
        terms["normals"] = (spread, "A",
                            f"bootstrap: points re-noised along their rays at the measured range noise "
                            f"{sigma_r:.3g} mm, normals recomputed (each with its own window), {len(good)} refits; "
                            "the replicates' mean shift is removed from the estimate (errors-in-variables bias)")

    # -- light position: sigma points of P's covariance
    att_doc = (light.document or {}).get("attenuation") or {}
    cov_p = light.position_covariance_mm2
    if cov_p is not None and np.all(np.isfinite(cov_p)):
        jac = att_doc.get("light_position_jacobian")
        jac = np.asarray(jac, float) if jac is not None else None
        if jac is not None and jac.shape != (3, 3, 3):
            jac = None
        coef = np.stack([att.kq, att.kl, att.kc], 1)
        steps = []
        for d in _sigma_points(cov_p):
            check(cancel)
            # L(r) moves with P when the calibration recorded how (the plates were measured from P)
            a2 = att if jac is None else _attenuation(coef + jac @ d)
            steps.append(_refit(with_geometry(frozen, pts, nrm_c, light.position_mm + d, a2, eye),
                                fixed, fit_fn))
        terms["light_position"] = (_propagated(base_c, steps), "A",
                                   "P moved by sqrt(lambda) along each principal axis of its covariance, angles "
                                   "and L(r) recomputed (the attenuation moved with P when the calibration recorded "
                                   "d(kq, kl, kc)/dP), region refitted with the fit's classes")
    report(progress, 0.75, "uncertainty: attenuation")

    # -- attenuation: sigma points of each channel's (kq, kl, kc) covariance
    # the statistical part only: P's part is propagated with P above (when it was recorded apart)
    att_cov = att_doc.get("covariance_statistical", att_doc.get("covariance"))
    if att_cov is not None:
        C = np.asarray(att_cov, float)
        if C.shape == (3, 3, 3) and np.all(np.isfinite(C)):
            per_ch = []
            for k in range(3):
                w, e = np.linalg.eigh(C[k])
                per_ch.append([np.sqrt(max(wi, 0.0)) * e[:, i] for i, wi in enumerate(w)])
            coef = np.stack([att.kq, att.kl, att.kc], 1)         # (3 channels, 3 coefficients)
            steps = []
            for i in range(3):
                check(cancel)
                c = coef + np.stack([per_ch[k][i] for k in range(3)])
                a2 = Attenuation(c[:, 0], c[:, 1], c[:, 2])
                steps.append(_refit(replace(corrected, L=a2.L(corrected.r_mm)), fixed, fit_fn))
            terms["attenuation"] = (_propagated(base_c, steps), "A",
                                    "(kq, kl, kc) moved by sqrt(lambda) along each principal axis of each channel's "
                                    "covariance, L(r) recomputed, region refitted with the fit's classes")
    report(progress, 0.85, "uncertainty: detection")

    # -- detection tolerance: type B from a stricter detection
    if settings.interreflection_detection:
        strict = replace(settings, tolerance_sigma=max(settings.tolerance_sigma - 0.5, 1.5),
                         min_relative_excess=0.5 * settings.min_relative_excess)
        res = _refit(prep, strict, fit_fn)
        terms["detection"] = ((np.abs(res - base) / np.sqrt(3.0)) if res is not None else np.full(base.shape, np.nan),
                              "B", "change under a stricter detection (k - 0.5 sigma, half the minimum relative "
                                   "excess) as the half-width of a rectangular distribution")
        # -- interreflection left in the fit: where the detection found some (more flags than its
        # false-flag rate on clean surfaces), contamination below its tolerance may remain in the
        # kept diffuse pixels (up to min_relative_excess of the signal) and the highlight holds the
        # neighbours' light too, which the lobe fit takes for a broader lobe.
        dif = fit.counts.get("diffuse_only", 0)
        if dif and fit.counts.get("interreflection", 0) > EVIDENCE_FRACTION * dif:
            change = _background_lobe_change(prep, fit)
            # the truth lies towards the background fit's value: a rectangular distribution of
            # half-width |change| about the estimate (the estimate is not moved: the background model
            # is a sensitivity test, it overshoots the interreflection by 1.5-2x on the virtual lab)
            sig = np.abs(change) / np.sqrt(3.0) if change is not None else np.full(base.shape, np.nan)
            if change is not None:
                # Rs: the neighbours' light reaches every channel; the per-channel change of one
                # background fit is a noisy measure of it (one channel can come out near zero), so
                # each channel takes the RMS relative change of the three -- of those whose Rs stands clear
                # of zero (over twice its statistical sigma): a channel with (nearly) no lobe has no
                # meaningful relative change (and dividing by it overflowed) and keeps its own change
                rs = np.abs(np.asarray(fit.Rs, float))
                clear = rs > 2.0 * np.abs(stat[3:6])
                if clear.any():
                    rel = np.sqrt(np.mean((change[3:6][clear] / rs[clear]) ** 2))
                    sig[3:6] = np.maximum(sig[3:6], rel * rs / np.sqrt(3.0))
            sig[:3] = settings.min_relative_excess * np.abs(np.asarray(fit.Rd, float)) / np.sqrt(3.0)
            terms["interreflection"] = (sig, "B",
                                        "residual interreflection: for Rd, contamination below the detection's "
                                        f"tolerance ({100 * settings.min_relative_excess:g} % of the signal, "
                                        "rectangular); for Rs and n, the change when the lobe is fitted with a "
                                        "background linear across the highlight (light from neighbours) as the "
                                        "half-width of a rectangular distribution; "
                                        "interreflection compensation (--compensate) removes it")
    # the paper's estimator stays the paper's formulas: its values are not corrected
    if np.any(correction != 0) and settings.estimator == "default":
        for name, sl in (("Rd", slice(0, 3)), ("Rs", slice(3, 6)), ("n", slice(6, 7))):
            if name != "Rd" and not highlight:
                continue
            amount = correction[sl] if name != "n" else float(correction[6])
            b.add_correction(name, "normals_bias", amount)
    for name, (sig, kind, method) in terms.items():
        b.add("Rd", name, sig[:3], kind, method)
        if highlight:
            b.add("Rs", name, sig[3:6], kind, method)
            b.add("n", name, sig[6], kind, method)
    report(progress, 1.0, "uncertainty budget")
    return b

