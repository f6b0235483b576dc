"""Progress reporting and cooperative cancellation for long operations.

Long functions in the core take two optional keyword arguments:

``progress``
    a callable ``progress(fraction, message)`` with ``fraction`` in [0, 1];
    called from the worker's thread (a GUI marshals it to its own thread).
``cancel``
    a :class:`CancelToken`; the function calls :meth:`CancelToken.check`
    between chunks of work, which raises :class:`~reflectlab.core.errors.Cancelled`.

Cancellation is cooperative: code that never checks cannot be stopped, so loops
are chunked (e.g. rays in batches) and check between chunks.
"""
from __future__ import annotations

import threading
from typing import Callable, Optional

from .errors import Cancelled

ProgressFn = Callable[[float, str], None]


class CancelToken:
    """A thread-safe flag that a long operation polls.

    Examples
    --------
    >>> token = CancelToken()
    >>> token.cancel()
    >>> token.cancelled
    True
    """

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        """Ask the operation to stop at its next check."""
        self._event.set()

    @property
    def cancelled(self) -> bool:
        """Whether :meth:`cancel` has been called."""
        return self._event.is_set()

    def check(self) -> None:
        """Raise :class:`Cancelled` if cancellation was requested."""
        if self._event.is_set():
            raise Cancelled("cancelled by the user")


def check(cancel: Optional[CancelToken]) -> None:
    """Raise :class:`Cancelled` if ``cancel`` is set; accept ``None``."""
    if cancel is not None:
        cancel.check()


def report(progress: Optional[ProgressFn], fraction: float, message: str = "") -> None:
    """Call ``progress`` if given, with ``fraction`` clipped to [0, 1]."""
    if progress is not None:
        progress(min(1.0, max(0.0, float(fraction))), message)


def sub_progress(progress: Optional[ProgressFn], start: float, stop: float) -> Optional[ProgressFn]:
    """A progress callable mapping [0, 1] onto [start, stop] of ``progress``.

    Used when one operation is a stage of a longer one.
    """
    if progress is None:
        return None

    def _mapped(fraction: float, message: str = "") -> None:
        progress(start + (stop - start) * min(1.0, max(0.0, fraction)), message)

    return _mapped
