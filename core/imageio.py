"""Image files (PNG 8/16 bit) and intensity encodings.

Images are RGB in memory (OpenCV's BGR order never leaves this module).
An *encoding* tells how stored codes map to linear intensity:

``"linear"``
    intensity = code / max_code
``"srgb"``
    the IEC 61966-2-1 transfer curve applied to code / max_code
``"gamma:G"``
    intensity = (code / max_code) ** G

Linear intensity is what eq. (1) of METHOD.md calls I (up to the light's
scale, which the white-plate calibration absorbs).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import cv2
import numpy as np

from .errors import FormatError
from .jsonio import atomic_write_bytes

PathLike = Union[str, os.PathLike]

#: Largest image the readers accept (pixels); a header declaring more is
#: refused before the pixels are decoded.
MAX_PIXELS = 64_000_000


def parse_encoding(text: str) -> str:
    """Validate an encoding string (``linear``, ``srgb`` or ``gamma:G``).

    Returns the normalised string; raises :class:`FormatError` otherwise.
    """
    text = str(text).strip().lower()
    if text in ("linear", "srgb"):
        return text
    if text.startswith("gamma:"):
        try:
            g = float(text.split(":", 1)[1])
        except ValueError:
            g = float("nan")
        if not np.isfinite(g) or g <= 0 or g > 10:
            raise FormatError(f"encoding {text!r}: the gamma must be a number in (0, 10], e.g. gamma:2.2")
        return f"gamma:{g:g}"
    raise FormatError(f"unknown intensity encoding {text!r}: use linear, srgb or gamma:G (e.g. gamma:2.2)")


def decode_intensity(codes: np.ndarray, max_code: int, encoding: str) -> np.ndarray:
    """Linear intensity (float64, 0..1) from stored codes."""
    x = np.asarray(codes, dtype=np.float64) / float(max_code)
    enc = parse_encoding(encoding)
    if enc == "linear":
        return x
    if enc == "srgb":
        return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    gamma = float(enc.split(":", 1)[1])
    return x ** gamma


def encode_intensity(linear: np.ndarray, max_code: int, encoding: str) -> np.ndarray:
    """Stored codes (rounded, clipped to 0..max_code) from linear intensity."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    enc = parse_encoding(encoding)
    if enc == "srgb":
        x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    elif enc.startswith("gamma:"):
        x = x ** (1.0 / float(enc.split(":", 1)[1]))
    dtype = np.uint8 if max_code <= 255 else np.uint16
    return np.clip(np.rint(x * max_code), 0, max_code).astype(dtype)


def _png_size(path: Path) -> tuple[int, int] | None:
    # Read the IHDR chunk so that a header declaring a huge image is refused
    # before OpenCV allocates it.
    with open(path, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    width = int.from_bytes(head[16:20], "big")
    height = int.from_bytes(head[20:24], "big")
    return width, height


def read_image(path: PathLike, what: str = "image") -> np.ndarray:
    """Read an 8- or 16-bit image as an RGB (or single-channel) array.

    Parameters
    ----------
    path : path-like
        PNG (or any format OpenCV reads, e.g. TIFF).
    what : str
        Human name used in error messages.

    Returns
    -------
    numpy.ndarray
        uint8 or uint16, shape (H, W, 3) for colour, (H, W) for grey.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{what} {path} does not exist")
    size = _png_size(path)
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise FormatError(
            f"{what} {path} declares {size[0]}x{size[1]} pixels, more than the limit of {MAX_PIXELS}"
        )
    data = np.fromfile(str(path), dtype=np.uint8)
    try:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error:
        img = None
    if img is None:
        raise FormatError(f"{what} {path} is not a readable image (expected PNG, 8 or 16 bit)")
    if img.dtype not in (np.uint8, np.uint16):
        raise FormatError(f"{what} {path} has sample type {img.dtype}; expected 8 or 16 bit")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        elif img.shape[2] != 3:
            raise FormatError(f"{what} {path} has {img.shape[2]} channels; expected 1, 3 or 4")
        img = np.ascontiguousarray(img[:, :, ::-1])  # BGR -> RGB
    return img


def write_png(path: PathLike, image: np.ndarray) -> None:
    """Write an RGB or grey uint8/uint16 array as PNG, atomically."""
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG needs uint8 or uint16 samples, got {image.dtype}")
    if image.ndim == 3:
        image = np.ascontiguousarray(image[:, :, ::-1])
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise FormatError(f"could not encode {path} as PNG")
    atomic_write_bytes(path, buf.tobytes())


def read_mask(path: PathLike, shape: tuple[int, int] | None = None, what: str = "mask") -> np.ndarray:
    """Read a mask image: any non-zero pixel (in any channel) is selected.

    Parameters
    ----------
    shape : (H, W), optional
        Required size; a mismatch raises :class:`FormatError`.
    """
    img = read_image(path, what)
    mask = img.any(axis=2) if img.ndim == 3 else img > 0
    if shape is not None and mask.shape != tuple(shape):
        raise FormatError(
            f"{what} {path} is {mask.shape[1]}x{mask.shape[0]} pixels but the scan is "
            f"{shape[1]}x{shape[0]}: masks must match the scan pixel for pixel"
        )
    return mask


def write_mask(path: PathLike, mask: np.ndarray) -> None:
    """Write a boolean mask as an 8-bit PNG (255 = selected)."""
    write_png(path, np.where(np.asarray(mask, bool), 255, 0).astype(np.uint8))
