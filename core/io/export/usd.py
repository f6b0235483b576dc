"""USD Preview Surface as a text ``.usda`` layer (written without the USD library).

::

    #usda 1.0
    (defaultPrim = "ReflectLab"  metersPerUnit = 0.001  upAxis = "Y")
    def Xform "ReflectLab" {
        def Scope "Materials" {
            def Material "<name>" (customData = {double3 Rd, double3 Rs, double n}) {
                token outputs:surface.connect = <.../PreviewSurface.outputs:surface>
                def Shader "PreviewSurface" {
                    uniform token info:id = "UsdPreviewSurface"
                    color3f inputs:diffuseColor = Rd               # min(Rd, 1)
                    int inputs:useSpecularWorkflow = 1
                    color3f inputs:specularColor = F0              # min(8 Rs / (n + 2), 1)
                    float inputs:roughness = (2 / (n + 2)) ** 0.25
                    float inputs:metallic = 0
                    float inputs:ior = (1 + sqrt(F0max)) / (1 - sqrt(F0max))
                    token outputs:surface }}}
        def Mesh "measured_surface" { points (mm), normals, faces, material:binding }}

In the specular workflow ``specularColor`` is the reflectance at normal
incidence (Schlick towards white at grazing), so it takes F0 directly; the
formulas and their approximations are in :mod:`reflectlab.core.io.export.pbr`.
Preview Surface inputs are 32-bit floats; the measured values are kept at
full precision in the Material prim's ``customData``.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from ...errors import FormatError
from ..jsonio import atomic_write_bytes
from ...model.material import Material
from ..textio import finite_repr
from .mesh import ExportMesh
from .pbr import pbr_from_material

PathLike = Union[str, os.PathLike]


def prim_name(name: str, fallback: str = "reflectlab_material") -> str:
    """A valid USD prim name (identifier) from a material name."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", name.strip())
    if not s:
        s = fallback
    if s[0].isdigit():
        s = "_" + s
    return s


def _f(x: float) -> str:
    return finite_repr(x, "a USD file")


def _tuple(v) -> str:
    return "(" + ", ".join(_f(x) for x in v) + ")"


def _material_lines(material: Material, name: str) -> list:
    p = pbr_from_material(material)
    mpath = f"/ReflectLab/Materials/{name}"
    notes = "; ".join(p.approximations) or "none"
    return [
        f'        def Material "{name}" (',
        "            customData = {",
        f"                double3 Rd = {_tuple(material.Rd)}",
        f"                double3 Rs = {_tuple(material.Rs)}",
        f"                double n = {_f(material.n)}",
        f'                string approximations = "{notes}"',
        "            }",
        "        )",
        "        {",
        f"            token outputs:surface.connect = <{mpath}/PreviewSurface.outputs:surface>",
        "",
        '            def Shader "PreviewSurface"',
        "            {",
        '                uniform token info:id = "UsdPreviewSurface"',
        f"                color3f inputs:diffuseColor = {_tuple(p.base_color)}",
        "                int inputs:useSpecularWorkflow = 1",
        f"                color3f inputs:specularColor = {_tuple(p.f0)}",
        f"                float inputs:roughness = {_f(p.roughness)}",
        "                float inputs:metallic = 0",
        f"                float inputs:ior = {_f(p.ior)}",
        "                token outputs:surface",
        "            }",
        "        }",
    ]


def _mesh_lines(mesh: ExportMesh, prim: str, material_path: str) -> list:
    return [
        "",
        f'    def Mesh "{prim}" (',
        '        prepend apiSchemas = ["MaterialBindingAPI"]',
        "    )",
        "    {",
        "        uniform bool doubleSided = 1",
        f"        int[] faceVertexCounts = [{', '.join(['3'] * len(mesh.faces))}]",
        f"        int[] faceVertexIndices = [{', '.join(str(int(i)) for i in mesh.faces.reshape(-1))}]",
        f"        rel material:binding = <{material_path}>",
        "        normal3f[] normals = [" + ", ".join(_tuple(v) for v in mesh.normals) + '] (',
        '            interpolation = "vertex"',
        "        )",
        "        uniform token orientation = \"rightHanded\"",
        "        point3f[] points = [" + ", ".join(_tuple(v) for v in mesh.vertices_mm) + "]",
        '        uniform token subdivisionScheme = "none"',
        "    }",
    ]


def unique_prim_names(materials: Sequence[Material]) -> list:
    """Distinct prim names for ``materials`` (a repeated name gets ``_2``, ``_3``, ...)."""
    names: list = []
    for i, m in enumerate(materials):
        base = prim_name(m.name, "reflectlab_material" if len(materials) == 1 else f"material_{i + 1}")
        name, k = base, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names


def usda_parts_text(parts: Sequence[Tuple[Material, Optional[ExportMesh]]]) -> str:
    """The .usda layer of several materials, each bound to its surface (see the module docstring)."""
    names = unique_prim_names([m for m, _ in parts])
    lines = [
        "#usda 1.0",
        "(",
        '    defaultPrim = "ReflectLab"',
        "    metersPerUnit = 0.001",
        '    upAxis = "Y"',
        '    doc = """ReflectLab material export: diffuseColor = Rd, specularColor = F0 = 8 Rs/(n+2), '
        'roughness = (2/(n+2))^(1/4) (Blinn-Phong/Beckmann equivalence)"""',
        ")",
        "",
        'def Xform "ReflectLab"',
        "{",
        '    def Scope "Materials"',
        "    {",
    ]
    for (material, _), name in zip(parts, names):
        lines += _material_lines(material, name)
    lines.append("    }")
    for (material, mesh), name in zip(parts, names):
        if mesh is not None and len(mesh.faces):
            prim = "measured_surface" if len(parts) == 1 else f"{name}_surface"
            lines += _mesh_lines(mesh, prim, f"/ReflectLab/Materials/{name}")
    lines.append("}")
    return "\n".join(lines) + "\n"


def usda_text(material: Material, mesh: Optional[ExportMesh] = None) -> str:
    """The .usda layer of ``material`` and, optionally, ``mesh`` (see the module docstring)."""
    return usda_parts_text([(material, mesh)])


def write_usda(path: PathLike, material: Material, mesh: Optional[ExportMesh] = None) -> Path:
    """Write a .usda layer atomically; return its path."""
    return write_usda_parts(path, [(material, mesh)])


def write_usda_parts(path: PathLike, parts: Sequence[Tuple[Material, Optional[ExportMesh]]]) -> Path:
    """Write several materials and their surfaces as a text USD layer (``.usda``, or ``.usd`` holding text)."""
    path = Path(path)
    if path.suffix.lower() not in (".usda", ".usd"):
        raise FormatError(f"USD is written as a text layer FILE.usda (or FILE.usd, which USD reads as text too), "
                          f"not {path.name}: name the output accordingly")
    atomic_write_bytes(path, usda_parts_text(parts).encode("utf-8"))
    return path


_INPUT = re.compile(r"^\s*(?:color3f|float|int)\s+inputs:(\w+)\s*=\s*(.+?)\s*$")


def parse_usda_material(text: str, source: str = "usda file") -> Material:
    """Rd, Rs, n from the first UsdPreviewSurface of a .usda written by ReflectLab.

    Reads ``diffuseColor``, ``specularColor`` and ``roughness`` (the standard
    inputs, not the customData), inverting the export's formulas.  For any
    other layer use the USD library.
    """
    from .pbr import material_from_pbr

    if '"UsdPreviewSurface"' not in text:
        raise FormatError(f"{source} holds no UsdPreviewSurface shader")
    values = {}
    for line in text.splitlines():
        m = _INPUT.match(line)
        if m and m.group(1) not in values:
            raw = m.group(2).strip("()")
            try:
                values[m.group(1)] = [float(x) for x in raw.split(",")]
            except ValueError:
                raise FormatError(f"{source}: input {m.group(1)} has the unreadable value {m.group(2)!r}") from None
    try:
        rd, f0, rough = values["diffuseColor"], values["specularColor"], values["roughness"]
    except KeyError as exc:
        raise FormatError(f"{source}: the UsdPreviewSurface lacks inputs:{exc.args[0]}") from None
    if len(rd) != 3 or len(f0) != 3 or len(rough) != 1 or not 0 < rough[0] <= 1:
        raise FormatError(f"{source}: diffuseColor/specularColor need 3 numbers and roughness one in (0, 1]")
    name = re.search(r'def Material "(\w+)"', text)
    return material_from_pbr(np.array(rd), rough[0], np.array(f0), name.group(1) if name else "")
