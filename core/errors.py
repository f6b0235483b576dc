"""Exceptions of the measurement core.

Every error names the thing that is wrong and, where there is one, the remedy
("cylinder 2 shows no highlight streak: turn it ..."), because the message is
what a lab user sees.  All derive from :class:`ReflectLabError`, which the CLI
turns into a one-line message and a non-zero exit status.
"""


class ReflectLabError(Exception):
    """Base class of every error the core raises on purpose."""


class FormatError(ReflectLabError):
    """A file is malformed, of an unknown version, or inconsistent with another."""


class GeometryError(ReflectLabError):
    """The geometry cannot determine what was asked (degenerate layout, too few points)."""


class CalibrationError(ReflectLabError):
    """Calibration data cannot determine the light (position or attenuation)."""


class FitError(ReflectLabError):
    """A reflectance fit has too little usable data."""


class Cancelled(ReflectLabError):
    """The operation was cancelled through its :class:`CancelToken`."""


class LimitError(FormatError):
    """Input (a file's declared size, a requested count) exceeds a documented limit or the memory available."""
