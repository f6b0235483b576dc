"""Wavefront OBJ + MTL, written by our own writer at full precision.

MTL (one ``newmtl`` block per material)::

    newmtl <name>
    Ka 0 0 0
    Kd <Rd r> <Rd g> <Rd b>        # diffuse reflectance, linear RGB
    Ks <Rs r> <Rs g> <Rs b>        # specular reflectance, linear RGB
    Ns <n>                         # exponent of (N . H)^Ns
    illum 2                        # Kd (N . L) + Ks (N . H)^Ns, the MTL spec's Blinn-Phong
    d 1

``illum 2`` of the MTL specification is exactly eq. (1): its specular term
uses the half-vector H, so Kd = Rd, Ks = Rs and Ns = n carry the fit without
approximation.  Numbers are written with ``repr`` (17 significant digits),
never rounded to 1/255 as trimesh's exporter does.  What other programs do
with the exponent is in ``docs/formats.md`` ("Export and import").

OBJ: ``mtllib``, ``v x y z`` (mm), ``vn``, optional vertex colours as the
common ``v x y z r g b`` extension, ``usemtl`` and ``f a//a b//b c//c``.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from ...errors import FormatError
from ..jsonio import atomic_write_bytes
from ..textio import finite_repr, read_bounded_text
from ...model.material import Material
from .mesh import ExportMesh

PathLike = Union[str, os.PathLike]

#: Largest MTL file the reader accepts (bytes).
MAX_MTL_BYTES = 16 * 1024 * 1024


def _num(x: float) -> str:
    return finite_repr(x, "an OBJ/MTL file")


def material_label(material: Material, index: int = 0) -> str:
    """An MTL-safe material name (no whitespace), ``material_<i>`` when unnamed."""
    name = re.sub(r"\s+", "_", material.name.strip())
    return name or f"material_{index}"


def mtl_text(materials: Sequence[Material]) -> str:
    """The MTL file for ``materials`` (names from :func:`material_label`)."""
    lines = ["# ReflectLab material export: eq. (1) as illum 2 (Blinn-Phong with the half-vector)",
             "# Kd = Rd, Ks = Rs (linear RGB), Ns = n (exponent of cos(beta), beta = angle(N, H))"]
    for m, label in zip(materials, unique_labels(materials)):
        lines += ["", f"newmtl {label}", "Ka 0.0 0.0 0.0",
                  "Kd " + " ".join(_num(x) for x in m.Rd),
                  "Ks " + " ".join(_num(x) for x in m.Rs),
                  f"Ns {_num(m.n)}", "illum 2", "d 1.0"]
    return "\n".join(lines) + "\n"


def write_mtl(path: PathLike, materials: Sequence[Material]) -> Path:
    """Write an MTL file atomically; return its path."""
    path = Path(path)
    atomic_write_bytes(path, mtl_text(materials).encode("utf-8"))
    return path


def unique_labels(materials: Sequence[Material]) -> list:
    """Distinct MTL names for ``materials`` (a repeated name gets ``_2``, ``_3``, ...)."""
    labels: list = []
    for i, m in enumerate(materials):
        base = material_label(m, i)
        label, k = base, 2
        while label in labels:
            label, k = f"{base}_{k}", k + 1
        labels.append(label)
    return labels


def write_obj(path: PathLike, mesh: ExportMesh, material: Material, with_colors: bool = True) -> tuple[Path, Path]:
    """Write ``path`` (.obj) and the MTL beside it (same stem, ``.mtl``).

    Returns
    -------
    (obj_path, mtl_path)
    """
    return write_obj_parts(path, [(material, mesh)], with_colors)


def write_obj_parts(path: PathLike, parts: Sequence[tuple], with_colors: bool = True) -> tuple[Path, Path]:
    """Write several surfaces, each with its material (``g`` + ``usemtl`` groups), and the MTL beside them.

    Parameters
    ----------
    parts : sequence of (Material, ExportMesh); every part needs a mesh.

    Returns
    -------
    (obj_path, mtl_path)
    """
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise FormatError(f"an OBJ is written as FILE.obj (with FILE.mtl beside it), not {path.name}")
    materials = [m for m, _ in parts]
    labels = unique_labels(materials)
    for (m, mesh), label in zip(parts, labels):
        if mesh is None:
            raise FormatError(f"an OBJ needs a surface for every material; {label} has none")
    mtl_path = path.with_suffix(".mtl")
    out = ["# ReflectLab mesh export, millimetres, digitizer frame", f"mtllib {mtl_path.name}"]
    offset = 0
    for (material, mesh), label in zip(parts, labels):
        colors = mesh.colors if with_colors else None
        if len(parts) > 1:
            out.append(f"g {label}")
        for k, v in enumerate(mesh.vertices_mm):
            row = "v " + " ".join(_num(x) for x in v)
            if colors is not None:
                row += " " + " ".join(_num(x) for x in colors[k])
            out.append(row)
        out.extend("vn " + " ".join(_num(x) for x in nv) for nv in mesh.normals)
        out.append(f"usemtl {label}")
        out.extend(f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in mesh.faces + 1 + offset)
        offset += len(mesh.vertices_mm)
    write_mtl(mtl_path, materials)
    atomic_write_bytes(path, ("\n".join(out) + "\n").encode("utf-8"))
    return path, mtl_path


def parse_mtl(text: str, source: str = "MTL file") -> dict:
    """Materials of an MTL file: ``{name: Material}`` from Kd, Ks and Ns.

    Only what eq. (1) has is read back (Kd, Ks, Ns); a material without Kd
    reads as black, without Ks as Rs = 0, without Ns as n = 0 (the MTL
    defaults).  Raises :class:`FormatError` for malformed numbers.
    """
    materials: dict = {}
    current: Optional[dict] = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        key, args = parts[0], parts[1:]
        if key == "newmtl":
            if len(args) != 1:
                raise FormatError(f"{source} line {lineno}: 'newmtl' needs one name without spaces")
            current = {"Kd": np.zeros(3), "Ks": np.zeros(3), "Ns": 0.0}
            materials[args[0]] = current
            continue
        if key not in ("Kd", "Ks", "Ns"):
            continue
        if current is None:
            raise FormatError(f"{source} line {lineno}: {key} before any 'newmtl'")
        try:
            values = [float(a) for a in args]
        except ValueError:
            raise FormatError(f"{source} line {lineno}: {key} needs numbers, found {' '.join(args)!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise FormatError(f"{source} line {lineno}: {key} holds a non-finite number")
        if key == "Ns":
            if len(values) != 1 or values[0] < 0:
                raise FormatError(f"{source} line {lineno}: Ns needs one non-negative number")
            current["Ns"] = values[0]
        else:
            if len(values) != 3 or min(values) < 0:
                raise FormatError(f"{source} line {lineno}: {key} needs three non-negative numbers (r g b)")
            current[key] = np.array(values)
    if not materials:
        raise FormatError(f"{source} defines no material ('newmtl NAME' lines)")
    return {name: Material(d["Kd"], d["Ks"], d["Ns"], name) for name, d in materials.items()}


def read_mtl(path: PathLike) -> dict:
    """Read an MTL file: ``{name: Material}`` (see :func:`parse_mtl`)."""
    text = read_bounded_text(path, "MTL file", MAX_MTL_BYTES, "; it is not a material library")
    return parse_mtl(text, f"MTL file {path}")
