"""Light position from three or more cylinders (METHOD §3).

Two estimators share the per-cylinder measurements (cylinder fit, highlight
streak, endpoints):

``paper``: the paper's construction exactly.  For cylinder i, with the
highlight line l_i through the two endpoints q1, q2 (3D surface points),
t_i = unit(q2 - q1), p_i = (q1 + q2)/2, N_i the direction from the axis to
p_i orthogonal to the axis, m_i = unit(t_i x (E - p_i)) the normal of PE_i and
m'_i = R(m_i) = 2 (N_i . m_i) N_i - m_i, the light lies in
PL_i = {X : m'_i . (X - p_i) = 0}; P solves the 3x3 system (least squares for
more than three cylinders).  Its uncertainty is a Monte Carlo over the
endpoints' angular uncertainty (detected: from the streak curve fit; picked:
the pick's pixel uncertainty) and the cylinder fits' covariances.

``streak`` (default): all of each streak.  Across a cross-section at axial s
the Phong lobe of eq. (1) peaks where cos(beta) = N(theta) . h(x(theta), P) is
largest over theta (x moving on the cylinder); the diffuse term does not move
that angle because the streak detector fits the lobe on a smooth diffuse
background (:mod:`.highlight_streak`).  The residual of sample k is the angle
from the measured centre to that maximum, in units of the centre's standard
error,

    r_k(P) = (theta_k - argmax_theta cos beta(s_k, theta; P)) / sigma_k,

which is zero at the true P for noise-free data whatever the material, the
light's colour and the exposure (the half-vector condition h . b = 0 up to the
curvature of the lobe).  P minimises sum r_k^2 (soft-L1 loss against stray
samples), starting from the paper's solution.  Its covariance is the
Gauss-Newton covariance scaled by the reduced chi-square, plus the cylinder
fits' covariances propagated linearly (the streak rays are fixed; a moved
cylinder moves both the measured and the predicted angles).

Both report the conditioning of the layout: the angles between the planes
PL_i and the condition number of the matrix of their unit normals.  A layout
that cannot determine P raises :class:`GeometryError` naming the cylinders
and what to move.

``LightPositionResult.to_dict()`` (the ``"light_position"`` object of light.json)::

    {"method": "streak" | "paper", "position_mm": [x, y, z],
     "position_covariance_mm2": 3x3, "position_uncertainty_mm": [sx, sy, sz],
     "uncertainty_sources": "...", "condition_number": c, "min_plane_angle_deg": a,
     "plane_angles_deg": kxk, "residual_rms": e, "residual_unit": "...",
     "sample_count": n, "outlier_count": o, "paper_position_mm": [x, y, z],
     "viewpoint_mm": [x, y, z], "scan_id": "...",
     "cylinders": [{"name", "axis_point_mm", "axis_direction", "radius_mm",
                    "rms_residual_mm", "point_count", "endpoints_px", "endpoints_mm",
                    "endpoints_source", "streak_sample_count", "saturated_sample_count",
                    "plane_normal", "plane_point_mm", "highlight_normal",
                    "plane_distance_mm", "streak_residual_rms_rad", "cylinder_fit": {...},
                    "streak": {...}}, ...]}
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np
from scipy.optimize import least_squares

from .cylinder_fit import CylinderFit, fit_cylinder
from ..errors import GeometryError
from ..surface.grid_mesh import normals_from_grid
from .highlight_streak import (HighlightStreak, StreakEndpoints, cylinder_pixels, detect_streak,
                               endpoints_from_pixels)
from ..model.light_model import Light
from .light_budget import position_budget
from ..progress import check, report, sub_progress

MIN_PLANE_ANGLE_DEG = 3.0
MAX_CONDITION = 200.0


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass
class CylinderObservation:
    """What one cylinder contributes: its fit, streak and endpoints."""

    name: str
    fit: CylinderFit
    endpoints: StreakEndpoints
    streak: Optional[HighlightStreak] = None


@dataclass
class HighlightPlane:
    """PL_i of one cylinder: the plane that holds the light."""

    normal: np.ndarray          # m'_i, unit
    point_mm: np.ndarray        # p_i
    highlight_normal: np.ndarray  # N_i
    line_direction: np.ndarray  # t_i


def highlight_plane(fit: CylinderFit, q1, q2, eye_mm) -> HighlightPlane:
    """The paper's PL_i from the two endpoints q1, q2 of the highlight line (METHOD §3, steps 1-4)."""
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    t = _unit(q2 - q1)
    p = 0.5 * (q1 + q2)
    a = fit.axis_direction
    w = p - fit.axis_point_mm
    N = _unit(w - (w @ a) * a)
    m = np.cross(t, np.asarray(eye_mm, dtype=np.float64) - p)
    if np.linalg.norm(m) < 1e-12:
        raise GeometryError(f"{fit.name}: its highlight line points at the digitizer, so the plane through it "
                            "and the viewpoint is undefined: turn the cylinder")
    m = _unit(m)
    m_r = 2.0 * (N @ m) * N - m
    return HighlightPlane(_unit(m_r), p, N, t)


def plane_angles_deg(normals: np.ndarray) -> np.ndarray:
    """(k, k) angles between planes with the given unit normals, in [0, 90] degrees."""
    n = _unit(normals)
    c = np.clip(np.abs(n @ n.T), 0.0, 1.0)
    return np.degrees(np.arccos(c))


def _axis_angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(np.dot(a, b)), 0.0, 1.0))))


def check_layout(normals: np.ndarray, names: Sequence[str], axes: Sequence[np.ndarray],
                 min_plane_angle_deg: float = MIN_PLANE_ANGLE_DEG, max_condition: float = MAX_CONDITION):
    """Raise :class:`GeometryError` for a layout whose planes cannot determine P.

    Returns (condition number, plane angles) otherwise.
    """
    k = len(names)
    if k < 3:
        raise GeometryError(
            f"the light position needs at least three cylinders, got {k}: scan three cylinders whose axes "
            "point in different directions, each showing its highlight streak"
        )
    n = _unit(np.asarray(normals, dtype=np.float64))
    ang = plane_angles_deg(n)
    sv = np.linalg.svd(n, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    if k == 3:
        iu = np.triu_indices(k, 1)
        j = int(np.argmin(ang[iu]))
        a, b = int(iu[0][j]), int(iu[1][j])
        if ang[a, b] < min_plane_angle_deg:
            axis_deg = _axis_angle_deg(axes[a], axes[b]) if len(axes) == k else 0.0
            if axis_deg >= 15.0:
                # The axes differ, yet both planes hold the lamp and nearly coincide: the lamp lies
                # (nearly) on the line where the two cylinders' planes meet.
                raise GeometryError(
                    f"the light planes of {names[a]} and {names[b]} are within {ang[a, b]:.1f} degrees of each "
                    f"other although their axes are {axis_deg:.0f} degrees apart (the lamp is nearly in line with "
                    f"both), so they cannot locate the light: move {names[b]} sideways or in depth, or tilt it the "
                    f"other way, so that its plane turns away from {names[a]}'s"
                )
            raise GeometryError(
                f"the light planes of {names[a]} and {names[b]} are within {ang[a, b]:.1f} degrees of each "
                f"other, so they cannot locate the light: turn {names[b]} so that its axis is not parallel to "
                f"{names[a]}'s (or move it sideways)"
            )
    if cond > max_condition:
        # The planes share (nearly) one direction: they meet in a line.  The
        # usual cause is parallel axes; name the most parallel pair.
        best = None
        for a in range(k):
            for b in range(a + 1, k):
                d = _axis_angle_deg(axes[a], axes[b])
                if best is None or d < best[0]:
                    best = (d, a, b)
        d, a, b = best
        listed = ", ".join(names[:-1]) + " and " + names[-1]
        if d >= 15.0:
            # Not parallel axes: the planes all (nearly) contain one line, along ``shared`` (in practice
            # the line from the cylinders toward the lamp: each axis must be orthogonal to the half-vector
            # to show a streak, so with a lamp far compared with the cylinders' spread the axes end up
            # nearly coplanar and the depth along that line is poorly fixed).
            shared = np.linalg.svd(n)[2][-1]
            remedy = ("spread the cylinders farther apart (sideways and in depth) or bring the lamp closer, so "
                      "that the directions from the cylinders to the lamp differ more")
            raise GeometryError(
                f"the light planes of {listed} nearly share the direction [{shared[0]:.2f}, {shared[1]:.2f}, "
                f"{shared[2]:.2f}] (condition number {cond:.0f}), so they meet in a line, not a point, although "
                f"the cylinders' axes are at least {d:.0f} degrees apart: {remedy}"
            )
        raise GeometryError(
            f"the light planes of {listed} nearly share one direction (condition number {cond:.0f}), so they "
            f"meet in a line, not a point: turn {names[b]} so that its axis is not parallel to {names[a]}'s "
            f"(their axes are {d:.1f} degrees apart)"
        )
    return cond, ang


def intersect_planes(normals: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Point closest (least squares) to the planes {X : n_i . (X - p_i) = 0}."""
    n = np.asarray(normals, dtype=np.float64)
    d = np.einsum("ij,ij->i", n, np.asarray(points, dtype=np.float64))
    sol, *_ = np.linalg.lstsq(n, d, rcond=None)
    return sol


def _psd_sqrt(cov: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return v * np.sqrt(np.clip(w, 0.0, None))


def _endpoint_points(fit: CylinderFit, ep: StreakEndpoints, eye, dtheta=None) -> np.ndarray:
    pts, hit = fit.intersect_rays(eye, ep.rays)
    s, th, _ = fit.cylinder_coordinates(np.where(hit[:, None], pts, ep.points_mm))
    if dtheta is not None:
        th = th + dtheta
    return fit.surface_point(s, th)


def _paper_planes(obs: Sequence[CylinderObservation], eye):
    return [highlight_plane(o.fit, o.endpoints.points_mm[0], o.endpoints.points_mm[1], eye) for o in obs]


def _mirror_theta(fit: CylinderFit, s, theta0, P, eye, iterations: int = 4):
    """argmax over theta of r_l . v (the reflection-vector lobe) on the cross-section at s."""
    def g(t):
        x = fit.surface_point(s, t)
        N = fit.normal_at(t)
        l = _unit(P - x)
        v = _unit(eye - x)
        return 2 * np.einsum("...i,...i->...", N, l) * np.einsum("...i,...i->...", N, v) - np.einsum(
            "...i,...i->...", l, v)
    th = np.array(theta0, dtype=np.float64)
    e = 2e-3
    for _ in range(iterations):
        d1 = (g(th + e) - g(th - e)) / (2 * e)
        d2 = (g(th + e) - 2 * g(th) + g(th - e)) / (e * e)
        th = th + np.clip(np.where(d2 < 0, -d1 / np.where(d2 < 0, d2, -1.0), 0.0), -0.2, 0.2)
    return th


def paper_construction_bias(observations: Sequence[CylinderObservation], P, eye_mm) -> np.ndarray:
    """Estimated error of the three-plane construction itself, in mm, at the light ``P``.

    The planes PL_i mirror the viewing rays in N_i, which is exact where the
    highlight is the peak of the reflection-vector lobe (r_l . v); eq. (1)
    peaks where N . h is largest instead, a slightly different angle when the
    light and the eye make different angles with the axis.  This function
    builds the planes from both kinds of ideal endpoints (at the endpoints'
    axial positions, for a light at ``P``) and returns the difference of the
    two intersections: the bias of the paper's answer, to first order.
    """
    eye = np.asarray(eye_mm, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    planes_h, planes_r = [], []
    for o in observations:
        f = o.fit
        s = o.endpoints.s_mm
        th_h = _peak_theta(f, s, o.endpoints.theta_rad, P, eye, 5)
        th_r = _mirror_theta(f, s, th_h, P, eye)
        qh = f.surface_point(s, th_h)
        qr = f.surface_point(s, th_r)
        planes_h.append(highlight_plane(f, qh[0], qh[1], eye))
        planes_r.append(highlight_plane(f, qr[0], qr[1], eye))
    Ph = intersect_planes(np.array([p.normal for p in planes_h]), np.array([p.point_mm for p in planes_h]))
    Pr = intersect_planes(np.array([p.normal for p in planes_r]), np.array([p.point_mm for p in planes_r]))
    return Ph - Pr


def _paper_monte_carlo(obs, eye, samples: int, seed: int, cancel=None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cyl_sq = [_psd_sqrt(o.fit.covariance) for o in obs]
    end_sq = [_psd_sqrt(o.endpoints.theta_covariance) for o in obs]
    out = np.empty((samples, 3))
    for j in range(samples):
        if j % 50 == 0:
            check(cancel)
        nrm, pts = [], []
        for o, cs, es in zip(obs, cyl_sq, end_sq):
            f = o.fit.perturbed(cs @ rng.standard_normal(5))
            q = _endpoint_points(f, o.endpoints, eye, es @ rng.standard_normal(2))
            pl = highlight_plane(f, q[0], q[1], eye)
            nrm.append(pl.normal)
            pts.append(pl.point_mm)
        out[j] = intersect_planes(np.array(nrm), np.array(pts))
    return out


# -- the streak residual -------------------------------------------------------
def _cos_beta(fit: CylinderFit, s, theta, P, eye):
    x = fit.surface_point(s, theta)
    l = _unit(P - x)
    v = _unit(eye - x)
    h = _unit(l + v)
    return np.einsum("...i,...i->...", fit.normal_at(theta), h)


def _peak_theta(fit: CylinderFit, s, theta0, P, eye, iterations: int = 3):
    """argmax over theta of cos(beta) on the cross-section at s, by Newton from theta0."""
    th = np.array(theta0, dtype=np.float64)
    e = 2e-3
    for _ in range(iterations):
        f0 = _cos_beta(fit, s, th, P, eye)
        fp = _cos_beta(fit, s, th + e, P, eye)
        fm = _cos_beta(fit, s, th - e, P, eye)
        d1 = (fp - fm) / (2 * e)
        d2 = (fp - 2 * f0 + fm) / (e * e)
        step = np.where(d2 < 0, -d1 / np.where(d2 < 0, d2, -1.0), np.sign(d1) * 0.05)
        th = th + np.clip(step, -0.2, 0.2)
    return th


def _streak_residuals(P, fits, streaks, eye):
    out = []
    for f, st in zip(fits, streaks):
        pts, hit = f.intersect_rays(eye, st.rays)
        s, th, _ = f.cylinder_coordinates(np.where(hit[:, None], pts, st.points_mm))
        th_star = _peak_theta(f, s, th, np.asarray(P, float), eye)
        out.append((th - th_star) / st.theta_sigma_rad)
    return np.concatenate(out)


def _cylinder_fits_propagated(cov, fits, residuals_of, JTJ_inv, Ji, inliers, cancel=None) -> np.ndarray:
    """``cov`` plus each cylinder fit's covariance propagated into the solved parameters.

    A least-squares solution moves by ``dx = -(J^T J)^-1 J^T (dr/dc) dc`` when a cylinder's
    5 fit parameters ``c`` move by ``dc``; ``dr/dc`` by central differences of
    ``residuals_of(i, fits)`` (all residual rows, with cylinder ``i``'s fit replaced), one
    step of the parameter's own 1-sigma.  Used by the streak fit and the streak model.
    """
    for i, f in enumerate(fits):
        check(cancel)
        Jc = None
        for k in range(5):
            h = np.zeros(5)
            step = max(float(np.sqrt(max(f.covariance[k, k], 0.0))), 1e-6)
            h[k] = step
            fp, fm = list(fits), list(fits)
            fp[i], fm[i] = f.perturbed(h), f.perturbed(-h)
            col = (residuals_of(i, fp) - residuals_of(i, fm)) / (2 * step)
            if Jc is None:
                Jc = np.zeros((col.size, 5))
            Jc[:, k] = col
        G = -JTJ_inv @ Ji.T @ Jc[inliers]
        cov = cov + G @ f.covariance @ G.T
    return cov


# -- result ----------------------------------------------------------------------
@dataclass
class CylinderReport:
    """Per-cylinder details of a light-position estimate."""

    observation: CylinderObservation
    plane: HighlightPlane
    plane_distance_mm: float
    streak_residual_rms_rad: Optional[float] = None

    def to_dict(self) -> dict:
        o = self.observation
        f = o.fit
        st = o.streak
        d = {
            "name": o.name,
            "axis_point_mm": f.axis_point_mm.tolist(),
            "axis_direction": f.axis_direction.tolist(),
            "radius_mm": float(f.radius_mm),
            "rms_residual_mm": float(f.rms_residual_mm),
            "point_count": int(f.point_count),
        }
        d.update(o.endpoints.to_dict())
        d.update({
            "streak_sample_count": int(st.sample_count) if st is not None else 0,
            "saturated_sample_count": int(np.sum(st.saturated)) if st is not None else 0,
            "plane_normal": self.plane.normal.tolist(),
            "plane_point_mm": self.plane.point_mm.tolist(),
            "highlight_normal": self.plane.highlight_normal.tolist(),
            "plane_distance_mm": float(self.plane_distance_mm),
            "streak_residual_rms_rad": self.streak_residual_rms_rad,
            "cylinder_fit": f.to_dict(),
            "streak": st.to_dict() if st is not None else None,
        })
        return d


@dataclass
class LightPositionResult:
    """A light-position estimate with what it rests on.

    Attributes
    ----------
    position_mm : (3,) P.
    covariance_mm2 : (3, 3) covariance of P.
    method : "streak" or "paper".
    condition_number : float, of the unit plane normals (1 = orthogonal planes).
    plane_angles_deg : (k, k) angles between the planes PL_i.
    residual_rms : float; streak: RMS of the normalised angular residuals (about 1 for
        honest sigmas); paper: RMS distance of P from the planes, mm.
    residual_unit : str
    sample_count, outlier_count : int, streak samples used / down-weighted as outliers.
    paper_position_mm : (3,) the paper's three-plane solution (the streak method's start).
    uncertainty_sources : str
    cylinders : list of CylinderReport
    """

    position_mm: np.ndarray
    covariance_mm2: np.ndarray
    method: str
    condition_number: float
    plane_angles_deg: np.ndarray
    residual_rms: float
    residual_unit: str
    sample_count: int
    outlier_count: int
    paper_position_mm: np.ndarray
    uncertainty_sources: str
    cylinders: list
    viewpoint_mm: np.ndarray
    scan_id: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def uncertainty_mm(self) -> np.ndarray:
        """1-sigma uncertainty per axis, mm."""
        return np.sqrt(np.maximum(np.diag(self.covariance_mm2), 0.0))

    @property
    def min_plane_angle_deg(self) -> float:
        k = len(self.plane_angles_deg)
        iu = np.triu_indices(k, 1)
        return float(np.min(self.plane_angles_deg[iu]))

    def to_dict(self) -> dict:
        d = {
            "method": self.method,
            "position_mm": np.asarray(self.position_mm, float).tolist(),
            "position_covariance_mm2": np.asarray(self.covariance_mm2, float).tolist(),
            "position_uncertainty_mm": self.uncertainty_mm.tolist(),
            "uncertainty_sources": self.uncertainty_sources,
            "condition_number": float(self.condition_number),
            "min_plane_angle_deg": self.min_plane_angle_deg,
            "plane_angles_deg": np.asarray(self.plane_angles_deg, float).tolist(),
            "residual_rms": float(self.residual_rms),
            "residual_unit": self.residual_unit,
            "sample_count": int(self.sample_count),
            "outlier_count": int(self.outlier_count),
            "paper_position_mm": np.asarray(self.paper_position_mm, float).tolist(),
            "viewpoint_mm": np.asarray(self.viewpoint_mm, float).tolist(),
            "scan_id": self.scan_id,
            "cylinders": [c.to_dict() for c in self.cylinders],
        }
        d.update(self.extra)
        return d

    def to_light(self) -> Light:
        """A :class:`Light` (no attenuation yet) carrying this result as ``"light_position"``."""
        return Light(np.asarray(self.position_mm, float), np.asarray(self.covariance_mm2, float), None,
                     {"light_position": self.to_dict()})

    def save(self, path: Union[str, os.PathLike]) -> None:
        """Write light.json (format reflectlab.light v1), atomically."""
        self.to_light().save(path)


# -- estimators ------------------------------------------------------------------------
def light_position_paper(observations: Sequence[CylinderObservation], eye_mm, *, mc_samples: int = 400,
                         seed: int = 0, progress=None, cancel=None,
                         min_plane_angle_deg: float = MIN_PLANE_ANGLE_DEG,
                         max_condition: float = MAX_CONDITION) -> LightPositionResult:
    """The paper's three-plane construction (METHOD §3), least squares for more than three.

    Parameters
    ----------
    observations : per-cylinder fit and endpoints (``streak`` optional).
    eye_mm : (3,) viewpoint E.
    mc_samples : Monte Carlo samples for the uncertainty (endpoint angles and cylinder fits).

    Raises
    ------
    GeometryError
        Fewer than three cylinders or a layout whose planes do not meet in a point.
    """
    eye = np.asarray(eye_mm, dtype=np.float64)
    obs = list(observations)
    names = [o.name for o in obs]
    if len(obs) < 3:
        check_layout(np.zeros((len(obs), 3)), names, [])
    planes = _paper_planes(obs, eye)
    nrm = np.array([p.normal for p in planes])
    cond, ang = check_layout(nrm, names, [o.fit.axis_direction for o in obs], min_plane_angle_deg, max_condition)
    P = intersect_planes(nrm, np.array([p.point_mm for p in planes]))
    report(progress, 0.2, "paper construction: propagating uncertainty")
    mc = _paper_monte_carlo(obs, eye, mc_samples, seed, cancel)
    cov = np.cov(mc.T)
    bias = paper_construction_bias(obs, P, eye)
    # The construction's own error under eq. (1) is part of the uncertainty of
    # its answer (it is not random, so it enters as b b^T).
    cov = cov + np.outer(bias, bias)
    dist = np.array([pl.normal @ (P - pl.point_mm) for pl in planes])
    reports = [CylinderReport(o, pl, float(dd)) for o, pl, dd in zip(obs, planes, dist)]
    report(progress, 1.0, "paper construction done")
    return LightPositionResult(
        P, cov, "paper", cond, ang, float(np.sqrt(np.mean(dist ** 2))), "mm (distance of P from the planes)",
        0, 0, P.copy(),
        f"Monte Carlo ({mc_samples} samples) over the endpoints' angular uncertainty and the cylinder fits' "
        "covariances, plus b b^T for the construction bias b (paper_construction_bias_mm)", reports, eye,
        extra={"uncertainty_budget": position_budget(
                   cov, {"monte_carlo": (np.cov(mc.T), f"Monte Carlo ({mc_samples} samples) over the endpoints' "
                                                       "angles and the cylinder fits' covariances"),
                         "construction_bias": (np.outer(bias, bias), "the construction's own error under eq. "
                                                                     "(1), b b^T (type B)")}).to_dict(values={"P": P}),
               "paper_construction_bias_mm": bias.tolist(),
               "paper_monte_carlo_uncertainty_mm": np.sqrt(np.maximum(np.diag(np.cov(mc.T)), 0)).tolist()})


def light_position_streak(observations: Sequence[CylinderObservation], eye_mm, *, initial_mm=None,
                          progress=None, cancel=None, min_plane_angle_deg: float = MIN_PLANE_ANGLE_DEG,
                          max_condition: float = MAX_CONDITION) -> LightPositionResult:
    """Least-squares light position from whole highlight streaks (see the module docstring).

    Parameters
    ----------
    observations : per-cylinder fit, endpoints and streak (all required).
    eye_mm : (3,) viewpoint E.
    initial_mm : (3,), optional start; default the paper's solution.

    Raises
    ------
    GeometryError
        Fewer than three cylinders, a cylinder without a streak, or a layout
        whose planes do not meet in a point.
    """
    eye = np.asarray(eye_mm, dtype=np.float64)
    obs = list(observations)
    names = [o.name for o in obs]
    for o in obs:
        if o.streak is None:
            raise GeometryError(f"{o.name} has no detected highlight streak; the streak method needs one on "
                                "every cylinder (use --method paper with picked endpoints otherwise)")
    paper = light_position_paper(obs, eye, mc_samples=100, progress=sub_progress(progress, 0.0, 0.2),
                                 cancel=cancel, min_plane_angle_deg=min_plane_angle_deg,
                                 max_condition=max_condition)
    P0 = paper.position_mm if initial_mm is None else np.asarray(initial_mm, dtype=np.float64)
    fits = [o.fit for o in obs]
    streaks = [o.streak for o in obs]
    report(progress, 0.3, "fitting the light to the streaks")
    check(cancel)
    # bounded: a solve that has not settled in 200 evaluations is wandering along a loose direction, which the
    # covariance then shows (and estimate_light_position falls back to the full streak model)
    sol = least_squares(_streak_residuals, P0, args=(fits, streaks, eye), loss="soft_l1", f_scale=3.0,
                        x_scale=np.full(3, 10.0), diff_step=1e-6, max_nfev=200)
    check(cancel)
    P = sol.x
    r = _streak_residuals(P, fits, streaks, eye)
    # Plain Gauss-Newton covariance on the inliers.
    scale = 1.4826 * np.median(np.abs(r))
    inl = np.abs(r) <= max(4.0 * scale, 4.0)
    J = np.empty((r.size, 3))
    for k in range(3):
        h = np.zeros(3)
        h[k] = 1e-3
        J[:, k] = (_streak_residuals(P + h, fits, streaks, eye) - _streak_residuals(P - h, fits, streaks, eye)) / 2e-3
    Ji = J[inl]
    dof = max(int(inl.sum()) - 3, 1)
    chi2 = float(r[inl] @ r[inl] / dof)
    JTJ = Ji.T @ Ji
    try:
        JTJ_inv = np.linalg.inv(JTJ)
    except np.linalg.LinAlgError:
        raise GeometryError("the streaks do not determine the light position (singular system): "
                            "turn one cylinder so that the axes are not parallel")
    # max(1, chi2): a chi-square below 1 (streak centres scattering less than their standard
    # errors say) must not shrink the covariance below what the errors state
    cov = JTJ_inv * max(chi2, 1.0)
    cov_streak = cov.copy()
    report(progress, 0.7, "propagating the cylinder fits' uncertainty")
    # Cylinder fits: dP = -(J^T J)^-1 J^T (dr/dc) dc for each cylinder's 5 parameters.
    counts = [st.sample_count for st in streaks]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    def residuals_of(i, fits_i):
        # only cylinder i's rows depend on its fit
        out = np.zeros(r.size)
        out[offsets[i]:offsets[i + 1]] = _streak_residuals(P, [fits_i[i]], [streaks[i]], eye)
        return out

    cov = _cylinder_fits_propagated(cov, fits, residuals_of, JTJ_inv, Ji, inl, cancel)
    planes = [c.plane for c in paper.cylinders]
    dist = np.array([pl.normal @ (P - pl.point_mm) for pl in planes])
    per_cyl_rms = []
    for i in range(len(obs)):
        ri = r[offsets[i]:offsets[i + 1]] * streaks[i].theta_sigma_rad
        per_cyl_rms.append(float(np.sqrt(np.mean(ri ** 2))))
    reports = [CylinderReport(o, pl, float(dd), rr) for o, pl, dd, rr in zip(obs, planes, dist, per_cyl_rms)]
    sv = np.linalg.svd(Ji, compute_uv=False)
    report(progress, 1.0, "light position done")
    return LightPositionResult(
        P, cov, "streak", paper.condition_number, paper.plane_angles_deg, float(np.sqrt(chi2)),
        "standard errors of the streak centres (normalised angular residual)", int(inl.sum()),
        int((~inl).sum()), paper.position_mm,
        "Gauss-Newton covariance of the streak fit scaled by the reduced chi-square, plus the cylinder fits' "
        "covariances propagated linearly", reports, eye,
        extra={"streak_jacobian_condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else None,
               "paper_position_uncertainty_mm": paper.uncertainty_mm.tolist(),
               "uncertainty_budget": position_budget(
                   cov, {"streak_fit": (cov_streak, "Gauss-Newton covariance of the streak fit, scaled by "
                                                    "max(1, reduced chi-square)"),
                         "cylinder_fits": (cov - cov_streak, "the cylinder fits' covariances propagated "
                                                             "linearly")}).to_dict(values={"P": P})})


# -- the full streak model: angles, intensities and lobe widths -------------------------
#: Samples whose lobe amplitude is known worse than this (relative 1 sigma) carry no intensity information.
MAX_AMPLITUDE_RELATIVE_SIGMA = 0.5
AMPLITUDE_RELATIVE_FLOOR = 0.01
WIDTH_RELATIVE_FLOOR = 0.02


@dataclass
class _StreakData:
    """One cylinder's streak samples in the form the full model needs (measured; P-independent)."""

    s: np.ndarray
    theta: np.ndarray
    theta_sigma: np.ndarray
    log_amplitude: np.ndarray      # NaN where unusable
    log_amplitude_sigma: np.ndarray
    log_m: np.ndarray
    log_m_sigma: np.ndarray


def _streak_data(fit: CylinderFit, st: HighlightStreak, eye) -> _StreakData:
    pts, hit = fit.intersect_rays(eye, st.rays)
    s, th, _ = fit.cylinder_coordinates(np.where(hit[:, None], pts, st.points_mm))
    k = st.sample_count
    amp = st.lobe_amplitude if st.lobe_amplitude is not None else np.full(k, np.nan)
    amp_sig = st.lobe_amplitude_sigma if st.lobe_amplitude_sigma is not None else np.full(k, np.inf)
    lm_sig = st.lobe_log_m_sigma if st.lobe_log_m_sigma is not None else np.full(k, np.inf)
    # A saturated sample's lobe is censored: its height and width rest on the lobe's assumed shape far into
    # the flanks, so it carries angle information only.
    clear = ~np.asarray(st.saturated, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = amp_sig / amp
        good = clear & np.isfinite(rel) & (amp > 0) & (rel < MAX_AMPLITUDE_RELATIVE_SIGMA)
        la = np.where(good, np.log(np.where(amp > 0, amp, 1.0)), np.nan)
        lm_good = clear & np.isfinite(lm_sig) & (lm_sig < 0.5)
    # Floors: the lobe fit's statistical errors leave out the pixel sampling of a lobe a few pixels wide and
    # the lobe's departure from cos^n; 1 % (height) and 2 % (width) are what those amount to on clean scans.
    return _StreakData(s, th, st.theta_sigma_rad, la,
                       np.where(good, np.hypot(rel, AMPLITUDE_RELATIVE_FLOOR), np.inf),
                       np.where(lm_good, np.log(st.lobe_exponent), np.nan),
                       np.where(lm_good, np.hypot(lm_sig, WIDTH_RELATIVE_FLOOR), np.inf))


def _model_geometry(P, fits, data, eye):
    """Per cylinder, for a light at P: (theta*, ln cos beta at theta*, ln q, ln r, d ln r / d theta) of every
    streak sample."""
    out = []
    e = 2e-3
    for f, d in zip(fits, data):
        ts = _peak_theta(f, d.s, d.theta, P, eye)
        c0 = _cos_beta(f, d.s, ts, P, eye)
        cp = _cos_beta(f, d.s, ts + e, P, eye)
        cm = _cos_beta(f, d.s, ts - e, P, eye)
        c0c = np.clip(c0, 1e-9, 1.0)
        q = np.clip(-(cp - 2 * c0 + cm) / (e * e) / c0c, 1e-6, None)
        r = np.linalg.norm(P - f.surface_point(d.s, ts), axis=-1)
        rp = np.linalg.norm(P - f.surface_point(d.s, ts + e), axis=-1)
        rm = np.linalg.norm(P - f.surface_point(d.s, ts - e), axis=-1)
        out.append((ts, np.log(c0c), np.log(q), np.log(r), (np.log(rp) - np.log(rm)) / (2 * e)))
    return out


def _centre_shift(kappa, log_n, lq, dlr):
    """How far the lobe's fitted centre lies from theta* (rad): the intensity across the cylinder is
    L(r(theta)) cos^n(beta(theta)), and L ~ r^-kappa falls off on one side, so its maximum is where
    n d ln cos(beta)/d theta = kappa d ln r/d theta: theta* - kappa (d ln r/d theta) / (n q) to first order
    (n q the curvature of n ln cos(beta) at theta*).  About 0.1 mrad on the virtual lab's upright
    cylinders at 600 mm, which moved P by 0.1 mm (several of its stated 1-sigma at 320x240)."""
    return -kappa * dlr / (np.exp(log_n) * np.exp(lq))


def _model_blocks(params, fits, data, eye, r_ref, geometry=None):
    """Residual blocks (angles, log amplitudes, log lobe widths) of the full streak model.

    ``params`` = [P (3), kappa, then per cylinder ln A_i, ln n_i].  Model per
    sample k of cylinder i, with theta* the angle where cos(beta) peaks on the
    cross-section at s_k (for the light at P) and c_k = cos(beta) there:

        theta_k   = theta*                              (the streak's centre)
        a_k       = A_i (r_k / r_ref)^-kappa c_k^n_i     (its peak above the diffuse level)
        m_k       = n_i q_k,  q_k = -(d^2 cos beta / d theta^2) / cos beta at theta*

    a_k: eq. (1)'s specular term at the peak, Rs L(r) cos^n(beta), with L(r)
    locally a power of r (kappa shared by the cylinders: one lamp); m_k: the
    width of the lobe across the cylinder, whose curvature in theta is n_i q_k
    (q_k is 1 up to the surface's motion relative to the light and the eye).
    """
    P = np.asarray(params[:3], float)
    kappa = float(params[3])
    geo = geometry if geometry is not None else _model_geometry(P, fits, data, eye)
    out_t, out_a, out_m = [], [], []
    for i, (d, (ts, lc, lq, lr, dlr)) in enumerate(zip(data, geo)):
        log_A, log_n = params[4 + 2 * i], params[5 + 2 * i]
        out_t.append((d.theta - ts - _centre_shift(kappa, log_n, lq, dlr)) / d.theta_sigma)
        pred_a = log_A - kappa * (lr - np.log(r_ref)) + np.exp(log_n) * lc
        out_a.append(np.where(np.isfinite(d.log_amplitude), (d.log_amplitude - pred_a) / d.log_amplitude_sigma, 0.0))
        out_m.append(np.where(np.isfinite(d.log_m), (d.log_m - log_n - lq) / d.log_m_sigma, 0.0))
    return np.concatenate(out_t), np.concatenate(out_a), np.concatenate(out_m)


def _model_jacobian(params, fits, data, eye, r_ref, weights, step_mm: float = 1e-3):
    """Jacobian of the weighted residuals: central differences in P, closed form in the lobe parameters."""
    params = np.asarray(params, float)
    k = len(fits)
    geo = _model_geometry(params[:3], fits, data, eye)
    n_t = sum(d.s.size for d in data)
    rows = 3 * n_t
    J = np.zeros((rows, params.size))
    for j in range(3):
        h = np.zeros(params.size)
        h[j] = step_mm
        bp = _model_blocks(params + h, fits, data, eye, r_ref)
        bm = _model_blocks(params - h, fits, data, eye, r_ref)
        J[:, j] = np.concatenate([(a - b) * w for a, b, w in zip(bp, bm, weights)]) / (2 * step_mm)
    off = 0
    for i, (d, (ts, lc, lq, lr, dlr)) in enumerate(zip(data, geo)):
        m = d.s.size
        # the angle rows through the lobe's centre shift (linear in kappa, proportional to 1/n)
        sl_t = slice(off, off + m)
        shift = _centre_shift(params[3], params[5 + 2 * i], lq, dlr)
        J[sl_t, 3] = weights[0] * dlr / (np.exp(params[5 + 2 * i]) * np.exp(lq)) / d.theta_sigma
        J[sl_t, 5 + 2 * i] = weights[0] * shift / d.theta_sigma
        sl_a = slice(n_t + off, n_t + off + m)
        sl_m = slice(2 * n_t + off, 2 * n_t + off + m)
        ok_a = np.isfinite(d.log_amplitude)
        ok_m = np.isfinite(d.log_m)
        inv_a = np.where(ok_a, weights[1] / d.log_amplitude_sigma, 0.0)
        J[sl_a, 3] = inv_a * (lr - np.log(r_ref))
        J[sl_a, 4 + 2 * i] = -inv_a
        J[sl_a, 5 + 2 * i] = -inv_a * np.exp(params[5 + 2 * i]) * lc
        J[sl_m, 5 + 2 * i] = -np.where(ok_m, weights[2] / d.log_m_sigma, 0.0)
        off += m
    return J


def _model_initial(P, fits, data, eye, r_ref):
    """Per-cylinder ln A_i, ln n_i for a light at P (kappa = 1): closed form from the samples."""
    out = [1.0]
    for f, d in zip(fits, data):
        ts = _peak_theta(f, d.s, d.theta, P, eye)
        c0 = np.clip(_cos_beta(f, d.s, ts, P, eye), 1e-9, 1.0)
        r = np.linalg.norm(P - f.surface_point(d.s, ts), axis=-1)
        lm = d.log_m[np.isfinite(d.log_m)]
        log_n = float(np.median(lm)) if lm.size else np.log(100.0)
        la = d.log_amplitude + np.log(r / r_ref) - np.exp(log_n) * np.log(c0)
        la = la[np.isfinite(la)]
        out += [float(np.median(la)) if la.size else 0.0, log_n]
    return np.asarray(out)


def light_position_streak_model(observations: Sequence[CylinderObservation], eye_mm, *, reason: str = "",
                                progress=None, cancel=None) -> LightPositionResult:
    """The light position from everything the streaks show: their angles, intensities and widths.

    For layouts whose three highlight planes meet in a line (the construction
    of METHOD §3 is ill-conditioned), the streaks still locate the light: along
    each streak the highlight is brightest where the half vector is orthogonal
    to the axis, and it fades on both sides at a rate set by the distances to
    the light and the eye and by the lobe's sharpness n, which the lobe's width
    across the cylinder measures.  The parameters are P, one shared exponent
    kappa of L(r) ~ r^-kappa and, per cylinder, the lobe's amplitude and n;
    residuals are those of :func:`_model_blocks` (soft-L1 against stray
    samples).  Each block's weights are scaled by its reduced chi-square (never
    below 1), so a lobe that is not quite Phong widens the uncertainty instead
    of biasing the estimate confidently; the covariance is Gauss-Newton on the
    scaled blocks plus the cylinder fits' covariances propagated linearly.

    Parameters
    ----------
    observations : per-cylinder fit and detected streak (all required).
    eye_mm : (3,) viewpoint E.
    reason : why this model was chosen (recorded in the result).

    Raises
    ------
    GeometryError
        Fewer than three cylinders, a cylinder without a streak, a singular fit.
    """
    eye = np.asarray(eye_mm, dtype=np.float64)
    obs = list(observations)
    names = [o.name for o in obs]
    if len(obs) < 3:
        check_layout(np.zeros((len(obs), 3)), names, [])
    for o in obs:
        if o.streak is None:
            raise GeometryError(f"{o.name} has no detected highlight streak; the streak model needs one on every "
                                "cylinder")
    fits = [o.fit for o in obs]
    streaks = [o.streak for o in obs]
    planes = _paper_planes(obs, eye)
    nrm = np.array([p.normal for p in planes])
    ang = plane_angles_deg(nrm)
    sv = np.linalg.svd(nrm, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    P_paper = intersect_planes(nrm, np.array([p.point_mm for p in planes]))
    centres = np.array([f.axis_point_mm for f in fits])
    scale = float(np.median(np.linalg.norm(centres - eye, axis=1)))
    if not np.all(np.isfinite(P_paper)) or np.linalg.norm(P_paper - eye) > 20 * scale:
        P_paper = eye + 0.5 * (centres.mean(axis=0) - eye)
    report(progress, 0.1, "streak model: fitting the streak angles")
    check(cancel)
    # (bounded work: on a layout the streaks do not determine, the solve wanders along the loose direction)
    ang_sol = least_squares(_streak_residuals, P_paper, args=(fits, streaks, eye), loss="soft_l1", f_scale=3.0,
                            x_scale=np.full(3, 10.0), diff_step=1e-6, max_nfev=100)
    P0 = ang_sol.x
    data = [_streak_data(f, st, eye) for f, st in zip(fits, streaks)]
    r_ref = float(np.median(np.linalg.norm(centres - P0, axis=1)))
    weights = np.ones(3)

    def resid(p, fits_=fits, w=weights):
        blocks = _model_blocks(p, fits_, data, eye, r_ref)
        return np.concatenate([b * wi for b, wi in zip(blocks, w)])

    def jac(p):
        return _model_jacobian(p, fits, data, eye, r_ref, weights)

    k = len(obs)
    lo = np.concatenate([np.full(3, -np.inf), [0.0], np.tile([-np.inf, np.log(1.0)], k)])
    hi = np.concatenate([np.full(3, np.inf), [4.0], np.tile([np.inf, np.log(1e5)], k)])
    x0 = np.concatenate([P0, _model_initial(P0, fits, data, eye, r_ref)])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    xs = np.concatenate([np.full(3, 10.0), [0.1], np.full(2 * k, 0.1)])
    chi2 = np.ones(3)
    for rnd in range(3):
        check(cancel)
        report(progress, 0.2 + 0.15 * rnd, "streak model: fitting angles, intensities and widths")
        sol = least_squares(resid, x0, jac=jac, bounds=(lo, hi), loss="soft_l1", f_scale=3.0, x_scale=xs,
                            max_nfev=60)
        x0 = sol.x
        blocks = _model_blocks(x0, fits, data, eye, r_ref)
        used = [np.abs(b) > 0 for b in blocks]
        new = np.array([max(1.0, float(np.median(b[u] ** 2) / 0.455)) if u.sum() > 3 else 1.0
                        for b, u in zip(blocks, used)])
        # the median of chi-square(1) is 0.455: a robust reduced chi-square per block
        if np.allclose(new, chi2, rtol=0.05):
            chi2 = new
            break
        chi2 = new
        weights[:] = 1.0 / np.sqrt(chi2)
    x = x0
    r = resid(x)
    scale_r = 1.4826 * np.median(np.abs(r[np.abs(r) > 0]))
    inl = np.abs(r) <= max(4.0 * scale_r, 4.0)
    J = jac(x)
    # A cylinder whose streak is saturated throughout has no intensity samples: its lobe parameters do not
    # enter the residuals (zero columns) and are left out of the covariance, so P rests on what remains.
    live = np.abs(J[inl]).sum(axis=0) > 0
    live[:3] = True
    Ji = J[inl][:, live]
    JTJ = Ji.T @ Ji
    try:
        JTJ_inv_l = np.linalg.inv(JTJ)
    except np.linalg.LinAlgError:
        JTJ_inv_l = np.full(JTJ.shape, np.inf)
    JTJ_inv = np.zeros((x.size, x.size))
    JTJ_inv[np.ix_(live, live)] = JTJ_inv_l
    Ji = J[inl]
    cov = JTJ_inv.copy()
    report(progress, 0.8, "streak model: propagating the cylinder fits' uncertainty")
    cov = _cylinder_fits_propagated(cov, fits, lambda i, fits_i: resid(x, fits_i), JTJ_inv, Ji, inl, cancel)
    P = x[:3]
    cov_P = cov[:3, :3]
    t_blk, a_blk, m_blk = _model_blocks(x, fits, data, eye, r_ref)
    counts = [st.sample_count for st in streaks]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    dist = np.array([pl.normal @ (P - pl.point_mm) for pl in planes])
    per_cyl_rms = [float(np.sqrt(np.mean((t_blk[offsets[i]:offsets[i + 1]] * streaks[i].theta_sigma_rad) ** 2)))
                   for i in range(k)]
    reports = [CylinderReport(o, pl, float(dd), rr) for o, pl, dd, rr in zip(obs, planes, dist, per_cyl_rms)]
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    lobes = [{"name": names[i], "n": float(np.exp(x[5 + 2 * i])),
              "n_sigma": float(np.exp(x[5 + 2 * i]) * sig[5 + 2 * i]),
              "amplitude": float(np.exp(x[4 + 2 * i])),
              "intensity_samples": int(np.isfinite(data[i].log_amplitude).sum()),
              "width_samples": int(np.isfinite(data[i].log_m).sum())} for i in range(k)]
    report(progress, 1.0, "streak model done")
    return LightPositionResult(
        P, cov_P, "streak-model", cond, ang, float(np.sqrt(np.mean(t_blk[used[0]] ** 2))),
        "standard errors of the streak centres (normalised angular residual)", int(inl.sum()), int((~inl).sum()),
        P_paper,
        "Gauss-Newton covariance of the full streak model (angles, intensities, lobe widths; each block scaled by "
        "its robust reduced chi-square, at least 1), plus the cylinder fits' covariances propagated linearly",
        reports, eye,
        extra={"model_reason": reason, "model_lobes": lobes, "model_L_exponent": float(x[3]),
               "model_L_exponent_sigma": float(sig[3]),
               "model_block_reduced_chi2": {"angles": float(chi2[0]), "intensities": float(chi2[1]),
                                            "widths": float(chi2[2])},
               "angles_only_position_mm": P0.tolist()})


def observe_cylinders(scan, masks: Sequence[np.ndarray], endpoints_px: Optional[Sequence] = None, *,
                      names: Optional[Sequence[str]] = None, detect: bool = True, pick_sigma_px: float = 0.5,
                      on_error=None, normals=None, progress=None, cancel=None) -> list:
    """Fit each cylinder, detect its streak and set its endpoints.

    Parameters
    ----------
    scan : Scan
    masks : one (H, W) bool mask per cylinder.
    endpoints_px : per cylinder ``None`` (detect) or ``[[u1, v1], [u2, v2]]`` (the user's pick).
    names : names used in messages (default "cylinder 1", ...).
    detect : detect the streak even where endpoints are given (needed by the streak method).
    on_error : optional callable ``on_error(i, exc)``; given, a cylinder that fails
        (:class:`GeometryError`) is reported to it and its entry is ``None``, so that
        every cylinder's problem is known at once (the calibration wizard lists them);
        without it the first failure raises.
    normals : GridNormals, optional; :func:`normals_from_grid` of the scan if the caller has it.

    Raises
    ------
    GeometryError
        A region that is not a cylinder, a cylinder without a highlight, a bad endpoint.
    """
    k = len(masks)
    names = list(names) if names is not None else [f"cylinder {i + 1}" for i in range(k)]
    endpoints_px = list(endpoints_px) if endpoints_px is not None else [None] * k
    valid = scan.valid()
    gn = normals if normals is not None else normals_from_grid(scan.points_mm, valid, scan.viewpoint_mm)
    out = []
    for i, (mask, name) in enumerate(zip(masks, names)):
        check(cancel)
        sp = sub_progress(progress, i / k, (i + 1) / k)
        try:
            out.append(_observe_one(scan, gn, valid, mask, name, endpoints_px[i], detect, pick_sigma_px, sp, cancel))
        except GeometryError as exc:
            if on_error is None:
                raise
            on_error(i, exc)
            out.append(None)
    return out


def _observe_one(scan, gn, valid, mask, name, picks, detect, pick_sigma_px, progress, cancel) -> CylinderObservation:
    """One cylinder of :func:`observe_cylinders`: fit, streak, endpoints."""
    mask = np.asarray(mask, bool)
    use = mask & valid
    nrm = gn.normals[use]
    good = gn.reliable[use]
    pts = scan.points_mm[use]
    # Normals near the silhouette and the mask's rim are biased; the axis
    # direction comes from the reliable ones, the fit uses every point.
    fit = fit_cylinder(pts, np.where(good[:, None], nrm, np.nan), name=name, viewpoint_mm=scan.viewpoint_mm,
                       progress=sub_progress(progress, 0.0, 0.2), cancel=cancel)
    px = cylinder_pixels(scan, mask, fit)
    streak = None
    if detect or picks is None:
        streak = detect_streak(scan, mask, fit, name=name, pixels=px, progress=sub_progress(progress, 0.2, 1.0),
                               cancel=cancel)
    if picks is not None:
        ep = endpoints_from_pixels(scan, mask, fit, picks, name=name, pick_sigma_px=pick_sigma_px, pixels=px)
    else:
        ep = streak.endpoints
    return CylinderObservation(name, fit, ep, streak)


def estimate_light_position(scan, masks: Sequence[np.ndarray], endpoints_px: Optional[Sequence] = None, *,
                            method: str = "streak", names: Optional[Sequence[str]] = None, normals=None,
                            progress=None, cancel=None) -> LightPositionResult:
    """The light position from a scan of three or more cylinders.

    Parameters
    ----------
    scan : Scan
    masks : (H, W) bool mask per cylinder (at least three).
    endpoints_px : optional per-cylinder endpoint picks ``[[u1, v1], [u2, v2]]`` or ``None``.
    method : "streak" (default, whole streaks) or "paper" (the three-plane construction).
    normals : GridNormals, optional; :func:`normals_from_grid` of the scan if the caller has it
        (for instance ``segment_cylinders(scan).normals``).

    Returns
    -------
    LightPositionResult
    """
    if method not in ("streak", "paper"):
        raise GeometryError(f"unknown light-position method {method!r}: use 'streak' or 'paper'")
    names = list(names) if names is not None else [f"cylinder {i + 1}" for i in range(len(masks))]
    if len(masks) < 3:
        check_layout(np.zeros((len(masks), 3)), names, [])
    report(progress, 0.0, "fitting cylinders")
    obs = observe_cylinders(scan, masks, endpoints_px, names=names, detect=(method == "streak"), normals=normals,
                            progress=sub_progress(progress, 0.0, 0.7), cancel=cancel)
    eye = scan.viewpoint_mm
    if method == "paper":
        try:
            res = light_position_paper(obs, eye, progress=sub_progress(progress, 0.7, 1.0), cancel=cancel)
            check_determined(res, obs, eye)
        except GeometryError as exc:
            if any(o.streak is None for o in obs) or "at least three cylinders" in str(exc):
                raise
            raise GeometryError(f"{exc}. (The default method, streak, fits the full streak model for such layouts: "
                                "run without --method paper)") from None
        res.scan_id = scan.meta.scan_id
        return res
    try:
        res = light_position_streak(obs, eye, progress=sub_progress(progress, 0.7, 0.85), cancel=cancel)
        check_determined(res, obs, eye)
    except GeometryError as exc:
        # The three planes meet in a line (or the angles alone leave P loose): the streaks' intensities
        # and widths still locate the light along that line.  Refuse only if they do not either.
        reason = str(exc)
        res = light_position_streak_model(obs, eye, reason=reason, progress=sub_progress(progress, 0.85, 1.0),
                                          cancel=cancel)
        check_determined(res, obs, eye, model=True)
    res.scan_id = scan.meta.scan_id
    return res


#: Largest 1-sigma uncertainty of P accepted, as a fraction of the cylinders' distance from the digitizer.
MAX_RELATIVE_UNCERTAINTY = 0.25


def check_determined(res: LightPositionResult, observations: Sequence[CylinderObservation], eye_mm,
                     max_relative_uncertainty: float = MAX_RELATIVE_UNCERTAINTY, model: bool = False) -> None:
    """Raise :class:`GeometryError` for an estimate the layout leaves undetermined.

    The planes can pass the angle and conditioning tests of :func:`check_layout`
    and still meet far from where they should: when they nearly share one
    direction, small errors of the streaks move their intersection along it
    without bound (metres, in the cases seen).  The covariance says so; an
    estimate whose largest 1-sigma uncertainty is above
    ``max_relative_uncertainty`` (25 %) of the cylinders' distance from the
    digitizer, or which is not finite, is refused with the direction it is
    loose along and what to change.  (Coarse hand-picked endpoints with the
    paper's construction reach about 20 % on a compact layout: accepted, with
    that uncertainty.)  ``model``: the estimate is the full streak model's
    (:func:`light_position_streak_model`), and the message says that even the
    streaks' intensities leave P loose.
    """
    eye = np.asarray(eye_mm, dtype=np.float64)
    centres = np.array([o.fit.axis_point_mm for o in observations], dtype=np.float64)
    scale = float(np.median(np.linalg.norm(centres - eye, axis=1)))
    P = np.asarray(res.position_mm, dtype=np.float64)
    cov = np.asarray(res.covariance_mm2, dtype=np.float64)
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(cov))):
        raise GeometryError("the light-position solve did not converge to a finite point: check that each cylinder "
                            "region holds one whole cylinder with its streak, then spread the cylinders apart "
                            "(sideways and in depth) and tilt them differently")
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    sigma = float(np.sqrt(max(w[-1], 0.0)))
    if sigma > max_relative_uncertainty * scale:
        d = v[:, -1] * (1.0 if v[np.argmax(np.abs(v[:, -1])), -1] >= 0 else -1.0)
        if model:
            raise GeometryError(
                f"the cylinders do not locate the light: the three highlight planes meet in a line, and even the full "
                f"streak model (the streaks' angles, intensities and widths) leaves P = [{P[0]:.0f}, {P[1]:.0f}, "
                f"{P[2]:.0f}] mm uncertain by ±{sigma:.0f} mm (1 sigma) along [{d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}], "
                f"more than {100 * max_relative_uncertainty:.0f} % of the cylinders' distance ({scale:.0f} mm): "
                "move the lamp sideways, away from that line (or bring it closer), or tilt one cylinder the other "
                "way (about 20 degrees, so that the axes are not all in one plane), so that the streaks cross the "
                "cylinders at different heights")
        raise GeometryError(
            f"the cylinders do not locate the light: P = [{P[0]:.0f}, {P[1]:.0f}, {P[2]:.0f}] mm is uncertain by "
            f"±{sigma:.0f} mm (1 sigma) along [{d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}], more than "
            f"{100 * max_relative_uncertainty:.0f} % of the cylinders' distance ({scale:.0f} mm): their highlight "
            "planes nearly share that direction, so they meet in a line rather than a point; spread the cylinders "
            "farther apart (sideways and in depth), tilt them differently (about 20 degrees, not all in one plane) "
            "or bring the lamp closer"
            + ("; the endpoints picked by hand are coarse: pick them more precisely (zoom in) or use the streak "
               "method" if any(o.endpoints.source == "user" for o in observations) else ""))
