"""Colour charts: the reference values and finding the patches in a scan.

A chart file (``resources/charts/NAME.json``, format ``"reflectlab.color_chart"``
v1) holds the patches' linear reflectance per RGB channel, where the values come
from, and the layout (rows x columns, board size, patch size and pitch).  The
shipped one is the classic 24-patch ColorChecker (``colorchecker_classic``).

In a scene, an object ``{"type": "chart", "chart": "colorchecker_classic",
"center_mm": [...], "normal": [...], "up": [...]}`` expands into the board (a
thin dark box) and one thin box per patch standing ``relief_mm`` proud of it,
each with the patch's reflectance as its matte material, named
``NAME/board`` and ``NAME/01 dark skin`` ... (the virtual lab builds it:
:func:`reflectlab.core.lab.scene.chart_scene_objects`).

:func:`locate_patches` finds the patches in a scan of the chart: first with
OpenCV's ColorChecker detector (``cv2.mcc``), then -- where that finds no chart
or its layout disagrees with the scan -- from the scan's geometry: the board is
the largest plane of the point grid, its outline a rectangle of the chart's size,
the patches lie at the known layout on it; of the two ways the rectangle can lie
(turned by 180 degrees) the one whose patch order agrees with the reference's
(rank correlation per channel; any monotone camera keeps the order) is taken.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources as _res
from pathlib import Path
from typing import List, Optional

import numpy as np

from ..errors import FormatError
from ..io.jsonio import read_document

CHART_FORMAT = "reflectlab.color_chart"
CHART_VERSION = 1
DEFAULT_CHART = "colorchecker_classic"


def charts_dir() -> Path:
    """The folder of the shipped chart files."""
    return Path(str(_res.files("reflectlab.resources"))) / "charts"


def chart_names() -> list:
    """Names of the shipped charts."""
    return sorted(p.stem for p in charts_dir().glob("*.json"))


@dataclass
class ColorChart:
    """A colour chart's reference values and layout.

    Attributes
    ----------
    name : str
    patch_names : list of str, in reading order (row by row from the top left).
    reflectance : (P, 3) linear reflectance per patch and RGB channel.
    rows, columns : int
    board_size_mm : (2,) width (along a row), height.
    patch_size_mm, pitch_mm : float
    board_reflectance : (3,)
    source : str, where the values come from.
    """

    name: str
    patch_names: list
    reflectance: np.ndarray
    rows: int
    columns: int
    board_size_mm: np.ndarray
    patch_size_mm: float
    pitch_mm: float
    board_reflectance: np.ndarray
    source: str = ""

    @property
    def patch_count(self) -> int:
        return len(self.patch_names)

    def patch_centres_mm(self) -> np.ndarray:
        """(P, 2) patch centres in the chart's frame: x to the right along a row, y up, origin at the centre."""
        k = np.arange(self.patch_count)
        row, col = k // self.columns, k % self.columns
        x = (col - (self.columns - 1) / 2.0) * self.pitch_mm
        y = ((self.rows - 1) / 2.0 - row) * self.pitch_mm
        return np.stack([x, y], axis=1)

    def neutral_patches(self, max_chroma: float = 0.02) -> np.ndarray:
        """Indices of the grey patches (channels within ``max_chroma`` relative of each other)."""
        r = self.reflectance
        spread = (r.max(axis=1) - r.min(axis=1)) / r.mean(axis=1)
        return np.flatnonzero(spread < max_chroma)


def load_chart(name_or_path: str = DEFAULT_CHART) -> ColorChart:
    """A shipped chart by name, or a chart file by path; every field checked."""
    path = Path(name_or_path)
    if not path.suffix:
        path = charts_dir() / f"{name_or_path}.json"
        if not path.is_file():
            raise FormatError(f"no shipped colour chart named {name_or_path!r}; known charts: "
                              f"{', '.join(chart_names())}")
    doc = read_document(path, CHART_FORMAT, CHART_VERSION, "colour chart file")
    try:
        lay = doc["layout"]
        rows, cols = int(lay["rows"]), int(lay["columns"])
        board = np.asarray(lay["board_size_mm"], float)
        patch, pitch = float(lay["patch_size_mm"]), float(lay["pitch_mm"])
        patches = doc["patches"]
        names = [str(p["name"]) for p in patches]
        refl = np.asarray([p["reflectance_linear"] for p in patches], float)
        board_r = np.asarray(doc.get("board_reflectance_linear", [0.02] * 3), float)
    except (KeyError, TypeError, ValueError):
        raise FormatError(f"{path}: a colour chart needs layout (rows, columns, board_size_mm, patch_size_mm, "
                          "pitch_mm) and patches with name and reflectance_linear") from None
    if not (1 <= rows <= 64 and 1 <= cols <= 64 and len(names) == rows * cols):
        raise FormatError(f"{path}: {len(names)} patches do not fill {rows} x {cols}")
    if refl.shape != (rows * cols, 3) or not np.all(np.isfinite(refl)) or np.any(refl < 0) or np.any(refl > 1):
        raise FormatError(f"{path}: every patch needs reflectance_linear: 3 numbers in 0..1")
    if board.shape != (2,) or not (0 < patch <= pitch) or not np.all(board >= pitch * np.array([cols, rows])):
        raise FormatError(f"{path}: the layout does not fit (patch <= pitch, board >= pitch x patches)")
    if board_r.shape != (3,) or np.any(board_r < 0) or np.any(board_r > 1):
        raise FormatError(f"{path}: board_reflectance_linear must be 3 numbers in 0..1")
    return ColorChart(str(doc.get("name", path.stem)), names, refl, rows, cols, board, patch, pitch, board_r,
                      str(doc.get("source", "")))


# -- colour difference ----------------------------------------------------------------------------
_SRGB_TO_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375],
                         [0.2126729, 0.7151522, 0.0721750],
                         [0.0193339, 0.1191920, 0.9503041]])
_D65 = np.array([0.95047, 1.0, 1.08883])


def linear_srgb_to_lab(rgb) -> np.ndarray:
    """CIELAB (D65 white) of linear sRGB values (..., 3)."""
    xyz = np.asarray(rgb, float) @ _SRGB_TO_XYZ.T / _D65
    d = 6.0 / 29.0
    f = np.where(xyz > d ** 3, np.cbrt(np.maximum(xyz, 0.0)), xyz / (3 * d * d) + 4.0 / 29.0)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def delta_e00(lab1, lab2) -> np.ndarray:
    """CIEDE2000 colour difference (Sharma, Wu and Dalal 2005) of CIELAB arrays (..., 3)."""
    L1, a1, b1 = np.moveaxis(np.asarray(lab1, float), -1, 0)
    L2, a2, b2 = np.moveaxis(np.asarray(lab2, float), -1, 0)
    C1, C2 = np.hypot(a1, b1), np.hypot(a2, b2)
    Cm = (C1 + C2) / 2
    G = 0.5 * (1 - np.sqrt(Cm ** 7 / (Cm ** 7 + 25.0 ** 7)))
    a1p, a2p = (1 + G) * a1, (1 + G) * a2
    C1p, C2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.degrees(np.arctan2(b1, a1p)) % 360
    h2p = np.degrees(np.arctan2(b2, a2p)) % 360
    dLp, dCp = L2 - L1, C2p - C1p
    dh = h2p - h1p
    dh = np.where(C1p * C2p == 0, 0.0, np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh)))
    dHp = 2 * np.sqrt(C1p * C2p) * np.sin(np.radians(dh / 2))
    Lpm, Cpm = (L1 + L2) / 2, (C1p + C2p) / 2
    hsum = h1p + h2p
    hpm = np.where(C1p * C2p == 0, hsum,
                   np.where(np.abs(h1p - h2p) <= 180, hsum / 2, np.where(hsum < 360, (hsum + 360) / 2, (hsum - 360) / 2)))
    T = (1 - 0.17 * np.cos(np.radians(hpm - 30)) + 0.24 * np.cos(np.radians(2 * hpm))
         + 0.32 * np.cos(np.radians(3 * hpm + 6)) - 0.20 * np.cos(np.radians(4 * hpm - 63)))
    dtheta = 30 * np.exp(-(((hpm - 275) / 25) ** 2))
    RC = 2 * np.sqrt(Cpm ** 7 / (Cpm ** 7 + 25.0 ** 7))
    SL = 1 + 0.015 * (Lpm - 50) ** 2 / np.sqrt(20 + (Lpm - 50) ** 2)
    SC, SH = 1 + 0.045 * Cpm, 1 + 0.015 * Cpm * T
    RT = -np.sin(np.radians(2 * dtheta)) * RC
    return np.sqrt((dLp / SL) ** 2 + (dCp / SC) ** 2 + (dHp / SH) ** 2 + RT * (dCp / SC) * (dHp / SH))


# -- finding the patches ----------------------------------------------------------------------------
@dataclass
class PatchLocation:
    """Where a chart's patches are in one scan.

    Attributes
    ----------
    masks : list of (H, W) bool, one per patch (the inner ``inner_fraction`` of each patch).
    method : "mcc" or "geometry".
    board_normal : (3,) unit normal of the board, towards the viewpoint.
    board_point_mm : (3,) a point of the board's plane (its centre).
    notes : list of str, what was tried and why it was (not) used.
    board_size_mm : (2,) the board's measured size (geometry), or None.
    """

    masks: List[np.ndarray]
    method: str
    board_normal: np.ndarray
    board_point_mm: np.ndarray
    notes: list = field(default_factory=list)
    board_size_mm: Optional[np.ndarray] = None


def _plane_ransac(pts: np.ndarray, rng: np.random.Generator, threshold_mm: float, iterations: int = 300):
    best, best_count = None, -1
    n = len(pts)
    for _ in range(iterations):
        a, b, c = pts[rng.choice(n, 3, replace=False)]
        nrm = np.cross(b - a, c - a)
        ln = np.linalg.norm(nrm)
        if ln < 1e-9:
            continue
        nrm /= ln
        count = int(np.count_nonzero(np.abs((pts - a) @ nrm) < threshold_mm))
        if count > best_count:
            best, best_count = (nrm, a), count
    return best


def _ranks(x: np.ndarray) -> np.ndarray:
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    return r


def _rank_agreement(order_values: np.ndarray, reference: np.ndarray) -> float:
    """Sum over channels of the (Spearman) rank correlation of observed patch values with the reference."""
    total = 0.0
    for c in range(3):
        a, b = _ranks(order_values[:, c]), _ranks(reference[:, c])
        a, b = a - a.mean(), b - b.mean()
        den = math.sqrt(float(a @ a) * float(b @ b))
        total += float(a @ b) / den if den > 0 else 0.0
    return total


def _masks_from_frame(scan, chart: ColorChart, centre, x_axis, y_axis, inner_fraction: float) -> List[np.ndarray]:
    pts = scan.points_mm.astype(np.float64)
    rel = pts - centre
    u, v = rel @ x_axis, rel @ y_axis
    valid = scan.valid()
    half = inner_fraction * chart.patch_size_mm / 2
    masks = []
    for cx, cy in chart.patch_centres_mm():
        with np.errstate(invalid="ignore"):
            masks.append(valid & (np.abs(u - cx) < half) & (np.abs(v - cy) < half))
    return masks


def _patch_medians(scan, masks) -> np.ndarray:
    return np.array([np.median(scan.image[m].astype(float), axis=0) if m.any() else np.full(3, np.nan)
                     for m in masks])


def locate_patches_geometry(scan, chart: ColorChart, *, inner_fraction: float = 0.6, seed: int = 0,
                            size_tolerance: float = 0.08) -> PatchLocation:
    """The patches from the scan's geometry: plane fit of the board, its rectangle, the known layout.

    Raises
    ------
    FormatError
        No plane of the chart's size in the scan, or patches the scan does not see.
    """
    import cv2
    from scipy import ndimage

    valid = scan.valid()
    pts_all = scan.points_mm.astype(np.float64)
    idx = np.flatnonzero(valid.ravel())
    if idx.size < 100:
        raise FormatError(f"the chart scan has only {idx.size} measured points: scan the chart so that it fills "
                          "a good part of the image")
    rng = np.random.default_rng(seed)
    flat = pts_all.reshape(-1, 3)
    sample = flat[idx[rng.choice(idx.size, min(idx.size, 3000), replace=False)]]
    threshold = 2.0  # mm: covers the patches' relief, the range noise and a slight warp of the board
    nrm, a = _plane_ransac(sample, rng, threshold)
    dist = np.abs((pts_all - a) @ nrm)
    with np.errstate(invalid="ignore"):
        on_plane = valid & (dist < threshold)
    lab, count = ndimage.label(on_plane)
    if count == 0:
        raise FormatError("no flat board found in the chart scan")
    sizes = np.bincount(lab.ravel())[1:]
    board = lab == (1 + int(np.argmax(sizes)))
    bp = pts_all[board]
    centre0 = bp.mean(axis=0)
    _, _, vt = np.linalg.svd(bp - centre0, full_matrices=False)
    nrm = vt[2]
    eye = np.asarray(scan.viewpoint_mm, float)
    if np.dot(eye - centre0, nrm) < 0:
        nrm = -nrm
    e1 = vt[0]
    e2 = np.cross(nrm, e1)
    uv = np.stack([(bp - centre0) @ e1, (bp - centre0) @ e2], axis=1).astype(np.float32)
    (cx, cy), (w, h), ang = cv2.minAreaRect(uv)
    theta = math.radians(ang)
    r1 = np.cos(theta) * e1 + np.sin(theta) * e2
    r2 = -np.sin(theta) * e1 + np.cos(theta) * e2
    if h > w:
        w, h, r1 = h, w, r2
    centre = centre0 + cx * e1 + cy * e2
    want = chart.board_size_mm
    size = np.array([w, h], float)
    if np.any(np.abs(size / want - 1) > size_tolerance):
        raise FormatError(f"the largest flat surface in the chart scan is {w:.0f} x {h:.0f} mm, but the "
                          f"{chart.name} board is {want[0]:.0f} x {want[1]:.0f} mm: scan the whole chart, unobstructed, "
                          "or name the chart with --chart")
    best = None
    notes = [f"board plane fitted to {int(board.sum())} points; rectangle {w:.1f} x {h:.1f} mm"]
    for sign in (1.0, -1.0):
        x_axis = sign * r1
        y_axis = np.cross(nrm, x_axis)
        masks = _masks_from_frame(scan, chart, centre, x_axis, y_axis, inner_fraction)
        if min(int(m.sum()) for m in masks) < 4:
            continue
        score = _rank_agreement(_patch_medians(scan, masks), chart.reflectance)
        notes.append(f"orientation {'as found' if sign > 0 else 'turned 180 deg'}: rank agreement {score:.2f} of 3")
        if best is None or score > best[0]:
            best = (score, masks)
    if best is None:
        raise FormatError("the chart's patches are not all seen in the scan (fewer than 4 pixels on some): "
                          "bring the chart nearer or turn it towards the digitizer")
    if best[0] < 1.5:
        raise FormatError(f"the patches found do not order like the {chart.name}'s reference (rank agreement "
                          f"{best[0]:.2f} of 3): is it the chart named by --chart, lit by the lamp alone?")
    return PatchLocation(best[1], "geometry", nrm, centre, notes, size)


def locate_patches_mcc(scan, chart: ColorChart, *, inner_fraction: float = 0.6) -> Optional[PatchLocation]:
    """The patches from OpenCV's ColorChecker detector (``cv2.mcc``), or None where it finds no chart.

    The detector works on the 8-bit BGR image; its chart's four corners are mapped onto the
    layout (the orientation by rank agreement, as in the geometry), and the board plane is
    fitted to the points inside them.
    """
    import cv2

    if chart.patch_count != 24 or not hasattr(cv2, "mcc"):
        return None
    img = scan.image
    if img.dtype != np.uint8:
        img = (img // 257).astype(np.uint8)
    bgr = np.ascontiguousarray(img[..., ::-1])
    det = cv2.mcc.CCheckerDetector_create()
    try:
        if hasattr(det, "setColorChartType"):  # OpenCV >= 5: the chart type is a setting
            det.setColorChartType(cv2.mcc.MCC24)
            found = det.process(bgr, 1)
        else:
            found = det.process(bgr, cv2.mcc.MCC24, 1)
    except cv2.error:
        return None
    if not found:
        return None
    checker = det.getBestColorChecker()
    box = np.asarray(checker.getBox(), np.float64).reshape(4, 2)
    # the detector's box is the chart's outer frame (measured on the virtual lab's chart: its corners lie
    # within 2 px of the board's), so it maps onto the board's corners in the layout's frame
    hw, hh = chart.board_size_mm / 2
    corners = np.array([[-hw, hh], [hw, hh], [hw, -hh], [-hw, -hh]])
    h_px, w_px = scan.shape
    vv, uu = np.mgrid[0:h_px, 0:w_px]
    best = None
    for shift in range(4):
        H, _ = cv2.findHomography(corners.astype(np.float32), np.roll(box, shift, axis=0).astype(np.float32))
        if H is None:
            continue
        Hinv = np.linalg.inv(H)
        p = np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu, float)], -1) @ Hinv.T
        x, y = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
        half = inner_fraction * chart.patch_size_mm / 2
        valid = scan.valid()
        masks = [valid & (np.abs(x - cx) < half) & (np.abs(y - cy) < half) for cx, cy in chart.patch_centres_mm()]
        if min(int(m.sum()) for m in masks) < 4:
            continue
        score = _rank_agreement(_patch_medians(scan, masks), chart.reflectance)
        if best is None or score > best[0]:
            best = (score, masks)
    if best is None or best[0] < 1.5:
        return None
    allm = np.logical_or.reduce(best[1])
    pts = scan.points_mm[allm].astype(np.float64)
    c = pts.mean(axis=0)
    nrm = np.linalg.svd(pts - c, full_matrices=False)[2][2]
    if np.dot(np.asarray(scan.viewpoint_mm, float) - c, nrm) < 0:
        nrm = -nrm
    return PatchLocation(best[1], "mcc", nrm, c, [f"cv2.mcc found the chart (rank agreement {best[0]:.2f} of 3)"])


def locate_patches(scan, chart: ColorChart, *, method: str = "auto", inner_fraction: float = 0.6) -> PatchLocation:
    """The chart's patches in ``scan``: ``"mcc"``, ``"geometry"`` or ``"auto"`` (mcc, else geometry).

    In ``auto`` a chart that mcc finds is checked against the geometry (its patches must
    lie on the board the geometry finds, within half a patch); where they disagree, or mcc
    finds nothing, the geometry's patches are used and the notes say why.
    """
    if method not in ("auto", "mcc", "geometry"):
        raise FormatError(f"unknown patch-location method {method!r}: use auto, mcc or geometry")
    notes = []
    mcc = None
    if method in ("auto", "mcc"):
        mcc = locate_patches_mcc(scan, chart, inner_fraction=inner_fraction)
        if mcc is None:
            notes.append("cv2.mcc found no ColorChecker in the image")
            if method == "mcc":
                raise FormatError("cv2.mcc found no ColorChecker in the chart scan's image; try --locate geometry")
        elif method == "mcc":
            return mcc
    geo = locate_patches_geometry(scan, chart, inner_fraction=inner_fraction)
    if mcc is not None:
        agree = sum(int((a & b).sum()) > 0.5 * int(b.sum()) for a, b in zip(mcc.masks, geo.masks))
        if agree == chart.patch_count:
            mcc.notes = notes + mcc.notes + geo.notes + ["mcc and the geometry agree on every patch"]
            mcc.board_size_mm = geo.board_size_mm
            return mcc
        notes.append(f"cv2.mcc's chart agrees with the geometry on {agree} of {chart.patch_count} patches: "
                     "the geometry's are used")
    geo.notes = notes + geo.notes
    return geo
