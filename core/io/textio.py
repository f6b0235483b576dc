"""Bytes and text of the files ReflectLab reads and writes, bounded and exact.

* :func:`read_bounded_bytes` / :func:`read_bounded_text`: the one reader of an input file
  (JSON documents, MTL, MaterialX, glTF, meshes, point clouds, range grids, batch
  manifests): a missing file, a folder, an unreadable or an oversized one is refused
  with a message naming the file and what it was expected to be, before its content is
  parsed.
* :func:`finite_repr`: a number written to a text format (OBJ/MTL, MaterialX, USD) in
  full precision, and never a NaN or infinity, which those formats cannot hold.
"""
from __future__ import annotations

import math
import os
import stat
from pathlib import Path
from typing import Union

from ..errors import FormatError, LimitError

PathLike = Union[str, os.PathLike]


def read_bounded_bytes(path: PathLike, what: str, max_bytes: int, hint: str = "") -> bytes:
    """The bytes of the file ``path``, at most ``max_bytes`` of them: the one reader of every input file.

    Parameters
    ----------
    path : the file.
    what : what it is, for the messages ("MTL file", "mesh file", ...).
    max_bytes : the largest file accepted.
    hint : appended to the too-large message (``"; not a ReflectLab document"``).

    Raises
    ------
    FormatError
        The file does not exist, is a folder or cannot be read (the message names it).
    LimitError
        It is larger than ``max_bytes``.  The size is checked before reading and the read
        stops one byte past the limit, so a file that grows in between is refused too.
    """
    path = Path(path)
    try:
        st = path.stat()
        if stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError(path)
        if st.st_size > max_bytes:
            raise LimitError(f"{what} {path} is larger than {max_bytes} bytes{hint}")
        with open(path, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise FormatError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise FormatError(f"{what} {path} is a folder, expected a file") from None
    except OSError as exc:
        raise FormatError(f"cannot read {what} {path}: {exc.strerror}") from None
    if len(raw) > max_bytes:
        raise LimitError(f"{what} {path} is larger than {max_bytes} bytes{hint}")
    return raw


def read_bounded_text(path: PathLike, what: str, max_bytes: int, hint: str = "") -> str:
    """The UTF-8 text of the file ``path`` (:func:`read_bounded_bytes`; FormatError if it is not UTF-8)."""
    raw = read_bounded_bytes(path, what, max_bytes, hint)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise FormatError(f"{what} {path} is not UTF-8 text") from None


def finite_repr(x: float, file_kind: str) -> str:
    """``repr`` of the float ``x`` (shortest text that reads back exactly); FormatError if not finite.

    ``file_kind`` names the format in the message ("an OBJ/MTL file", "a USD file").
    """
    x = float(x)
    if not math.isfinite(x):
        raise FormatError(f"cannot write the non-finite number {x!r} to {file_kind}")
    return repr(x)
