"""Reflectance parameters Rd, Rs, n of a uniform region (METHOD §5).

Pipeline: :func:`~reflectlab.core.separation.prepare_region` (normals, angles,
L(r), shadows) -> classes by beta_t -> interreflection detection on the
unsaturated diffuse-only pixels (rule in :mod:`reflectlab.core.separation`)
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
    ``MAX_LOBE_RELATIVE_SIGMA`` (10 %).  (:func:`joint_fit`, all of eq. (1) over
    both classes at once, is kept as a tool; on scenes with interreflection its
    free Rd trades against the lobe, so the fit does not use it.)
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
                  "scales_px": [8], "min_cos_alpha": 0.15, "min_cos_view": 0.6},
     "r_range_mm": [a, b], "scan_id": "...", "light_position_mm": [x, y, z],
     "class_map": "material.classes.png",   # uint8 codes, see separation.py
     "class_codes": {"0": "outside", "1": "diffuse_only", ...}}
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional, Union

import numpy as np
from scipy.optimize import minimize_scalar

from .errors import FitError, FormatError
from .imageio import write_png
from .light_model import Light
from .material import Material
from .progress import check, report, sub_progress
from .scan import Scan
from .uncertainty import UncertaintyBudget
from .separation import (CLASS_NAMES, DIFFUSE, HIGHLIGHT, INTERREFLECTION, OUTSIDE, SATURATED, UNUSABLE,
                         PreparedRegion, base_classes, detect_interreflection, prepare_region, wls_rd)

PathLike = Union[str, os.PathLike]
ESTIMATORS = ("default", "paper")
N_RANGE = (1.0, 2000.0)


@dataclass
class FitSettings:
    """Settings of a reflectance fit (all recorded in the result).

    Attributes
    ----------
    beta_threshold_deg : float, beta_t of the separation (0 < beta_t < 90).
    estimator : "default" or "paper".
    interreflection_detection : bool
    tolerance_sigma : float, k of the k-sigma detection rule.
    scales_px : window radii of the spatial detection test.
    min_cos_alpha, min_cos_view : grazing limits (pixels beyond are unusable).
    min_diffuse, min_highlight : fewest pixels the fit accepts.
    highlight : bool, fit n and Rs from the highlight (default).  False takes the
        region as matte (Rs = 0, n = 1 recorded, n_sigma NaN): every usable pixel
        is diffuse-only whatever its beta, for regions that show no highlight.
    min_relative_excess : the spatial detection test's model tolerance (0.5 %, see
        :func:`~reflectlab.core.separation.detect_interreflection`).
    """

    beta_threshold_deg: float = 20.0
    estimator: str = "default"
    interreflection_detection: bool = True
    tolerance_sigma: float = 3.0
    scales_px: tuple = (8,)
    min_cos_alpha: float = 0.15
    min_cos_view: float = 0.6
    min_diffuse: int = 30
    min_highlight: int = 10
    highlight: bool = True
    min_relative_excess: float = 0.005

    def to_dict(self) -> dict:
        d = {"beta_threshold_deg": float(self.beta_threshold_deg), "estimator": self.estimator,
             "interreflection_detection": bool(self.interreflection_detection),
             "tolerance_sigma": float(self.tolerance_sigma), "scales_px": [int(s) for s in self.scales_px],
             "min_cos_alpha": float(self.min_cos_alpha), "min_cos_view": float(self.min_cos_view)}
        if not self.highlight:
            d["highlight"] = False       # only recorded when off: documents of highlight fits are unchanged
        if self.min_relative_excess != 0.005:
            d["min_relative_excess"] = float(self.min_relative_excess)
        return d


@dataclass
class PixelTable:
    """Per-pixel values of the region for plots (flat arrays over the region's pixels).

    v, u : pixel row/column; cls : class code; cos_alpha, beta_deg, r_mm : geometry;
    I_over_L : (N, 3) I / L(r); Is_over_L : (N, 3) I_s / L(r) on highlight pixels (NaN elsewhere).
    """

    v: np.ndarray
    u: np.ndarray
    cls: np.ndarray
    cos_alpha: np.ndarray
    beta_deg: np.ndarray
    r_mm: np.ndarray
    I_over_L: np.ndarray
    Is_over_L: np.ndarray


@dataclass
class ReflectanceFit:
    """The result of a reflectance fit (see the module docstring for the counts).

    Attributes
    ----------
    Rd, Rs : (3,) ; n : float
    Rd_sigma, Rs_sigma : (3,) ; n_sigma : float  (1-sigma: the statistical term; once
        :func:`fit_reflectance` has measured the budget, the combined 1-sigma)
    budget : UncertaintyBudget or None, per source (``docs/uncertainty.md``)
    counts : dict
    residuals : dict
    settings : FitSettings
    class_map : (H, W) uint8
    pixels : PixelTable
    r_range_mm : (2,) r of the used pixels
    scan_id : str
    light_position_mm : (3,)
    """

    Rd: np.ndarray
    Rs: np.ndarray
    n: float
    Rd_sigma: np.ndarray
    Rs_sigma: np.ndarray
    n_sigma: float
    counts: dict
    residuals: dict
    settings: FitSettings
    class_map: np.ndarray = field(repr=False)
    pixels: PixelTable = field(repr=False)
    r_range_mm: np.ndarray = None
    scan_id: str = ""
    light_position_mm: np.ndarray = None
    budget: Optional[UncertaintyBudget] = field(default=None, repr=False)

    def apply_budget(self, budget: UncertaintyBudget) -> None:
        """Attach ``budget``: its corrections are added to the values (``budget.corrections``, e.g. the
        normals' errors-in-variables bias) and the sigmas become its combined 1-sigma (where it
        determines them)."""
        self.budget = budget
        for name, attr in (("Rd", "Rd"), ("Rs", "Rs"), ("n", "n")):
            for amount in budget.corrections.get(name, {}).values():
                val = np.asarray(getattr(self, attr), float) + amount
                setattr(self, attr, float(val) if name == "n" else val)
        for name, attr in (("Rd", "Rd_sigma"), ("Rs", "Rs_sigma"), ("n", "n_sigma")):
            if name in budget:
                comb = budget.combined(name)
                old = np.asarray(getattr(self, attr), float)
                new = np.where(np.isfinite(comb), comb, old)
                setattr(self, attr, float(new) if np.ndim(old) == 0 else new)

    def to_dict(self) -> dict:
        doc = self._to_dict()
        if self.budget is not None:
            doc["uncertainty_budget"] = self.budget.to_dict(values={"Rd": self.Rd, "Rs": self.Rs, "n": self.n})
        return doc

    def _to_dict(self) -> dict:
        return {
            "Rd": np.asarray(self.Rd).tolist(), "Rs": np.asarray(self.Rs).tolist(), "n": float(self.n),
            "uncertainty": {"Rd": np.asarray(self.Rd_sigma).tolist(), "Rs": np.asarray(self.Rs_sigma).tolist(),
                            "n": float(self.n_sigma)},
            "counts": dict(self.counts),
            "residuals": {k: np.asarray(v).tolist() for k, v in self.residuals.items()},
            "settings": self.settings.to_dict(),
            "r_range_mm": np.asarray(self.r_range_mm).tolist() if self.r_range_mm is not None else None,
            "scan_id": self.scan_id,
            "light_position_mm": (np.asarray(self.light_position_mm).tolist()
                                  if self.light_position_mm is not None else None),
            "class_codes": {str(k): v for k, v in CLASS_NAMES.items()},
        }

    def material(self, name: str = "") -> Material:
        """The fit as a :class:`Material` whose document holds the fit details."""
        return Material(self.Rd, self.Rs, self.n, name, self.to_dict())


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


def _profiles(logn: np.ndarray, cl: np.ndarray, A: np.ndarray, B: np.ndarray, c0: np.ndarray):
    """Profiled SSE and Rs for each log n: Rs_k = sum(A f)/sum(B f^2), A = L^2 s, B = L^2."""
    F = np.exp(np.exp(np.asarray(logn, dtype=np.float64))[:, None] * cl[None, :])
    num = F @ A
    den = np.maximum((F * F) @ B, 1e-300)
    sse = c0.sum() - (num * num / den).sum(axis=1)
    return sse, num / den


def joint_highlight(s: np.ndarray, L: np.ndarray, cos_beta: np.ndarray, noise_sigma=None):
    """Least-squares Rs (per channel) and n of I_s = L Rs cos^n beta.

    Residuals in intensity units (constant sensor noise), i.e. ``(s - Rs f) L``
    with ``f = cos^n beta``; given n the fit is linear in Rs, so the residual is
    profiled over log n (grid, then bounded refinement).
    ``noise_sigma`` (3,), intensity units: the residual variance is never taken
    below its mean square (the covariance scaled by max(1, reduced chi-square)).
    Returns (n, Rs, n_sigma, Rs_sigma, rms per channel of s).
    """
    cb = np.clip(cos_beta, 1e-12, 1.0)
    cl = np.log(cb)
    B = L * L
    A = B * s
    c0 = (A * s).sum(axis=0)
    grid = np.linspace(np.log(N_RANGE[0]), np.log(N_RANGE[1]), 60)
    vals, _ = _profiles(grid, cl, A, B, c0)
    j = int(np.argmin(vals))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, grid.size - 1)]
    opt = minimize_scalar(lambda g: float(_profiles([g], cl, A, B, c0)[0][0]), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-5})
    logn = float(opt.x) if opt.fun <= vals[j] else float(grid[j])
    n = float(np.exp(logn))
    sse_arr, rs_arr = _profiles([logn], cl, A, B, c0)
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


def joint_fit(I: np.ndarray, L: np.ndarray, cos_alpha: np.ndarray, cos_beta: np.ndarray):
    """Least-squares Rd, Rs (per channel) and n (one) of eq. (1), I = L (Rd cos a + Rs cos^n b).

    Over diffuse-only and highlight pixels together, residuals in intensity
    (constant sensor noise).  Given n the model is linear in (Rd, Rs) per
    channel (2x2 normal equations), so the residual is profiled over log n
    (grid, then bounded refinement).  Uncertainties from the Gauss-Newton
    covariance of the 7 parameters.  Returns (Rd, Rs, n, Rd_sigma, Rs_sigma, n_sigma).
    """
    cb = np.clip(cos_beta, 1e-12, 1.0)
    cl = np.log(cb)
    a1 = L * cos_alpha[:, None]                    # (M, 3)
    s11 = (a1 * a1).sum(axis=0)
    b1 = (a1 * I).sum(axis=0)
    LL = L * L
    LI = L * I
    c0 = (I * I).sum(axis=0)

    def solve(logn):
        F = np.exp(np.exp(np.atleast_1d(np.asarray(logn, dtype=np.float64)))[:, None] * cl[None, :])  # (G, M)
        s12 = F @ (a1 * L)
        s22 = (F * F) @ LL
        b2 = F @ LI
        det = s11 * s22 - s12 * s12
        det = np.where(np.abs(det) > 1e-300, det, 1e-300)
        rd = (s22 * b1 - s12 * b2) / det
        rs = (s11 * b2 - s12 * b1) / det
        sse = c0 - rd * b1 - rs * b2
        return sse.sum(axis=1), rd, rs

    grid = np.linspace(np.log(N_RANGE[0]), np.log(N_RANGE[1]), 80)
    vals = solve(grid)[0]
    j = int(np.argmin(vals))
    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, grid.size - 1)]
    opt = minimize_scalar(lambda g: float(solve(g)[0][0]), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-6})
    logn = float(opt.x) if opt.fun <= vals[j] else float(grid[j])
    n = float(np.exp(logn))
    sse, rd, rs = solve(logn)
    rd, rs = rd[0], rs[0]
    f = cb ** n
    m = I.shape[0]
    # Gauss-Newton covariance of (Rd_rgb, Rs_rgb, n).
    J = np.zeros((7, 7))
    dn = f * cl
    for ch in range(3):
        cols = {ch: a1[:, ch], 3 + ch: L[:, ch] * f}
        cols[6] = L[:, ch] * rs[ch] * dn
        for i_, ci in cols.items():
            for k_, ck in cols.items():
                J[i_, k_] += (ci * ck).sum()
    s2 = max(float(sse[0]), 0.0) / max(3 * m - 7, 1)
    try:
        sig = np.sqrt(np.maximum(np.diag(np.linalg.inv(J)) * s2, 0.0))
    except np.linalg.LinAlgError:
        sig = np.full(7, np.inf)
    return rd, rs, n, sig[:3], sig[3:6], float(sig[6])


#: n (and Rs) are refused when the relative 1-sigma uncertainty of n, or of Rs in any channel, exceeds this.
MAX_LOBE_RELATIVE_SIGMA = 0.10


def _check_lobe(n: float, n_sigma: float, rs, rs_sigma, used: int, saturated: int, beta_t: float) -> None:
    """Refuse a lobe the highlight cannot determine (n at the search bounds, or n or Rs too uncertain)."""
    at_bound = n <= 1.02 * N_RANGE[0] or n >= 0.98 * N_RANGE[1]
    rel = n_sigma / n if np.isfinite(n_sigma) and n > 0 else np.inf
    rs, rs_sigma = np.asarray(rs, float), np.asarray(rs_sigma, float)
    rel_rs = float(np.max(np.where(rs > 0, rs_sigma / np.maximum(rs, 1e-300), np.inf)))
    if at_bound or not rel <= MAX_LOBE_RELATIVE_SIGMA or not rel_rs <= MAX_LOBE_RELATIVE_SIGMA:
        why = (f"n reached the end of its search range {N_RANGE[0]:g}-{N_RANGE[1]:g}" if at_bound
               else f"n = {n:.0f} +- {n_sigma:.0f} ({100 * rel:.0f} %), Rs known to {100 * rel_rs:.0f} %")
        raise FitError(
            f"the highlight does not determine the sharpness n and Rs ({why}, from {used} unsaturated highlight pixels, "
            f"{saturated} saturated): the highlight is too small, too faint or clipped for this region; scan "
            "closer or at a higher resolution so that the highlight covers more pixels, lower the exposure if it "
            f"is clipped, or adjust --beta-threshold (now {beta_t:g} deg) to the size of the highlight")


# --------------------------------------------------------------------------- the fit
def fit_prepared(prep: PreparedRegion, settings: Optional[FitSettings] = None, cancel=None,
                 lobe_start: Optional[tuple] = None) -> ReflectanceFit:
    """Classify, detect interreflection and fit Rd, n, Rs on a prepared region.

    ``lobe_start`` (Rs, n), optional: the lobe whose tail the default estimator subtracts
    in its first round (a refit of a slightly changed region, e.g. the uncertainty
    budget's, converges in two rounds instead of up to six).

    Raises
    ------
    FitError
        Bad settings, too few diffuse pixels, no usable highlight pixel.
    """
    st = settings or FitSettings()
    if st.estimator not in ESTIMATORS:
        raise FitError(f"unknown estimator {st.estimator!r}: choose one of {', '.join(ESTIMATORS)}")
    beta_t = st.beta_threshold_deg
    try:
        beta_t = float(beta_t)
    except (TypeError, ValueError):
        raise FitError(f"the beta threshold must be a number of degrees, got {beta_t!r}") from None
    if not np.isfinite(beta_t) or not (0.0 < beta_t < 90.0):
        raise FitError(f"the beta threshold must be between 0 and 90 degrees (exclusive), got {beta_t:g}: "
                       "choose it from the size of the highlight (the paper uses 20)")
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
    check(cancel)
    n_region = prep.size
    if cand.sum() < st.min_diffuse:
        raise FitError(
            f"only {int(cand.sum())} unsaturated diffuse-only pixels (beta > {beta_t:g} deg) in the region of "
            f"{n_region} pixels ({int((cls == UNUSABLE).sum())} unusable, {int(high_all.sum())} highlight, "
            f"{int((cls == SATURATED).sum())} saturated); at least {st.min_diffuse} are needed: "
            "enlarge the region beyond the highlight, or lower --beta-threshold")
    cand0 = cand.copy()
    diff0 = diff_all.copy()
    cls0 = cls.copy()
    lobe_tail = np.zeros((prep.size, 3))
    if lobe_start is not None and st.estimator == "default" and st.highlight:
        rs0, n0 = np.asarray(lobe_start[0], float), float(lobe_start[1])
        lobe_tail = np.where(cand0[:, None], prep.L * rs0 * (np.clip(prep.cos_beta, 0, 1) ** n0)[:, None], 0.0)
    rounds = 6 if st.estimator == "default" else 1
    prev = None
    for rnd in range(rounds):
        cls = cls0.copy()
        cand = cand0.copy()
        diff_all = diff0.copy()
        # The default estimator models eq. (1) whole: the specular lobe's tail, which a broad lobe
        # (small n) leaves on the diffuse-only side of beta_t, is subtracted there before the cosine
        # curve is examined (it would otherwise bias Rd high and be flagged as interreflection).
        pd = prep if not lobe_tail.any() else replace(prep, intensity=prep.intensity - lobe_tail)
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
        if not st.highlight:
            hl = np.zeros(prep.size, dtype=bool)
            n_high_sat, s = 0, np.zeros((0, 3))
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
                raise FitError(
                    f"the region shows no highlight (no usable pixel with beta <= {beta_t:g} deg): n and Rs cannot "
                    "be fitted; include the highlight in the region (or raise --beta-threshold)")
            raise FitError(
                f"all {n_high_sat} highlight pixels of the region are saturated: n and Rs cannot be fitted; "
                "lower the exposure (or the lamp power) and rescan, so that the highlight is not clipped")
        Ih, Lh, cah, cbh = prep.intensity[hl], prep.L[hl], prep.cos_alpha[hl], prep.cos_beta[hl]
        s = (Ih - Lh * rd * cah[:, None]) / Lh
        if hl.sum() < st.min_highlight or not (s.sum(axis=1) > 0).any():
            raise FitError(
                f"only {int(hl.sum())} unsaturated highlight pixels ({n_high_sat} saturated); at least "
                f"{st.min_highlight} with a visible highlight are needed to fit n and Rs: lower the exposure so "
                "that the highlight is not clipped, or include more of the highlight in the region")
        check(cancel)
        if st.estimator == "paper":
            n, rs = paper_highlight(s, cbh)
            f = np.clip(cbh, 0, 1) ** n
            resid = s - rs * f[:, None]
            # statistical spread of eq. (6)'s terms; n has no error model in the paper
            terms = s / np.maximum(f, 1e-300)[:, None]
            rs_sigma = (terms.std(axis=0, ddof=1) / np.sqrt(max(terms.shape[0], 1)) if terms.shape[0] > 1
                        else np.full(3, np.nan))
            n_sigma = float("nan")
            hl_rms = np.sqrt(np.mean(resid ** 2, axis=0))
            break
        # Rd from the diffuse-only pixels (lobe tail removed), then the joint fit of Rs and n on the
        # highlight pixels; alternate until the tail, the flags and n settle.
        n, rs, n_sigma, rs_sigma, hl_rms = joint_highlight(s, Lh, cbh, noise_sigma=sigma)
        tail = np.where(cand0[:, None], prep.L * rs * (np.clip(prep.cos_beta, 0, 1) ** n)[:, None], 0.0)
        diffuse = prep.L[cand0] * rd * prep.cos_alpha[cand0][:, None]
        if not lobe_tail.any() and np.all(tail[cand0] <= 1e-3 * np.maximum(diffuse, 1e-300)):
            # The tail is below 0.1 % of the diffuse signal on every diffuse-only pixel (a sharp
            # lobe): subtracting it would change nothing measurable, so no second round is needed.
            break
        lobe_tail = tail
        state = (flagged.copy(), dark.copy(), n)
        if prev is not None and np.array_equal(prev[0], state[0]) and np.array_equal(prev[1], state[1]) \
                and abs(prev[2] / n - 1) < 1e-4:
            break
        prev = state
    I, L, ca = prep.intensity[kept] - lobe_tail[kept], prep.L[kept], prep.cos_alpha[kept]
    y = I / L
    cos_rms = np.sqrt(np.mean((y - rd * ca[:, None]) ** 2, axis=0))
    # the lobe's share of the signal at beta_t, where the separation puts the diffuse-only pixels
    ca_t = float(np.median(prep.cos_alpha[kept]))
    tail_share = np.asarray(rs) * np.cos(np.radians(beta_t)) ** n / np.maximum(np.asarray(rd) * ca_t, 1e-300)

    if st.estimator == "default" and st.highlight:
        # The paper's estimator has no error model for n; it is returned as the paper defines it
        # (``n_at_search_bound`` in the residuals tells when eq. (5) ran to the end of its range).
        _check_lobe(n, n_sigma, rs, rs_sigma, int(hl.sum()), n_high_sat, beta_t)

    # class map and plot arrays
    h, w = prep.shape
    cmap = np.zeros((h, w), dtype=np.uint8)
    cmap[prep.v, prep.u] = cls
    is_l = np.full((prep.size, 3), np.nan)
    is_l[hl] = s
    with np.errstate(invalid="ignore", divide="ignore"):
        i_over_l = prep.intensity / prep.L
    pixels = PixelTable(prep.v, prep.u, cls, prep.cos_alpha, prep.beta_deg, prep.r_mm, i_over_l, is_l)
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
        Measure the uncertainty budget (:mod:`reflectlab.core.fit_budget`: the normals'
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
        from .fit_budget import reflectance_budget

        fit.apply_budget(reflectance_budget(fit, scan, region, prepared, light, st, fit_prepared,
                                            progress=sub_progress(progress, 0.84, 1.0), cancel=cancel))
    report(progress, 1.0, "fitted")
    return fit


def class_map_path(material_path: PathLike) -> Path:
    """``material.json`` -> ``material.classes.png`` (beside it)."""
    p = Path(material_path)
    stem = p.name[:-5] if p.name.endswith(".json") else p.name
    return p.with_name(f"{stem}.classes.png")


def save_fit(fit: ReflectanceFit, path: PathLike, name: str = "") -> Material:
    """Write ``material.json`` and its class map PNG (uint8 codes) beside it, as one unit.

    Two files cannot be replaced by one rename: the class map is written
    first and ``material.json`` (written last) records its SHA-256
    (``class_map_sha256``), so a crash between the two leaves a pair that
    :func:`read_class_map` refuses, never a material beside another fit's map.
    """
    import hashlib

    png = class_map_path(path)
    data = write_png(png, fit.class_map)
    mat = fit.material(name)
    mat.document["class_map"] = png.name
    mat.document["class_map_sha256"] = hashlib.sha256(data).hexdigest()
    mat.save(path)
    return mat


def read_class_map(material_path: PathLike, document: dict, what: str = "class map") -> Optional[np.ndarray]:
    """The class map a material (or materials) document names, checked against its recorded SHA-256.

    Returns None when the document names none; raises :class:`FormatError` if
    the named file is missing, or is not the one written with the document.
    """
    import hashlib

    from .imageio import read_image

    name = document.get("class_map")
    if not name:
        return None
    if not isinstance(name, str) or Path(name).name != name:
        raise FormatError(f"{material_path}: class_map must be a file name beside it, found {name!r}")
    path = Path(material_path).with_name(name)
    if not path.is_file():
        raise FormatError(f"{material_path} names the {what} {name}, which does not exist beside it")
    digest = document.get("class_map_sha256")
    if digest is not None and hashlib.sha256(path.read_bytes()).hexdigest() != digest:
        raise FormatError(f"{path} is not the {what} written with {material_path} (another fit wrote it, or "
                          "writing them was interrupted): fit again")
    return read_image(path, what)
