"""Interreflection compensation: model the interreflected light, subtract it, refit (METHOD §8).

Detection by exclusion (METHOD §5.1) fails when interreflection touches the
whole region (nothing clean is left on the cosine curve) and leaves a bias
where the extra light is too weak to flag but not to ignore (a dark channel
beside a bright neighbour).  The paper's remedy, built here, is a loop:

1. fit every region (:func:`~reflectlab.core.reflectance.fit_prepared`, with
   the region's :class:`~reflectlab.core.reflectance.FitSettings`: the
   estimator is explicit, and so is the interreflection detection: it runs on
   the uncompensated scan, to start the loop from materials that
   interreflection has not biased, and by default not after: the pixels it
   flagged come back once their excess is modelled (``detection_iterations``);
2. render the interreflected part of every observed region pixel from the
   current materials (:func:`~reflectlab.core.render.render_points`, 1-3
   bounces, physical mode) on the scan's own mesh
   (:func:`~reflectlab.core.grid_mesh.mesh_from_grid` of the whole scan, so
   visibility between all surfaces the digitizer saw is traced);
3. subtract it from the observed intensity and refit;
4. repeat until no parameter changes by more than ``tolerance`` (relative,
   default 1e-4) from one iteration to the next.

The fixed point is the material whose direct light plus modelled
interreflection reproduces the scan.  With reflectances below 1 the map is a
contraction (each iteration shrinks the error by about the interreflected
fraction, 5-20 %), so 3-6 iterations reach 1e-4.  A change that grows three
iterations running is divergence: :class:`~reflectlab.core.errors.FitError`
says so, with what to check.  Every iteration uses the same Monte Carlo
samples (same seed), so the loop converges on one deterministic estimate and
the change per iteration measures the loop, not render noise.

Which surfaces carry which material
-----------------------------------
* Each region (mask) has one uniform material, refitted every iteration; the
  fit of every region feeds the others' interreflection.
* The unmarked rim around a region (``rim_px``, default 4 px: a user's brush
  stays off the silhouette) is the same surface and takes the region's
  material.
* Every other surface the scan saw (*surroundings*) also lights the regions;
  ``surroundings`` says how it is modelled, and the result records it:
  ``"fitted"`` (default): the per-pixel diffuse albedo I / (L cos alpha) of
  its usable pixels (lit, unshadowed, beta > beta_t, unsaturated) is
  clustered (k-means, up to ``surroundings_clusters`` colours); each cluster
  is a matte material whose Rd is the median albedo of its pixels, itself
  compensated every iteration on a sample of its pixels
  (Rd = median of I / (L cos alpha + G), G the gathered irradiance term);
  pixels without a usable albedo take the cluster of the nearest one.
  A :class:`~reflectlab.core.material.Material` (``"stated"``): the user's
  material for all of it.  ``"none"``: it blocks light but reflects none.

Render noise
------------
The interreflected term is smooth over a uniform region, so it is gathered on
a lattice of receivers (every ``receiver_step_px``-th pixel, chosen to give
about 4000 receivers per region) with ``samples`` stratified directions each
(a rank-1 lattice per receiver), and carried to every pixel of the region by
a Gaussian-weighted mean of the receivers of that region (sigma = the step; a
wider one blurs the steep rise of the interreflection towards a contact and
biased Rd by 0.8 % on the paper's pair at 200x150).  The highlight's tails, from
which n and Rs come, are sensitive to the noise left in what is subtracted:
128 samples (the default) kept Rs within 2.2 % where 64 left 3 %.
The fit averages it over thousands of pixels, so the Monte Carlo noise left
in Rd is far below 0.1 %.  The rays start ``epsilon_mm`` off the surface,
chosen from the scan's range noise (5 sigma) and pitch, so that noise bumps
of a surface do not reflect its own light back as false interreflection.

Limits (what the model does not contain)
----------------------------------------
Light from surfaces the digitizer did not see is not in the model: the backs
of objects, anything outside the field of view, and the parts of a crevice
hidden from the viewpoint neither reflect light onto the regions nor block it.
A surrounding surface is matte in the model (its highlight is not reflected),
and its Rd comes from its own pixels; the scan mesh is single-sided and
as accurate as the scan (range noise, normals at grazing view).  Whatever is
left shows as the remaining residual (``remaining_excess_relative``).

``materials.json`` (format ``"reflectlab.materials"`` v1, :func:`save_materials`)::

    {"format": "reflectlab.materials", "version": 1, "scan_id": "...",
     "light_position_mm": [x, y, z],
     "materials": [                         # one per region, in the order given
        {... a complete "reflectlab.material" document (Rd, Rs, n, uncertainty,
             counts, residuals, settings; see reflectance.py) ...,
         "region_mask": "A.png",            # as given, or null
         "class_map": "materials.A.classes.png",
         "interreflection": {"mean_relative": [r, g, b],        # modelled / observed, mean
                             "remaining_excess_relative": [r, g, b]}}   # null without compensation
     ],
     "surroundings": {"source": "fitted" | "stated" | "none", "pixels": N, "rim_pixels": M,
                      "materials": [{"name": "surroundings_1", "Rd": [...], "Rs": [...], "n": 1.0,
                                     "pixels": k, "sampled_pixels": s}]},   # null without compensation
     "compensation": {"bounces": 3, "samples": 64, "receiver_step_px": 2, "tolerance": 1e-4,
                      "max_iterations": 10, "epsilon_mm": 0.9, "iterations": 4, "converged": true,
                      "cycle": false,     # true: settled into a 2-cycle of the fit's discrete choices
                      "change_per_iteration": [0.08, 0.007, 0.0006, 5e-05],
                      "history": [{"iteration": 0, "change": null,
                                   "regions": [{"Rd": [...], "Rs": [...], "n": 103.0,
                                                "interreflection_flagged": 1422, "detection": true}],
                                   "surroundings_Rd": [[...], ...]}, ...],
                      "interreflection_map": "materials.interreflection.npy",  # (H, W, 3) float32, NaN
                      "seconds": 21.3, "render_seconds": 15.2, "rays_cast": 123456,
                      "limits": "..."}}                                         # null without compensation

Without compensation (several regions fitted independently) ``surroundings``
and ``compensation`` are null and ``interreflection`` is null per material.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import List, Optional, Sequence, Union

import cv2
import hashlib

import numpy as np
from scipy import ndimage

from .errors import FitError, FormatError
from .grid_mesh import GridNormals, angular_pitch, face_ring_normals, mesh_from_grid, vertex_normals
from .imageio import write_png
from .jsonio import atomic_write_bytes, atomic_write_json, read_document
from .light_model import Light
from .limits import check_samples
from .material import Material, material_from_dict
from .progress import check, report, sub_progress
from .reflectance import FitSettings, ReflectanceFit, fit_prepared
from .render import render_points, render_scene_from_grid
from .scan import Scan
from .scan_io import npy_bytes
from .separation import DIFFUSE, INTERREFLECTION, UNUSABLE, PreparedRegion, prepare_region, region_normals, shadowed_pixels

PathLike = Union[str, os.PathLike]
MATERIALS_FORMAT = "reflectlab.materials"
MATERIALS_VERSION = 1
SURROUNDINGS = ("fitted", "none")
#: Smallest sigma (px) of the Gaussian that carries the receivers' interreflection to the pixels.
SMOOTH_MIN_PX = 1.0
#: A parameter has also converged when it moves by less than this fraction of its 1-sigma uncertainty
#: (the fits' discrete choices -- the n search, the below-curve pixels -- leave a wobble of that order).
SIGMA_FRACTION = 0.25
LIMITS = ("light from surfaces the digitizer did not see (backs of objects, outside the field of view, hidden "
          "parts of crevices) is not in the model; surrounding surfaces are modelled as matte")


@dataclass
class CompensationSettings:
    """Settings of the compensation loop (all recorded in the result).

    Attributes
    ----------
    bounces : int, orders of interreflection rendered (1-3).
    samples : int, stratified directions per receiver.
    receiver_step_px : int or None, lattice step of the receivers; None chooses
        it so that a region has about ``receivers_per_region`` receivers.
    receivers_per_region : int
    tolerance : float, stop when no parameter changes by more than this (relative).
    max_iterations : int, most compensated refits (convergence is expected in 3-6).
    surroundings : "fitted", "none" or a :class:`Material` (see the module docstring).
    surroundings_clusters : int, most colours of the fitted surroundings.
    surroundings_samples : int, pixels per surroundings cluster rendered to compensate its Rd.
    rim_px : int, unmarked pixels this close to a region take its material.
    detection_iterations : int, compensated iterations in which the detection runs
        (when the region's settings ask for it); later ones keep its last flags.  The
        default 0 runs it before compensation only: on compensated intensities its
        premise (extra light only adds) no longer holds -- what is left is the model's
        error, of either sign -- and a one-sided exclusion then keeps the pixels the
        model over-corrects (on the concave corner, flagging after compensation left
        Rd 4 % low).  Raise it when surfaces the digitizer did not see light the regions.
    seed : int, the Monte Carlo seed (the same every iteration).
    """

    bounces: int = 3
    samples: int = 128
    receiver_step_px: Optional[int] = None
    receivers_per_region: int = 4000
    tolerance: float = 1e-4
    max_iterations: int = 10
    surroundings: Union[str, Material] = "fitted"
    surroundings_clusters: int = 6
    surroundings_samples: int = 300
    rim_px: int = 4
    detection_iterations: int = 0
    seed: int = 0

    def source(self) -> str:
        return "stated" if isinstance(self.surroundings, Material) else str(self.surroundings)


@dataclass
class RegionResult:
    """One region: its final fit and what the compensation did to it.

    Attributes
    ----------
    name : str
    fit : ReflectanceFit, the final (compensated) fit.
    initial : ReflectanceFit, the fit before compensation (iteration 0).
    interreflection : (N, 3) modelled interreflected intensity per region pixel
        (the region's ``prepared.v/u`` order; zeros without compensation).
    mean_relative : (3,) mean modelled interreflection / observed intensity
        over the pixels used for Rd.
    remaining_excess_relative : (3,) mean of (I - modelled interreflection -
        Rd L cos alpha) / (Rd L cos alpha) over all unsaturated diffuse-only
        pixels, flagged or not: what the model still does not explain.
    prepared : PreparedRegion
    region_mask : str or None, the mask's file name (for the document).
    """

    name: str
    fit: ReflectanceFit
    initial: ReflectanceFit
    interreflection: np.ndarray
    mean_relative: Optional[np.ndarray]
    remaining_excess_relative: Optional[np.ndarray]
    prepared: PreparedRegion = field(repr=False)
    region_mask: Optional[str] = None

    def material(self) -> Material:
        return self.fit.material(self.name)


@dataclass
class CompensationResult:
    """Result of :func:`fit_regions` (with or without compensation).

    Attributes
    ----------
    regions : list of RegionResult, in the order given.
    compensated : bool
    settings : CompensationSettings or None
    iterations : int, compensated refits done.
    converged : bool, every parameter settled (relative ``tolerance``, or a quarter of its
        1-sigma), or the loop settled into a 2-cycle of the fit's discrete choices (``cycle``).
    cycle : bool
    changes : list of float, the largest relative parameter change of each iteration.
    history : list of dict, per iteration (0 = before compensation): each
        region's Rd, Rs, n, flagged pixels, whether detection ran; the
        surroundings' Rd.
    surroundings : dict or None, how the surfaces outside the regions were modelled.
    interreflection_map : (H, W, 3) float32 modelled interreflection at region pixels, NaN elsewhere.
    epsilon_mm : float, the rays' surface offset.
    seconds, render_seconds : float ; rays_cast : int
    scan_id : str ; light_position_mm : (3,)
    """

    regions: List[RegionResult]
    compensated: bool
    settings: Optional[CompensationSettings]
    iterations: int
    converged: bool
    changes: list
    history: list
    surroundings: Optional[dict]
    interreflection_map: Optional[np.ndarray] = field(default=None, repr=False)
    epsilon_mm: float = 0.0
    seconds: float = 0.0
    render_seconds: float = 0.0
    rays_cast: int = 0
    scan_id: str = ""
    light_position_mm: Optional[np.ndarray] = None

    def materials(self) -> List[Material]:
        return [r.material() for r in self.regions]

    def to_dict(self) -> dict:
        """The ``materials.json`` document (file names of the side files are added by :func:`save_materials`)."""
        mats = []
        for r in self.regions:
            doc = r.material().to_dict()
            doc["light_position_mm"] = np.asarray(self.light_position_mm).tolist()
            doc["region_mask"] = r.region_mask
            doc["interreflection"] = None if not self.compensated else {
                "mean_relative": np.asarray(r.mean_relative).tolist(),
                "remaining_excess_relative": np.asarray(r.remaining_excess_relative).tolist()}
            mats.append(doc)
        comp = None
        if self.compensated:
            st = self.settings
            comp = {"bounces": st.bounces, "samples": st.samples, "receiver_step_px": self._steps,
                    "tolerance": st.tolerance, "max_iterations": st.max_iterations,
                    "epsilon_mm": float(self.epsilon_mm), "iterations": self.iterations,
                    "converged": bool(self.converged), "cycle": bool(self.cycle),
                    "change_per_iteration": [float(c) for c in self.changes],
                    "history": self.history, "seconds": float(self.seconds),
                    "render_seconds": float(self.render_seconds), "rays_cast": int(self.rays_cast),
                    "limits": LIMITS}
        return {"format": MATERIALS_FORMAT, "version": MATERIALS_VERSION, "scan_id": self.scan_id,
                "light_position_mm": np.asarray(self.light_position_mm).tolist(), "materials": mats,
                "surroundings": self.surroundings, "compensation": comp}

    _steps: list = field(default_factory=list, repr=False)
    cycle: bool = False


# --------------------------------------------------------------------------- helpers
def _range_noise_mm(points: np.ndarray, valid: np.ndarray) -> float:
    """Range noise from second differences along rows (smooth surfaces: curvature is negligible per pixel)."""
    p = points.astype(np.float64)
    ok = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]
    d2 = np.linalg.norm(p[:, 2:] - 2 * p[:, 1:-1] + p[:, :-2], axis=2)[ok]
    if d2.size < 10:
        return 0.0
    # |a - 2b + c| of i.i.d. noise has sigma sqrt(6) per axis; the median of a 3-D norm of
    # (mostly along-the-ray) noise is about 0.6745 * sqrt(6) sigma.
    return float(np.median(d2) / (0.6745 * np.sqrt(6.0)))


def _fit(prep: PreparedRegion, st: FitSettings, intensity: Optional[np.ndarray], cancel,
         frozen: Optional[np.ndarray] = None):
    """fit_prepared on (compensated) intensities; falls back to no detection if it flags everything.

    ``frozen`` (N,) bool: the detection does not run; these pixels stay excluded as
    interreflection (class 3, counted as such), all others are used.
    """
    p = prep if intensity is None else replace(prep, intensity=intensity)
    if frozen is not None:
        fit = fit_prepared(replace(p, reliable=p.reliable & ~frozen), replace(st, interreflection_detection=False),
                           cancel=cancel)
        back = frozen & (fit.pixels.cls == UNUSABLE) & p.reliable
        fit.pixels.cls[back] = INTERREFLECTION
        fit.class_map[p.v[back], p.u[back]] = INTERREFLECTION
        n_back = int(back.sum())
        fit.counts["interreflection"] += n_back
        fit.counts["unusable"] -= n_back
        fit.counts["diffuse_only"] += n_back
        return fit, True
    try:
        return fit_prepared(p, st, cancel=cancel), st.interreflection_detection
    except FitError as exc:
        if not st.interreflection_detection or "detection flagged" not in str(exc):
            raise
    return fit_prepared(p, replace(st, interreflection_detection=False), cancel=cancel), False


def _params(fit: ReflectanceFit, st: FitSettings) -> np.ndarray:
    vals = [fit.Rd, fit.Rs] if st.highlight else [fit.Rd]
    out = np.concatenate([np.asarray(v, float) for v in vals])
    return np.append(out, fit.n) if st.highlight else out


def _sigmas(fit: ReflectanceFit, st: FitSettings) -> np.ndarray:
    vals = [fit.Rd_sigma, fit.Rs_sigma] if st.highlight else [fit.Rd_sigma]
    out = np.concatenate([np.asarray(v, float) for v in vals])
    out = np.append(out, fit.n_sigma) if st.highlight else out
    return np.where(np.isfinite(out), out, 0.0)


def _step_score(new: np.ndarray, old: np.ndarray, sigma: np.ndarray, tol: float) -> float:
    """Largest change in units of what counts as converged: tol relative, or SIGMA_FRACTION of the 1-sigma."""
    if new.size == 0:
        return 0.0
    allowed = np.maximum(tol * np.abs(old), SIGMA_FRACTION * sigma)
    return float(np.max(np.abs(new - old) / np.maximum(allowed, 1e-300)))


def _relative_change(new: np.ndarray, old: np.ndarray) -> float:
    if new.size == 0:
        return 0.0
    return float(np.max(np.abs(new - old) / np.maximum(np.abs(old), 1e-6)))


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 20) -> np.ndarray:
    """Cluster centres of rows of ``x`` (k-means++ start, Lloyd iterations)."""
    k = max(1, min(int(k), len(x)))
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d = np.min(((x[:, None, :] - np.array(centres)[None]) ** 2).sum(axis=2), axis=1)
        if d.sum() <= 0:
            break
        centres.append(x[rng.choice(len(x), p=d / d.sum())])
    c = np.array(centres)
    for _ in range(iterations):
        lab = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(axis=2), axis=1)
        new = np.array([x[lab == j].mean(axis=0) if (lab == j).any() else c[j] for j in range(len(c))])
        if np.allclose(new, c):
            break
        c = new
    lab = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(axis=2), axis=1)
    return c[np.unique(lab)]


def _spread(values: np.ndarray, has: np.ndarray, target: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian-weighted mean of ``values`` at pixels ``has`` evaluated at pixels ``target`` (bbox images).

    ``values`` (H, W, 3) is zero where ``has`` is False; a target with no
    receiver within about 3 sigma takes the nearest receiver's value.
    """
    w = has.astype(np.float64)
    ks = int(2 * np.ceil(3 * sigma_px) + 1)
    num = cv2.GaussianBlur(values, (ks, ks), sigma_px, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(w, (ks, ks), sigma_px, borderType=cv2.BORDER_CONSTANT)
    out = num / np.maximum(den, 1e-12)[..., None]
    lonely = target & (den < 1e-3)
    if lonely.any():
        _, idx = ndimage.distance_transform_edt(~has, return_indices=True)
        out[lonely] = values[idx[0][lonely], idx[1][lonely]]
    return out


# --------------------------------------------------------------------------- the fit
def fit_regions(scan: Scan, regions: Sequence[np.ndarray], light: Light,
                settings: Union[FitSettings, Sequence[FitSettings], None] = None, *, compensate: bool = True,
                compensation: Optional[CompensationSettings] = None, names: Optional[Sequence[str]] = None,
                region_masks: Optional[Sequence[str]] = None, progress=None, cancel=None) -> CompensationResult:
    """Fit one material per region, optionally compensating interreflection (see the module docstring).

    Parameters
    ----------
    scan : Scan
    regions : sequence of (H, W) bool masks, disjoint, each of uniform reflectance.
    light : Light with attenuation.
    settings : FitSettings for every region, or one per region (e.g. ``highlight=False``
        for a matte region); the estimator and the detection are taken from it.
    compensate : bool, run the compensation loop (False: independent fits).
    compensation : CompensationSettings
    names : region names (default ``region_1``, ...).
    region_masks : the masks' file names, recorded in the document.
    progress, cancel : see :mod:`reflectlab.core.progress`.

    Raises
    ------
    FitError
        Overlapping or empty regions, a fit that fails (with the region named),
        or a loop that diverges (with what to check).
    """
    t_start = time.perf_counter()
    att = light.require_attenuation()
    cs = compensation or CompensationSettings()
    n_reg = len(regions)
    if n_reg == 0:
        raise FitError("no region given: mark at least one region of uniform reflectance (--region MASK.png)")
    sts = list(settings) if isinstance(settings, (list, tuple)) else [settings or FitSettings()] * n_reg
    if len(sts) != n_reg:
        raise FitError(f"{len(sts)} fit settings for {n_reg} regions: give one per region or one for all")
    names = list(names) if names is not None else [f"region_{i + 1}" for i in range(n_reg)]
    if len(set(names)) != n_reg:
        raise FitError(f"region names must be unique, got {names}")
    masks_files = list(region_masks) if region_masks is not None else [None] * n_reg
    if compensate:
        if not (1 <= int(cs.bounces) <= 8):
            raise FitError(f"bounces must be between 1 and 8 for the compensation, got {cs.bounces}")
        check_samples(cs.samples, "the compensation's samples")
        check_samples(cs.surroundings_samples, "surroundings_samples")
        if int(cs.max_iterations) < 1 or not cs.tolerance > 0:
            raise FitError("samples and max_iterations must be at least 1 and the tolerance positive")
        if not isinstance(cs.surroundings, Material) and cs.surroundings not in SURROUNDINGS:
            raise FitError(f"surroundings must be 'fitted', 'none' or a material, got {cs.surroundings!r}")
    h, w = scan.shape
    label = np.full((h, w), -1, dtype=np.int64)
    for i, m in enumerate(regions):
        m = np.asarray(m, dtype=bool)
        if m.shape != (h, w):
            raise FitError(f"region {names[i]!r} is {m.shape[1] if m.ndim > 1 else '?'}x{m.shape[0]} pixels but "
                           f"the scan is {w}x{h}: masks must match the scan pixel for pixel")
        both = m & (label >= 0)
        if both.any():
            other = names[int(label[both][0])]
            raise FitError(f"regions {other!r} and {names[i]!r} overlap in {int(both.sum())} pixels: each pixel "
                           "can belong to one region of uniform reflectance only; erase the overlap from one mask")
        label[m] = i

    # -- iteration 0: the fits without compensation
    preps, fits, dets = [], [], []
    for i in range(n_reg):
        check(cancel)
        part = sub_progress(progress, 0.15 * i / n_reg, 0.15 * (i + 1) / n_reg)
        try:
            prep = prepare_region(scan, label == i, light.position_mm, att, progress=part, cancel=cancel)
            fit, det = _fit(prep, sts[i], None, cancel)
        except FitError as exc:
            raise FitError(f"region {names[i]!r}: {exc}") from None
        fit.light_position_mm = np.asarray(light.position_mm, float)
        preps.append(prep)
        fits.append(fit)
        dets.append(det)
    initial = list(fits)
    history = [_history_entry(0, None, fits, dets, [])]
    if not compensate:
        regs = [RegionResult(names[i], fits[i], fits[i], np.zeros((preps[i].size, 3)), None, None, preps[i],
                             masks_files[i]) for i in range(n_reg)]
        return CompensationResult(regs, False, None, 0, True, [], history, None, None, 0.0,
                                  time.perf_counter() - t_start, 0.0, 0, scan.meta.scan_id,
                                  np.asarray(light.position_mm, float))

    # -- the scan's mesh, its normals, and the material of every surface
    report(progress, 0.16, "scan mesh")
    eye = np.asarray(scan.viewpoint_mm, dtype=np.float64)
    valid = scan.valid()
    pitch = angular_pitch(scan.points_mm, eye, valid)
    vv, uu = np.nonzero(valid)
    nrm_pix, rel_pix = region_normals(scan.points_mm, valid, eye, vv, uu, pitch=pitch)
    normals = np.full((h, w, 3), np.nan)
    normals[vv, uu] = nrm_pix
    reliable = np.zeros((h, w), dtype=bool)
    reliable[vv, uu] = rel_pix
    mesh = mesh_from_grid(scan.points_mm, valid, eye)
    if mesh.faces.shape[0] == 0:
        raise FitError("the scan has no triangles to trace interreflection on: it needs neighbouring measured "
                       "pixels")
    vnormals = _checked_vertex_normals(mesh, vertex_normals(mesh, GridNormals(normals, None, None, reliable), eye),
                                       eye)
    rng_mm = np.linalg.norm(scan.points_mm[vv, uu].astype(np.float64) - eye, axis=1)
    noise = _range_noise_mm(scan.points_mm, valid)
    epsilon = float(max(5.0 * noise, 0.5 * pitch * float(np.median(rng_mm)), 0.05))

    region_any = label >= 0
    mat_label = label.copy()
    rim_pixels = 0
    if cs.rim_px > 0:
        # every vertex has a normal (face normals where the grid's fit has none, e.g. at silhouettes)
        full_normals = np.zeros((h, w, 3))
        full_normals[mesh.pixel_of_vertex[:, 0], mesh.pixel_of_vertex[:, 1]] = vnormals
        mat_label = _grow_rim(mat_label, valid, full_normals, scan.points_mm, eye, pitch, int(cs.rim_px))
        rim_pixels = int(((mat_label >= 0) & ~region_any).sum())
    rest = valid & (mat_label < 0)
    sur = _Surroundings(scan, cs, rest, normals, reliable, light, att, sts[0].beta_threshold_deg, pitch, n_reg,
                        cancel)
    mat_label[rest] = sur.label[rest]
    pv = mesh.pixel_of_vertex
    fl = mat_label[pv[mesh.faces, 0], pv[mesh.faces, 1]]              # (F, 3) label of each corner
    # A triangle whose corners lie on two different regions, or on a region and its surroundings,
    # bridges two objects that touch in the image (across a crevice seen at grazing view); it is no
    # surface, and lit it would shine on both.  Surroundings clusters may alternate pixel by pixel
    # on one surface, so triangles between them stay.
    in_region = (fl >= 0) & (fl < n_reg)
    bridge = in_region.any(axis=1) & (fl.min(axis=1) != fl.max(axis=1))
    faces = mesh.faces[~bridge]
    mesh = replace(mesh, faces=faces)
    face_mat = fl[~bridge, 0]

    # -- receivers: a lattice over each region's usable pixels, plus samples of the surroundings
    steps, rec_idx = [], []
    for i, prep in enumerate(preps):
        ok = prep.measured & prep.reliable & np.isfinite(prep.normals).all(axis=1)
        n_ok = int(ok.sum())
        step = cs.receiver_step_px or max(1, int(round(np.sqrt(n_ok / max(cs.receivers_per_region, 1)))))
        on = ok & (prep.v % step == step // 2) & (prep.u % step == step // 2)
        if on.sum() < 20:
            on = ok
        steps.append(int(step))
        rec_idx.append(np.flatnonzero(on))
    pts_r = [scan.points_mm[p.v[j], p.u[j]].astype(np.float64) for p, j in zip(preps, rec_idx)]
    nrm_r = [p.normals[j] for p, j in zip(preps, rec_idx)]
    # The receivers' own BRDF enters the interreflected light linearly,
    #     I_ind = Rd (.) G_d + Rs (.) G_s(n),
    # so each region's receivers are rendered once with a unit diffuse material (G_d) and,
    # for a region with a highlight, once with a unit lobe of its current n (G_s).  Rendered
    # with the region's own material instead, the sampler's choice between the cosine and the
    # lobe (by Rs / (Rd + Rs)) would flip some samples whenever Rs changed, and the loop would
    # wander at the level of the lobe's Monte Carlo noise instead of converging.
    n_sur = len(sur.materials())
    unit_d = n_reg + n_sur
    hl_regions = [i for i in range(n_reg) if sts[i].highlight]
    s_pts, s_nrm, s_mi = sur.receivers()
    blocks = [(pts_r[i], nrm_r[i], np.full(rec_idx[i].size, unit_d)) for i in range(n_reg)]
    blocks += [(pts_r[i], nrm_r[i], np.full(rec_idx[i].size, unit_d + 1 + k)) for k, i in enumerate(hl_regions)]
    blocks.append((s_pts, s_nrm, s_mi))
    all_pts = np.vstack([b[0] for b in blocks])
    all_nrm = np.vstack([b[1] for b in blocks])
    all_mi = np.concatenate([b[2] for b in blocks])
    bounds = np.cumsum([0] + [len(b[0]) for b in blocks])

    changes: list = []
    scores: list = []
    cycle = False
    states: list = []

    def cycle_score(k: int) -> float:
        now, before = states[k], states[k - 2]
        return max(_step_score(a, b, sg, cs.tolerance) for a, b, sg in zip(now[0], before[0], now[1]))
    # no detection on compensated data by default: every pixel flagged before comes back
    frozen = [np.zeros(p.size, dtype=bool) for p in preps] if cs.detection_iterations <= 0 else [None] * n_reg
    ind_pix = [np.zeros((p.size, 3)) for p in preps]
    render_s, rays = 0.0, 0
    converged = False
    it = 0
    for it in range(1, int(cs.max_iterations) + 1):
        check(cancel)
        frac0 = 0.2 + 0.75 * (it - 1) / cs.max_iterations
        report(progress, frac0, f"compensation iteration {it}: rendering interreflection")
        materials = [f.material(names[i]) for i, f in enumerate(fits)] + sur.materials()
        materials += [Material(np.ones(3), np.zeros(3), 1.0, "unit diffuse receiver")]
        materials += [Material(np.zeros(3), np.ones(3), fits[i].n, "unit lobe receiver") for i in hl_regions]
        scene = render_scene_from_grid(mesh, vnormals, face_mat, materials, light.position_mm, att, epsilon)
        res = render_points(scene, all_pts, all_nrm, all_mi, eye, bounces=cs.bounces, samples=cs.samples,
                            seed=cs.seed, cancel=cancel)
        render_s += res.seconds
        rays += res.rays_cast
        ind = res.indirect
        old = [_params(f, st) for f, st in zip(fits, sts)]
        old_sig = [_sigmas(f, st) for f, st in zip(fits, sts)]
        old_s = sur.params()
        new_fits, new_dets = [], []
        for i, prep in enumerate(preps):
            g = fits[i].Rd * ind[bounds[i]:bounds[i + 1]]
            if sts[i].highlight:
                k = n_reg + hl_regions.index(i)
                g = g + fits[i].Rs * ind[bounds[k]:bounds[k + 1]]
            ind_pix[i] = _region_field(prep, rec_idx[i], g, steps[i])
            freeze = frozen[i] if it > cs.detection_iterations else None
            try:
                fit, det = _fit(prep, sts[i], prep.intensity - ind_pix[i], cancel, freeze)
            except FitError as exc:
                raise FitError(f"region {names[i]!r}, compensation iteration {it}: {exc}") from None
            fit.light_position_mm = np.asarray(light.position_mm, float)
            new_fits.append(fit)
            new_dets.append(det)
        sur.update(ind[bounds[-2]:])
        change = max([_relative_change(_params(f, st), o) for f, st, o in zip(new_fits, sts, old)]
                     + [_relative_change(sur.params(), old_s)])
        score = max([_step_score(_params(f, st), o, sg, cs.tolerance)
                     for f, st, o, sg in zip(new_fits, sts, old, old_sig)]
                    + [_step_score(sur.params(), old_s, np.zeros_like(old_s), cs.tolerance)])
        if it == cs.detection_iterations and it > 0:
            # from here on the flags stay: the loop is then a smooth map of the parameters
            frozen = [f.pixels.cls == INTERREFLECTION for f in new_fits]
        fits, dets = new_fits, new_dets
        changes.append(change)
        scores.append(score)
        if not states:
            states.append(None)                      # index = iteration
        states.append(([_params(f, st) for f, st in zip(fits, sts)] + [sur.params()],
                       [_sigmas(f, st) for f, st in zip(fits, sts)] + [np.zeros_like(sur.params())]))
        history.append(_history_entry(it, change, fits, dets, sur.params_list()))
        if not np.isfinite(change) or not all(np.all(np.isfinite(_params(f, st))) for f, st in zip(fits, sts)):
            raise FitError(f"interreflection compensation, iteration {it}: the parameters are no longer finite; "
                           "check the light file (position, attenuation) and the region masks")
        if score <= 1.0 and it > cs.detection_iterations:
            converged = True
            break
        if it > cs.detection_iterations + 2 and cycle_score(it) <= 1.0:
            # The parameters alternate between two states (the fit's discrete choices -- the n
            # search, the lobe-tail rounds, the below-curve pixels -- switch with the input): the
            # loop has settled as far as the fit can resolve; the change above is that cycle's size.
            converged, cycle = True, True
            break
        growing = len(scores) >= 4 and scores[-1] > scores[-2] > scores[-3] > scores[-4]
        # Each iteration of a contraction shrinks the change; once the detection's flags are fixed, a
        # change larger than the first two (from no compensation to the first) means it does not contract.
        no_contraction = (it > max(cs.detection_iterations, 2) and change > max(changes[0], changes[1])
                          and change > 100 * cs.tolerance)
        if (growing or no_contraction) and it > cs.detection_iterations:
            high = [f"{names[i]} Rd [{', '.join(f'{x:.2f}' for x in f.Rd)}]" for i, f in enumerate(fits)
                    if np.any(np.asarray(f.Rd) > 1.0)]
            raise FitError(
                "interreflection compensation diverges: the largest parameter change per iteration does not shrink ("
                f"{', '.join(f'{c:.2g}' for c in changes)}): the interreflection modelled from the materials exceeds "
                "what the scan shows. Check the light file (position and attenuation), that each region is uniform, "
                "and the surroundings' material (fitted surroundings may include a light-coloured background the "
                "regions cannot see; state a material or use 'none')"
                + (f". Reflectances above 1 ({'; '.join(high)}) mean L(r) is too small: recalibrate the light colour "
                   "(reflectlab light-color)" if high else ""))
        report(progress, frac0 + 0.7 / cs.max_iterations, f"iteration {it}: change {change:.2g}")

    imap = np.full((h, w, 3), np.nan, dtype=np.float32)
    regs = []
    for i, prep in enumerate(preps):
        imap[prep.v, prep.u] = ind_pix[i]
        regs.append(RegionResult(names[i], fits[i], initial[i], ind_pix[i], *_residuals(prep, fits[i], ind_pix[i]),
                                 prep, masks_files[i]))
    surroundings = sur.to_dict()
    surroundings["rim_px"] = int(cs.rim_px)
    surroundings["rim_pixels"] = rim_pixels
    report(progress, 1.0, "compensated" if converged else "stopped at the iteration limit")
    out = CompensationResult(regs, True, cs, it, converged, changes, history, surroundings, imap, epsilon,
                             time.perf_counter() - t_start, render_s, rays, scan.meta.scan_id,
                             np.asarray(light.position_mm, float))
    out._steps = steps
    out.cycle = cycle
    return out


def _checked_vertex_normals(mesh, vn: np.ndarray, eye, max_angle_deg: float = 20.0) -> np.ndarray:
    """Vertex normals, the grid fit's where it agrees with the vertex's own triangles.

    The grid's smoothing windows do not stop at a crease without a depth jump (a cylinder
    standing on a table): there the fitted normal mixes both surfaces and turns by tens of
    degrees, which would light the foot of the cylinder as if it were the table.  The mean
    normal of the vertex's triangles (one pixel around it; noisier, but unbiased on average,
    which is what emission needs) replaces a fitted normal more than ``max_angle_deg`` away.
    """
    ring = face_ring_normals(mesh, eye)
    has_ring = np.any(ring != 0, axis=1)
    off = has_ring & (np.einsum("ij,ij->i", vn, ring) < np.cos(np.radians(max_angle_deg)))
    out = vn.copy()
    out[off] = ring[off]
    return out


def _grow_rim(label: np.ndarray, valid: np.ndarray, normals: np.ndarray, points: np.ndarray, eye, pitch: float,
              steps: int, max_angle_deg: float = 60.0, jump_ratio: float = 10.0) -> np.ndarray:
    """Extend each region's label over the unmarked rim of the same surface, one pixel per step.

    A pixel joins a neighbour's region only across a mesh edge (no depth jump) and where
    its normal is within ``max_angle_deg`` of the normal of the region pixel the growth
    started from (carried along, so that a chain of small turns cannot creep round a
    corner): the rim of a cylinder seen at grazing view joins the cylinder (its normals
    turn by up to about 50 degrees over a few pixels there), the table it stands on
    (90 degrees) does not.
    """
    lab = label.copy()
    nrm = np.nan_to_num(normals)
    seed = nrm.copy()
    pts = np.nan_to_num(points.astype(np.float64))
    rng = np.linalg.norm(pts - eye, axis=2)
    cos_max = np.cos(np.radians(max_angle_deg))
    h, w = lab.shape
    for _ in range(steps):
        grown, grown_seed = lab.copy(), seed.copy()
        for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            sv = slice(max(dv, 0), h + min(dv, 0)), slice(max(du, 0), w + min(du, 0))
            ds = slice(max(-dv, 0), h + min(-dv, 0)), slice(max(-du, 0), w + min(-du, 0))
            src = np.full_like(lab, -1)
            src[sv] = lab[ds]                       # label of the neighbour at (v - dv, u - du)
            ns = np.zeros_like(nrm)
            ns[sv] = seed[ds]
            ps = np.zeros_like(pts)
            ps[sv] = pts[ds]
            ok = ((grown < 0) & valid & (src >= 0) & (np.einsum("ijk,ijk->ij", nrm, ns) >= cos_max)
                  & (np.linalg.norm(pts - ps, axis=2) <= jump_ratio * pitch * rng))
            grown[ok] = src[ok]
            grown_seed[ok] = ns[ok]
        lab, seed = grown, grown_seed
    return lab


def _history_entry(it, change, fits, dets, sur_rd) -> dict:
    return {"iteration": it, "change": None if change is None else float(change),
            "regions": [{"Rd": np.asarray(f.Rd).tolist(), "Rs": np.asarray(f.Rs).tolist(), "n": float(f.n),
                         "interreflection_flagged": int(f.counts["interreflection"]),
                         "diffuse_used": int(f.counts["diffuse_used"]), "detection": bool(d)}
                        for f, d in zip(fits, dets)],
            "surroundings_Rd": sur_rd}


def _region_field(prep: PreparedRegion, idx: np.ndarray, values: np.ndarray, step: int) -> np.ndarray:
    """The receivers' interreflection carried to every pixel of the region (N, 3)."""
    v0, u0 = int(prep.v.min()), int(prep.u.min())
    hh, ww = int(prep.v.max()) - v0 + 1, int(prep.u.max()) - u0 + 1
    img = np.zeros((hh, ww, 3))
    has = np.zeros((hh, ww), dtype=bool)
    img[prep.v[idx] - v0, prep.u[idx] - u0] = values
    has[prep.v[idx] - v0, prep.u[idx] - u0] = True
    target = np.zeros((hh, ww), dtype=bool)
    target[prep.v - v0, prep.u - u0] = True
    field_img = _spread(img, has, target, float(max(step, SMOOTH_MIN_PX)))
    return field_img[prep.v - v0, prep.u - u0]


def _residuals(prep: PreparedRegion, fit: ReflectanceFit, ind: np.ndarray):
    cls = fit.pixels.cls
    kept = cls == DIFFUSE
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_rel = ind[kept].sum(axis=0) / np.maximum(prep.intensity[kept].sum(axis=0), 1e-300)
    diff = ((cls == DIFFUSE) | (cls == 3)) & ~prep.saturated
    model = fit.Rd * prep.L[diff] * prep.cos_alpha[diff][:, None]
    excess = ((prep.intensity[diff] - ind[diff] - model) / np.maximum(model, 1e-300)).mean(axis=0) \
        if diff.any() else np.full(3, np.nan)
    return mean_rel, excess


class _Surroundings:
    """The material of the surfaces outside the regions (see the module docstring)."""

    def __init__(self, scan, cs: CompensationSettings, rest, normals, reliable, light, att, beta_t, pitch, first,
                 cancel):
        h, w = scan.shape
        self.source = cs.source()
        self.first = first                      # material index of the first surroundings material
        self.label = np.full((h, w), -1, dtype=np.int64)
        self.pixels = int(rest.sum())
        self.unfitted = self.pixels
        self.rd = np.zeros((0, 3))
        self.counts: list = []
        self.sample_idx: list = []
        self._pts = np.zeros((0, 3))
        self._nrm = np.zeros((0, 3))
        self._I = np.zeros((0, 3))
        self._E = np.zeros((0, 3))
        self._mi = np.zeros(0, dtype=np.int64)
        self.stated = cs.surroundings if isinstance(cs.surroundings, Material) else None
        if self.source == "none" or self.pixels == 0:
            return
        if self.stated is not None:
            self.label[rest] = first
            self.unfitted = 0
            return
        # per-pixel albedo of the usable surroundings pixels
        eye = np.asarray(scan.viewpoint_mm, dtype=np.float64)
        P = np.asarray(light.position_mm, dtype=np.float64)
        vv, uu = np.nonzero(rest & reliable)
        pts = scan.points_mm[vv, uu].astype(np.float64)
        nrm = normals[vv, uu]
        to_l = P - pts
        r = np.linalg.norm(to_l, axis=1)
        l = to_l / r[:, None]
        v = eye - pts
        v /= np.linalg.norm(v, axis=1)[:, None]
        hv = l + v
        hv /= np.linalg.norm(hv, axis=1)[:, None]
        ca = np.einsum("ij,ij->i", nrm, l)
        cv = np.einsum("ij,ij->i", nrm, v)
        cb = np.einsum("ij,ij->i", nrm, hv)
        # Light and view both well off grazing: there a normal error of a few degrees (the grid's
        # normals at grazing view) or the surface's own interreflection (grazing light) would
        # dominate the albedo.
        ok = (ca >= 0.3) & (cv >= 0.3) & (cb < np.cos(np.radians(beta_t))) & ~scan.saturated()[vv, uu]
        if ok.any():
            shadow = shadowed_pixels(scan, pts[ok], nrm[ok], P, pitch, cancel=cancel)
            ok[np.flatnonzero(ok)[shadow]] = False
        I = scan.intensity()[vv, uu]
        E = att.L(r) * np.maximum(ca, 0.0)[:, None]            # direct irradiance term L cos(alpha)
        # An albedo above 1 reflects more than the surface receives: a normal the grid got wrong
        # (silhouettes, grazing view) or a highlight; such pixels say nothing about the colour.
        with np.errstate(invalid="ignore", divide="ignore"):
            ok &= np.all(I <= 1.0 * E, axis=1) & np.all(E > 0, axis=1)
        if ok.sum() < 10:
            # nothing usable to fit: the surroundings reflect nothing (recorded as such)
            self.source = "none (no usable pixel to fit)"
            return
        alb = I[ok] / E[ok]
        rng = np.random.default_rng([cs.seed, 7])
        sub = alb if len(alb) <= 20000 else alb[rng.choice(len(alb), 20000, replace=False)]
        centres = _kmeans(sub, cs.surroundings_clusters, rng)
        lab_ok = np.argmin(((alb[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
        keep = np.unique(lab_ok)
        remap = -np.ones(len(centres), dtype=np.int64)
        remap[keep] = np.arange(keep.size)
        lab_ok = remap[lab_ok]
        grid = np.full((h, w), -1, dtype=np.int64)
        ok_v, ok_u = vv[ok], uu[ok]
        grid[ok_v, ok_u] = lab_ok
        # A pixel without a usable albedo takes the cluster of the nearest one within a few pixels
        # (the same surface, e.g. its shadowed or grazing part); farther ones are left without
        # material (they block light but reflect none) and are counted as unfitted.
        dist, idx = ndimage.distance_transform_edt(grid < 0, return_indices=True)
        filled = np.where(dist <= 3.0, grid[idx[0], idx[1]], -1)
        self.label[rest] = np.where(filled[rest] >= 0, first + filled[rest], -1)
        self.unfitted = int((rest & (self.label < 0)).sum())
        self.rd = np.array([np.median(alb[lab_ok == j], axis=0) for j in range(keep.size)])
        self.rd = np.clip(self.rd, 0.0, 1.0)
        self.counts = [int((self.label == first + j).sum()) for j in range(keep.size)]
        # the pixels on which each cluster's Rd is compensated
        sel = []
        for j in range(keep.size):
            members = np.flatnonzero(lab_ok == j)
            if members.size > cs.surroundings_samples:
                members = np.sort(rng.choice(members, cs.surroundings_samples, replace=False))
            sel.append(members)
            self.sample_idx.append(members.size)
        s = np.concatenate(sel) if sel else np.zeros(0, dtype=np.int64)
        okf = np.flatnonzero(ok)[s]
        self._pts, self._nrm, self._I, self._E = pts[okf], nrm[okf], I[okf], E[okf]
        self._mi = lab_ok[s]

    def receivers(self):
        return self._pts, self._nrm, self.first + self._mi

    def materials(self) -> List[Material]:
        if self.stated is not None:
            return [self.stated]
        return [Material(rd, np.zeros(3), 1.0, f"surroundings_{j + 1}") for j, rd in enumerate(self.rd)]

    def params(self) -> np.ndarray:
        return self.rd.reshape(-1).copy()

    def params_list(self) -> list:
        return self.rd.tolist()

    def update(self, ind: np.ndarray) -> None:
        """Rd of each cluster = median of I / (L cos alpha + G), G = gathered irradiance term."""
        if self.stated is not None or len(self.rd) == 0 or len(ind) == 0:
            return
        new = self.rd.copy()
        for j in range(len(self.rd)):
            m = self._mi == j
            if not m.any():
                continue
            for c in range(3):
                if self.rd[j, c] <= 0:
                    continue
                g = ind[m, c] / self.rd[j, c]
                new[j, c] = min(float(np.median(self._I[m, c] / np.maximum(self._E[m, c] + g, 1e-300))), 1.0)
        self.rd = new

    def to_dict(self) -> dict:
        if self.stated is not None:
            mats = [{"name": self.stated.name or "surroundings", "Rd": self.stated.Rd.tolist(),
                     "Rs": self.stated.Rs.tolist(), "n": float(self.stated.n), "pixels": self.pixels,
                     "sampled_pixels": 0}]
        else:
            mats = [{"name": m.name, "Rd": m.Rd.tolist(), "Rs": m.Rs.tolist(), "n": m.n, "pixels": c,
                     "sampled_pixels": s} for m, c, s in zip(self.materials(), self.counts, self.sample_idx)]
        return {"source": self.source, "pixels": self.pixels, "unfitted_pixels": int(self.unfitted if self.stated is None else 0),
                "materials": mats}


# --------------------------------------------------------------------------- files
def side_file(path: PathLike, suffix: str) -> Path:
    """``materials.json`` -> ``materials.<suffix>`` beside it."""
    p = Path(path)
    stem = p.name[:-5] if p.name.endswith(".json") else p.name
    return p.with_name(f"{stem}.{suffix}")


def save_materials(result: CompensationResult, path: PathLike) -> dict:
    """Write ``materials.json``, a class map PNG per region and (compensated) the interreflection map."""
    doc = result.to_dict()
    for r, m in zip(result.regions, doc["materials"]):
        png = side_file(path, f"{r.name}.classes.png")
        m["class_map"] = png.name
        # materials.json, written last, records each map's hash (see reflectance.save_fit)
        m["class_map_sha256"] = hashlib.sha256(write_png(png, r.fit.class_map)).hexdigest()
    if result.compensated and result.interreflection_map is not None:
        npy = side_file(path, "interreflection.npy")
        atomic_write_bytes(npy, npy_bytes(result.interreflection_map.astype(np.float32)))
        doc["compensation"]["interreflection_map"] = npy.name
    atomic_write_json(path, doc)
    return doc


def load_materials(path: PathLike) -> List[Material]:
    """The materials of a ``materials.json`` (one per region, in order)."""
    doc = read_document(path, MATERIALS_FORMAT, MATERIALS_VERSION, "materials file")
    mats = doc.get("materials")
    if not isinstance(mats, list) or not mats:
        raise FormatError(f"{path}: 'materials' must be a non-empty list of materials")
    return [material_from_dict(m, f"{path}: materials[{i}]") for i, m in enumerate(mats)]
