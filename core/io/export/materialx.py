"""MaterialX document with an Autodesk Standard Surface (``standard_surface``).

::

    <materialx version="1.39">
      <standard_surface name="SR_<name>" type="surfaceshader">
        base 1, base_color = min(Rd, 1), diffuse_roughness 0 (Lambert), metalness 0,
        specular = 1 (0 when Rs = 0), specular_color = F0 / F0max,
        specular_IOR = (1 + sqrt(F0max)) / (1 - sqrt(F0max)),
        specular_roughness = (2 / (n + 2)) ** 0.25
      </standard_surface>
      <surfacematerial name="<name>" type="material"> surfaceshader -> SR_<name>
    </materialx>

Standard Surface's specular is ``specular * specular_color * F_dielectric(IOR)``
over a GGX lobe of alpha = specular_roughness^2, so at normal incidence it
reflects F0 = 8 Rs / (n + 2) (:mod:`reflectlab.core.io.export.pbr`).  Where the
mapping is approximate: the dielectric Fresnel rises to specular_color at
grazing angles, and the layering darkens the diffuse base by the specular
layer's directional albedo (about F0 averaged over the hemisphere, a few
percent for typical fits), which eq. (1) does not do.  OpenPBR Surface
(``open_pbr_surface``) has the same inputs under other names
(``specular_weight``, ``specular_color``, ``specular_roughness``,
``specular_ior``) and the same reading; standard_surface is written because
more renderers ship it.
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Sequence, Union

import numpy as np

from ...errors import FormatError
from ..jsonio import atomic_write_bytes
from ..textio import finite_repr, read_bounded_text
from ...model.material import Material
from .pbr import f0_from_ior, material_from_pbr, pbr_from_material
from .usd import unique_prim_names

PathLike = Union[str, os.PathLike]
MATERIALX_VERSION = "1.39"
#: Largest .mtlx the reader accepts (bytes).
MAX_MTLX_BYTES = 8 * 1024 * 1024


def _f(x: float) -> str:
    return finite_repr(x, "a MaterialX file")


def _surface_lines(material: Material, name: str) -> list:
    p = pbr_from_material(material)
    inputs = [
        ("base", "float", "1.0"),
        ("base_color", "color3", ", ".join(_f(x) for x in p.base_color)),
        ("diffuse_roughness", "float", "0.0"),
        ("metalness", "float", "0.0"),
        ("specular", "float", _f(p.specular_weight)),
        ("specular_color", "color3", ", ".join(_f(x) for x in p.specular_color)),
        ("specular_roughness", "float", _f(p.roughness)),
        ("specular_IOR", "float", _f(p.ior)),
    ]
    notes = "; ".join(p.approximations) or "none"
    lines = [f"  <!-- ReflectLab material export. Measured (eq. 1): Rd = {', '.join(_f(x) for x in material.Rd)}; "
             f"Rs = {', '.join(_f(x) for x in material.Rs)}; n = {_f(material.n)}. "
             "base_color = Rd; specular_color * f0(specular_IOR) = 8 Rs / (n + 2); "
             f"specular_roughness = (2 / (n + 2))^(1/4). Approximations: {notes} -->",
             f'  <standard_surface name="SR_{name}" type="surfaceshader">']
    lines += [f'    <input name="{k}" type="{t}" value="{v}" />' for k, t, v in inputs]
    lines += ["  </standard_surface>", f'  <surfacematerial name="{name}" type="material">',
              f'    <input name="surfaceshader" type="surfaceshader" nodename="SR_{name}" />',
              "  </surfacematerial>"]
    return lines


def mtlx_parts_text(materials: Sequence[Material]) -> str:
    """One MaterialX document holding a standard_surface and a surfacematerial per material."""
    lines = ['<?xml version="1.0"?>', f'<materialx version="{MATERIALX_VERSION}">']
    for material, name in zip(materials, unique_prim_names(materials)):
        lines += _surface_lines(material, name)
    lines.append("</materialx>")
    return "\n".join(lines) + "\n"


def mtlx_text(material: Material) -> str:
    """The MaterialX document of ``material``."""
    return mtlx_parts_text([material])


def write_mtlx(path: PathLike, material: Material) -> Path:
    """Write a .mtlx document atomically; return its path."""
    return write_mtlx_parts(path, [material])


def write_mtlx_parts(path: PathLike, materials: Sequence[Material]) -> Path:
    """Write several materials as one .mtlx document atomically; return its path."""
    path = Path(path)
    if path.suffix.lower() != ".mtlx":
        raise FormatError(f"MaterialX is written as FILE.mtlx, not {path.name}: name the output accordingly")
    atomic_write_bytes(path, mtlx_parts_text(materials).encode("utf-8"))
    return path


def parse_mtlx(text: str, source: str = "MaterialX file") -> Material:
    """Rd, Rs, n from the first standard_surface of a MaterialX document.

    Inputs left out take Standard Surface's defaults (base 0.8, white colours,
    specular 1, roughness 0.2, IOR 1.5).  Raises :class:`FormatError`.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise FormatError(f"{source} is not well-formed XML ({exc})") from None
    if root.tag != "materialx":
        raise FormatError(f"{source} is not a MaterialX document (root element <{root.tag}>)")
    node = root.find("standard_surface")
    if node is None:
        raise FormatError(f"{source} holds no standard_surface node")
    values = {"base": [0.8], "base_color": [1.0, 1.0, 1.0], "specular": [1.0], "specular_color": [1.0, 1.0, 1.0],
              "specular_roughness": [0.2], "specular_IOR": [1.5], "metalness": [0.0]}
    for inp in node.findall("input"):
        key = inp.get("name")
        if key in values:
            try:
                v = [float(x) for x in (inp.get("value") or "").split(",")]
            except ValueError:
                raise FormatError(f"{source}: input {key} has the unreadable value {inp.get('value')!r}") from None
            if len(v) != len(values[key]) or not all(math.isfinite(x) and x >= 0 for x in v):
                raise FormatError(f"{source}: input {key} needs {len(values[key])} non-negative numbers")
            values[key] = v
    if values["metalness"][0] != 0.0:
        raise FormatError(f"{source}: metalness {values['metalness'][0]} has no counterpart in eq. (1)")
    rough = values["specular_roughness"][0]
    if not 0 < rough <= 1:
        raise FormatError(f"{source}: specular_roughness must be in (0, 1], found {rough}")
    ior = values["specular_IOR"][0]
    if ior < 1:
        raise FormatError(f"{source}: specular_IOR must be at least 1, found {ior}")
    f0 = values["specular"][0] * np.array(values["specular_color"]) * f0_from_ior(ior)
    rd = values["base"][0] * np.array(values["base_color"])
    mat = root.find("surfacematerial")
    return material_from_pbr(rd, rough, f0, (mat.get("name") if mat is not None else "") or "")


def read_mtlx(path: PathLike) -> Material:
    """Read a .mtlx file (see :func:`parse_mtlx`)."""
    text = read_bounded_text(path, "MaterialX file", MAX_MTLX_BYTES)
    return parse_mtlx(text, f"MaterialX file {path}")
