"""Reflectance parameters Rd, Rs, n of a uniform region (METHOD §5).

Pipeline: :func:`~reflectlab.core.method.separation.prepare_region` (normals, angles,
L(r), shadows) -> classes by beta_t -> interreflection detection on the
unsaturated diffuse-only pixels (rule in :mod:`reflectlab.core.method.separation`)
-> Rd -> highlight fit (n, Rs).  Two estimators share the separation and the
detection and differ in the formulas:

``paper`` (exactly METHOD §5.2-5.4)
    Rd = mean of I / (L cos alpha) over the kept diffuse pixels (eq. 2);
    I_s = I - L Rd cos alpha on the unsaturated highlight pixels (eq. 3),
    sorted by beta; with s = I_s / L (the reading note), p_i = s_{i+1} / s_i
    (eq. 4) and n minimising sum_i |p_i - cos^n(beta_{i+1}) / cos^n(beta_i)|
    (eq. 5) over n in [1, 2000] (log grid, then refined); the three channels'
    sums are added (n is one number); a pair in which s_i or s_{i+1} <= 0 (no
    highlight left above the noise) has no fall-off ratio and is skipped.  Rs = mean of s / cos^n(beta) (eq. 6).
``default``
    Rd by weighted least squares through the origin of I = Rd L cos alpha
    (sensor noise constant in I: the natural weights are L^2 in I / L), and a
    joint least-squares fit of Rs (per channel) and n (one number) to
    I_s = L Rs cos^n beta on the unsaturated highlight pixels: linear in Rs given
    n, so a 1-D search over log n (grid, then bounded refinement) of the profiled
    residual; uncertainties from the Gauss-Newton covariance of (Rs, n).
    The lobe's tail on the diffuse-only side of beta_t (large for a broad lobe:
    cos^20 of 20 degrees is 0.29) is subtracted from those pixels with the
    current (Rs, n) before the interreflection detection and Rd, and the steps
    alternate until the flags and n settle (at most 6 rounds).  Without this a
    broad lobe biases Rd high (2.5 % for n = 50, Rd = 0.1, Rs = 0.3 at beta_t =
    20) and n and Rs by 10-20 % (n = 20), and is flagged as interreflection.
    n is refused (:class:`FitError`) when the highlight cannot determine it: n
    at an end of its search range, or a relative 1-sigma of n or of Rs above
    ``MAX_LOBE_RELATIVE_SIGMA`` (10 %).  (A joint fit of all of eq. (1) over both
    classes at once is not used: on scenes with interreflection its free Rd trades
    against the lobe.)
    The paper's ratios of neighbours amplify noise where I_s is small (at the
    rim of the highlight), and eq. (6) divides by cos^n beta, which is tiny
    there; the least-squares fit weights each pixel by its actual information.

``residuals.lobe_share_at_beta_t`` is Rs cos^n(beta_t) / (Rd cos alpha) (median
cos alpha of the diffuse pixels): the highlight's share of the signal at the
threshold; above a few percent, the paper's separation leaves highlight in
the diffuse-only pixels and --beta-threshold should be raised.

Counts (``ReflectanceFit.counts``; every region pixel is in exactly one of
``unusable``, ``diffuse_only``, ``highlight``, as in the paper's
1448 = 652 + 796)::

    region           pixels of the mask
    unusable         no point / no reliable normal / grazing / shadowed / far below
                     the cosine curve (class 5)
    below_curve      of those, pixels far below the diffuse prediction L Rd cos a
                     (z < -6, diffuse-only or highlight): a shadow the
                     single-view mesh could not cast
    diffuse_only     usable with beta > beta_t (includes saturated and flagged)
    highlight        usable with beta <= beta_t (includes saturated)
    interreflection  unsaturated diffuse-only pixels flagged (class 3)
    saturated        usable pixels with a saturated channel (class 4)
    diffuse_used     diffuse-only pixels used for Rd (class 1)
    highlight_used   highlight pixels used for n and Rs (class 2)

``material.json`` (format ``reflectlab.material`` v1) written by
:func:`save_fit`::

    {"format": "reflectlab.material", "version": 1, "name": "...",
     "Rd": [r, g, b], "Rs": [r, g, b], "n": 103.0,
     "uncertainty": {"Rd": [...], "Rs": [...], "n": s},      # 1 sigma (combined)
     "uncertainty_budget": {...},   # per source, k=2 interval, corrections (docs/uncertainty.md)
     "counts": {...as above...},
     "residuals": {"cosine_fit_rms": [...],        # RMS of I/L - Rd cos a, kept diffuse
                   "cosine_fit_rms_relative": [...],  # the same / Rd
                   "highlight_fit_rms": [...],     # RMS of I_s/L - Rs cos^n b, used highlight
                   "noise_sigma": [...]},          # sigma_I of the detection, intensity units
     "settings": {"beta_threshold_deg": 20.0, "estimator": "default",
                  "interreflection_detection": true, "tolerance_sigma": 3.0,
                  "scales_px": [8], "min_cos_alpha": 0.15, "min_cos_view": 0.6,
                  "min_diffuse": 30, "min_highlight": 10, "highlight": true,
                  "min_relative_excess": 0.005},     # every FitSettings field (to_dict / from_dict)
     "r_range_mm": [a, b], "scan_id": "...", "light_position_mm": [x, y, z],
     "class_map": "material.classes.png",   # uint8 codes, see separation.py
     "class_codes": {"0": "outside", "1": "diffuse_only", ...}}
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from ..errors import FitError
from ..model.fit_result import (DIFFUSE, ESTIMATORS, HIGHLIGHT, INTERREFLECTION, SATURATED, SATURATED_TREATMENTS,
                                UNUSABLE, FitSettings, PixelTable, ReflectanceFit)
from ..model.light_model import Light
from ..progress import check, report, sub_progress
from ..model.scan import Scan
from .separation import PreparedRegion, _median, base_classes, detect_interreflection, prepare_region, wls_rd

N_RANGE = (1.0, 2000.0)


# --------------------------------------------------------------------------- estimators
def paper_rd(I, L, cos_alpha) -> np.ndarray:
    """Eq. (2): the mean of I / (L cos alpha)."""
    return np.mean(I / (L * cos_alpha[:, None]), axis=0)


def _paper_objective(n_values, s_sorted, cb_sorted):
    """Eq. (5) summed over channels for each n (vectorised over n)."""
    lc = np.log(cb_sorted)
    dl = lc[1:] - lc[:-1]                    # log(cos b_{i+1} / cos b_i)
    total = np.zeros(len(n_values))
    for ch in range(s_sorted.shape[1]):
        s0, s1 = s_sorted[:-1, ch], s_sorted[1:, ch]
        # a ratio of a non-positive "highlight" is no fall-off rate: such pairs carry no value
        ok = (s0 > 0) & (s1 > 0)
        if not ok.any():
            continue
        p = s1[ok] / s0[ok]
        d = dl[ok]
        for j, n in enumerate(n_values):
            total[j] += np.abs(p - np.exp(n * d)).sum()
    return total


def paper_highlight(s: np.ndarray, cos_beta: np.ndarray):
    """Eqs. (4)-(6) on s = I_s / L: returns (n, Rs)."""
    order = np.argsort(np.arccos(np.clip(cos_beta, -1, 1)), kind="stable")
    ss, cb = s[order], np.clip(cos_beta[order], 1e-12, 1.0)
    grid = np.geomspace(*N_RANGE, 160)
    obj = _paper_objective(grid, ss, cb)
    j = int(np.argmin(obj))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, grid.size - 1)]
    fine = np.linspace(lo, hi, 81)
    obj_f = _paper_objective(fine, ss, cb)
    n = float(fine[int(np.argmin(obj_f))])
    rs = np.mean(s / (cb ** n)[:, None], axis=0)
    return n, rs


#: Bins of the paper's estimator: each bin's mean s is known to this relative standard error (at least) ...
PAPER_BIN_RELATIVE_ERROR = 0.02
#: ... and spans at least this much beta (the angular error of the estimated normals blurs narrower bins).
PAPER_BIN_MIN_WIDTH_DEG = 0.5
#: The paper's n is called unstable when two halves of the highlight pixels give n this far apart (relative).
PAPER_N_UNSTABLE = 0.10


def paper_bins(beta_deg: np.ndarray, s: np.ndarray, s_sigma: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """Bin index of each highlight pixel for the paper's estimator (-1: not used).

    The pixels, sorted by beta, are gathered from beta = 0 outward into bins
    that close once the bin's mean highlight (s summed over the channels) is
    known to ``PAPER_BIN_RELATIVE_ERROR`` (2 %) and the bin spans at least
    ``PAPER_BIN_MIN_WIDTH_DEG``; the bins stop where the highlight sinks into
    the noise (a bin that cannot reach that precision, or whose mean is below
    3 standard errors) or below ``floor`` (s summed over the channels: the
    level at which the diffuse part that eq. (3) subtracts is uncertain, see
    :func:`paper_highlight_floor`), where the ratio of neighbours would measure
    that error rather than the lobe's fall-off.  The width therefore follows
    the data: narrow where the highlight is bright and pixels are many, wide in
    its tail.
    """
    order = np.argsort(beta_deg, kind="stable")
    g = s.sum(axis=1)[order]
    var = (s_sigma ** 2).sum(axis=1)[order]
    b = beta_deg[order]
    out = np.full(beta_deg.size, -1, dtype=np.int64)
    k, start, acc, acc_var = 0, 0, 0.0, 0.0
    for i in range(g.size):
        acc += g[i]
        acc_var += var[i]
        m = i - start + 1
        mean, se = acc / m, np.sqrt(acc_var) / m
        if mean > 0 and se <= PAPER_BIN_RELATIVE_ERROR * mean and b[i] - b[start] >= PAPER_BIN_MIN_WIDTH_DEG:
            out[order[start:i + 1]] = k
            k += 1
            start, acc, acc_var = i + 1, 0.0, 0.0
    # the remainder (the faint tail) forms a last bin only if it holds a highlight above the noise
    m = g.size - start
    if m > 0 and acc > 3.0 * np.sqrt(acc_var):
        out[order[start:]] = k
    if floor > 0 and out.max() >= 0:
        # keep the bins from beta = 0 out to the first one whose highlight is below the floor
        means = np.array([s[out == j].sum(axis=1).mean() for j in range(int(out.max()) + 1)])
        below = np.nonzero(means < floor)[0]
        if below.size:
            out[out >= below[0]] = -1
    return out


def paper_highlight_floor(I_over_L_excess_flagged: np.ndarray, cosine_fit_rms: np.ndarray) -> float:
    """The highlight level (s summed over the channels) below which eq. (3)'s subtraction is unsure.

    The larger of three times the cosine fit's residual RMS (the diffuse
    model's scatter on the pixels it was fitted to) and the median excess of
    the pixels flagged as interreflection (the interreflected light present in
    the region, which detection cannot flag on highlight pixels, where it adds
    to I_s).
    """
    rms = 3.0 * float(np.sum(cosine_fit_rms))
    ex = np.asarray(I_over_L_excess_flagged, float)
    flagged = float(np.median(ex.sum(axis=1))) if ex.size else 0.0
    return max(rms, flagged, 0.0)


def _paper_binned_objective(n_values, s_bin, cb_pixels, bin_of, nb):
    """Eq. (5) on bin means, summed over channels: sum_i |p_i - <cos^n b>_{i+1} / <cos^n b>_i| per n."""
    total = np.zeros(len(n_values))
    lc = np.log(np.clip(cb_pixels, 1e-12, 1.0))
    counts = np.bincount(bin_of, minlength=nb).astype(float)
    for j, n in enumerate(n_values):
        f = np.bincount(bin_of, weights=np.exp(n * lc), minlength=nb) / counts
        ratio = f[1:] / np.maximum(f[:-1], 1e-300)
        for ch in range(s_bin.shape[1]):
            s0, s1 = s_bin[:-1, ch], s_bin[1:, ch]
            ok = (s0 > 0) & (s1 > 0)
            total[j] += np.abs(s1[ok] / s0[ok] - ratio[ok]).sum()
    return total


def _paper_binned_n(s, cb, bin_of, nb):
    counts = np.bincount(bin_of, minlength=nb).astype(float)
    s_bin = np.stack([np.bincount(bin_of, weights=s[:, c], minlength=nb) for c in range(3)], 1) / counts[:, None]
    grid = np.geomspace(*N_RANGE, 160)
    obj = _paper_binned_objective(grid, s_bin, cb, bin_of, nb)
    j = int(np.argmin(obj))
    fine = np.linspace(grid[max(j - 1, 0)], grid[min(j + 1, grid.size - 1)], 81)
    n = float(fine[int(np.argmin(_paper_binned_objective(fine, s_bin, cb, bin_of, nb)))])
    return n, s_bin, counts


def paper_highlight_binned(s: np.ndarray, cos_beta: np.ndarray, s_sigma: np.ndarray, seed: int = 0,
                           floor: float = 0.0):
    """Eqs. (4)-(6) on beta-binned means of s = I_s / L (see :func:`paper_bins`).

    Eq. (4): p_i = s_{i+1} / s_i between neighbouring bins (bin means, sorted
    by beta); eq. (5): n minimises sum_i |p_i - <cos^n beta>_{i+1} /
    <cos^n beta>_i| over n in [1, 2000] (each bin's mean of cos^n beta, not
    cos^n of its mean beta, which a bin of finite width would bias); eq. (6):
    Rs = mean over the bins of s_bin / <cos^n beta>_bin.  On dense data the
    per-pixel ratios of eq. (4) compare neighbours of nearly equal beta and are
    noise; bin means restore the fall-off the paper meant them to measure.

    Returns (n, Rs, info) with info: ``bins``, ``pixels_binned``,
    ``bin_width_deg`` [min, median, max], ``n_split_half`` (n from two random
    halves of the pixels), ``n_unstable`` (True when those differ by more than
    ``PAPER_N_UNSTABLE`` or n is at the end of its range) and ``rule`` (text).
    """
    beta = np.degrees(np.arccos(np.clip(cos_beta, -1, 1)))
    bin_of = paper_bins(beta, s, s_sigma, floor)
    use = bin_of >= 0
    nb = int(bin_of.max()) + 1 if use.any() else 0
    info = {"rule": (f"bins from beta = 0 outward, each closed once its mean highlight is known to "
                     f"{100 * PAPER_BIN_RELATIVE_ERROR:g} % and it spans >= {PAPER_BIN_MIN_WIDTH_DEG:g} deg, out to "
                     f"where the highlight falls below {floor:.4g} (I_s/L summed over channels: the level at which "
                     "the subtracted diffuse part is uncertain)"),
            "bins": nb, "pixels_binned": int(use.sum()), "highlight_floor": float(floor)}
    if nb < 3:
        info.update(n_unstable=True, bin_width_deg=[], n_split_half=[])
        return float("nan"), np.full(3, np.nan), info
    n, s_bin, counts = _paper_binned_n(s[use], cos_beta[use], bin_of[use], nb)
    f = np.bincount(bin_of[use], weights=np.clip(cos_beta[use], 0, 1) ** n, minlength=nb) / counts
    rs = np.mean(s_bin / np.maximum(f, 1e-300)[:, None], axis=0)
    widths = np.array([np.ptp(beta[bin_of == k]) for k in range(nb)])
    # stability: the same estimator on two random halves of the highlight pixels
    rng = np.random.default_rng(seed)
    half = rng.random(s.shape[0]) < 0.5
    ns = []
    for part in (half, ~half):
        b2 = paper_bins(beta[part], s[part], s_sigma[part], floor)
        u2 = b2 >= 0
        nb2 = int(b2.max()) + 1 if u2.any() else 0
        ns.append(_paper_binned_n(s[part][u2], cos_beta[part][u2], b2[u2], nb2)[0] if nb2 >= 3 else float("nan"))
    spread = abs(ns[0] - ns[1]) / n if np.all(np.isfinite(ns)) else np.inf
    at_bound = n <= 1.02 * N_RANGE[0] or n >= 0.98 * N_RANGE[1]
    info.update(bin_width_deg=[float(widths.min()), float(np.median(widths)), float(widths.max())],
                n_split_half=[float(x) for x in ns], n_unstable=bool(at_bound or not spread <= PAPER_N_UNSTABLE))
    return n, rs, info


def _profiles(logn: np.ndarray, cl: np.ndarray, At: np.ndarray, Bt: np.ndarray, c0: np.ndarray):
    """Profiled SSE and Rs for each log n: Rs_k = sum(A f)/sum(B f^2), A = L^2 s, B = L^2.

    ``At``, ``Bt``: A and B channel-major, (3, K).  The sums are einsum's, not a matrix product:
    OpenBLAS runs a (n, K) x (K, 3) product on all cores and its helper thread then spins for a
    while, which on a 2-core machine takes the core the compensation's other threads need.
    """
    F = np.exp(np.exp(np.asarray(logn, dtype=np.float64))[:, None] * cl[None, :])
    num = np.einsum("gk,ck->gc", F, At)
    den = np.maximum(np.einsum("gk,ck->gc", F * F, Bt), 1e-300)
    sse = c0.sum() - (num * num / den).sum(axis=1)
    return sse, num / den


#: The coarse search of log n evaluates the profile on at most this many highlight pixels (an even
#: subsample: the grid only brackets the minimum, which the refinement then finds on all of them).
GRID_PIXELS = 8192


def _bracketed_logn(cl, A, B, c0, grid, stride):
    """log n minimising the profiled SSE: ``grid`` (on every ``stride``-th pixel), then bounded refinement.

    ``A``, ``B`` channel-major (3, K), as :func:`_profiles` takes them.

    Returns (log n, index of the grid minimum).  With a subsample, a refinement that ends on
    its bracket's edge (the subsample's grid minimum one step off) is repeated on all pixels.
    """
    from scipy.optimize import minimize_scalar   # here, not at import: scipy.optimize is 0.5 s of start-up

    if stride > 1:
        sub = slice(None, None, stride)
        vals, _ = _profiles(grid, cl[sub], A[:, sub], B[:, sub], (A[:, sub] * A[:, sub] / B[:, sub]).sum(axis=1))
    else:
        vals, _ = _profiles(grid, cl, A, B, c0)
    j = int(np.argmin(vals))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, grid.size - 1)]
    opt = minimize_scalar(lambda g: float(_profiles([g], cl, A, B, c0)[0][0]), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-5})
    if stride > 1:
        edge = 1e-3 * (hi - lo)
        if (opt.x - lo < edge and j > 0) or (hi - opt.x < edge and j < grid.size - 1):
            return _bracketed_logn(cl, A, B, c0, grid, 1)
        at_j = float(_profiles([grid[j]], cl, A, B, c0)[0][0])
    else:
        at_j = vals[j]
    return (float(opt.x) if opt.fun <= at_j else float(grid[j])), j


def joint_highlight(s: np.ndarray, L: np.ndarray, cos_beta: np.ndarray, noise_sigma=None,
                    n_start: Optional[float] = None):
    """Least-squares Rs (per channel) and n of I_s = L Rs cos^n beta.

    Residuals in intensity units (constant sensor noise), i.e. ``(s - Rs f) L``
    with ``f = cos^n beta``; given n the fit is linear in Rs, so the residual is
    profiled over log n (grid, then bounded refinement).
    ``noise_sigma`` (3,), intensity units: the residual variance is never taken
    below its mean square (the covariance scaled by max(1, reduced chi-square)).
    ``n_start``: a lobe known to be close (a refit of a slightly changed region): the grid
    spans a factor 1.5 either side of it instead of all of 1-2000 (the whole range is searched
    when the minimum is at its end).
    Returns (n, Rs, n_sigma, Rs_sigma, rms per channel of s).
    """
    cb = np.clip(cos_beta, 1e-12, 1.0)
    cl = np.log(cb)
    B = L * L
    A = B * s
    c0 = (A * s).sum(axis=0)
    At, Bt = np.ascontiguousarray(A.T), np.ascontiguousarray(B.T)
    g_lo, g_hi = np.log(N_RANGE[0]), np.log(N_RANGE[1])
    stride = max(1, -(-s.shape[0] // GRID_PIXELS))
    logn = None
    if n_start is not None and np.isfinite(n_start) and n_start > 0:
        g0 = float(np.clip(np.log(n_start), g_lo, g_hi))
        grid = np.unique(np.clip(g0 + np.linspace(-0.4, 0.4, 9), g_lo, g_hi))
        logn, j = _bracketed_logn(cl, At, Bt, c0, grid, stride)
        if (j == 0 and grid[0] > g_lo) or (j == grid.size - 1 and grid[-1] < g_hi):
            logn = None                       # the minimum lies beyond the local grid: search it all
    if logn is None:
        logn, j = _bracketed_logn(cl, At, Bt, c0, np.linspace(g_lo, g_hi, 60), stride)
    n = float(np.exp(logn))
    sse_arr, rs_arr = _profiles([logn], cl, At, Bt, c0)
    sse, rs = max(float(sse_arr[0]), 0.0), rs_arr[0]
    f = cb ** n
    m = s.shape[0]
    # Gauss-Newton covariance of (Rs_r, Rs_g, Rs_b, n): J^T J assembled from sums.
    g_n = f * cl
    JtJ = np.zeros((4, 4))
    for ch in range(3):
        JtJ[ch, ch] = (B[:, ch] * f * f).sum()
        JtJ[ch, 3] = JtJ[3, ch] = rs[ch] * (B[:, ch] * f * g_n).sum()
        JtJ[3, 3] += rs[ch] ** 2 * (B[:, ch] * g_n * g_n).sum()
    s2 = sse / max(3 * m - 4, 1)
    if noise_sigma is not None:
        s2 = max(s2, float(np.mean(np.asarray(noise_sigma, float) ** 2)))
    try:
        sig = np.sqrt(np.maximum(np.diag(np.linalg.inv(JtJ)) * s2, 0.0))
    except np.linalg.LinAlgError:
        sig = np.full(4, np.inf)
    rms = np.sqrt(np.mean((s - rs * f[:, None]) ** 2, axis=0))
    return n, rs, float(sig[3]), sig[:3], rms


def censored_highlight(I: np.ndarray, base: np.ndarray, L: np.ndarray, cos_beta: np.ndarray, clipped: np.ndarray,
                       sigma: np.ndarray, start_n: float, start_rs: np.ndarray):
    """Maximum-likelihood Rs (per channel) and n of I = base + L Rs cos^n beta with censored channels (Tobit).

    Parameters
    ----------
    I : (M, 3) observed intensity of the highlight pixels; where ``clipped``, the clip level
        (the truth is at least it).
    base : (M, 3) the diffuse part L Rd cos alpha.
    L : (M, 3); cos_beta : (M,)
    clipped : (M, 3) bool, the censored channels.
    sigma : (3,) noise sigma per channel (intensity units).
    start_n, start_rs : the start (the fit of the unclipped pixels alone).

    The negative log-likelihood is sum over observed channels of ((I - mu) / sigma)^2 / 2
    plus sum over censored channels of -log Phi((mu - I) / sigma), mu = base + L Rs
    cos^n beta: a clipped channel whose model falls below the clip is penalised as
    improbable, one above it costs nothing.  Minimised over (log n, Rs) from the
    start (L-BFGS-B, analytic gradient); uncertainties from the Gauss-Newton
    information (censored terms weighted by lambda (lambda + t), lambda the inverse Mills
    ratio), scaled by max(1, reduced chi-square of the observed channels).

    Returns
    -------
    n, Rs (3,), n_sigma, Rs_sigma (3,), rms per channel of I_s / L over the observed channels.
    """
    from scipy.optimize import minimize
    from scipy.special import log_ndtr

    cb = np.clip(np.asarray(cos_beta, float), 1e-12, 1.0)
    cl = np.log(cb)
    sig = np.maximum(np.asarray(sigma, float), 1e-12)[None, :]
    obs = ~clipped

    def parts(theta):
        logn, rs = theta[0], theta[1:]
        n = np.exp(logn)
        f = cb ** n
        mu = base + L * rs[None, :] * f[:, None]
        dmu_rs = L * f[:, None]                        # d mu_c / d Rs_c
        dmu_logn = L * rs[None, :] * (f * cl * n)[:, None]
        return mu, dmu_rs, dmu_logn

    def nll(theta):
        mu, dmu_rs, dmu_logn = parts(theta)
        z = (I - mu) / sig
        t = (mu - I) / sig
        lp = log_ndtr(t)
        val = 0.5 * float(np.sum(np.where(obs, z * z, 0.0))) - float(np.sum(np.where(clipped, lp, 0.0)))
        lam = np.exp(-0.5 * t * t - 0.5 * np.log(2 * np.pi) - lp)       # phi(t) / Phi(t)
        dval_dmu = np.where(obs, -z / sig, -lam / sig)
        g = np.empty(4)
        g[0] = float(np.sum(dval_dmu * dmu_logn))
        g[1:] = np.sum(dval_dmu * dmu_rs, axis=0)
        return val, g

    x0 = np.concatenate([[np.log(max(float(start_n), N_RANGE[0]))], np.maximum(np.asarray(start_rs, float), 1e-6)])
    bounds = [(np.log(N_RANGE[0]), np.log(N_RANGE[1]))] + [(0.0, None)] * 3
    opt = minimize(nll, x0, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 500, "ftol": 1e-12})
    theta = opt.x
    n = float(np.exp(theta[0]))
    rs = theta[1:].copy()
    mu, dmu_rs, dmu_logn = parts(theta)
    t = (mu - I) / sig
    lp = log_ndtr(t)
    lam = np.exp(-0.5 * t * t - 0.5 * np.log(2 * np.pi) - lp)
    wt = np.where(obs, 1.0, lam * (lam + t)) / (sig * sig)
    # information of (Rs_r, Rs_g, Rs_b, n): d mu / d n = d mu / d log n / n
    dmu_n = dmu_logn / n
    info = np.zeros((4, 4))
    for ch in range(3):
        a, b = dmu_rs[:, ch], dmu_n[:, ch]
        w = wt[:, ch]
        info[ch, ch] += float(np.sum(w * a * a))
        info[ch, 3] += float(np.sum(w * a * b))
        info[3, ch] = info[ch, 3]
        info[3, 3] += float(np.sum(w * b * b))
    z = (I - mu) / sig
    m_obs = int(obs.sum())
    chi2 = float(np.sum(np.where(obs, z * z, 0.0))) / max(m_obs - 4, 1)
    try:
        cov = np.linalg.inv(info) * max(1.0, chi2)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(4, np.inf)
    s = (I - base) / L
    res = np.where(obs, s - rs[None, :] * (cb ** n)[:, None], np.nan)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nanmean(res ** 2, axis=0))
    return n, rs, float(sd[3]), sd[:3], np.nan_to_num(rms)


#: n (and Rs) are undetermined when the relative 1-sigma uncertainty of n, or of Rs in any channel, exceeds this.
MAX_LOBE_RELATIVE_SIGMA = 0.10


class LobeUndetermined(FitError):
    """The region's highlight does not determine Rs and n (out of view, too faint, clipped).

    :func:`fit_prepared` catches it, fits Rd alone and reports Rs and n as
    undetermined with this message as the reason.
    """


def _check_lobe(n: float, n_sigma: float, rs, rs_sigma, used: int, saturated: int, beta_t: float) -> None:
    """Refuse a lobe the highlight cannot determine (n at the search bounds, or n or Rs too uncertain)."""
    at_bound = n <= 1.02 * N_RANGE[0] or n >= 0.98 * N_RANGE[1]
    rel = n_sigma / n if np.isfinite(n_sigma) and n > 0 else np.inf
    rs, rs_sigma = np.asarray(rs, float), np.asarray(rs_sigma, float)
    rel_rs = float(np.max(np.where(rs > 0, rs_sigma / np.maximum(rs, 1e-300), np.inf)))
    if at_bound or not rel <= MAX_LOBE_RELATIVE_SIGMA or not rel_rs <= MAX_LOBE_RELATIVE_SIGMA:
        why = (f"n reached the end of its search range {N_RANGE[0]:g}-{N_RANGE[1]:g}" if at_bound
               else f"n = {n:.0f} +- {n_sigma:.0f} ({100 * rel:.0f} %), Rs known to {100 * rel_rs:.0f} %")
        raise LobeUndetermined(
            f"the highlight does not determine the sharpness n and Rs ({why}, from {used} unsaturated highlight pixels, "
            f"{saturated} saturated): the highlight is too small, too faint or clipped for this region; scan "
            "closer or at a higher resolution so that the highlight covers more pixels, lower the exposure if it "
            f"is clipped, or adjust --beta-threshold (now {beta_t:g} deg) to the size of the highlight")


# --------------------------------------------------------------------------- the fit
def fit_prepared(prep: PreparedRegion, settings: Optional[FitSettings] = None, cancel=None,
                 lobe_start: Optional[tuple] = None) -> ReflectanceFit:
    """Classify, detect interreflection and fit Rd, n, Rs on a prepared region.

    A region whose highlight does not determine the lobe (none in view, too
    few or only saturated highlight pixels, n or Rs too uncertain) is not
    refused: Rd is fitted from its diffuse-only pixels (beta > beta_t, no lobe
    tail subtracted: none is known), Rs and n are recorded as 0 and 1 (no lobe
    rendered) with NaN uncertainties, and ``ReflectanceFit.undetermined`` holds
    the reason (``"undetermined"`` in the material document).

    ``lobe_start`` (Rs, n), optional: the lobe whose tail the default estimator subtracts
    in its first round (a refit of a slightly changed region, e.g. the uncertainty
    budget's, converges in two rounds instead of up to six).

    Raises
    ------
    FitError
        Bad settings, too few diffuse pixels.
    """
    st = settings or FitSettings()
    try:
        return _fit_prepared(prep, st, cancel, lobe_start=lobe_start)
    except LobeUndetermined as exc:
        if not st.highlight:
            raise
        fit = _fit_prepared(prep, st, cancel, lobe=False)
        fit.undetermined = {"parameters": ["Rs", "n"], "reason": str(exc)}
        fit.Rs_sigma = np.full(3, np.nan)
        fit.n_sigma = float("nan")
        _note_lobe_tail(prep, fit)
        return fit


def _note_lobe_tail(prep: PreparedRegion, fit: ReflectanceFit) -> None:
    """With the lobe undetermined, test the diffuse-only pixels for a lobe's tail (it would bias Rd high).

    The test of :func:`~reflectlab.core.method.light_color.detect_plate_lobe` on
    I / (L Rd): an excess rising toward beta = 0 above the cosine curve.  When
    one is found, its median share of the signal over the pixels used is added
    to Rd's uncertainty (in quadrature, type B) and the reason says so.
    """
    from .light_color import detect_plate_lobe

    kept = fit.pixels.cls == DIFFUSE
    if kept.sum() < 20:
        return
    y = prep.intensity[kept] / prep.L[kept] / np.maximum(np.asarray(fit.Rd), 1e-12)
    lobe = detect_plate_lobe(prep.r_mm[kept], prep.cos_alpha[kept], prep.cos_beta[kept], y)
    fit.undetermined["lobe_tail"] = lobe.to_dict()
    if lobe.detected:
        share = float(np.median(lobe.share))
        fit.undetermined["lobe_tail_Rd_sigma"] = (share * np.asarray(fit.Rd, float)).tolist()
        fit.Rd_sigma = np.hypot(np.asarray(fit.Rd_sigma, float), share * np.asarray(fit.Rd, float))
        fit.undetermined["reason"] += (
            f"; the diffuse-only pixels show a lobe's tail (up to {100 * lobe.peak_share:.1f} % of the signal, "
            f"median {100 * share:.2f} %, best cos^{lobe.n:.0f}): Rd may be high by about that much, which its "
            "uncertainty now includes")


def _checked_beta_threshold(st: FitSettings) -> float:
    """The settings' beta threshold (degrees) after checking the estimator, the saturated treatment and it."""
    if st.estimator not in ESTIMATORS:
        raise FitError(f"unknown estimator {st.estimator!r}: choose one of {', '.join(ESTIMATORS)}")
    if st.saturated not in SATURATED_TREATMENTS:
        raise FitError(f"unknown treatment of saturated pixels {st.saturated!r}: choose one of "
                       f"{', '.join(SATURATED_TREATMENTS)}")
    beta_t = st.beta_threshold_deg
    try:
        beta_t = float(beta_t)
    except (TypeError, ValueError):
        raise FitError(f"the beta threshold must be a number of degrees, got {beta_t!r}") from None
    if not np.isfinite(beta_t) or not (0.0 < beta_t < 90.0):
        raise FitError(f"the beta threshold must be between 0 and 90 degrees (exclusive), got {beta_t:g}: "
                       "choose it from the size of the highlight (the paper uses 20)")
    return beta_t


def _initial_classes(prep: PreparedRegion, st: FitSettings, beta_t: float):
    """(class per pixel, highlight side, diffuse-only side, unsaturated diffuse-only candidates) before detection.

    Raises FitError when fewer than ``st.min_diffuse`` candidates are left.
    """
    cls = base_classes(prep, beta_t, st.min_cos_alpha, st.min_cos_view)
    if not st.highlight:
        cls[cls == HIGHLIGHT] = DIFFUSE      # a matte region: no pixel holds highlight
    usable = cls != UNUSABLE
    if not st.highlight:
        high_all = np.zeros(prep.size, dtype=bool)
        diff_all = usable.copy()
    else:
        high_all = usable & (prep.cos_beta >= np.cos(np.radians(beta_t)))
        diff_all = usable & ~high_all
    cand = cls == DIFFUSE
    if cand.sum() < st.min_diffuse:
        raise FitError(
            f"only {int(cand.sum())} unsaturated diffuse-only pixels (beta > {beta_t:g} deg) in the region of "
            f"{prep.size} pixels ({int((cls == UNUSABLE).sum())} unusable, {int(high_all.sum())} highlight, "
            f"{int((cls == SATURATED).sum())} saturated); at least {st.min_diffuse} are needed: "
            "enlarge the region beyond the highlight, or lower --beta-threshold")
    return cls, high_all, diff_all, cand


def _paper_lobe(s: np.ndarray, cbh: np.ndarray, s_sigma_row: np.ndarray, y: np.ndarray, y_model: np.ndarray,
                excess_flagged: np.ndarray):
    """The paper's lobe (eqs. 3-5, binned) on the highlight pixels, with the spreads that stand for its sigmas.

    ``s``: (K, 3) I_s / L of the highlight pixels, ``cbh`` their cos(beta), ``s_sigma_row`` (K, 3) or (3,)
    the noise of ``s``; ``y`` and ``y_model``: I / L and Rd cos(alpha) of the kept diffuse-only pixels;
    ``excess_flagged``: I / L - Rd cos(alpha) of the flagged ones.  Returns (n, Rs, n_sigma, Rs_sigma,
    RMS per channel of the highlight residual, the estimator's bin information).  Raises
    LobeUndetermined when fewer than 3 bins stand above the noise.
    """
    s_sig = np.broadcast_to(s_sigma_row, s.shape)
    cos_rms_k = np.sqrt(np.mean((y - y_model) ** 2, axis=0))
    floor = paper_highlight_floor(excess_flagged, cos_rms_k)
    n, rs, paper_info = paper_highlight_binned(s, cbh, s_sig, floor=floor)
    if not np.isfinite(n):
        raise LobeUndetermined(
            f"the paper's estimator finds fewer than 3 beta bins whose highlight stands above the noise and "
            f"above {floor:.3g} (I_s/L summed over channels), the level at which the diffuse part eq. (3) "
            f"subtracts is uncertain (3x the cosine fit's RMS, or the interreflection detection flagged); "
            f"{paper_info['pixels_binned']} of {s.shape[0]} highlight pixels binned: n and Rs cannot be "
            "read from the fall-off; turn interreflection detection on, include more of the highlight, or "
            "use the default estimator")
    f = np.clip(cbh, 0, 1) ** n
    resid = s - rs * f[:, None]
    # n has no error model in the paper: its split-half spread stands for it; Rs's from the bins' spread
    bin_of = paper_bins(np.degrees(np.arccos(np.clip(cbh, -1, 1))), s, s_sig, floor)
    terms = []
    for k in range(paper_info["bins"]):
        m = bin_of == k
        terms.append(s[m].mean(axis=0) / max(float(f[m].mean()), 1e-300))
    terms = np.array(terms)
    rs_sigma = terms.std(axis=0, ddof=1) / np.sqrt(terms.shape[0])
    ns = paper_info.get("n_split_half") or []
    n_sigma = float(abs(ns[0] - ns[1]) / 2) if len(ns) == 2 and np.all(np.isfinite(ns)) else float("nan")
    hl_rms = np.sqrt(np.mean(resid ** 2, axis=0))
    return n, rs, n_sigma, rs_sigma, hl_rms, paper_info


def _class_map_and_pixels(prep: PreparedRegion, cls: np.ndarray, hl: np.ndarray, s: np.ndarray):
    """(class map (H, W) uint8, PixelTable of the plots) of a fit's classes; ``s``: I_s / L of the ``hl`` pixels."""
    h, w = prep.shape
    cmap = np.zeros((h, w), dtype=np.uint8)
    cmap[prep.v, prep.u] = cls
    is_l = np.full((prep.size, 3), np.nan)
    is_l[hl] = s
    with np.errstate(invalid="ignore", divide="ignore"):
        i_over_l = prep.intensity / prep.L
    return cmap, PixelTable(prep.v, prep.u, cls, prep.cos_alpha, prep.beta_deg, prep.r_mm, i_over_l, is_l)


def _fit_prepared(prep: PreparedRegion, st: FitSettings, cancel=None, lobe: bool = True,
                  lobe_start: Optional[tuple] = None) -> ReflectanceFit:
    """:func:`fit_prepared`; ``lobe`` False: Rd only, highlight pixels kept out (the lobe undetermined).

    The steps: the settings checked (:func:`_checked_beta_threshold`), the pixels classified
    (:func:`_initial_classes`), then rounds of interreflection detection, Rd on the kept diffuse-only
    pixels and the lobe on the highlight (:func:`joint_highlight`, or the paper's estimator,
    :func:`_paper_lobe`), the lobe's tail subtracted from the diffuse-only side until it settles;
    the result with its class map and plot arrays (:func:`_class_map_and_pixels`).
    """
    beta_t = _checked_beta_threshold(st)
    cls, high_all, diff_all, cand = _initial_classes(prep, st, beta_t)
    check(cancel)
    n_region = prep.size
    cand0 = cand.copy()
    diff0 = diff_all.copy()
    cls0 = cls.copy()
    lobe_tail = np.zeros((prep.size, 3))
    has_tail = False
    paper_info = None
    # the lobe's tail matters on the diffuse-only candidates only: it is formed there
    ic0 = np.nonzero(cand0)[0]
    L_c0, ca_c0 = prep.L[ic0], prep.cos_alpha[ic0]
    cb_c0 = np.clip(prep.cos_beta[ic0], 0, 1)

    def tail_on_candidates(rs_, n_):
        return L_c0 * rs_ * (cb_c0 ** n_)[:, None]

    if lobe_start is not None and st.estimator == "default" and st.highlight and lobe:
        rs0, n0 = np.asarray(lobe_start[0], float), float(lobe_start[1])
        t0 = tail_on_candidates(rs0, n0)
        rd0 = wls_rd(prep.intensity[ic0], L_c0, ca_c0)
        if not np.all(t0 <= 0.5e-3 * np.maximum(rd0 * (L_c0 * ca_c0[:, None]), 1e-300)):
            # (else a sharp lobe whose tail is far below the diffuse signal -- half the first round's
            # rule below, with Rd from all candidates: the cold start's single round gives the same
            # fit and checks the tail of its own lobe, where a warm start takes a second round to
            # confirm it)
            lobe_tail[ic0] = t0
            has_tail = bool(t0.any())
    rounds = 6 if st.estimator == "default" and lobe else 1
    prev = None
    n_hint = float(lobe_start[1]) if lobe_start is not None else None
    censored = 0
    for rnd in range(rounds):
        cls = cls0.copy()
        cand = cand0.copy()
        diff_all = diff0.copy()
        # The default estimator models eq. (1) whole: the specular lobe's tail, which a broad lobe
        # (small n) leaves on the diffuse-only side of beta_t, is subtracted there before the cosine
        # curve is examined (it would otherwise bias Rd high and be flagged as interreflection).
        pd = prep if not has_tail else replace(prep, intensity=prep.intensity - lobe_tail)
        flagged = np.zeros(prep.size, dtype=bool)
        dark = np.zeros(prep.size, dtype=bool)
        det = detect_interreflection(pd, cand, st.tolerance_sigma,
                                     st.scales_px if st.interreflection_detection else (),
                                     min_relative_excess=st.min_relative_excess, cancel=cancel)
        dark[np.nonzero(cand)[0][det.dark]] = True
        sigma = det.sigma
        if st.interreflection_detection:
            flagged[np.nonzero(cand)[0][det.flagged]] = True
        cls[dark] = UNUSABLE
        cand = cand & ~dark
        diff_all &= ~dark
        kept = cand & ~flagged
        if kept.sum() < st.min_diffuse:
            raise FitError(
                f"interreflection detection flagged {int(flagged.sum())} of {int(cand.sum())} diffuse-only "
                f"pixels, leaving {int(kept.sum())} (at least {st.min_diffuse} needed): interreflection affects "
                "nearly the whole region; select a part of the object farther from its neighbours, or move the "
                "neighbouring object")
        cls[flagged] = INTERREFLECTION
        I, L, ca = pd.intensity[kept], prep.L[kept], prep.cos_alpha[kept]
        if st.estimator == "paper":
            rd = paper_rd(I, L, ca)
            ratio = I / (L * ca[:, None])
            rd_sigma = ratio.std(axis=0, ddof=1) / np.sqrt(ratio.shape[0])
        else:
            rd = wls_rd(I, L, ca)
            a = L * ca[:, None]
            e = I - rd * a
            # residual variance never below the sensor noise the detection measured (chi-square >= 1)
            var = np.maximum((e * e).sum(axis=0) / max(I.shape[0] - 1, 1),
                             np.where(np.isfinite(det.sigma), det.sigma, 0.0) ** 2)
            rd_sigma = np.sqrt(var / np.maximum((a * a).sum(axis=0), 1e-300))
        if not np.all(np.isfinite(sigma)):
            sigma = np.sqrt(np.mean(((I - rd * L * ca[:, None]) ** 2), axis=0))
        if not st.highlight or not lobe:
            hl = np.zeros(prep.size, dtype=bool)
            n_high_sat, s = int((high_all & prep.saturated).sum()), np.zeros((0, 3))
            n, rs, n_sigma, rs_sigma, hl_rms = 1.0, np.zeros(3), float("nan"), np.zeros(3), np.zeros(3)
            break

        # highlight: I = L (Rd cos a + Rs cos^n b) is never below the diffuse part, so a pixel far
        # below it (z < -6) misses light the model does not know about (a shadow the mesh missed).
        hl = cls == HIGHLIGHT
        z_h = (prep.intensity[hl] - prep.L[hl] * rd * prep.cos_alpha[hl][:, None]) / np.maximum(sigma,
                                                                                                prep.noise_floor)
        dark_h = np.zeros(prep.size, dtype=bool)
        dark_h[np.nonzero(hl)[0][(z_h < -6.0).any(axis=1)]] = True
        cls[dark_h] = UNUSABLE
        high_all &= ~dark_h
        dark |= dark_h
        hl = cls == HIGHLIGHT
        n_high_sat = int((high_all & prep.saturated).sum())
        if hl.sum() == 0:
            if high_all.sum() == 0:
                raise LobeUndetermined(
                    f"the region shows no highlight (no usable pixel with beta <= {beta_t:g} deg): n and Rs cannot "
                    "be fitted; include the highlight in the region (or raise --beta-threshold)")
            raise LobeUndetermined(
                f"all {n_high_sat} highlight pixels of the region are saturated: n and Rs cannot be fitted; "
                "lower the exposure (or the lamp power) and rescan, so that the highlight is not clipped")
        Ih, Lh, cah, cbh = prep.intensity[hl], prep.L[hl], prep.cos_alpha[hl], prep.cos_beta[hl]
        s = (Ih - Lh * rd * cah[:, None]) / Lh
        if hl.sum() < st.min_highlight or not (s.sum(axis=1) > 0).any():
            raise LobeUndetermined(
                f"only {int(hl.sum())} unsaturated highlight pixels ({n_high_sat} saturated); at least "
                f"{st.min_highlight} with a visible highlight are needed to fit n and Rs: lower the exposure so "
                "that the highlight is not clipped, or include more of the highlight in the region")
        check(cancel)
        if st.estimator == "paper":
            excess = prep.intensity[flagged] / prep.L[flagged] - rd * prep.cos_alpha[flagged][:, None]
            n, rs, n_sigma, rs_sigma, hl_rms, paper_info = _paper_lobe(
                s, cbh, np.maximum(sigma, prep.noise_floor) / Lh, I / L, rd * ca[:, None], excess)
            break
        # Rd from the diffuse-only pixels (lobe tail removed), then the joint fit of Rs and n on the
        # highlight pixels; alternate until the tail, the flags and n settle.
        n, rs, n_sigma, rs_sigma, hl_rms = joint_highlight(s, Lh, cbh, noise_sigma=sigma, n_start=n_hint)
        censored = 0
        cen_px = high_all & prep.saturated & (cls == SATURATED)
        if st.saturated == "censored" and cen_px.any():
            # the saturated highlight pixels enter as censored observations: each clipped channel's
            # truth is at least its clip level, the other channels are measured as usual
            both = hl | cen_px
            clipped = (prep.clipped[both] if prep.clipped is not None
                       else np.repeat(prep.saturated[both][:, None], 3, axis=1))
            base = prep.L[both] * rd * prep.cos_alpha[both][:, None]
            n, rs, n_sigma, rs_sigma, hl_rms = censored_highlight(
                prep.intensity[both], base, prep.L[both], prep.cos_beta[both], clipped,
                np.maximum(np.where(np.isfinite(sigma), sigma, prep.noise_floor), prep.noise_floor), n, rs)
            censored = int(clipped.sum())
        n_hint = n           # a later round's lobe is close to this one's
        tail = tail_on_candidates(rs, n)
        diffuse = L_c0 * rd * ca_c0[:, None]
        if not has_tail and np.all(tail <= 1e-3 * np.maximum(diffuse, 1e-300)):
            # The tail is below 0.1 % of the diffuse signal on every diffuse-only pixel (a sharp
            # lobe): subtracting it would change nothing measurable, so no second round is needed.
            break
        lobe_tail = np.zeros((prep.size, 3))
        lobe_tail[ic0] = tail
        has_tail = bool(tail.any())
        state = (flagged.copy(), dark.copy(), n)
        if prev is not None and np.array_equal(prev[0], state[0]) and np.array_equal(prev[1], state[1]) \
                and abs(prev[2] / n - 1) < 1e-4:
            break
        prev = state
    I, L, ca = prep.intensity[kept] - lobe_tail[kept], prep.L[kept], prep.cos_alpha[kept]
    y = I / L
    cos_rms = np.sqrt(np.mean((y - rd * ca[:, None]) ** 2, axis=0))
    # the lobe's share of the signal at beta_t, where the separation puts the diffuse-only pixels
    ca_t = _median(prep.cos_alpha[kept])       # np.median's value, from one partition
    tail_share = np.asarray(rs) * np.cos(np.radians(beta_t)) ** n / np.maximum(np.asarray(rd) * ca_t, 1e-300)

    if st.estimator == "default" and st.highlight and lobe:
        # The paper's estimator has no error model for n; it is returned as the paper defines it
        # (``n_at_search_bound`` in the residuals tells when eq. (5) ran to the end of its range).
        _check_lobe(n, n_sigma, rs, rs_sigma, int(hl.sum()), n_high_sat, beta_t)

    cmap, pixels = _class_map_and_pixels(prep, cls, hl, s)
    used = kept | hl
    counts = {
        "region": int(n_region),
        "unusable": int((cls == UNUSABLE).sum()),
        "diffuse_only": int(diff_all.sum()),
        "highlight": int(high_all.sum()),
        "interreflection": int(flagged.sum()),
        "saturated": int((cls == SATURATED).sum()),
        "below_curve": int(dark.sum()),
        "diffuse_used": int(kept.sum()),
        "highlight_used": int(hl.sum()),
    }
    residuals = {"cosine_fit_rms": cos_rms, "cosine_fit_rms_relative": cos_rms / np.maximum(np.abs(rd), 1e-300),
                 "highlight_fit_rms": hl_rms, "noise_sigma": sigma, "lobe_share_at_beta_t": tail_share,
                 "n_at_search_bound": bool(n <= 1.02 * N_RANGE[0] or n >= 0.98 * N_RANGE[1])}
    if paper_info is not None:
        residuals["paper_bins"] = paper_info
    if censored:
        residuals["censored_channels"] = int(censored)   # saturated highlight channels fitted as censored
    return ReflectanceFit(rd, rs, float(n), rd_sigma, np.asarray(rs_sigma), float(n_sigma), counts, residuals, st,
                          cmap, pixels, np.array([prep.r_mm[used].min(), prep.r_mm[used].max()]), prep.scan_id,
                          None)


def fit_reflectance(scan: Scan, region: np.ndarray, light: Light, settings: Optional[FitSettings] = None,
                    progress=None, cancel=None, prepared: Optional[PreparedRegion] = None,
                    budget: bool = True) -> ReflectanceFit:
    """Fit Rd, Rs, n of a region of uniform reflectance (METHOD §5).

    Parameters
    ----------
    scan : Scan
    region : (H, W) bool
    light : Light, with attenuation (``reflectlab light-color``)
    settings : FitSettings, optional
    prepared : PreparedRegion, optional
        A :func:`prepare_region` result for this scan, region and light, to skip
        the geometry (a GUI refitting with another threshold).
    budget : bool
        Measure the uncertainty budget (:mod:`reflectlab.core.method.fit_budget`: the normals'
        bootstrap, the light position and attenuation propagated, the detection
        tolerance; about 20 refits of the prepared region) and make the sigmas its
        combined 1-sigma.  False leaves the statistical term only.

    Raises
    ------
    FitError, FormatError
        With what to do (see the messages).
    """
    att = light.require_attenuation()
    if prepared is None:
        prepared = prepare_region(scan, region, light.position_mm, att, progress=sub_progress(progress, 0.0, 0.8),
                                  cancel=cancel)
    report(progress, 0.82 if budget else 0.85, "fitting")
    st = settings or FitSettings()
    fit = fit_prepared(prepared, st, cancel=cancel)
    fit.light_position_mm = np.asarray(light.position_mm, dtype=float)
    if budget:
        measure_budget(fit, scan, region, prepared, light, st, progress=sub_progress(progress, 0.84, 1.0),
                       cancel=cancel)
    report(progress, 1.0, "fitted")
    return fit


def measure_budget(fit: ReflectanceFit, scan: Scan, region: np.ndarray, prepared: PreparedRegion, light: Light,
                   settings: FitSettings, progress=None, cancel=None) -> None:
    """Measure the uncertainty budget of a detection-only ``fit`` and attach it (in place).

    The budget of :mod:`reflectlab.core.method.fit_budget` (the normals' bootstrap, the light
    position and attenuation propagated, the detection tolerance); the fit's sigmas become
    its combined 1-sigma and its corrections are added to the values.  A fit whose lobe is
    undetermined keeps Rd's budget only (with the lobe tail's type-B term).  Used by
    :func:`fit_reflectance` and by the multi-region fit (:func:`reflectlab.core.method.compensation.fit_regions`).
    """
    from .fit_budget import reflectance_budget

    tail = (fit.undetermined or {}).get("lobe_tail_Rd_sigma")
    if tail is not None:
        # the budget's statistical term is the fit's own; the tail enters as its own (type B) source
        fit.Rd_sigma = np.sqrt(np.maximum(np.asarray(fit.Rd_sigma, float) ** 2 - np.asarray(tail) ** 2, 0.0))
    bud = reflectance_budget(fit, scan, region, prepared, light, settings, fit_prepared, progress=progress,
                             cancel=cancel)
    if fit.undetermined is not None:
        # Rs and n were not measured: no budget for them; the lobe tail's type-B term stays in Rd's
        for name in ("Rs", "n"):
            bud.parameters.pop(name, None)
            bud.corrections.pop(name, None)
        if tail is not None and "Rd" in bud:
            bud.add("Rd", "lobe tail (lobe undetermined)", np.asarray(tail, float), "B",
                    "median share of a lobe's tail found on the diffuse-only pixels, times Rd")
    fit.apply_budget(bud)
    if fit.undetermined is not None:
        fit.Rs_sigma, fit.n_sigma = np.full(3, np.nan), float("nan")
