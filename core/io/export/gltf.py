"""glTF 2.0 binary (``.glb``) with KHR_materials_specular and KHR_materials_ior.

The material (formulas in :mod:`reflectlab.core.io.export.pbr`)::

    "materials": [{
      "name": "...",
      "pbrMetallicRoughness": {"baseColorFactor": [Rd r, Rd g, Rd b, 1],   # min(Rd, 1)
                               "metallicFactor": 0,
                               "roughnessFactor": (2 / (n + 2)) ** 0.25},
      "extensions": {
        "KHR_materials_ior": {"ior": (1 + sqrt(F0max)) / (1 - sqrt(F0max))},
        "KHR_materials_specular": {"specularFactor": 1 (0 when Rs = 0),
                                   "specularColorFactor": F0 / F0max}},   # the colour of Rs
      "extras": {"reflectlab": {"Rd": [...], "Rs": [...], "n": n,
                                "mapping": "...", "approximations": [...]}}}]

with ``F0 = min(8 Rs / (n + 2), 1)``.  A glTF renderer forms the dielectric
F0 as ``((ior - 1) / (ior + 1))^2 * specularColorFactor * specularFactor`` =
8 Rs / (n + 2), so reading back the standard fields gives Rd, Rs and n again
(:func:`read_glb`); the extras keep the measured values verbatim.

With a mesh, one node holds it in metres (glTF's unit: mm / 1000, float32),
+y up as in the digitizer frame, with POSITION, NORMAL and uint32 indices.
Vertex colours are not written: glTF multiplies COLOR_0 into the base colour.
"""
from __future__ import annotations

import base64
import json
import math
import os
import struct
from pathlib import Path
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from ... import __version__
from ...errors import FormatError
from ..jsonio import atomic_write_bytes
from ..textio import read_bounded_bytes, read_bounded_text
from ...model.material import Material
from .mesh import ExportMesh
from .pbr import f0_from_ior, material_from_pbr, pbr_from_material

PathLike = Union[str, os.PathLike]

GLB_MAGIC = b"glTF"
JSON_CHUNK = 0x4E4F534A
BIN_CHUNK = 0x004E4942
#: Largest .glb the reader accepts (bytes).
MAX_GLB_BYTES = 512 * 1024 * 1024
MAPPING = ("baseColor = min(Rd, 1); roughness = (2/(n+2))^(1/4) (alpha = roughness^2 = sqrt(2/(n+2)), "
           "the Blinn-Phong/Beckmann equivalence); F0 = min(8 Rs/(n+2), 1) = f0(ior) * specularColorFactor")


def material_json(material: Material) -> dict:
    """The glTF material object of ``material`` (see the module docstring)."""
    p = pbr_from_material(material)
    return {
        "name": material.name or "reflectlab_material",
        "pbrMetallicRoughness": {"baseColorFactor": [float(x) for x in p.base_color] + [1.0],
                                 "metallicFactor": 0.0, "roughnessFactor": float(p.roughness)},
        "doubleSided": True,
        "extensions": {
            "KHR_materials_ior": {"ior": float(p.ior)},
            "KHR_materials_specular": {"specularFactor": float(p.specular_weight),
                                       "specularColorFactor": [float(x) for x in p.specular_color]},
        },
        "extras": {"reflectlab": {"Rd": material.Rd.tolist(), "Rs": material.Rs.tolist(), "n": float(material.n),
                                  "mapping": MAPPING, "approximations": list(p.approximations)}},
    }


def _pad(data: bytes, fill: bytes) -> bytes:
    return data + fill * ((-len(data)) % 4)


#: A part of an exported scene: a material and, optionally, the surface it covers.
Part = Tuple[Material, Optional[ExportMesh]]


def _mesh_buffers(mesh: ExportMesh) -> list:
    pos = (mesh.vertices_mm / 1000.0).astype("<f4")
    nrm = (mesh.normals / np.linalg.norm(mesh.normals, axis=1, keepdims=True)).astype("<f4")
    idx = mesh.faces.astype("<u4").reshape(-1)
    return [pos, nrm, idx]


def gltf_document(parts: Sequence[Part]) -> Tuple[dict, bytes]:
    """The glTF JSON document and binary buffer of ``parts`` (one material, node and mesh each).

    Parts without a mesh (or with an empty one) contribute only their material.
    """
    doc: dict = {
        "asset": {"version": "2.0", "generator": f"ReflectLab {__version__}"},
        "extensionsUsed": ["KHR_materials_ior", "KHR_materials_specular"],
        "materials": [material_json(m) for m, _ in parts],
    }
    binary = b""
    views: list = []
    accessors: list = []
    meshes: list = []
    for k, (material, mesh) in enumerate(parts):
        if mesh is None or not len(mesh.faces):
            continue
        pos, nrm, idx = _mesh_buffers(mesh)
        first = len(accessors)
        for arr, target in ((pos, 34962), (nrm, 34962), (idx, 34963)):
            views.append({"buffer": 0, "byteOffset": len(binary), "byteLength": arr.nbytes, "target": target})
            binary = _pad(binary + arr.tobytes(), b"\x00")
        accessors += [
            {"bufferView": first, "componentType": 5126, "count": len(pos), "type": "VEC3",
             "min": pos.min(axis=0).astype(float).tolist(), "max": pos.max(axis=0).astype(float).tolist()},
            {"bufferView": first + 1, "componentType": 5126, "count": len(nrm), "type": "VEC3"},
            {"bufferView": first + 2, "componentType": 5125, "count": len(idx), "type": "SCALAR"},
        ]
        name = "measured_surface" if len(parts) == 1 else f"{material.name or 'surface'}_surface"
        meshes.append({"name": name, "primitives": [
            {"attributes": {"POSITION": first, "NORMAL": first + 1}, "indices": first + 2, "material": k,
             "mode": 4}]})
    if meshes:
        doc["buffers"] = [{"byteLength": len(binary)}]
        doc["bufferViews"] = views
        doc["accessors"] = accessors
        doc["meshes"] = meshes
        doc["nodes"] = [{"name": m["name"], "mesh": i} for i, m in enumerate(meshes)]
        doc["scenes"] = [{"nodes": list(range(len(meshes)))}]
        doc["scene"] = 0
    return doc, binary


def glb_parts_bytes(parts: Sequence[Part]) -> bytes:
    """The .glb file of several materials and their surfaces."""
    doc, binary = gltf_document(parts)
    text = _pad(json.dumps(doc, allow_nan=False).encode("utf-8"), b" ")
    out = struct.pack("<I", len(text)) + struct.pack("<I", JSON_CHUNK) + text
    if binary:
        out += struct.pack("<I", len(binary)) + struct.pack("<I", BIN_CHUNK) + binary
    return GLB_MAGIC + struct.pack("<II", 2, 12 + len(out)) + out


def glb_bytes(material: Material, mesh: Optional[ExportMesh] = None) -> bytes:
    """The .glb file of ``material`` and, optionally, ``mesh``."""
    return glb_parts_bytes([(material, mesh)])


def gltf_text(parts: Sequence[Part]) -> str:
    """A text ``.gltf`` of ``parts``: the same document as the .glb, its buffer embedded as a base64 data URI."""
    doc, binary = gltf_document(parts)
    if binary:
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(binary).decode("ascii")
    return json.dumps(doc, allow_nan=False, indent=1) + "\n"


def write_glb(path: PathLike, material: Material, mesh: Optional[ExportMesh] = None) -> Path:
    """Write a .glb atomically; return its path."""
    return write_gltf_parts(path, [(material, mesh)])


def write_gltf_parts(path: PathLike, parts: Sequence[Part]) -> Path:
    """Write ``parts`` atomically as binary glTF (``.glb``) or text glTF (``.gltf``), as the name says."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gltf":
        atomic_write_bytes(path, gltf_text(parts).encode("utf-8"))
    elif suffix == ".glb":
        atomic_write_bytes(path, glb_parts_bytes(parts))
    else:
        raise FormatError(f"glTF is written as FILE.glb (binary) or FILE.gltf (text with an embedded buffer), "
                          f"not {path.name}: name the output accordingly")
    return path


# ----------------------------------------------------------------------------------------- reading
def _number(value, name: str, source: str, low: float = -math.inf, high: float = math.inf) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) \
            or not low <= value <= high:
        raise FormatError(f"{source}: {name} must be a number in [{low}, {high}], found {value!r}")
    return float(value)


def _vector(value, length: int, name: str, source: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != length:
        raise FormatError(f"{source}: {name} must be a list of {length} numbers")
    return np.array([_number(v, name, source, 0.0) for v in value])


def parse_material(obj, source: str = "glTF material") -> Material:
    """Rd, Rs, n from a glTF material object (inverse of :func:`material_json`)."""
    if not isinstance(obj, dict):
        raise FormatError(f"{source} is not a JSON object")
    pbr = obj.get("pbrMetallicRoughness", {})
    ext = obj.get("extensions", {})
    if not isinstance(pbr, dict) or not isinstance(ext, dict):
        raise FormatError(f"{source}: pbrMetallicRoughness and extensions must be objects")
    base = _vector(pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0]), 4, "baseColorFactor", source)[:3]
    rough = _number(pbr.get("roughnessFactor", 1.0), "roughnessFactor", source, 0.0, 1.0)
    if rough == 0.0:
        raise FormatError(f"{source}: roughnessFactor 0 is a perfect mirror, which no finite n describes")
    ior_ext = ext.get("KHR_materials_ior", {})
    spec_ext = ext.get("KHR_materials_specular", {})
    if not isinstance(ior_ext, dict) or not isinstance(spec_ext, dict):
        raise FormatError(f"{source}: KHR_materials_ior and KHR_materials_specular must be objects")
    ior = _number(ior_ext.get("ior", 1.5), "ior", source, 0.0)
    if 0.0 < ior < 1.0:
        raise FormatError(f"{source}: ior must be 0 or at least 1, found {ior}")
    weight = _number(spec_ext.get("specularFactor", 1.0), "specularFactor", source, 0.0, 1.0)
    color = _vector(spec_ext.get("specularColorFactor", [1.0, 1.0, 1.0]), 3, "specularColorFactor", source)
    f0 = np.minimum(f0_from_ior(ior) * color, 1.0) * weight if ior >= 1.0 else np.full(3, weight)
    name = obj.get("name", "")
    return material_from_pbr(base, rough, f0, name if isinstance(name, str) else "")


def parse_glb(data: bytes, source: str = "glb file") -> tuple[dict, bytes]:
    """Split a .glb into its JSON document and binary chunk, checking every length."""
    if len(data) < 20 or data[:4] != GLB_MAGIC:
        raise FormatError(f"{source} is not a binary glTF file (no 'glTF' header)")
    version, length = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise FormatError(f"{source} is glTF binary version {version}; ReflectLab reads version 2")
    if length != len(data):
        raise FormatError(f"{source} declares {length} bytes but holds {len(data)}: the file is truncated or padded")
    chunks = []
    pos = 12
    while pos < length:
        if pos + 8 > length:
            raise FormatError(f"{source}: a chunk header is cut off at byte {pos}")
        clen, ctype = struct.unpack_from("<II", data, pos)
        if pos + 8 + clen > length:
            raise FormatError(f"{source}: a chunk of {clen} bytes runs past the end of the file")
        chunks.append((ctype, data[pos + 8:pos + 8 + clen]))
        pos += 8 + clen
    if not chunks or chunks[0][0] != JSON_CHUNK:
        raise FormatError(f"{source}: the first chunk must be the JSON chunk")
    from ..jsonio import parse_json

    doc = parse_json(chunks[0][1], f"{source}: the JSON chunk")
    if not isinstance(doc, dict):
        raise FormatError(f"{source}: the JSON chunk is not an object")
    binary = chunks[1][1] if len(chunks) > 1 and chunks[1][0] == BIN_CHUNK else b""
    return doc, binary


def _accessor(doc: dict, binary: bytes, index, source: str) -> np.ndarray:
    kinds = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1"}
    widths = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
    if not isinstance(index, int) or isinstance(index, bool) or index < 0:
        raise FormatError(f"{source}: accessor index {index!r} is not a non-negative integer")
    try:
        acc = doc["accessors"][index]
        view = doc["bufferViews"][acc["bufferView"]]
        dtype = np.dtype(kinds[acc["componentType"]])
        width = widths[acc["type"]]
        count = int(acc["count"])
        view_start = int(view.get("byteOffset", 0))
        view_len = int(view["byteLength"])
        inner = int(acc.get("byteOffset", 0))
        if view.get("byteStride") not in (None, dtype.itemsize * width):
            raise FormatError(f"{source}: interleaved buffer views are not supported")
    except (KeyError, IndexError, TypeError, ValueError, OverflowError):
        raise FormatError(f"{source}: accessor {index!r} is malformed or refers to a missing buffer view") from None
    nbytes = count * width * dtype.itemsize
    start = view_start + inner
    if min(count, view_start, inner, view_len) < 0 or inner + nbytes > view_len or start + nbytes > len(binary):
        raise FormatError(f"{source}: accessor {index} reaches past its buffer")
    return np.frombuffer(binary, dtype=dtype, count=count * width, offset=start).reshape(count, width)


def read_glb(path: PathLike) -> tuple[list, Optional[ExportMesh]]:
    """Read a .glb: its materials as :class:`Material` and its first mesh (in mm), if any."""
    return glb_contents(read_bounded_bytes(path, "glb file", MAX_GLB_BYTES), f"glb file {path}")


def read_gltf(path: PathLike) -> tuple[list, Optional[ExportMesh]]:
    """Read a .glb or a text .gltf whose buffer is embedded (a data URI): materials and first mesh."""
    path = Path(path)
    if path.suffix.lower() != ".gltf":
        return read_glb(path)
    source = f"glTF file {path}"
    text = read_bounded_text(path, "glTF file", MAX_GLB_BYTES)
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise FormatError(f"{source} is not valid UTF-8 JSON") from None
    if not isinstance(doc, dict):
        raise FormatError(f"{source}: the document is not an object")
    binary = b""
    buffers = doc.get("buffers") or []
    if buffers:
        uri = buffers[0].get("uri", "") if isinstance(buffers[0], dict) else ""
        prefix = "data:application/octet-stream;base64,"
        if not isinstance(uri, str) or not uri.startswith(prefix):
            raise FormatError(f"{source}: only an embedded buffer (a base64 data URI) is read; convert the file "
                              "to .glb or embed its buffer")
        try:
            binary = base64.b64decode(uri[len(prefix):], validate=True)
        except ValueError:
            raise FormatError(f"{source}: the embedded buffer is not valid base64") from None
    return gltf_contents(doc, binary, source)


def glb_contents(data: bytes, source: str = "glb file") -> tuple[list, Optional[ExportMesh]]:
    """Materials and first mesh of .glb bytes (see :func:`read_glb`)."""
    doc, binary = parse_glb(data, source)
    return gltf_contents(doc, binary, source)


def gltf_contents(doc: dict, binary: bytes, source: str = "glTF file") -> tuple[list, Optional[ExportMesh]]:
    """Materials and first mesh of a parsed glTF document and its binary buffer."""
    mats = doc.get("materials", [])
    if not isinstance(mats, list):
        raise FormatError(f"{source}: 'materials' must be a list")
    materials = [parse_material(m, f"{source} material {i}") for i, m in enumerate(mats)]
    mesh = None
    meshes = doc.get("meshes")
    if meshes:
        try:
            prim = meshes[0]["primitives"][0]
            attrs = prim["attributes"]
            pos_i, nrm_i, idx_i = attrs["POSITION"], attrs.get("NORMAL"), prim["indices"]
        except (KeyError, IndexError, TypeError):
            raise FormatError(f"{source}: the first mesh has no indexed triangle primitive with POSITION") from None
        pos = _accessor(doc, binary, pos_i, source).astype(np.float64) * 1000.0
        if pos.shape[1] != 3:
            raise FormatError(f"{source}: POSITION must be VEC3")
        nrm = _accessor(doc, binary, nrm_i, source).astype(np.float64) if nrm_i is not None else np.zeros_like(pos)
        idx = _accessor(doc, binary, idx_i, source).astype(np.int64).reshape(-1)
        if nrm.shape != pos.shape or idx.size % 3 or (idx.size and (idx.max() >= len(pos))):
            raise FormatError(f"{source}: the mesh's normals or indices do not match its positions")
        mesh = ExportMesh(pos, idx.reshape(-1, 3), nrm)
    return materials, mesh
