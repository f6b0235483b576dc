"""Plug-ins: the entry points an entry-point group has in the installed packages' metadata.

The one lookup behind the digitizer backends (``reflectlab.digitizer_backends``,
:mod:`reflectlab.core.digitizer.backend`) and the export writers
(``reflectlab.exporters``, :mod:`reflectlab.core.io.export.registry`).  What a group's
entry points must load, and what is done with one that does not, is the caller's.
"""
from __future__ import annotations

from importlib import metadata


def entry_points(group: str) -> list:
    """The ``importlib.metadata.EntryPoint`` objects of ``group`` (each with ``name``, ``value``, ``load()``)."""
    eps = metadata.entry_points()
    if hasattr(eps, "select"):
        return list(eps.select(group=group))
    return list(eps.get(group, ()))  # Python 3.8/3.9's dict form
