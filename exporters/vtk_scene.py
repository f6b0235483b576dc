"""The calibrated light and a measured material as a VTK/pyvista scene.

Outside ``core`` because it needs VTK (core finds :func:`write_scene_parts` through the
entry-point group ``reflectlab.exporters``); pyvista is imported lazily, so that
importing this module costs nothing until a scene is built.

The light
    Three co-located positional lights at P, coloured pure red, green and
    blue, each with its own ``vtkLight.SetAttenuationValues(kc, kl, kq)`` of
    its channel, intensity 1 and cone angle 180 degrees (no spot cone).  VTK
    shades each light as ``colour * (...) / (kc + kl d + kq d^2)`` with d the
    distance in world units (mm), so each channel sees L(r) of eq. (1)
    exactly.
The material
    ``vtkProperty`` with Phong interpolation (per-fragment normals), ambient
    0, diffuse 1 with DiffuseColor = Rd, specular 1 with SpecularColor = Rs.
    VTK's specular term is Phong's ``(R . V)^p`` with the reflection vector
    R, not eq. (1)'s Blinn ``(N . H)^n``.  For small angles the angle between
    R and V is twice beta, and ``cos(2 beta) ~ cos(beta)^4``, so
    ``SpecularPower = n / 4`` reproduces the lobe's width near the peak (the
    standard Phong/Blinn-Phong equivalence); the peak height Rs is exact when
    the light, the normal and the view are coplanar, and the highlight is
    elongated differently off that plane.  A diffuse-only material (Rs = 0)
    renders exactly as eq. (1).

A scene file (``--format vtk``) is a ``.vtp`` PolyData of the mesh (points in
mm, point normals) whose field data hold the material and the light as JSON
strings (``reflectlab_material``, ``reflectlab_light``);
:func:`load_scene` rebuilds the plotter from it.  A scene of several regions
(:func:`write_scene_parts`) appends their surfaces, the cell array
``reflectlab_material_index`` naming each triangle's material in the field data's
``reflectlab_materials`` list (:func:`load_scene_parts` splits them again).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from reflectlab.core.errors import FormatError, ReflectLabError
from reflectlab.core.io.export.light import light_export_dict
from reflectlab.core.io.export.mesh import ExportMesh
from reflectlab.core.io.jsonio import output_mode, parse_json
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.material import Material, material_from_dict


def _pyvista():
    try:
        import pyvista
    except ImportError:
        raise ReflectLabError("the VTK scene needs pyvista: pip install 'reflectlab[gui]'") from None
    return pyvista


def specular_power(n: float) -> float:
    """VTK's Phong SpecularPower for eq. (1)'s Blinn exponent n (n / 4)."""
    return float(n) / 4.0


def make_lights(light: Light) -> list:
    """Three co-located red, green, blue positional ``pyvista.Light`` objects."""
    pv = _pyvista()
    att = light.require_attenuation()
    lights = []
    for k in range(3):
        lt = pv.Light(position=tuple(float(x) for x in light.position_mm), color=tuple(np.eye(3)[k]),
                      light_type="scene light", intensity=1.0)
        lt.positional = True
        lt.cone_angle = 180.0
        lt.attenuation_values = (float(att.kc[k]), float(att.kl[k]), float(att.kq[k]))
        lights.append(lt)
    return lights


def apply_material(prop, material: Material) -> None:
    """Set a ``vtkProperty`` to the material (see the module docstring)."""
    prop.SetInterpolationToPhong()
    prop.SetAmbient(0.0)
    prop.SetDiffuse(1.0)
    prop.SetDiffuseColor(*[float(x) for x in material.Rd])
    has_spec = bool(np.any(material.Rs > 0))
    prop.SetSpecular(1.0 if has_spec else 0.0)
    prop.SetSpecularColor(*[float(x) for x in material.Rs])
    prop.SetSpecularPower(specular_power(material.n))


def polydata(mesh: ExportMesh):
    """A ``pyvista.PolyData`` of the mesh with point normals."""
    pv = _pyvista()
    faces = np.hstack([np.full((len(mesh.faces), 1), 3), mesh.faces]).astype(np.int64).reshape(-1)
    poly = pv.PolyData(np.asarray(mesh.vertices_mm, dtype=np.float64), faces)
    poly.point_data["Normals"] = np.asarray(mesh.normals, dtype=np.float64)
    poly.point_data.active_normals_name = "Normals"
    # pyvista makes the first array the active scalars; the normals must not colour the mesh.
    poly.point_data.active_scalars_name = None
    return poly


def add_lights(plotter, light: Light) -> None:
    """Replace the plotter's lights by the three RGB lights of ``light``."""
    plotter.remove_all_lights()
    plotter.renderer.AutomaticLightCreationOff()
    for lt in make_lights(light):
        plotter.add_light(lt)


def set_camera(plotter, eye_mm, look_at_mm, up=(0.0, 1.0, 0.0), fov_y_deg: float = 20.0) -> None:
    """A pinhole camera like :class:`reflectlab.core.render.render.PinholeCamera`."""
    cam = plotter.camera
    cam.position = tuple(float(x) for x in eye_mm)
    cam.focal_point = tuple(float(x) for x in look_at_mm)
    cam.up = tuple(float(x) for x in up)
    cam.view_angle = float(fov_y_deg)
    plotter.renderer.ResetCameraClippingRange()


def build_plotter(light: Light, material: Material, mesh: ExportMesh, *, window_size=(640, 480),
                  off_screen: bool = True, camera: Optional[dict] = None, actor_property=None):
    """A ``pyvista.Plotter`` showing ``mesh`` in ``material`` under ``light``.

    Parameters
    ----------
    camera : dict with ``eye_mm``, ``look_at_mm``, ``up``, ``fov_y_deg`` (optional;
        default: the paper's viewpoint E = [0, 0, 20] looking at the mesh's centre).
    actor_property : a ``vtkProperty`` to use instead of one made from
        ``material`` (e.g. the property a VTK importer built from a file).
    """
    pv = _pyvista()
    plotter = pv.Plotter(off_screen=off_screen, window_size=list(window_size), lighting="none")
    plotter.set_background("black")
    actor = plotter.add_mesh(polydata(mesh), scalars=None, scalar_bar_args=None, show_scalar_bar=False,
                             smooth_shading=True, lighting=True)
    if actor_property is not None:
        actor.SetProperty(actor_property)
    else:
        apply_material(actor.GetProperty(), material)
    add_lights(plotter, light)
    if camera is None:
        centre = mesh.vertices_mm.mean(axis=0)
        camera = {"eye_mm": [0.0, 0.0, 20.0], "look_at_mm": centre.tolist(), "up": [0.0, 1.0, 0.0],
                  "fov_y_deg": 20.0}
    set_camera(plotter, camera["eye_mm"], camera["look_at_mm"], camera.get("up", (0, 1, 0)),
               camera.get("fov_y_deg", 20.0))
    return plotter


def render_linear(plotter) -> np.ndarray:
    """Render and return the image as (H, W, 3) float64 in [0, 1] (VTK writes no gamma)."""
    img = plotter.screenshot(return_img=True, transparent_background=False)
    return np.asarray(img[:, :, :3], dtype=np.float64) / 255.0


def write_scene(path, light: Light, material: Material, mesh: ExportMesh) -> Path:
    """Write the scene as a ``.vtp`` (or legacy ``.vtk``) with the material and light in its field data."""
    return write_scene_parts(path, light, [(material, mesh)])


def write_scene_parts(path, light: Light, parts: Sequence[tuple]) -> Path:
    """Write several surfaces, each in its material, under the light as one scene file.

    The surfaces are appended into one PolyData; the cell array ``reflectlab_material_index``
    says which material (field data ``reflectlab_materials``, JSON strings in that order)
    each triangle has. ``reflectlab_material`` keeps the first material for older readers.
    """
    pv = _pyvista()
    path = Path(path)
    if path.suffix.lower() not in (".vtp", ".vtk"):
        raise FormatError(f"a VTK scene is written as SCENE.vtp (XML PolyData) or SCENE.vtk (legacy), not "
                          f"{path.name}: name the output accordingly")
    if not parts or any(mesh is None for _, mesh in parts):
        raise FormatError("a VTK scene needs a surface for every material")
    polys = []
    for k, (_, mesh) in enumerate(parts):
        poly = polydata(mesh)
        poly.cell_data["reflectlab_material_index"] = np.full(poly.n_cells, k, dtype=np.int32)
        poly.cell_data.active_scalars_name = None
        polys.append(poly)
    poly = polys[0] if len(polys) == 1 else pv.merge(polys, merge_points=False)
    poly.point_data.active_scalars_name = None
    poly.cell_data.active_scalars_name = None
    docs = [json.dumps(m.to_dict(), default=float) for m, _ in parts]
    poly.field_data["reflectlab_material"] = [docs[0]]
    poly.field_data["reflectlab_materials"] = docs
    poly.field_data["reflectlab_light"] = [json.dumps(light_export_dict(light))]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix.lower()}")
    poly.save(str(tmp), binary=True)
    os.chmod(tmp, output_mode(path))  # the umask's mode, or that of the file it replaces
    tmp.replace(path)
    return path


def _light_from_doc(ldoc: dict) -> Light:
    """The light of a scene file's ``reflectlab_light`` document (position and per-channel L(r))."""
    ch = ldoc["channels"]
    att = Attenuation(*[[float(ch[c][k]) for c in ("red", "green", "blue")] for k in ("kq", "kl", "kc")])
    return Light(np.asarray(ldoc["position_mm"], float), None, att)


def load_scene_parts(path):
    """The light and the (material, mesh) parts of a scene file written by :func:`write_scene_parts`."""
    pv = _pyvista()
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"VTK scene {path} does not exist")
    try:
        poly = pv.read(str(path))
        if "reflectlab_materials" in poly.field_data:
            mdocs = [json.loads(str(x)) for x in poly.field_data["reflectlab_materials"]]
        else:
            mdocs = [json.loads(str(poly.field_data["reflectlab_material"][0]))]
        ldoc = json.loads(str(poly.field_data["reflectlab_light"][0]))
    except (KeyError, IndexError, ValueError) as exc:
        raise FormatError(f"{path} is not a ReflectLab VTK scene ({exc})") from None
    materials = [material_from_dict(d, str(path)) for d in mdocs]
    try:
        light = _light_from_doc(ldoc)
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(f"{path} is not a ReflectLab VTK scene ({exc})") from None
    faces = np.asarray(poly.faces).reshape(-1, 4)[:, 1:]
    index = (np.asarray(poly.cell_data["reflectlab_material_index"]) if "reflectlab_material_index" in poly.cell_data
             else np.zeros(len(faces), int))
    points = np.asarray(poly.points, float)
    normals = np.asarray(poly.point_data["Normals"], float)
    parts = []
    for k, material in enumerate(materials):
        f = faces[index == k]
        used = np.unique(f)
        remap = np.full(len(points), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        parts.append((material, ExportMesh(points[used], remap[f], normals[used])))
    return light, parts


def load_scene(path, **kwargs):
    """Rebuild the plotter of a scene written by :func:`write_scene`; returns (plotter, light, material, mesh)."""
    pv = _pyvista()
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"VTK scene {path} does not exist")
    try:
        poly = pv.read(str(path))
        mdoc = parse_json(str(poly.field_data["reflectlab_material"][0]).encode("utf-8", "replace"), str(path))
        ldoc = parse_json(str(poly.field_data["reflectlab_light"][0]).encode("utf-8", "replace"), str(path))
        material = material_from_dict(mdoc, str(path))
        light = _light_from_doc(ldoc)
    except (KeyError, IndexError, ValueError, TypeError) as exc:
        raise FormatError(f"{path} is not a ReflectLab VTK scene ({type(exc).__name__}: {str(exc)[:80]})") from None
    faces = np.asarray(poly.faces).reshape(-1, 4)[:, 1:]
    mesh = ExportMesh(np.asarray(poly.points, float), faces, np.asarray(poly.point_data["Normals"], float))
    return build_plotter(light, material, mesh, **kwargs), light, material, mesh
