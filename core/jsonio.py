"""Atomic file writes and versioned JSON documents.

Every file the core writes goes through :func:`atomic_write_bytes`: the bytes go
to a temporary file in the same folder, are fsynced, and the temporary file is
renamed over the target, so a crash never leaves a half-written file and never
destroys the previous version.

Every JSON document carries ``"format"`` (what it is) and ``"version"`` (an
integer); :func:`read_document` refuses an unknown format and a newer version
with a message that says so.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Union

import numpy as np

from .errors import FormatError

PathLike = Union[str, os.PathLike]


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    # The rename is durable only once the directory entry is on disk.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays (recursively) to plain JSON types.

    Non-finite floats become ``None`` (JSON has no NaN).
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_json(path: PathLike, document: dict) -> None:
    """Write ``document`` as indented UTF-8 JSON, atomically.

    Floats are written with full precision (``repr``), never rounded.
    """
    text = json.dumps(to_jsonable(document), indent=2, allow_nan=False) + "\n"
    atomic_write_bytes(path, text.encode("utf-8"))


def read_json(path: PathLike, what: str = "JSON file") -> Any:
    """Read a JSON file with a clear error for a missing or malformed one."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise FormatError(f"{what} {path} is a folder, expected a file") from None
    except OSError as exc:
        raise FormatError(f"cannot read {what} {path}: {exc.strerror}") from None
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise FormatError(f"{what} {path} is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{what} {path} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None


def read_document(path: PathLike, fmt: str, max_version: int, what: str) -> dict:
    """Read a versioned JSON document of format ``fmt``.

    Parameters
    ----------
    path : path-like
        The file.
    fmt : str
        Expected value of the ``"format"`` key, e.g. ``"reflectlab.light"``.
    max_version : int
        Newest version this software reads.
    what : str
        Human name of the document for messages ("light file").

    Raises
    ------
    FormatError
        If the file is missing, not JSON, not an object, of another format,
        or of a newer version.
    """
    doc = read_json(path, what)
    if not isinstance(doc, dict):
        raise FormatError(f"{what} {path} must hold a JSON object, found {type(doc).__name__}")
    found = doc.get("format")
    if found != fmt:
        raise FormatError(f"{path} is not a {what} (format is {found!r}, expected {fmt!r})")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise FormatError(f"{what} {path} has no valid integer 'version'")
    if version > max_version:
        raise FormatError(
            f"{what} {path} is version {version}, written by a newer ReflectLab; "
            f"this one reads up to version {max_version}: update ReflectLab"
        )
    return doc


def require(doc: dict, key: str, path: PathLike, what: str) -> Any:
    """Return ``doc[key]`` or raise a :class:`FormatError` naming the key."""
    if key not in doc:
        raise FormatError(f"{what} {path} lacks the required key {key!r}")
    return doc[key]


def float_vector(value: Any, length: int, name: str, path: PathLike) -> np.ndarray:
    """Parse a list of ``length`` finite numbers, with a clear error otherwise."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise FormatError(f"{path}: {name} must be a list of {length} numbers") from None
    if arr.shape != (length,) or not np.all(np.isfinite(arr)):
        raise FormatError(f"{path}: {name} must be a list of {length} finite numbers, found {value!r}")
    return arr
