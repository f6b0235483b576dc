"""Colours of the overlays shared by the photo view and the 3D view.

The class codes are those of the reflectance fit's class map
(:mod:`reflectlab.core.method.separation`): 0 outside, 1 diffuse-only, 2 highlight,
3 interreflection, 4 saturated, 5 unusable.  Both views tint with the same
colours and the same opacity, so a pixel looks alike in the photo and on the
surface.  Pure numpy: no Qt here, so the blending is testable anywhere.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import numpy as np

from reflectlab.core.model.fit_result import DIFFUSE, HIGHLIGHT, INTERREFLECTION, OUTSIDE, SATURATED, UNUSABLE

RGB = Tuple[int, int, int]

#: Overlay colour of each class code (0 = outside is not drawn).
CLASS_COLORS: Dict[int, RGB] = {
    DIFFUSE: (40, 110, 255),          # blue
    HIGHLIGHT: (255, 200, 0),         # amber
    INTERREFLECTION: (230, 40, 200),  # magenta
    SATURATED: (255, 40, 30),         # red
    UNUSABLE: (110, 110, 110),        # grey
}

#: Legend text of each class code.
CLASS_NAMES: Dict[int, str] = {
    OUTSIDE: "outside",
    DIFFUSE: "diffuse-only",
    HIGHLIGHT: "highlight",
    INTERREFLECTION: "interreflection",
    SATURATED: "saturated",
    UNUSABLE: "unusable",
}

#: Tint of the selected region (cyan-green, far from every class colour).
REGION_COLOR: RGB = (0, 230, 160)
#: Colour of endpoint markers and of the region outline.
MARKER_COLOR: RGB = (255, 60, 60)
#: Colour of the light and its rays in the 3D view.
LIGHT_COLOR: RGB = (255, 235, 80)
#: Colour of fitted cylinder axes.
AXIS_COLOR: RGB = (80, 200, 255)

#: Opacity of the class tint and of the region tint over the photo colours.
CLASS_ALPHA = 0.55
REGION_ALPHA = 0.45


def class_lut() -> np.ndarray:
    """(256, 4) uint8 RGBA lookup table of the class codes (alpha 0 for codes without a colour)."""
    lut = np.zeros((256, 4), dtype=np.uint8)
    for code, rgb in CLASS_COLORS.items():
        lut[code, :3] = rgb
        lut[code, 3] = int(round(255 * CLASS_ALPHA))
    return lut


def overlay_rgba(shape, region: Optional[np.ndarray] = None, classes: Optional[np.ndarray] = None) -> np.ndarray:
    """(H, W, 4) uint8 premultiplied-free RGBA overlay of the classes and the region.

    Classes are drawn first, the region on top with :data:`REGION_COLOR`.
    Pixels with neither are transparent.
    """
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w, 4), dtype=np.uint8)
    if classes is not None:
        out[:] = class_lut()[np.asarray(classes, dtype=np.uint8)]
    if region is not None:
        region = np.asarray(region, dtype=bool)
        base = out[region].astype(np.float64)
        a0 = base[:, 3:4] / 255.0
        ar = REGION_ALPHA
        a = ar + a0 * (1 - ar)
        rgb = (np.array(REGION_COLOR, np.float64) * ar + base[:, :3] * a0 * (1 - ar)) / np.maximum(a, 1e-9)
        out[region, :3] = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        out[region, 3] = np.clip(np.round(a[:, 0] * 255), 0, 255).astype(np.uint8)
    return out


def blend(rgb: np.ndarray, overlay: np.ndarray) -> np.ndarray:
    """``rgb`` (..., 3) uint8 with an RGBA ``overlay`` (..., 4) composited over it."""
    a = overlay[..., 3:4].astype(np.float64) / 255.0
    out = rgb.astype(np.float64) * (1 - a) + overlay[..., :3].astype(np.float64) * a
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def classes_present(classes: Optional[np.ndarray]) -> list:
    """Class codes with a colour that occur in ``classes``, in code order."""
    if classes is None:
        return []
    codes = np.unique(np.asarray(classes, dtype=np.uint8))
    return [int(c) for c in codes if int(c) in CLASS_COLORS]


def to_display_rgb8(image: np.ndarray) -> np.ndarray:
    """An (H, W, 3) uint8 copy of an RGB image for display (uint16 codes scaled by 1/257; a float32 HDR
    scan image shown by :func:`reflectlab.core.io.imageio.display_rgb8`)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"image of shape {img.shape} is not (H, W, 3) RGB")
    img = img[:, :, :3]
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype == np.uint16:
        return np.ascontiguousarray((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if img.dtype == np.float32:
        # an HDR scan's linear image (values beyond full scale): shown as its reference exposure
        from reflectlab.core.io.imageio import display_rgb8

        return display_rgb8(img)
    f = np.nan_to_num(img.astype(np.float64), nan=0.0)
    if f.max(initial=0.0) <= 1.0:
        f = f * 255.0
    return np.clip(np.round(f), 0, 255).astype(np.uint8)
