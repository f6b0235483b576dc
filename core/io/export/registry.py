"""Export writers that core describes but does not hold, found by format name.

Some export formats need more than core's dependencies: the VTK scene
(``--format vtk``) needs VTK and pyvista, which core may not import (the
import-linter contract "core loads no GUI toolkit and no VTK").  Their writers
live in packages outside core and are found here by format name, either

* through the entry-point group :data:`ENTRY_POINT_GROUP` of an installed
  package's metadata; ReflectLab's own ``pyproject.toml`` declares the VTK
  scene writer this way::

      [project.entry-points."reflectlab.exporters"]
      vtk = "<module>:write_scene_parts"

* or registered at run time with :func:`register_exporter` (an application
  embedding ReflectLab, a test).

A writer is called as ``writer(path, light, parts) -> Path`` with ``parts`` a
list of ``(Material, ExportMesh)`` pairs and ``light`` the calibrated
:class:`~reflectlab.core.model.light_model.Light`; it checks the file name,
writes atomically and returns the path written.  Which formats exist, and what
they mean, is still :data:`reflectlab.core.pipelines.export.FORMATS`: a writer
registered here only supplies the code for one of them.

Nothing in core names the module that holds a writer (tests/test_core_boundary.py
checks this), so the dependency is visible in the package metadata, not
hidden in a string.
"""
from __future__ import annotations

import re
from typing import Callable, Dict, List

from ...errors import ReflectLabError
from ...plugins import entry_points

#: the entry-point group through which packages supply export writers
ENTRY_POINT_GROUP = "reflectlab.exporters"

_NAME_RE = re.compile(r"^[a-z][a-z0-9_-]*$")
_registered: Dict[str, Callable] = {}


def register_exporter(fmt: str, writer: Callable) -> None:
    """Use ``writer`` for the export format ``fmt`` in this process (before any entry point).

    Parameters
    ----------
    fmt : a format name (lower-case letters, digits, ``-``, ``_``), e.g. ``"vtk"``.
    writer : ``writer(path, light, parts) -> Path`` (see the module docstring).
    """
    if not isinstance(fmt, str) or not _NAME_RE.match(fmt):
        raise ValueError(f"an export format name is lower-case letters, digits, '-' or '_', not {fmt!r}")
    if not callable(writer):
        raise TypeError(f"the writer for {fmt!r} must be callable, not {type(writer).__name__}")
    _registered[fmt] = writer


def _entry_points() -> list:
    return entry_points(ENTRY_POINT_GROUP)


def exporter_entry_points(fmt: str) -> List[str]:
    """The ``module:attribute`` values the installed packages declare for ``fmt`` (distinct, sorted)."""
    return sorted({ep.value for ep in _entry_points() if ep.name == fmt})


def exporter(fmt: str, install: str) -> Callable:
    """The writer of the export format ``fmt``: registered, else loaded from its entry point.

    Parameters
    ----------
    fmt : the format name.
    install : what the user installs to get the writer (``"pip install 'reflectlab[gui]'"``),
        named in the errors.

    Raises
    ------
    ReflectLabError
        no package supplies the writer, two supply different ones, or it does not load
        (a missing dependency: the message says what to install).
    """
    writer = _registered.get(fmt)
    if writer is not None:
        return writer
    values = exporter_entry_points(fmt)
    if not values:
        raise ReflectLabError(
            f"--format {fmt} needs a writer that no installed package supplies (entry-point group "
            f"{ENTRY_POINT_GROUP}): {install}; in a source checkout, install it again (pip install -e '.[gui]') "
            "so that its entry points are registered")
    if len(values) > 1:
        raise ReflectLabError(f"--format {fmt}: several installed packages supply a writer ({', '.join(values)}); "
                              "uninstall all but one")
    ep = next(ep for ep in _entry_points() if ep.name == fmt)
    try:
        writer = ep.load()
    except ImportError as exc:
        raise ReflectLabError(f"--format {fmt} needs more packages: {install} ({exc})") from None
    if not callable(writer):
        raise ReflectLabError(f"--format {fmt}: the entry point {ep.value} is not a writer (not callable)")
    _registered[fmt] = writer
    return writer
