"""Organised PCD (Point Cloud Library) files: ascii, binary and binary_compressed.

Header keys: ``VERSION``, ``FIELDS``, ``SIZE``, ``TYPE``, ``COUNT``, ``WIDTH``,
``HEIGHT``, ``VIEWPOINT tx ty tz qw qx qy qz``, ``POINTS``, ``DATA``.  An
organised cloud has ``HEIGHT > 1``: point ``i`` is pixel (row ``i // WIDTH``,
column ``i % WIDTH``), row 0 at the top.  Fields ``x y z`` are required
(NaN = no point); ``rgb`` / ``rgba`` (packed 0x00RRGGBB in a float or uint32)
become the image.  PCL writes metres (``units="m"``, the default).  The
viewpoint's translation (tx, ty, tz) is the sensor origin.
``binary_compressed`` is LZF-compressed, field by field; the declared sizes
are checked against the grid before anything is decompressed.
"""
from __future__ import annotations

import os
import struct
from typing import Union

import numpy as np

from ...errors import FormatError, LimitError
from ...limits import check_memory
from ..textio import read_bounded_bytes
from .grid import GRID_WORKING_BYTES, PointGrid, check_grid_size, unit_scale

PathLike = Union[str, os.PathLike]
MAX_PCD_BYTES = 4 * 1024 ** 3
#: Largest expansion of LZF: 264 output bytes from a 2-byte back reference.
LZF_MAX_RATIO = 132
_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
          ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def lzf_decompress(data: bytes, expected: int, source: str = "PCD") -> bytes:
    """LZF decompression (liblzf's format) to exactly ``expected`` bytes."""
    # Each LZF back reference (2-3 input bytes) yields at most 264 bytes: a
    # declared size beyond that ratio cannot come from these bytes.
    if expected > LZF_MAX_RATIO * len(data) + 32:
        raise LimitError(f"{source}: {len(data)} compressed bytes cannot decompress to the {expected} declared "
                         f"(LZF expands at most {LZF_MAX_RATIO}-fold)")
    check_memory(2 * expected, f"the decompressed data ({expected} bytes)", source)
    out = bytearray(expected)
    ip = op = 0
    n = len(data)
    while ip < n:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n or op + length > expected:
                raise FormatError(f"{source}: the compressed data are corrupt (literal run past the end)")
            out[op:op + length] = data[ip:ip + length]
            ip += length
            op += length
        else:
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    raise FormatError(f"{source}: the compressed data are corrupt (cut-off back reference)")
                length += data[ip]
                ip += 1
            if ip >= n:
                raise FormatError(f"{source}: the compressed data are corrupt (cut-off back reference)")
            ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
            ip += 1
            length += 2
            if ref < 0 or op + length > expected:
                raise FormatError(f"{source}: the compressed data are corrupt (back reference out of range)")
            if ref + length <= op:
                out[op:op + length] = out[ref:ref + length]
            else:  # overlaps itself: the distance-long pattern repeats
                dist = op - ref
                pattern = bytes(out[ref:op])
                reps = -(-length // dist)
                out[op:op + length] = (pattern * reps)[:length]
            op += length
    if op != expected:
        raise FormatError(f"{source}: the compressed data decompress to {op} bytes, expected {expected}")
    return bytes(out)


def pcd_from_bytes(data: bytes, source: str = "PCD file", units: str = "m") -> PointGrid:
    """Parse an organised PCD (see the module docstring)."""
    scale = unit_scale(units)
    head: dict = {}
    pos = 0
    while "DATA" not in head:
        nl = data.find(b"\n", pos, pos + 4096)
        if nl < 0:
            raise FormatError(f"{source} is not a PCD file: no 'DATA' line in its header")
        try:
            line = data[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise FormatError(f"{source}: the PCD header is not ASCII text") from None
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, _, rest = line.partition(" ")
        head[key.upper()] = rest.split()
        if len(head) > 20:
            raise FormatError(f"{source} is not a PCD file (unexpected header lines)")
    try:
        fields = head["FIELDS"]
        sizes = [int(s) for s in head["SIZE"]]
        types = [t.upper() for t in head["TYPE"]]
        counts = [int(c) for c in head.get("COUNT", ["1"] * len(fields))]
        width, height = int(head["WIDTH"][0]), int(head["HEIGHT"][0])
        npts = int(head.get("POINTS", [width * height])[0])
        kind = head["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise FormatError(f"{source}: the PCD header needs FIELDS, SIZE, TYPE, WIDTH, HEIGHT and DATA") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)) or min(counts, default=0) < 1:
        raise FormatError(f"{source}: FIELDS, SIZE, TYPE and COUNT disagree in length")
    check_grid_size(width, height, source)
    if height < 2:
        raise FormatError(f"{source} is an unorganised cloud (HEIGHT {height}): a scan needs the organised grid "
                          "(HEIGHT > 1) that the sensor delivered")
    if npts != width * height:
        raise FormatError(f"{source}: POINTS {npts} is not WIDTH x HEIGHT = {width * height}")
    if not {"x", "y", "z"} <= set(fields):
        raise FormatError(f"{source}: the fields {fields} lack x, y and z")
    try:
        dts = [np.dtype("<" + _TYPES[(t, s)]) for t, s in zip(types, sizes)]
    except KeyError:
        raise FormatError(f"{source}: unsupported TYPE/SIZE pair in {list(zip(types, sizes))}") from None
    body = data[pos:]
    record = sum(d.itemsize * c for d, c in zip(dts, counts))
    if max(counts) > 1024 or record > 4096:
        raise FormatError(f"{source}: a point record of {record} bytes ({sum(counts)} values) is not a point "
                          "cloud's (COUNT at most 1024 per field)")
    check_memory(npts * (record + GRID_WORKING_BYTES), f"the {width}x{height} point grid", source)
    cols: dict = {}
    if kind == "ascii":
        ncol = sum(counts)
        try:
            text = body.decode("ascii")
        except UnicodeDecodeError:
            raise FormatError(f"{source}: the ascii data are not ASCII text") from None
        if len(text) < npts * (2 * ncol - 1):
            raise FormatError(f"{source}: the file is too short for {npts} ascii points")
        toks = text.split()
        if len(toks) < npts * ncol:
            raise FormatError(f"{source}: the file ends after {len(toks) // ncol} of {npts} points")
        try:
            arr = np.array(toks[:npts * ncol], dtype=np.float64).reshape(npts, ncol)
        except ValueError:
            raise FormatError(f"{source}: the ascii data hold a token that is not a number") from None
        c = 0
        for f, d, k in zip(fields, dts, counts):
            with np.errstate(invalid="ignore", over="ignore"):  # a non-finite packed colour is garbage, not an error
                cols[f] = arr[:, c].astype(d) if d.kind in "iu" and f in ("rgb", "rgba") else arr[:, c]
            c += k
    elif kind == "binary":
        if len(body) < npts * record:
            raise FormatError(f"{source}: the binary data hold {len(body)} bytes, {npts} points need {npts * record}")
        dt = np.dtype([(f"{f}_{i}", d, (k,)) for i, (f, d, k) in enumerate(zip(fields, dts, counts))])
        arr = np.frombuffer(body, dtype=dt, count=npts)
        for i, f in enumerate(fields):
            cols[f] = arr[f"{f}_{i}"][:, 0]
    elif kind == "binary_compressed":
        if len(body) < 8:
            raise FormatError(f"{source}: the compressed data lack their size header")
        csize, usize = struct.unpack_from("<II", body, 0)
        if usize != npts * record:
            raise FormatError(f"{source}: the compressed data declare {usize} bytes, {npts} points need "
                              f"{npts * record}")
        if csize > len(body) - 8:
            raise FormatError(f"{source}: the compressed data declare {csize} bytes but {len(body) - 8} follow")
        raw = lzf_decompress(body[8:8 + csize], usize, source)
        off = 0
        for f, d, k in zip(fields, dts, counts):
            cols[f] = np.frombuffer(raw, dtype=d, count=npts * k, offset=off).reshape(npts, k)[:, 0]
            off += npts * k * d.itemsize
    else:
        raise FormatError(f"{source}: unknown DATA kind {kind!r} (ascii, binary or binary_compressed)")
    with np.errstate(over="ignore", invalid="ignore"):
        # Integer or out-of-range float fields: what does not fit a float32 becomes NaN below.
        xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64) * scale
        points = xyz.astype(np.float32).reshape(height, width, 3)
    points[~np.isfinite(points).all(axis=2)] = np.nan
    colors = None
    for key in ("rgb", "rgba"):
        if key in cols:
            c = cols[key]
            # PCL packs 0x00RRGGBB into the bits of a float (or a uint32).
            packed = np.asarray(c, "<f4").view("<u4") if c.dtype.kind == "f" else c.astype(np.uint32)
            rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)
            colors = rgb.reshape(height, width, 3)
            break
    viewpoint = None
    if "VIEWPOINT" in head:
        try:
            vp = [float(x) for x in head["VIEWPOINT"]]
        except ValueError:
            raise FormatError(f"{source}: VIEWPOINT must be seven numbers (tx ty tz qw qx qy qz)") from None
        if len(vp) != 7 or not np.all(np.isfinite(vp)):
            raise FormatError(f"{source}: VIEWPOINT must be seven finite numbers (tx ty tz qw qx qy qz)")
        if max(abs(x) for x in vp[:3]) > 1e12:
            raise FormatError(f"{source}: VIEWPOINT translation {vp[:3]} is not a plausible sensor position")
        viewpoint = np.array(vp[:3]) * scale
    return PointGrid(points, colors, viewpoint, source, {"format": "pcd", "data": kind, "units": units})


def read_pcd(path: PathLike, units: str = "m") -> PointGrid:
    """Read an organised PCD file (see :func:`pcd_from_bytes`)."""
    return pcd_from_bytes(read_bounded_bytes(path, "PCD file", MAX_PCD_BYTES), f"PCD file {path}", units)
