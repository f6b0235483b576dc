"""Advisory locks held for as long as a process lives: who has a session open, which autosave slot is whose.

A :class:`ProcessLock` is a small file locked with ``flock`` (``msvcrt.locking``
on Windows) and holding the owner's pid, host and start time.  The
operating system drops the lock when the process ends, however it ends
(kill -9 included), so a lock is never stale; the file's text only names the
holder in messages.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import socket
from pathlib import Path
from typing import Optional, Union

PathLike = Union[str, os.PathLike]

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None
    import msvcrt


def _try_lock(fd: int) -> bool:
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        else:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    except OSError:
        return False
    return True


def _unlock(fd: int) -> None:
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_UN)
        else:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
    except OSError:
        pass


def _read_owner(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text("utf-8")[:4096] or "{}")
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
        return {}
    return doc if isinstance(doc, dict) else {}


def describe(owner: dict) -> str:
    """'process 1234 on host lab-pc since 2026-12-16T18:00:00Z' (what is known of it)."""
    parts = [f"process {owner.get('pid', '?')}"]
    if owner.get("host"):
        parts.append(f"on {owner['host']}")
    if owner.get("since"):
        parts.append(f"since {owner['since']}")
    return " ".join(str(p) for p in parts)


#: Lock files this process holds (resolved paths).
_HELD: set = set()


class ProcessLock:
    """An exclusive advisory lock on ``path``, held by this process until :meth:`release` or its end."""

    def __init__(self, path: PathLike) -> None:
        self.path = Path(path)
        self._fd: Optional[int] = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> Optional[dict]:
        """Take the lock; return None on success, else what is known of the holder (pid, host, since)."""
        if self._fd is not None:
            return None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        if not _try_lock(fd):
            os.close(fd)
            return _read_owner(self.path) or {"pid": "?"}
        owner = {"pid": os.getpid(), "host": socket.gethostname(),
                 "since": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
        data = (json.dumps(owner) + "\n").encode()
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, data)
        self._fd = fd
        _HELD.add(self.path.resolve())
        return None

    def release(self) -> None:
        """Give the lock up (the file stays: removing it would race with a new holder)."""
        if self._fd is not None:
            _HELD.discard(self.path.resolve())
            _unlock(self._fd)
            os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order
        try:
            self.release()
        except Exception:
            pass


def holder(path: PathLike) -> Optional[dict]:
    """What is known of the process holding the lock at ``path``, or None when no other process holds it."""
    path = Path(path)
    if not path.is_file():
        return None
    owner = _read_owner(path)
    if owner.get("pid") == os.getpid() and owner.get("host") == socket.gethostname():
        return None
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return None
    try:
        if _try_lock(fd):
            _unlock(fd)
            return None
        return owner or {"pid": "?"}
    finally:
        os.close(fd)


def is_held(path: PathLike) -> bool:
    """Whether any process, this one included, holds the lock at ``path``."""
    path = Path(path)
    if path.resolve() in _HELD:
        return True
    if not path.is_file():
        return False
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        if _try_lock(fd):
            _unlock(fd)
            return False
        return True
    finally:
        os.close(fd)
