"""Interreflection compensation: model the interreflected light, subtract it, refit (METHOD §8).

Detection by exclusion (METHOD §5.1) fails when interreflection touches the
whole region (nothing clean is left on the cosine curve) and leaves a bias
where the extra light is too weak to flag but not to ignore (a dark channel
beside a bright neighbour).  The paper's remedy, built here, is a loop:

1. fit every region (:func:`~reflectlab.core.method.reflectance.fit_prepared`, with
   the region's :class:`~reflectlab.core.model.fit_result.FitSettings`: the
   estimator is explicit, and so is the interreflection detection: it runs on
   the uncompensated scan, to start the loop from materials that
   interreflection has not biased, and by default not after: the pixels it
   flagged come back once the model explains their excess (``explained_return``,
   ``detection_iterations``);
2. render the interreflected part of every observed region pixel from the
   current materials (1-3 bounces, the renderer's physical estimator) on the
   scan's own mesh (:func:`~reflectlab.core.surface.grid_mesh.mesh_from_grid` of the
   whole scan, so visibility between all surfaces the digitizer saw is traced).
   The geometry -- mesh, BVH, light visibility -- is built once, and the light
   paths are traced once and re-weighted for each iteration's materials
   (:mod:`reflectlab.core.render.interreflection_paths`): no ray is cast after the
   first trace;
3. subtract it from the observed intensity and refit;
4. repeat until no parameter changes by more than its tolerance,
   ``max(tolerance x |value|, sigma_fraction x its 1-sigma)`` (relative 1e-4,
   or a tenth of a sigma: a change far below what the measurement resolves).

Only that is "converged".  A loop that reaches ``max_iterations`` or settles
into a 2-cycle of the fit's discrete choices is reported as *stopped after K
iterations, last change X*, not converged (:func:`status_text`, the same words
in the CLI, the JSON and the workstation).

The fixed point is the material whose direct light plus modelled
interreflection reproduces the scan.  With reflectances below 1 the map is a
contraction (each iteration shrinks the error by about the interreflected
fraction, 5-20 %), so 3-6 iterations converge.  A change that grows three
iterations running is divergence: :class:`~reflectlab.core.errors.FitError`
says so, with what to check.  Every iteration re-weights the same Monte Carlo
paths, so the loop converges on one deterministic estimate and the change per
iteration measures the loop, not render noise.

Flags
-----
A compensated region that got worse is flagged in words (``RegionResult.flags``,
``materials[].interreflection.flags``, CLI ``warning:``, the workstation): the
cosine-fit RMS / Rd rising by more than 10 % over the detection-only fit on the
pixels both used, the highlight-fit RMS rising likewise, Rd rising or n falling
by more than 2 combined sigma (removing interreflection lowers Rd and narrows
a highlight, never the reverse).

Uncertainty
-----------
Each compensated material has an :class:`~reflectlab.core.model.uncertainty.UncertaintyBudget`
(``RegionResult.budget``; ``uncertainty_budget`` in its document, whose
``uncertainty`` is the combined 1-sigma): ``statistical`` (the fit's own),
``render_noise`` (the fit repeated with each of ``render_noise_groups``
independent sample groups of the render, as re-rendering with other seeds),
``surroundings_model`` (the light of the modelled surroundings taken as
uncertain by its whole size) and ``unmodelled_light`` (the intercept of the
compensated cosine curve: light from surfaces the model does not contain; only
where cos(alpha) spans enough to tell it from Rd).  See :func:`_compensated_budget`.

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
  A :class:`~reflectlab.core.model.material.Material` (``"stated"``): the user's
  material for all of it.  ``"none"``: it blocks light but reflects none.

Receivers and render noise
--------------------------
The interreflected term is smooth over a uniform region, so it is gathered on
a coarse lattice of receivers (every ``receiver_step_px``-th pixel, chosen to
give about ``receivers_per_region``) with ``samples`` stratified directions
each, and carried to every pixel of the region by a Gaussian-weighted mean of
the receivers of that region (sigma = the step).  Where it changes between
neighbouring receivers by more than ``refine_relative`` of the observed
intensity, beyond their Monte Carlo noise (towards a contact), a lattice
``refine_factor`` times finer is traced as well and carried with its own
step: a coarse carry there blurs the steep rise and biased Rd and n (on the
paper's pair at 640x480, 1000 coarse receivers alone left white n at 105.5).
The highlight's tails, from which n and Rs come, are sensitive to the noise left
in what is subtracted; the render-noise term of the budget measures it.  The
rays start ``epsilon_mm`` off the surface, chosen from the scan's range noise
(5 sigma) and pitch, so that noise bumps of a surface do not reflect its own
light back as false interreflection.

Limits (what the model does not contain)
----------------------------------------
Light from surfaces the digitizer did not see is not in the model: the backs
of objects, anything outside the field of view, and the parts of a crevice
hidden from the viewpoint neither reflect light onto the regions nor block it.
A surrounding surface is matte in the model (its highlight is not reflected),
and its Rd comes from its own pixels (with relaxed angle limits, recorded as
"fitted (lit or seen at grazing angles only)", where it is seen or lit only at
grazing angles, like a table the lamp skims); the scan mesh is single-sided and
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
         "uncertainty": {"Rd": [...], "Rs": [...], "n": s},     # the budget's combined 1-sigma
         "uncertainty_budget": {...},       # per source (see core/model/uncertainty.py)
         "interreflection": {"mean_relative": [r, g, b],        # modelled / observed, mean
                             "remaining_excess_relative": [r, g, b],
                             "flags": ["...in words..."],       # empty: nothing got worse
                             "budget_details": {"render_noise": {...}, "surroundings_model": {...},
                                                "unmodelled_light": {...}},
                             "residual_check": {"cosine_fit_rms_relative_same_pixels": [[before], [after]],
                                                "pixels": K}}}   # null without compensation
     ],
     "surroundings": {"source": "fitted" | "stated" | "none", "pixels": N, "rim_pixels": M,
                      "materials": [{"name": "surroundings_1", "Rd": [...], "Rs": [...], "n": 1.0,
                                     "pixels": k, "sampled_pixels": s}]},   # null without compensation
     "compensation": {"bounces": 3, "samples": 128, "receiver_step_px": [6, 6], "tolerance": 1e-4,
                      "sigma_fraction": 0.1, "max_iterations": 10, "epsilon_mm": 0.9, "iterations": 4,
                      "converged": true,  # only when the tolerance was met
                      "stop_reason": "converged",       # or "iteration limit", "2-cycle"
                      "status": "converged after 4 iterations: last change 5e-05 (0.02 sigma), within ...",
                      "cycle": false,     # true: stopped in a 2-cycle of the fit's discrete choices
                      "change_per_iteration": [0.08, 0.007, 0.0006, 5e-05],
                      "change_per_iteration_sigma": [40.1, 3.2, 0.3, 0.02],   # largest change / its 1-sigma
                      "trace": "once", "traces": 2, "samples_used": 128, "render_noise_groups": 4,
                      "flags": {"region name": ["..."]},      # regions with flags only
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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import List, Optional, Sequence, Union

import cv2
import hashlib

import numpy as np
from scipy import ndimage

from ..errors import FitError, FormatError
from ..surface.grid_mesh import GridNormals, face_ring_normals, mesh_from_grid, vertex_normals
from ..io.imageio import write_png
from ..io.jsonio import atomic_write_bytes, atomic_write_json, read_document
from ..model.light_model import Light
from ..limits import check_samples
from ..model.material import Material, material_from_dict
from ..progress import check, report, sub_progress
from ..render.interreflection_paths import trace_paths
from .reflectance import fit_prepared, joint_highlight, measure_budget
from ..model.fit_result import FitSettings, ReflectanceFit
from ..render.render import render_scene_from_grid
from ..model.scan import Scan
from ..io.scan_io import npy_bytes
from .separation import PreparedRegion, ScanNormals, prepare_region, scan_normals, shadowed_pixels, wls_rd
from ..model.fit_result import DIFFUSE, HIGHLIGHT, INTERREFLECTION, UNUSABLE
from ..model.uncertainty import UncertaintyBudget

PathLike = Union[str, os.PathLike]
MATERIALS_FORMAT = "reflectlab.materials"
MATERIALS_VERSION = 1
SURROUNDINGS = ("fitted", "none")
#: Smallest sigma (px) of the Gaussian that carries the receivers' interreflection to the pixels.
SMOOTH_MIN_PX = 1.0
#: A parameter has also converged when it moves by less than this fraction of its 1-sigma uncertainty:
#: a change far below what the measurement can resolve (the default of ``sigma_fraction``).
SIGMA_FRACTION = 0.1
#: The surroundings' Rd counts as settled when it moves by less than sigma_fraction x this (albedo units):
#: it enters the regions only through the light it reflects, a few percent of theirs.
SURROUNDINGS_RD_SCALE = 0.01
#: Ways of rendering the interreflection each iteration (CompensationSettings.trace).
TRACES = ("once", "every_iteration")
#: A compensated fit whose cosine-fit (or highlight-fit) RMS exceeds the detection-only fit's by this
#: factor is flagged: with the interreflection modelled right, what is left is the noise, no more.
RESIDUAL_RISE = 1.1
#: A compensated parameter that moves the wrong way by more than this many combined sigmas is flagged.
WRONG_WAY_SIGMA = 2.0
#: Least spread (standard deviation) of cos(alpha) over a region for its cosine curve's intercept to be told
#: from its slope (the unmodelled-light term of the budget).
INTERCEPT_MIN_SPREAD = 0.1
#: Most steps (px) the region's label grows from its usable pixels over the rest of its mask.
SURFACE_GROWTH_PX = 24
#: The iteration after which the budget's render-noise and surroundings terms are evaluated (and join the
#: sigma that convergence is judged by).
BUDGET_AT = 2
#: Iterations in which the pixels flagged before compensation are tested for coming back (then held).
RETURN_SETTLE = 2
#: Window radius (px) and least relative deviation of the return test (as the detection's spatial test).
RETURN_WINDOW_PX = 8
RETURN_MIN_RELATIVE = 0.005
#: The return test needs 30 % of the region's diffuse pixels left unflagged by the detection (with fewer, Rd
#: from what is left is too uncertain to judge the rest by: at 200x150 the white cylinder's n broke).
RETURN_MIN_CLEAN = 0.3
#: ... and those pixels' modelled interreflection below this share of their signal (in every channel).
RETURN_MAX_CLEAN_SHARE = 0.03
#: The keys of the "compensation" block that hold wall-clock times: the only parts of a materials.json that
#: differ between two runs on the same inputs (``save_materials(timings=False)`` leaves them out).
TIMING_KEYS = ("seconds", "render_seconds", "phase_seconds")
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
    sigma_fraction : float, a parameter has converged when its change is at most
        ``max(tolerance * |value|, sigma_fraction * its 1-sigma)``.
    trace : "once" (default) traces the interreflection paths once, on a scene whose
        geometry (mesh, BVH, light visibility) is built once, and re-weights them for
        each iteration's materials (:mod:`reflectlab.core.render.interreflection_paths`);
        "every_iteration" rebuilds the scene and traces again every iteration (the
        behaviour before, kept as the benchmark's baseline).
    render_noise_groups : int, interleaved sample groups whose spread gives the render-noise
        term of the uncertainty budget (1: no render-noise term).
    refine_factor : int, where the interreflection changes between neighbouring receivers by more than
        ``refine_relative`` of the observed intensity (towards a contact), receivers are added at
        ``receiver step / refine_factor`` (1: no refinement, the behaviour before).
    refine_relative : float
    full_budget : bool, also measure the sources a plain fit's budget has (core/method/fit_budget.py: the
        normals' bootstrap, the light position and L(r) propagated) on the compensated fit, about 20
        refits per region (a few seconds each, against minutes for the loop; on by default since issue
        12's review: without them the compensated sigmas missed the light's and the normals' errors,
        e.g. the concave corner's Rd |z| 2.1); off (``reflectlab fit --compensate --no-full-budget``)
        the budget holds the statistical, render-noise, surroundings and unmodelled-light terms only.
    surface_check : bool, a region's material is given, for the light it reflects, only to the pixels
        of its mask on the surface its usable pixels lie on (grown from them across the same surface,
        as the rim); mask pixels on another surface (a table the brush touched) are surroundings.
    explained_return : bool, a pixel flagged as interreflection before compensation is used again
        only where the model explains its excess: where the compensated residual of its
        neighbourhood stays within ``tolerance_sigma`` of the spread of the pixels that were
        never flagged (either sign, so that over- and under-correction are treated alike).
        False lets every flagged pixel back (the behaviour before): pixels the model cannot
        explain -- a crevice's hidden surfaces, a crease whose normals the grid mixes -- then
        pull the fit (on the paper's pair the cosine-fit RMS rose 2.4-fold).
    """

    bounces: int = 3
    samples: int = 128
    receiver_step_px: Optional[int] = None
    receivers_per_region: int = 1200
    tolerance: float = 1e-4
    max_iterations: int = 10
    surroundings: Union[str, Material] = "fitted"
    surroundings_clusters: int = 6
    surroundings_samples: int = 100
    rim_px: int = 4
    detection_iterations: int = 0
    seed: int = 0
    sigma_fraction: float = SIGMA_FRACTION
    trace: str = "once"
    render_noise_groups: int = 4
    explained_return: bool = True
    refine_factor: int = 2
    surface_check: bool = True
    full_budget: bool = True
    refine_relative: float = 0.005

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
    budget: Optional[UncertaintyBudget] = field(default=None, repr=False)
    budget_details: dict = field(default_factory=dict, repr=False)
    flags: List[str] = field(default_factory=list)
    residual_check: dict = field(default_factory=dict, repr=False)

    def material(self) -> Material:
        mat = self.fit.material(self.name)
        if self.budget is not None:
            # the material's "uncertainty" is the combined 1-sigma of its budget (statistical, render
            # noise, surroundings model), as everywhere budgets exist
            doc = mat.document
            unc = dict(doc.get("uncertainty") or {})
            unc.update({k: _jsonable_sigma(self.budget.combined(k)) for k in ("Rd", "Rs", "n") if k in self.budget})
            doc["uncertainty"] = unc
            doc["uncertainty_budget"] = self.budget.to_dict(
                values={"Rd": self.fit.Rd, "Rs": self.fit.Rs, "n": self.fit.n})
        return mat

    def sigma(self, parameter: str) -> np.ndarray:
        """Combined 1-sigma of ``parameter`` (the fit's statistical one without a budget)."""
        if self.budget is not None and parameter in self.budget:
            return np.asarray(self.budget.combined(parameter), float)
        return np.asarray(getattr(self.fit, f"{parameter}_sigma"), float)


def _jsonable_sigma(a):
    a = np.asarray(a, float)
    if a.ndim == 0:
        return float(a) if np.isfinite(a) else None
    return [float(x) if np.isfinite(x) else None for x in a]


@dataclass
class CompensationResult:
    """Result of :func:`fit_regions` (with or without compensation).

    Attributes
    ----------
    regions : list of RegionResult, in the order given.
    compensated : bool
    settings : CompensationSettings or None
    iterations : int, compensated refits done.
    converged : bool, the tolerance was met: the last iteration changed every parameter by at
        most ``max(tolerance * |value|, sigma_fraction * 1-sigma)``.  Nothing else counts as converged.
    cycle : bool, stopped because the parameters alternate between two states (not converged).
    stop_reason : "converged", "2-cycle" or "iteration limit".
    sigma_changes : list of float, the largest parameter change of each iteration in units of its 1-sigma.
    traces : int, how often the interreflection paths were traced (1 with ``trace="once"``).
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
                "remaining_excess_relative": np.asarray(r.remaining_excess_relative).tolist(),
                "flags": list(r.flags), "budget_details": r.budget_details,
                "residual_check": r.residual_check}
            mats.append(doc)
        comp = None
        if self.compensated:
            st = self.settings
            comp = {"bounces": st.bounces, "samples": st.samples, "receiver_step_px": self._steps,
                    "tolerance": st.tolerance, "max_iterations": st.max_iterations,
                    "epsilon_mm": float(self.epsilon_mm), "iterations": self.iterations,
                    "converged": bool(self.converged), "cycle": bool(self.cycle),
                    "stop_reason": self.stop_reason, "sigma_fraction": float(st.sigma_fraction),
                    "change_per_iteration": [float(c) for c in self.changes],
                    "change_per_iteration_sigma": [float(c) for c in self.sigma_changes],
                    "history": self.history, "seconds": float(self.seconds),
                    "render_seconds": float(self.render_seconds), "rays_cast": int(self.rays_cast),
                    "phase_seconds": {k: float(v) for k, v in self.phase_seconds.items()},
                    "trace": st.trace, "traces": int(self.traces), "samples_used": int(self.samples_used),
                    "render_noise_groups": int(st.render_noise_groups), "limits": LIMITS}
            comp["status"] = status_text(comp)
            comp["flags"] = {r.name: list(r.flags) for r in self.regions if r.flags}
        return {"format": MATERIALS_FORMAT, "version": MATERIALS_VERSION, "scan_id": self.scan_id,
                "light_position_mm": np.asarray(self.light_position_mm).tolist(), "materials": mats,
                "surroundings": self.surroundings, "compensation": comp}

    _steps: list = field(default_factory=list, repr=False)
    cycle: bool = False
    stop_reason: str = "converged"
    sigma_changes: list = field(default_factory=list)
    traces: int = 0
    samples_used: int = 0
    phase_seconds: dict = field(default_factory=dict)

    def status(self) -> str:
        """The loop's state in words (see :func:`status_text`)."""
        return status_text(self.to_dict()["compensation"]) if self.compensated else "not compensated"


def status_text(comp: Optional[dict]) -> str:
    """The compensation loop's state in words, from a ``materials.json`` "compensation" block.

    "converged after K iterations ..." only when the tolerance was met; otherwise
    "stopped after K iterations, last change X ..." with the reason.  Used by the CLI,
    written to the JSON ("status") and shown by the workstation.
    """
    if not comp:
        return "not compensated"
    k = int(comp.get("iterations", 0))
    ch = comp.get("change_per_iteration") or [float("nan")]
    chs = comp.get("change_per_iteration_sigma") or []
    last = f"last change {ch[-1]:.2g}" + (f" ({chs[-1]:.2g} sigma)" if chs else "")
    tol = (f"tolerance {float(comp.get('tolerance', float('nan'))):g} relative or "
           f"{float(comp.get('sigma_fraction', SIGMA_FRACTION)):g} sigma")
    if comp.get("converged") and comp.get("stop_reason", "converged") == "converged":
        return f"converged after {k} iteration{'s' if k != 1 else ''}: {last}, within the {tol}"
    why = ("the parameters alternate between two states (a 2-cycle of the fit's discrete choices)"
           if comp.get("stop_reason") == "2-cycle" or comp.get("cycle") else
           f"iteration limit {comp.get('max_iterations')} reached")
    return f"stopped after {k} iteration{'s' if k != 1 else ''}, {last} ({tol}): not converged, {why}"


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
         frozen: Optional[np.ndarray] = None, lobe_start: Optional[tuple] = None):
    """fit_prepared on (compensated) intensities; falls back to no detection if it flags everything.

    ``frozen`` (N,) bool: the detection does not run; these pixels stay excluded as
    interreflection (class 3, counted as such), all others are used.  ``lobe_start`` (Rs, n):
    the previous iteration's lobe, whose tail the fit's first round subtracts (a compensated
    refit changes little, so it settles in two rounds instead of up to six).
    """
    p = prep if intensity is None else replace(prep, intensity=intensity)
    if frozen is not None:
        # Without detection no pixel is flagged: an infinite k keeps the detection's k-sigma test from
        # iterating over flags nobody uses (it still drops the pixels far below the curve); the fit
        # records the settings as given (detection off).
        off = replace(st, interreflection_detection=False)
        fit = fit_prepared(replace(p, reliable=p.reliable & ~frozen), replace(off, tolerance_sigma=float("inf")),
                           cancel=cancel, lobe_start=lobe_start if st.highlight else None)
        fit.settings = off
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


def _step_score(new: np.ndarray, old: np.ndarray, sigma: np.ndarray, tol: float,
                sigma_fraction: float = SIGMA_FRACTION) -> float:
    """Largest change in units of what counts as converged: tol relative, or sigma_fraction of the 1-sigma."""
    if new.size == 0:
        return 0.0
    allowed = np.maximum(tol * np.abs(old), sigma_fraction * sigma)
    return float(np.max(np.abs(new - old) / np.maximum(allowed, 1e-300)))


def _sigma_change(new: np.ndarray, old: np.ndarray, sigma: np.ndarray) -> float:
    """Largest change in units of the parameter's 1-sigma (parameters without a sigma left out)."""
    ok = sigma > 0
    if not ok.any():
        return 0.0
    return float(np.max(np.abs(new - old)[ok] / sigma[ok]))


def _relative_change(new: np.ndarray, old: np.ndarray, floor: float = 1e-6) -> float:
    if new.size == 0:
        return 0.0
    return float(np.max(np.abs(new - old) / np.maximum(np.abs(old), floor)))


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
def _check_compensation_settings(cs: CompensationSettings) -> None:
    """Raise FitError for compensation settings the loop cannot run with (with what is allowed)."""
    if not (1 <= int(cs.bounces) <= 8):
        raise FitError(f"bounces must be between 1 and 8 for the compensation, got {cs.bounces}")
    check_samples(cs.samples, "the compensation's samples")
    check_samples(cs.surroundings_samples, "surroundings_samples")
    if int(cs.max_iterations) < 1 or not cs.tolerance > 0:
        raise FitError("samples and max_iterations must be at least 1 and the tolerance positive")
    if not isinstance(cs.surroundings, Material) and cs.surroundings not in SURROUNDINGS:
        raise FitError(f"surroundings must be 'fitted', 'none' or a material, got {cs.surroundings!r}")
    if cs.trace not in TRACES:
        raise FitError(f"trace must be one of {', '.join(TRACES)}, got {cs.trace!r}")
    if int(cs.render_noise_groups) < 1 or not cs.sigma_fraction >= 0:
        raise FitError("render_noise_groups must be at least 1 and sigma_fraction not negative")


def region_labels(regions: Sequence[np.ndarray], names: Sequence[str], shape) -> np.ndarray:
    """(H, W) int64: the index of the region each pixel belongs to, -1 outside; FitError for a wrong size
    or an overlap (both regions named)."""
    h, w = shape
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
    return label


def _scan_geometry(scan: Scan, snormals: ScanNormals):
    """The scan's mesh for tracing: (mesh, its vertex normals, (H, W, 3) per-pixel vertex normals, ray offset mm).

    Every vertex has a normal (the face normals where the grid's fit has none, e.g. at silhouettes);
    the rays' offset from the surface comes from the range noise (5 sigma) and the pitch.
    """
    h, w = scan.shape
    eye = np.asarray(scan.viewpoint_mm, dtype=np.float64)
    valid, pitch = snormals.valid, snormals.pitch
    mesh = mesh_from_grid(scan.points_mm, valid, eye)
    if mesh.faces.shape[0] == 0:
        raise FitError("the scan has no triangles to trace interreflection on: it needs neighbouring measured "
                       "pixels")
    vnormals = _checked_vertex_normals(
        mesh, vertex_normals(mesh, GridNormals(snormals.normals, None, None, snormals.reliable), eye), eye)
    vv, uu = np.nonzero(valid)
    rng_mm = np.linalg.norm(scan.points_mm[vv, uu].astype(np.float64) - eye, axis=1)
    noise = _range_noise_mm(scan.points_mm, valid)
    epsilon = float(max(5.0 * noise, 0.5 * pitch * float(np.median(rng_mm)), 0.05))
    full_normals = np.zeros((h, w, 3))
    full_normals[mesh.pixel_of_vertex[:, 0], mesh.pixel_of_vertex[:, 1]] = vnormals
    return mesh, vnormals, full_normals, epsilon


def _initial_fits(scan: Scan, label: np.ndarray, light: Light, sts: Sequence[FitSettings], names: Sequence[str],
                  progress, cancel, normals: Optional[ScanNormals] = None):
    """Iteration 0: each region prepared and fitted without compensation; (preps, fits, detection used).

    ``normals``: the scan's normals, when computed already (:func:`~reflectlab.core.method.separation.scan_normals`);
    then the regions are prepared and fitted side by side (:func:`_per_region`; the progress moves
    per region done, not within one).
    """
    att = light.require_attenuation()
    n_reg = len(sts)

    def initial(i: int, part=None):
        check(cancel)
        try:
            prep = prepare_region(scan, label == i, light.position_mm, att, progress=part, cancel=cancel,
                                  scan_normals=normals)
            fit, det = _fit(prep, sts[i], None, cancel)
        except FitError as exc:
            raise FitError(f"region {names[i]!r}: {exc}") from None
        fit.light_position_mm = np.asarray(light.position_mm, float)
        return prep, fit, det

    if normals is None:
        out = [initial(i, sub_progress(progress, 0.15 * i / n_reg, 0.15 * (i + 1) / n_reg)) for i in range(n_reg)]
    else:
        out = _per_region(initial, n_reg)
        report(progress, 0.15, f"{n_reg} region{'s' if n_reg != 1 else ''} fitted without compensation")
    preps, fits, dets = (list(x) for x in zip(*out))
    return preps, fits, dets


def fit_regions(scan: Scan, regions: Sequence[np.ndarray], light: Light,
                settings: Union[FitSettings, Sequence[FitSettings], None] = None, *, compensate: bool = True,
                compensation: Optional[CompensationSettings] = None, names: Optional[Sequence[str]] = None,
                region_masks: Optional[Sequence[str]] = None, progress=None, cancel=None,
                budget: bool = True) -> CompensationResult:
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
    budget : bool, without compensation: measure each region's uncertainty budget as
        :func:`~reflectlab.core.method.reflectance.fit_reflectance` does (about 20 refits a region;
        False leaves the statistical term).  A compensated fit always has its own budget.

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
        _check_compensation_settings(cs)
    h, w = scan.shape
    label = region_labels(regions, names, (h, w))

    # -- iteration 0: the fits without compensation (the compensation needs the whole scan's normals: the
    # regions take theirs from them)
    snormals = geometry = None
    with ThreadPoolExecutor(max_workers=1) as pool:
        if compensate:
            report(progress, 0.0, "normals")
            snormals = scan_normals(scan)
            # the scan's mesh and its vertex normals depend on the scan alone: built beside the fits
            geometry = pool.submit(_scan_geometry, scan, snormals)
        preps, fits, dets = _initial_fits(scan, label, light, sts, names, progress, cancel, snormals)
    initial = list(fits)
    phases = {"initial fits": time.perf_counter() - t_start}
    history = [_history_entry(0, None, fits, dets, [])]
    if not compensate:
        if budget:
            for i in range(n_reg):
                check(cancel)
                part = sub_progress(progress, 0.15 + 0.85 * i / n_reg, 0.15 + 0.85 * (i + 1) / n_reg)
                try:
                    measure_budget(fits[i], scan, label == i, preps[i], light, fits[i].settings, progress=part,
                                   cancel=cancel)
                except FitError as exc:
                    raise FitError(f"region {names[i]!r}: {exc}") from None
        regs = [RegionResult(names[i], fits[i], fits[i], np.zeros((preps[i].size, 3)), None, None, preps[i],
                             masks_files[i]) for i in range(n_reg)]
        return CompensationResult(regs, False, None, 0, True, [], history, None, None, 0.0,
                                  time.perf_counter() - t_start, 0.0, 0, scan.meta.scan_id,
                                  np.asarray(light.position_mm, float))

    # -- the scan's mesh, its normals, and the material of every surface
    report(progress, 0.16, "scan mesh")
    eye = np.asarray(scan.viewpoint_mm, dtype=np.float64)
    valid, pitch = snormals.valid, snormals.pitch
    normals, reliable = snormals.normals, snormals.reliable
    mesh, vnormals, full_normals, epsilon = geometry.result()

    region_any = label >= 0
    mat_label = label.copy()
    rim_pixels = 0
    foreign_pixels = 0
    vr, ur = np.nonzero(region_any)
    m = int(cs.rim_px) + 1
    box = (slice(max(int(vr.min()) - m, 0), int(vr.max()) + m + 1),
           slice(max(int(ur.min()) - m, 0), int(ur.max()) + m + 1))
    if cs.surface_check:
        # A region's material is the material of the surface its usable pixels lie on: a mask drawn
        # loosely over a neighbouring surface (the table at a cylinder's foot) must not light that
        # surface as if it were the region -- lit like the cylinder, a strip of table shone into the
        # cylinder's foot and highlight (n of the paper's pair 114 for 103).  From the pixels the
        # detection-only fit could use, the label grows over the rest of the mask across the same
        # surface only (the rim's rules below); what it does not reach is surroundings.
        core_label = np.full((h, w), -1, dtype=np.int64)
        for i, (prep, f) in enumerate(zip(preps, initial)):
            use = f.pixels.cls != UNUSABLE
            core_label[prep.v[use], prep.u[use]] = i
        grown = core_label.copy()
        grown[box] = _grow_rim(core_label[box], (valid & region_any)[box], full_normals[box], scan.points_mm[box],
                               eye, pitch, SURFACE_GROWTH_PX)
        foreign = region_any & (grown < 0)
        foreign_pixels = int(foreign.sum())
        mat_label[foreign] = -1
    if cs.rim_px > 0:
        # grown within the regions' bounding box widened by the rim (a pixel per step): the same result
        mat_label[box] = _grow_rim(mat_label[box], valid[box], full_normals[box], scan.points_mm[box], eye, pitch,
                                   int(cs.rim_px))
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

    phases["geometry and surroundings"] = time.perf_counter() - t_start - sum(phases.values())
    # -- receivers: a coarse lattice over each region's usable pixels (refined below where the
    # interreflection is steep), plus samples of the surroundings
    steps, fine_steps, rec_c, rec_f, zones = [], [], [], [], []
    for i, prep in enumerate(preps):
        ok = prep.measured & prep.reliable & np.isfinite(prep.normals).all(axis=1)
        n_ok = int(ok.sum())
        step = cs.receiver_step_px or max(1, int(round(np.sqrt(n_ok / max(cs.receivers_per_region, 1)))))
        on = ok & (prep.v % step == step // 2) & (prep.u % step == step // 2)
        if on.sum() < 20:
            on = ok
        steps.append(int(step))
        fine_steps.append(max(1, int(round(step / max(cs.refine_factor, 1)))))
        rec_c.append(np.flatnonzero(on))
        rec_f.append(np.zeros(0, dtype=np.int64))
        zones.append(np.zeros(prep.size, dtype=bool))
    # The receivers' own BRDF enters the interreflected light linearly,
    #     I_ind = Rd (.) G_d + Rs (.) G_s(n),
    # so each region's receivers are unit diffuse ones (G_d) and, for a region with a highlight,
    # also unit lobe ones of its current n (G_s); the surroundings' samples are unit diffuse too
    # (their Rd is compensated from G_d).  Rendered with the region's own material instead, the
    # sampler's choice between the cosine and the lobe would change with Rs, and the loop would
    # wander at the level of the lobe's Monte Carlo noise instead of converging.
    hl_regions = [i for i in range(n_reg) if sts[i].highlight]
    s_pts, s_nrm, _ = sur.receivers()
    layout: dict = {}           # (kind, level, region) -> (lo, hi) in the receivers' order
    parts: list = []            # (points, normals, lobe region or None)

    def add_level(level: str, idx_lists, with_surroundings: bool) -> None:
        for kind in ("d", "s"):
            for i in (range(n_reg) if kind == "d" else hl_regions):
                j = idx_lists[i]
                lo = sum(len(p[0]) for p in parts)
                parts.append((scan.points_mm[preps[i].v[j], preps[i].u[j]].astype(np.float64),
                              preps[i].normals[j], i if kind == "s" else None))
                layout[(kind, level, i)] = (lo, lo + len(j))
        if with_surroundings:
            lo = sum(len(p[0]) for p in parts)
            parts.append((s_pts, s_nrm, None))
            layout[("sur", level, -1)] = (lo, lo + len(s_pts))
    add_level("coarse", rec_c, True)

    def lobe_exponents(fits_now, lo: int, hi: int) -> np.ndarray:
        out = np.full(hi - lo, np.nan)
        for (kind, _lvl, i), (a, b) in layout.items():
            if kind == "s" and a >= lo and b <= hi:
                out[a - lo:b - lo] = fits_now[i].n
        return out

    def materials_of(fits_now) -> List[Material]:
        # the renderer reads Rd, Rs and n only: not f.material(), whose document (the plausibility
        # check's albedo integral among it) cost 0.05 s per region and iteration
        return [Material(f.Rd, f.Rs, f.n, names[i]) for i, f in enumerate(fits_now)] + sur.materials()

    groups = max(1, int(cs.render_noise_groups))
    samples = int(cs.samples)
    if samples % groups:
        samples += groups - samples % groups          # every group gets the same number of directions
    trace_state = {"records": [], "scene": None, "render_s": 0.0, "rays": 0, "traces": 0, "memo": {}}

    def trace_new(fits_now, lo: int, hi: int):
        """Trace the receivers [lo, hi) of ``parts`` on the scene with the current materials."""
        mats = materials_of(fits_now)
        if trace_state["scene"] is None or cs.trace == "every_iteration":
            # "every_iteration" rebuilds the scene, its BVH and light visibility (the behaviour before
            # the geometry/material split, kept as the benchmark's baseline)
            trace_state["scene"] = render_scene_from_grid(mesh, vnormals, face_mat, mats, light.position_mm,
                                                          att, epsilon)
        else:
            trace_state["scene"] = trace_state["scene"].with_materials(mats)
        # the light's visibility at every vertex (kept by the scene; the same result on any number of
        # threads): cast on both cores, as the paths are, rather than on one before them
        trace_state["scene"].vertex_light_visibility(cancel=cancel, threads=min(2, os.cpu_count() or 1))
        pts = np.vstack([p[0] for p in parts])[lo:hi]
        nrm = np.vstack([p[1] for p in parts])[lo:hi]
        rec = trace_paths(trace_state["scene"], pts, nrm, eye, lobe_n=lobe_exponents(fits_now, lo, hi),
                          bounces=cs.bounces, samples=samples, groups=groups, seed=cs.seed + len(
                              trace_state["records"]), cancel=cancel)
        trace_state.update(render_s=trace_state["render_s"] + rec.seconds,
                           rays=trace_state["rays"] + rec.rays_cast, traces=trace_state["traces"] + 1)
        return rec

    def gather(fits_now, per_group: bool = False):
        """Unit gathers G at every receiver for the current materials (see CompensationSettings.trace)."""
        if cs.trace == "every_iteration" or not trace_state["records"]:
            spans = [(lo, hi) for _rec, lo, hi in trace_state["records"]] or [(0, sum(len(p[0]) for p in parts))]
            trace_state["records"] = [(trace_new(fits_now, lo, hi), lo, hi) for lo, hi in spans]
            trace_state["memo"].clear()             # new paths: the kept evaluations are of the old ones
        mats = materials_of(fits_now)
        rd = np.array([m.Rd for m in mats]).reshape(-1, 3)
        rs = np.array([m.Rs for m in mats]).reshape(-1, 3)
        ne = np.array([m.n for m in mats], dtype=np.float64)
        out = [_evaluate_once(trace_state["memo"], rec, rd, rs, ne, lobe_exponents(fits_now, lo, hi), per_group)
               for rec, lo, hi in trace_state["records"]]
        if per_group:
            return np.vstack([o[0] for o in out]), np.vstack([o[1] for o in out])
        return np.vstack([o[0] for o in out])

    def receiver_values(i: int, G: np.ndarray, fit: ReflectanceFit, level: str) -> np.ndarray:
        a, b = layout[("d", level, i)]
        g = fit.Rd * G[a:b]
        if sts[i].highlight:
            a, b = layout[("s", level, i)]
            g = g + fit.Rs * G[a:b]
        return g

    def region_field(i: int, G: np.ndarray, fit: ReflectanceFit) -> np.ndarray:
        coarse = _region_field(preps[i], rec_c[i], receiver_values(i, G, fit, "coarse"), steps[i])
        if rec_f[i].size == 0:
            return coarse
        fine = _region_field(preps[i], np.concatenate([rec_c[i], rec_f[i]]),
                             np.vstack([receiver_values(i, G, fit, "coarse"), receiver_values(i, G, fit, "fine")]),
                             fine_steps[i])
        return np.where(zones[i][:, None], fine, coarse)

    def sur_gather(G: np.ndarray) -> np.ndarray:
        a, b = layout[("sur", "coarse", -1)]
        return G[a:b]

    # -- refinement: where the interreflection changes steeply between coarse receivers (towards a
    # contact) the Gaussian carry would blur it; there a finer lattice is traced too
    if cs.refine_factor > 1 and cs.trace == "once":
        G0, G0_groups = gather(fits, per_group=True)
        for i, prep in enumerate(preps):
            vals = receiver_values(i, G0, fits[i], "coarse")
            if groups > 1:
                per = np.stack([receiver_values(i, G0_groups[:, k], fits[i], "coarse") for k in range(groups)])
                noise = per.std(axis=0, ddof=1) / np.sqrt(groups)
            else:
                noise = np.zeros_like(vals)
            rec_f[i], zones[i] = _refined_receivers(prep, rec_c[i], vals, noise, steps[i], fine_steps[i],
                                                    cs.refine_relative)
        lo = sum(len(p[0]) for p in parts)
        add_level("fine", rec_f, False)
        hi = sum(len(p[0]) for p in parts)
        if hi > lo:
            trace_state["records"].append((trace_new(fits, lo, hi), lo, hi))

    def compute_budgets(fits_now):
        """Each region's budget at the current materials (render noise, surroundings, statistical)."""
        G_full, G_groups = gather(fits_now, per_group=True)
        G_bare = None
        if len(sur.materials()) and not sur.source.startswith("none"):
            saved = sur.rd.copy(), sur.stated
            sur.rd = np.zeros_like(sur.rd)
            if sur.stated is not None:
                sur.stated = Material(np.zeros(3), np.zeros(3), 1.0, sur.stated.name)
            G_bare = gather(fits_now)
            sur.rd, sur.stated = saved

        def region_budget(i: int):
            return _compensated_budget(
                preps[i], sts[i], fits_now[i], ind_pix[i],
                [region_field(i, G_groups[:, k], fits_now[i]) for k in range(groups)] if groups > 1 else [],
                region_field(i, G_full, fits_now[i]),
                None if G_bare is None else region_field(i, G_bare, fits_now[i]))
        return _per_region(region_budget, n_reg)

    budget_state: dict = {"terms": None}

    def loop_sigmas(i: int, f: ReflectanceFit) -> np.ndarray:
        """The parameters' 1-sigma the loop's convergence is judged by: statistical and, once known, the
        budget's other terms (render noise, surroundings)."""
        sg = _sigmas(f, sts[i])
        terms = budget_state["terms"]
        if terms is None:
            return sg
        b = terms[i][0]
        keys = ["Rd", "Rs", "n"] if sts[i].highlight else ["Rd"]
        extra = []
        for k in keys:
            srcs = [np.asarray(src.sigma, float) for name, src in b.sources(k).items() if name != "statistical"] \
                if k in b else []
            tot = np.sqrt(np.sum([np.nan_to_num(x) ** 2 for x in srcs], axis=0)) if srcs else np.zeros(3 if k != "n" else 1)
            extra.append(np.atleast_1d(tot))
        return np.sqrt(sg ** 2 + np.concatenate(extra) ** 2)

    phases["trace and refinement"] = time.perf_counter() - t_start - sum(phases.values())
    changes: list = []
    scores: list = []
    sig_scores: list = []
    cycle = False
    states: list = []

    def cycle_score(k: int) -> float:
        now, before = states[k], states[k - 2]
        return max(_step_score(a, b, sg, cs.tolerance, cs.sigma_fraction) for a, b, sg in zip(now[0], before[0], now[1]))
    # no detection on compensated data by default: every pixel flagged before comes back
    frozen = [np.zeros(p.size, dtype=bool) for p in preps] if cs.detection_iterations <= 0 else [None] * n_reg
    ind_pix = [np.zeros((p.size, 3)) for p in preps]
    returned_all: set = set()
    converged = False
    stop_reason = "iteration limit"
    it = 0
    for it in range(1, int(cs.max_iterations) + 1):
        check(cancel)
        frac0 = 0.2 + 0.7 * (it - 1) / cs.max_iterations
        report(progress, frac0, f"compensation iteration {it}: "
               + ("tracing the interreflection paths" if not trace_state["records"] or cs.trace != "once"
                  else "re-weighting the traced paths"))
        G = gather(fits)
        old = [_params(f, st) for f, st in zip(fits, sts)]
        old_sig = [loop_sigmas(i, f) for i, f in enumerate(fits)]
        old_s = sur.params()

        def refit(i: int, it: int = it, G: np.ndarray = G):
            """Region i's compensated refit of this iteration: (fit, detection used)."""
            prep = preps[i]
            ind_pix[i] = region_field(i, G, fits[i])
            if cs.detection_iterations <= 0 and cs.explained_return and it <= RETURN_SETTLE \
                    and names[i] not in returned_all:
                # a pixel the detection flagged comes back only once the model explains its excess;
                # decided on the first iterations, then held (the loop is then a smooth map)
                frozen[i] = _unexplained(prep, fits[i], prep.intensity - ind_pix[i], initial[i], sts[i])
            freeze = frozen[i] if it > cs.detection_iterations else None
            try:
                try:
                    fit, det = _fit(prep, sts[i], prep.intensity - ind_pix[i], cancel, freeze,
                                    lobe_start=(fits[i].Rs, fits[i].n))
                except FitError:
                    if freeze is None or not freeze.any():
                        raise
                    # what the return test left is too little to fit on (a small region whose detection
                    # flagged most of it): every flagged pixel comes back instead
                    frozen[i] = np.zeros(prep.size, dtype=bool)
                    returned_all.add(names[i])
                    fit, det = _fit(prep, sts[i], prep.intensity - ind_pix[i], cancel, frozen[i],
                                    lobe_start=(fits[i].Rs, fits[i].n))
            except FitError as exc:
                raise FitError(f"region {names[i]!r}, compensation iteration {it}: {exc}") from None
            fit.light_position_mm = np.asarray(light.position_mm, float)
            return fit, det
        # the regions' refits depend on this iteration's G and the last fits only: side by side
        new_fits, new_dets = (list(x) for x in zip(*_per_region(refit, n_reg)))
        sur.update(sur_gather(G))
        change = max([_relative_change(_params(f, st), o) for f, st, o in zip(new_fits, sts, old)]
                     + [_relative_change(sur.params(), old_s, SURROUNDINGS_RD_SCALE)])
        score = max([_step_score(_params(f, st), o, sg, cs.tolerance, cs.sigma_fraction)
                     for f, st, o, sg in zip(new_fits, sts, old, old_sig)]
                    + [_step_score(sur.params(), old_s, np.full_like(old_s, SURROUNDINGS_RD_SCALE), cs.tolerance,
                                   cs.sigma_fraction)])
        sig_scores.append(max(_sigma_change(_params(f, st), o, sg) for f, st, o, sg in zip(new_fits, sts, old, old_sig)))
        if it == cs.detection_iterations and it > 0:
            # from here on the flags stay: the loop is then a smooth map of the parameters
            frozen = [f.pixels.cls == INTERREFLECTION for f in new_fits]
        fits, dets = new_fits, new_dets
        changes.append(change)
        scores.append(score)
        if not states:
            states.append(None)                      # index = iteration
        states.append(([_params(f, st) for f, st in zip(fits, sts)] + [sur.params()],
                       [loop_sigmas(i, f) for i, f in enumerate(fits)]
                       + [np.full_like(sur.params(), SURROUNDINGS_RD_SCALE)]))
        history.append(_history_entry(it, change, fits, dets, sur.params_list()))
        if not np.isfinite(change) or not all(np.all(np.isfinite(_params(f, st))) for f, st in zip(fits, sts)):
            raise FitError(f"interreflection compensation, iteration {it}: the parameters are no longer finite; "
                           "check the light file (position, attenuation) and the region masks")
        if score <= 1.0 and it > cs.detection_iterations:
            converged, stop_reason = True, "converged"
            break
        if it == BUDGET_AT:
            # the budget's render-noise and surroundings terms, at materials already close to the final
            # ones: from here on a change is judged against the whole sigma, not the statistical part only
            budget_state["terms"] = compute_budgets(fits)
        if it > cs.detection_iterations + 2 and cycle_score(it) <= 1.0:
            # The parameters alternate between two states (the fit's discrete choices -- the n search,
            # the lobe-tail rounds, the below-curve pixels -- switch with the input): the loop has settled
            # as far as the fit can resolve, but the last change is that cycle's size, not below the
            # tolerance: reported as stopped, not as converged.
            cycle, stop_reason = True, "2-cycle"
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
        report(progress, frac0 + 0.6 / cs.max_iterations, f"iteration {it}: change {change:.2g}")

    # -- the compensated fit's own uncertainty: render noise and the surroundings model
    phases["iterations"] = time.perf_counter() - t_start - sum(phases.values())
    report(progress, 0.92, "uncertainty of the compensated fit")
    if budget_state["terms"] is None:
        budget_state["terms"] = compute_budgets(fits)
    full_budgets = [None] * n_reg
    if cs.full_budget:
        # the sources a plain fit measures (core/method/fit_budget.py) on the compensated intensities: the
        # normals' bootstrap, the light position and L(r) propagated (about 20 refits per region);
        # the detection's terms do not apply (the compensated fit does not detect)
        from .fit_budget import reflectance_budget

        def full_budget(i: int):
            check(cancel)
            comp_prep = replace(preps[i], intensity=preps[i].intensity - ind_pix[i])
            return reflectance_budget(fits[i], scan, label == i, comp_prep, light, sts[i], fit_prepared,
                                      cancel=cancel)
        full_budgets = _per_region(full_budget, n_reg)
    budgets, budget_info = [], []
    for i, (b, info) in enumerate(budget_state["terms"]):
        # the statistical term of the final fit (the others were evaluated at iteration BUDGET_AT or now)
        b.add("Rd", "statistical", fits[i].Rd_sigma, "A", "least squares of the compensated cosine curve")
        if sts[i].highlight:
            b.add("Rs", "statistical", fits[i].Rs_sigma, "A", "joint highlight fit of the compensated highlight")
            b.add("n", "statistical", fits[i].n_sigma, "A", "joint highlight fit of the compensated highlight")
        fb = full_budgets[i]
        if fb is not None:
            for k in ("Rd", "Rs", "n"):
                if k not in fb:
                    continue
                for name, src in fb.sources(k).items():
                    # every source of the plain budget but its statistical term (the compensated fit's own is
                    # above) and the detection's terms (the compensated fit does not detect): the normals'
                    # (bootstrap, smoothing, model), the lobe's baseline, the light position and L(r)
                    if name not in ("statistical", "detection", "interreflection"):
                        b.add(k, name, src.sigma, src.kind, src.method)
            corr = getattr(fb, "corrections", {}) or {}
            info["full_budget_corrections"] = {k: {n: np.asarray(v).tolist() for n, v in c.items()}
                                               for k, c in corr.items()}
            # The normals' errors-in-variables bias (n low, the lobe widened by noisy normals) is the same in
            # the compensated fit as in a plain one: it is removed as there (apply_budget below adds it).
            # Measured on paper_pair at 640x480: white n 101.7 -> 102.6 (truth 103), red 60.0 -> 60.3 (60).
            for k, c in corr.items():
                if k in b and "normals_bias" in c:
                    b.corrections.setdefault(k, {})["normals_bias"] = np.asarray(c["normals_bias"], float)
        if fits[i].undetermined is not None:
            # the lobe is not measured (Rs = 0, n = 1 stand for "no lobe"; the loop renders none): Rs and n
            # have no uncertainty to state, only Rd has (as for a plain fit, reflectance.measure_budget)
            for k in ("Rs", "n"):
                b.parameters.pop(k, None)
                b.corrections.pop(k, None)
        budgets.append(b)
        budget_info.append(info)

    phases["budget"] = time.perf_counter() - t_start - sum(phases.values())
    imap = np.full((h, w, 3), np.nan, dtype=np.float32)
    regs = []
    for i, prep in enumerate(preps):
        imap[prep.v, prep.u] = ind_pix[i]
        if hasattr(fits[i], "apply_budget"):
            # the fit carries its budget as every fit does: its sigmas become the combined 1-sigma
            fits[i].apply_budget(budgets[i])
        rr = RegionResult(names[i], fits[i], initial[i], ind_pix[i], *_residuals(prep, fits[i], ind_pix[i]),
                          prep, masks_files[i])
        rr.budget = budgets[i]
        rr.budget_details = budget_info[i]
        rr.flags = _region_flags(rr)
        regs.append(rr)
    surroundings = sur.to_dict()
    surroundings["rim_px"] = int(cs.rim_px)
    surroundings["rim_pixels"] = rim_pixels
    surroundings["foreign_region_pixels"] = foreign_pixels
    report(progress, 1.0, "compensated" if converged else f"stopped after {it} iterations: {stop_reason}")
    out = CompensationResult(regs, True, cs, it, converged, changes, history, surroundings, imap, epsilon,
                             time.perf_counter() - t_start, trace_state["render_s"], trace_state["rays"],
                             scan.meta.scan_id, np.asarray(light.position_mm, float))
    out._steps = steps
    out.fine_receivers = [int(r.size) for r in rec_f]
    out.phase_seconds = phases
    out.cycle = cycle
    out.stop_reason = stop_reason
    out.sigma_changes = sig_scores
    out.traces = trace_state["traces"]
    out.samples_used = samples
    return out


#: Most worker threads the regions' independent work runs in (:func:`_per_region`): numpy releases the
#: GIL in its array loops, so two regions' refits overlap on a 2-core machine.
REGION_THREADS = 2


def _per_region(fn, n: int) -> list:
    """``[fn(0), ..., fn(n - 1)]``, the regions in up to ``REGION_THREADS`` worker threads.

    Each region's work depends on its own inputs and seeds only, so the results are the serial
    loop's; the first region (in order) whose work failed raises its error.
    """
    workers = min(REGION_THREADS, n, os.cpu_count() or 1)
    if workers <= 1:
        return [fn(i) for i in range(n)]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(fn, i) for i in range(n)]
        return [f.result() for f in futures]


#: Evaluations of the traced paths kept per loop (:func:`_evaluate_once`): the latest materials' only matter.
EVALUATIONS_KEPT = 4


def _evaluate_once(memo: dict, rec, rd: np.ndarray, rs: np.ndarray, ne: np.ndarray, receiver_n: np.ndarray,
                   per_group: bool):
    """``rec.evaluate`` for these materials, (full, per group or None), computed once per materials.

    The loop asks for the same evaluation more than once: the refinement's gather and the
    first iteration's see the same materials on the coarse receivers, and the budget at
    iteration ``BUDGET_AT`` and the next iteration see the same on all of them.  The paths
    do not change between iterations (``trace="once"``), and evaluating them is most of an
    iteration's work, so an evaluation is kept (``memo``, keyed by the record and the exact
    bytes of the materials; a per-group one serves a plain request too: the same sums).
    """
    key = (id(rec), rd.tobytes(), rs.tobytes(), ne.tobytes(), np.asarray(receiver_n, np.float64).tobytes())
    got = memo.get(key)
    if got is None or (per_group and got[1] is None):
        res = rec.evaluate(rd, rs, ne, receiver_n=receiver_n, per_group=per_group)
        got = res if per_group else (res, None)
        memo.pop(key, None)
        memo[key] = got
        while len(memo) > EVALUATIONS_KEPT:
            memo.pop(next(iter(memo)))
    return got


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
              steps: int, max_angle_deg: float = 60.0, jump_ratio: float = 10.0,
              max_concave_deg: float = 15.0, inner_px: int = 3) -> np.ndarray:
    """Extend each region's label over the unmarked rim of the same surface, one pixel per step.

    A pixel joins a neighbour's region only across a mesh edge (no depth jump), where its
    normal is within ``max_angle_deg`` of the normal of the region pixel the growth started
    from (carried along, so that a chain of small turns cannot creep round a corner), and
    where the surface does not turn concavely: the step from the neighbour to the pixel may
    rise above the neighbour's tangent plane by at most ``max_concave_deg``.  The rim of a
    cylinder seen at grazing view joins the cylinder (it turns away from the viewer, convexly,
    its normals by up to about 50 degrees over a few pixels); the table it stands on does not,
    neither where the normals turn by 90 degrees nor at the crease itself, whose normals the
    grid's smoothing windows mix to tens of degrees (joined, a strip of table lit as if it were
    the cylinder shone into the cylinder's foot and highlight: n of the paper's pair rose by 4 %).
    The normal a region pixel passes on is therefore that of the nearest region pixel at least
    ``inner_px`` inside the region: the region's own edge may lie on such a crease.
    """
    lab = label.copy()
    nrm = np.nan_to_num(normals)
    seed = nrm.copy()
    for i in np.unique(lab[lab >= 0]):
        mine = lab == i
        inner = ndimage.binary_erosion(mine, iterations=int(inner_px))
        if inner.any():
            _, (iv, iu) = ndimage.distance_transform_edt(~inner, return_indices=True)
            seed[mine] = nrm[iv[mine], iu[mine]]
    pts = np.nan_to_num(points.astype(np.float64))
    rng = np.linalg.norm(pts - eye, axis=2)
    cos_max = np.cos(np.radians(max_angle_deg))
    sin_concave = np.sin(np.radians(max_concave_deg))
    h, w = lab.shape
    valid = np.asarray(valid, dtype=bool)
    directions = ((0, 1), (0, -1), (1, 0), (-1, 0))
    for _ in range(steps):
        # Only the frontier can join: unlabelled valid pixels with a labelled 4-neighbour.  The tests
        # run on those pixels alone (the same arithmetic per pixel as over the whole grid).
        labelled = lab >= 0
        near = np.zeros((h, w), dtype=bool)
        near[:, 1:] |= labelled[:, :-1]
        near[:, :-1] |= labelled[:, 1:]
        near[1:, :] |= labelled[:-1, :]
        near[:-1, :] |= labelled[1:, :]
        fv, fu = np.nonzero(near & ~labelled & valid)
        if fv.size == 0:
            break                                   # nothing more to reach
        grown, grown_seed = lab.copy(), seed.copy()
        open_ = np.ones(fv.size, dtype=bool)        # not joined by an earlier direction of this step
        p_q, n_q, r_q = pts[fv, fu], nrm[fv, fu], rng[fv, fu]
        for dv, du in directions:
            qv, qu = fv - dv, fu - du               # the neighbour at (v - dv, u - du)
            inside = (qv >= 0) & (qv < h) & (qu >= 0) & (qu < w)
            qv, qu = np.where(inside, qv, 0), np.where(inside, qu, 0)
            src = np.where(inside, lab[qv, qu], -1)
            ns = np.where(inside[:, None], seed[qv, qu], 0.0)
            nq = np.where(inside[:, None], nrm[qv, qu], 0.0)     # the neighbour's own normal
            ps = np.where(inside[:, None], pts[qv, qu], 0.0)
            step = p_q - ps
            dist = np.linalg.norm(step, axis=1)
            rise = np.einsum("ij,ij->i", nq, step) / np.maximum(dist, 1e-12)
            ok = (open_ & (src >= 0) & (np.einsum("ij,ij->i", n_q, ns) >= cos_max)
                  & (dist <= jump_ratio * pitch * r_q) & (rise <= sin_concave))
            grown[fv[ok], fu[ok]] = src[ok]
            grown_seed[fv[ok], fu[ok]] = ns[ok]
            open_ &= ~ok
        if np.array_equal(grown, lab):
            break                                   # nothing more to reach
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


def _refined_receivers(prep: PreparedRegion, coarse: np.ndarray, values: np.ndarray, noise: np.ndarray, step: int,
                       fine_step: int, relative: float):
    """Fine receivers where the coarse lattice's interreflection is steep, and the pixels they serve.

    A coarse cell (the ``step`` x ``step`` pixels around a coarse receiver) is refined when its
    receiver's value differs from a lattice neighbour's by more than ``relative`` of the observed
    intensity there and by more than 3 times the difference's Monte Carlo noise (``noise``: each
    receiver's 1-sigma, in any channel); the refined cells are widened by one cell.  Returns the fine
    receivers (region pixel indices, not coarse ones) and the (N,) bool zone of refined pixels.
    """
    zone = np.zeros(prep.size, dtype=bool)
    if fine_step >= step or coarse.size == 0:
        return np.zeros(0, dtype=np.int64), zone
    cv, cu = prep.v[coarse] // step, prep.u[coarse] // step
    c0v, c0u = int(cv.min()), int(cu.min())
    gh, gw = int(cv.max()) - c0v + 1, int(cu.max()) - c0u + 1
    grid = np.full((gh, gw, 3), np.nan)
    grid[cv - c0v, cu - c0u] = values
    sig = np.full((gh, gw, 3), np.nan)
    sig[cv - c0v, cu - c0u] = noise
    obs = np.full((gh, gw), np.nan)
    obs[cv - c0v, cu - c0u] = np.max(np.maximum(prep.intensity[coarse], 1e-6), axis=1)
    steep = np.zeros((gh, gw), dtype=bool)
    for dv, du in ((0, 1), (1, 0)):
        a = grid[:gh - dv, :gw - du]
        b = grid[dv:, du:]
        s2 = np.sqrt(sig[:gh - dv, :gw - du] ** 2 + sig[dv:, du:] ** 2)
        diff = np.nan_to_num(np.abs(a - b) - 3.0 * s2, nan=0.0).max(axis=2)     # beyond the noise
        with np.errstate(invalid="ignore", divide="ignore"):
            d = diff / np.fmin(obs[:gh - dv, :gw - du], obs[dv:, du:])
        hit = np.nan_to_num(d) > relative
        steep[:gh - dv, :gw - du] |= hit
        steep[dv:, du:] |= hit
    steep = ndimage.binary_dilation(steep, iterations=1)
    pv, pu = prep.v // step - c0v, prep.u // step - c0u
    inside = (pv >= 0) & (pv < gh) & (pu >= 0) & (pu < gw)
    zone[inside] = steep[pv[inside], pu[inside]]
    ok = prep.measured & prep.reliable & np.isfinite(prep.normals).all(axis=1)
    fine = zone & ok & (prep.v % fine_step == fine_step // 2) & (prep.u % fine_step == fine_step // 2)
    fine[coarse] = False
    return np.flatnonzero(fine), zone


def _unexplained(prep: PreparedRegion, fit: ReflectanceFit, intensity: np.ndarray, initial: ReflectanceFit,
                 st: FitSettings) -> np.ndarray:
    """(N,) bool: pixels flagged before compensation whose compensated excess the model does not explain.

    The relative residual ``(I - I_ind - L (Rd cos(alpha) + Rs cos(beta)^n)) / (L Rd cos(alpha))`` is
    averaged over a window (``RETURN_WINDOW_PX``) of diffuse-only pixels; its centre and spread come from
    the windows of the pixels the detection left alone (median, 1.4826 MAD; all of them where the detection
    flagged nearly everything, as on a concave corner).  A flagged pixel whose window lies more than
    ``max(tolerance_sigma x spread, RETURN_MIN_RELATIVE)`` from the centre, on either side, stays out.
    """
    flagged0 = initial.pixels.cls == INTERREFLECTION
    out = np.zeros(prep.size, dtype=bool)
    if not flagged0.any():
        return out
    cand = (initial.pixels.cls == DIFFUSE) | flagged0
    rd = np.asarray(fit.Rd, float)
    diffuse = prep.L * rd * prep.cos_alpha[:, None]
    lobe = prep.L * np.asarray(fit.Rs, float) * (np.clip(prep.cos_beta, 0, 1) ** fit.n)[:, None] \
        if st.highlight else 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = (intensity - diffuse - lobe) / np.maximum(diffuse, 1e-300)
    v0, u0 = int(prep.v.min()), int(prep.u.min())
    hh, ww = int(prep.v.max()) - v0 + 1, int(prep.u.max()) - u0 + 1
    img = np.zeros((hh, ww, 3))
    cnt = np.zeros((hh, ww))
    lv, lu = prep.v[cand] - v0, prep.u[cand] - u0
    img[lv, lu] = np.nan_to_num(rel[cand])
    cnt[lv, lu] = 1.0
    size = (2 * RETURN_WINDOW_PX + 1, 2 * RETURN_WINDOW_PX + 1)
    sr = cv2.boxFilter(img, cv2.CV_64F, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    sc = cv2.boxFilter(cnt, cv2.CV_64F, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    mean = sr[prep.v - v0, prep.u - u0] / np.maximum(sc[prep.v - v0, prep.u - u0], 1.0)[:, None]
    clean = cand & ~flagged0
    with np.errstate(invalid="ignore", divide="ignore"):
        share = float(np.max((prep.intensity[clean] - intensity[clean]).sum(axis=0)
                             / np.maximum(prep.intensity[clean].sum(axis=0), 1e-300))) if clean.any() else 1.0
    if clean.sum() < max(50, RETURN_MIN_CLEAN * cand.sum()) or share > RETURN_MAX_CLEAN_SHARE:
        # No clean part to judge the model by: the detection flagged nearly everything, or what it left
        # carries interreflection too (all over the region, as on a concave corner, where the detection
        # fails), so the model's errors there are as large as anywhere; a cut by their spread would keep
        # the over-corrections of a strongly coupled loop (Rd 4 % low there).  All come back.
        return out
    ref = clean
    centre = np.median(mean[ref], axis=0)
    spread = 1.4826 * np.median(np.abs(mean[ref] - centre), axis=0)
    limit = np.maximum(float(st.tolerance_sigma) * spread, RETURN_MIN_RELATIVE)
    out = flagged0 & np.any(np.abs(mean - centre) > limit, axis=1)
    return out


def _lobe_of(prep: PreparedRegion, hl: np.ndarray, intensity: np.ndarray, rd: np.ndarray):
    """(n, Rs) of the joint highlight fit on ``intensity`` with the diffuse part ``rd`` removed."""
    s = (intensity[hl] - prep.L[hl] * rd * prep.cos_alpha[hl][:, None]) / prep.L[hl]
    n, rs, *_ = joint_highlight(s, prep.L[hl], prep.cos_beta[hl])
    return float(n), np.asarray(rs, float)


def _compensated_budget(prep: PreparedRegion, st: FitSettings, fit: ReflectanceFit, ind: np.ndarray,
                        group_fields: list, full_field: np.ndarray, no_surroundings_field: Optional[np.ndarray]):
    """The compensated fit's uncertainty budget and the figures behind it.

    Sources (besides the fit's own statistical one):

    * ``render_noise`` (type A): the fit repeated with the interreflection of each sample
      group (independent subsets of the render's directions, as re-rendering with other
      seeds); the spread of the results over the square root of their number.
    * ``surroundings_model`` (type B): the light the modelled surroundings reflect onto the
      region, taken as uncertain by its whole size (uniform, +-100 %): the change of each
      parameter when it is left out, / sqrt(3).
    * ``unmodelled_light`` (type B): light the model does not contain -- surfaces the
      digitizer did not see, surroundings taken as matte -- adds to every pixel of a
      region roughly in proportion to L(r), not to cos(alpha), and so shows as an
      intercept of the compensated cosine curve ``I / L = Rd cos(alpha) + c``.  The term
      is the change of each parameter when that light (c L) is removed; only where the
      region's cos(alpha) spans enough (a spread of at least ``INTERCEPT_MIN_SPREAD``) to
      tell an intercept from a slope -- on a flat plate it cannot, and the term is left out
      (recorded as such).

    Both are propagated with the fit's pixel classes held fixed: Rd by its least squares
    (linear in the intensities), Rs and n by the joint highlight fit on the changed
    highlight pixels.
    """
    b = UncertaintyBudget()
    own = getattr(fit, "budget", None)
    if isinstance(own, UncertaintyBudget):
        b.merge(own)
    else:
        b.add("Rd", "statistical", fit.Rd_sigma, "A", "least squares of the compensated cosine curve")
        if st.highlight:
            b.add("Rs", "statistical", fit.Rs_sigma, "A", "joint highlight fit of the compensated highlight")
            b.add("n", "statistical", fit.n_sigma, "A", "joint highlight fit of the compensated highlight")
    cls = fit.pixels.cls
    kept = cls == DIFFUSE
    hl = (cls == HIGHLIGHT) if st.highlight else np.zeros(prep.size, dtype=bool)
    info: dict = {}
    if kept.sum() < 3:
        return b, info
    base = prep.intensity - full_field
    L, ca = prep.L[kept], prep.cos_alpha[kept]
    rd0 = wls_rd(base[kept], L, ca)
    lobe = hl.sum() >= max(st.min_highlight, 3)
    n0, rs0 = _lobe_of(prep, hl, base, rd0) if lobe else (float("nan"), np.full(3, np.nan))

    def shifted(intensity, rd=None):
        rd = wls_rd(intensity[kept], L, ca) if rd is None else rd
        if not lobe:
            return rd - rd0, np.zeros(3), 0.0
        n, rs = _lobe_of(prep, hl, intensity, rd)
        return rd - rd0, rs - rs0, n - n0

    if len(group_fields) > 1:
        d = [shifted(prep.intensity - g) for g in group_fields]
        k = len(d)
        sig = [np.std(np.array([x[j] for x in d]), axis=0, ddof=1) / np.sqrt(k) for j in range(3)]
        method = (f"the fit repeated with each of {k} independent sample groups of the interreflection render "
                  f"(as re-rendering with other seeds): their spread / sqrt({k})")
        b.add("Rd", "render_noise", sig[0], "A", method)
        if st.highlight:
            b.add("Rs", "render_noise", sig[1], "A", method)
            b.add("n", "render_noise", sig[2], "A", method)
        info["render_noise"] = {"groups": k, "Rd": sig[0].tolist(), "Rs": sig[1].tolist(), "n": float(sig[2])}
    if no_surroundings_field is not None:
        drd, drs, dn = shifted(prep.intensity - no_surroundings_field)
        method = ("the light the modelled surroundings reflect onto the region, uncertain by its whole size "
                  "(uniform +-100 %): each parameter's change when it is left out, / sqrt(3)")
        k3 = 1.0 / np.sqrt(3.0)
        b.add("Rd", "surroundings_model", k3 * np.abs(drd), "B", method)
        if st.highlight:
            b.add("Rs", "surroundings_model", k3 * np.abs(drs), "B", method)
            b.add("n", "surroundings_model", k3 * abs(dn), "B", method)
        info["surroundings_model"] = {"Rd_shift": drd.tolist(), "Rs_shift": np.asarray(drs).tolist(),
                                      "n_shift": float(dn)}
    # the compensated cosine curve's intercept: I = a L cos(alpha) + c L, per channel
    spread = float(np.std(ca))
    if spread < INTERCEPT_MIN_SPREAD:
        info["unmodelled_light"] = {"identifiable": False, "cos_alpha_spread": spread}
        return b, info
    y = base[kept]
    A = np.stack([L * ca[:, None], L], axis=-1)                         # (K, 3, 2)
    ata = np.einsum("kci,kcj->cij", A, A)
    aty = np.einsum("kci,kc->ci", A, y)
    try:
        coef = np.linalg.solve(ata, aty[..., None])[..., 0]             # (3, 2): a, c per channel
    except np.linalg.LinAlgError:
        return b, info
    a, c = coef[:, 0], coef[:, 1]
    drd, drs, dn = shifted(base - c * prep.L, rd=a)
    method = ("light the model does not contain (surfaces the digitizer did not see, surroundings taken as "
              "matte): the intercept c of the compensated cosine curve I/L = Rd cos(alpha) + c, each parameter's "
              "change when c L is removed")
    b.add("Rd", "unmodelled_light", np.abs(drd), "B", method)
    if st.highlight:
        b.add("Rs", "unmodelled_light", np.abs(drs), "B", method)
        b.add("n", "unmodelled_light", abs(dn), "B", method)
    info["unmodelled_light"] = {"identifiable": True, "cos_alpha_spread": spread, "intercept_per_L": c.tolist(),
                                "Rd_shift": drd.tolist(), "Rs_shift": np.asarray(drs).tolist(), "n_shift": float(dn)}
    return b, info


def _region_flags(r: "RegionResult") -> List[str]:
    """Warnings, in words, for a compensated region that got worse or moved the wrong way."""
    out = []
    ini, fit = r.initial, r.fit
    # The residuals compared on the pixels both fits used: the compensated fit also takes back the
    # pixels the detection flagged, whose own scatter is no measure of whether the model made the
    # clean ones worse.
    a, b = _same_pixel_rms(ini, fit), _same_pixel_rms(fit, ini)
    r.residual_check = {"cosine_fit_rms_relative_same_pixels": [a.tolist(), b.tolist()],
                        "pixels": int(((ini.pixels.cls == DIFFUSE) & (fit.pixels.cls == DIFFUSE)).sum())}
    if np.any(b > RESIDUAL_RISE * a):
        out.append(f"{r.name}: the cosine-fit RMS / Rd rose on compensation from {_fmt3(a)} (detection only) to "
                   f"{_fmt3(b)} on the pixels both fits used: the modelled interreflection makes the fit worse "
                   "there (a rim, crease or crevice the scan's mesh gets wrong, surroundings of the wrong "
                   "material, or light from surfaces the digitizer did not see); the interreflection overlay "
                   "shows where, and the detection-only fit may be the better one")
    if fit.settings.highlight:
        a, b = (np.asarray(x.residuals.get("highlight_fit_rms", np.nan), float) for x in (ini, fit))
        if np.any(b > RESIDUAL_RISE * a):
            out.append(f"{r.name}: the highlight-fit RMS rose on compensation from {_fmt3(a)} (detection only) to "
                       f"{_fmt3(b)}: the modelled interreflection does not match the highlight (check the "
                       "surroundings' material and the region's rim)")
    # The detection's own one-sided cut leaves the detection-only Rd up to its least flagged excess
    # (RETURN_MIN_RELATIVE of Rd) low, which the compensated fit may take back: no wrong way.
    s_rd = np.sqrt(r.sigma("Rd") ** 2 + np.asarray(ini.Rd_sigma, float) ** 2)
    allowed = np.maximum(WRONG_WAY_SIGMA * s_rd, RETURN_MIN_RELATIVE * np.abs(np.asarray(ini.Rd, float)))
    up = np.asarray(fit.Rd, float) - np.asarray(ini.Rd, float) > allowed
    if up.any():
        ch = ", ".join(c for c, u in zip("RGB", up) if u)
        out.append(f"{r.name}: Rd rose on compensation from {_fmt3(ini.Rd)} to {_fmt3(fit.Rd)} (by more than "
                   f"{WRONG_WAY_SIGMA:g} sigma and {100 * RETURN_MIN_RELATIVE:g} % in {ch}), although removing interreflection can only lower it: the model "
                   "adds light the scan does not show; check the surroundings' material, the region's rim and the "
                   "light file")
    if fit.settings.highlight and np.isfinite(fit.n) and np.isfinite(ini.n):
        s_n = float(np.sqrt(np.nan_to_num(r.sigma("n")) ** 2 + np.nan_to_num(ini.n_sigma) ** 2))
        if fit.n < ini.n - WRONG_WAY_SIGMA * s_n:
            out.append(f"{r.name}: n fell on compensation from {ini.n:.1f} to {fit.n:.1f} (by more than "
                       f"{WRONG_WAY_SIGMA:g} sigma), although interreflection only broadens a highlight: the model "
                       "puts light into the highlight that the scan does not show")
    return out


def _same_pixel_rms(fit: ReflectanceFit, ref: Optional[ReflectanceFit] = None) -> np.ndarray:
    """(3,) RMS of the cosine-curve residual / Rd over the diffuse pixels ``fit`` used (and ``ref`` too)."""
    px = fit.pixels
    use = px.cls == DIFFUSE
    if ref is not None:
        use &= ref.pixels.cls == DIFFUSE
    if not use.any():
        return np.full(3, np.nan)
    cb = np.cos(np.radians(px.beta_deg[use]))
    model = np.asarray(fit.Rd) * px.cos_alpha[use][:, None]
    if fit.settings.highlight:
        model = model + np.asarray(fit.Rs) * (np.clip(cb, 0, 1) ** fit.n)[:, None]
    e = px.I_over_L[use] - model
    return np.sqrt(np.mean(e * e, axis=0)) / np.maximum(np.abs(np.asarray(fit.Rd, float)), 1e-300)


def _fmt3(v) -> str:
    return "[" + ", ".join(f"{x:.4f}" for x in np.asarray(v, float)) + "]"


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
        off_highlight = (cb < np.cos(np.radians(beta_t))) & ~scan.saturated()[vv, uu]
        I = scan.intensity()[vv, uu]
        E = att.L(r) * np.maximum(ca, 0.0)[:, None]            # direct irradiance term L cos(alpha)
        ok = self._usable(scan, pts, nrm, P, pitch, I, E, (ca >= 0.3) & (cv >= 0.3) & off_highlight, cancel)
        if ok.sum() < 10:
            # Surroundings seen and lit only at grazing angles (a table the lamp skims): their albedo is
            # less certain, but leaving them black drops their light altogether (on the paper's pair the
            # table's light is 0.25 % of the cylinders' signal, Rd came out that much high).
            ok = self._usable(scan, pts, nrm, P, pitch, I, E, (ca >= 0.05) & (cv >= 0.05) & off_highlight, cancel)
            if ok.sum() >= 10:
                self.source = "fitted (lit or seen at grazing angles only)"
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

    @staticmethod
    def _usable(scan, pts, nrm, P, pitch, I, E, ok, cancel) -> np.ndarray:
        """Pixels of ``ok`` that see the light and whose albedo is at most 1."""
        ok = ok.copy()
        if ok.any():
            shadow = shadowed_pixels(scan, pts[ok], nrm[ok], P, pitch, cancel=cancel)
            ok[np.flatnonzero(ok)[shadow]] = False
        # An albedo above 1 reflects more than the surface receives: a normal the grid got wrong
        # (silhouettes, grazing view) or a highlight; such pixels say nothing about the colour.
        with np.errstate(invalid="ignore", divide="ignore"):
            ok &= np.all(I <= 1.0 * E, axis=1) & np.all(E > 0, axis=1)
        return ok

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

    def update(self, gather: np.ndarray) -> None:
        """Rd of each cluster = median of I / (L cos alpha + G), G the unit diffuse gather at its samples."""
        if self.stated is not None or len(self.rd) == 0 or len(gather) == 0:
            return
        new = self.rd.copy()
        for j in range(len(self.rd)):
            m = self._mi == j
            if not m.any():
                continue
            for c in range(3):
                new[j, c] = min(float(np.median(self._I[m, c] / np.maximum(self._E[m, c] + gather[m, c], 1e-300))),
                                1.0)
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


def save_materials(result: CompensationResult, path: PathLike, timings: bool = True) -> dict:
    """Write ``materials.json``, a class map PNG per region and (compensated) the interreflection map.

    ``timings=False`` leaves the loop's wall-clock times (``seconds``, ``render_seconds``,
    ``phase_seconds``) out, so that the same inputs give the same file bit for bit (batch runs).
    """
    doc = result.to_dict()
    if not timings and doc.get("compensation"):
        for k in TIMING_KEYS:
            doc["compensation"].pop(k, None)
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
