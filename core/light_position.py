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
from .errors import GeometryError
from .grid_mesh import normals_from_grid
from .highlight_streak import (HighlightStreak, StreakEndpoints, cylinder_pixels, detect_streak,
                               endpoints_from_pixels)
from .light_model import Light
from .light_budget import position_budget
from .progress import check, report, sub_progress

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
    sol = least_squares(_streak_residuals, P0, args=(fits, streaks, eye), loss="soft_l1", f_scale=3.0,
                        x_scale=np.full(3, 10.0), diff_step=1e-6)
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
    for i, f in enumerate(fits):
        check(cancel)
        Jc = np.zeros((r.size, 5))
        for k in range(5):
            h = np.zeros(5)
            step = max(float(np.sqrt(max(f.covariance[k, k], 0.0))), 1e-6)
            h[k] = step
            fp = list(fits)
            fm = list(fits)
            fp[i] = f.perturbed(h)
            fm[i] = f.perturbed(-h)
            sl = slice(offsets[i], offsets[i + 1])
            Jc[sl, k] = (_streak_residuals(P, [fp[i]], [streaks[i]], eye)
                         - _streak_residuals(P, [fm[i]], [streaks[i]], eye)) / (2 * step)
        G = -JTJ_inv @ Ji.T @ Jc[inl]
        cov = cov + G @ f.covariance @ G.T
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
    if method == "paper":
        res = light_position_paper(obs, scan.viewpoint_mm, progress=sub_progress(progress, 0.7, 1.0), cancel=cancel)
    else:
        res = light_position_streak(obs, scan.viewpoint_mm, progress=sub_progress(progress, 0.7, 1.0), cancel=cancel)
    res.scan_id = scan.meta.scan_id
    check_determined(res, obs, scan.viewpoint_mm)
    return res


#: Largest 1-sigma uncertainty of P accepted, as a fraction of the cylinders' distance from the digitizer.
MAX_RELATIVE_UNCERTAINTY = 0.25


def check_determined(res: LightPositionResult, observations: Sequence[CylinderObservation], eye_mm,
                     max_relative_uncertainty: float = MAX_RELATIVE_UNCERTAINTY) -> None:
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
    that uncertainty.)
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
        raise GeometryError(
            f"the cylinders do not locate the light: P = [{P[0]:.0f}, {P[1]:.0f}, {P[2]:.0f}] mm is uncertain by "
            f"±{sigma:.0f} mm (1 sigma) along [{d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}], more than "
            f"{100 * max_relative_uncertainty:.0f} % of the cylinders' distance ({scale:.0f} mm): their highlight "
            "planes nearly share that direction, so they meet in a line rather than a point; spread the cylinders "
            "farther apart (sideways and in depth), tilt them differently (about 20 degrees, not all in one plane) "
            "or bring the lamp closer"
            + ("; the endpoints picked by hand are coarse: pick them more precisely (zoom in) or use the streak "
               "method" if any(o.endpoints.source == "user" for o in observations) else ""))
