"""Terminal helpers for the CLI: a progress bar and argument parsers."""
from __future__ import annotations

import sys
import time
from typing import Optional, TextIO

from ..errors import FormatError


class TerminalProgress:
    """A ``progress(fraction, message)`` callable drawing a bar on a terminal.

    Quiet when the stream is not a terminal (piped output stays clean).
    """

    def __init__(self, label: str, stream: Optional[TextIO] = None, width: int = 30) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0
        self._start = time.monotonic()

    def __call__(self, fraction: float, message: str = "") -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if fraction < 1.0 and now - self._last < 0.1:
            return
        self._last = now
        filled = int(round(self.width * fraction))
        bar = "#" * filled + "-" * (self.width - filled)
        text = f"\r{self.label} [{bar}] {100 * fraction:5.1f}% {now - self._start:6.1f}s {message[:40]:<40}"
        self.stream.write(text)
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> "TerminalProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def parse_vector3(text: str, what: str = "value") -> list[float]:
    """Parse ``"X,Y,Z"`` into three floats, with a clear error."""
    parts = [p for p in str(text).replace(" ", "").split(",") if p != ""]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(v == v and abs(v) != float("inf") for v in values):
        raise FormatError(f"{what} must be three numbers X,Y,Z (mm), e.g. 0,0,20; got {text!r}")
    return values
