"""Selection-tool state shared by the photo and 3D views (tool, add/subtract mode, brush radius)."""
from __future__ import annotations

import numpy as np

#: The two ops of a selection drag (Ctrl at the press turns add into subtract).
MODES = ("add", "subtract")


class SelectionToolMixin:
    """The default op and the brush radius of a view's selection tools.

    A view sets ``self._tool``, ``self._mode`` and ``self._brush_radius_px`` in its
    ``__init__``; :meth:`_brush_radius_changed` lets it follow a new radius.
    """

    def tool(self) -> str:
        """The current tool name."""
        return self._tool

    def set_mode(self, mode: str) -> None:
        """Default op of a drag: ``"add"`` or ``"subtract"`` (Ctrl at the press subtracts)."""
        if mode not in MODES:
            raise ValueError(f"unknown selection mode {mode!r}: use add or subtract")
        self._mode = mode

    def mode(self) -> str:
        """The default op of a drag."""
        return self._mode

    def set_brush_radius_px(self, radius_px: float) -> None:
        """Brush radius in pixels (image pixels in the photo view, logical screen pixels in the 3D view)."""
        r = float(radius_px)
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"brush radius {radius_px!r} is not a non-negative number of pixels")
        self._brush_radius_px = r
        self._brush_radius_changed(r)

    def brush_radius_px(self) -> float:
        """The brush radius in pixels."""
        return self._brush_radius_px

    def _brush_radius_changed(self, radius_px: float) -> None:
        """Hook for views that draw the brush."""
