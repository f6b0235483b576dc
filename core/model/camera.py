"""The camera calibration (``camera.json``): its data, its document and applying it to a scan.

What a camera calibration *is* -- the inverse response, dark level and 3x3 matrix that
turn a scan's codes into linear radiance -- and its file, read with every field checked.
Measuring it from colour-chart scans is a step of the method
(:mod:`reflectlab.core.method.camera_calibration`); scans, calibration files and the
session only hold and apply one, so they read it from here.

The document (format ``"reflectlab.camera"``, version 1), see ``docs/formats.md``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from typing import Optional, Union

import numpy as np

from ..errors import FormatError
from ..io.jsonio import atomic_write_json, read_document, to_jsonable

CAMERA_FORMAT = "reflectlab.camera"
CAMERA_VERSION = 1
PathLike = Union[str, os.PathLike]
#: Most entries of the stored inverse-response table.
MAX_TABLE = 65536


@dataclass
class CameraCalibration:
    """The inverse of a colour camera: ``linear = C @ (f^-1(code) - dark)`` (see the module docstring).

    Attributes
    ----------
    max_code : 255 or 65535, the codes the calibration was made for.
    inverse_code, inverse_signal : (T,) the table of ``f^-1`` (codes -> raw signal, full scale 1).
    dark_signal : (3,) the dark level per channel, raw signal.
    color_matrix : (3, 3) C, normalised so that a full-scale raw signal in every channel gives 1 in green.
    white_balance, crosstalk : (3,), (3, 3), K = C^-1 decomposed (reported; not applied separately).
    valid_code_range : (2,) codes the chart's pixels covered; outside, f^-1 is extrapolated.
    residuals, uncertainty : dict, the fit's figures (module docstring).
    chart : str, created_utc : str, digitizer : dict, scans : list of scan ids, notes : list of str.
    """

    max_code: int
    inverse_code: np.ndarray
    inverse_signal: np.ndarray
    dark_signal: np.ndarray
    color_matrix: np.ndarray
    white_balance: np.ndarray
    crosstalk: np.ndarray
    valid_code_range: tuple
    residuals: dict = field(default_factory=dict)
    uncertainty: dict = field(default_factory=dict)
    chart: str = ""
    created_utc: str = ""
    digitizer: dict = field(default_factory=dict)
    scans: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def linear_intensity(self, codes: np.ndarray, max_code: Optional[int] = None) -> np.ndarray:
        """Linear, white-balanced, crosstalk-free intensity (float64, (..., 3)) of stored RGB ``codes``.

        Raises
        ------
        FormatError
            The codes are of another bit depth than the calibration's.
        """
        codes = np.asarray(codes)
        mc = (255 if codes.dtype == np.uint8 else 65535) if max_code is None else int(max_code)
        if mc != self.max_code:
            raise FormatError(f"the camera calibration is for {code_bits(self.max_code)}-bit images, the image is "
                              f"{code_bits(mc)}-bit: calibrate the camera at this bit depth")
        if codes.shape[-1] != 3:
            raise FormatError("the camera calibration applies to RGB images (..., 3)")
        raw = np.interp(codes.astype(np.float64), self.inverse_code, self.inverse_signal)
        return (raw - self.dark_signal) @ self.color_matrix.T

    def to_dict(self) -> dict:
        return to_jsonable({
            "format": CAMERA_FORMAT, "version": CAMERA_VERSION, "created_utc": self.created_utc,
            "digitizer": dict(self.digitizer), "chart": self.chart, "scans": list(self.scans),
            "max_code": int(self.max_code),
            "inverse_response": {"code": self.inverse_code, "signal": self.inverse_signal},
            "valid_code_range": [float(self.valid_code_range[0]), float(self.valid_code_range[1])],
            "dark_signal": self.dark_signal, "color_matrix": self.color_matrix,
            "white_balance": self.white_balance, "crosstalk": self.crosstalk,
            "residuals": self.residuals, "uncertainty": self.uncertainty, "notes": list(self.notes),
        })

    def sha256(self) -> str:
        """SHA-256 of the document's canonical JSON (what a scan's manifest records)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()

    def save(self, path: PathLike) -> None:
        """Write ``camera.json`` atomically."""
        atomic_write_json(path, self.to_dict())

    def summary_lines(self) -> list:
        r, u = self.residuals, self.uncertainty
        wb, wbs = self.white_balance, np.asarray(u.get("white_balance_sigma", [np.nan] * 3), float)
        lines = [f"camera calibration from {len(self.scans)} scan(s) of {self.chart}: mean Delta E00 "
                 f"{r.get('delta_e00_mean', float('nan')):.2f}, largest {r.get('delta_e00_max', float('nan')):.2f} "
                 f"(patch {r.get('delta_e00_worst_patch', '?')}); patch reflectance RMS "
                 f"{100 * r.get('rms_relative', float('nan')):.2f} %, code residual RMS {r.get('code_rms', float('nan')):.2f}",
                 "  white balance under this lamp (R, G, B relative to G): "
                 + ", ".join(f"{w:.4f} ± {s:.4f}" for w, s in zip(wb, wbs)),
                 "  crosstalk (rows: camera channels): "
                 + "; ".join("[" + ", ".join(f"{x:.3f}" for x in row) + "]" for row in self.crosstalk),
                 f"  dark level {np.round(self.dark_signal, 4).tolist()} of full scale; codes "
                 f"{self.valid_code_range[0]:.0f}-{self.valid_code_range[1]:.0f} covered by the chart",
                 f"  linearised patch values: 1-sigma {100 * u.get('linear_relative_sigma_median', float('nan')):.2f} % "
                 f"(median), {100 * u.get('linear_relative_sigma_max', float('nan')):.2f} % (largest), from "
                 f"{u.get('bootstrap', 0)} bootstrap refits"]
        lines += [f"  note: {n}" for n in self.notes]
        return lines


def code_bits(max_code: int) -> int:
    """The bit depth of images whose largest code is ``max_code`` (8 or 16)."""
    return 8 if max_code == 255 else 16


def _vector(doc, key, shape, path, lo=-1e6, hi=1e6) -> np.ndarray:
    try:
        arr = np.asarray(doc[key], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise FormatError(f"{path}: the camera calibration needs {key!r} ({'x'.join(map(str, shape))} numbers)") \
            from None
    if arr.shape != shape or not np.all(np.isfinite(arr)) or np.any(arr < lo) or np.any(arr > hi):
        raise FormatError(f"{path}: {key} must be {'x'.join(map(str, shape))} finite numbers in {lo:g}..{hi:g}")
    return arr


def camera_from_document(doc, path: str = "camera calibration") -> CameraCalibration:
    """A :class:`CameraCalibration` from its JSON document, every field checked.

    Raises
    ------
    FormatError
        Another format, a newer version, a missing or malformed field, a table that is not
        increasing, a singular colour matrix.
    """
    if not isinstance(doc, dict) or doc.get("format") != CAMERA_FORMAT:
        raise FormatError(f"{path} is not a camera calibration (format {CAMERA_FORMAT!r})")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= CAMERA_VERSION:
        raise FormatError(f"{path}: camera calibration version {version!r} is not one this ReflectLab reads "
                          f"(1..{CAMERA_VERSION}); update ReflectLab")
    max_code = doc.get("max_code")
    if max_code not in (255, 65535) or isinstance(max_code, bool):
        raise FormatError(f"{path}: max_code must be 255 or 65535, found {max_code!r}")
    inv = doc.get("inverse_response")
    if not isinstance(inv, dict):
        raise FormatError(f"{path}: inverse_response must be an object with code and signal")
    try:
        code = np.asarray(inv.get("code"), np.float64)
        sig = np.asarray(inv.get("signal"), np.float64)
    except (TypeError, ValueError):
        code = sig = np.zeros(0)
    if code.ndim != 1 or not 2 <= code.size <= MAX_TABLE or code.shape != sig.shape \
            or not (np.all(np.isfinite(code)) and np.all(np.isfinite(sig))):
        raise FormatError(f"{path}: inverse_response.code and .signal must be equal lists of 2..{MAX_TABLE} numbers")
    if code[0] != 0 or code[-1] != max_code or np.any(np.diff(code) <= 0) or np.any(np.diff(sig) < 0) \
            or sig[0] < 0 or sig[-1] > 10:
        raise FormatError(f"{path}: inverse_response must rise from code 0 to {max_code} with a non-decreasing "
                          "signal in 0..10")
    dark = _vector(doc, "dark_signal", (3,), path, -1.0, 1.0)
    C = _vector(doc, "color_matrix", (3, 3), path, -1e3, 1e3)
    if abs(np.linalg.det(C)) < 1e-9:
        raise FormatError(f"{path}: color_matrix is singular")
    wb = _vector(doc, "white_balance", (3,), path, 0.0, 1e3)
    xt = _vector(doc, "crosstalk", (3, 3), path, -1e3, 1e3)
    vr = _vector(doc, "valid_code_range", (2,), path, 0.0, float(max_code))
    out = {}
    for key in ("residuals", "uncertainty", "digitizer"):
        value = doc.get(key, {})
        if not isinstance(value, dict):
            raise FormatError(f"{path}: {key} must be an object")
        out[key] = value
    for key in ("scans", "notes"):
        value = doc.get(key, [])
        if not isinstance(value, list):
            raise FormatError(f"{path}: {key} must be a list")
        out[key] = value
    for key in ("chart", "created_utc"):
        if not isinstance(doc.get(key, ""), str):
            raise FormatError(f"{path}: {key} must be text")
    return CameraCalibration(int(max_code), code, sig, dark, C, wb, xt, (float(vr[0]), float(vr[1])),
                             out["residuals"], out["uncertainty"], doc.get("chart", ""), doc.get("created_utc", ""),
                             out["digitizer"], out["scans"], out["notes"])


def load_camera_calibration(path: PathLike) -> CameraCalibration:
    """Read ``camera.json`` -- or the camera section of a calibration file (``reflectlab calibrate --camera``)."""
    from ..io.jsonio import read_json

    doc = read_json(path, "camera calibration")
    if isinstance(doc, dict) and doc.get("format") == "reflectlab.calibration":
        cam = doc.get("camera")
        if cam is None:
            raise FormatError(f"{path} is a light calibration without a camera section: run "
                              "'reflectlab calibrate-camera' and 'reflectlab calibrate --camera camera.json'")
        return camera_from_document(cam, f"{path} (camera section)")
    doc = read_document(path, CAMERA_FORMAT, CAMERA_VERSION, "camera calibration")
    return camera_from_document(doc, str(path))


def camera_of_light_file(path: PathLike) -> Optional[CameraCalibration]:
    """The camera calibration a calibration file carries (``reflectlab calibrate --camera``), or None.

    A plain light file (``reflectlab.light``) carries none.
    """
    from ..io.jsonio import read_json

    doc = read_json(path, "light file")
    if isinstance(doc, dict) and doc.get("format") == "reflectlab.calibration" and doc.get("camera") is not None:
        return camera_from_document(doc["camera"], f"{path}: camera")
    return None


def linearise_scan(scan, camera: Optional[CameraCalibration], source: str = "") -> Optional[str]:
    """Record ``camera`` in ``scan``'s metadata unless it carries a camera calibration already.

    Returns what was done, for the log (None when nothing changed).  A scan that carries
    one keeps it: its own is the calibration it was taken with.
    """
    if camera is None:
        return None
    if scan.meta.camera_calibration is not None:
        if camera_from_document(scan.meta.camera_calibration).sha256() != camera.sha256():
            where = source or "the calibration file"
            return f"scan {scan.meta.scan_id} keeps its own camera calibration (not the one of {where})"
        return None
    if scan.max_code != camera.max_code:
        raise FormatError(f"the camera calibration{' of ' + str(source) if source else ''} is for "
                          f"{code_bits(camera.max_code)}-bit images, scan {scan.meta.scan_id} is {code_bits(scan.max_code)}-bit")
    scan.meta.camera_calibration = camera.to_dict()
    return (f"scan {scan.meta.scan_id} linearised through the camera calibration of {source or 'the calibration file'} "
            f"(sha256 {camera.sha256()[:12]})")
