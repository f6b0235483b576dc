"""The virtual lab's scene files (``resources/scenes/*.json``).

A scene describes a measurement set-up: the digitizer (pose, intrinsics,
noise, image encoding), the point light, the render settings and the objects
with their true materials.  Coordinates are the digitizer's frame in mm
(the paper's: E = [0, 0, 20], looking along -z).

Schema (format ``"reflectlab.scene"``, version 1)::

    {
      "format": "reflectlab.scene", "version": 1,
      "base": "lab.json",                 # optional: deep-merged under this file
      "digitizer": {
        "viewpoint_mm": [x, y, z],        # required: E
        "look_at_mm": [x, y, z],          # required
        "up": [0, 1, 0],                  # image up direction (default +y)
        "width_px": 640, "height_px": 480, "fov_y_deg": 20.0,   # required
        "range_noise_mm": 0.05,           # Gaussian, along the ray (default 0)
        "intensity_noise": {"read_sigma": 0.002, "shot_factor": 2e-5},
                                          # linear units of full scale: variance =
                                          # read_sigma^2 + shot_factor * signal (default 0)
        "bits": 8,                        # 8 or 16
        "encoding": "linear",             # linear | srgb | gamma:G
        "saturation": 255,                # code at which the sensor clips (default: max code)
        "exposure": 2.0,                  # image = exposure * I (default 1)
        "seed": 0,                        # noise and Monte Carlo seed
        "device": {"model": "virtual digitizer", "serial_number": "VL-0001"},
        "camera": {...}                   # optional: the colour camera's response, white balance,
                                          # crosstalk, dark level (core/lab/camera_model.py); off by default
      },
      "light": {"position_mm": [...], "kq": [r,g,b], "kl": [r,g,b], "kc": [r,g,b]},   # all required
      "render": {"bounces": 3, "samples": 64},      # optional (these defaults)
      "objects": [                                  # required (may be empty in a base file)
        {"type": "cylinder", "name": "c1", "material": {"Rd": [...], "Rs": [...], "n": 100,
             # optional, default eq. (1) (core/surface/surface_models.py): a rough diffuse term and a GGX lobe
             "diffuse": {"model": "oren-nayar", "sigma_deg": 20},
             "specular": {"model": "ggx", "alpha": 0.2, "f0": 0.04}},
         "base_center_mm": [...], "axis": [...], "radius_mm": 20, "height_mm": 120,
         "caps": true, "segments": 720, "cell_mm": 4},
        {"type": "plate" | "box", "name": ..., "material": ..., "center_mm": [...],
         "size_mm": [width, height, thickness], "normal": [...], "up": [...],
         # or "rotation": 3x3 matrix whose columns are the box's local x, y, z axes
         "cell_mm": 4},
        {"type": "sphere", "name": ..., "material": ..., "center_mm": [...], "radius_mm": 50},
        {"type": "mesh", "name": ..., "material": ..., "path": "part.ply",   # relative to the scene file
         "transform": 4x4 matrix (default identity)},
        {"type": "chart", "chart": "colorchecker_classic", "center_mm": [...], "normal": [...], "up": [...]}
                                          # a colour chart: expands into its board and one box per patch
                                          # (core/method/color_chart.py), named "NAME/board", "NAME/01 dark skin", ...
      ]
    }

``"base"`` is a path relative to the file that names it; the base document is
deep-merged under the child (objects merge key by key, lists -- e.g.
``objects`` -- are replaced whole).  Chains are allowed, cycles are refused.

Tessellation is fine enough that the geometric error is negligible: cylinders
have 720 segments around (chord sagitta 1e-5 of the radius) and exact radial
normals, spheres have edges of at most ~1.5 mm and exact normals, boxes are
flat faces divided into ``cell_mm`` cells with their exact face normals.
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from ..errors import FormatError, LimitError
from .camera_model import CameraModel, camera_from_dict
from ..io.imageio import parse_encoding
from ..limits import MAX_PIXELS, MAX_SAMPLES, check_memory
from ..io.jsonio import read_document
from ..io.textio import read_bounded_bytes
from ..model.light_model import Attenuation, Light
from ..method.color_chart import DEFAULT_CHART, load_chart
from ..model.material import Material, material_from_dict
from ..render.render import PinholeCamera, RenderScene
from ..surface.surface_models import SurfaceModel, surface_model_from_dict

SCENE_FORMAT = "reflectlab.scene"
SCENE_VERSION = 1
OBJECT_TYPES = ("cylinder", "plate", "box", "sphere", "mesh")
PathLike = Union[str, os.PathLike]


# -- the scene's parts -------------------------------------------------------
@dataclass
class Digitizer:
    """The virtual digitizer: pose, intrinsics, noise and image encoding."""

    viewpoint_mm: np.ndarray
    look_at_mm: np.ndarray
    up: np.ndarray
    width_px: int
    height_px: int
    fov_y_deg: float
    range_noise_mm: float = 0.0
    read_sigma: float = 0.0
    shot_factor: float = 0.0
    bits: int = 8
    encoding: str = "linear"
    saturation_level: int = 255
    exposure: float = 1.0
    seed: int = 0
    device_model: str = "virtual digitizer"
    serial_number: str = ""
    camera_model: Optional[CameraModel] = None

    @property
    def max_code(self) -> int:
        return 255 if self.bits == 8 else 65535

    def camera(self) -> PinholeCamera:
        """The digitizer's pinhole camera."""
        return PinholeCamera(self.viewpoint_mm, self.look_at_mm, self.up, self.width_px, self.height_px,
                             self.fov_y_deg)

    def to_dict(self) -> dict:
        return {
            "viewpoint_mm": self.viewpoint_mm.tolist(), "look_at_mm": self.look_at_mm.tolist(),
            "up": self.up.tolist(), "width_px": self.width_px, "height_px": self.height_px,
            "fov_y_deg": self.fov_y_deg, "range_noise_mm": self.range_noise_mm,
            "intensity_noise": {"read_sigma": self.read_sigma, "shot_factor": self.shot_factor},
            "bits": self.bits, "encoding": self.encoding, "saturation": self.saturation_level,
            "exposure": self.exposure, "seed": self.seed,
            "device": {"model": self.device_model, "serial_number": self.serial_number},
            **({"camera": self.camera_model.to_dict()} if self.camera_model is not None else {}),
        }


@dataclass
class SceneObject:
    """One object of the scene and its true material.

    Attributes
    ----------
    name, kind : str (kind is one of :data:`OBJECT_TYPES`)
    material : Material
    vertices_mm, faces, normals : its tessellation (exact per-vertex normals).
    params : dict, the object's entry of the scene file.
    """

    name: str
    kind: str
    material: Material
    vertices_mm: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    params: dict = field(default_factory=dict)
    surface_model: SurfaceModel = field(default_factory=SurfaceModel)


@dataclass
class Scene:
    """A loaded scene file (bases merged, every field checked).

    Attributes
    ----------
    path : Path of the scene file.
    digitizer : Digitizer
    light : Light (with attenuation)
    bounces, samples : int, render settings.
    objects : list of SceneObject
    document : dict, the merged JSON document.
    """

    path: Path
    digitizer: Digitizer
    light: Light
    bounces: int
    samples: int
    objects: list
    document: dict

    @property
    def name(self) -> str:
        return self.path.stem

    def object_names(self) -> list:
        return [o.name for o in self.objects]

    def mesh(self):
        """(vertices, faces, normals, face_object) of all objects together."""
        verts, faces, norms, owner = [], [], [], []
        offset = 0
        for i, obj in enumerate(self.objects):
            verts.append(obj.vertices_mm)
            norms.append(obj.normals)
            faces.append(obj.faces + offset)
            owner.append(np.full(len(obj.faces), i, dtype=np.int64))
            offset += len(obj.vertices_mm)
        if not verts:
            raise FormatError(f"scene {self.path} has no objects: add at least one to 'objects'")
        return np.vstack(verts), np.vstack(faces), np.vstack(norms), np.concatenate(owner)

    def render_scene(self, epsilon_mm: Optional[float] = None):
        """The :class:`RenderScene` of the whole scene and the object index of each face."""
        v, f, n, owner = self.mesh()
        models = [o.surface_model for o in self.objects]
        rs = RenderScene(v, f, n, owner, [o.material for o in self.objects], self.light.position_mm,
                         self.light.attenuation, epsilon_mm,
                         None if all(m.is_eq1 for m in models) else models)
        return rs, owner


# -- loading -------------------------------------------------------------------
def _deep_merge(base: Any, child: Any) -> Any:
    if isinstance(base, dict) and isinstance(child, dict):
        out = dict(base)
        for k, v in child.items():
            out[k] = _deep_merge(base[k], v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(child)


def _load_chain(path: Path, seen: tuple) -> tuple[dict, dict]:
    """The merged document of ``path`` and, per top-level key, the file that set it last."""
    doc = read_document(path, SCENE_FORMAT, SCENE_VERSION, "scene file")
    sources = {k: path for k in doc}
    base = doc.get("base")
    if base is None:
        return doc, sources
    if not isinstance(base, str) or not base:
        raise FormatError(f"{path}: 'base' must be the relative path of another scene file, found {base!r}")
    base_path = (path.parent / base).resolve()
    if base_path in seen:
        raise FormatError(f"{path}: 'base' {base!r} makes a cycle of scene files ({base_path} again)")
    if not base_path.is_file():
        raise FormatError(f"{path}: 'base' {base!r} does not exist (looked for {base_path})")
    base_doc, base_sources = _load_chain(base_path, seen + (base_path,))
    child = {k: v for k, v in doc.items() if k != "base"}
    merged = _deep_merge(base_doc, child)
    merged.pop("base", None)
    base_sources.update({k: path for k in child})
    return merged, base_sources


class _Fields:
    """Typed access to one JSON object with messages naming the field and file."""

    def __init__(self, obj: Any, where: str, file: Path) -> None:
        if not isinstance(obj, dict):
            raise FormatError(f"{file}: {where} must be a JSON object, found {type(obj).__name__}")
        self.obj, self.where, self.file = obj, where, file

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def has(self, key: str) -> bool:
        return key in self.obj

    def raw(self, key: str, default: Any = ..., ) -> Any:
        if key not in self.obj:
            if default is ...:
                raise FormatError(f"{self.file}: the required field {self._name(key)!r} is missing")
            return default
        return self.obj[key]

    def vector(self, key: str, length: int = 3, default: Any = ..., nonzero: bool = False) -> np.ndarray:
        value = self.raw(key, default)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != (length,) or not np.all(np.isfinite(arr)):
            raise FormatError(f"{self.file}: {self._name(key)} must be a list of {length} finite numbers, "
                              f"found {value!r}")
        if nonzero and not np.linalg.norm(arr) > 0:
            raise FormatError(f"{self.file}: {self._name(key)} must be a non-zero direction, found {value!r}")
        return arr

    def matrix(self, key: str, shape: tuple, default: Any = ...) -> np.ndarray:
        value = self.raw(key, default)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != shape or not np.all(np.isfinite(arr)):
            raise FormatError(f"{self.file}: {self._name(key)} must be a {shape[0]}x{shape[1]} matrix "
                              f"(list of rows) of finite numbers, found {value!r}")
        return arr

    def number(self, key: str, default: Any = ..., lo: float = -math.inf, hi: float = math.inf,
               lo_open: bool = False, what: str = "a number") -> float:
        value = self.raw(key, default)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if ok:
            ok = (value > lo if lo_open else value >= lo) and value <= hi
        if not ok:
            raise FormatError(f"{self.file}: {self._name(key)} must be {what}, found {value!r}")
        return float(value)

    def integer(self, key: str, default: Any = ..., lo: int = 0, hi: int = 2 ** 31, what: str = "") -> int:
        value = self.raw(key, default)
        if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
            raise FormatError(f"{self.file}: {self._name(key)} must be {what or f'an integer in {lo}..{hi}'}, "
                              f"found {value!r}")
        return int(value)

    def string(self, key: str, default: Any = ...) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise FormatError(f"{self.file}: {self._name(key)} must be a string, found {value!r}")
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise FormatError(f"{self.file}: {self._name(key)} must be true or false, found {value!r}")
        return value

    def sub(self, key: str, default: Any = ...) -> "_Fields":
        return _Fields(self.raw(key, default), self._name(key), self.file)


def load_scene(path: PathLike, overrides: Optional[dict] = None) -> Scene:
    """Read a scene file, merge its bases and ``overrides``, check and tessellate it.

    Parameters
    ----------
    path : path-like
        The scene file.
    overrides : dict, optional
        Deep-merged over the file (e.g. ``{"digitizer": {"width_px": 80, "height_px": 60}}``
        for a small test render).

    Raises
    ------
    FormatError
        For a missing or malformed file or field, naming the field and the file.
    """
    path = Path(path).resolve()
    doc, sources = _load_chain(path, (path,))
    if overrides:
        doc = _deep_merge(doc, overrides)
        for k in overrides:
            sources[k] = Path(f"{path} (with overrides)")
    def src(key: str) -> Path:
        if key not in doc:
            raise FormatError(f"{path}: the required section {key!r} is missing (in the file and its bases)")
        return sources.get(key, path)

    dg_file = src("digitizer")
    dg = _Fields(doc["digitizer"], "digitizer", dg_file)
    bits = dg.integer("bits", 8, 8, 16)
    if bits not in (8, 16):
        raise FormatError(f"{dg.file}: digitizer.bits must be 8 or 16, found {bits}")
    max_code = 255 if bits == 8 else 65535
    try:
        encoding = parse_encoding(dg.string("encoding", "linear"))
    except FormatError as exc:
        raise FormatError(f"{dg.file}: digitizer.encoding: {exc}") from None
    noise = dg.sub("intensity_noise", {})
    device = dg.sub("device", {})
    up = dg.vector("up", default=[0.0, 1.0, 0.0], nonzero=True)
    digitizer = Digitizer(
        viewpoint_mm=dg.vector("viewpoint_mm"),
        look_at_mm=dg.vector("look_at_mm"),
        up=up,
        width_px=dg.integer("width_px", lo=2, hi=20000, what="an integer number of pixels (2..20000)"),
        height_px=dg.integer("height_px", lo=2, hi=20000, what="an integer number of pixels (2..20000)"),
        fov_y_deg=dg.number("fov_y_deg", lo=0.0, hi=170.0, lo_open=True, what="an angle in (0, 170] degrees"),
        range_noise_mm=dg.number("range_noise_mm", 0.0, lo=0.0, hi=100.0, what="a non-negative number (mm)"),
        read_sigma=noise.number("read_sigma", 0.0, lo=0.0, hi=1.0, what="a number in 0..1 (of full scale)"),
        shot_factor=noise.number("shot_factor", 0.0, lo=0.0, hi=1.0, what="a number in 0..1"),
        bits=bits,
        encoding=encoding,
        saturation_level=dg.integer("saturation", max_code, 1, max_code,
                                    what=f"a code in 1..{max_code} for a {bits}-bit image"),
        exposure=dg.number("exposure", 1.0, lo=0.0, lo_open=True, what="a positive number"),
        seed=dg.integer("seed", 0, 0, 2 ** 63 - 1, what="a non-negative integer"),
        device_model=device.string("model", "virtual digitizer"),
        serial_number=device.string("serial_number", ""),
    )
    if dg.raw("camera", None) is not None:
        try:
            digitizer.camera_model = camera_from_dict(dg.raw("camera"))
        except FormatError as exc:
            raise FormatError(f"{dg.file}: {exc}") from None
    if digitizer.width_px * digitizer.height_px > MAX_PIXELS:
        raise LimitError(f"{dg.file}: digitizer.width_px x height_px = {digitizer.width_px}x{digitizer.height_px} "
                         f"pixels, more than the limit of {MAX_PIXELS}")
    check_memory(digitizer.width_px * digitizer.height_px * RENDER_BYTES_PER_PIXEL,
                 f"a {digitizer.width_px}x{digitizer.height_px} render", str(dg.file),
                 "use fewer pixels (digitizer.width_px, height_px)")
    fwd = digitizer.look_at_mm - digitizer.viewpoint_mm
    if not np.linalg.norm(fwd) > 0:
        raise FormatError(f"{dg.file}: digitizer.look_at_mm must differ from digitizer.viewpoint_mm")
    if np.linalg.norm(np.cross(fwd / np.linalg.norm(fwd), up / np.linalg.norm(up))) < 1e-6:
        raise FormatError(f"{dg.file}: digitizer.up is parallel to the viewing direction; choose another up")

    lt_file = src("light")
    lt = _Fields(doc["light"], "light", lt_file)
    att = Attenuation(*(lt.vector(k) for k in ("kq", "kl", "kc")))
    if np.any(att.kq < 0) or np.any(att.kl < 0) or np.any(att.kc < 0) or np.any(att.inverse(0.0) <= 0):
        raise FormatError(f"{lt.file}: light.kq, kl, kc must be non-negative with kc > 0 "
                          "(L(r) must be finite and positive)")
    light = Light(lt.vector("position_mm"), None, att, {"source": "virtual lab scene", "scene": str(path)})

    rn = _Fields(doc.get("render", {}), "render", sources.get("render", path))
    bounces = rn.integer("bounces", 3, 0, 64)
    samples = rn.integer("samples", 64, 1, MAX_SAMPLES)

    objs_raw = doc.get("objects")
    if objs_raw is None:
        raise FormatError(f"{path}: the required section 'objects' is missing (a list of objects)")
    obj_file = src("objects")
    if not isinstance(objs_raw, list):
        raise FormatError(f"{obj_file}: 'objects' must be a list, found {type(objs_raw).__name__}")
    objects = []
    names = set()
    budget = [MAX_SCENE_TRIANGLES]
    for i, raw in enumerate(objs_raw):
        if isinstance(raw, dict) and raw.get("type") == "chart":
            # a colour chart: its board and one box per patch
            parts = chart_scene_objects(raw, f"objects[{i}] (chart)", obj_file)
        else:
            parts = [raw]
        for part in parts:
            obj = _parse_object(part, i, obj_file, budget)
            if obj.name in names:
                raise FormatError(f"{obj_file}: objects[{i}] repeats the name {obj.name!r}; names must be unique")
            names.add(obj.name)
            objects.append(obj)
    return Scene(path, digitizer, light, bounces, samples, objects, doc)


#: Most triangles a scene may tessellate into (all objects together).
MAX_SCENE_TRIANGLES = 8_000_000
#: Bytes per triangle of the render scene (vertices, faces, normals, the ray tracer's BVH).
TRIANGLE_BYTES = 256
#: Bytes per pixel of a render (rays, hits, per-bounce terms, images).
RENDER_BYTES_PER_PIXEL = 512


def _charge_triangles(budget: list, count: float, where: str, file: Path) -> None:
    # Checked on the count the fields imply, before any vertex is allocated.
    if not count <= budget[0]:
        raise LimitError(f"{file}: {where} would tessellate into {count:.3g} triangles; the scene may have at "
                         f"most {MAX_SCENE_TRIANGLES} in all: use a larger cell_mm or fewer segments")
    check_memory((MAX_SCENE_TRIANGLES - budget[0] + count) * TRIANGLE_BYTES, f"{where}'s {count:.3g} triangles",
                 str(file), "use a larger cell_mm or fewer segments")
    budget[0] -= count


def _parse_object(raw: Any, i: int, file: Path, budget: Optional[list] = None) -> SceneObject:
    budget = [MAX_SCENE_TRIANGLES] if budget is None else budget
    where = f"objects[{i}]"
    fo = _Fields(raw, where, file)
    name = fo.string("name", f"object{i + 1}")
    fo.where = f"objects[{i}] ({name!r})"
    kind = fo.string("type")
    if kind not in OBJECT_TYPES:
        raise FormatError(f"{file}: {fo.where}.type {kind!r} is not a known object type; "
                          f"use one of {', '.join(OBJECT_TYPES)}")
    mat_raw = fo.raw("material")
    if not isinstance(mat_raw, dict):
        raise FormatError(f"{file}: {fo.where}.material must be an object with Rd, Rs and n")
    material = material_from_dict(mat_raw, f"{file}: {fo.where}.material")
    material.name = name
    model = surface_model_from_dict(mat_raw, f"{file}: {fo.where}.material")
    if kind == "cylinder":
        centre, axis = fo.vector("base_center_mm"), fo.vector("axis", nonzero=True)
        radius = fo.number("radius_mm", lo=0.0, lo_open=True, what="a positive number (mm)")
        height = fo.number("height_mm", lo=0.0, lo_open=True, what="a positive number (mm)")
        caps = fo.boolean("caps", True)
        segments = fo.integer("segments", 720, 16, 100000)
        cell = fo.number("cell_mm", 4.0, lo=0.0, lo_open=True, what="a positive number (mm)")
        rings = max(1.0, math.ceil(height / cell))
        cap_rings = max(1.0, math.ceil(radius / cell)) if caps else 0.0
        _charge_triangles(budget, 2 * segments * (rings + 2 * cap_rings), fo.where, file)
        v, f, n = tessellate_cylinder(centre, axis, radius, height, caps=caps, segments=segments, cell_mm=cell)
    elif kind in ("plate", "box"):
        size = fo.vector("size_mm")
        if np.any(size <= 0):
            raise FormatError(f"{file}: {fo.where}.size_mm must be three positive lengths, found {size.tolist()}")
        if fo.has("rotation"):
            rot = fo.matrix("rotation", (3, 3))
            if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
                raise FormatError(f"{file}: {fo.where}.rotation must be a rotation matrix (orthonormal, det +1)")
        else:
            rot = rotation_from_normal(fo.vector("normal", default=[0.0, 0.0, 1.0], nonzero=True),
                                       fo.vector("up", default=[0.0, 1.0, 0.0], nonzero=True))
        cell = fo.number("cell_mm", 4.0, lo=0.0, lo_open=True, what="a positive number (mm)")
        cells = [max(1.0, math.ceil(x / cell)) for x in size]
        _charge_triangles(budget, 4 * (cells[0] * cells[1] + cells[1] * cells[2] + cells[0] * cells[2]),
                          fo.where, file)
        v, f, n = tessellate_box(fo.vector("center_mm"), size, rot, cell_mm=cell)
    elif kind == "sphere":
        v, f, n = tessellate_sphere(fo.vector("center_mm"),
                                    fo.number("radius_mm", lo=0.0, lo_open=True, what="a positive number (mm)"))
    else:
        rel = fo.string("path")
        mesh_path = (file.parent / rel)
        transform = fo.matrix("transform", (4, 4), default=np.eye(4).tolist())
        v, f, n = load_mesh_file(mesh_path, transform, f"{file}: {fo.where}.path")
        _charge_triangles(budget, len(f), fo.where, file)
    return SceneObject(name, kind, material, v, f, n, dict(raw), model)


# -- tessellation ----------------------------------------------------------------
def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _perpendicular_frame(axis: np.ndarray):
    a = _unit(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(a, helper))
    e2 = np.cross(a, e1)
    return a, e1, e2


def rotation_from_normal(normal, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Rotation whose columns are local x, y, z with z = ``normal`` and y as close to ``up`` as possible."""
    z = _unit(normal)
    up = np.asarray(up, dtype=np.float64)
    y = up - np.dot(up, z) * z
    if np.linalg.norm(y) < 1e-6:
        alt = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
        y = alt - np.dot(alt, z) * z
    y = _unit(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _grid_quads(rows: int, cols: int, offset: int, wrap: bool = False) -> np.ndarray:
    """Triangles of a (rows+1) x (cols(+1)) vertex grid; counter-clockwise in (col, row)."""
    ncol_v = cols if wrap else cols + 1
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    a = r * ncol_v + c
    b = r * ncol_v + (c + 1) % ncol_v if wrap else a + 1
    d = a + ncol_v
    e = b + ncol_v
    tris = np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, d], -1).reshape(-1, 3)])
    return tris + offset


def tessellate_cylinder(base_center_mm, axis, radius_mm: float, height_mm: float, caps: bool = True,
                        segments: int = 720, cell_mm: float = 4.0):
    """Vertices, faces and exact normals of a cylinder (side and optional caps).

    The side is divided into ``segments`` around and rings every ``cell_mm``
    along the axis; caps into concentric rings every ``cell_mm``.
    """
    c0 = np.asarray(base_center_mm, dtype=np.float64)
    a, e1, e2 = _perpendicular_frame(axis)
    th = 2.0 * np.pi * np.arange(segments) / segments
    radial = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2          # (S, 3)
    rings = max(1, int(math.ceil(height_mm / cell_mm)))
    hs = np.linspace(0.0, height_mm, rings + 1)
    side_v = (c0 + hs[:, None, None] * a + radius_mm * radial[None]).reshape(-1, 3)
    side_n = np.broadcast_to(radial[None], (rings + 1, segments, 3)).reshape(-1, 3)
    verts, norms = [side_v], [side_n]
    faces = [_grid_quads(rings, segments, 0, wrap=True)]
    offset = len(side_v)
    if caps:
        nr = max(1, int(math.ceil(radius_mm / cell_mm)))
        rs = np.linspace(0.0, radius_mm, nr + 1)[1:]
        for h, sign in ((0.0, -1.0), (height_mm, 1.0)):
            centre = c0 + h * a
            ring_v = (centre + rs[:, None, None] * radial[None]).reshape(-1, 3)
            cap_v = np.vstack([centre[None], ring_v])
            cap_n = np.broadcast_to(sign * a, cap_v.shape)
            j = np.arange(segments)
            fan = np.stack([np.zeros(segments, np.int64), 1 + j, 1 + (j + 1) % segments], 1)
            tris = [fan]
            if nr > 1:
                tris.append(_grid_quads(nr - 1, segments, 1, wrap=True))
            cap_f = np.vstack(tris)
            if sign < 0:
                cap_f = cap_f[:, ::-1]
            verts.append(cap_v)
            norms.append(cap_n)
            faces.append(cap_f + offset)
            offset += len(cap_v)
    return np.vstack(verts), np.vstack(faces).astype(np.int64), np.ascontiguousarray(np.vstack(norms))


def tessellate_box(center_mm, size_mm, rotation: np.ndarray, cell_mm: float = 4.0):
    """Vertices, faces and exact face normals of a box; each face a grid of ``cell_mm`` cells."""
    c = np.asarray(center_mm, dtype=np.float64)
    size = np.asarray(size_mm, dtype=np.float64)
    R = np.asarray(rotation, dtype=np.float64)
    verts, faces, norms = [], [], []
    offset = 0
    for axis in range(3):
        for sign in (-1.0, 1.0):
            i, j = [k for k in range(3) if k != axis]
            nu = max(1, int(math.ceil(size[i] / cell_mm)))
            nv = max(1, int(math.ceil(size[j] / cell_mm)))
            su = np.linspace(-0.5, 0.5, nu + 1) * size[i]
            sv = np.linspace(-0.5, 0.5, nv + 1) * size[j]
            gv, gu = np.meshgrid(sv, su, indexing="ij")
            local = np.zeros((nv + 1, nu + 1, 3))
            local[..., i] = gu
            local[..., j] = gv
            local[..., axis] = sign * 0.5 * size[axis]
            world = c + local.reshape(-1, 3) @ R.T
            normal = sign * R[:, axis]
            f = _grid_quads(nv, nu, 0)
            # Wind counter-clockwise seen from outside.
            tri = world[f]
            if np.dot(np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0]), normal) < 0:
                f = f[:, ::-1]
            verts.append(world)
            norms.append(np.broadcast_to(normal, world.shape))
            faces.append(f + offset)
            offset += len(world)
    return np.vstack(verts), np.vstack(faces).astype(np.int64), np.ascontiguousarray(np.vstack(norms))


def tessellate_sphere(center_mm, radius_mm: float, max_edge_mm: float = 1.5):
    """Vertices, faces and exact normals of a sphere (an icosphere with edges <= ~max_edge_mm)."""
    import trimesh

    levels = int(np.clip(math.ceil(math.log2(max(1.05 * radius_mm / max_edge_mm, 1.0))), 2, 7))
    ico = trimesh.creation.icosphere(subdivisions=levels, radius=1.0)
    n = ico.vertices / np.linalg.norm(ico.vertices, axis=1, keepdims=True)
    return np.asarray(center_mm, float) + radius_mm * n, np.asarray(ico.faces, np.int64), n


def load_mesh_file(path: Path, transform: np.ndarray, what: str):
    """Vertices, faces and smooth vertex normals of a mesh file (PLY, OBJ, STL), transformed."""
    import trimesh

    path = Path(path)
    from ..io.importers.meshes import MAX_MESH_BYTES, MESH_TYPES, _precheck

    kind = path.suffix.lower().lstrip(".")
    if kind not in MESH_TYPES and path.is_file():
        raise FormatError(f"{what}: mesh file {path} is not a {', '.join(MESH_TYPES)} file")
    data = read_bounded_bytes(path, f"{what}: mesh file", MAX_MESH_BYTES)
    _precheck(data, kind, f"{what}: mesh file {path}")  # declared counts against the file's size
    try:
        import io

        mesh = trimesh.load(io.BytesIO(data), file_type=kind, force="mesh")
    except Exception as exc:  # trimesh raises many kinds for bad files
        raise FormatError(f"{what}: mesh file {path} is not a readable mesh ({exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FormatError(f"{what}: mesh file {path} holds no triangles")
    T = np.asarray(transform, dtype=np.float64)
    if abs(np.linalg.det(T[:3, :3])) < 1e-12:
        raise FormatError(f"{what}: the transform of {path} is singular")
    mesh.apply_transform(T)
    return (np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
            np.asarray(mesh.vertex_normals, np.float64))


# -- a colour chart in a scene (core/method/color_chart.py holds the charts) ---------------------
def chart_scene_objects(raw: dict, where: str, file) -> list:
    """The scene objects (raw dicts of boxes) a ``"chart"`` object expands into.

    Keys of ``raw``: ``chart`` (name, default the classic ColorChecker), ``name``
    (default the chart's), ``center_mm``, ``normal`` (towards the viewer), ``up``
    (the chart's up: patch 1 is at the top left), ``thickness_mm`` (3),
    ``relief_mm`` (0.5, how far the patches stand proud of the board), ``gloss``
    (optional ``{"Rs": s, "n": n}`` of every patch; default matte).
    """
    fo = _Fields(raw, where, file)
    chart = load_chart(fo.string("chart", DEFAULT_CHART))
    name = fo.string("name", chart.name)
    centre = fo.vector("center_mm")
    R = rotation_from_normal(fo.vector("normal", nonzero=True), fo.vector("up", default=[0.0, 1.0, 0.0], nonzero=True))
    thick = fo.number("thickness_mm", 3.0, lo=0.1, hi=100.0, what="a thickness in 0.1..100 mm")
    relief = fo.number("relief_mm", 0.5, lo=0.05, hi=10.0, what="a height in 0.05..10 mm")
    gloss = fo.sub("gloss", {"Rs": 0.0, "n": 1.0})
    rs, n = gloss.number("Rs", 0.0, lo=0.0, hi=1.0), gloss.number("n", 1.0, lo=0.0, hi=10000.0)
    cell = fo.number("cell_mm", 10.0, lo=0.5, hi=1000.0, what="a cell size in 0.5..1000 mm")
    rot = R.tolist()
    objs = [{"type": "box", "name": f"{name}/board", "center_mm": (centre - R[:, 2] * thick / 2).tolist(),
             "size_mm": [float(chart.board_size_mm[0]), float(chart.board_size_mm[1]), thick], "rotation": rot,
             "cell_mm": cell, "material": {"Rd": chart.board_reflectance.tolist(), "Rs": [0.0] * 3, "n": 1.0}}]
    for k, (xy, pname) in enumerate(zip(chart.patch_centres_mm(), chart.patch_names)):
        c = centre + R[:, 0] * xy[0] + R[:, 1] * xy[1] + R[:, 2] * relief / 2
        objs.append({"type": "box", "name": f"{name}/{k + 1:02d} {pname}", "center_mm": c.tolist(),
                     "size_mm": [chart.patch_size_mm, chart.patch_size_mm, relief], "rotation": rot, "cell_mm": cell,
                     "material": {"Rd": chart.reflectance[k].tolist(), "Rs": [rs] * 3, "n": n}})
    return objs
