"""Stanford range-grid PLY: a scanner's organised grid stored as a PLY file.

The layout (as written by Stanford's range scanning tools, e.g. the Stanford
3D Scanning Repository's ``*.ply`` range images)::

    ply
    format ascii 1.0 | binary_little_endian 1.0 | binary_big_endian 1.0
    obj_info num_cols W
    obj_info num_rows H
    element vertex N
    property float x            # also y, z; optional confidence, intensity, red, green, blue
    element range_grid W*H
    property list uchar int vertex_indices     # 0 entries: no point; 1 entry: the vertex
    end_header

``range_grid`` lists one cell per pixel, row by row.  Stanford's files store
the bottom row first (``bottom_up=True``, the default); pass
``bottom_up=False`` for a grid stored top row first.  Cells with no vertex
are NaN.  Colours (``red``, ``green``, ``blue``) become the image; else an
``intensity`` (0..1 float or 0..255) becomes a grey image; else none.
"""
from __future__ import annotations

import os
from typing import Union

import numpy as np

from ...errors import FormatError
from ..imageio import MAX_PIXELS
from ..textio import read_bounded_bytes
from .grid import PointGrid, check_grid_size, unit_scale
from .ply_header import PLY_TYPES, PlyHeader, parse_ply_header

PathLike = Union[str, os.PathLike]
MAX_RANGE_PLY_BYTES = 4 * 1024 ** 3


class _Reader:
    def __init__(self, data: bytes, header: PlyHeader, source: str):
        self.data, self.source, self.fmt = data, source, header.format
        self.pos = header.data_offset
        self.endian = ">" if header.format == "binary_big_endian" else "<"
        if self.fmt == "ascii":
            try:
                self.tokens = data[self.pos:].decode("ascii").split()
            except UnicodeDecodeError:
                raise FormatError(f"{source}: the ascii PLY body is not ASCII text") from None
            self.pos = 0

    def _fail(self, what: str):
        raise FormatError(f"{self.source}: the file ends inside the {what} data")

    def scalars(self, element) -> np.ndarray:
        names = [n for n, _ in element.properties]
        if self.fmt == "ascii":
            k = len(names)
            end = self.pos + element.count * k
            if end > len(self.tokens):
                self._fail(element.name)
            try:
                arr = np.array(self.tokens[self.pos:end], dtype=np.float64).reshape(element.count, k)
            except ValueError:
                raise FormatError(f"{self.source}: the {element.name} data hold a token that is not a number") from None
            self.pos = end
            return {n: arr[:, i] for i, n in enumerate(names)}
        dtype = np.dtype([(n, self.endian + PLY_TYPES[t]) for n, t in element.properties])
        if self.pos + dtype.itemsize * element.count > len(self.data):
            self._fail(element.name)
        arr = np.frombuffer(self.data, dtype=dtype, count=element.count, offset=self.pos)
        self.pos += dtype.itemsize * element.count
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite values become NaN points later
            return {n: arr[n].astype(np.float64) for n in names}

    def single_list(self, element) -> np.ndarray:
        """An element of one list property whose lists hold 0 or 1 items: (count,) int64, -1 for empty."""
        ctype, itype = element.properties[0][1]
        out = np.full(element.count, -1, dtype=np.int64)
        if self.fmt == "ascii":
            toks, p = self.tokens, self.pos
            for i in range(element.count):
                if p >= len(toks):
                    self._fail(element.name)
                try:
                    n = int(toks[p])
                    if n:
                        out[i] = int(toks[p + 1]) if n == 1 and p + 1 < len(toks) else -2
                except ValueError:
                    raise FormatError(f"{self.source}: the {element.name} data hold a token that is not an "
                                      "integer") from None
                if out[i] == -2:
                    raise FormatError(f"{self.source}: {element.name} cell {i} lists {n} vertices; a range grid "
                                      "cell holds 0 or 1")
                p += 1 + n
            self.pos = p
            return out
        cdt = np.dtype(self.endian + PLY_TYPES[ctype])
        idt = np.dtype(self.endian + PLY_TYPES[itype])
        data, p = self.data, self.pos
        for i in range(element.count):
            if p + cdt.itemsize > len(data):
                self._fail(element.name)
            n = int(np.frombuffer(data, cdt, 1, p)[0])
            p += cdt.itemsize
            if n == 1:
                if p + idt.itemsize > len(data):
                    self._fail(element.name)
                out[i] = int(np.frombuffer(data, idt, 1, p)[0])
            elif n != 0:
                raise FormatError(f"{self.source}: {element.name} cell {i} lists {n} vertices; a range grid "
                                  "cell holds 0 or 1")
            p += n * idt.itemsize
        self.pos = p
        return out

    def skip_lists(self, element) -> None:
        if any(not isinstance(t, tuple) for _, t in element.properties) or len(element.properties) != 1:
            raise FormatError(f"{self.source}: element {element.name!r} mixes lists and scalars, which a range "
                              "grid file does not have")
        ctype, itype = element.properties[0][1]
        if self.fmt == "ascii":
            for _ in range(element.count):
                if self.pos >= len(self.tokens):
                    self._fail(element.name)
                try:
                    n = int(self.tokens[self.pos])
                except ValueError:
                    raise FormatError(f"{self.source}: a list length in {element.name} is not an integer") from None
                if n < 0:
                    raise FormatError(f"{self.source}: a negative list length in {element.name}")
                self.pos += 1 + n
            return
        cdt = np.dtype(self.endian + PLY_TYPES[ctype])
        isz = np.dtype(PLY_TYPES[itype]).itemsize
        for _ in range(element.count):
            if self.pos + cdt.itemsize > len(self.data):
                self._fail(element.name)
            n = int(np.frombuffer(self.data, cdt, 1, self.pos)[0])
            if n < 0:
                raise FormatError(f"{self.source}: a negative list length in {element.name}")
            self.pos += cdt.itemsize + n * isz


def range_grid_from_bytes(data: bytes, source: str = "range grid", units: str = "mm",
                          bottom_up: bool = True) -> PointGrid:
    """Parse a Stanford range-grid PLY (see the module docstring)."""
    scale = unit_scale(units)
    header = parse_ply_header(data, source)
    info = {k[0]: k[1] for k in header.obj_info if len(k) >= 2}
    try:
        width, height = int(info["num_cols"]), int(info["num_rows"])
    except KeyError:
        raise FormatError(f"{source} is not a range grid: its header lacks 'obj_info num_cols' and "
                          "'obj_info num_rows' (for a plain mesh use the mesh importer)") from None
    except ValueError:
        raise FormatError(f"{source}: num_cols and num_rows must be integers") from None
    check_grid_size(width, height, source)
    vert, grid = header.element("vertex"), header.element("range_grid")
    if vert is None or grid is None:
        raise FormatError(f"{source} is not a range grid: it needs a 'vertex' and a 'range_grid' element")
    if grid.count != width * height:
        raise FormatError(f"{source}: range_grid has {grid.count} cells but the grid is {width}x{height}")
    if len(grid.properties) != 1 or not isinstance(grid.properties[0][1], tuple):
        raise FormatError(f"{source}: range_grid must have one list property (vertex_indices)")
    if vert.count > MAX_PIXELS:
        raise FormatError(f"{source} declares {vert.count} vertices, more than the limit of {MAX_PIXELS}")
    names = [n for n, _ in vert.properties]
    if any(isinstance(t, tuple) for _, t in vert.properties) or not {"x", "y", "z"} <= set(names):
        raise FormatError(f"{source}: vertices need scalar x, y and z properties")
    reader = _Reader(data, header, source)
    cols = cells = None
    for element in header.elements:
        if element is vert:
            cols = reader.scalars(element)
        elif element is grid:
            cells = reader.single_list(element)
        elif all(not isinstance(t, tuple) for _, t in element.properties):
            reader.scalars(element)
        else:
            reader.skip_lists(element)
    if cells.size and (cells.max() >= vert.count or cells.min() < -1):
        raise FormatError(f"{source}: a range_grid cell refers to a vertex that does not exist")
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1) * scale
    points = np.full((height * width, 3), np.nan, dtype=np.float32)
    has = cells >= 0
    points[has] = xyz[cells[has]]
    points = points.reshape(height, width, 3)
    colors = None
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([cols["red"], cols["green"], cols["blue"]], axis=1)
        colors = np.zeros((height * width, 3), np.uint8)
        colors[has] = np.clip(rgb[cells[has]], 0, 255).astype(np.uint8)
        colors = colors.reshape(height, width, 3)
    elif "intensity" in names:
        inten = cols["intensity"]
        inten = inten * 255.0 if inten.size and np.nanmax(inten) <= 1.0 else inten
        grey = np.zeros(height * width, np.uint8)
        grey[has] = np.clip(np.nan_to_num(inten[cells[has]]), 0, 255).astype(np.uint8)
        colors = np.repeat(grey.reshape(height, width, 1), 3, axis=2)
    if bottom_up:
        points = points[::-1].copy()
        colors = None if colors is None else colors[::-1].copy()
    bad = ~np.isfinite(points).all(axis=2)
    points[bad] = np.nan
    return PointGrid(points, colors, None, source, {"format": "stanford range grid", "bottom_up": bool(bottom_up),
                                                    "units": units})


def read_range_grid(path: PathLike, units: str = "mm", bottom_up: bool = True) -> PointGrid:
    """Read a Stanford range-grid PLY file (see :func:`range_grid_from_bytes`)."""
    return range_grid_from_bytes(read_bounded_bytes(path, "range grid", MAX_RANGE_PLY_BYTES), f"range grid {path}",
                                 units, bottom_up)
