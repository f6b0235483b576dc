"""Detection of a cylinder's highlight streak (METHOD §3, step 1, automated).

On a glossy cylinder lit by a point light the highlight is a long thin streak
running along the axis.  This module finds it in the scan's linear intensity
inside the cylinder's mask, also when it saturates the sensor, and measures its
centre line precisely enough for the light position (an error of 0.001 rad in
the streak's angle around the axis moves the light by about 1 mm at 500 mm).

Steps, all in cylinder coordinates (s along the axis, theta around it) of the
fitted cylinder (:mod:`.cylinder_fit`).  Each pixel's (s, theta) comes from
intersecting its viewing ray (E through the measured point) with the fitted
surface, so range noise along the ray does not blur the coordinates.

1. Bin the pixels along the axis (bins two grid pitches long).
2. Per bin, a rough streak angle: the centre of the longest saturated run
   across the cylinder; without saturation, the peak of the intensity (sum of
   the channels) above the local diffuse level (a running median over
   +-0.4 rad), accepted only if it clearly exceeds that level (8 noise sigma
   and 30 % of the diffuse level).
3. A smooth curve theta(s) (robust polynomial) through the rough angles;
   bins far from it are rejected.
4. Per bin, the streak centre: a least-squares fit of the Phong lobe across
   the cylinder, per channel ``b0 + b1 x + b2 x^2 + a cos(x - delta)^m``
   (x = theta - theta_rough, the quadratic holding the diffuse term), with
   saturated pixels treated as censored (they only say "at least the
   saturation level").  Across a cross-section the specular term of eq. (1)
   is ``Rs L cos(beta)^n`` and ``cos(beta) = |h_perp| cos(theta - theta*)``,
   so the lobe is exactly ``cos(x - delta)^n`` and ``theta_rough + delta``
   estimates theta*, the angle where cos(beta) is largest, without the shift
   the diffuse slope gives the raw intensity peak (or the saturated run).
   Its standard error comes from the fit's Jacobian.
5. The endpoints proposed for the paper's construction: the smooth curve
   (refitted on the refined centres, weighted) at the two ends of the streak.

``HighlightStreak.to_dict()`` (summary written into light.json)::

    {"sample_count": k, "saturated_sample_count": k_sat, "pixel_count": p,
     "rejected_bins": r, "bins_examined": b, "axial_extent_mm": [s0, s1],
     "theta_rms_residual_rad": e, "endpoints": {...}}
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .cylinder_fit import CylinderFit
from ..errors import GeometryError
from ..surface.grid_mesh import angular_pitch
from ..progress import check, report

DIFFUSE_WINDOW_RAD = 0.4
MIN_STREAK_BINS = 5


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def no_streak_message(name: str, detail: str = "") -> str:
    extra = f" ({detail})" if detail else ""
    return (f"{name} shows no highlight streak{extra}: turn it or move it so that it mirrors the lamp "
            "toward the digitizer")


@dataclass
class CylinderPixels:
    """The pixels of one cylinder's mask in cylinder coordinates.

    Attributes
    ----------
    uv : (n, 2) int, pixel (u, v) of each sample (column, row).
    rays : (n, 3) unit viewing rays from E through the measured points.
    points_mm : (n, 3) ray intersections with the fitted cylinder.
    s_mm, theta_rad : (n,) cylinder coordinates.
    intensity : (n, 3) linear intensity (divided by the exposure).
    saturated : (n, 3) bool per channel.
    saturation_linear : (3,) linear intensity of the saturation level.
    pitch_mm : float, grid pitch on the cylinder.
    """

    uv: np.ndarray
    rays: np.ndarray
    points_mm: np.ndarray
    s_mm: np.ndarray
    theta_rad: np.ndarray
    intensity: np.ndarray
    saturated: np.ndarray
    saturation_linear: np.ndarray
    pitch_mm: float
    index_of_pixel: np.ndarray  # (H, W) int, -1 outside

    def pixel_of_surface(self, s_mm, theta_rad, radius_mm: float) -> np.ndarray:
        """Sub-pixel (u, v) of surface points given in cylinder coordinates.

        A local affine map (u, v) = A [s, R theta, 1] from the 8 nearest pixels.
        """
        tree = cKDTree(np.column_stack([self.s_mm, radius_mm * self.theta_rad]))
        q = np.column_stack([np.atleast_1d(s_mm), radius_mm * np.atleast_1d(theta_rad)])
        _, idx = tree.query(q, k=min(8, len(self.s_mm)))
        out = np.empty((len(q), 2))
        for i, nb in enumerate(np.atleast_2d(idx)):
            A = np.column_stack([self.s_mm[nb], radius_mm * self.theta_rad[nb], np.ones(len(nb))])
            coef, *_ = np.linalg.lstsq(A, self.uv[nb].astype(np.float64), rcond=None)
            out[i] = np.array([q[i, 0], q[i, 1], 1.0]) @ coef
        return out


def cylinder_pixels(scan, mask: np.ndarray, fit: CylinderFit) -> CylinderPixels:
    """Map the valid pixels of ``mask`` onto the fitted cylinder."""
    ok = np.asarray(mask, bool) & scan.valid()
    vv, uu = np.nonzero(ok)
    pts = scan.points_mm[vv, uu].astype(np.float64)
    eye = scan.viewpoint_mm
    rays = _unit(pts - eye)
    surf, hit = fit.intersect_rays(eye, rays)
    # Keep pixels whose ray meets the surface at a usable angle (not grazing).
    with np.errstate(invalid="ignore"):
        s, theta, _ = fit.cylinder_coordinates(np.where(hit[:, None], surf, 0.0))
        facing = -np.einsum("ij,ij->i", rays, fit.normal_at(theta))
    keep = hit & (facing > np.cos(np.radians(80.0)))
    vv, uu, rays, surf, s, theta = vv[keep], uu[keep], rays[keep], surf[keep], s[keep], theta[keep]
    inten = scan.intensity()[vv, uu]
    img = scan.image if scan.image.ndim == 3 else scan.image[:, :, None]
    sat = img[vv, uu] >= scan.meta.saturation_level
    sat_lin = scan.linear(np.full((1, 1, 3), scan.meta.saturation_level, dtype=scan.image.dtype))[0, 0]
    pitch = angular_pitch(scan.points_mm, eye, scan.valid())
    rng = np.linalg.norm(surf - eye, axis=1)
    pitch_mm = float(pitch * np.median(rng)) if len(rng) else float("nan")
    index = np.full(scan.shape, -1, dtype=np.int64)
    index[vv, uu] = np.arange(len(vv))
    return CylinderPixels(np.column_stack([uu, vv]), rays, surf, s, theta, inten, sat, sat_lin, pitch_mm, index)


@dataclass
class StreakEndpoints:
    """The two ends of a highlight streak (the paper's two picked points).

    Attributes
    ----------
    pixels_uv : (2, 2) float, [[u1, v1], [u2, v2]].
    points_mm : (2, 3) surface points on the fitted cylinder.
    s_mm, theta_rad : (2,) their cylinder coordinates.
    theta_covariance : (2, 2) covariance of theta_rad (rad^2).
    source : "detected" or "user".
    rays : (2, 3) viewing rays from E through the endpoints.
    """

    pixels_uv: np.ndarray
    points_mm: np.ndarray
    s_mm: np.ndarray
    theta_rad: np.ndarray
    theta_covariance: np.ndarray
    source: str
    rays: np.ndarray

    def to_dict(self) -> dict:
        return {
            "endpoints_px": np.asarray(self.pixels_uv, float).tolist(),
            "endpoints_mm": np.asarray(self.points_mm, float).tolist(),
            "endpoints_theta_sigma_rad": np.sqrt(np.maximum(np.diag(self.theta_covariance), 0)).tolist(),
            "endpoints_source": self.source,
        }


@dataclass
class HighlightStreak:
    """A detected highlight streak: its centre line sampled along the axis.

    Attributes (per sample k, arrays of length K)
    ----------
    s_mm, theta_rad, theta_sigma_rad : position and standard error of the centre.
    points_mm, normals : (K, 3) centre points on the fitted cylinder and normals there.
    rays : (K, 3) unit viewing rays from E through the centre points.
    pixels_uv : (K, 2) sub-pixel (u, v) of the centre points.
    saturated : (K,) bool, the lobe window held saturated pixels.
    pixel_count : (K,) pixels used by each lobe fit.
    lobe_exponent : (K,) fitted m of cos(x)^m (the material's n for a Phong lobe).
    lobe_amplitude, lobe_amplitude_sigma : (K,) the lobe's peak above the diffuse
        background, summed over the channels, and its 1-sigma (linear intensity).
    lobe_log_m_sigma : (K,) 1-sigma of ln(lobe_exponent).
    endpoints : StreakEndpoints, proposed from the smooth curve.
    """

    name: str
    s_mm: np.ndarray
    theta_rad: np.ndarray
    theta_sigma_rad: np.ndarray
    points_mm: np.ndarray
    normals: np.ndarray
    rays: np.ndarray
    pixels_uv: np.ndarray
    saturated: np.ndarray
    pixel_count: np.ndarray
    lobe_exponent: np.ndarray
    endpoints: StreakEndpoints
    bins_examined: int = 0
    rejected_bins: int = 0
    theta_rms_residual_rad: float = 0.0
    curve: dict = field(default_factory=dict)
    lobe_amplitude: Optional[np.ndarray] = None
    lobe_amplitude_sigma: Optional[np.ndarray] = None
    lobe_log_m_sigma: Optional[np.ndarray] = None

    @property
    def sample_count(self) -> int:
        return int(len(self.s_mm))

    def to_dict(self) -> dict:
        return {
            "sample_count": self.sample_count,
            "saturated_sample_count": int(np.sum(self.saturated)),
            "pixel_count": int(np.sum(self.pixel_count)),
            "bins_examined": int(self.bins_examined),
            "rejected_bins": int(self.rejected_bins),
            "axial_extent_mm": [float(np.min(self.s_mm)), float(np.max(self.s_mm))],
            "theta_rms_residual_rad": float(self.theta_rms_residual_rad),
            "median_lobe_exponent": float(np.median(self.lobe_exponent)),
            "endpoints": self.endpoints.to_dict(),
        }


# -- rough detection --------------------------------------------------------------
def _running_median(theta: np.ndarray, g: np.ndarray, window: float) -> np.ndarray:
    """(N,) median of ``g`` over the samples within ``window`` of each ``theta`` (NaN values left out)."""
    near = (np.abs(theta[:, None] - theta[None, :]) <= window) & ~np.isnan(g)[None, :]
    count = near.sum(axis=1)
    # Each row sorted with the samples outside its window at +inf: the median is the mean of the row's
    # two middle values (the same figure as nanmedian of the NaN-padded rows, a fraction of its time).
    vals = np.where(near, g[None, :], np.inf)
    vals.sort(axis=1)
    i = np.arange(len(g))
    mid = (vals[i, np.maximum(count - 1, 0) // 2] + vals[i, count // 2 - (count == 0)]) / 2
    return np.where(count > 0, mid, np.nan)


def _longest_run(flags: np.ndarray, max_gap: int = 2) -> Optional[tuple[int, int]]:
    """First and last index of the longest run of True allowing short gaps."""
    idx = np.nonzero(flags)[0]
    if idx.size == 0:
        return None
    breaks = np.nonzero(np.diff(idx) > max_gap + 1)[0]
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks, [idx.size - 1]])
    k = int(np.argmax(idx[stops] - idx[starts]))
    return int(idx[starts[k]]), int(idx[stops[k]])


def _rough_centre(theta: np.ndarray, g: np.ndarray, sat_any: np.ndarray, noise_floor: float):
    """Rough streak angle and half width in one bin, or None without a clear peak."""
    order = np.argsort(theta)
    th, gg, ss = theta[order], g[order], sat_any[order]
    if th.size < 8:
        return None
    diffuse = _running_median(th, gg, DIFFUSE_WINDOW_RAD)
    excess = gg - diffuse
    noise = max(1.4826 * np.median(np.abs(excess - np.median(excess))), noise_floor)
    run = _longest_run(ss)
    if run is not None and (run[1] - run[0] >= 1 or ss.sum() == 1):
        i0, i1 = run
        centre = 0.5 * (th[i0] + th[i1])
        k = int(np.argmin(np.abs(th - centre)))
        half = max(0.5 * (th[i1] - th[i0]), 0.0)
        # Extend to where the excess falls to a quarter of the saturated excess.
        level = 0.25 * excess[i0:i1 + 1].min()
        lo, hi = i0, i1
        while lo > 0 and excess[lo - 1] > level:
            lo -= 1
        while hi < th.size - 1 and excess[hi + 1] > level:
            hi += 1
        half = max(half, 0.5 * (th[hi] - th[lo]))
        return centre, half, True, diffuse[k]
    k = int(np.argmax(excess))
    peak = excess[k]
    if peak < 8 * noise or peak < 0.3 * max(diffuse[k], 0.0):
        return None
    lo, hi = k, k
    while lo > 0 and excess[lo - 1] > 0.5 * peak:
        lo -= 1
    while hi < th.size - 1 and excess[hi + 1] > 0.5 * peak:
        hi += 1
    w = excess[lo:hi + 1]
    centre = float((th[lo:hi + 1] * w).sum() / w.sum())
    half = max(0.5 * (th[hi] - th[lo]), 0.5 * np.median(np.diff(th)) if th.size > 1 else 0.01)
    return centre, half, False, diffuse[k]


def _robust_curve(s: np.ndarray, theta: np.ndarray, weights: Optional[np.ndarray], tol: np.ndarray,
                  max_degree: int = 3):
    """Polynomial theta(s) with iterative outlier rejection; returns (coef, keep, scale)."""
    s0, s1 = float(s.min()), float(s.max())
    half = max(0.5 * (s1 - s0), 1e-9)
    mid = 0.5 * (s0 + s1)
    x = (s - mid) / half
    deg = int(min(max_degree, max(0, len(s) // 6)))
    w = np.ones_like(s) if weights is None else weights
    keep = np.ones(len(s), bool)
    coef = np.zeros(deg + 1)
    for _ in range(10):
        if keep.sum() <= deg + 1:
            break
        coef = np.polyfit(x[keep], theta[keep], deg, w=np.sqrt(w[keep]))
        res = theta - np.polyval(coef, x)
        scatter = 1.4826 * np.median(np.abs(res[keep]))
        new = np.abs(res) <= np.maximum(4 * scatter, tol)
        if np.array_equal(new, keep):
            break
        keep = new
    return coef, keep, (mid, half, deg)


# -- refined centre: censored Phong-lobe fit --------------------------------------
def _lobe_model(p: np.ndarray, x: np.ndarray, lin: np.ndarray) -> np.ndarray:
    """(N, C) intensity of the lobe model of :func:`_lobe_fit` at parameters ``p``.

    ``p`` is ``[delta, ln m, a_1..a_C, b_1 (3), .., b_C (3)]``, ``lin`` the (N, 3) columns 1, x, x^2.
    """
    nch = (p.size - 2) // 4
    a = p[2:2 + nch]
    b = p[2 + nch:].reshape(nch, 3)
    cosx = np.clip(np.cos(x - p[0]), 1e-12, 1.0)
    lobe = np.exp(np.exp(p[1]) * np.log(cosx))
    return lin @ b.T + lobe[:, None] * a[None, :]


def _lobe_model_jacobian(p: np.ndarray, x: np.ndarray, lin: np.ndarray) -> np.ndarray:
    """(N, C, P) derivative of :func:`_lobe_model` with respect to ``p``, in closed form.

    The fit ran on forward differences before (P + 1 model evaluations per step, most of a light
    position's time); the closed form is one evaluation and exact.  Where ``cos(x - delta)`` is clipped
    at 1e-12 the model does not move with delta.
    """
    nch = (p.size - 2) // 4
    m = np.exp(p[1])
    a = p[2:2 + nch]
    cos_raw = np.cos(x - p[0])
    cosx = np.clip(cos_raw, 1e-12, 1.0)
    log_cos = np.log(cosx)
    lobe = np.exp(m * log_cos)
    # d lobe / d delta = m cos^(m-1) sin(x - delta) (zero where the clip holds cos); d lobe / d ln m = m ln(cos) lobe
    d_delta = np.where(cos_raw > 1e-12, m * lobe * np.sin(x - p[0]) / cosx, 0.0)
    d_logm = m * log_cos * lobe
    J = np.zeros((x.size, nch, p.size))
    J[:, :, 0] = d_delta[:, None] * a[None, :]
    J[:, :, 1] = d_logm[:, None] * a[None, :]
    for c in range(nch):
        J[:, c, 2 + c] = lobe
        J[:, c, 2 + nch + 3 * c:2 + nch + 3 * c + 3] = lin
    return J


def _lobe_fit(x: np.ndarray, obs: np.ndarray, sat: np.ndarray, sat_lin: np.ndarray, half: float):
    """Fit per channel b0 + b1 x + b2 x^2 + a cos(x - delta)^m.

    Returns ``(delta, sigma, m, ok, lobe)`` with ``lobe`` a dict of the lobe's
    amplitude summed over the channels, ``amplitude`` and its 1-sigma
    ``amplitude_sigma`` (linear intensity), and ``log_m_sigma``, the 1-sigma of
    ln m: the streak's intensity along the axis, which the full streak model of
    :mod:`.light_position` fits.
    """
    nch = obs.shape[1]
    m0 = float(np.clip(0.5 / max(half, 1e-3) ** 2, 4.0, 2e4))
    lin = np.column_stack([np.ones_like(x), x, x * x])
    far = np.abs(x) > 2.5 * half
    b_init = []
    a_init = []
    for c in range(nch):
        sel = far & ~sat[:, c]
        if sel.sum() >= 3:
            b, *_ = np.linalg.lstsq(lin[sel], obs[sel, c], rcond=None)
        else:
            b = np.array([np.median(obs[:, c]), 0.0, 0.0])
        b_init.append(b)
        a_init.append(max(obs[:, c].max() - lin[np.argmin(np.abs(x))] @ b, 1e-4))
    p0 = np.concatenate([[0.0, np.log(m0)], np.array(a_init), np.concatenate(b_init)])
    sat_f = sat.astype(bool)

    def resid(p):
        mdl = _lobe_model(p, x, lin)
        r = mdl - obs
        # Censored: a saturated reading only says "at least the saturation level".
        r = np.where(sat_f, np.minimum(mdl - sat_lin[None, :], 0.0), r)
        return r.ravel()

    def jac(p):
        # The censored residual is flat where a saturated reading is above the saturation level.
        mdl = _lobe_model(p, x, lin)
        live = ~sat_f | (mdl < sat_lin[None, :])
        return (_lobe_model_jacobian(p, x, lin) * live[:, :, None]).reshape(-1, p.size)

    lo = np.concatenate([[-3 * half - 0.05, np.log(2.0)], np.zeros(nch), np.full(3 * nch, -np.inf)])
    hi = np.concatenate([[3 * half + 0.05, np.log(1e5)], np.full(nch, np.inf), np.full(3 * nch, np.inf)])
    p0 = np.clip(p0, lo + 1e-9, hi - 1e-9)
    try:
        sol = least_squares(resid, p0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac", max_nfev=200)
    except (ValueError, np.linalg.LinAlgError):
        return 0.0, np.inf, m0, False, {}
    r = sol.fun
    J = sol.jac
    dof = max(r.size - sol.x.size, 1)
    var = float(r @ r / dof)
    lobe = {"amplitude": float(np.sum(sol.x[2:2 + nch])), "amplitude_sigma": np.inf, "log_m_sigma": np.inf}
    try:
        JTJ = J.T @ J
        cov = np.linalg.pinv(JTJ) * var
        sigma = float(np.sqrt(max(cov[0, 0], 0.0)))
        lobe["amplitude_sigma"] = float(np.sqrt(max(np.sum(cov[2:2 + nch, 2:2 + nch]), 0.0)))
        lobe["log_m_sigma"] = float(np.sqrt(max(cov[1, 1], 0.0)))
    except np.linalg.LinAlgError:
        sigma = np.inf
    at_bound = abs(sol.x[0] - lo[0]) < 1e-6 or abs(sol.x[0] - hi[0]) < 1e-6
    amp = sol.x[2:2 + nch]
    ok = bool(sol.success or sol.status > 0) and np.isfinite(sigma) and not at_bound and amp.max() > 0
    return float(sol.x[0]), sigma, float(np.exp(sol.x[1])), ok, lobe


def detect_streak(scan, mask: np.ndarray, fit: CylinderFit, *, name: Optional[str] = None,
                  pixels: Optional[CylinderPixels] = None, progress=None, cancel=None) -> HighlightStreak:
    """Find the highlight streak of one cylinder and measure its centre line.

    Parameters
    ----------
    scan : Scan
    mask : (H, W) bool, the cylinder's region.
    fit : CylinderFit of that region.
    name : str, how the cylinder is called in messages (default ``fit.name``).
    pixels : CylinderPixels, optional (computed when not given).

    Returns
    -------
    HighlightStreak

    Raises
    ------
    GeometryError
        When the cylinder shows no (or too short a) highlight streak.
    """
    name = name or fit.name
    px = pixels if pixels is not None else cylinder_pixels(scan, mask, fit)
    if len(px.s_mm) < 30:
        raise GeometryError(no_streak_message(name, f"only {len(px.s_mm)} usable pixels"))
    R = fit.radius_mm
    g = px.intensity.sum(axis=1)
    sat_any = px.saturated.any(axis=1)
    step = px.pitch_mm if np.isfinite(px.pitch_mm) and px.pitch_mm > 0 else 1.0
    noise_floor = 0.5 / float(scan.codes_per_unit) / float(scan.meta.exposure)
    bin_len = 2.0 * step
    s_lo, s_hi = px.s_mm.min(), px.s_mm.max()
    # Leave a pitch at each end: the rim pixels of a cylinder are partial views.
    edges = np.arange(s_lo + step, s_hi - step, bin_len)
    nb = max(len(edges) - 1, 0)
    bin_of = np.digitize(px.s_mm, edges) - 1
    rough = []
    for b in range(nb):
        sel = np.nonzero(bin_of == b)[0]
        if sel.size < 8:
            continue
        rc = _rough_centre(px.theta_rad[sel], g[sel], sat_any[sel], noise_floor)
        if rc is not None:
            rough.append((b, float(px.s_mm[sel].mean()), rc[0], rc[1], rc[2]))
        if b % 16 == 0:
            check(cancel)
            report(progress, 0.3 * b / max(nb, 1), f"{name}: looking for the streak")
    if len(rough) < MIN_STREAK_BINS:
        raise GeometryError(no_streak_message(
            name, f"a clear highlight in {len(rough)} of {nb} cross-sections"))
    rb = np.array([r[0] for r in rough])
    rs = np.array([r[1] for r in rough])
    rt = np.array([r[2] for r in rough])
    rw = np.array([r[3] for r in rough])
    half_med = float(np.median(rw))
    coef, keep, (mid, halfspan, deg) = _robust_curve(rs, rt, None, np.full(len(rs), max(half_med, 2 * step / R)))
    if keep.sum() < MIN_STREAK_BINS:
        raise GeometryError(no_streak_message(name, "the bright pixels do not form a streak along the axis"))

    # Refined centres.
    samples = []
    kept_bins = rb[keep]
    for j, b in enumerate(kept_bins):
        sel = np.nonzero(bin_of == b)[0]
        th_c = float(np.polyval(coef, (px.s_mm[sel].mean() - mid) / halfspan))
        half = max(float(np.median(rw)), 1.5 * step / R)
        win = max(4.0 * half, 5 * step / R)
        near = sel[np.abs(px.theta_rad[sel] - th_c) <= win]
        if near.size < 12:
            continue
        x = px.theta_rad[near] - th_c
        delta, sigma, m, ok, lobe = _lobe_fit(x, px.intensity[near], px.saturated[near], px.saturation_linear,
                                              half)
        if not ok:
            continue
        theta_k = th_c + delta
        core = near[np.abs(px.theta_rad[near] - theta_k) <= 2 * half]
        s_k = float(px.s_mm[core].mean()) if core.size else float(px.s_mm[near].mean())
        samples.append((s_k, theta_k, sigma, bool(px.saturated[near].any()), int(near.size), m,
                        lobe["amplitude"], lobe["amplitude_sigma"], lobe["log_m_sigma"]))
        if j % 8 == 0:
            check(cancel)
            report(progress, 0.3 + 0.65 * j / max(len(kept_bins), 1), f"{name}: measuring the streak")
    if len(samples) < MIN_STREAK_BINS:
        raise GeometryError(no_streak_message(name, "its highlight could not be measured in enough cross-sections"))
    arr = np.array(samples, dtype=np.float64)
    s_k, th_k, sg_k = arr[:, 0], arr[:, 1], arr[:, 2]
    sg_k = np.maximum(sg_k, 1e-6)
    coef2, keep2, (mid2, half2, deg2) = _robust_curve(s_k, th_k, 1.0 / sg_k ** 2, 3.0 * sg_k)
    # A sample far from the smooth curve in units of its own error is an outlier
    # (a shadow edge, a stray reflection).
    res = th_k - np.polyval(coef2, (s_k - mid2) / half2)
    keep2 &= np.abs(res) <= np.maximum(4.0 * sg_k, 4.0 * 1.4826 * np.median(np.abs(res)))
    if keep2.sum() < MIN_STREAK_BINS:
        raise GeometryError(no_streak_message(name, "its highlight is too irregular to follow"))
    arr = arr[keep2]
    s_k, th_k, sg_k = arr[:, 0], arr[:, 1], np.maximum(arr[:, 2], 1e-6)
    rejected = (len(rb) - int(keep.sum())) + (len(samples) - int(keep2.sum()))

    # Smooth curve on the refined centres (weighted), and its covariance, for the endpoints.
    x2 = (s_k - mid2) / half2
    deg2 = int(min(3, max(1, len(s_k) // 6)))
    V = np.vander(x2, deg2 + 1)
    Wt = 1.0 / sg_k ** 2
    A = V.T @ (V * Wt[:, None])
    coef_f = np.linalg.solve(A, V.T @ (Wt * th_k))
    r_f = th_k - V @ coef_f
    chi2 = float((r_f ** 2 * Wt).sum() / max(len(s_k) - deg2 - 1, 1))
    cov_f = np.linalg.inv(A) * max(chi2, 1.0)
    ends_s = np.array([s_k.min(), s_k.max()])
    Ve = np.vander((ends_s - mid2) / half2, deg2 + 1)
    ends_th = Ve @ coef_f
    ends_cov = Ve @ cov_f @ Ve.T

    pts = fit.surface_point(s_k, th_k)
    nrm = fit.normal_at(th_k)
    rays = _unit(pts - scan.viewpoint_mm)
    uv = px.pixel_of_surface(s_k, th_k, R)
    end_pts = fit.surface_point(ends_s, ends_th)
    endpoints = StreakEndpoints(px.pixel_of_surface(ends_s, ends_th, R), end_pts, ends_s, ends_th, ends_cov,
                                "detected", _unit(end_pts - scan.viewpoint_mm))
    report(progress, 1.0, f"{name}: streak found")
    return HighlightStreak(name, s_k, th_k, sg_k, pts, nrm, rays, uv, arr[:, 3].astype(bool),
                           arr[:, 4].astype(np.int64), arr[:, 5], endpoints, bins_examined=nb,
                           lobe_amplitude=arr[:, 6], lobe_amplitude_sigma=arr[:, 7], lobe_log_m_sigma=arr[:, 8],
                           rejected_bins=int(rejected), theta_rms_residual_rad=float(np.sqrt(np.mean(r_f ** 2))),
                           curve={"coefficients": coef_f.tolist(), "s_mid_mm": mid2, "s_half_mm": half2})


def endpoints_from_pixels(scan, mask: np.ndarray, fit: CylinderFit, uv_pairs, *, name: Optional[str] = None,
                          pick_sigma_px: float = 0.5, pixels: Optional[CylinderPixels] = None,
                          snap_limit_px: float = 3.0) -> StreakEndpoints:
    """Endpoints picked by the user, as pixels (u, v), mapped onto the fitted cylinder.

    A pick outside the usable pixels of the mask snaps to the nearest usable
    pixel, if one is within ``snap_limit_px``.  The pick's uncertainty,
    ``pick_sigma_px`` (1 sigma per image axis; 0.5 px is a careful pick on the
    streak), is carried into theta through the local pixel-to-angle map.

    Raises
    ------
    GeometryError
        A pick outside the image, or farther than ``snap_limit_px`` from the mask.
    """
    name = name or fit.name
    px = pixels if pixels is not None else cylinder_pixels(scan, mask, fit)
    h, w = scan.shape
    uv_pairs = np.asarray(uv_pairs, dtype=np.float64).reshape(2, 2)
    if len(px.uv) == 0:
        raise GeometryError(f"{name}: its mask holds no usable measured pixels")
    tree = cKDTree(px.uv.astype(np.float64))
    idx_out, uv_out = [], []
    for (u, v) in uv_pairs:
        if not (0 <= u < w and 0 <= v < h):
            raise GeometryError(f"endpoint ({u:g}, {v:g}) of {name} lies outside the {w}x{h} scan: "
                                "pick it on the highlight streak inside the cylinder's mask")
        dist, k = tree.query([u, v])
        if dist > snap_limit_px:
            raise GeometryError(f"endpoint ({u:g}, {v:g}) of {name} lies outside its mask "
                                f"({dist:.0f} px from the nearest measured pixel of the cylinder): "
                                "pick it on the highlight streak inside the mask")
        idx_out.append(int(k))
        uv_out.append(px.uv[k].astype(np.float64))
    idx_out = np.array(idx_out)
    if idx_out[0] == idx_out[1] or np.linalg.norm(px.points_mm[idx_out[0]] - px.points_mm[idx_out[1]]) < 2 * px.pitch_mm:
        raise GeometryError(f"the two endpoints of {name} are (nearly) the same point: pick the two ends of its "
                            "highlight streak")
    # d(theta)/d(u, v) from the neighbouring pixels.
    var = []
    for k in idx_out:
        u, v = px.uv[k]
        grads = []
        for du, dv in ((1, 0), (0, 1)):
            vals = []
            for sgn in (1, -1):
                uu, vv2 = u + sgn * du, v + sgn * dv
                if 0 <= uu < w and 0 <= vv2 < h and px.index_of_pixel[vv2, uu] >= 0:
                    vals.append((sgn, px.theta_rad[px.index_of_pixel[vv2, uu]]))
            if len(vals) == 2:
                grads.append((vals[0][1] - vals[1][1]) / 2.0)
            elif len(vals) == 1:
                grads.append(vals[0][0] * (vals[0][1] - px.theta_rad[k]))
            else:
                grads.append(px.pitch_mm / fit.radius_mm)
        var.append(pick_sigma_px ** 2 * (grads[0] ** 2 + grads[1] ** 2))
    s = px.s_mm[idx_out]
    th = px.theta_rad[idx_out]
    return StreakEndpoints(np.array(uv_out), px.points_mm[idx_out], s, th, np.diag(var), "user", px.rays[idx_out])
