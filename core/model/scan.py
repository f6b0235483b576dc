"""The digitizer scan: what a 3D digitizer delivers from one viewpoint.

A :class:`Scan` is an organised H x W grid of 3D points in millimetres in the
digitizer's coordinates (NaN where nothing was measured), the colour image
registered pixel for pixel with it, the viewpoint E in the same frame, and
metadata.  Pixel ``(u, v)`` is column ``u``, row ``v``; arrays are indexed
``[v, u]``.

The colour image holds either a sensor's codes (uint8 / uint16, decoded
through the scan's encoding) or, for a merged multi-exposure (HDR) scan
(:mod:`reflectlab.core.method.hdr`), float32 *linear* intensity at the scan's
exposure (encoding ``linear``; values may exceed 1, the full scale of one
exposure), optionally with its per-pixel noise sigma (``noise_sigma``, same
units).  Code that needs "the code range" asks :attr:`Scan.max_code` (1.0
for a float image: its values are linear already) and :attr:`Scan.code_step`.
"""
from __future__ import annotations

import datetime as _dt
import uuid
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import FormatError
from ..io.imageio import decode_intensity, parse_encoding


#: ``max_code`` of a float (linear) image: its values are linear intensity already.
FLOAT_MAX_CODE = 1.0
#: Linear step of a float image's "code" for quantisation floors: as fine as a 16-bit code.
FLOAT_CODE_STEP = 1.0 / 65535
#: Image dtypes a scan holds.
IMAGE_DTYPES = (np.uint8, np.uint16, np.float32)


def max_code_of(image: np.ndarray) -> float:
    """255, 65535, or :data:`FLOAT_MAX_CODE` for a float32 (linear) image."""
    dt = np.asarray(image).dtype
    if dt == np.uint8:
        return 255
    if dt == np.uint16:
        return 65535
    return FLOAT_MAX_CODE


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


@dataclass
class ScanMeta:
    """Metadata of a scan.

    Attributes
    ----------
    device : str
        Digitizer model (``"virtual"`` for the virtual lab).
    serial_number : str
        Digitizer serial number, if known.
    acquired_utc : str
        ISO 8601 acquisition time.
    encoding : str
        How image codes map to linear intensity: ``linear``, ``srgb``, ``gamma:G``.
    saturation_level : int or float
        Code at or above which a channel is saturated (clipped by the sensor);
        for a float (HDR) image, the linear value at or above which it is (the
        clip level of the shortest exposure: a pixel clipped in every exposure).
    exposure : float
        Relative exposure (gain x time) of the colour image; linear intensities
        are divided by it so that scans taken at different exposures compare.
    scan_id : str
        Unique id, recorded in every result derived from the scan.
    extra : dict
        Free-form JSON-able metadata (device settings, simulator truth pointer).
    camera_calibration : dict or None
        A ``"reflectlab.camera"`` document (``camera.json``): the image's codes are
        linearised through it instead of ``encoding`` (raw codes stay in the image).
    """

    device: str = "unknown"
    serial_number: str = ""
    acquired_utc: str = field(default_factory=_utc_now)
    encoding: str = "linear"
    saturation_level: int = 255
    exposure: float = 1.0
    scan_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    extra: dict = field(default_factory=dict)
    camera_calibration: Optional[dict] = None

    def camera(self):
        """The :class:`~reflectlab.core.model.camera.CameraCalibration` of ``camera_calibration``, or None."""
        if self.camera_calibration is None:
            return None
        cached = self.__dict__.get("_camera")
        if cached is None or cached[0] is not self.camera_calibration:
            from .camera import camera_from_document

            cached = (self.camera_calibration, camera_from_document(self.camera_calibration, "the scan's camera "
                                                                                             "calibration"))
            self.__dict__["_camera"] = cached
        return cached[1]


@dataclass
class Scan:
    """One scan: point grid, registered colour image, viewpoint, metadata.

    Attributes
    ----------
    points_mm : ndarray, (H, W, 3) float32
        3D point per pixel in mm, NaN where nothing was measured.
    image : ndarray, (H, W, 3) uint8, uint16 or float32
        Colour image as stored codes (RGB); float32: linear intensity (HDR).
    viewpoint_mm : ndarray, (3,)
        The viewpoint E in the points' frame, mm.
    meta : ScanMeta
    mask : ndarray, (H, W) bool, optional
        Pixels the device reports as valid; ``None`` means all finite points.
    noise_sigma : ndarray, (H, W, 3) float32, optional
        Per-pixel 1-sigma noise of ``image`` in the image's own linear units
        (a merged HDR scan carries it; ``None``: not known per pixel).
    """

    points_mm: np.ndarray
    image: np.ndarray
    viewpoint_mm: np.ndarray
    meta: ScanMeta = field(default_factory=ScanMeta)
    mask: Optional[np.ndarray] = None
    noise_sigma: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.points_mm = np.asarray(self.points_mm, dtype=np.float32)
        self.image = np.asarray(self.image)
        self.viewpoint_mm = np.asarray(self.viewpoint_mm, dtype=np.float64).reshape(-1)
        validate_scan_arrays(self.points_mm, self.image, self.viewpoint_mm, self.mask, noise_sigma=self.noise_sigma)
        self.meta.encoding = parse_encoding(self.meta.encoding)
        if self.image.dtype == np.float32 and self.meta.encoding != "linear":
            raise FormatError(f"a float32 colour image holds linear intensity: its encoding must be 'linear', "
                              f"found {self.meta.encoding!r}")
        if self.mask is not None:
            self.mask = np.asarray(self.mask, dtype=bool)
        if self.noise_sigma is not None:
            self.noise_sigma = np.asarray(self.noise_sigma, dtype=np.float32)

    # -- shape -------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the grid."""
        return self.points_mm.shape[:2]

    @property
    def max_code(self):
        """Largest storable code of the image (255 or 65535); 1.0 for a float (linear) image."""
        return max_code_of(self.image)

    @property
    def is_float(self) -> bool:
        """The image is float32 linear intensity (a merged HDR scan), not a sensor's codes."""
        return self.image.dtype == np.float32

    @property
    def codes_per_unit(self) -> float:
        """Code steps per unit of linear intensity: max_code; 1 / :data:`FLOAT_CODE_STEP` for a float image
        (for quantisation floors: a float image is taken as fine as 16-bit codes)."""
        return 1.0 / FLOAT_CODE_STEP if self.is_float else self.max_code

    @property
    def code_step(self) -> float:
        """Linear intensity (at exposure 1) of one code step: 1 / :attr:`codes_per_unit`."""
        return 1.0 / float(self.codes_per_unit)

    # -- derived per-pixel quantities --------------------------------------
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels with a measured, finite 3D point."""
        ok = np.isfinite(self.points_mm).all(axis=2)
        if self.mask is not None:
            ok &= self.mask
        return ok

    def intensity(self) -> np.ndarray:
        """(H, W, 3) float64 linear intensity, divided by the exposure.

        A float image is linear already; codes go through the scan's camera calibration when it
        carries one (``meta.camera_calibration``), else by its ``encoding``.
        """
        if self.is_float:
            return self.image.astype(np.float64) / float(self.meta.exposure)
        return self.linear(self.image)

    def linear(self, codes: np.ndarray) -> np.ndarray:
        """Linear intensity (float64, divided by the exposure) of some of this scan's codes, (..., 3)."""
        if self.is_float:
            return np.asarray(codes, dtype=np.float64) / float(self.meta.exposure)
        camera = self.meta.camera()
        if camera is not None:
            return camera.linear_intensity(codes, self.max_code) / float(self.meta.exposure)
        return decode_intensity(codes, self.max_code, self.meta.encoding) / float(self.meta.exposure)

    def intensity_sigma(self) -> Optional[np.ndarray]:
        """(H, W, 3) float64 per-pixel noise sigma of :meth:`intensity`, or ``None`` if the scan carries none."""
        if self.noise_sigma is None:
            return None
        return self.noise_sigma.astype(np.float64) / float(self.meta.exposure)

    def saturation_intensity(self) -> float:
        """The linear intensity (divided by the exposure) of the saturation level: the clip of :meth:`intensity`."""
        level = float(self.meta.saturation_level)
        if self.is_float:
            return level / float(self.meta.exposure)
        return float(decode_intensity(np.array(level), self.max_code, self.meta.encoding)) / float(self.meta.exposure)

    def codes_of(self, intensity: np.ndarray) -> np.ndarray:
        """The image values this scan would hold for linear ``intensity`` (as :meth:`intensity` returns it).

        Codes rounded and clipped as the sensor stores them; for a float image, float32 linear values.
        """
        x = np.asarray(intensity, dtype=np.float64) * float(self.meta.exposure)
        if self.is_float:
            return np.maximum(x, 0.0).astype(np.float32)
        from ..io.imageio import encode_intensity

        return encode_intensity(x, self.max_code, self.meta.encoding)

    def saturated_channels(self) -> np.ndarray:
        """(H, W, 3) bool: the channels at the saturation level (clipped: the truth is at least the clip)."""
        return self.image >= self.meta.saturation_level

    def saturated(self) -> np.ndarray:
        """(H, W) bool: pixels where any channel reaches the saturation level."""
        img = self.image if self.image.ndim == 3 else self.image[:, :, None]
        return (img >= self.meta.saturation_level).any(axis=2)


def validate_scan_arrays(points_mm: np.ndarray, image: np.ndarray, viewpoint_mm: np.ndarray,
                         mask: Optional[np.ndarray], source: str = "scan",
                         noise_sigma: Optional[np.ndarray] = None) -> None:
    """Check the shapes and types of a scan's arrays; raise :class:`FormatError`.

    A float32 image (linear HDR intensity) and a noise sigma must be finite
    and non-negative everywhere.
    """
    if points_mm.ndim != 3 or points_mm.shape[2] != 3:
        raise FormatError(f"{source}: the point grid must be H x W x 3, found shape {points_mm.shape}")
    h, w = points_mm.shape[:2]
    if h < 2 or w < 2:
        raise FormatError(f"{source}: the point grid is {w}x{h}; a scan needs at least 2x2 pixels")
    if np.isinf(points_mm).any():
        raise FormatError(f"{source}: the point grid holds infinite values; use NaN for unmeasured pixels")
    if image.ndim != 3 or image.shape[2] != 3:
        raise FormatError(f"{source}: the colour image must be RGB (H x W x 3), found shape {image.shape}")
    if image.dtype not in IMAGE_DTYPES:
        raise FormatError(f"{source}: the colour image must be 8 or 16 bit codes or float32 linear intensity, "
                          f"found {image.dtype}")
    if image.dtype == np.float32:
        _check_finite_nonnegative(image, "the float colour image", source)
    if image.shape[:2] != (h, w):
        raise FormatError(
            f"{source}: the image is {image.shape[1]}x{image.shape[0]} but the point grid is {w}x{h}; "
            "they must be registered pixel for pixel"
        )
    if viewpoint_mm.shape != (3,) or not np.all(np.isfinite(viewpoint_mm)):
        raise FormatError(f"{source}: the viewpoint must be three finite numbers (mm), found {viewpoint_mm!r}")
    if mask is not None and np.asarray(mask).shape != (h, w):
        raise FormatError(f"{source}: the mask is {np.asarray(mask).shape} but the grid is {(h, w)}")
    if noise_sigma is not None:
        sig = np.asarray(noise_sigma)
        if sig.shape != (h, w, 3) or sig.dtype.kind != "f":
            raise FormatError(f"{source}: the noise sigma must be a float H x W x 3 array like the image, found "
                              f"{sig.dtype} of shape {sig.shape}")
        _check_finite_nonnegative(sig, "the noise sigma", source)


def _check_finite_nonnegative(a: np.ndarray, what: str, source: str) -> None:
    bad_nan = int(np.count_nonzero(~np.isfinite(a)))
    if bad_nan:
        raise FormatError(f"{source}: {what} holds {bad_nan} NaN or infinite values; linear intensity must be "
                          "finite (a pixel clipped in every exposure holds the clip level and counts as saturated)")
    neg = int(np.count_nonzero(a < 0))
    if neg:
        raise FormatError(f"{source}: {what} holds {neg} negative values (smallest {float(a.min()):.3g}); "
                          "linear intensity is never negative")
