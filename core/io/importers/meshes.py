"""PLY / OBJ / STL meshes with vertex colours, read by trimesh with ``process=False``.

``process=False`` keeps the file's vertices and their order (no merging, no
reordering), so per-vertex data stays attached.  Before trimesh sees a PLY,
its header's counts are checked against the file's size
(:mod:`reflectlab.core.io.importers.ply_header`); a binary STL's triangle count
must match its size exactly.  Colours are returned as stored (uint8 codes,
usually sRGB-encoded); nothing is linearised here.
"""
from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ...errors import FormatError
from ..imageio import MAX_PIXELS
from ..textio import read_bounded_bytes
from .ply_header import parse_ply_header

PathLike = Union[str, os.PathLike]
MESH_TYPES = ("ply", "obj", "stl")
#: Largest mesh file accepted (bytes).
MAX_MESH_BYTES = 2 * 1024 ** 3


@dataclass
class ImportedMesh:
    """vertices (V, 3) float64 in the file's units; faces (F, 3) int64; colors (V, 3) uint8 or None."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: Optional[np.ndarray] = None
    source: str = ""


def _precheck(data: bytes, file_type: str, source: str) -> None:
    if file_type == "ply":
        header = parse_ply_header(data, source)
        total = sum(e.count for e in header.elements)
        if total > MAX_PIXELS:
            raise FormatError(f"{source} declares {total} elements, more than the limit of {MAX_PIXELS}")
    elif file_type == "stl" and not data[:5].lower().startswith(b"solid") and len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        if 84 + 50 * count != len(data):
            raise FormatError(f"{source}: binary STL declares {count} triangles ({84 + 50 * count} bytes) "
                              f"but holds {len(data)} bytes")


def mesh_from_bytes(data: bytes, file_type: str, source: str = "mesh file") -> ImportedMesh:
    """Parse mesh bytes of ``file_type`` (ply, obj, stl); see :func:`read_mesh`."""
    import trimesh

    file_type = file_type.lower().lstrip(".")
    if file_type not in MESH_TYPES:
        raise FormatError(f"{source}: unknown mesh type {file_type!r}; ReflectLab reads {', '.join(MESH_TYPES)}")
    _precheck(data, file_type, source)
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=file_type, process=False, force="mesh")
        vertices = np.asarray(loaded.vertices, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
        colors = None
        if getattr(loaded.visual, "kind", None) == "vertex":
            colors = np.asarray(loaded.visual.vertex_colors, dtype=np.uint8)[:, :3]
    except FormatError:
        raise
    except Exception as exc:  # trimesh's parsers raise many kinds on malformed input
        raise FormatError(f"{source} is not a readable {file_type.upper()} mesh ({type(exc).__name__}: "
                          f"{str(exc)[:120]})") from None
    if len(vertices) == 0 or len(faces) == 0:
        raise FormatError(f"{source} holds no triangles")
    if not np.isfinite(vertices).all():
        raise FormatError(f"{source} has vertices that are not finite numbers")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise FormatError(f"{source} has faces that refer to missing vertices")
    if colors is not None and len(colors) != len(vertices):
        colors = None
    return ImportedMesh(vertices, faces, colors, source)


def read_mesh(path: PathLike, file_type: Optional[str] = None) -> ImportedMesh:
    """Read a PLY, OBJ or STL mesh (type from the suffix unless given)."""
    path = Path(path)
    return mesh_from_bytes(read_bounded_bytes(path, "mesh file", MAX_MESH_BYTES), file_type or path.suffix,
                           f"mesh file {path}")
