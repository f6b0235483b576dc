"""Rendering with interreflection (METHOD §6): one renderer for scans and the virtual lab.

The renderer shades arbitrary surface points (a camera's first hits, or the
pixels of a scan) of a triangle mesh lit by one point light.

Direct light
    Eq. (1) exactly, ``I = L(r) (Rd cos(alpha) + Rs cos(beta)^n)``, with a
    shadow ray to the light: a point that cannot see P gets no direct light,
    a term whose cosine is <= 0 is zero.  Noise-free.

Interreflection, physical reading (``mode="physical"``, the default)
    The BRDF ``f(wi, wo) = (Rd + Rs cos(beta)^n / cos(theta_in)) / pi``
    reproduces eq. (1) for the point light (whose irradiance is
    ``pi L(r) cos(alpha)``).  The light reflected at a receiver v0 towards its
    eye is gathered by Monte Carlo: ``samples`` stratified cosine-weighted
    directions per receiver (a Fibonacci rank-1 lattice with a per-receiver
    random rotation: deterministic for a seed), each traced to its first hit
    x_i.  The radiance leaving x_i towards v0 is eq. (1) at x_i with v0 as the
    eye, shadow-tested: METHOD §6's ``I_dir(i -> v0)``.  For a
    cosine-sampled direction the receiver's weight is
    ``pi f cos(theta_in) / pdf = Rd + Rs cos(beta)^n / cos(theta_in)``
    (beta from the half-vector of the sampled and the outgoing direction).
    More bounces continue each path from x_i with one further
    cosine-sampled direction (path tracing with next-event estimation: every
    vertex of a path adds its shadow-tested eq. (1) towards the previous
    vertex), so ``bounce_terms[k]`` is exactly the (k+1)-th order of
    interreflection.  A hit on the back side of a surface (as oriented by its
    vertex normals) emits nothing towards the receiver, and so does a face
    without material (index -1), which still blocks light.

    Light visibility at secondary hits (``secondary_shadows``):
    ``"exact"`` casts a shadow ray from every secondary hit; ``"vertex"``
    (the default) casts one shadow ray per mesh vertex once and interpolates
    that 0/1 visibility barycentrically over each face, which halves the rays
    of a gather and is exact away from shadow boundaries (within one triangle
    of them it blurs the edge; on a scan mesh a triangle is one pixel).

Interreflection, the paper's eq. (7) (``mode="paper"``, one bounce)
    ``I_v0 = k sum_i A_i H_i0 L(r_i)(Rd_i cos a_i + Rs_i cos^n b_i)(Rd_0 cos a_0 + Rs_0 cos^n b_0)``
    over X = ``samples`` surface points per receiver drawn uniformly by area
    over the faces that have a material (so ``A_i = 1/D_i = total area / X``);
    ``H_i0`` is the segment visibility, also zero when the segment leaves
    either surface from its back side.  With a number ``k`` this is the paper
    literally (k in 1/mm^2 replaces ``cos(theta'_i) / (pi d_i0^2)``); with
    ``k=None`` the factor ``cos(theta'_i) / (pi d_i0^2)`` is used per pair,
    which makes eq. (7) the physical one-bounce term written as an area
    integral (same expectation as ``mode="physical", bounces=1``, sampled over
    area instead of over directions).

Fast views (``render_view(..., receiver_step=s)``, :func:`render_progressive`)
    The direct term is the same exact eq. (1) per pixel.  The diffuse
    interreflection of a pixel is its Rd times G, the cosine-weighted mean of
    the radiance arriving there (a "unit white" gather, all orders), which is
    smooth over a surface: G is gathered with many QMC samples at every s-th
    pixel only and interpolated bilinearly from the corners that lie on the
    same smooth surface (normals within ~26 deg, off the tangent plane by at
    most 0.25 x the distance); where a cell's corners disagree by more than
    1 % of the pixel's value and by more than 3 times their noise the pixel
    moves to a finer level (s/2, ..., its own receiver).  So does, whatever
    its corners say, a pixel next to another surface: one that lost corners of
    its cell to another surface (across the gap where two objects meet its
    remaining corners agree with each other, yet G changes fastest there), or
    one farther from a corner than 0.3 x that corner's harmonic mean distance
    to what it sees (Ward's irradiance-cache criterion).  Secondary hits read
    the diffuse exitance ``Rd L(r) max(cos a, 0) x vertex visibility`` from a
    per-face table interpolated barycentrically (no shadow ray per hit; the
    caveat of ``secondary_shadows="vertex"``); glossy emitters add their lobe
    per hit.  The specular part of a glossy receiver (Rs > 0) is estimated at
    the receivers (their own lobe, lobe sampling) and gathered per pixel only
    where it matters: where the estimate exceeds 1 % of the pixel's value or
    the corners' estimates differ by more than 0.5 % of it (elsewhere the
    interpolated estimate stands).  :func:`render_progressive` yields
    :class:`ProgressiveFrame` objects (``total, direct, indirect, samples``)
    with doubling sample counts; its first frame keeps the coarse receivers
    and the glossy estimate (quick), the later ones refine (pixels next to
    other surfaces one level per frame, all the way in the last); it checks
    ``cancel`` between ray chunks.  :func:`render_progressive_points` does the
    same for surface points given per pixel (a scan's own surface,
    :mod:`reflectlab.core.pipelines.preview`).

:class:`RenderResult` summary (``to_dict``)::

    {"points": N, "mode": "physical", "bounces": 1, "samples": 32, "k": null,
     "secondary_shadows": "vertex", "rays_cast": 12345678, "seconds": 4.2,
     "rays_per_second": 2.9e6, "mean_direct": [r, g, b], "mean_indirect": [r, g, b]}
"""
from __future__ import annotations

import functools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional, Sequence

import numpy as np

from ..errors import Cancelled, GeometryError, ReflectLabError
from ..model.light_model import Attenuation
from ..model.material import Material
from ..surface.phong import reflected_fraction, shading_geometry, specular_lobe, unit
from ..limits import check_samples
from ..progress import CancelToken, ProgressFn, check, report, sub_progress
from .raycast import CHUNK_RAYS, Hits, RayCaster
from ..surface.surface_models import shade_models

MODES = ("physical", "paper")
SECONDARY_SHADOWS = ("vertex", "exact")
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


# -- the scene ------------------------------------------------------------
@dataclass
class RenderScene:
    """What the renderer needs: a lit triangle mesh with materials.

    Attributes
    ----------
    vertices_mm : (V, 3) float64
    faces : (F, 3) int64
    vertex_normals : (V, 3) unit normals for smooth shading (outward / towards
        the viewer); they also orient each face (its front side).
    face_material : (F,) int, index into ``materials``; -1 = no material
        (renders black, emits nothing, still blocks light).
    materials : list of :class:`~reflectlab.core.model.material.Material`
    light_pos : (3,) the point light P, mm.
    attenuation : :class:`~reflectlab.core.model.light_model.Attenuation`
    epsilon_mm : float, optional, self-hit offset of the ray caster.
    surface_models : optional, one :class:`~reflectlab.core.surface.surface_models.SurfaceModel` per
        material (the virtual lab's Oren-Nayar / GGX options); None = eq. (1) for all.
    """

    vertices_mm: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray
    face_material: np.ndarray
    materials: Sequence[Material]
    light_pos: np.ndarray
    attenuation: Attenuation
    epsilon_mm: Optional[float] = None
    surface_models: Optional[Sequence] = None
    _caster: Optional[RayCaster] = field(default=None, init=False, repr=False)
    _vertex_vis: Optional[np.ndarray] = field(default=None, init=False, repr=False)
    _face_table: Optional[np.ndarray] = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.vertices_mm = np.asarray(self.vertices_mm, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        self.vertex_normals = unit(np.nan_to_num(np.asarray(self.vertex_normals, dtype=np.float64)))
        self.face_material = np.asarray(self.face_material, dtype=np.int64).reshape(-1)
        self.light_pos = np.asarray(self.light_pos, dtype=np.float64).reshape(3)
        self.materials = list(self.materials)
        if self.vertex_normals.shape != self.vertices_mm.shape:
            raise GeometryError("the render scene needs one normal per vertex")
        if self.face_material.shape != (len(self.faces),):
            raise GeometryError("the render scene needs one material index per face")
        if self.face_material.size and (self.face_material.max() >= len(self.materials)
                                        or self.face_material.min() < -1):
            raise GeometryError("a face refers to a material that the render scene does not have")
        tri = self.vertices_mm[self.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_area_mm2 = 0.5 * np.linalg.norm(cross, axis=1)
        fn = unit(cross)
        # Orient each face by its vertex normals, whatever its winding.
        flip = np.einsum("ij,ij->i", fn, self.vertex_normals[self.faces].sum(axis=1)) < 0
        fn[flip] *= -1
        self.face_normals = fn
        nm = len(self.materials)
        # Row nm is the "no material" row: all zeros.
        self._rd = np.vstack([np.array([m.Rd for m in self.materials]).reshape(nm, 3), np.zeros((1, 3))])
        self._rs = np.vstack([np.array([m.Rs for m in self.materials]).reshape(nm, 3), np.zeros((1, 3))])
        self._n = np.append(np.array([m.n for m in self.materials], dtype=np.float64), 0.0)
        self._models = None
        if self.surface_models is not None:
            if len(self.surface_models) != nm:
                raise GeometryError("the render scene needs one surface model per material")
            if not all(m.is_eq1 for m in self.surface_models):
                rows = [(math.radians(m.oren_nayar_sigma_deg), m.ggx_alpha, m.ggx_f0) for m in self.surface_models]
                self._models = np.array(rows + [(0.0, 0.0, 0.04)], dtype=np.float64)

    def with_materials(self, materials: Sequence[Material],
                       face_material: Optional[np.ndarray] = None) -> "RenderScene":
        """The same geometry with other materials, without rebuilding what depends on geometry only.

        The BVH (:attr:`caster`), the vertex light visibility and the face
        geometry are shared with this scene (built once per scan); only the
        material rows, and the face exitance table that depends on Rd, are new.
        Compensation iterations and previews swap materials this way.

        Parameters
        ----------
        materials : the new material list.
        face_material : (F,) new material index per face (default: this scene's).
        """
        new = object.__new__(RenderScene)
        new.__dict__.update(self.__dict__)
        new.materials = list(materials)
        if face_material is not None:
            fm = np.asarray(face_material, dtype=np.int64).reshape(-1)
            if fm.shape != self.face_material.shape:
                raise GeometryError("the render scene needs one material index per face")
            new.face_material = fm
        if new.face_material.size and (new.face_material.max() >= len(new.materials)
                                       or new.face_material.min() < -1):
            raise GeometryError("a face refers to a material that the render scene does not have")
        nm = len(new.materials)
        new._rd = np.vstack([np.array([m.Rd for m in new.materials]).reshape(nm, 3), np.zeros((1, 3))])
        new._rs = np.vstack([np.array([m.Rs for m in new.materials]).reshape(nm, 3), np.zeros((1, 3))])
        new._n = np.append(np.array([m.n for m in new.materials], dtype=np.float64), 0.0)
        new._face_table = None
        if self._caster is None:
            # build the BVH once here, so that this scene and every later swap share it
            self._caster = new._caster = self.caster
        return new

    @property
    def caster(self) -> RayCaster:
        """The :class:`RayCaster` of the mesh (built on first use)."""
        if self._caster is None:
            self._caster = RayCaster(self.vertices_mm, self.faces, self.epsilon_mm)
        return self._caster

    def material_rows(self, material_index: np.ndarray):
        """Rd (N,3), Rs (N,3), n (N,) for material indices (-1 gives zeros)."""
        mi = np.asarray(material_index, dtype=np.int64)
        row = np.where(mi < 0, len(self.materials), mi)
        return self._rd[row], self._rs[row], self._n[row]

    def model_rows(self, material_index: np.ndarray):
        """(sigma_rad, ggx_alpha, ggx_f0) arrays for material indices, or None when all are eq. (1)."""
        if self._models is None:
            return None
        mi = np.asarray(material_index, dtype=np.int64)
        rows = self._models[np.where(mi < 0, len(self.materials), mi)]
        return rows[:, 0], rows[:, 1], rows[:, 2]

    def shading_normals(self, face: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Interpolated unit vertex normals at barycentric (u, v) of faces."""
        vn = self.vertex_normals[self.faces[face]]
        n = (1.0 - u - v)[:, None] * vn[:, 0] + u[:, None] * vn[:, 1] + v[:, None] * vn[:, 2]
        n = unit(n)
        # A degenerate interpolation (opposite vertex normals) falls back to the face normal.
        bad = ~np.isfinite(n).all(axis=1) | (np.linalg.norm(n, axis=1) < 0.5)
        if bad.any():
            n[bad] = self.face_normals[face[bad]]
        return n

    def vertex_light_visibility(self, progress: Optional[ProgressFn] = None,
                                cancel: Optional[CancelToken] = None,
                                threads: Optional[int] = None) -> np.ndarray:
        """(V,) float: 1 where a vertex sees the light, else 0 (cached)."""
        if self._vertex_vis is None:
            blocked = self.caster.occluded(self.vertices_mm, self.light_pos, self.vertex_normals,
                                           progress=progress, cancel=cancel, threads=threads)
            self._vertex_vis = (~blocked).astype(np.float64)
        return self._vertex_vis

    def face_exitance_table(self, cancel: Optional[CancelToken] = None,
                            threads: Optional[int] = None) -> np.ndarray:
        """(F, 12) float32 per face: its front normal and, at its 3 corners, the diffuse exitance.

        The diffuse exitance of a corner is eq. (1)'s diffuse part at the
        vertex, ``Rd L(r) max(cos(alpha), 0)`` times the vertex's light
        visibility (0 for a face without material): the radiance a Lambertian
        point sends in every direction.  Interpolated barycentrically it is the
        diffuse ``I_dir(i -> v0)`` of a secondary hit (cached; the light-visibility
        caveat of ``secondary_shadows="vertex"`` applies).
        """
        if self._face_table is None:
            vis = self.vertex_light_visibility(cancel=cancel, threads=threads)
            to_light = self.light_pos - self.vertices_mm
            r = np.linalg.norm(to_light, axis=1)
            ca = np.maximum(np.einsum("ij,ij->i", self.vertex_normals, to_light) / np.maximum(r, 1e-300), 0.0)
            radiance = self.attenuation.L(r) * (ca * vis)[:, None]            # (V, 3) per unit Rd
            rd, _, _ = self.material_rows(self.face_material)                  # (F, 3)
            table = np.empty((len(self.faces), 12), dtype=np.float32)
            table[:, 0:3] = self.face_normals
            for c in range(3):
                table[:, 3 + 3 * c:6 + 3 * c] = rd * radiance[self.faces[:, c]]
            self._face_table = table
        return self._face_table


def render_scene_from_grid(grid_mesh, vertex_normals: np.ndarray, face_material: np.ndarray,
                           materials: Sequence[Material], light_pos, attenuation: Attenuation,
                           epsilon_mm: Optional[float] = None) -> RenderScene:
    """A :class:`RenderScene` from a scan's :class:`~reflectlab.core.surface.grid_mesh.GridMesh`.

    Parameters
    ----------
    grid_mesh : GridMesh
    vertex_normals : (V, 3) per-vertex normals (e.g. ``normals_from_grid(...).normals``
        at ``grid_mesh.pixel_of_vertex``) or (H, W, 3) per-pixel normals.
    face_material : (F,) material index per face (-1 = none).
    materials, light_pos, attenuation, epsilon_mm : see :class:`RenderScene`.
    """
    vn = np.asarray(vertex_normals, dtype=np.float64)
    if vn.ndim == 3:
        pv = grid_mesh.pixel_of_vertex
        vn = vn[pv[:, 0], pv[:, 1]]
    return RenderScene(grid_mesh.vertices_mm, grid_mesh.faces, vn, face_material, materials,
                       light_pos, attenuation, epsilon_mm)


@dataclass
class ScanRenderScene:
    """A scan's own surface ready to render (:func:`scan_render_scene`).

    Attributes
    ----------
    scene : RenderScene
    mesh : GridMesh of the scan (``pixel_of_vertex`` maps the results back to pixels).
    vertex_normals : (V, 3) shading normals (NaN where the grid gave none).
    vertex_material : (V,) material index per vertex (-1: no material, or no normal).
    """

    scene: RenderScene
    mesh: object
    vertex_normals: np.ndarray
    vertex_material: np.ndarray

    def with_materials(self, materials: Sequence[Material],
                       material_index: Optional[np.ndarray] = None) -> "ScanRenderScene":
        """The same scan surface with other materials (and optionally another (H, W) material index).

        The geometry -- grid mesh, normals, BVH and light visibility -- is kept
        (:meth:`RenderScene.with_materials`); only the materials are swapped.
        """
        if material_index is None:
            return ScanRenderScene(self.scene.with_materials(materials), self.mesh, self.vertex_normals,
                                   self.vertex_material)
        pv = self.mesh.pixel_of_vertex
        vmat = np.asarray(material_index)[pv[:, 0], pv[:, 1]].astype(np.int64)
        vmat[self.vertex_material_blocked] = -1
        return ScanRenderScene(self.scene.with_materials(materials, vmat[self.mesh.faces[:, 0]]), self.mesh,
                               self.vertex_normals, vmat)

    @property
    def vertex_material_blocked(self) -> np.ndarray:
        """(V,) bool: vertices without a reliable normal, which never take a material."""
        return np.linalg.norm(np.nan_to_num(self.vertex_normals), axis=1) <= 0.5


def scan_render_scene(scan, material_index: np.ndarray, materials: Sequence[Material], light_pos,
                      attenuation: Attenuation) -> ScanRenderScene:
    """The scan's surface as a render scene, with a material index per pixel.

    The mesh is the scan's grid mesh with its same-surface normals; a vertex
    without a reliable normal takes no material (it still blocks light).  Rays
    start ``max(1e-3, 2e-5 x extent, 3 x median plane-fit RMS)`` mm off the
    surface: the range noise's bumps must not shadow the surface itself.

    Parameters
    ----------
    scan : Scan
    material_index : (H, W) int, index into ``materials`` per pixel (-1: none).
    materials, light_pos, attenuation : see :class:`RenderScene`.

    Raises
    ------
    GeometryError
        The scan has no surface (no neighbouring measured pixels).

    Swap materials later with :meth:`ScanRenderScene.with_materials` (geometry,
    BVH and light visibility are built once per scan).
    """
    from ..surface.grid_mesh import angular_pitch, mesh_from_grid, normals_from_grid, vertex_normals

    valid = scan.valid()
    eye = scan.viewpoint_mm
    pitch = angular_pitch(scan.points_mm, eye, valid)      # the mesh's and the normals' (one pass)
    mesh = mesh_from_grid(scan.points_mm, valid, eye, pitch=pitch)
    if len(mesh.faces) == 0:
        raise GeometryError("the scan has no surface to render (no neighbouring measured pixels)")
    gn = normals_from_grid(scan.points_mm, valid, eye, pitch=pitch)
    pv = mesh.pixel_of_vertex
    vn = vertex_normals(mesh, gn, eye)
    has_normal = np.linalg.norm(np.nan_to_num(vn), axis=1) > 0.5
    vmat = np.asarray(material_index)[pv[:, 0], pv[:, 1]].astype(np.int64)
    vmat[~has_normal] = -1
    rms = gn.plane_rms_mm[valid]
    rms = rms[np.isfinite(rms)]
    lift = 3.0 * float(np.median(rms)) if rms.size else 0.0
    extent = float(np.max(np.ptp(mesh.vertices_mm, axis=0)))
    epsilon = max(1e-3, 2e-5 * extent, lift)
    scene = render_scene_from_grid(mesh, vn, vmat[mesh.faces[:, 0]], materials, light_pos, attenuation, epsilon)
    return ScanRenderScene(scene, mesh, vn, vmat)


# -- results --------------------------------------------------------------
@dataclass
class RenderResult:
    """Per shading point: direct, indirect and total linear intensity.

    Attributes
    ----------
    direct, indirect, total : (N, 3) float64
    bounce_terms : list of (N, 3), the k-th entry is the (k+1)-th order of
        interreflection (sum = ``indirect``).
    samples : int, directions (physical) or surface points (paper) per receiver.
    rays_cast : int, rays traced (first-hit and shadow).
    seconds : float, wall-clock time.
    mode, bounces, k, secondary_shadows : the settings used.
    """

    direct: np.ndarray
    indirect: np.ndarray
    total: np.ndarray
    bounce_terms: list
    samples: int
    rays_cast: int
    seconds: float
    mode: str = "physical"
    bounces: int = 1
    k: Optional[float] = None
    secondary_shadows: str = "vertex"

    def to_dict(self) -> dict:
        """JSON summary (no per-point arrays)."""
        return {
            "points": int(len(self.total)), "mode": self.mode, "bounces": int(self.bounces),
            "samples": int(self.samples), "k": self.k, "secondary_shadows": self.secondary_shadows,
            "rays_cast": int(self.rays_cast), "seconds": float(self.seconds),
            "rays_per_second": float(self.rays_cast / self.seconds) if self.seconds > 0 else None,
            "mean_direct": self.direct.mean(axis=0).tolist() if len(self.direct) else [0, 0, 0],
            "mean_indirect": self.indirect.mean(axis=0).tolist() if len(self.indirect) else [0, 0, 0],
        }


# -- shading helpers -------------------------------------------------------
def _eq1(points, normals, light, eyes, rd, rs, n, attenuation: Attenuation, models=None) -> np.ndarray:
    """Eq. (1) with per-point materials, (N, 3); zero where cos(alpha) <= 0.

    ``models``: per-point (sigma_rad, ggx_alpha, ggx_f0) of :meth:`RenderScene.model_rows`, or
    None for eq. (1) itself (see :mod:`reflectlab.core.surface.surface_models`).
    """
    geo = shading_geometry(points, normals, light, eyes)
    if models is not None:
        f = shade_models(normals, geo.l, geo.v, rd, rs, n, *models)
        f[geo.cos_alpha <= 0] = 0.0
        return attenuation.L(geo.r_mm) * f
    return attenuation.L(geo.r_mm) * reflected_fraction(geo.cos_alpha, geo.cos_beta, rd, rs, n)


def _frame(n: np.ndarray):
    """Two unit tangents completing each normal to an orthonormal frame."""
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t = unit(np.cross(n, a))
    b = np.cross(n, t)
    return t, b


def _local_dirs(n: np.ndarray, cos_t: np.ndarray, phi: np.ndarray) -> np.ndarray:
    t, b = _frame(n)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    return (sin_t * np.cos(phi))[:, None] * t + (sin_t * np.sin(phi))[:, None] * b + cos_t[:, None] * n


def _lobe_probability(rd: np.ndarray, rs: np.ndarray) -> np.ndarray:
    """Probability of sampling the specular lobe rather than the cosine, per point."""
    s = rs.mean(axis=1)
    d = rd.mean(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.where(s > 0, s / (s + d), 0.0)
    return np.clip(q, 0.0, 0.9)


def next_surface_hits(caster, scene, origin: np.ndarray, wi: np.ndarray):
    """Where rays from ``origin`` along ``wi`` next meet a front face with a material.

    The one bounce step of the path tracers (:class:`~reflectlab.core.render.render` and
    :mod:`~reflectlab.core.render.interreflection_paths`): back faces and faces without a material
    (bridge faces) end the path.

    Returns
    -------
    sel : (K,) int, the rays that go on
    face : (K,) int
    u, v : (K,) barycentric coordinates of the hits
    points : (K, 3) mm
    normals : (K, 3) shading normals at the hits
    """
    hits = caster.first_hit(origin, wi)
    sel = np.flatnonzero(hits.hit)
    f = hits.face[sel]
    front = np.einsum("ij,ij->i", scene.face_normals[f], wi[sel]) < 0
    sel, f = sel[front], f[front]
    has_mat = scene.face_material[f] >= 0
    sel, f = sel[has_mat], f[has_mat]
    u, v = hits.u[sel], hits.v[sel]
    return sel, f, u, v, hits.points[sel], scene.shading_normals(f, u, v)


def _sample_brdf(n, wo, rd, rs, ne, u1, u2):
    """Sample incoming directions for the Phong BRDF; return (wi, weight).

    A one-sample mixture of two strategies, chosen by ``u1`` (so a stratified
    ``u1`` stays stratified): with probability 1 - q a cosine-weighted
    direction, with probability q a direction mirrored about a half-vector
    drawn from ``(n + 1)/(2 pi) cos(beta)^n``.  The weight is the exact
    estimator ``f cos(theta_in) / p_mix`` times pi, i.e.
    ``(Rd cos(theta_in) + Rs cos(beta)^n) / (pi p_mix)``; with q = 0 it is
    ``Rd + Rs cos(beta)^n / cos(theta_in)``.  Sampling the lobe keeps the
    grazing spikes of ``Rs cos^n / cos(theta_in)`` from turning into
    fireflies on glossy surfaces (e.g. between touching cylinders).
    """
    q = _lobe_probability(rd, rs)
    use_lobe = u1 < q
    with np.errstate(invalid="ignore", divide="ignore"):
        ul = np.where(use_lobe, u1 / np.where(q > 0, q, 1.0), 0.0)
        uc = np.where(use_lobe, 0.0, (u1 - q) / np.where(q < 1, 1.0 - q, 1.0))
    phi = 2.0 * np.pi * u2
    wi = _local_dirs(n, np.sqrt(np.clip(1.0 - uc, 0.0, 1.0)), phi)
    if use_lobe.any():
        li = np.flatnonzero(use_lobe)
        cos_h = np.clip(ul[li], 1e-300, 1.0) ** (1.0 / (ne[li] + 1.0))
        h = _local_dirs(n[li], cos_h, phi[li])
        wi[li] = 2.0 * np.einsum("ij,ij->i", wo[li], h)[:, None] * h - wo[li]
    cos_in = np.einsum("ij,ij->i", n, wi)
    h = unit(wi + wo)
    cb = np.clip(np.einsum("ij,ij->i", n, h), 0.0, 1.0)
    oh = np.abs(np.einsum("ij,ij->i", wo, h))
    lobe = cb ** ne
    # cos(beta_h) = u^(1/(n+1)) has the solid-angle density (n+1)/(2 pi) cos^n(beta_h);
    # mirroring about h maps it to wi with the Jacobian 1 / (4 |wo . h|).
    with np.errstate(invalid="ignore", divide="ignore"):
        p_lobe = np.where(oh > 0, (ne + 1.0) / (2.0 * np.pi) * lobe / (4.0 * np.where(oh > 0, oh, 1.0)), 0.0)
    p_mix = (1.0 - q) * np.maximum(cos_in, 0.0) / np.pi + q * p_lobe
    ok = (cos_in > 0) & (p_mix > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        weight = (rd * np.maximum(cos_in, 0.0)[:, None] + rs * lobe[:, None]) / (np.pi * np.where(ok, p_mix, 1.0))[:, None]
    weight[~ok] = 0.0
    return wi, weight


def _sum_by(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros((size, 3))
    for c in range(3):
        out[:, c] = np.bincount(index, weights=values[:, c], minlength=size)
    return out


# -- the renderer -----------------------------------------------------------
def render_points(scene: RenderScene, points_mm: np.ndarray, normals: np.ndarray, material_index: np.ndarray,
                  eye_mm, *, bounces: int = 1, samples: int = 32, mode: str = "physical",
                  k: Optional[float] = None, seed: int = 0, secondary_shadows: str = "vertex",
                  threads: Optional[int] = None, progress: Optional[ProgressFn] = None,
                  cancel: Optional[CancelToken] = None) -> RenderResult:
    """Render shading points of ``scene`` seen from ``eye_mm``.

    Parameters
    ----------
    scene : RenderScene
    points_mm : (N, 3) surface points (on the scene's mesh).
    normals : (N, 3) unit normals at the points (towards the eye's side).
    material_index : (N,) int, index into ``scene.materials``; -1 renders black.
    eye_mm : (3,) the viewpoint (or (N, 3), one per point).
    bounces : int >= 0, orders of interreflection (``mode="paper"``: 0 or 1).
    samples : int >= 1, directions (physical) or surface points (paper) per receiver.
    mode : ``"physical"`` or ``"paper"`` (see the module docstring).
    k : float, optional, eq. (7)'s coefficient (paper mode only); None = the
        geometric factor ``cos(theta'_i) / (pi d^2)``.
    seed : int, makes the Monte Carlo deterministic.
    secondary_shadows : ``"vertex"`` or ``"exact"`` (see the module docstring).
    threads : int, optional, worker threads (Embree releases the GIL); default
        ``min(2, cpu_count)``.  The result does not depend on it.
    progress, cancel : see :mod:`reflectlab.core.progress`.

    Returns
    -------
    RenderResult
    """
    t0 = time.perf_counter()
    if mode not in MODES:
        raise ReflectLabError(f"unknown render mode {mode!r}: use physical or paper")
    if secondary_shadows not in SECONDARY_SHADOWS:
        raise ReflectLabError(f"unknown secondary_shadows {secondary_shadows!r}: use vertex or exact")
    bounces = int(bounces)
    samples = check_samples(samples)
    if bounces < 0:
        raise ReflectLabError(f"bounces must be 0 or more, found {bounces}")
    if mode == "paper" and bounces > 1:
        raise ReflectLabError("the paper's eq. (7) is a single bounce: use --bounces 1 with --mode paper, "
                              "or --mode physical for more bounces")
    if k is not None and mode != "paper":
        raise ReflectLabError("k is the coefficient of the paper's eq. (7): it needs mode paper")
    if k is not None and not (np.isfinite(k) and k >= 0):
        raise ReflectLabError(f"k must be a non-negative number, found {k!r}")
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    nrm = unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    mi = np.asarray(material_index, dtype=np.int64).reshape(-1)
    npts = len(pts)
    if nrm.shape != pts.shape or mi.shape != (npts,):
        raise GeometryError("render_points needs one normal and one material index per point")
    eye = np.broadcast_to(np.asarray(eye_mm, dtype=np.float64), pts.shape)
    caster = scene.caster
    rays_before = caster.rays_cast
    light = scene.light_pos
    rd0, rs0, n0 = scene.material_rows(mi)
    active = (mi >= 0) & np.isfinite(pts).all(axis=1) & np.isfinite(nrm).all(axis=1) \
        & (np.linalg.norm(nrm, axis=1) > 0.5)

    # Direct light: eq. (1) with a shadow ray.
    direct = np.zeros((npts, 3))
    if active.any():
        ia = np.flatnonzero(active)
        d = _eq1(pts[ia], nrm[ia], light, eye[ia], rd0[ia], rs0[ia], n0[ia], scene.attenuation,
                 scene.model_rows(mi[ia]))
        lit = d.any(axis=1)
        blocked = caster.occluded(pts[ia[lit]], light, nrm[ia[lit]], cancel=cancel)
        d[np.flatnonzero(lit)[blocked]] = 0.0
        direct[ia] = d
    report(progress, 0.02, "direct light")

    terms = [np.zeros((npts, 3)) for _ in range(bounces)]
    emits = (scene.face_material >= 0)
    receivers = np.flatnonzero(active & ((rd0 > 0) | (rs0 > 0)).any(axis=1))
    if bounces > 0 and receivers.size and emits.any():
        vis = None
        if secondary_shadows == "vertex":
            vis = scene.vertex_light_visibility(cancel=cancel)
        per_chunk = max(1, CHUNK_RAYS // samples)
        chunks = [receivers[s:s + per_chunk] for s in range(0, receivers.size, per_chunk)]
        ctx = _GatherContext(scene, pts, nrm, eye, rd0, rs0, n0, bounces, samples, seed, vis, k, cancel)
        job: Callable = ctx.paper_chunk if mode == "paper" else ctx.physical_chunk
        workers = threads if threads is not None else min(2, os.cpu_count() or 1)
        done = 0
        with ThreadPoolExecutor(max_workers=max(1, int(workers))) as pool:
            futures = [pool.submit(job, ci, idx) for ci, idx in enumerate(chunks)]
            try:
                for ci, fut in enumerate(futures):
                    chunk_terms = fut.result()
                    for b, tb in enumerate(chunk_terms):
                        terms[b][chunks[ci]] = tb
                    done += len(chunks[ci])
                    check(cancel)
                    report(progress, 0.02 + 0.98 * done / receivers.size,
                           f"interreflection {done}/{receivers.size}")
            except BaseException:
                for fut in futures:
                    fut.cancel()
                ctx.abort = True
                raise
    indirect = np.sum(terms, axis=0) if terms else np.zeros((npts, 3))
    report(progress, 1.0, "rendered")
    return RenderResult(direct, indirect, direct + indirect, terms, samples,
                        caster.rays_cast - rays_before, time.perf_counter() - t0,
                        mode, bounces, None if k is None else float(k), secondary_shadows)


class _GatherContext:
    """Shared state of the per-chunk gathers (run in worker threads)."""

    def __init__(self, scene, pts, nrm, eye, rd0, rs0, n0, bounces, samples, seed, vis, k, cancel):
        self.scene = scene
        self.caster = scene.caster
        self.pts, self.nrm, self.eye = pts, nrm, eye
        self.rd0, self.rs0, self.n0 = rd0, rs0, n0
        self.bounces, self.samples, self.seed = bounces, samples, int(seed)
        self.vis, self.k, self.cancel = vis, k, cancel
        self.abort = False

    def _check(self) -> None:
        if self.abort:
            raise Cancelled("cancelled")
        check(self.cancel)

    def _light_visibility(self, face, u, v, x, n):
        """Visibility of the light at secondary points, (N,) float."""
        if self.vis is not None:
            fv = self.vis[self.scene.faces[face]]
            return (1.0 - u - v) * fv[:, 0] + u * fv[:, 1] + v * fv[:, 2]
        to_light = self.scene.light_pos - x
        lit = np.einsum("ij,ij->i", n, to_light) > 0
        out = np.zeros(len(x))
        if lit.any():
            out[lit] = ~self.caster.occluded(x[lit], self.scene.light_pos, n[lit])
        return out

    def physical_chunk(self, ci: int, idx: np.ndarray):
        self._check()
        sc = self.scene
        S = self.samples
        M = len(idx)
        rng = np.random.default_rng([self.seed, 1, ci])
        # Stratified cosine-weighted directions: a Fibonacci rank-1 lattice,
        # rotated by a random shift per receiver (Cranley-Patterson).
        i = np.arange(S)
        base = np.stack([(i + 0.5) / S, np.mod(i * _GOLDEN, 1.0)], axis=1)
        uv = np.mod(base[None, :, :] + rng.random((M, 1, 2)), 1.0).reshape(-1, 2)
        recv = np.repeat(np.arange(M), S)
        p0 = self.pts[idx][recv]
        nr = self.nrm[idx][recv]
        wo = unit(self.eye[idx][recv] - p0)
        wi, throughput = _sample_brdf(nr, wo, self.rd0[idx][recv], self.rs0[idx][recv], self.n0[idx][recv],
                                      uv[:, 0], uv[:, 1])
        origin = self.caster.lift(p0, nr, wi)
        prev = p0
        out = [np.zeros((M, 3)) for _ in range(self.bounces)]
        for b in range(self.bounces):
            self._check()
            sel, f, u, v, x, n = next_surface_hits(self.caster, sc, origin, wi)
            if sel.size == 0:
                break
            rd, rs, ne = sc.material_rows(sc.face_material[f])
            light_vis = self._light_visibility(f, u, v, x, n)
            idir = _eq1(x, n, sc.light_pos, prev[sel], rd, rs, ne, sc.attenuation,
                        sc.model_rows(sc.face_material[f])) * light_vis[:, None]
            out[b] = _sum_by(recv[sel], throughput[sel] * idir, M) / S
            if b + 1 == self.bounces:
                break
            wo_x = -wi[sel]
            wi_new, w_new = _sample_brdf(n, wo_x, rd, rs, ne, *rng.random((2, sel.size)))
            throughput = throughput[sel] * w_new
            keep = throughput.any(axis=1)
            origin = self.caster.lift(x[keep], n[keep], wi_new[keep])
            prev, wi, recv, throughput = x[keep], wi_new[keep], recv[sel][keep], throughput[keep]
            if not keep.any():
                break
        return out

    def paper_chunk(self, ci: int, idx: np.ndarray):
        self._check()
        sc = self.scene
        S = self.samples
        M = len(idx)
        rng = np.random.default_rng([self.seed, 2, ci])
        emit = np.flatnonzero(sc.face_material >= 0)
        area = sc.face_area_mm2[emit]
        total_area = float(area.sum())
        cdf = np.cumsum(area) / total_area
        # Stratified over the area CDF: one sample per stratum of 1/S, jittered.
        strata = (np.arange(S)[None, :] + rng.random((M, S))) / S
        f = emit[np.minimum(np.searchsorted(cdf, strata.reshape(-1)), emit.size - 1)]
        r1, r2 = rng.random((2, M * S))
        su = np.sqrt(r1)
        u, v = su * (1.0 - r2), su * r2
        tri = sc.vertices_mm[sc.faces[f]]
        x = (1.0 - u - v)[:, None] * tri[:, 0] + u[:, None] * tri[:, 1] + v[:, None] * tri[:, 2]
        n = sc.shading_normals(f, u, v)
        recv = np.repeat(np.arange(M), S)
        p0 = self.pts[idx][recv]
        n0 = self.nrm[idx][recv]
        seg = x - p0
        dist = np.linalg.norm(seg, axis=1)
        w = seg / np.maximum(dist, 1e-12)[:, None]
        cos0 = np.einsum("ij,ij->i", n0, w)
        cosp = -np.einsum("ij,ij->i", n, w)
        ok = (cos0 > 0) & (np.einsum("ij,ij->i", sc.face_normals[f], w) < 0) & (dist > 3 * self.caster.epsilon_mm)
        sel = np.flatnonzero(ok)
        out = np.zeros((M, 3))
        if sel.size:
            origin = self.caster.lift(p0[sel], n0[sel], w[sel])
            target = self.caster.lift(x[sel], n[sel], -w[sel])
            blocked = self.caster.occluded(origin, target, None)
            sel = sel[~blocked]
        if sel.size:
            rd, rs, ne = sc.material_rows(sc.face_material[f[sel]])
            light_vis = self._light_visibility(f[sel], u[sel], v[sel], x[sel], n[sel])
            idir = _eq1(x[sel], n[sel], sc.light_pos, p0[sel], rd, rs, ne, sc.attenuation,
                        sc.model_rows(sc.face_material[f[sel]])) * light_vis[:, None]
            ri = recv[sel]
            wo = unit(self.eye[idx][ri] - p0[sel])
            cb0 = np.einsum("ij,ij->i", n0[sel], unit(w[sel] + wo))
            rcv = self.rd0[idx][ri] * cos0[sel, None] + self.rs0[idx][ri] * specular_lobe(cb0, self.n0[idx][ri])[:, None]
            if self.k is None:
                factor = np.maximum(cosp[sel], 0.0) / (np.pi * dist[sel] ** 2)
            else:
                factor = np.full(sel.size, float(self.k))
            contrib = (total_area / S) * factor[:, None] * rcv * idir
            out = _sum_by(ri, contrib, M)
        return [out]


# -- views -------------------------------------------------------------------
@dataclass
class PinholeCamera:
    """A pinhole digitizer camera.

    Pixel (u, v) (column, row; rows grow downwards) looks through its centre
    ``(u + 0.5, v + 0.5)``; the image's up direction is ``up`` projected
    perpendicular to the viewing direction.
    """

    eye_mm: np.ndarray
    look_at_mm: np.ndarray
    up: np.ndarray
    width_px: int
    height_px: int
    fov_y_deg: float

    def __post_init__(self) -> None:
        self.eye_mm = np.asarray(self.eye_mm, dtype=np.float64).reshape(3)
        self.look_at_mm = np.asarray(self.look_at_mm, dtype=np.float64).reshape(3)
        self.up = np.asarray(self.up, dtype=np.float64).reshape(3)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels."""
        return 0.5 * self.height_px / math.tan(math.radians(self.fov_y_deg) / 2.0)

    def directions(self) -> np.ndarray:
        """(H, W, 3) unit ray directions of the pixels."""
        fwd = unit(self.look_at_mm - self.eye_mm)
        right = unit(np.cross(fwd, self.up))
        if not np.all(np.isfinite(right)) or np.linalg.norm(right) < 0.5:
            raise GeometryError("the camera's up vector is parallel to its viewing direction")
        up = np.cross(right, fwd)
        f = self.focal_px
        uu = (np.arange(self.width_px) + 0.5 - 0.5 * self.width_px) / f
        vv = (np.arange(self.height_px) + 0.5 - 0.5 * self.height_px) / f
        d = fwd[None, None, :] + uu[None, :, None] * right[None, None, :] - vv[:, None, None] * up[None, None, :]
        return unit(d)


@dataclass
class ViewRender:
    """A rendered view.

    Attributes
    ----------
    total, direct, indirect : (H, W, 3) float64 linear images (0 where nothing is hit).
    bounce_images : list of (H, W, 3), one per order of interreflection.
    hit : (H, W) bool; face : (H, W) int (-1 = miss); t_mm : (H, W) distance along the ray.
    points_mm, normals : (H, W, 3) exact hit points and shading normals (NaN on a miss).
    result : the :class:`RenderResult` of the hit pixels.
    """

    total: np.ndarray
    direct: np.ndarray
    indirect: np.ndarray
    bounce_images: list
    hit: np.ndarray
    face: np.ndarray
    t_mm: np.ndarray
    points_mm: np.ndarray
    normals: np.ndarray
    result: RenderResult


def render_view(scene: RenderScene, camera: PinholeCamera, *, bounces: int = 1, samples: int = 32,
                mode: str = "physical", k: Optional[float] = None, seed: int = 0,
                secondary_shadows: str = "vertex", threads: Optional[int] = None,
                progress: Optional[ProgressFn] = None, cancel: Optional[CancelToken] = None,
                receiver_step: Optional[int] = None) -> ViewRender:
    """Render the camera's view of ``scene``: (H, W, 3) total, direct and indirect images.

    The camera's first hits are the shading points (their normals the
    interpolated vertex normals, flipped to face the camera where it sees a
    back face).  Other parameters as :func:`render_points`.

    ``receiver_step`` (physical mode, vertex shadows only) selects the fast
    path of :func:`render_progressive` in one pass: the interreflection is
    gathered with ``samples`` directions at every ``receiver_step``-th pixel
    and interpolated; None (the default) gathers at every pixel as above.
    """
    if receiver_step is not None:
        if mode != "physical" or secondary_shadows != "vertex":
            raise ReflectLabError("receiver_step needs mode physical with secondary_shadows vertex")
        t0 = time.perf_counter()
        samples = check_samples(samples)
        fv = _FastView(scene, camera, bounces, receiver_step, seed, threads, cancel)
        report(progress, 0.05, "direct light")
        fv.add_pass(int(samples), 0)
        total, direct, indirect, bimg = fv.images()
        h, w = camera.height_px, camera.width_px
        hit = fv.hits.hit
        res = RenderResult(direct.reshape(-1, 3)[hit], indirect.reshape(-1, 3)[hit], total.reshape(-1, 3)[hit],
                           [b.reshape(-1, 3)[hit] for b in bimg], int(samples),
                           scene.caster.rays_cast - fv.rays_before, time.perf_counter() - t0, mode, int(bounces),
                           None, secondary_shadows)
        report(progress, 1.0, "rendered")
        return ViewRender(total, direct, indirect, bimg, hit.reshape(h, w), fv.hits.face.reshape(h, w),
                          fv.hits.t.reshape(h, w), fv.hits.points.reshape(h, w, 3), fv.normals.reshape(h, w, 3),
                          res)
    h, w = camera.height_px, camera.width_px
    dirs = camera.directions().reshape(-1, 3)
    origins = np.broadcast_to(camera.eye_mm, dirs.shape)
    check(cancel)
    hits = scene.caster.first_hit(origins, dirs, cancel=cancel)
    report(progress, 0.02, "camera rays")
    sel = np.flatnonzero(hits.hit)
    normals = np.full((h * w, 3), np.nan)
    n = scene.shading_normals(hits.face[sel], hits.u[sel], hits.v[sel])
    back = np.einsum("ij,ij->i", n, dirs[sel]) > 0
    n[back] *= -1
    normals[sel] = n
    res = render_points(scene, hits.points[sel], n, scene.face_material[hits.face[sel]], camera.eye_mm,
                        bounces=bounces, samples=samples, mode=mode, k=k, seed=seed,
                        secondary_shadows=secondary_shadows, threads=threads,
                        progress=sub_progress(progress, 0.02, 1.0), cancel=cancel)
    res.rays_cast += h * w

    def image(values):
        img = np.zeros((h * w, 3))
        img[sel] = values
        return img.reshape(h, w, 3)

    return ViewRender(image(res.total), image(res.direct), image(res.indirect),
                      [image(t) for t in res.bounce_terms], hits.hit.reshape(h, w), hits.face.reshape(h, w),
                      hits.t.reshape(h, w), hits.points.reshape(h, w, 3), normals.reshape(h, w, 3), res)


# -- fast views: interreflection gathered on coarse receivers -------------------------
#
# The direct term of every pixel is eq. (1) exactly, as in render_view.  The
# diffuse interreflection is the receiver's Rd times G, the cosine-weighted mean
# of the radiance arriving at the receiver (the "unit white" gather), and G is
# smooth over a surface.  So G is gathered only at every ``step``-th pixel in
# both directions (plus the pixels that no such receiver can stand for) and
# interpolated bilinearly, each corner kept only if it lies on the same smooth
# surface as the pixel (normals within ~26 deg, the pixel within 0.25 x their
# distance of the corner's tangent plane).  Receivers gather with many more
# samples than a per-pixel render could afford, on a QMC rank-1 lattice, and
# secondary hits read the diffuse exitance from the face table (no shadow ray
# per hit).  A glossy receiver's specular part (Rs > 0) is view-dependent and
# not smooth: it is gathered per pixel with lobe sampling.

_NORMAL_COS_MIN = 0.9
_PLANE_RATIO_MAX = 0.25
_REFINE_FRACTION = 0.01
_REFINE_NOISE = 3.0
_NEAR_RATIO = 0.3


@dataclass
class ProgressiveFrame:
    """One refinement of :func:`render_progressive` (unpacks as ``total, direct, indirect, samples``).

    Attributes
    ----------
    total, direct, indirect : (H, W, 3) float64 linear images.
    samples : int, gather samples per receiver so far.
    bounce_images : list of (H, W, 3), one per order of interreflection.
    seconds : float, wall-clock time since the render started.
    rays_cast : int, rays traced so far.
    receivers : int, pixels at which the interreflection is gathered.
    step : int, the receiver spacing in pixels.
    final : bool, the last frame of the schedule.
    glossy_pixels : int, glossy pixels whose specular part is gathered per pixel (the others
        take the receivers' estimate, below 1 % of the pixel).
    """

    total: np.ndarray
    direct: np.ndarray
    indirect: np.ndarray
    samples: int
    bounce_images: list
    seconds: float
    rays_cast: int
    receivers: int
    step: int
    final: bool = False
    glossy_pixels: int = 0

    def __iter__(self):
        return iter((self.total, self.direct, self.indirect, self.samples))


def _corner_candidates(vv: np.ndarray, uu: np.ndarray, step: int, active: np.ndarray, points: np.ndarray,
                       normals: np.ndarray, width: int, eps_mm: float):
    """Corner pixels of each pixel's ``step`` cell and their bilinear x same-surface weights.

    Parameters: pixel rows/columns (P,), the step, flat (H*W,) active mask,
    flat (H*W, 3) points and normals, the image width.  Returns (cpix (P, 4)
    flat pixel indices, weights (P, 4), 0 for a corner off the image, off the
    surfaces or on another smooth surface than the pixel).
    """
    height = active.size // width
    cpix = np.zeros((vv.size, 4), dtype=np.int64)
    wts = np.zeros((vv.size, 4))
    pix = vv * width + uu
    if step == 1:
        cpix[:, 0] = pix
        wts[:, 0] = 1.0
        return cpix, wts
    v0, u0 = (vv // step) * step, (uu // step) * step
    # The last cell of a row or column may be cut by the image's border: its far corners
    # are then the last row / column, so that no pixel extrapolates from one side.
    v1, u1 = np.minimum(v0 + step, height - 1), np.minimum(u0 + step, width - 1)
    fy = np.where(v1 > v0, (vv - v0) / np.maximum(v1 - v0, 1), 0.0)
    fx = np.where(u1 > u0, (uu - u0) / np.maximum(u1 - u0, 1), 0.0)
    p, n = points[pix], normals[pix]
    for c, (dv, du) in enumerate(((0, 0), (0, step), (step, 0), (step, step))):
        cv, cu = (v1 if dv else v0), (u1 if du else u0)
        cp = cv * width + cu
        ok = active[cp].copy()
        pc, nc = points[cp], normals[cp]
        with np.errstate(invalid="ignore"):
            off = p - pc
            ok &= np.einsum("ij,ij->i", n, nc) > _NORMAL_COS_MIN
            ok &= np.abs(np.einsum("ij,ij->i", nc, off)) <= _PLANE_RATIO_MAX * np.sqrt(
                np.einsum("ij,ij->i", off, off)) + 4.0 * eps_mm
        wy = fy if dv else 1.0 - fy
        wx = fx if du else 1.0 - fx
        wts[:, c] = np.where(ok, wy * wx, 0.0)
        cpix[:, c] = cp
    return cpix, wts


def _box_directions(camera: PinholeCamera, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    """Unit ray directions of the pixels of rows r0:r1, columns c0:c1 (row-major), as ``directions()``."""
    fwd = unit(camera.look_at_mm - camera.eye_mm)
    right = unit(np.cross(fwd, camera.up))
    if not np.all(np.isfinite(right)) or np.linalg.norm(right) < 0.5:
        raise GeometryError("the camera's up vector is parallel to its viewing direction")
    up = np.cross(right, fwd)
    f = camera.focal_px
    uu = (np.arange(camera.width_px) + 0.5 - 0.5 * camera.width_px) / f
    vv = (np.arange(camera.height_px) + 0.5 - 0.5 * camera.height_px) / f
    uu, vv = uu[c0:c1], vv[r0:r1]
    d = fwd[None, None, :] + uu[None, :, None] * right[None, None, :] - vv[:, None, None] * up[None, None, :]
    return unit(d).reshape(-1, 3)


def _projected_box(vertices: np.ndarray, camera: PinholeCamera):
    """(row0, row1, col0, col1): pixel box holding the mesh's image (the whole image if it reaches behind)."""
    h, w = camera.height_px, camera.width_px
    fwd = unit(camera.look_at_mm - camera.eye_mm)
    right = unit(np.cross(fwd, camera.up))
    up = np.cross(right, fwd)
    rel = vertices - camera.eye_mm
    z = rel @ fwd
    if vertices.size == 0 or z.min() <= 1e-6 * max(1.0, float(np.abs(rel).max())):
        return 0, h, 0, w
    f = camera.focal_px
    col = f * (rel @ right) / z + 0.5 * w - 0.5        # pixel u's centre sits at u + 0.5
    row = -f * (rel @ up) / z + 0.5 * h - 0.5
    # Two pixels of margin for the rounding of float32 ray casting at the silhouettes.
    c0, c1 = int(np.floor(col.min())) - 2, int(np.ceil(col.max())) + 3
    r0, r1 = int(np.floor(row.min())) - 2, int(np.ceil(row.max())) + 3
    return max(0, r0), min(h, max(0, r1)), max(0, c0), min(w, max(0, c1))


class _UnitGather:
    """Cosine-weighted gather of incoming radiance at receivers (a unit white Lambertian receiver)."""

    def __init__(self, scene: RenderScene, bounces: int, threads: Optional[int], cancel):
        self.scene = scene
        self.caster = scene.caster
        self.bounces = bounces
        self.threads = threads
        self.cancel = cancel
        self.table = scene.face_exitance_table(cancel=cancel, threads=threads)
        self.glossy_face = (scene.material_rows(scene.face_material)[1] > 0).any(axis=1)
        self.any_glossy = bool(self.glossy_face.any())
        self.vis = scene.vertex_light_visibility()
        self.centre32 = self.caster.centre_mm.astype(np.float32)

    def _radiance(self, f, u, v, d, x, prev):
        """Radiance (K, 3) leaving hits (faces f, barycentrics u, v) back along -d towards prev."""
        row = self.table[f]
        w0 = 1.0 - u - v
        val = w0[:, None] * row[:, 3:6] + u[:, None] * row[:, 6:9] + v[:, None] * row[:, 9:12]
        back = np.einsum("ij,ij->i", row[:, 0:3], d) >= 0
        val[back] = 0.0
        if self.any_glossy:
            g = np.flatnonzero(self.glossy_face[f] & ~back)
            if g.size:
                sc = self.scene
                fg = f[g].astype(np.int64)
                ug, vg = u[g].astype(np.float64), v[g].astype(np.float64)
                n = sc.shading_normals(fg, ug, vg)
                _, rs, ne = sc.material_rows(sc.face_material[fg])
                fv = self.vis[sc.faces[fg]]
                lv = (1.0 - ug - vg) * fv[:, 0] + ug * fv[:, 1] + vg * fv[:, 2]
                lobe = _eq1(x[g], n, sc.light_pos, prev[g], np.zeros_like(rs), rs, ne, sc.attenuation,
                            sc.model_rows(sc.face_material[fg]))
                val[g] += (lobe * lv[:, None]).astype(np.float32)
        return val

    def gather(self, points: np.ndarray, normals: np.ndarray, samples: int, seed: int,
               pass_index: int):
        """Per order, the mean over ``samples`` cosine-weighted directions.

        Returns (means (M, bounces, 3), moments (M, 3): the mean and the mean
        square over the samples of the first order's channel-mean, for noise
        estimates, and the mean inverse hit distance, 1/mm).
        """
        m_all = len(points)
        out = np.zeros((m_all, self.bounces, 3))
        moments = np.zeros((m_all, 3))
        S = int(samples)
        i = np.arange(S)
        base1 = ((i + 0.5) / S).astype(np.float32)
        angle = 2.0 * np.pi * np.mod(i * _GOLDEN, 1.0)
        cos2, sin2 = np.cos(angle).astype(np.float32), np.sin(angle).astype(np.float32)
        per_chunk = max(1, CHUNK_RAYS // S)
        eps = self.caster.epsilon_mm
        centre = self.caster.centre_mm

        def chunk(a: int, b: int) -> None:
            m = b - a
            rng = np.random.default_rng([int(seed), 3, int(pass_index), a])
            shift = rng.random((m, 2))
            # Cranley-Patterson rotation of the lattice: u1 shifted mod 1, phi rotated.
            u1 = base1[None, :] + shift[:, :1].astype(np.float32)
            u1 -= (u1 >= 1.0)
            rot = 2.0 * np.pi * shift[:, 1]
            cr, sr = np.cos(rot).astype(np.float32)[:, None], np.sin(rot).astype(np.float32)[:, None]
            sin_t = np.sqrt(u1)
            cos_t = np.sqrt(np.maximum(1.0 - u1, 0.0))
            x = sin_t * (cos2[None, :] * cr - sin2[None, :] * sr)
            y = sin_t * (sin2[None, :] * cr + cos2[None, :] * sr)
            n64 = normals[a:b]
            t64, b64 = _frame(n64)
            n32, t32, b32 = n64.astype(np.float32), t64.astype(np.float32), b64.astype(np.float32)
            d = x[..., None] * t32[:, None, :]
            d += y[..., None] * b32[:, None, :]
            d += cos_t[..., None] * n32[:, None, :]
            d = d.reshape(-1, 3)
            org = (points[a:b] + eps * n64 - centre).astype(np.float32)
            o = np.repeat(org, S, axis=0)
            o += np.float32(eps) * d
            face, u, v, tf = self.caster.hit_f32(o, d)
            sel = np.flatnonzero(face >= 0)
            f = face[sel]
            xs = prev = None
            if self.any_glossy or self.bounces > 1:
                xs = (o[sel] + tf[sel, None] * d[sel]).astype(np.float64) + centre
                prev = np.repeat(points[a:b], S, axis=0)[sel]
            val = self._radiance(f, u[sel], v[sel], d[sel], xs, prev)
            # Sums per receiver over the hits (misses add nothing).
            rid = sel // S
            for c in range(3):
                out[a:b, 0, c] = np.bincount(rid, weights=val[:, c], minlength=m) / S
            ys = val.mean(axis=1, dtype=np.float64) if val.shape[0] else np.zeros(0)
            moments[a:b, 0] = np.bincount(rid, weights=ys, minlength=m) / S
            moments[a:b, 1] = np.bincount(rid, weights=ys * ys, minlength=m) / S
            # The mean inverse distance of the hits (misses: 0), for the receiver's harmonic
            # mean distance to what it sees (how fast its G can change along the surface).
            inv = 1.0 / np.maximum(tf[sel].astype(np.float64), 1e-6)
            moments[a:b, 2] = np.bincount(rid, weights=inv, minlength=m) / S
            if self.bounces > 1:
                self._continue(rng, sel, f, u[sel], v[sel], d[sel], xs, a, m, S, out)

        if m_all:
            self.caster.map_chunks(chunk, m_all, self.threads, self.cancel, None, "interreflection", per_chunk)
        return out, moments

    def _continue(self, rng, sel, f, u, v, d, x, a, m, S, out) -> None:
        """Orders 2.. : continue every path from its hit (path tracing, NEE from the face table).

        The continuation directions are stratified per receiver (:func:`_path_points`).
        """
        sc = self.scene
        front = self.table[f, 0:3]
        keep = (np.einsum("ij,ij->i", front, d) < 0) & (sc.face_material[f] >= 0)
        recv = (sel // S)[keep]
        sample = (sel % S)[keep]
        f, u, v, d, x = f[keep].astype(np.int64), u[keep].astype(np.float64), v[keep].astype(np.float64), \
            d[keep].astype(np.float64), x[keep]
        thr = np.ones((len(f), 3))
        for b in range(1, self.bounces):
            check(self.cancel)
            if len(f) == 0:
                return
            n = sc.shading_normals(f, u, v)
            rd, rs, ne = sc.material_rows(sc.face_material[f])
            wi, w = _sample_brdf(n, -d, rd, rs, ne, *_path_points(rng, recv, sample, m, b, self.bounces))
            thr = thr * w
            live = thr.any(axis=1)
            origin = self.caster.lift(x[live], n[live], wi[live])
            hits = self.caster.first_hit(origin, wi[live])
            ok = np.flatnonzero(hits.hit)
            prev = x[live][ok]
            f2 = hits.face[ok]
            val = self._radiance(f2, hits.u[ok].astype(np.float32), hits.v[ok].astype(np.float32),
                                 wi[live][ok].astype(np.float32), hits.points[ok], prev)
            r2 = recv[live][ok]
            contrib = thr[live][ok] * val
            out[a:a + m, b] += _sum_by(r2, contrib, m) / S
            keep = (np.einsum("ij,ij->i", sc.face_normals[f2], wi[live][ok]) < 0) & (sc.face_material[f2] >= 0)
            recv, f = r2[keep], f2[keep]
            sample = sample[live][ok][keep]
            u, v = hits.u[ok][keep], hits.v[ok][keep]
            d, x, thr = wi[live][ok][keep], hits.points[ok][keep], thr[live][ok][keep]


@functools.lru_cache(maxsize=8)
def _r_sequence(dims: int) -> np.ndarray:
    """The generator (dims,) of Roberts' R_d sequence: ``alpha_k = g^-(k+1)``, ``g^(d+1) = g + 1``.

    ``frac(i alpha + shift)`` is a low-discrepancy sequence in every dimension and every pair of
    dimensions for any number of points (the d = 1 case is the golden ratio's).
    """
    g = 2.0
    for _ in range(64):          # the fixed point iteration converges to double precision
        g = (1.0 + g) ** (1.0 / (dims + 1))
    return g ** -np.arange(1.0, dims + 1.0)


def _path_points(rng, recv: np.ndarray, sample: np.ndarray, m: int, order: int, orders: int):
    """(u1, u2) of the direction that continues each path into interreflection order ``order + 1``.

    The paths of the ``m`` receivers are their lattice samples (``sample`` is each path's index
    there, ``recv`` its receiver): the continuation of order k takes dimensions 2(k-1), 2(k-1)+1 of an R_d sequence
    (d = 2 x the continued orders) indexed by the sample, shifted by one random offset per
    receiver and order (Cranley-Patterson rotation: every point is uniform, the estimate stays
    unbiased).  Independent random numbers here left the higher orders with Monte Carlo noise
    ~1/sqrt(S) while the first order converges faster on its lattice: at 1024 samples they
    were four times the first order's noise at a receiver, and an interpolated cell of pixels
    shares its corners' noise.
    """
    alpha = _r_sequence(2 * max(orders - 1, 1))
    k = 2 * (order - 1)
    shift = rng.random((m, 2))
    i = sample.astype(np.float64) + 1.0
    u1 = np.mod(i * alpha[k] + shift[recv, 0], 1.0)
    u2 = np.mod(i * alpha[k + 1] + shift[recv, 1], 1.0)
    return u1, u2


@dataclass
class SurfaceGrid:
    """Surface points given per pixel (a scan's own surface) for :func:`render_progressive_points`.

    Attributes
    ----------
    points_mm : (H, W, 3) the points on the scene's mesh (NaN where there is none).
    normals : (H, W, 3) unit shading normals towards the eye (NaN where there is none).
    material_index : (H, W) int, index into the scene's materials (-1: renders black).
    eye_mm : (3,) the viewpoint.
    vertex_index : (H, W) int, optional: the scene vertex whose position and normal each pixel's
        point and normal are (-1: none), as a scan's grid mesh has one vertex per pixel.  Such a
        pixel's shadow ray is the vertex's (:meth:`RenderScene.vertex_light_visibility`, which the
        interreflection needs anyway), so the direct light casts no ray of its own there.
    """

    points_mm: np.ndarray
    normals: np.ndarray
    material_index: np.ndarray
    eye_mm: np.ndarray
    vertex_index: Optional[np.ndarray] = None


# Glossy receivers: the specular part of a pixel's indirect light is estimated from the
# coarse receivers (their own lobe, Rs = 1) and gathered per pixel only where it matters:
# where the estimate exceeds _GLOSSY_SHARE of the pixel's value, or where the corners of its
# cell disagree by more than _GLOSSY_SPREAD of it.  Elsewhere the interpolated estimate stands
# (an error of a fraction of a share below 1 %).
_GLOSSY_SHARE = 0.01
_GLOSSY_SPREAD = 0.005


class _FastView:
    """State of a coarse-receiver view render (surface pixels, exact direct light, receivers).

    Every pixel interpolates the unit gather G of the corners of its cell at
    its level (``step`` at first).  After every pass a pixel whose corners
    differ by more than ``_REFINE_FRACTION`` of its value -- and by more than
    ``_REFINE_NOISE`` times their noise, so that noise alone does not refine --
    moves to the next finer level (half the spacing, down to 1 = its own
    receiver), and the new receivers gather as many samples as the others.

    A pixel that lost corners of its cell (they lie on another surface, e.g.
    across the gap where two objects meet) would extrapolate G from the
    corners on its own side only, which agree with each other, so the
    disagreement test never fires there although G changes fastest next to
    the other surface.  Such pixels move one level finer per pass
    (``refine="step"``) or all the way (``refine="full"``), down to their own
    receiver at level 1.
    """

    def __init__(self, scene: RenderScene, camera: Optional[PinholeCamera], bounces: int, step: int, seed: int,
                 threads: Optional[int], cancel, adaptive: bool = True, surface: Optional[SurfaceGrid] = None,
                 first_step: Optional[int] = None):
        self.t0 = time.perf_counter()
        self.scene, self.camera = scene, camera
        self.bounces, self.step, self.seed, self.cancel = int(bounces), int(step), int(seed), cancel
        self.adaptive = bool(adaptive)
        if self.bounces < 0:
            raise ReflectLabError(f"bounces must be 0 or more, found {bounces}")
        if self.step < 1:
            raise ReflectLabError(f"the receiver step must be 1 pixel or more, found {step}")
        # The first pass may interpolate from a coarser spacing (a quick first look); the
        # refining passes start from ``step``.
        self.first_step = self.step if first_step is None else max(int(first_step), self.step)
        self.threads = threads if threads is not None else min(2, os.cpu_count() or 1)
        caster = scene.caster
        self.rays_before = caster.rays_cast
        if surface is None:
            h, w = camera.height_px, camera.width_px
            self.eye = camera.eye_mm
        else:
            h, w = np.asarray(surface.material_index).shape
            self.eye = np.asarray(surface.eye_mm, dtype=np.float64).reshape(3)
        self.h, self.w = h, w
        # The light's exitance table (vertex shadow rays) depends on the scene only: build it
        # in a worker thread while the camera rays and the direct light run here -- unless the
        # pixels are the mesh's vertices, whose shadow rays the direct light then shares (below).
        on_vertices = surface is not None and surface.vertex_index is not None
        table_job = None
        if self.bounces > 0 and scene._face_table is None and not on_vertices:
            pool = ThreadPoolExecutor(max_workers=1)
            table_job = pool.submit(scene.face_exitance_table, cancel, 1)
            pool.shutdown(wait=False)
        try:
            if surface is None:
                self._camera_hits(scene, camera, caster, cancel)
            else:
                self._given_surface(scene, surface)
            self._direct(scene, caster, cancel)
        finally:
            if table_job is not None:
                table_job.result()
        if self.bounces == 0:
            return
        if on_vertices:
            scene.face_exitance_table(cancel, self.threads)
        self._receivers()

    # -- surface pixels and their direct light ----------------------------------------
    def _camera_hits(self, scene, camera, caster, cancel) -> None:
        h, w = self.h, self.w
        check(cancel)
        # Camera rays only inside the image box of the projected mesh (misses elsewhere).
        r0, r1, c0, c1 = _projected_box(scene.vertices_mm, camera)
        cast = (np.arange(r0, r1)[:, None] * w + np.arange(c0, c1)[None, :]).reshape(-1)
        box_dirs = _box_directions(camera, r0, r1, c0, c1)
        part = caster.first_hit(np.broadcast_to(camera.eye_mm, (cast.size, 3)), box_dirs, cancel=cancel,
                                threads=self.threads)
        dirs = np.zeros((h * w, 3))
        dirs[cast] = box_dirs
        hits = Hits(np.zeros(h * w, dtype=bool), np.full(h * w, np.inf), np.full(h * w, -1, dtype=np.int64),
                    np.zeros(h * w), np.zeros(h * w), np.full((h * w, 3), np.nan))
        for name in ("hit", "t", "face", "u", "v", "points"):
            getattr(hits, name)[cast] = getattr(part, name)
        self.hits = hits
        self.vertex = None
        self.points = hits.points
        self.sel = np.flatnonzero(hits.hit)
        self.normals = np.full((h * w, 3), np.nan)
        self.mi = np.full(h * w, -1, dtype=np.int64)
        sel = self.sel

        def shade(a: int, b: int) -> None:
            # Shading normals (facing the camera) and materials of the hit pixels sel[a:b].
            px = sel[a:b]
            n = scene.shading_normals(hits.face[px], hits.u[px], hits.v[px])
            n[np.einsum("ij,ij->i", n, dirs[px]) > 0] *= -1
            self.normals[px] = n
            self.mi[px] = scene.face_material[hits.face[px]]

        caster.map_chunks(shade, sel.size, self.threads, cancel, None, "surface", chunk=16384)

    def _given_surface(self, scene, surface: SurfaceGrid) -> None:
        h, w = self.h, self.w
        pts = np.asarray(surface.points_mm, dtype=np.float64).reshape(h * w, 3)
        nrm = np.asarray(surface.normals, dtype=np.float64).reshape(h * w, 3)
        mi = np.asarray(surface.material_index, dtype=np.int64).reshape(h * w).copy()
        if mi.size and (mi.max() >= len(scene.materials) or mi.min() < -1):
            raise GeometryError("a pixel refers to a material that the render scene does not have")
        # Only the pixels with a finite point and normal are looked at further (a scan's surface
        # leaves most of the image empty).
        fin = np.flatnonzero(np.isfinite(pts).all(axis=1) & np.isfinite(nrm).all(axis=1))
        nf = nrm[fin]
        self.sel = fin[np.sqrt(np.einsum("ij,ij->i", nf, nf)) > 0.5]
        self.hits = None
        self.points = np.full((h * w, 3), np.nan)
        self.points[self.sel] = pts[self.sel]
        self.normals = np.full((h * w, 3), np.nan)
        self.normals[self.sel] = unit(nrm[self.sel])
        ok = np.zeros(h * w, dtype=bool)
        ok[self.sel] = True
        mi[~ok] = -1
        self.mi = mi
        self.vertex = None
        if surface.vertex_index is not None:
            self.vertex = np.asarray(surface.vertex_index, dtype=np.int64).reshape(h * w)
            if self.vertex.max(initial=-1) >= len(scene.vertices_mm):
                raise GeometryError("a pixel refers to a vertex that the render scene does not have")

    def _direct(self, scene, caster, cancel) -> None:
        sel, normals, points, mi = self.sel, self.normals, self.points, self.mi
        n_px = self.h * self.w
        rd0, rs0, n0 = scene.material_rows(mi)
        direct = np.zeros((n_px, 3))
        vertex = self.vertex
        vis = None
        if vertex is not None:
            vis = scene.vertex_light_visibility(cancel=cancel, threads=self.threads)

        def shade(a: int, b: int) -> None:
            # The exact direct light (eq. (1) + a shadow ray) of sel[a:b]; chunks run in
            # parallel (numpy and Embree release the GIL).
            px = sel[a:b]
            px = px[mi[px] >= 0]
            if px.size == 0:
                return
            d = _eq1(points[px], normals[px], scene.light_pos, self.eye, rd0[px], rs0[px], n0[px],
                     scene.attenuation, scene.model_rows(mi[px]))
            lit = np.flatnonzero((d[:, 0] != 0) | (d[:, 1] != 0) | (d[:, 2] != 0))
            if vis is not None:
                # A pixel on a vertex: the vertex's shadow ray (same point, normal and light).
                vx = vertex[px[lit]]
                on = vx >= 0
                d[lit[on][vis[vx[on]] == 0]] = 0.0
                lit = lit[~on]
            blocked = caster.occluded(points[px[lit]], scene.light_pos, normals[px[lit]])
            d[lit[blocked]] = 0.0
            direct[px] = d

        caster.map_chunks(shade, sel.size, self.threads, cancel, None, "direct light", chunk=16384)
        self.rd0, self.rs0, self.n0 = rd0, rs0, n0
        self.direct = direct
        self.samples_done = 0
        self.calls = 0

    def _receivers(self) -> None:
        h, w = self.h, self.w
        sel, mi, rd0, rs0 = self.sel, self.mi, self.rd0, self.rs0
        # Receivers may sit on any surface pixel with a material (G does not depend on Rd);
        # the diffuse pixels interpolate them.
        self.active = np.zeros(h * w, dtype=bool)
        self.active[sel] = mi[sel] >= 0
        self.pix = sel[(mi[sel] >= 0) & (rd0[sel] > 0).any(axis=1)]
        self.recv_id = np.full(h * w, -1, dtype=np.int64)
        self.recv_pix = np.zeros(0, dtype=np.int64)
        self.G = np.zeros((0, self.bounces, 3))
        self.mom = np.zeros((0, 3))
        # The specular estimate of every receiver (its own lobe, Rs = 1), per order.
        self.S = np.zeros((0, self.bounces, 3))
        self.S_samples = np.zeros(0, dtype=np.int64)
        self.corners = np.zeros((self.pix.size, 4), dtype=np.int64)
        self.weights = np.zeros((self.pix.size, 4))
        self.level = np.full(self.pix.size, self.first_step, dtype=np.int64)
        self.lost = np.zeros(self.pix.size, dtype=bool)
        self.slot = np.full(h * w, -1, dtype=np.int64)
        self.slot[self.pix] = np.arange(self.pix.size)
        self.glossy_pix = sel[(rs0[sel] > 0).any(axis=1) & (mi[sel] >= 0)]
        # Per-pixel specular gathers (only where the estimate says they matter).
        self.own = np.zeros(self.glossy_pix.size, dtype=bool)
        self.own_spec = np.zeros((self.bounces, self.glossy_pix.size, 3))
        self.own_samples = np.zeros(self.glossy_pix.size, dtype=np.int64)
        self.spec_est = np.zeros((self.bounces, self.glossy_pix.size, 3))
        self.glossy_rays = 0
        self.gatherer = _UnitGather(scene=self.scene, bounces=self.bounces, threads=self.threads,
                                    cancel=self.cancel)
        # On the first pass's coarser cells a pixel without a corner falls back to ``step``'s
        # cells (not to a receiver of its own, which the finer cells would not need).
        self._assign(np.arange(self.pix.size), self.first_step, fallback=self.step)

    # -- receivers -------------------------------------------------------------
    def _gather_new(self, new_pix: np.ndarray) -> None:
        """Make pixels receivers and gather them up to the current sample count."""
        if new_pix.size == 0:
            return
        base = self.recv_pix.size
        self.recv_id[new_pix] = base + np.arange(new_pix.size)
        self.recv_pix = np.concatenate([self.recv_pix, new_pix])
        g = np.zeros((new_pix.size, self.bounces, 3))
        mom = np.zeros((new_pix.size, 3))
        if self.samples_done:
            self.calls += 1
            g, mom = self.gatherer.gather(self.points[new_pix], self.normals[new_pix], self.samples_done,
                                          self.seed, 1_000_000 + self.calls)
        self.G = np.concatenate([self.G, g])
        self.mom = np.concatenate([self.mom, mom])
        self.S = np.concatenate([self.S, np.zeros((new_pix.size, self.bounces, 3))])
        self.S_samples = np.concatenate([self.S_samples, np.zeros(new_pix.size, dtype=np.int64)])

    def _assign(self, sub: np.ndarray, step: int, fallback: Optional[int] = None) -> None:
        """Interpolate pixels ``self.pix[sub]`` from the corners of their ``step`` cells.

        A pixel that no corner can stand for becomes its own receiver, or, given a finer
        ``fallback`` spacing, is interpolated from the cells of that spacing instead.
        """
        if sub.size == 0:
            return
        pix = self.pix[sub]
        cpix = np.zeros((pix.size, 4), dtype=np.int64)
        wts = np.zeros((pix.size, 4))

        def part(a: int, b: int) -> None:
            cpix[a:b], wts[a:b] = _corner_candidates(pix[a:b] // self.w, pix[a:b] % self.w, step, self.active,
                                                     self.points, self.normals, self.w,
                                                     self.scene.caster.epsilon_mm)

        self.scene.caster.map_chunks(part, pix.size, self.threads, self.cancel, None, "receivers", chunk=32768)
        total = wts.sum(axis=1)
        lone = total <= 1e-9
        if fallback is not None and fallback < step and lone.any():
            self._assign(sub[lone], fallback)
            keep = ~lone
            sub, pix, cpix, wts, total, lone = sub[keep], pix[keep], cpix[keep], wts[keep], total[keep], lone[keep]
        if lone.any():   # pixels no corner can stand for gather themselves
            cpix[lone] = pix[lone, None]
            wts[lone] = [1.0, 0.0, 0.0, 0.0]
        used = wts > 0
        need = np.unique(cpix[used])
        self._gather_new(need[self.recv_id[need] < 0])
        self.corners[sub] = np.where(used, self.recv_id[cpix], 0)
        self.weights[sub] = wts / wts.sum(axis=1, keepdims=True)
        self.level[sub] = np.where(lone, 1, step)
        # Bilinear weights sum to 1 over a full cell: less means corners on another surface.
        self.lost[sub] = ~lone & (total < 1.0 - 1e-6) & (step > 1)

    def _refine(self, mode: str) -> None:
        """Move pixels to finer levels: lost corners (``mode``: one level or all), corners that disagree."""
        if mode == "none":
            return
        edge = np.flatnonzero(self.level > 1)
        edge = edge[self.lost[edge] | self._near_other_surfaces(edge)]
        while edge.size:
            levels = self.level[edge]
            for lv in np.unique(levels):
                self._assign(edge[levels == lv], max(1, int(lv) // 2))
            if mode != "full":
                break
            edge = edge[self.level[edge] > 1]
            edge = edge[self.lost[edge] | self._near_other_surfaces(edge)]
        if self.adaptive:
            self._refine_disagreeing()

    def _near_other_surfaces(self, sub: np.ndarray) -> np.ndarray:
        """(len(sub),) bool: pixels farther from a corner than _NEAR_RATIO x its harmonic mean distance.

        G changes along a surface on the scale of the distance to what the
        receiver sees (Ward's irradiance-cache criterion): next to another
        surface (a crevice, the gap where two objects meet) it varies within a
        cell even where the corners agree.
        """
        if sub.size == 0:
            return np.zeros(0, dtype=bool)
        c, wt = self.corners[sub], self.weights[sub]
        used = wt > 0
        px = self.pix[sub]
        reach = np.zeros(sub.size)
        inv_r = np.zeros(sub.size)
        for k in range(4):
            d = np.linalg.norm(self.points[self.recv_pix[c[:, k]]] - self.points[px], axis=1)
            reach = np.maximum(reach, np.where(used[:, k], d, 0.0))
            inv_r = np.maximum(inv_r, np.where(used[:, k], self.mom[c[:, k], 2], 0.0))
        return reach * inv_r > _NEAR_RATIO

    def _refine_disagreeing(self) -> None:
        """Move the pixels whose corners disagree beyond their noise to finer levels."""
        # Within a pass the receivers' values do not change, so after the first round only
        # the pixels just moved to a finer level need a new look.
        candidates = np.flatnonzero(self.level > 1)
        while True:
            coarse = candidates[self.level[candidates] > 1]
            if coarse.size == 0:
                return
            y = self.G.sum(axis=1) @ np.full(3, 1.0 / 3.0)                   # (R,)
            n = max(self.samples_done, 1)
            sd = np.sqrt(np.maximum(self.mom[:, 1] - self.mom[:, 0] ** 2, 0.0) / n)
            c, wt = self.corners[coarse], self.weights[coarse]
            used = wt > 0
            yc = y[c]
            # Column-wise max / min / max over the 4 corners (short-axis reductions are slow).
            hi_c = np.where(used, yc, -np.inf)
            lo_c = np.where(used, yc, np.inf)
            sd_c = np.where(used, sd[c], 0.0)
            hi = np.maximum(np.maximum(hi_c[:, 0], hi_c[:, 1]), np.maximum(hi_c[:, 2], hi_c[:, 3]))
            lo = np.minimum(np.minimum(lo_c[:, 0], lo_c[:, 1]), np.minimum(lo_c[:, 2], lo_c[:, 3]))
            noise = np.maximum(np.maximum(sd_c[:, 0], sd_c[:, 1]), np.maximum(sd_c[:, 2], sd_c[:, 3]))
            px = self.pix[coarse]
            rd = self.rd0[px] @ np.full(3, 1.0 / 3.0)
            value = self.direct[px] @ np.full(3, 1.0 / 3.0) + rd * np.einsum("ij,ij->i", wt, yc)
            spread = rd * (hi - lo)
            bad = (spread > _REFINE_FRACTION * value) & ((hi - lo) > _REFINE_NOISE * noise)
            if not bad.any():
                return
            sub = coarse[bad]
            levels = self.level[sub]
            for lv in np.unique(levels):
                self._assign(sub[levels == lv], max(1, int(lv) // 2))
            candidates = sub

    # -- the specular part of glossy receivers --------------------------------------
    def _specular_gather(self, idx: np.ndarray, rs: np.ndarray, samples: int, seed: int):
        """Per order (bounces, len(idx), 3): the specular indirect light of pixels ``idx`` with ``rs``.

        Lobe sampling (the receiver's Rd set to zero, q = 0.9), path tracing for the further orders.
        """
        if idx.size == 0:
            return np.zeros((self.bounces, 0, 3))
        rays_before = self.scene.caster.rays_cast
        ctx = _GatherContext(self.scene, self.points, self.normals, np.broadcast_to(self.eye, self.normals.shape),
                             np.zeros_like(self.rd0), rs, self.n0, self.bounces, samples, seed,
                             self.gatherer.vis, None, self.cancel)
        per_chunk = max(1, CHUNK_RAYS // samples)
        chunks = [idx[s:s + per_chunk] for s in range(0, len(idx), per_chunk)]
        parts = [None] * len(chunks)

        def run(a: int, b: int) -> None:
            for ci in range(a, b):
                parts[ci] = ctx.physical_chunk(ci, chunks[ci])

        self.scene.caster.map_chunks(run, len(chunks), self.threads, self.cancel, None, "glossy", chunk=1)
        self.glossy_rays += self.scene.caster.rays_cast - rays_before
        return np.stack([np.concatenate([p[b] for p in parts]) for b in range(self.bounces)])

    def _glossy_pass(self, samples: int, pass_index: int, own: bool = True) -> None:
        """Estimate the specular part at the receivers, then gather it per pixel where it matters.

        ``own=False`` (a quick first frame) stops after the estimate: the pixels that need their
        own gather get it from the next pass on.
        """
        if self.glossy_pix.size == 0:
            return
        ones = np.ones_like(self.rs0)
        # 1. The receivers' own estimate with Rs = 1 (a quarter of the diffuse samples: lobe
        #    sampling needs far fewer), topped up to the same count for new receivers.
        gloss_recv = (self.rs0[self.recv_pix] > 0).any(axis=1)
        rsamp = max(4, samples // 4)
        todo = np.flatnonzero(gloss_recv)
        if todo.size:
            new = self._specular_gather(self.recv_pix[todo], ones, rsamp, self.seed * 7919 + 31 * pass_index + 1)
            cnt = self.S_samples[todo]
            tot = cnt + rsamp
            self.S[todo] = (self.S[todo] * cnt[:, None, None] + np.moveaxis(new, 0, 1) * rsamp) / tot[:, None, None]
            self.S_samples[todo] = tot
        # 2. Per glossy pixel: the interpolated estimate, and whether it may stand.
        gp = self.glossy_pix
        slot = self.slot[gp]
        interp = slot >= 0
        est = np.zeros((self.bounces, gp.size, 3))
        if interp.any():
            s = slot[interp]
            c, wt = self.corners[s], self.weights[s]
            rs_p = self.rs0[gp[interp]]
            for b in range(self.bounces):
                est[b, interp] = rs_p * np.einsum("pc,pck->pk", wt, self.S[:, b, :][c])
        self.spec_est = est
        if not own:
            return
        need = ~interp
        if interp.any():
            need[interp] = self._glossy_needs_own(gp[interp], s, est[:, interp])
        self.own |= need
        # 3. Per-pixel gathers where they matter.
        idx = np.flatnonzero(self.own)
        if idx.size:
            gs = max(2, samples // 16)
            new = self._specular_gather(gp[idx], self.rs0, gs, self.seed * 7919 + 31 * pass_index + 2)
            cnt = self.own_samples[idx]
            tot = cnt + gs
            self.own_spec[:, idx] = (self.own_spec[:, idx] * cnt[None, :, None] + new * gs) / tot[None, :, None]
            self.own_samples[idx] = tot

    def _glossy_needs_own(self, px: np.ndarray, s: np.ndarray, est: np.ndarray) -> np.ndarray:
        """(len(px),) bool: glossy pixels (slots ``s``, interpolated estimate ``est``) that need their own gather.

        Where the corners' lobes differ (or are not estimated yet), at level 1 (the pixel is its
        own receiver), where the estimate exceeds _GLOSSY_SHARE of the pixel's value or where the
        corners' estimates spread by more than _GLOSSY_SPREAD of it.
        """
        c, wt = self.corners[s], self.weights[s]
        used = wt > 0
        rcorner = self.recv_pix[c]
        same_lobe = np.all(~used | (self.n0[rcorner] == self.n0[px][:, None]), axis=1) \
            & np.all(~used | (self.S_samples[c] > 0), axis=1) & (self.level[s] > 1)
        ys = self.S.sum(axis=1) @ np.full(3, 1.0 / 3.0)
        yc = ys[c]
        hi = np.where(used, yc, -np.inf).max(axis=1)
        lo = np.where(used, yc, np.inf).min(axis=1)
        rsm = self.rs0[px].mean(axis=1)
        value = self.direct[px].mean(axis=1) + self.rd0[px].mean(axis=1) * np.einsum(
            "ij,ij->i", wt, (self.G.sum(axis=1) @ np.full(3, 1.0 / 3.0))[c])
        share = est.sum(axis=0).mean(axis=1)
        matters = (share > _GLOSSY_SHARE * value) | (rsm * (hi - lo) > _GLOSSY_SPREAD * value)
        return ~same_lobe | matters

    def add_pass(self, samples: int, pass_index: int, refine: str = "full") -> None:
        """Gather ``samples`` more directions at every receiver, merge them (sample-weighted), refine.

        ``refine``: ``"full"`` refines every pixel as far as it needs, ``"step"`` moves the
        pixels with lost corners one level per pass, ``"none"`` keeps the receivers and the
        glossy pixels take the receivers' specular estimate (a quick first frame).
        """
        if self.bounces == 0:
            return
        pts = self.points[self.recv_pix]
        nrm = self.normals[self.recv_pix]
        g, mom = self.gatherer.gather(pts, nrm, samples, self.seed, pass_index)
        tot = self.samples_done + samples
        self.G = (self.G * self.samples_done + g * samples) / tot
        self.mom = (self.mom * self.samples_done + mom * samples) / tot
        self.samples_done = tot
        if refine != "none":
            self._to_step()
        self._refine(refine)
        self._glossy_pass(samples, pass_index, own=refine != "none")

    def _to_step(self) -> None:
        """Move the pixels still on the first pass's coarser cells to cells of ``step``."""
        coarse = np.flatnonzero(self.level > self.step)
        if coarse.size:
            self._assign(coarse, self.step)

    def specular_terms(self) -> np.ndarray:
        """(bounces, glossy pixels, 3): per-pixel gathers where made, the receivers' estimate elsewhere."""
        return np.where(self.own[None, :, None], self.own_spec, self.spec_est)

    def images(self):
        """(total, direct, indirect, bounce_images) as (H, W, 3) arrays."""
        h, w = self.h, self.w
        terms = np.zeros((self.bounces, h * w, 3))
        if self.bounces and self.pix.size:
            for b in range(self.bounces):
                interp = np.einsum("pc,pck->pk", self.weights, self.G[:, b, :][self.corners])
                terms[b, self.pix] = self.rd0[self.pix] * interp
        if self.bounces and self.glossy_pix.size:
            terms[:, self.glossy_pix] += self.specular_terms()
        indirect = terms.sum(axis=0) if self.bounces else np.zeros((h * w, 3))
        shape = (h, w, 3)
        return ((self.direct + indirect).reshape(shape), self.direct.reshape(shape), indirect.reshape(shape),
                [t.reshape(shape) for t in terms])

    def frame(self, final: bool) -> ProgressiveFrame:
        total, direct, indirect, bimg = self.images()
        return ProgressiveFrame(total, direct, indirect, self.samples_done, bimg,
                                time.perf_counter() - self.t0, self.scene.caster.rays_cast - self.rays_before,
                                len(self.recv_pix) if self.bounces else 0, self.step, final,
                                int(self.own.sum()) if self.bounces else 0)


def _progressive(view: _FastView, samples: int, max_samples: int,
                 progress: Optional[ProgressFn]) -> Iterator[ProgressiveFrame]:
    """The frames of a progressive render of ``view`` (see :func:`render_progressive`)."""
    if view.bounces == 0:
        report(progress, 1.0, "rendered")
        yield view.frame(True)
        return
    k = 0
    add = samples
    while True:
        final = view.samples_done + add >= max_samples
        # The first frame keeps the coarse receivers (quick); the following frames refine
        # the pixels with lost corners one level each, the last one all the way.
        view.add_pass(add, k, "full" if final else ("none" if k == 0 else "step"))
        done = view.samples_done
        report(progress, min(1.0, done / max_samples), f"interreflection {done} samples")
        yield view.frame(final)
        if final:
            return
        add = min(done, max_samples - done)
        k += 1


def _check_schedule(samples: int, max_samples: int):
    samples = check_samples(samples)
    return samples, max(check_samples(max_samples, "max_samples"), samples)


def render_progressive(scene: RenderScene, camera: PinholeCamera, *, bounces: int = 1, samples: int = 64,
                       max_samples: int = 1024, step: int = 8, seed: int = 0,
                       threads: Optional[int] = None, progress: Optional[ProgressFn] = None,
                       cancel: Optional[CancelToken] = None,
                       first_step: Optional[int] = None) -> Iterator[ProgressiveFrame]:
    """Render a view progressively: a quick first frame, then refinements until ``max_samples``.

    The direct light is exact (eq. (1) with a shadow ray per pixel) in every
    frame.  The interreflection is gathered at every ``step``-th pixel (plus
    the pixels no such receiver can stand for) and interpolated with
    geometry-aware weights (see the comments above :class:`ProgressiveFrame`);
    the first frame uses ``samples`` directions per receiver and keeps the
    coarse receivers, every further frame doubles the total (fresh lattice
    rotations merged with the previous ones), so each frame has about half the
    noise variance of the one before, and refines: pixels whose corners
    disagree beyond their noise, and pixels next to another surface (lost
    corners: one level per frame, all the way in the last frame).  The
    specular part of glossy pixels is estimated at the receivers and gathered
    per pixel where it exceeds 1 % of the pixel (or its corners disagree), from the
    second frame on.

    Parameters
    ----------
    scene, camera : see :func:`render_view`.
    bounces : int >= 0, orders of interreflection.
    samples : int >= 1, directions per receiver in the first frame.
    max_samples : int, stop when the total reaches it.
    step : int >= 1, receiver spacing in pixels (1 = gather at every pixel).
    seed, threads : see :func:`render_points`.
    progress : called with the fraction of the schedule done after each frame.
    cancel : checked between ray chunks; raises :class:`Cancelled`.
    first_step : int, optional, the first frame's receiver spacing if coarser than ``step``
        (a quicker first look; the second frame interpolates from ``step`` on and reuses the
        first frame's receivers, which lie on that grid when ``first_step`` is a multiple).

    Yields
    ------
    ProgressiveFrame, unpackable as ``total, direct, indirect, samples_so_far``.
    """
    samples, max_samples = _check_schedule(samples, max_samples)
    view = _FastView(scene, camera, bounces, step, seed, threads, cancel, first_step=first_step)
    yield from _progressive(view, samples, max_samples, progress)


def render_progressive_points(scene: RenderScene, surface: SurfaceGrid, *, bounces: int = 1, samples: int = 64,
                              max_samples: int = 1024, step: int = 8, seed: int = 0,
                              threads: Optional[int] = None, progress: Optional[ProgressFn] = None,
                              cancel: Optional[CancelToken] = None,
                              first_step: Optional[int] = None) -> Iterator[ProgressiveFrame]:
    """:func:`render_progressive` of surface points given per pixel (a scan's own surface).

    The pixels of ``surface`` take the place of a camera's first hits: their
    points, normals and materials are given (a pixel without a point, a normal
    or a material renders black and is no receiver).  Everything else is as
    :func:`render_progressive`.
    """
    samples, max_samples = _check_schedule(samples, max_samples)
    view = _FastView(scene, None, bounces, step, seed, threads, cancel, surface=surface, first_step=first_step)
    yield from _progressive(view, samples, max_samples, progress)
