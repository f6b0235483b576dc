"""The preview procedure: a scan's own surface rendered with its fitted materials, compared with its photo.

One procedure for the workstation's Preview tab (its preview worker), ``reflectlab
render --preview`` and the measurement report's render (:func:`render_regions`); the renderer
itself is :mod:`reflectlab.core.render.render`, the settings :mod:`reflectlab.core.render.preview_settings`:

1. :func:`material_index` gives every pixel its material by one rule: a pixel takes the
   first masked region that holds it; a region without a mask (at most one) takes every
   pixel no masked region holds; other pixels have no material (they render black,
   emit nothing and still block light).
2. :func:`preview_frames` renders the scan's surface (:func:`~reflectlab.core.render.render.scan_render_scene`)
   with the fast progressive renderer (:func:`~reflectlab.core.render.render.render_progressive_points`):
   exact direct light, interreflection on coarse receivers refined frame by frame.  Every
   frame comes with the photo-vs-render figures of :func:`preview_metrics`; progress and
   cancel as everywhere (:mod:`reflectlab.core.progress`).
3. :func:`render_regions` is the preview's frame of ``samples`` directions alone (the report's render).
"""
from __future__ import annotations

import threading
import time
import weakref
from dataclasses import dataclass
from typing import Iterator, Optional, Sequence, Tuple

import numpy as np

from ..errors import FitError, GeometryError, ReflectLabError
from ..model.material import Material
from ..progress import CancelToken, ProgressFn, check
from ..render.preview_settings import PREVIEW_BOUNCES, PREVIEW_MAX_SAMPLES, PREVIEW_SAMPLES, PREVIEW_STEP
from ..render.render import SurfaceGrid, render_progressive_points, scan_render_scene


def material_index(regions: Sequence[Tuple[Optional[np.ndarray], Material]], shape) -> Tuple[np.ndarray, list]:
    """The (H, W) material index of every pixel and the materials it indexes.

    Parameters
    ----------
    regions : sequence of (mask (H, W) bool or None, Material).  A pixel takes the first
        masked region holding it; the region without a mask (at most one) takes every pixel
        that no masked region holds.
    shape : (H, W) of the scan.

    Returns
    -------
    index : (H, W) int64, index into ``materials``; -1 for no material.
    materials : list of Material, in the order of ``regions``.

    Raises
    ------
    ReflectLabError
        Two regions have no mask, or a mask's shape is not the scan's.
    """
    h, w = int(shape[0]), int(shape[1])
    index = np.full((h, w), -1, dtype=np.int64)
    materials = []
    rest = None
    for i, (mask, material) in enumerate(regions):
        materials.append(material)
        if mask is None:
            if rest is not None:
                raise ReflectLabError(f"materials {rest + 1} and {i + 1} both have no mask: only one material may "
                                      "cover the remaining pixels; give the others a mask")
            rest = i
            continue
        m = np.asarray(mask, dtype=bool)
        if m.shape != (h, w):
            raise ReflectLabError(f"the mask of material {i + 1} is {m.shape[1]}x{m.shape[0]} px but the scan is "
                                  f"{w}x{h} px: draw the region on this scan")
        index[m & (index < 0)] = i
    if rest is not None:
        index[index < 0] = rest
    return index, materials


# The surface of the last scan previewed (grid mesh, normals, BVH, light visibility): a preview
# after a refit swaps the materials only (ScanRenderScene.with_materials) instead of rebuilding
# what costs 1-2 s of CPU at 640x480.  One scan is kept (the next scan replaces it); a scan that is
# gone, or another light, builds anew.
_LAST_SURFACE: dict = {}
_SURFACE_LOCK = threading.Lock()


def _scan_scene(scan, index, materials, light_pos, attenuation):
    """:func:`scan_render_scene`, reusing the last scan's geometry when only the materials changed."""
    light_key = (tuple(np.asarray(light_pos, float).ravel()),) + tuple(
        tuple(np.asarray(getattr(attenuation, k), float).ravel()) for k in ("kq", "kl", "kc"))
    with _SURFACE_LOCK:
        last = _LAST_SURFACE.get("entry")
    if last is not None and last[0]() is scan and last[1] == light_key:
        return last[2].with_materials(materials, index)
    setup = scan_render_scene(scan, index, materials, light_pos, attenuation)
    with _SURFACE_LOCK:
        _LAST_SURFACE["entry"] = (weakref.ref(scan), light_key, setup)
    return setup


def preview_metrics(scan, total: np.ndarray, codes: np.ndarray, compared: np.ndarray) -> dict:
    """Photo vs render over the ``compared`` (H, W) pixels: RMSE and max, linear and in codes.

    ``total`` is the linear render (as ``scan.intensity()``), ``codes`` the render encoded like
    the scan.  Figures over the per-channel differences; NaN when no pixel is compared.
    """
    use = np.asarray(compared, dtype=bool) & scan.valid()
    diff = (scan.intensity() - total)[use]
    dcodes = (scan.image.astype(np.float64) - codes.astype(np.float64))[use]
    nan = float("nan")
    return {"pixels": int(use.sum()),
            "rmse_linear": float(np.sqrt(np.mean(diff ** 2))) if diff.size else nan,
            "max_linear": float(np.max(np.abs(diff))) if diff.size else nan,
            "rmse_codes": float(np.sqrt(np.mean(dcodes ** 2))) if dcodes.size else nan,
            "max_codes": float(np.max(np.abs(dcodes))) if dcodes.size else nan}


@dataclass
class PreviewFrame:
    """One frame of :func:`preview_frames`.

    Attributes
    ----------
    total : (H, W, 3) float32 linear intensity (as ``Scan.intensity()``; 0 without material).
    direct, indirect : (H, W, 3) float32, its two parts.
    codes : (H, W, 3) the render encoded like the scan (encoding, exposure, bit depth).
    metrics : dict, :func:`preview_metrics` plus ``bounces``, ``samples`` (per receiver so far),
        ``receivers``, ``seconds`` (since the preview started) and ``final``.
    rendered : (H, W) bool, the pixels with a material (compared with the photo).
    final : bool, the last frame.
    """

    total: np.ndarray
    direct: np.ndarray
    indirect: np.ndarray
    codes: np.ndarray
    metrics: dict
    rendered: np.ndarray
    final: bool


def preview_frames(scan, regions: Sequence[Tuple[Optional[np.ndarray], Material]], light, *,
                   bounces: int = PREVIEW_BOUNCES, samples: int = PREVIEW_SAMPLES,
                   max_samples: int = PREVIEW_MAX_SAMPLES, step: int = PREVIEW_STEP, seed: int = 0,
                   threads: Optional[int] = None, progress: Optional[ProgressFn] = None,
                   cancel: Optional[CancelToken] = None) -> Iterator[PreviewFrame]:
    """Render ``scan``'s surface with the regions' materials, progressively, with the figures per frame.

    Parameters
    ----------
    scan : Scan
    regions : (mask or None, Material) pairs, see :func:`material_index`.
    light : Light with position and attenuation.
    bounces : orders of interreflection (0: direct light only, one frame).
    samples : gather directions per receiver in the first frame; each later frame doubles them.
    max_samples : the last frame's directions per receiver.
    step : receiver spacing in pixels; the first frame's is twice as coarse (a quick first look,
        the second frame refines to ``step``).
    seed, threads, progress, cancel : see :func:`~reflectlab.core.render.render.render_progressive`.

    Yields
    ------
    PreviewFrame, the first quickly, the last with ``final`` set.

    Raises
    ------
    FitError
        No region, or no pixel takes a material.
    FormatError
        The light has no attenuation.
    """
    t0 = time.perf_counter()
    att = light.require_attenuation()
    if not regions:
        raise FitError("nothing to render: fit at least one region of this scan first")
    if int(bounces) < 0:
        raise ReflectLabError(f"bounces must be 0 or more, found {bounces}")
    index, materials = material_index(regions, scan.shape)
    try:
        setup = _scan_scene(scan, index, materials, light.position_mm, att)
    except GeometryError:
        raise FitError("the scan has no surface to render (no neighbouring measured pixels)") from None
    check(cancel)
    h, w = scan.shape
    pv = setup.mesh.pixel_of_vertex
    points = np.full((h, w, 3), np.nan)
    normals = np.full((h, w, 3), np.nan)
    mat = np.full((h, w), -1, dtype=np.int64)
    points[pv[:, 0], pv[:, 1]] = setup.mesh.vertices_mm
    normals[pv[:, 0], pv[:, 1]] = setup.vertex_normals
    mat[pv[:, 0], pv[:, 1]] = setup.vertex_material
    rendered = mat >= 0
    if not rendered.any():
        raise FitError("no measured pixel of the scan lies in a region with a material: nothing to compare")
    surface = SurfaceGrid(points, normals, mat, scan.viewpoint_mm, setup.mesh.vertex_of_pixel)
    for f in render_progressive_points(setup.scene, surface, bounces=bounces, samples=samples,
                                       max_samples=max_samples, step=step, seed=seed, threads=threads,
                                       progress=progress, cancel=cancel, first_step=2 * int(step)):
        codes = scan.codes_of(f.total)
        metrics = preview_metrics(scan, f.total, codes, rendered)
        metrics.update({"bounces": int(bounces), "samples": int(f.samples), "receivers": int(f.receivers),
                        "seconds": time.perf_counter() - t0, "final": bool(f.final)})
        yield PreviewFrame(f.total.astype(np.float32), f.direct.astype(np.float32), f.indirect.astype(np.float32),
                           codes, metrics, rendered, bool(f.final))


def render_regions(scan, regions: Sequence[Tuple[Optional[np.ndarray], Material]], light, *,
                   bounces: int = PREVIEW_BOUNCES, samples: int = PREVIEW_SAMPLES,
                   progress: Optional[ProgressFn] = None, cancel: Optional[CancelToken] = None) -> np.ndarray:
    """A render of the regions with their materials (H, W, 3 linear; 0 without material).

    The preview procedure (:func:`preview_frames`: exact direct light, interreflection
    gathered on coarse receivers), one frame of ``samples`` directions per receiver, so
    the measurement report shows what the Preview tab shows.

    Parameters
    ----------
    regions : (mask or None, Material) pairs, see :func:`material_index`.
    """
    last = None
    for last in preview_frames(scan, list(regions), light, bounces=bounces, samples=samples, max_samples=samples,
                               progress=progress, cancel=cancel):
        pass
    return np.asarray(last.total, float)
