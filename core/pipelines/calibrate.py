"""Calibrate: the light's position and fall-off from a cylinder scan and white-plate scans, to a calibration file.

The one calibration procedure (METHOD §3-§4), for ``reflectlab calibrate``, the
calibration wizard (page by page) and the workstation's *Calibrate* menu:

1. **cylinders** -- :meth:`CalibrationRun.find_cylinders`: the cylinders of the
   cylinder scan are found and fitted without masks
   (:func:`~reflectlab.core.method.cylinder_segmentation.segment_cylinders`) and each
   one's highlight streak is detected
   (:func:`~reflectlab.core.method.light_position.observe_cylinders`); a cylinder that
   cannot be used is named with why (``problems``), not raised.  Or
   :meth:`~CalibrationRun.use_cylinder_regions`: the user's own regions.
2. **light position** -- :meth:`~CalibrationRun.solve_light`: P with its
   covariance from the usable cylinders and the user's endpoint picks
   (:meth:`~CalibrationRun.set_picks`).
3. **working range** -- :meth:`~CalibrationRun.working_range`: the distances
   from P at which objects sit (from the cylinder scan,
   :func:`~reflectlab.core.model.calibration.working_range_mm`), or the user's
   (:meth:`~CalibrationRun.set_working_range`).
4. **plate samples** -- :meth:`~CalibrationRun.add_plate`: a plate scan's
   usable pixels and its L(r) samples
   (:func:`~reflectlab.core.method.light_color.plate_samples`, in the fit's bins); a
   scan without usable pixels is kept with the reason.
   With a camera calibration in the run (step 3b) the plate scan is linearised
   through it first: the step measures a copy that carries it, the scan as
   recorded stays as it is (:attr:`PlateStep.recorded_scan`).
3b. **camera** (optional) -- :meth:`~CalibrationRun.add_chart` and
   :meth:`~CalibrationRun.fit_camera`: the camera's response, white balance and
   colour matrix from ColorChecker scans
   (:func:`~reflectlab.core.method.camera_calibration.fit_camera_calibration`).  It
   needs P (the chart's irradiance ``cos(alpha)``, and ``r`` for L(r)), which is
   geometric and unaffected by the tone curve, so it follows step 2; it comes
   before the plates, whose L(r) needs linear images.  L(r) is not known yet
   then: the first fit takes L constant over the board (its notes say so); a fit
   made again once the fall-off is fitted uses L(r) (the second round of
   :func:`~reflectlab.core.method.camera_calibration.fit_camera_and_attenuation`), and
   the plates then follow the new camera (:attr:`~CalibrationRun.plates_stale`).
   A camera whose images are linear already needs none: the step is skipped.
5. **coverage** -- :meth:`~CalibrationRun.update_coverage`: which part of the
   working range the plates cover and where to put the plate next.
6. **fall-off** -- :meth:`~CalibrationRun.fit_falloff`: kq, kl, kc per
   channel with their covariance
   (:func:`~reflectlab.core.method.light_color.fit_attenuation`, on the pixels step 4
   selected).
7. **calibration file** -- :meth:`~CalibrationRun.calibration`, and
   :meth:`~CalibrationRun.light`, the light a session takes
   (:func:`~reflectlab.core.model.calibration.calibrated_light`).

:func:`calibrate` runs every step for the CLI; the wizard calls the steps one
page at a time, each in a worker task.  Each step returns its result (with its
uncertainty or report) and records it in the run, which forgets what a change
upstream makes stale (a new cylinder scan forgets the light and the range; a
light that moved makes the plates' distances stale, :attr:`~CalibrationRun.plates_stale`).
A step records its result only if its inputs are still the run's when it ends
(a newer scan that arrived meanwhile wins); the caller tells by ``result is
run.<field>``.  Steps take ``progress(fraction, message)`` and ``cancel`` (a
:class:`~reflectlab.core.progress.CancelToken`); a cancelled step raises
:class:`~reflectlab.core.progress.Cancelled` and records nothing.  Qt-free.
"""
from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..model.calibration import Calibration, calibrated_light, calibration_from, plate_coverage, working_range_mm
from ..method.light_color import PlateSamples, plate_samples
from ..model.camera import linearise_scan
from ..errors import CalibrationError
from ..progress import check, report, sub_progress

#: The light-position methods (:func:`~reflectlab.core.method.light_position.estimate_light_position`).
METHODS = ("streak", "paper")


# -- step results -----------------------------------------------------------------------------
@dataclass
class CylinderStep:
    """Step 1's result: the cylinders of the cylinder scan.

    Attributes
    ----------
    masks : list of (H, W) bool, one per cylinder.
    names : list of str.
    segmentation : CylinderSegments or None (None: the user's regions, not segmented).
    observations : list of CylinderObservation or None per cylinder (None: not observed yet, or a
        problem); empty when the user's regions were taken without observing them.
    problems : dict, cylinder index -> what is wrong with it (no streak, not a cylinder).
    """

    masks: list
    names: list
    segmentation: object = None
    observations: list = field(default_factory=list)
    problems: Dict[int, str] = field(default_factory=dict)

    @property
    def usable(self) -> List[int]:
        """Indices of the cylinders the light position is solved from (those without a problem)."""
        return [i for i in range(len(self.masks)) if i not in self.problems]

    @property
    def normals(self):
        return getattr(self.segmentation, "normals", None)

    def __len__(self) -> int:
        return len(self.masks)


@dataclass
class PlateStep:
    """Step 4's result for one plate scan: its usable pixels' distances and L(r) samples, or why none.

    Attributes
    ----------
    name : str, the scan's name (the session's, or its folder).
    scan : Scan
    samples : PlateSamples or None (None: no usable pixels, ``error`` says why).
    error : str
    light_position_mm : (3,) the P its distances are from.
    region : (H, W) bool or None, the plate region (None: every measured pixel).
    placement : dict or None, where the scan came from (recorded in the calibration file).
    recorded_scan : Scan or None, the scan as the digitizer recorded it when ``scan`` is a copy
        linearised through the run's camera calibration (None: ``scan`` is the recorded one).
    camera_sha256 : str, the camera calibration ``scan`` was linearised through by the run ("" none).
    """

    name: str
    scan: object
    samples: Optional[PlateSamples]
    error: str
    light_position_mm: np.ndarray
    region: Optional[np.ndarray] = None
    placement: Optional[dict] = None
    recorded_scan: object = None
    camera_sha256: str = ""

    @property
    def source_scan(self):
        """The scan as recorded (what a new measurement starts from)."""
        return self.recorded_scan if self.recorded_scan is not None else self.scan

    @property
    def usable(self) -> bool:
        return self.samples is not None and self.samples.r_mm.size > 0

    @property
    def r_mm(self) -> np.ndarray:
        return self.samples.r_mm if self.samples is not None else np.zeros(0)

    @property
    def r_bins_mm(self) -> np.ndarray:
        return self.samples.r_bins_mm if self.samples is not None else np.zeros(0)

    @property
    def L_bins(self) -> np.ndarray:  # noqa: N802 (L is the method's symbol)
        return self.samples.L_bins if self.samples is not None else np.zeros((0, 3))

    def summary(self) -> tuple:
        """(median r, (1st, 99th percentile of r), usable pixel count); NaN and 0 without pixels."""
        r = self.r_mm
        if r.size == 0:
            return float("nan"), (float("nan"), float("nan")), 0
        return float(np.median(r)), (float(np.percentile(r, 1)), float(np.percentile(r, 99))), int(r.size)


def through_camera(scan, camera):
    """``(scan to measure, recorded scan or None, camera sha256)``: a copy of ``scan`` carrying ``camera``.

    A scan that carries a camera calibration of its own (taken with ``--camera``), or no ``camera``,
    is measured as it is.  The copy shares the arrays; only its metadata differs.
    """
    import copy

    if camera is None or scan.meta.camera_calibration is not None:
        return scan, None, ""
    c = copy.copy(scan)
    c.meta = copy.copy(scan.meta)
    linearise_scan(c, camera)
    return c, scan, camera.sha256()


def measure_plate(name: str, scan, light_position_mm, *, region=None, beta_t_deg: Optional[float] = None,
                  index: int = 0, placement: Optional[dict] = None, camera=None) -> PlateStep:
    """One plate scan's samples for P (step 4, without a run); no usable pixels come back as ``error``.

    ``camera`` (a CameraCalibration): the scan is measured through it (:func:`through_camera`).
    """
    P = np.asarray(light_position_mm, float).reshape(3).copy()
    measured, recorded, sha = through_camera(scan, camera)
    try:
        smp = plate_samples(measured, P, region=region, beta_t_deg=beta_t_deg, index=index)
    except CalibrationError as exc:
        return PlateStep(name, measured, None, str(exc), P, region, placement, recorded, sha)
    return PlateStep(name, measured, smp, "", P, region, placement, recorded, sha)


# -- the run ------------------------------------------------------------------------------
class CalibrationRun:
    """One calibration in progress: the steps' results so far (see the module docstring).

    Parameters
    ----------
    method : "streak" (default) or "paper", the light-position method.
    beta_t_deg : float or None, the plates' highlight threshold (None: a lobe test per scan).
    light : Light, optional; a light whose position the plates are measured from when no cylinder
        scan is solved in this run (the workstation's *Fit light colour* on a loaded light).

    Attributes (read them; the steps write them)
    ----------
    cylinder_scan, cylinder_scan_name, cylinder_placement
    cylinders : CylinderStep or None
    picks : dict, cylinder index -> [[u, v], [u, v]], the user's endpoint picks
    light_result : LightPositionResult or None
    working_range_mm : (lo, hi) or None; ``working_range_edited`` says it is the user's
    plates : list of PlateStep
    coverage : PlateCoverage or None
    attenuation : AttenuationFit or None; ``attenuation_error`` the last fit's refusal
    charts : list of (name, Scan, placement), the ColorChecker scans (step 3b)
    camera : CameraCalibration or None; ``camera_error`` the last camera fit's refusal
    """

    def __init__(self, *, method: str = "streak", beta_t_deg: Optional[float] = None, light=None) -> None:
        if method not in METHODS:
            raise CalibrationError(f"unknown light-position method {method!r}: use 'streak' or 'paper'")
        if beta_t_deg is not None and not (0.0 < float(beta_t_deg) < 90.0):
            raise CalibrationError(f"the highlight threshold must be between 0 and 90 degrees, got {beta_t_deg}")
        self.method = method
        self.beta_t_deg = None if beta_t_deg is None else float(beta_t_deg)
        self.base_light = light
        self._lock = threading.RLock()
        self.cylinder_scan = None
        self.cylinder_scan_name: Optional[str] = None
        self.cylinder_placement: Optional[dict] = None
        self.cylinders: Optional[CylinderStep] = None
        self.picks: Dict[int, list] = {}
        self.light_result = None
        self.light_error = ""
        self.working_range_mm: Optional[Tuple[float, float]] = None
        self.working_range_edited = False
        self.plates: List[PlateStep] = []
        self.coverage = None
        self.attenuation = None
        self.attenuation_error = ""
        self.light_camera_sha256 = ""   # the camera the light position's cylinder scan went through
        self.notes: List[str] = []  # what was done to the scans on the way (e.g. their linearisation)
        self.charts: List[tuple] = []
        self.camera = None
        self.camera_error = ""

    # -- what the steps rest on ---------------------------------------------------------
    @property
    def light_position_mm(self) -> Optional[np.ndarray]:
        """P: the solved one, else the given light's, else None."""
        if self.light_result is not None:
            return np.asarray(self.light_result.position_mm, float)
        if self.base_light is not None:
            return np.asarray(self.base_light.position_mm, float)
        return None

    @property
    def usable_plates(self) -> List[PlateStep]:
        return [p for p in self.plates if p.usable]

    @property
    def plates_stale(self) -> bool:
        """Some plate was measured from another P (the light was solved again) or through another camera
        calibration than the run's (the camera was fitted again, or left out)."""
        P = self.light_position_mm
        if P is not None and any(not np.array_equal(p.light_position_mm, P) for p in self.plates):
            return True
        return any(p.camera_sha256 != self._camera_sha() for p in self.plates
                   if p.recorded_scan is not None or p.source_scan.meta.camera_calibration is None)

    def _camera_sha(self) -> str:
        return self.camera.sha256() if self.camera is not None else ""

    def _require_light(self) -> np.ndarray:
        P = self.light_position_mm
        if P is None:
            raise CalibrationError("solve the light position first: the plates' distances are measured from the lamp")
        return P

    # -- step 1: cylinders ----------------------------------------------------------------
    def set_cylinder_scan(self, scan, name: str = "cylinders", placement: Optional[dict] = None) -> None:
        """Take a (new) cylinder scan: what rested on the last one (cylinders, picks, light, range) is dropped."""
        with self._lock:
            self.cylinder_scan, self.cylinder_scan_name, self.cylinder_placement = scan, name, placement
            self.cylinders, self.picks, self.light_result, self.light_error = None, {}, None, ""
            self.working_range_mm, self.working_range_edited, self.coverage = None, False, None
            self.attenuation, self.attenuation_error = None, ""

    def find_cylinders(self, progress=None, cancel=None) -> CylinderStep:
        """Step 1: find, fit and observe the cylinders of the cylinder scan (no masks needed).

        Raises
        ------
        CalibrationError
            Fewer than three cylinders found (the segmentation's message names what it saw).
        """
        from ..method.cylinder_segmentation import segment_cylinders
        from ..method.light_position import observe_cylinders

        scan = self.cylinder_scan
        if scan is None:
            raise CalibrationError("no cylinder scan: scan the three cylinders first")
        segments = segment_cylinders(scan, progress=sub_progress(progress, 0.0, 0.3), cancel=cancel)
        problems: Dict[int, str] = {}
        # the scan's normals (most of the work) are computed once, for the segmentation and the streaks
        obs = observe_cylinders(scan, segments.masks, names=segments.names,
                                on_error=lambda i, exc: problems.__setitem__(i, str(exc)), normals=segments.normals,
                                progress=sub_progress(progress, 0.3, 1.0), cancel=cancel)
        step = CylinderStep(segments.masks, segments.names, segments, obs, problems)
        with self._lock:
            if scan is self.cylinder_scan:
                self.cylinders, self.picks, self.light_result = step, {}, None
        return step

    def use_cylinder_regions(self, masks: Sequence[np.ndarray], names: Sequence[str],
                             picks: Optional[Sequence] = None) -> CylinderStep:
        """Step 1 from the user's own regions (one mask per cylinder), optionally with their endpoint picks."""
        if self.cylinder_scan is None:
            raise CalibrationError("no cylinder scan: scan the three cylinders first")
        step = CylinderStep([np.asarray(m, bool).copy() for m in masks], [str(n) for n in names])
        with self._lock:
            self.cylinders, self.light_result = step, None
            self.picks = {i: [list(p) for p in q] for i, q in enumerate(picks or []) if q}
        return step

    def set_picks(self, index: int, picks: Optional[list]) -> None:
        """The user's two endpoint picks [[u, v], [u, v]] for cylinder ``index`` (None: the detected ones)."""
        with self._lock:
            if picks:
                self.picks[int(index)] = [[float(x) for x in p] for p in picks]
            else:
                self.picks.pop(int(index), None)
            self.light_result = None

    # -- step 2: light position -------------------------------------------------------------
    def solve_light(self, method: Optional[str] = None, progress=None, cancel=None):
        """Step 2: P with its covariance (``LightPositionResult``) from the usable cylinders and the picks.

        Raises
        ------
        CalibrationError, GeometryError
            Fewer than three usable cylinders, or a layout that cannot locate the light (the message
            names the cylinder and how to move it).
        """
        from ..method.light_position import estimate_light_position

        method = method or self.method
        if method not in METHODS:
            raise CalibrationError(f"unknown light-position method {method!r}: use 'streak' or 'paper'")
        with self._lock:
            scan, cyl, picks = self.cylinder_scan, self.cylinders, dict(self.picks)
        if scan is None or cyl is None:
            raise CalibrationError("find the cylinders first (scan the three cylinders)")
        good = cyl.usable
        if len(good) < 3:
            raise CalibrationError("the light position needs three cylinders with a highlight streak; "
                                   + "; ".join(cyl.problems[i] for i in sorted(cyl.problems)))
        # the streaks' intensities through the run's camera (their cross-sections are fitted in
        # linear units: on tone-curved codes the streak ends' profiles fail, P moved 2.5 mm at 320x240)
        camera = self.camera
        measured, _, camera_sha = through_camera(scan, camera)
        res = estimate_light_position(measured, [cyl.masks[i] for i in good], [picks.get(i) for i in good],
                                      method=method, names=[cyl.names[i] for i in good], normals=cyl.normals,
                                      progress=progress, cancel=cancel)
        with self._lock:
            if scan is self.cylinder_scan and cyl is self.cylinders and picks == self.picks:
                self.light_result, self.light_error, self.method = res, "", method
                self.light_camera_sha256 = camera_sha if camera is self.camera else "?"
                if not self.working_range_edited:
                    self.working_range_mm = None   # taken again from the new P (step 3)
                self.coverage, self.attenuation = None, None
        return res

    # -- step 3: working range --------------------------------------------------------------
    def working_range(self) -> Tuple[float, float]:
        """Step 3: the working range of r (mm), from the cylinder scan and P unless the user set it."""
        with self._lock:
            if self.working_range_mm is not None:
                return self.working_range_mm
            scan, cyl, P = self.cylinder_scan, self.cylinders, self.light_position_mm
        if scan is None or P is None:
            raise CalibrationError("the working range is taken from the cylinder scan: scan the cylinders and "
                                   "solve the light position first (or set the range)")
        masks = (cyl.masks if cyl is not None else None) or None
        wr = tuple(float(x) for x in working_range_mm(scan, P, masks))
        with self._lock:
            if scan is self.cylinder_scan and self.working_range_mm is None and np.array_equal(
                    P, self.light_position_mm):
                self.working_range_mm = wr
        return wr

    def set_working_range(self, lo_mm: float, hi_mm: float) -> Tuple[float, float]:
        """The user's working range (objects sit elsewhere than the cylinders stood)."""
        lo, hi = float(lo_mm), float(hi_mm)
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo and hi > lo * 1.05):
            raise CalibrationError(f"the working range must be 0 < lo < hi (hi above lo by more than 5 %), got "
                                   f"{lo:g}-{hi:g} mm")
        with self._lock:
            self.working_range_mm, self.working_range_edited, self.coverage = (lo, hi), True, None
        return lo, hi

    # -- step 4: plate samples ----------------------------------------------------------------
    def add_plate(self, scan, name: str, *, region=None, placement: Optional[dict] = None, progress=None,
                  cancel=None) -> PlateStep:
        """Step 4: a plate scan's L(r) samples; kept (with the reason) even without usable pixels."""
        check(cancel)
        P = self._require_light()
        report(progress, 0.0, f"measuring {name}")
        with self._lock:
            index, camera = len(self.plates), self.camera
        plate = measure_plate(name, scan, P, region=region, beta_t_deg=self.beta_t_deg, index=index,
                              placement=placement, camera=camera)
        check(cancel)
        with self._lock:
            if np.array_equal(P, self.light_position_mm) and camera is self.camera:
                self.plates.append(plate)
                self.coverage, self.attenuation, self.attenuation_error = None, None, ""
        report(progress, 1.0, f"{name} measured")
        return plate

    def remove_plate(self, index: int) -> PlateStep:
        """Leave plate scan ``index`` out of the calibration."""
        with self._lock:
            plate = self.plates.pop(int(index))
            self.coverage, self.attenuation, self.attenuation_error = None, None, ""
        return plate

    def remeasure_plates(self, progress=None, cancel=None) -> List[PlateStep]:
        """Step 4 again for every plate, from the current P and through the current camera calibration
        (after the light was solved again or the camera fitted again)."""
        P = self._require_light()
        with self._lock:
            before, camera = list(self.plates), self.camera
        out = []
        for i, p in enumerate(before):
            check(cancel)
            report(progress, i / max(len(before), 1), f"measuring {p.name}")
            out.append(measure_plate(p.name, p.source_scan, P, region=p.region, beta_t_deg=self.beta_t_deg, index=i,
                                     placement=p.placement, camera=camera))
        with self._lock:
            if before == self.plates and np.array_equal(P, self.light_position_mm) and camera is self.camera:
                self.plates = out
                self.coverage, self.attenuation, self.attenuation_error = None, None, ""
        report(progress, 1.0, "plates measured")
        return out

    # -- step 3b: the camera (optional) -------------------------------------------------------
    def add_chart(self, scan, name: str, placement: Optional[dict] = None) -> int:
        """Take a ColorChecker scan (raw codes) for the camera fit; returns how many the run holds.

        The camera fitted before is kept until :meth:`fit_camera` replaces it.

        Raises
        ------
        CalibrationError
            The scan is linearised already (it carries a camera calibration), or of another bit depth
            than the run's other chart scans.
        """
        if scan.meta.camera_calibration is not None:
            raise CalibrationError(f"chart scan {name} is linearised already (it carries a camera calibration): "
                                   "scan the chart as the camera records it (without --camera)")
        if scan.is_float:
            raise CalibrationError(f"chart scan {name} is a merged (HDR) float scan: scan the chart one exposure at "
                                   "a time (bracket off); scans at several exposures are fitted together")
        with self._lock:
            if self.charts and self.charts[0][1].max_code != scan.max_code:
                raise CalibrationError(f"chart scan {name} has another bit depth than {self.charts[0][0]}: "
                                       "calibrate one bit depth at a time")
            self.charts.append((name, scan, placement))
            self.camera_error = ""
            return len(self.charts)

    def remove_chart(self, index: int) -> tuple:
        """Leave chart scan ``index`` out of the camera fit (the camera fitted before is kept)."""
        with self._lock:
            return self.charts.pop(int(index))

    def fit_camera(self, *, bootstrap: int = 20, locate: str = "auto", progress=None, cancel=None):
        """Step 3b: the camera calibration (``CameraCalibration``) from the chart scans, under the light.

        The chart's irradiance comes from P and, once the fall-off is fitted, from L(r) (before: L taken
        constant over the board, which the result's notes say).  A new camera makes the plates stale: they
        are measured again through it (:meth:`remeasure_plates`) and the fall-off fitted again.  The light
        position is then solved again from the cylinder scan linearised through the new camera (when it
        was solved without it): the streaks' cross-sections are fitted in linear units (measured at
        320x240 with an S-curve camera: P 2.53 mm off from the raw codes, 0.41 mm through the camera).

        Raises
        ------
        CalibrationError
            No chart scan, no light position, too few unsaturated patches (lower the exposure), a fit that
            does not converge; the message is kept as ``camera_error``.
        """
        from ..method.camera_calibration import fit_camera_calibration
        from ..model.light_model import Light

        P = self.light_position_mm
        if P is None:
            raise CalibrationError("solve the light position first: the chart's lighting (cos alpha, r) is computed "
                                   "from the lamp's position")
        with self._lock:
            charts, fit = list(self.charts), self.attenuation
        if not charts:
            raise CalibrationError("no chart scan: put the ColorChecker in front of the digitizer, facing the lamp, "
                                   "and scan it")
        light = Light(P, None, fit.attenuation if fit is not None else None)
        resolve = self.cylinders is not None and self.light_result is not None
        try:
            camera = fit_camera_calibration([c[1] for c in charts], light, locate=locate, bootstrap=bootstrap,
                                            progress=sub_progress(progress, 0.0, 0.8 if resolve else 1.0),
                                            cancel=cancel)
        except CalibrationError as exc:
            with self._lock:
                if charts == self.charts:
                    self.camera_error = str(exc)
            raise
        with self._lock:
            if charts == self.charts and np.array_equal(P, self.light_position_mm):
                self.camera, self.camera_error = camera, ""
                if self.plates_stale:
                    self.attenuation, self.attenuation_error = None, ""
                resolve = resolve and self.light_stale
        if resolve:
            self.solve_light(progress=sub_progress(progress, 0.8, 1.0), cancel=cancel)
            report(progress, 1.0, "light position solved through the camera")
        return camera

    @property
    def light_stale(self) -> bool:
        """The light position was solved from the cylinder scan without the run's current camera."""
        return self.light_result is not None and self.light_camera_sha256 != self._camera_sha()

    def clear_camera(self) -> None:
        """No camera calibration (a camera whose images are linear already): the chart scans and the fitted
        camera are dropped, and plates measured through it become stale."""
        with self._lock:
            self.charts, self.camera, self.camera_error = [], None, ""
            if self.plates_stale:
                self.attenuation, self.attenuation_error = None, ""

    def chart_entries(self) -> list:
        """``{"kind": "chart", "scan_id", "name"[, "placement"]}`` of the chart scans the camera was fitted from."""
        if self.camera is None:
            return []
        used = set(self.camera.scans)
        out = []
        for name, scan, placement in self.charts:
            if scan.meta.scan_id in used:
                e = {"kind": "chart", "scan_id": scan.meta.scan_id, "name": name}
                if placement:
                    e["placement"] = dict(placement)
                out.append(e)
        return out

    # -- step 5: coverage -------------------------------------------------------------------------
    def update_coverage(self):
        """Step 5: the plates' coverage of the working range (``PlateCoverage``, with what to scan next)."""
        wr = self.working_range()
        with self._lock:
            dists = [p.r_mm for p in self.plates if p.usable]
        cov = plate_coverage(dists, wr)
        with self._lock:
            if wr == self.working_range_mm:
                self.coverage = cov
        return cov

    # -- step 6: fall-off -----------------------------------------------------------------------
    def fit_falloff(self, progress=None, cancel=None):
        """Step 6: kq, kl, kc per channel with their covariance (``AttenuationFit``) from the usable plates.

        Raises
        ------
        CalibrationError
            No usable plate, or plates that cannot determine three coefficients (what to scan next);
            the message is also kept as ``attenuation_error``.
        """
        from ..method.light_color import fit_attenuation

        P = self._require_light()
        with self._lock:
            plates = list(self.plates)
        usable = [p for p in plates if p.usable]
        if not usable:
            raise CalibrationError("no plate scan with usable plate pixels: scan the white plate at three or more "
                                   "distances from the lamp")
        if any(not np.array_equal(p.light_position_mm, P) for p in usable):
            raise CalibrationError("the plates' distances are from an older light position: measure them again")
        if self.plates_stale:
            raise CalibrationError("the plates were measured through another camera calibration than the run's: "
                                   "measure them again")
        try:
            fit = fit_attenuation([p.scan for p in usable], P, [p.region for p in usable], beta_t_deg=self.beta_t_deg,
                                  pixels=[p.samples.pixels for p in usable], progress=progress, cancel=cancel)
        except CalibrationError as exc:
            with self._lock:
                if plates == self.plates:
                    self.attenuation, self.attenuation_error = None, str(exc)
            raise
        with self._lock:
            if plates == self.plates and np.array_equal(P, self.light_position_mm):
                self.attenuation, self.attenuation_error = fit, ""
        return fit

    # -- step 7: the calibration ------------------------------------------------------------------
    def light(self):
        """The light a session takes (:func:`~reflectlab.core.model.calibration.calibrated_light`): P, its covariance,
        the attenuation when fitted, and the reports in its document."""
        base = self.light_result if self.light_result is not None else self.base_light
        if base is None:
            raise CalibrationError("the light position is not solved yet")
        return calibrated_light(base, self.attenuation)

    def scan_entries(self) -> list:
        """``{"kind", "scan_id", "name"[, "placement"]}`` of the cylinder scan and the usable plates."""
        def entry(kind, scan, name, placement):
            e = {"kind": kind, "scan_id": scan.meta.scan_id, "name": name}
            if placement:
                e["placement"] = dict(placement)
            return e

        out = [entry("cylinders", self.cylinder_scan, self.cylinder_scan_name, self.cylinder_placement)]
        return out + [entry("plate", p.scan, p.name, p.placement) for p in self.usable_plates]

    def calibration(self, *, digitizer, lamp: str = "", now=None, camera=None) -> Calibration:
        """Step 7: the calibration file's content (:class:`~reflectlab.core.model.calibration.Calibration`).

        ``camera`` (a :class:`~reflectlab.core.model.camera.CameraCalibration`) is kept in the
        file; by default the run's (step 3b, its chart scans listed with the others), else the one every
        plate scan carries, when they all carry the same (scans taken with ``--camera``), else none.
        """
        if self.light_result is None or self.attenuation is None or self.cylinder_scan is None:
            raise CalibrationError("the light position and the light colour are not both calibrated")
        if self.plates_stale:
            raise CalibrationError("the plates were measured through another camera calibration or from another "
                                   "light position: measure them again and fit the fall-off")
        scans = self.scan_entries()
        if camera is None and self.camera is not None:
            camera = self.camera
            scans = scans + self.chart_entries()
        if camera is None:
            camera = self.plates_camera()
        return calibration_from(self.light_result, self.attenuation, digitizer=digitizer, lamp=lamp,
                                scans=scans, working_range_mm=self.working_range(), now=now,
                                coverage=self.coverage,
                                segmentation=self.cylinders.segmentation if self.cylinders is not None else None,
                                camera=camera)

    def plates_camera(self):
        """The camera calibration all plate scans carry (the same document), else None."""
        docs = {json.dumps(p.scan.meta.camera_calibration, sort_keys=True)
                if p.scan.meta.camera_calibration is not None else None for p in self.plates}
        if len(docs) != 1 or None in docs:
            return None
        return self.plates[0].scan.meta.camera()


# -- the whole procedure -------------------------------------------------------------------------
def scan_identity(scan) -> dict:
    """``{"model", "serial_number", "firmware"}`` of the digitizer that took ``scan`` (its metadata)."""
    extra = scan.meta.extra or {}
    firmware = extra.get("firmware", "") if isinstance(extra, dict) else ""
    return {"model": scan.meta.device, "serial_number": scan.meta.serial_number, "firmware": str(firmware or "")}


def scan_placement(folder, scan) -> dict:
    """Where a scan came from, for the calibration file: its folder, time and virtual-lab scene if any."""
    out = {"folder": str(folder), "acquired_utc": scan.meta.acquired_utc}
    lab = (scan.meta.extra or {}).get("virtual_lab") if isinstance(scan.meta.extra, dict) else None
    if isinstance(lab, dict) and lab.get("scene"):
        out["virtual_lab_scene"] = Path(str(lab["scene"])).name
    return out


def calibrate(cylinder_scan, plate_scans: Sequence, *, cylinder_name: str = "cylinders",
              plate_names: Optional[Sequence[str]] = None, placements: Optional[Sequence[dict]] = None,
              method: str = "streak", beta_t_deg: Optional[float] = None, allow_partial_coverage: bool = False,
              digitizer=None, lamp: str = "", now=None, camera=None, camera_source: str = "", progress=None,
              cancel=None) -> Tuple[Calibration, CalibrationRun]:
    """Every step, from a cylinder scan and plate scans to a calibration (``reflectlab calibrate``).

    Parameters
    ----------
    cylinder_scan : Scan of three or more cylinders.
    plate_scans : Scans of the white plate, one per distance from the lamp.
    cylinder_name, plate_names : names recorded in the file (default "cylinders", "plate 1", ...).
    placements : optional, per scan (the cylinder scan first) a placement dict for the file.
    method, beta_t_deg : as :class:`CalibrationRun`.
    allow_partial_coverage : write the calibration though the plates leave part of the range uncovered.
    digitizer : identity dict (default: the cylinder scan's metadata).
    lamp : what the lamp is.
    camera : CameraCalibration, optional
        Every scan that carries no camera calibration of its own is linearised through it
        (:func:`~reflectlab.core.model.camera.linearise_scan`; ``camera_source`` names it in
        the notes), and the file keeps it.  Default: the one the plate scans carry, if they agree.

    Returns
    -------
    (Calibration, CalibrationRun) : the file's content and the steps' results (segments, P, coverage...).

    Raises
    ------
    CalibrationError
        Plates from another digitizer, fewer than three usable cylinders, a layout that cannot locate the
        light, a plate without usable pixels, incomplete coverage (unless allowed), or plates that cannot
        determine the fall-off; each message says what to do.
    """
    plates = list(plate_scans)
    names = list(plate_names) if plate_names is not None else [f"plate {i + 1}" for i in range(len(plates))]
    where = list(placements) if placements is not None else [None] * (len(plates) + 1)
    if len(names) != len(plates) or len(where) != len(plates) + 1:
        raise CalibrationError("give one name per plate scan and one placement per scan")
    device = scan_identity(cylinder_scan)
    for name, s in zip(names, plates):
        other = scan_identity(s)
        if other["serial_number"] and device["serial_number"] and other["serial_number"] != device["serial_number"]:
            raise CalibrationError(
                f"plate scan {name} was taken with digitizer {other['serial_number']}, the cylinder scan with "
                f"{device['serial_number']}: a calibration belongs to one digitizer; scan everything with the same one")
    run = CalibrationRun(method=method, beta_t_deg=beta_t_deg)
    run.notes = [note for note in (linearise_scan(x, camera, camera_source) for x in [cylinder_scan, *plates])
                 if note]
    run.set_cylinder_scan(cylinder_scan, cylinder_name, where[0])
    cyl = run.find_cylinders(progress=sub_progress(progress, 0.0, 0.25), cancel=cancel)
    if len(cyl.usable) < 3 and cyl.problems:
        raise CalibrationError("; ".join(cyl.problems[i] for i in sorted(cyl.problems))
                               + ": the light position needs three cylinders with a highlight streak")
    run.solve_light(progress=sub_progress(progress, 0.25, 0.7), cancel=cancel)
    wr = run.working_range()
    for i, (scan, name) in enumerate(zip(plates, names)):
        plate = run.add_plate(scan, name, placement=where[i + 1],
                              progress=sub_progress(progress, 0.7 + 0.1 * i / len(plates),
                                                    0.7 + 0.1 * (i + 1) / len(plates)), cancel=cancel)
        if plate.error:
            raise CalibrationError(plate.error)
    cov = run.update_coverage()
    if not cov.complete and not allow_partial_coverage:
        raise CalibrationError(
            f"the plate scans do not yet cover the working range r = {wr[0]:.0f}-{wr[1]:.0f} mm: {cov.advice} "
            "(or pass --allow-partial-coverage to write the calibration anyway)")
    run.fit_falloff(progress=sub_progress(progress, 0.8, 1.0), cancel=cancel)
    cal = run.calibration(digitizer=digitizer if digitizer is not None else device, lamp=lamp, now=now,
                          camera=camera)
    return cal, run


__all__ = ["CalibrationRun", "CylinderStep", "PlateStep", "METHODS", "calibrate", "measure_plate",
           "scan_identity", "scan_placement", "through_camera"]
