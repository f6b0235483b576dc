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
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from ..errors import FormatError, LimitError
from .textio import read_bounded_bytes

PathLike = Union[str, os.PathLike]
#: Largest JSON document read (bytes); manifests and results are far smaller.
MAX_JSON_BYTES = 256 * 1024 ** 2


def current_umask() -> int:
    """The process's umask, read without changing it where the system allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status", "rb") as fh:
            for line in fh:
                if line.startswith(b"Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    # Elsewhere the only way is to set and restore it (a brief, process-wide change).
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def output_mode(path: PathLike, folder: bool = False) -> int:
    """Permission bits an output at ``path`` gets: those of the file (folder) it replaces, else the umask's.

    New files get ``0o666 & ~umask`` and folders ``0o777 & ~umask``, as any
    program's outputs do; the temporary files and folders of the atomic writes
    are created 0600 / 0700 and would otherwise keep that mode after the rename,
    so nobody else on a shared lab drive could read the results.
    """
    try:
        st = os.stat(path)
    except OSError:
        st = None
    if st is not None and stat.S_ISDIR(st.st_mode) == folder:
        return stat.S_IMODE(st.st_mode)
    return (0o777 if folder else 0o666) & ~current_umask()


def make_temp_folder(target: PathLike) -> Path:
    """A new empty sibling folder of ``target`` to build it in, with the mode ``target`` will have."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    mode = output_mode(target, folder=True)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(target), suffix=".tmp", dir=target.parent))
    os.chmod(tmp, mode)
    return tmp


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file, fsync, rename), with :func:`output_mode`'s mode."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = output_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            if hasattr(os, "fchmod"):
                os.fchmod(fh.fileno(), mode)
            else:  # Windows
                os.chmod(tmp, mode)
            fh.write(data)
            _step("file written")
            fh.flush()
            os.fsync(fh.fileno())
        _step("file synced")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _step("file renamed")
    _fsync_dir(path.parent)


#: Test hook: called with the name of each step of an atomic write (None in use).  The
#: crash-injection tests end the process at each step in turn and check what is left.
_crash_hook = None


def _step(name: str) -> None:
    if _crash_hook is not None:
        _crash_hook(name)


def _temp_prefix(target: Path) -> str:
    # The writer's pid is in the name, so a cleanup can tell a dead writer's leftovers.
    return f".{target.name}.{os.getpid()}."


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    if os.name == "nt":  # os.kill would terminate the process there
        import ctypes

        handle = ctypes.windll.kernel32.OpenProcess(0x1000, False, int(pid))  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return False
        ctypes.windll.kernel32.CloseHandle(handle)
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def remove_stale_temps(target: PathLike) -> list:
    """Remove the temporary files and folders of writes of ``target`` whose writer is gone; return them.

    Writers name their temporaries ``.NAME.<pid>.<random>.tmp``: one left by a
    process that no longer runs (killed mid-write) is garbage; a live
    writer's is left alone.
    """
    target = Path(target)
    removed = []
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return removed
    head = f".{target.name}."
    for p in entries:
        name = p.name
        if not (name.startswith(head) and name.endswith(".tmp")):
            continue
        pid_text = name[len(head):].split(".", 1)[0]
        if not pid_text.isdigit() or _pid_alive(int(pid_text)):
            continue
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except OSError:
            pass
    return removed


def replace_folder(new: PathLike, target: PathLike) -> None:
    """Put the complete folder ``new`` in place of ``target``, crash-consistently.

    Steps (each rename followed by an fsync of the parent folder)::

        new -> .NAME.new            the new tree is complete (marked by its name)
        NAME -> .NAME.old           (if NAME exists)
        .NAME.new -> NAME
        remove .NAME.old

    After a crash at any point :func:`recover_folder` finds either the old
    or the new tree at ``target`` (never nothing, never a mixture); readers
    and writers call it first.  On an exception the old tree is put back.
    """
    new, target = Path(new), Path(target)
    recover_folder(target)
    staged, old = _staged(target), _old(target)
    _fsync_tree(new)
    _step("folder written")
    os.replace(new, staged)
    _fsync_dir(target.parent)
    _step("folder staged")
    had_old = target.exists()
    if had_old:
        os.replace(target, old)
        _fsync_dir(target.parent)
        _step("old folder moved aside")
    try:
        os.replace(staged, target)
    except BaseException:
        if had_old:
            os.replace(old, target)
        shutil.rmtree(staged, ignore_errors=True)
        raise
    _fsync_dir(target.parent)
    _step("folder renamed")
    if had_old:
        shutil.rmtree(old, ignore_errors=True)
        _fsync_dir(target.parent)


def _staged(target: Path) -> Path:
    return target.with_name(f".{target.name}.new")


def _old(target: Path) -> Path:
    return target.with_name(f".{target.name}.old")


def recover_folder(target: PathLike) -> Optional[str]:
    """Finish or undo a :func:`replace_folder` of ``target`` that a crash interrupted.

    Returns what was done (``"restored the new"``, ``"restored the old"``) or
    None when there was nothing to do; leftovers of dead writers are removed
    (:func:`remove_stale_temps`).  A folder that cannot be changed (read-only
    medium) is left as it is.
    """
    target = Path(target)
    staged, old = _staged(target), _old(target)
    done = None
    try:
        if not target.exists():
            if staged.is_dir():
                # the crash fell between moving the old tree aside and renaming the new one in:
                # the new tree is complete (it is staged only once written), so it goes in
                os.replace(staged, target)
                done = "restored the new"
            elif old.is_dir():
                os.replace(old, target)
                done = "restored the old"
            if done:
                _fsync_dir(target.parent)
        for leftover in (staged, old):
            if leftover.exists() and target.exists():
                shutil.rmtree(leftover, ignore_errors=True)
        remove_stale_temps(target)
    except OSError:
        return done
    return done


def _fsync_tree(folder: Path) -> None:
    # Files are fsynced as they are written; the folders' entries are synced here, deepest first.
    dirs = [p for p in folder.rglob("*") if p.is_dir() and not p.is_symlink()]
    for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
        _fsync_dir(d)
    _fsync_dir(folder)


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
    raw = read_bounded_bytes(path, what, MAX_JSON_BYTES, "; not a ReflectLab document")
    return parse_json(raw, f"{what} {path}")


def parse_json(raw: bytes, source: str, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Parse JSON bytes with a :class:`FormatError` naming ``source`` for anything malformed.

    Refused: more than ``max_bytes``, not UTF-8, invalid JSON, nesting deeper
    than Python's parser can follow (which used to surface as a RecursionError
    traceback), and the non-standard ``NaN`` / ``Infinity`` literals (every
    number a ReflectLab file holds is finite).
    """
    if len(raw) > max_bytes:
        raise LimitError(f"{source} is {len(raw)} bytes long, more than the {max_bytes} a JSON document may be")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise FormatError(f"{source} is not UTF-8 text") from None
    try:
        return json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{source} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None
    except _NonFinite as exc:
        raise FormatError(f"{source} holds {exc.args[0]}, which is not a finite number; JSON numbers must be "
                          "finite") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise FormatError(f"{source} is not valid JSON ({str(exc)[:100]})") from None
    except RecursionError:
        raise FormatError(f"{source} is nested too deeply to be a ReflectLab document") from None


class _NonFinite(ValueError):
    pass


def _no_constant(name: str):
    raise _NonFinite(name)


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
