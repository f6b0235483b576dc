"""Light-colour calibration from white-plate scans (METHOD §4).

The white plate is the reflectance reference (Rd = (1, 1, 1) by definition).
Away from its highlight, eq. (1) reduces to ``L(r) = I / cos(alpha)``, so each
plate scan gives L at the distances r of its pixels; fitting

    1 / L(r) = kq r^2 + kl r + kc        (per RGB channel)

over all scans gives the light's attenuation coefficients.

Steps, per scan
---------------
1. The plate region (the given mask, else every measured pixel) is fitted with
   a plane: RANSAC on a subsample, then least squares on the inliers; the
   inlier band is 4 robust sigmas of the point-to-plane distances (at least
   0.05 mm), so the plate's stand, the wall behind and mixed pixels at its rim
   drop out.  The plate normal is the plane's normal (not per-pixel normals,
   which carry the range noise), and every point is projected onto the plane.
2. Pixels are excluded when they are highlight, saturated in any channel, or
   grazing (cos alpha < ``min_cos_alpha``, where a small normal error is a
   large relative error of cos alpha).  Highlight is decided from the data
   (:func:`detect_plate_lobe`): each scan is tested for an excess of
   I / cos(alpha) that rises toward beta = 0 above a smooth L(r); only when a
   lobe is detected (more than ``LOBE_T_THRESHOLD`` = 6 standard errors and
   more than 0.1 % of the signal at its peak) are the pixels where it holds
   more than 0.5 % of the signal excluded, and the fitted lobe divided out of
   the others (a correction below 0.5 %, so an error of a fifth in it costs
   under 0.1 % of L).  A matte plate is used whole at
   any orientation (also facing the digitizer with the lamp beside it, beta <
   20 degrees everywhere); the decision and its reason are recorded per scan
   (``counts.per_scan[i].lobe``).  With ``beta_t_deg`` given, the paper's
   separation instead: pixels with beta <= beta_t are excluded, untested.

Weighting (and why)
-------------------
Sensor noise is roughly constant in intensity (sigma_I), so a pixel's relative
error of L is sigma_I / I: dark pixels (far, grazing) are noisy, and the fit is
done in *relative* error of L (equivalently of 1/L), not in absolute 1/L, which
would let the far, dim pixels (large 1/L) dominate.  Pixels are pooled into
bins of ``bin_width_mm`` in r (pooling all scans; edges at whole multiples of
the width, :func:`bin_by_distance`, the one binning of L(r)); each bin gives
``L_b = sum(I cos a) / sum(cos^2 a)`` (the least-squares L of ``I = L cos a``
within the bin: unbiased, no division by a noisy I) at the matching weighted
mean distance.  A bin's relative variance is
``sigma_I^2 / (L_b^2 sum cos^2 a) + floor^2`` with ``floor`` =
``relative_floor`` (0.2 %): the plate's non-uniformity and the residual model
and geometry errors do not average out with more pixels, and without the floor a
bin of thousands of pixels would weigh thousands of times a sparse one, so one
big, near scan would dominate the curve.  With the floor each populated interval
of r counts about equally, i.e. the fit is balanced over the distances covered.
sigma_I is estimated from the per-pixel residuals (1.4826 MAD) after a first
fit; pixels beyond 5 sigma_I in any channel (dust, shadows of the stand) are
dropped and the fit repeated.  The covariance is the weighted least-squares
covariance scaled by max(1, reduced chi-square) (never below what the weights,
floor included, state).  The light position's covariance is propagated by
:func:`reflectlab.core.method.light_budget.attenuation_budget` (``reflectlab light-color``
adds it to the file).

Refusals
--------
:class:`~reflectlab.core.errors.CalibrationError` when the data cannot
determine three coefficients: a scan without usable plate pixels, r_max/r_min
below ``min_range_ratio`` (1.5), fewer than three distinct plate distances
(per-scan median r more than 5 % apart), an ill-conditioned normal matrix or an
L(r) uncertainty above 2 % anywhere in the covered range.  The message says what
to scan next.

Schema of :meth:`AttenuationFit.to_dict` (the ``"attenuation"`` object of
``light.json``)::

    {"kq": [r, g, b], "kl": [...], "kc": [...],           # 1/mm^2, 1/mm, 1
     "uncertainty": {"kq": [...], "kl": [...], "kc": [...]},   # 1 sigma
     "covariance": [C_r, C_g, C_b],        # 3x3 each, order (kq, kl, kc)
     "residual_rms_relative": [r, g, b],   # RMS of (L_bin - L_fit)/L_fit
     "pixel_residual_rms_relative": [...], # the same over single pixels
     "L_relative_uncertainty_max": [...],  # max over range_mm of sigma_L/L
     "noise_sigma": [...],                 # sigma_I, linear intensity units
     "range_mm": [r_min, r_max],
     "counts": {"used": N, "bins": B, "per_scan": [{...}, ...]},
     "beta_threshold_deg": null,           # or the beta_t given (then no lobe test)
     "highlight_exclusion": "lobe test per scan ...", "bin_width_mm": 5.0,
     "relative_floor": 0.002, "weighting": "..."}

Each ``per_scan`` entry holds ``region``, ``off_plane``, ``grazing``,
``highlight``, ``saturated``, ``outlier``, ``used`` (pixel counts; every region
pixel is in exactly one of the six), ``median_r_mm``, ``r_range_mm``,
``plane_normal``, ``plane_rms_mm``, ``scan_id`` and ``lobe`` (``detected``,
``t``, ``n``, ``peak_share``, ``beta_range_deg``, ``reason``, ``decision`` and,
when detected, ``excluded_beta_max_deg``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from ..errors import CalibrationError
from ..model.light_model import Attenuation
from ..surface.phong import shading_geometry, unit
from ..progress import check, report
from ..model.scan import Scan

#: The width (mm) of the bins of r that L(r) is sampled and fitted in (:func:`bin_by_distance`).
BIN_WIDTH_MM = 5.0

WEIGHTING = (
    "relative error of L per 5 mm bin of r: bin variance sigma_I^2/(L^2 sum cos^2 alpha) "
    "+ floor^2 (floor 0.2 %), so every covered interval of r counts about equally and no single "
    "scan dominates; sigma_I (constant sensor noise) from the pixel residuals"
)


@dataclass
class PlaneFit:
    """A plane ``normal . x = offset`` (normal towards the viewpoint)."""

    normal: np.ndarray
    offset_mm: float
    rms_mm: float
    inliers: np.ndarray  # bool over the points given


@dataclass
class AttenuationFit:
    """Result of :func:`fit_attenuation`.

    Attributes
    ----------
    attenuation : Attenuation
        kq, kl, kc per channel.
    covariance : (3, 3, 3) array
        Per channel, covariance of (kq, kl, kc).
    residual_rms_relative : (3,) RMS relative residual of the binned L.
    pixel_residual_rms_relative : (3,) RMS relative residual over used pixels.
    L_relative_uncertainty_max : (3,) largest 1-sigma relative error of the
        fitted L over the covered range.
    noise_sigma : (3,) sigma_I estimated from the pixel residuals.
    range_mm : (2,) r covered by used pixels.
    per_scan : list of dict, counts and plane per scan (see module docstring).
    used : int, pixels used over all scans.
    bins : int, r bins used.
    r_bins_mm, L_bins : bin distances (B,) and L per bin (B, 3), for plots.
    """

    attenuation: Attenuation
    covariance: np.ndarray
    residual_rms_relative: np.ndarray
    pixel_residual_rms_relative: np.ndarray
    L_relative_uncertainty_max: np.ndarray
    noise_sigma: np.ndarray
    range_mm: np.ndarray
    per_scan: list
    used: int
    bins: int
    beta_threshold_deg: Optional[float]
    bin_width_mm: float
    relative_floor: float
    r_bins_mm: np.ndarray = field(repr=False, default=None)
    L_bins: np.ndarray = field(repr=False, default=None)

    @property
    def uncertainty(self) -> np.ndarray:
        """(3 channels, 3 coefficients) 1-sigma of (kq, kl, kc)."""
        return np.sqrt(np.maximum(np.diagonal(self.covariance, axis1=1, axis2=2), 0.0))

    def to_dict(self) -> dict:
        unc = self.uncertainty
        return {
            **self.attenuation.to_dict(),
            "uncertainty": {"kq": unc[:, 0].tolist(), "kl": unc[:, 1].tolist(), "kc": unc[:, 2].tolist()},
            "covariance": self.covariance.tolist(),
            "residual_rms_relative": self.residual_rms_relative.tolist(),
            "pixel_residual_rms_relative": self.pixel_residual_rms_relative.tolist(),
            "L_relative_uncertainty_max": self.L_relative_uncertainty_max.tolist(),
            "noise_sigma": self.noise_sigma.tolist(),
            "range_mm": self.range_mm.tolist(),
            "counts": {"used": int(self.used), "bins": int(self.bins), "per_scan": self.per_scan},
            "beta_threshold_deg": None if self.beta_threshold_deg is None else float(self.beta_threshold_deg),
            "highlight_exclusion": ("lobe test per scan (counts.per_scan[i].lobe)" if self.beta_threshold_deg is None
                                    else f"beta <= {self.beta_threshold_deg:g} deg"),
            "bin_width_mm": float(self.bin_width_mm),
            "relative_floor": float(self.relative_floor),
            "weighting": WEIGHTING,
        }


def fit_plane(points_mm: np.ndarray, viewpoint_mm, tolerance_mm: Optional[float] = None,
              iterations: int = 200, seed: int = 0) -> PlaneFit:
    """Robust plane through ``points_mm`` (N, 3): RANSAC, then least squares.

    Parameters
    ----------
    tolerance_mm : float, optional
        RANSAC inlier distance; default 1 % of the points' extent, at least 0.5 mm.
        The final inlier band is 4 robust sigmas of the residuals (>= 0.05 mm).

    Raises
    ------
    CalibrationError
        Fewer than 3 points or collinear points.
    """
    p = np.asarray(points_mm, dtype=np.float64)
    if p.shape[0] < 3:
        raise CalibrationError("fewer than 3 plate points: the plate region is empty")
    rng = np.random.default_rng(seed)
    sub = p if p.shape[0] <= 3000 else p[rng.choice(p.shape[0], 3000, replace=False)]
    extent = float(np.linalg.norm(np.ptp(sub, axis=0)))
    tol = tolerance_mm if tolerance_mm is not None else max(0.5, 0.01 * extent)
    tri = rng.integers(0, sub.shape[0], size=(iterations, 3))
    a, b, c = sub[tri[:, 0]], sub[tri[:, 1]], sub[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    good = ln > 1e-9 * max(extent, 1.0) ** 2
    nrm = nrm[good] / ln[good, None]
    a = a[good]
    if nrm.shape[0] == 0:
        raise CalibrationError("the plate points are collinear: the plate region holds no surface")
    dist = np.abs(nrm @ sub.T - np.einsum("kj,kj->k", nrm, a)[:, None])
    counts = (dist <= tol).sum(axis=1)
    k = int(np.argmax(counts))
    best_n, best_c = nrm[k], a[k]
    inl = np.abs((p - best_c) @ best_n) <= tol
    for _ in range(3):
        q = p[inl]
        if q.shape[0] < 3:
            break
        ctr = q.mean(axis=0)
        _, s, vt = np.linalg.svd(q - ctr, full_matrices=False)
        best_n, best_c = vt[2], ctr
        res = (p - best_c) @ best_n
        sigma = 1.4826 * np.median(np.abs(res[inl] - np.median(res[inl])))
        inl = np.abs(res) <= max(4.0 * sigma, 0.05)
    n = unit(best_n)
    if n @ (np.asarray(viewpoint_mm, float) - best_c) < 0:
        n = -n
    res = (p - best_c) @ n
    rms = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else float("nan")
    return PlaneFit(n, float(n @ best_c), rms, inl)


#: A lobe is "detected" when its fitted amplitude exceeds this many standard errors (the test scans n over
#: a grid, so the threshold is above the usual 3 to keep the false-detection rate of a matte plate low) ...
LOBE_T_THRESHOLD = 6.0
#: ... and its peak share of the diffuse signal exceeds this (a smaller lobe changes L less than the 0.2 %
#: floor).
LOBE_SHARE_THRESHOLD = 1e-3
#: Where a detected lobe holds more than this share of the signal the pixels are excluded; below it the
#: fitted lobe is divided out (a 20 % error of that small correction is under 0.1 % of L).
LOBE_EXCLUDE_SHARE = 5e-3
#: Lobes broader than cos^10 (half width above 21 degrees) are not tested for: across one plate they look like
#: the geometry's own errors (a 1 mm error of P changes cos(alpha) by about 0.5 % over a plate 250 mm from the
#: lamp, which a cos^3 "lobe" fits at 19 standard errors on the virtual lab); a plate that broad is a
#: non-Lambertian diffuser, which the calibration assumes it is not.
_LOBE_N_GRID = np.geomspace(10.0, 5000.0, 40)


@dataclass
class PlateLobe:
    """Whether a plate scan shows a specular lobe, decided from its pixels (see :func:`detect_plate_lobe`).

    Attributes
    ----------
    detected : bool
    t : float, the fitted lobe amplitude in standard errors (best n).
    n : float, the exponent of the best-fitting lobe cos^n(beta).
    peak_share : float, that lobe's largest share of the diffuse signal over the plate.
    beta_min_deg, beta_max_deg : range of beta over the plate pixels tested.
    reason : str, the decision in words.
    """

    detected: bool
    t: float
    n: float
    peak_share: float
    beta_min_deg: float
    beta_max_deg: float
    reason: str
    share: Optional[np.ndarray] = field(default=None, repr=False)   # per tested pixel, the lobe's share

    def to_dict(self) -> dict:
        return {"detected": bool(self.detected), "t": float(self.t), "n": float(self.n),
                "peak_share": float(self.peak_share), "beta_range_deg": [float(self.beta_min_deg),
                                                                         float(self.beta_max_deg)],
                "reason": self.reason}


def detect_plate_lobe(r_mm: np.ndarray, cos_alpha: np.ndarray, cos_beta: np.ndarray,
                      intensity: np.ndarray) -> PlateLobe:
    """Test one plate scan's pixels for a specular lobe (an excess of I / cos alpha rising toward beta = 0).

    Within one scan the diffuse plate gives ``I / cos alpha = L(r)``, smooth in
    r; a lobe adds ``L(r) rho cos^n(beta) / cos alpha``.  For each n of a grid
    (10-5000), ``ln(I / cos alpha)`` is fitted by weighted least squares with a
    cubic in r (any L(r)) plus ``rho cos^n(beta) / cos alpha`` (weights I^2:
    sensor noise constant in I); the residual scatter gives the standard error
    of rho.  The lobe is detected when, at the best n, rho exceeds
    ``LOBE_T_THRESHOLD`` standard errors *and* its peak share of the signal
    exceeds ``LOBE_SHARE_THRESHOLD``.  A matte plate (Rs = 0) is then used
    whole, whatever beta is, including a plate that faces the digitizer with
    the lamp beside it (beta small everywhere).

    Parameters
    ----------
    r_mm, cos_alpha, cos_beta : (N,) per pixel (unsaturated, not grazing).
    intensity : (N, 3) linear intensity.
    """
    g = np.asarray(intensity, float).sum(axis=1)
    ok = g > 0
    r, ca, cb, g = r_mm[ok], cos_alpha[ok], np.clip(cos_beta[ok], 0.0, 1.0), g[ok]
    beta = np.degrees(np.arccos(cb)) if cb.size else np.zeros(0)
    if r.size < 20:
        return PlateLobe(False, 0.0, float("nan"), 0.0, float(beta.min(initial=0)), float(beta.max(initial=0)),
                         f"too few pixels ({r.size}) to test for a lobe: none assumed", np.zeros(cos_beta.size))
    # the test on at most 40 000 pixels (an even stride: deterministic); the share then on every pixel
    full_cb, full_ca = cb, ca
    if r.size > 40000:
        pick = np.linspace(0, r.size - 1, 40000).astype(np.int64)
        r, ca, cb, g = r[pick], ca[pick], cb[pick], g[pick]
    y = np.log(g / ca)
    span = max(float(np.ptp(r)), 1e-6)
    x = (r - r.mean()) / span
    w = g * g / np.mean(g * g)
    base = np.stack([np.ones_like(x), x, x * x, x ** 3], 1)
    # normal equations: the cubic's block is the same for every n, only the lobe's column changes
    Bw = base * w[:, None]
    BB, By, yy = base.T @ Bw, Bw.T @ y, float((w * y) @ y)
    lcb, lca = np.log(np.maximum(cb, 1e-300)), np.log(ca)
    best = (-np.inf, float("nan"), 0.0)
    for n in _LOBE_N_GRID:
        f = np.exp(n * lcb - lca)
        if np.ptp(f) < 1e-9:
            continue
        fw = f * w
        N = np.empty((5, 5))
        N[:4, :4] = BB
        N[:4, 4] = N[4, :4] = base.T @ fw
        N[4, 4] = float(f @ fw)
        rhs = np.append(By, float(fw @ y))
        try:
            Ninv = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            continue
        coef = Ninv @ rhs
        s2 = max(yy - float(coef @ rhs), 0.0) / max(r.size - 5, 1)
        t = coef[-1] / np.sqrt(max(Ninv[-1, -1] * s2, 1e-300))
        if np.isfinite(t) and t > best[0]:
            best = (float(t), float(n), float(coef[-1]))
    t, n, rho = best
    f = None if not np.isfinite(n) else np.exp(n * np.log(np.maximum(full_cb, 1e-300)) - np.log(full_ca))
    if f is None:
        return PlateLobe(False, 0.0, float("nan"), 0.0, float(beta.min()), float(beta.max()),
                         "the plate's beta does not vary enough to test for a lobe: none assumed",
                         np.zeros(cos_beta.size))
    share = np.zeros(cos_beta.size)
    share[np.nonzero(ok)[0]] = np.maximum(rho, 0.0) * f
    peak = float(share.max())
    detected = t > LOBE_T_THRESHOLD and peak > LOBE_SHARE_THRESHOLD
    b0, b1 = float(beta.min()), float(beta.max())
    if detected:
        reason = (f"specular lobe detected: I/cos(alpha) rises toward beta = 0 by up to {100 * peak:.1f} % "
                  f"(best lobe cos^{n:.0f}(beta), {t:.0f} standard errors above none)")
    elif t > LOBE_T_THRESHOLD:
        reason = (f"no lobe that matters: the best lobe (cos^{n:.0f}) is significant ({t:.1f} standard errors) but at "
                  f"most {100 * peak:.3f} % of the signal, below {100 * LOBE_SHARE_THRESHOLD:.1f} %")
    else:
        reason = (f"no specular lobe: I/cos(alpha) shows no excess toward beta = 0 (best lobe {max(t, 0.0):.1f} "
                  f"standard errors, threshold {LOBE_T_THRESHOLD:g}); every pixel used, beta {b0:.0f}-{b1:.0f} deg")
    return PlateLobe(bool(detected), t, n, peak, b0, b1, reason, share)


def _round_mm(x: float, step: float = 50.0) -> int:
    return int(max(step, step * round(x / step)))


def _scan_pixels(scan: Scan, region: Optional[np.ndarray], light: np.ndarray, beta_t_deg: float,
                 min_cos_alpha: float, index: int):
    """Usable plate pixels of one scan: (r, cos_a, I) and the counts."""
    valid = scan.valid()
    if region is not None:
        region = np.asarray(region, dtype=bool)
        if region.shape != valid.shape:
            raise CalibrationError(
                f"plate scan {index + 1}: the region mask is {region.shape[1]}x{region.shape[0]} but the scan is "
                f"{valid.shape[1]}x{valid.shape[0]}: masks must match the scan pixel for pixel")
        sel = region & valid
    else:
        sel = valid
    counts = {"scan_id": scan.meta.scan_id, "region": int(sel.sum())}
    if counts["region"] < 3:
        raise CalibrationError(
            f"plate scan {index + 1} has no measured plate pixels in its region: "
            "select the plate (or rescan it so that the digitizer measures it)")
    pts = scan.points_mm[sel].astype(np.float64)
    plane = fit_plane(pts, scan.viewpoint_mm)
    on = plane.inliers
    # Project onto the plane: the plane carries the shape, the pixel only its place.
    proj = pts - ((pts @ plane.normal) - plane.offset_mm)[:, None] * plane.normal
    geo = shading_geometry(proj, np.broadcast_to(plane.normal, proj.shape), light, scan.viewpoint_mm)
    grazing = on & (geo.cos_alpha < min_cos_alpha)
    sat = scan.saturated()[sel]
    intensity_all = scan.intensity()[sel]
    if beta_t_deg is None:
        # Decide from the data: exclude only where a detected lobe holds a measurable share of the signal.
        test = on & ~grazing & ~sat
        lobe = detect_plate_lobe(geo.r_mm[test], geo.cos_alpha[test], geo.cos_beta[test], intensity_all[test])
        highlight = np.zeros_like(on)
        lobe_factor = np.ones(on.shape)
        if lobe.detected:
            highlight[np.nonzero(test)[0][lobe.share > LOBE_EXCLUDE_SHARE]] = True
            lobe_factor[np.nonzero(test)[0]] = 1.0 + lobe.share
            # saturated pixels near the highlight are highlight too (they are counted as such)
            cb_edge = float(np.min(geo.cos_beta[highlight])) if highlight.any() else 1.0
            highlight |= on & ~grazing & sat & (geo.cos_beta >= cb_edge)
        lobe_doc = lobe.to_dict()
        if lobe.detected and highlight.any():
            lobe_doc["excluded_beta_max_deg"] = float(np.degrees(np.arccos(np.clip(
                np.min(geo.cos_beta[highlight]), -1, 1))))
        lobe_doc["decision"] = (f"excluded where the lobe holds > {100 * LOBE_EXCLUDE_SHARE:g} % of the signal, "
                                "the fitted lobe divided out of the rest" if lobe.detected else "no exclusion by beta")
    else:
        lobe_factor = np.ones(on.shape)
        cos_t = np.cos(np.radians(beta_t_deg))
        highlight = on & ~grazing & (geo.cos_beta >= cos_t)
        lobe_doc = {"detected": None, "decision": f"excluded beta <= {beta_t_deg:g} deg (threshold given)",
                    "reason": f"--beta-threshold {beta_t_deg:g} given: pixels with beta <= {beta_t_deg:g} deg are "
                              "excluded without testing for a lobe (the paper's separation)"}
    saturated = on & ~grazing & ~highlight & sat
    use = on & ~grazing & ~highlight & ~sat
    counts.update(off_plane=int((~on).sum()), grazing=int(grazing.sum()), highlight=int(highlight.sum()),
                  saturated=int(saturated.sum()))
    counts["lobe"] = lobe_doc
    if not use.any():
        worst = max(("grazing", "highlight", "saturated", "off_plane"), key=lambda k: counts[k])
        remedy = {
            "grazing": "turn the plate to face the lamp",
            "highlight": ("the plate is glossy and its lobe covers all of it (dividing a fitted lobe out is not "
                          "accurate enough: 1-10 % errors in L measured): turn the plate away from the mirror "
                          "direction so that the highlight covers only part of it, or use a matte plate"
                          if beta_t_deg is None else
                          f"turn the plate so that the highlight covers only part of it, or leave out "
                          f"--beta-threshold so that the plate is tested for a lobe instead of excluding beta <= "
                          f"{beta_t_deg:g} deg"),
            "saturated": "lower the exposure (or the lamp power) and rescan",
            "off_plane": "select the plate region (--region) so that the plate is the dominant plane",
        }[worst]
        raise CalibrationError(
            f"plate scan {index + 1} has no usable plate pixels ({counts['region']} in the region: "
            f"{counts['highlight']} highlight, {counts['saturated']} saturated, {counts['grazing']} grazing, "
            f"{counts['off_plane']} off the plate plane; {lobe_doc['reason']}): {remedy}")
    intensity = intensity_all[use] / lobe_factor[use][:, None]
    step = 1.0 / (scan.codes_per_unit * float(scan.meta.exposure))
    counts.update(plane_normal=plane.normal.tolist(), plane_rms_mm=plane.rms_mm)
    return geo.r_mm[use], geo.cos_alpha[use], intensity, counts, step


@dataclass
class PlatePixels:
    """The usable pixels of one plate scan (steps 1-2 of the module docstring), as the fit takes them.

    Attributes
    ----------
    r_mm : (N,) distance of each pixel from P.
    cos_alpha : (N,)
    intensity : (N, 3) linear intensity (a detected lobe divided out).
    counts : dict, the per-scan counts of the module docstring (without ``used``/``outlier``).
    code_step : float, one code of the scan in linear intensity (the noise floor's quantum).
    light_position_mm : (3,) the P they were selected for.
    beta_t_deg, min_cos_alpha : the exclusion thresholds used.
    """

    r_mm: np.ndarray
    cos_alpha: np.ndarray
    intensity: np.ndarray
    counts: dict
    code_step: float
    light_position_mm: np.ndarray
    beta_t_deg: Optional[float]
    min_cos_alpha: float


def plate_pixels(scan: Scan, light_position_mm, region: Optional[np.ndarray] = None,
                 beta_t_deg: Optional[float] = None, min_cos_alpha: float = 0.2, index: int = 0) -> PlatePixels:
    """The usable pixels of one plate scan (:class:`PlatePixels`); what :func:`fit_attenuation` selects.

    Raises
    ------
    CalibrationError
        No usable plate pixels, with the remedy.
    """
    light = np.asarray(light_position_mm, dtype=np.float64).reshape(3)
    r, ca, inten, counts, step = _scan_pixels(scan, region, light, beta_t_deg, min_cos_alpha, index)
    return PlatePixels(np.asarray(r, np.float64), np.asarray(ca, np.float64), np.asarray(inten, np.float64),
                       counts, float(step), light, None if beta_t_deg is None else float(beta_t_deg),
                       float(min_cos_alpha))


def usable_plate_pixels(scan: Scan, light_position_mm, region: Optional[np.ndarray] = None,
                        beta_t_deg: Optional[float] = None, min_cos_alpha: float = 0.2, index: int = 0):
    """The plate pixels of one scan that :func:`fit_attenuation` uses (steps 1-2 of the module docstring).

    Parameters
    ----------
    scan : Scan of the white plate.
    light_position_mm : (3,) the light position P.
    region : (H, W) bool, optional, the plate region (default: every measured pixel).
    beta_t_deg, min_cos_alpha : exclusion thresholds, as in :func:`fit_attenuation` (``beta_t_deg`` None:
        test for a lobe, :func:`detect_plate_lobe`).
    index : int, the scan's position in a series (messages say "plate scan index + 1").

    Returns
    -------
    r_mm : (N,) distance of each usable pixel from P.
    cos_alpha : (N,)
    intensity : (N, 3) linear intensity.
    counts : dict, the per-scan counts of the module docstring (without ``used``/``outlier``).

    Raises
    ------
    CalibrationError
        No usable plate pixels, with the remedy.
    """
    px = plate_pixels(scan, light_position_mm, region, beta_t_deg, min_cos_alpha, index)
    return px.r_mm, px.cos_alpha, px.intensity, px.counts


def bin_by_distance(r_mm, cos_alpha, intensity, bin_width_mm: float = BIN_WIDTH_MM):
    """The one L(r) binning: pixels pooled into bins of r with edges at whole multiples of ``bin_width_mm``.

    Each bin gives ``L_b = sum(I cos a) / sum(cos^2 a)`` (the least-squares L of ``I = L cos a`` in the
    bin) at the ``cos^2 a``-weighted mean distance.  The edges do not depend on the pixels (not on the
    smallest r of a set), so the samples of one plate scan shown before any fit (the calibration wizard,
    :func:`plate_samples`) fall in the same bins as the fit's.

    Returns
    -------
    r_bins_mm : (B,) weighted mean distance per populated bin, ascending.
    L_bins : (B, 3)
    sum_cos2 : (B,) ``sum(cos^2 a)`` per bin (the fit's weights).
    pixel_counts : (B,) pixels per bin.
    """
    r = np.asarray(r_mm, dtype=np.float64)
    ca = np.asarray(cos_alpha, dtype=np.float64)
    intensity = np.asarray(intensity, dtype=np.float64).reshape(-1, 3)
    keys, inv = np.unique(np.floor(r / float(bin_width_mm)).astype(np.int64), return_inverse=True)
    nb = keys.size
    c2 = ca * ca
    s_c2 = np.bincount(inv, weights=c2, minlength=nb)
    r_b = np.bincount(inv, weights=c2 * r, minlength=nb) / s_c2
    L_b = np.stack([np.bincount(inv, weights=intensity[:, k] * ca, minlength=nb) for k in range(3)], 1) / s_c2[:, None]
    return r_b, L_b, s_c2, np.bincount(inv, minlength=nb)


# -- the samples of one plate scan, before any fit ----------------------------------------------
def plate_pixel_distances_mm(scan, light_position_mm, region=None, beta_t_deg: Optional[float] = None,
                             min_cos_alpha: float = 0.2, index: int = 0) -> np.ndarray:
    """Distances r from P (mm) of the plate pixels of one scan that the attenuation fit can use.

    The same selection as :func:`fit_attenuation` (plate plane, not
    highlight, not saturated, not grazing).

    Raises
    ------
    CalibrationError
        The scan has no usable plate pixels (the message says why and what to do).
    """
    r, _, _, _ = usable_plate_pixels(scan, light_position_mm, region, beta_t_deg, min_cos_alpha, index)
    return np.asarray(r, dtype=np.float64)


@dataclass
class PlateSamples:
    """What one plate scan says about L(r) before any fit.

    Attributes
    ----------
    r_mm : (N,) distances from P of its usable pixels.
    r_bins_mm : (B,) mean distance of each bin of r (weighted by cos^2 alpha).
    L_bins : (B, 3) L per bin and channel, linear intensity: ``sum(I cos a) / sum(cos^2 a)``, the
        least-squares L of ``I = L cos a`` in the bin, in the bins the fit uses
        (:func:`bin_by_distance`, the one binning of L(r)), so that the
        samples of every new scan can be plotted at once and lie where the fit's do.
    pixel_counts : (B,) usable pixels per bin.
    pixels : PlatePixels or None, the usable pixels themselves (what
        :func:`fit_attenuation` takes as ``pixels=`` instead of selecting again).
    """

    r_mm: np.ndarray
    r_bins_mm: np.ndarray
    L_bins: np.ndarray
    pixel_counts: np.ndarray
    pixels: Optional[PlatePixels] = None


def plate_samples(scan, light_position_mm, region=None, beta_t_deg: Optional[float] = None, min_cos_alpha: float = 0.2,
                  bin_width_mm: float = BIN_WIDTH_MM, index: int = 0) -> PlateSamples:
    """The L(r) samples of one white-plate scan (its usable pixels binned by r), without a fit.

    Raises
    ------
    CalibrationError
        The scan has no usable plate pixels (the message says why and what to do).
    """
    px = plate_pixels(scan, light_position_mm, region, beta_t_deg, min_cos_alpha, index)
    r_b, L_b, _, n = bin_by_distance(px.r_mm, px.cos_alpha, px.intensity, bin_width_mm)
    return PlateSamples(px.r_mm, r_b, L_b, n, px)


def _bin_fit(r, ca, intensity, sigma_i, bin_width_mm, floor, r_ref):
    """Bin pixels by r (:func:`bin_by_distance`) and fit 1/L = kq r^2 + kl r + kc per channel (relative WLS)."""
    r_b, L_b, s_c2, _ = bin_by_distance(r, ca, intensity, bin_width_mm)
    nb = r_b.size
    x = r_b / r_ref
    A = np.stack([x * x, x, np.ones_like(x)], 1)  # scaled design (kq r_ref^2, kl r_ref, kc)
    coef = np.zeros((3, 3))
    cov = np.zeros((3, 3, 3))
    res_rel = np.zeros(3)
    cond = 0.0
    for k in range(3):
        Lk = np.maximum(L_b[:, k], 1e-300)
        rel_var = sigma_i[k] ** 2 / (Lk ** 2 * s_c2) + floor ** 2
        y = 1.0 / Lk
        q = y.copy()
        for _ in range(3):
            # sigma of 1/L is (1/L) * relative sigma; use the model's 1/L once known.
            w = 1.0 / (np.maximum(q, 1e-300) ** 2 * rel_var)
            sw = np.sqrt(w)
            Aw = A * sw[:, None]
            sol, *_ = np.linalg.lstsq(Aw, y * sw, rcond=None)
            q = A @ sol
            if np.any(q <= 0):
                q = np.where(q > 0, q, y)
        N = Aw.T @ Aw
        cond = max(cond, float(np.linalg.cond(N / np.sqrt(np.outer(np.diag(N), np.diag(N))))))
        resid = (y - q) * sw
        dof = max(nb - 3, 1)
        chi2 = float(resid @ resid) / dof
        # Scaled by the reduced chi-square only when it exceeds 1: a chi-square below 1 says the bins
        # scatter less than the weights assumed (the floor is a floor, not a measured scatter), and
        # scaling by it would cancel the 0.2 % floor the weights carry.
        covk = np.linalg.pinv(N) * max(chi2, 1.0)
        scale = np.array([1.0 / r_ref ** 2, 1.0 / r_ref, 1.0])
        coef[k] = sol * scale
        cov[k] = covk * np.outer(scale, scale)
        res_rel[k] = float(np.sqrt(np.mean(((1.0 / q) - Lk) ** 2 * q ** 2)))
    return coef, cov, res_rel, r_b, L_b, cond


def fit_attenuation(plate_scans: Sequence[Scan], light_position_mm, regions: Optional[Sequence] = None,
                    beta_t_deg: Optional[float] = None, min_cos_alpha: float = 0.2, bin_width_mm: float = BIN_WIDTH_MM,
                    relative_floor: float = 0.002, min_range_ratio: float = 1.5,
                    progress=None, cancel=None, pixels: Optional[Sequence[Optional[PlatePixels]]] = None
                    ) -> AttenuationFit:
    """Fit kq, kl, kc per channel from white-plate scans (METHOD §4).

    Parameters
    ----------
    plate_scans : sequence of Scan
        Scans of the white plate (Rd = 1) at several distances from the lamp.
    light_position_mm : (3,)
        The light position P (from ``reflectlab light-position``).
    regions : sequence of (H, W) bool or None, optional
        Plate region per scan; ``None`` (or a ``None`` entry) uses every
        measured pixel and lets the plane fit find the plate.
    beta_t_deg : float or None
        None (default): each scan is tested for a specular lobe
        (:func:`detect_plate_lobe`) and pixels are excluded only where a
        detected lobe holds a measurable share of the signal, so a matte plate
        is used whole at any orientation.  A number: the paper's separation,
        pixels with beta <= beta_t are excluded without a test.
    min_cos_alpha : float
        Pixels lit more obliquely than this are excluded.
    bin_width_mm, relative_floor : float
        Binning and weighting (see the module docstring).
    min_range_ratio : float
        Required r_max / r_min over all used pixels.
    pixels : sequence of PlatePixels or None, optional
        Per scan, its usable pixels already selected (:func:`plate_pixels`, for instance while the
        calibration wizard showed the scan's samples); taken only when selected for this P and these
        thresholds, else the scan is selected again.

    Returns
    -------
    AttenuationFit

    Raises
    ------
    CalibrationError
        Data that cannot determine three coefficients, with what to scan next.
    """
    scans = list(plate_scans)
    if not scans:
        raise CalibrationError("no plate scans given: scan the white plate at three or more distances from the lamp")
    if regions is None:
        regions = [None] * len(scans)
    regions = list(regions)
    if len(regions) != len(scans):
        raise CalibrationError(f"{len(regions)} plate regions for {len(scans)} plate scans: give one region per scan")
    if beta_t_deg is not None and not (0.0 < beta_t_deg < 90.0):
        raise CalibrationError(f"the highlight threshold must be between 0 and 90 degrees, got {beta_t_deg}")
    light = np.asarray(light_position_mm, dtype=np.float64).reshape(3)
    rs, cas, ints, per_scan, steps, medians = [], [], [], [], [], []
    given = list(pixels) if pixels is not None else [None] * len(scans)
    if len(given) != len(scans):
        raise CalibrationError(f"{len(given)} pixel selections for {len(scans)} plate scans: give one per scan")
    for i, (scan, reg, px) in enumerate(zip(scans, regions, given)):
        check(cancel)
        report(progress, 0.8 * i / len(scans), f"plate scan {i + 1}/{len(scans)}")
        if not (px is not None and np.array_equal(px.light_position_mm, light) and px.beta_t_deg == beta_t_deg
                and px.min_cos_alpha == float(min_cos_alpha)):
            px = plate_pixels(scan, light, reg, beta_t_deg, min_cos_alpha, i)
        r, ca, inten, step = px.r_mm, px.cos_alpha, px.intensity, px.code_step
        counts = dict(px.counts)   # the fit adds used/outlier counts: the selection stays as it was
        rs.append(r)
        cas.append(ca)
        ints.append(inten)
        per_scan.append(counts)
        steps.append(step)
        medians.append(float(np.median(r)))
    r = np.concatenate(rs)
    ca = np.concatenate(cas)
    inten = np.concatenate(ints)
    scan_of = np.concatenate([np.full(x.size, i) for i, x in enumerate(rs)])
    r_min, r_max = float(r.min()), float(r.max())

    if r_max / r_min < min_range_ratio:
        raise CalibrationError(
            f"the plate scans cover r = {r_min:.0f}-{r_max:.0f} mm only: scan the plate nearer to the lamp "
            f"(about {_round_mm(0.6 * r_min)} mm) and farther (about {_round_mm(1.6 * r_max)} mm)")
    distinct = []
    for m in sorted(medians):
        if not distinct or m > 1.05 * distinct[-1]:
            distinct.append(m)
    if len(distinct) < 3:
        gaps = np.diff(distinct) if len(distinct) > 1 else np.array([0.0])
        j = int(np.argmax(gaps))
        if len(distinct) > 1:
            mid = np.sqrt(distinct[j] * distinct[j + 1])
            hint = f"add a scan with the plate about {_round_mm(mid)} mm from the lamp"
        else:
            hint = (f"add scans with the plate about {_round_mm(0.6 * r_min)} mm and "
                    f"{_round_mm(1.6 * r_max)} mm from the lamp")
        where = ", ".join(f"{d:.0f}" for d in distinct)
        raise CalibrationError(
            f"the plate scans show only {len(distinct)} distinct distance(s) from the lamp (r about {where} mm); "
            f"three coefficients need at least three: {hint}")

    check(cancel)
    report(progress, 0.85, "fitting the attenuation")
    r_ref = float(np.median(r))
    keep = np.ones(r.size, dtype=bool)
    sigma_i = np.full(3, max(steps) / np.sqrt(12.0))
    for _ in range(3):
        coef, cov, res_rel, r_b, L_b, cond = _bin_fit(r[keep], ca[keep], inten[keep], sigma_i, bin_width_mm,
                                                       relative_floor, r_ref)
        att = Attenuation(coef[:, 0], coef[:, 1], coef[:, 2])
        pred = att.L(r) * ca[:, None]
        e = inten - pred
        med = np.median(e[keep], axis=0)
        sigma_i = np.maximum(1.4826 * np.median(np.abs(e[keep] - med), axis=0), max(steps) / np.sqrt(12.0))
        new_keep = (np.abs(e) <= 5.0 * sigma_i).all(axis=1)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if cond > 1e10:
        raise CalibrationError(
            f"the plate scans cannot separate kq, kl and kc (condition number {cond:.1e}): "
            f"scan the plate at more distances spread over r = {_round_mm(0.6 * r_min)}-{_round_mm(1.6 * r_max)} mm")
    # Relative uncertainty of L over the covered range: var(1/L) = g^T C g, g = (r^2, r, 1).
    grid = np.linspace(r_min, r_max, 64)
    G = np.stack([grid ** 2, grid, np.ones_like(grid)], 1)
    inv = att.inverse(grid)
    rel_unc = np.array([np.max(np.sqrt(np.einsum("ij,jk,ik->i", G, cov[k], G)) / inv[:, k]) for k in range(3)])
    if np.any(~np.isfinite(rel_unc)) or np.any(rel_unc > 0.02):
        raise CalibrationError(
            f"the plate scans determine L(r) only to {100 * np.nanmax(rel_unc):.1f} % over r = {r_min:.0f}-"
            f"{r_max:.0f} mm: add plate scans at more distances in that range, with less noise (higher exposure)")
    pix_rel = np.sqrt(np.mean((e[keep] / np.maximum(pred[keep], 1e-300)) ** 2 * (ca[keep, None] ** 2), axis=0)
                      / np.mean(ca[keep] ** 2))
    for i, counts in enumerate(per_scan):
        mine = scan_of == i
        counts["outlier"] = int((mine & ~keep).sum())
        counts["used"] = int((mine & keep).sum())
        counts["median_r_mm"] = medians[i]
        counts["r_range_mm"] = [float(r[mine].min()), float(r[mine].max())]
    report(progress, 1.0, "attenuation fitted")
    return AttenuationFit(
        attenuation=att, covariance=cov, residual_rms_relative=res_rel, pixel_residual_rms_relative=pix_rel,
        L_relative_uncertainty_max=rel_unc, noise_sigma=sigma_i, range_mm=np.array([r_min, r_max]),
        per_scan=per_scan, used=int(keep.sum()), bins=int(r_b.size),
        beta_threshold_deg=None if beta_t_deg is None else float(beta_t_deg),
        bin_width_mm=float(bin_width_mm), relative_floor=float(relative_floor), r_bins_mm=r_b, L_bins=L_b)
