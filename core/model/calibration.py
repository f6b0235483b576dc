"""The light calibration file and the plate-distance coverage (METHOD §3-§4).

A calibration is done once per lamp set-up and reused by later sessions: the
light position P (with its covariance) from a scan of three cylinders, the
attenuation kq, kl, kc per channel (with covariances) from white-plate scans,
when it was made, with which digitizer and which lamp.  Sessions read it with
:func:`load_calibration` and use :attr:`Calibration.light`;
:func:`calibration_warnings` says when it is old or the connected digitizer is
not the one it was made with.

The calibration file (format ``"reflectlab.calibration"``, version 1; floats at
full precision; lengths in mm)::

    {"format": "reflectlab.calibration", "version": 1,
     "created_utc": "2026-11-03T09:12:00Z",
     "digitizer": {"model": "...", "serial_number": "...", "firmware": "..."},
     "lamp": "free text (lamp type, bulb, notes)",
     "light": {"position_mm": [x, y, z], "position_covariance_mm2": 3x3,
               "position_uncertainty_mm": [sx, sy, sz],
               "kq": [r, g, b], "kl": [...], "kc": [...]},     # 1/mm^2, 1/mm, 1
     "light_position": {... LightPositionResult.to_dict() ...},
     "attenuation": {... AttenuationFit.to_dict() ...},
     "working_range_mm": [lo, hi],
     "coverage": {... PlateCoverage.to_dict() ...} or null,
     "scans": [{"kind": "cylinders" | "plate", "scan_id": "...", "placement": {...}}, ...],
     "segmentation": {... CylinderSegments.to_dict() ...} or null,
     "camera": {... a "reflectlab.camera" document (camera.json) ...}}   # optional

``camera`` (optional) is the camera calibration the plate and cylinder scans were
linearised through (``reflectlab calibrate --camera camera.json``); later fits with
this file linearise a scan that carries no camera calibration of its own through it.

``light`` is what later sessions use; ``light_position`` and ``attenuation``
keep what the estimates rest on (residuals, pixel counts, per-cylinder fits).

The working range
-----------------
L(r) is fitted where plate pixels were measured and is only trusted there.
The range that matters is the distances from the lamp at which objects are
measured in this set-up; the calibration cylinders stand where objects stand
(in the digitizer's field of view, at its working distance), so
:func:`working_range_mm` takes r over the cylinder scan's measured points (2nd
to 98th percentile, so stray pixels do not stretch it) and widens it by 20 %
each way (``lo * 0.8``, ``hi * 1.25``, symmetric on a log scale) for objects
larger than the cylinders or placed a little differently.  The widening also
makes ``hi / lo >= 1.56``, above the 1.5 that :func:`fit_attenuation` requires.

Coverage
--------
:func:`plate_coverage` splits the working range into log-spaced bins (equal
relative width: 1/L is a smooth function of log r and the relative error is
what counts) and reports the bins with fewer than ``min_pixels_per_bin`` usable
plate pixels as missing, with what to scan next.  Complete means no missing
bin and at least three distinct plate distances (per-scan median r more than
5 % apart, as :func:`fit_attenuation` counts them), since three coefficients
need three.

``PlateCoverage.to_dict()``::

    {"required_mm": [lo, hi], "bin_edges_mm": [...], "bin_pixel_counts": [...],
     "covered": [[lo, hi], ...], "missing": [[lo, hi], ...],
     "distinct_distances_mm": [...], "scan_median_distances_mm": [...],
     "min_pixels_per_bin": 50, "complete": bool, "advice": "..."}
"""
from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import FormatError
from ..io.jsonio import atomic_write_json, float_vector, read_document, require
from .light_model import Attenuation, Light

CALIBRATION_FORMAT = "reflectlab.calibration"
CALIBRATION_VERSION = 1
WHAT = "calibration file"
DISTINCT_RATIO = 1.05
PathLike = Union[str, os.PathLike]


# -- time ----------------------------------------------------------------------------------
def utc_stamp(now: Optional[_dt.datetime] = None) -> str:
    """ISO 8601 UTC time with a 'Z', to the second."""
    now = _as_datetime(now) if now is not None else _dt.datetime.now(_dt.timezone.utc)
    return now.astimezone(_dt.timezone.utc).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")


def _as_datetime(value) -> _dt.datetime:
    if isinstance(value, _dt.datetime):
        return value if value.tzinfo is not None else value.replace(tzinfo=_dt.timezone.utc)
    return _parse_utc(str(value))


def _parse_utc(text: str, path: Optional[PathLike] = None) -> _dt.datetime:
    t = text.strip()
    if t.endswith("Z") or t.endswith("z"):
        t = t[:-1] + "+00:00"
    try:
        d = _dt.datetime.fromisoformat(t)
    except ValueError:
        where = f"{path}: " if path is not None else ""
        raise FormatError(f"{where}created_utc {text!r} is not an ISO 8601 time such as 2026-11-03T09:12:00Z") \
            from None
    return d if d.tzinfo is not None else d.replace(tzinfo=_dt.timezone.utc)


def digitizer_identity(device) -> dict:
    """``{"model", "serial_number", "firmware"}`` of a dict or an identity object (``DeviceInfo``)."""
    if device is None:
        return {"model": "", "serial_number": "", "firmware": ""}
    get = device.get if isinstance(device, dict) else (lambda k, d="": getattr(device, k, d))
    return {k: str(get(k, "") or "") for k in ("model", "serial_number", "firmware")}


# -- the calibration -------------------------------------------------------------------------
@dataclass
class Calibration:
    """A light calibration (see the module docstring for the file).

    Attributes
    ----------
    light : Light, position, covariance and attenuation; what sessions use.
    created_utc : str, ISO 8601 with 'Z'.
    digitizer : dict, model, serial_number, firmware of the digitizer used.
    lamp : str, free text naming the lamp.
    light_position : dict, ``LightPositionResult.to_dict()``.
    attenuation : dict, ``AttenuationFit.to_dict()``.
    scans : list of dict, ``{"kind", "scan_id", "placement"}`` per scan used.
    working_range_mm : (lo, hi), the distances from P objects are measured at.
    coverage : dict or None, ``PlateCoverage.to_dict()`` of the plate scans.
    segmentation : dict or None, ``CylinderSegments.to_dict()`` of the cylinder scan.
    """

    light: Light
    created_utc: str
    digitizer: dict
    lamp: str
    light_position: dict
    attenuation: dict
    scans: list
    working_range_mm: Tuple[float, float]
    coverage: Optional[dict] = None
    segmentation: Optional[dict] = None
    extra: dict = field(default_factory=dict)
    camera: Optional[dict] = None

    @property
    def created(self) -> _dt.datetime:
        return _parse_utc(self.created_utc)

    def age_days(self, now=None) -> float:
        """Days since ``created_utc`` (``now``: datetime or ISO text, default the current time)."""
        now = _as_datetime(now) if now is not None else _dt.datetime.now(_dt.timezone.utc)
        return (now - self.created).total_seconds() / 86400.0

    def to_dict(self) -> dict:
        L = self.light
        light = {"position_mm": np.asarray(L.position_mm, float).tolist()}
        if L.position_covariance_mm2 is not None:
            light["position_covariance_mm2"] = np.asarray(L.position_covariance_mm2, float).tolist()
            light["position_uncertainty_mm"] = L.position_uncertainty_mm.tolist()
        if L.attenuation is not None:
            light.update(L.attenuation.to_dict())
        doc = dict(self.extra)
        doc.update({
            "format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION,
            "created_utc": self.created_utc, "digitizer": dict(self.digitizer), "lamp": self.lamp,
            "light": light, "light_position": self.light_position, "attenuation": self.attenuation,
            "working_range_mm": [float(self.working_range_mm[0]), float(self.working_range_mm[1])],
            "coverage": self.coverage, "scans": list(self.scans), "segmentation": self.segmentation,
        })
        if self.camera is not None:
            doc["camera"] = self.camera
        return doc

    def save(self, path: PathLike) -> None:
        """Write the calibration file atomically (full float precision)."""
        atomic_write_json(path, self.to_dict())

    def summary_lines(self, now=None) -> List[str]:
        """A human summary: P +- sigma, kq/kl/kc +- sigma per channel, residuals, identity, age."""
        L = self.light
        P = np.asarray(L.position_mm, float)
        s = L.position_uncertainty_mm if L.position_covariance_mm2 is not None else np.full(3, np.nan)
        d = self.digitizer
        lines = [
            f"calibration of {self.created_utc} ({self.age_days(now):.1f} days old), lamp: {self.lamp or '(not named)'}",
            f"  digitizer: {d.get('model', '') or '?'} serial {d.get('serial_number', '') or '?'} firmware "
            f"{d.get('firmware', '') or '?'}",
            f"  light position ({self.light_position.get('method', '?')}): P = [{P[0]:.2f}, {P[1]:.2f}, {P[2]:.2f}] mm "
            f"+- [{s[0]:.2f}, {s[1]:.2f}, {s[2]:.2f}] mm (1 sigma); residual RMS "
            f"{_num(self.light_position.get('residual_rms'))} {self.light_position.get('residual_unit', '')}",
        ]
        att = L.attenuation
        if att is not None:
            unc = self.attenuation.get("uncertainty", {})
            res = self.attenuation.get("residual_rms_relative", [np.nan] * 3)
            sig = self.attenuation.get("L_relative_uncertainty_max", [np.nan] * 3)
            lines.append(f"  attenuation 1/L = kq r^2 + kl r + kc over r = {_range(self.attenuation.get('range_mm'))} mm:")
            lines.append(f"  {'':3} {'kq (1/mm^2)':>22} {'kl (1/mm)':>22} {'kc':>20} {'resid %':>8} {'sigma_L %':>9}")
            for k, name in enumerate("RGB"):
                uq, ul, uc = (_pick(unc.get(c), k) for c in ("kq", "kl", "kc"))
                lines.append(f"  {name:3} {att.kq[k]:11.4e} ±{uq:9.2e} {att.kl[k]:11.4e} ±{ul:9.2e} "
                             f"{att.kc[k]:9.5f} ±{uc:8.2e} {100 * _pick(res, k):8.3f} {100 * _pick(sig, k):9.3f}")
        lo, hi = self.working_range_mm
        lines.append(f"  working range r = {lo:.0f}-{hi:.0f} mm")
        if self.coverage:
            lines.append(f"  plate coverage: {self.coverage.get('advice', '')}")
        if self.camera is not None:
            from .camera import camera_from_document

            lines += ["  " + x for x in camera_from_document(self.camera).summary_lines()[:2]]
        return lines


def _num(x) -> str:
    try:
        return f"{float(x):.3g}"
    except (TypeError, ValueError):
        return "?"


def _pick(seq, k) -> float:
    try:
        return float(seq[k])
    except (TypeError, ValueError, IndexError, KeyError):
        return float("nan")


def _range(r) -> str:
    try:
        return f"{float(r[0]):.0f}-{float(r[1]):.0f}"
    except (TypeError, ValueError, IndexError):
        return "?"


def attenuation_report(attenuation_fit) -> dict:
    """``AttenuationFit.to_dict()`` with the binned L(r) samples the fit rests on (``r_bins_mm``, ``L_bins``),
    so that a later session can plot L(r) with its curve: the one form the light's fall-off report takes."""
    att = attenuation_fit.to_dict()
    if getattr(attenuation_fit, "r_bins_mm", None) is not None:
        att["r_bins_mm"] = np.asarray(attenuation_fit.r_bins_mm, float).tolist()
        att["L_bins"] = np.asarray(attenuation_fit.L_bins, float).tolist()
    return att


def calibrated_light(light_position, attenuation_fit=None) -> Light:
    """The :class:`Light` of a calibration: P and its covariance, the attenuation, and the two reports.

    Parameters
    ----------
    light_position : LightPositionResult, or a Light (a loaded light whose position is kept, with the
        ``"light_position"`` report its document holds).
    attenuation_fit : AttenuationFit or None (not calibrated yet: the light has no attenuation).

    Returns
    -------
    Light
        ``document`` holds ``"light_position"`` (``LightPositionResult.to_dict()``) and, with a fit,
        ``"attenuation"`` (:func:`attenuation_report`); the session reads its reports from there.
    """
    if isinstance(light_position, Light):
        # the old fall-off and its budget go: they described another attenuation
        doc = {k: v for k, v in (light_position.document or {}).items()
               if k not in ("attenuation", "uncertainty_budget")}
        pos, cov = light_position.position_mm, light_position.position_covariance_mm2
    else:
        doc = {"light_position": light_position.to_dict()}
        pos, cov = light_position.position_mm, light_position.covariance_mm2
    att = None
    if attenuation_fit is not None:
        doc["attenuation"] = attenuation_report(attenuation_fit)
        att = attenuation_fit.attenuation
    return Light(np.asarray(pos, float).copy(), None if cov is None else np.asarray(cov, float).copy(), att, doc)


def calibration_from(light_position_result, attenuation_fit, *, digitizer, lamp: str = "", scans: Sequence = (),
                     working_range_mm, now=None, coverage=None, segmentation=None, camera=None) -> Calibration:
    """Assemble a :class:`Calibration` from the two estimates.

    Parameters
    ----------
    light_position_result : LightPositionResult
    attenuation_fit : AttenuationFit
    digitizer : dict or identity object (``DeviceInfo``) with model, serial_number, firmware.
    lamp : str, what the lamp is.
    scans : list of ``{"kind", "scan_id", "placement"}``.
    working_range_mm : (lo, hi), from :func:`working_range_mm`.
    now : datetime or ISO text, optional, the creation time (default now).
    coverage : PlateCoverage or its dict, optional.
    segmentation : CylinderSegments or its dict, optional.
    camera : CameraCalibration or its document, optional: the camera calibration the scans were
        linearised through.
    """
    light = calibrated_light(light_position_result, attenuation_fit)
    lp, att = light.document["light_position"], light.document["attenuation"]
    cov = coverage.to_dict() if hasattr(coverage, "to_dict") else coverage
    seg = segmentation.to_dict() if hasattr(segmentation, "to_dict") else segmentation
    lo, hi = (float(x) for x in working_range_mm)
    cam = camera.to_dict() if hasattr(camera, "to_dict") else camera
    return Calibration(light, utc_stamp(now), digitizer_identity(digitizer), str(lamp or ""), lp, att,
                       [dict(s) for s in scans], (lo, hi), cov, seg, camera=cam)


def load_calibration(path: PathLike) -> Calibration:
    """Read a calibration file.

    Raises
    ------
    FormatError
        Missing, malformed, of another format or a newer version, or lacking a field.
    """
    doc = read_document(path, CALIBRATION_FORMAT, CALIBRATION_VERSION, WHAT)
    for key in ("created_utc", "digitizer", "light", "light_position", "attenuation", "working_range_mm"):
        require(doc, key, path, WHAT)
    created = doc["created_utc"]
    if not isinstance(created, str):
        raise FormatError(f"{path}: created_utc must be an ISO 8601 time such as 2026-11-03T09:12:00Z")
    _parse_utc(created, path)
    light = doc["light"]
    if not isinstance(light, dict):
        raise FormatError(f"{path}: 'light' must be an object with position_mm, kq, kl, kc")
    pos = float_vector(require(light, "position_mm", path, f"{WHAT} light"), 3, "light.position_mm", path)
    cov = light.get("position_covariance_mm2")
    if cov is not None:
        try:
            cov = np.asarray(cov, dtype=float)
        except (TypeError, ValueError):
            cov = np.zeros(0)
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
            raise FormatError(f"{path}: light.position_covariance_mm2 must be a 3x3 matrix of numbers")
    att = Attenuation(*(float_vector(require(light, k, path, f"{WHAT} light"), 3, f"light.{k}", path)
                        for k in ("kq", "kl", "kc")))
    for key in ("digitizer", "light_position", "attenuation"):
        if not isinstance(doc[key], dict):
            raise FormatError(f"{path}: '{key}' must be an object")
    wr = float_vector(doc["working_range_mm"], 2, "working_range_mm", path)
    if not (0 < wr[0] < wr[1]):
        raise FormatError(f"{path}: working_range_mm must be [lo, hi] with 0 < lo < hi, found {wr.tolist()}")
    from .light_model import check_attenuation

    check_attenuation(att, wr.tolist(), path)  # L(r) finite and positive where the calibration is used
    scans = doc.get("scans", [])
    if not isinstance(scans, list) or not all(isinstance(s, dict) for s in scans):
        raise FormatError(f"{path}: 'scans' must be a list of objects")
    lamp = doc.get("lamp", "")
    if not isinstance(lamp, str):
        raise FormatError(f"{path}: 'lamp' must be text")
    known = {"format", "version", "created_utc", "digitizer", "lamp", "light", "light_position", "attenuation",
             "working_range_mm", "coverage", "scans", "segmentation", "camera"}
    extra = {k: v for k, v in doc.items() if k not in known}
    camera = doc.get("camera")
    if camera is not None:
        from .camera import camera_from_document

        camera_from_document(camera, f"{path}: camera")  # refused here, not at the first fit
    L = Light(pos, cov, att, {"light_position": doc["light_position"], "attenuation": doc["attenuation"]})
    return Calibration(L, created, digitizer_identity(doc["digitizer"]), lamp, doc["light_position"],
                       doc["attenuation"], scans, (float(wr[0]), float(wr[1])), doc.get("coverage"),
                       doc.get("segmentation"), extra, camera)


def calibration_warnings(cal: Calibration, *, digitizer=None, now=None, max_age_days: float = 30.0) -> List[str]:
    """What is doubtful about using ``cal`` now with the connected digitizer (empty when all is well).

    Parameters
    ----------
    cal : Calibration
    digitizer : dict or identity object (model, serial_number, firmware) of the connected
        digitizer, optional; fields it leaves empty are not compared.
    now : datetime or ISO text, optional.
    max_age_days : float, older calibrations get a warning.
    """
    out = []
    age = cal.age_days(now)
    day = cal.created.date().isoformat()
    if age > max_age_days:
        out.append(f"calibrated {age:.0f} days ago ({day}): lamps age and get moved; recalibrate (reflectlab "
                   f"calibrate, or the calibration wizard) if the lamp was touched or more than "
                   f"{max_age_days:g} days have passed")
    elif age < -1.0 / 24.0:
        out.append(f"the calibration is dated {cal.created_utc}, {-age:.1f} days in the future: check this "
                   "computer's clock (or the one that made the calibration)")
    if digitizer is not None:
        now_id = digitizer_identity(digitizer)
        then = cal.digitizer
        def label(d):
            parts = [d.get("model", ""), d.get("serial_number", "")]
            return " ".join(p for p in parts if p) or "an unnamed digitizer"
        model_diff = now_id["model"] and then.get("model") and now_id["model"] != then.get("model")
        serial_diff = (now_id["serial_number"] and then.get("serial_number")
                       and now_id["serial_number"] != then.get("serial_number"))
        if model_diff or serial_diff:
            if model_diff:
                a, b = label(then), label(now_id)
            else:
                a, b = then.get("serial_number"), now_id["serial_number"]
            out.append(f"calibrated with {a}, connected is {b}: the light position is in the digitizer's "
                       "coordinates and the attenuation in its colour units, so this calibration belongs to the "
                       "other digitizer: recalibrate with the connected one (or connect the one it was made with)")
        elif now_id["firmware"] and then.get("firmware") and now_id["firmware"] != then.get("firmware"):
            out.append(f"calibrated with firmware {then.get('firmware')}, the connected digitizer runs "
                       f"{now_id['firmware']}: its range or colour processing may have changed; check a white-plate "
                       "scan against the calibration or recalibrate")
    return out


# -- distances ---------------------------------------------------------------------------
def working_range_mm(cylinder_scan, light_position_mm, masks=None) -> Tuple[float, float]:
    """The distances from P at which objects sit in this lab (see "The working range" above).

    Parameters
    ----------
    cylinder_scan : Scan, the light-position scan.
    light_position_mm : (3,) P.
    masks : optional sequence of (H, W) bool; given, only those pixels (the cylinders) count.

    Returns
    -------
    (lo, hi) : r's 2nd and 98th percentiles over the measured points, times 0.8 and 1.25.

    Raises
    ------
    FormatError
        The scan (or its masks) holds no measured points.
    """
    valid = cylinder_scan.valid()
    if masks is not None and len(masks):
        sel = np.logical_or.reduce([np.asarray(m, bool) for m in masks]) & valid
    else:
        sel = valid
    if not sel.any():
        raise FormatError("the cylinder scan has no measured points to take the working range from: rescan the "
                          "cylinders so that the digitizer measures them")
    P = np.asarray(light_position_mm, float).reshape(3)
    r = np.linalg.norm(cylinder_scan.points_mm[sel].astype(np.float64) - P, axis=1)
    lo, hi = np.percentile(r, [2.0, 98.0])
    return float(0.8 * lo), float(1.25 * hi)


# -- coverage -----------------------------------------------------------------------------------
@dataclass
class PlateCoverage:
    """Which part of the required range of r the plate scans cover (see the module docstring).

    Attributes
    ----------
    required_mm : (lo, hi)
    bin_edges_mm : (B + 1,) log-spaced edges.
    bin_pixel_counts : (B,) usable plate pixels per bin (all scans).
    covered, missing : list of (lo, hi), merged runs of covered / missing bins.
    distinct_distances_mm : per-scan median r more than 5 % apart.
    scan_median_distances_mm : per-scan median r.
    complete : no missing bin and at least three distinct distances.
    advice : str, what to scan next (starts with "covered: accept" when complete).
    target_mm : float or None, the distance from the lamp the advice proposes for the next plate
        (None when complete).
    """

    required_mm: Tuple[float, float]
    bin_edges_mm: np.ndarray
    bin_pixel_counts: np.ndarray
    covered: list
    missing: list
    distinct_distances_mm: list
    scan_median_distances_mm: list
    min_pixels_per_bin: int
    complete: bool
    advice: str
    target_mm: Optional[float] = None

    def to_dict(self) -> dict:
        return {"required_mm": [float(self.required_mm[0]), float(self.required_mm[1])],
                "bin_edges_mm": np.asarray(self.bin_edges_mm, float).tolist(),
                "bin_pixel_counts": [int(c) for c in self.bin_pixel_counts],
                "covered": [[float(a), float(b)] for a, b in self.covered],
                "missing": [[float(a), float(b)] for a, b in self.missing],
                "distinct_distances_mm": [float(d) for d in self.distinct_distances_mm],
                "scan_median_distances_mm": [float(d) for d in self.scan_median_distances_mm],
                "min_pixels_per_bin": int(self.min_pixels_per_bin), "complete": bool(self.complete),
                "advice": self.advice}


def distinct_distances_mm(medians: Sequence[float], ratio: float = DISTINCT_RATIO) -> list:
    """Sorted distances more than ``ratio`` apart (how :func:`fit_attenuation` counts plate distances)."""
    out = []
    for m in sorted(float(x) for x in medians):
        if not out or m > ratio * out[-1]:
            out.append(m)
    return out


def _runs(flags: np.ndarray, edges: np.ndarray) -> list:
    out = []
    i = 0
    while i < flags.size:
        if flags[i]:
            j = i
            while j + 1 < flags.size and flags[j + 1]:
                j += 1
            out.append((float(edges[i]), float(edges[j + 1])))
            i = j + 1
        else:
            i += 1
    return out


def _round10(x: float) -> int:
    return int(10 * round(x / 10.0))


def plate_coverage(distances_per_scan: Sequence[np.ndarray], required_mm, *, bin_count: int = 8,
                   min_pixels_per_bin: int = 50) -> PlateCoverage:
    """Which distances from the lamp the plate scans cover, and what to scan next.

    Parameters
    ----------
    distances_per_scan : per plate scan, the r (mm) of its usable pixels
        (:func:`plate_pixel_distances_mm`).
    required_mm : (lo, hi), the range to cover (:func:`working_range_mm`).
    bin_count : int, log-spaced bins over the range.
    min_pixels_per_bin : int, a bin with fewer usable pixels is missing.

    Returns
    -------
    PlateCoverage
    """
    lo, hi = (float(x) for x in required_mm)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise FormatError(f"the required range of r must be 0 < lo < hi mm, got {lo}-{hi}")
    target = None
    bin_count = max(int(bin_count), 1)
    edges = np.geomspace(lo, hi, bin_count + 1)
    scans = [np.asarray(d, float).ravel() for d in distances_per_scan]
    scans_nonempty = [d[np.isfinite(d)] for d in scans]
    allr = np.concatenate(scans_nonempty) if scans_nonempty else np.zeros(0)
    counts, _ = np.histogram(allr, bins=edges)
    miss_flags = counts < min_pixels_per_bin
    covered = _runs(~miss_flags, edges)
    missing = _runs(miss_flags, edges)
    medians = [float(np.median(d)) for d in scans_nonempty if d.size]
    distinct = distinct_distances_mm(medians)
    complete = not missing and len(distinct) >= 3
    if complete:
        advice = (f"covered: accept (r = {lo:.0f}-{hi:.0f} mm has plate pixels throughout, from "
                  f"{len(distinct)} distinct plate distances)")
    elif missing:
        a, b = missing[0]
        target = _round10(np.sqrt(a * b))
        rest = ""
        if len(missing) > 1:
            rest = "; also missing: " + ", ".join(f"{x:.0f}-{y:.0f} mm" for x, y in missing[1:])
        lead = "no plate scan yet: " if not allr.size else ""
        advice = (f"{lead}r = {a:.0f}-{b:.0f} mm is not covered yet: place the plate about {target} mm from the "
                  f"lamp{rest}")
        if len(distinct) + len(missing) < 3:
            advice += (f" (three distinct plate distances are needed, {len(distinct)} so far: scan at another "
                       "distance too)")
    else:
        # The range is covered, but by fewer than three distinct distances: add one between them
        # (or beside the only one), where it separates kq, kl and kc best.
        pts = [lo] + distinct + [hi]
        gaps = [pts[i + 1] / pts[i] for i in range(len(pts) - 1)]
        j = int(np.argmax(gaps))
        target = _round10(np.sqrt(pts[j] * pts[j + 1]))
        where = ", ".join(f"{d:.0f}" for d in distinct)
        advice = (f"r = {lo:.0f}-{hi:.0f} mm is covered, but by only {len(distinct)} distinct plate distance(s) "
                  f"(median r about {where} mm); three coefficients need three: place the plate about {target} mm "
                  "from the lamp")
    return PlateCoverage((lo, hi), edges, counts, covered, missing, distinct, medians, int(min_pixels_per_bin),
                         bool(complete), advice, None if complete or target is None else float(target))
