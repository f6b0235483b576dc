"""PreviewView: photo | render | difference side by side, with synchronised zoom/pan and error figures.

The three panes are :class:`~reflectlab.widgets.photo_view.PhotoView` s (tool
``"none"``); zooming or panning any of them moves the other two to the same
view state.  The difference pane shows ``render - photo`` (mean over the
channels, in image codes) on a diverging map: black = equal, red = the render
is brighter, blue = darker, full colour at :meth:`diff_scale` codes (the 99th
percentile of ``|difference|`` unless fixed with :meth:`set_diff_scale`).

The view computes its own figures in codes over the compared pixels (those in
the mask, if one was set, and rendered, if the caller said which are): RMSE
and max of the per-channel difference.  :meth:`set_metrics` adds the caller's
figures (e.g. in linear intensity) to the text; keys ``rmse_linear``,
``max_linear``, ``rmse_codes``, ``max_codes`` get their units, ``rmse`` /
``max`` take the ``units`` key, any other key is shown as ``key: value``.
"""
from __future__ import annotations

from functools import partial
from typing import Optional

import numpy as np
from PySide6.QtCore import Qt, QTimer
from PySide6.QtWidgets import QGridLayout, QLabel, QWidget

from .overlay_colors import to_display_rgb8
from .photo_view import PhotoView

_UNITS = {"linear": "linear intensity", "codes": "codes"}


def diverging_rgb(diff: np.ndarray, scale: float, valid: Optional[np.ndarray] = None) -> np.ndarray:
    """(H, W, 3) uint8: black at 0, red for positive, blue for negative, saturated at ``+-scale``."""
    t = np.clip(np.nan_to_num(diff / max(float(scale), 1e-12)), -1.0, 1.0)
    out = np.zeros(diff.shape + (3,), dtype=np.float64)
    pos, neg = np.maximum(t, 0.0), np.maximum(-t, 0.0)
    out[..., 0] = 255 * pos + 60 * neg
    out[..., 1] = 70 * pos + 110 * neg
    out[..., 2] = 40 * pos + 255 * neg
    rgb = np.clip(np.round(out), 0, 255).astype(np.uint8)
    if valid is not None:
        rgb[~valid] = (45, 45, 45)   # not compared: neutral grey, unlike "no difference" black
    return rgb


def format_metrics(metrics: dict) -> str:
    """One line of error figures with units (see the module docstring for the keys)."""
    parts = []
    units = metrics.get("units")
    for key, value in metrics.items():
        if key == "units":
            continue
        name, _, kind = key.partition("_")
        if kind in _UNITS and name in ("rmse", "max", "mean", "bias"):
            parts.append(f"{name.upper() if name == 'rmse' else name} {value:.4g} {_UNITS[kind]}")
        elif key in ("rmse", "max") and units:
            parts.append(f"{key.upper() if key == 'rmse' else key} {value:.4g} {units}")
        elif isinstance(value, float):
            parts.append(f"{key}: {value:.4g}")
        else:
            parts.append(f"{key}: {value}")
    return ", ".join(parts)


class PreviewView(QWidget):
    """Photo | render | difference, with synchronised zoom and pan and error figures."""

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.photo_view = PhotoView(self)
        self.render_view = PhotoView(self)
        self.diff_view = PhotoView(self)
        self._titles = [QLabel("photo"), QLabel("render"), QLabel("difference (render - photo)")]
        self._metrics_label = QLabel("")
        self._metrics_label.setWordWrap(True)
        self._metrics_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        grid = QGridLayout(self)
        grid.setContentsMargins(2, 2, 2, 2)
        for i, (title, view) in enumerate(zip(self._titles, self.views())):
            title.setAlignment(Qt.AlignmentFlag.AlignCenter)
            grid.addWidget(title, 0, i)
            grid.addWidget(view, 1, i)
            grid.setColumnStretch(i, 1)
            view.zoomChanged.connect(partial(self._sync_from, view))
        grid.addWidget(self._metrics_label, 2, 0, 1, 3)
        grid.setRowStretch(1, 1)
        self._photo: Optional[np.ndarray] = None
        self._render: Optional[np.ndarray] = None
        self._rendered: Optional[np.ndarray] = None
        self._mask: Optional[np.ndarray] = None
        self._fixed_scale: Optional[float] = None
        self._scale = 1.0
        self._metrics: dict = {}
        self._figures: dict = {}
        self._syncing = False

    def resizeEvent(self, ev):  # noqa: N802
        super().resizeEvent(ev)
        QTimer.singleShot(0, self, self._resync)

    def showEvent(self, ev):  # noqa: N802
        super().showEvent(ev)
        QTimer.singleShot(0, self, self._resync)

    def _resync(self) -> None:
        """After a resize the photo fits itself to its pane (unless the user zoomed); the render and the
        difference follow it, so that the three stay at the same zoom and place."""
        src = self.photo_view
        if src.image_shape() is None:
            return
        if not src._user_zoomed:
            src.fit_to_window()
        state = src.view_state()
        for view in (self.render_view, self.diff_view):
            if view.image_shape() is not None:
                view.set_view_state(state)

    def views(self):
        """The three panes: photo, render, difference."""
        return [self.photo_view, self.render_view, self.diff_view]

    # -- data ------------------------------------------------------------------
    def set_photo(self, rgb: Optional[np.ndarray]) -> None:
        """The scan's photo, (H, W, 3) uint8 (or None)."""
        self._photo = None if rgb is None else to_display_rgb8(rgb)
        self.photo_view.set_image(self._photo)
        self._update_diff()

    def set_render(self, rgb: Optional[np.ndarray], rendered: Optional[np.ndarray] = None,
                   fraction: Optional[float] = None) -> None:
        """The render, (H, W, 3) uint8; call again as it progresses.

        Parameters
        ----------
        rendered : (H, W) bool, optional
            Pixels rendered so far (default: all); only they are compared.
        fraction : float, optional
            Progress of the render, shown in the pane's title.
        """
        self._render = None if rgb is None else to_display_rgb8(rgb)
        self._rendered = None if rendered is None else np.asarray(rendered, dtype=bool)
        self.render_view.set_image(self._render)
        self._titles[1].setText("render" if fraction is None or fraction >= 1.0
                                else f"render ({100.0 * float(fraction):.0f} %)")
        if self._render is not None and self._photo is not None:
            self.render_view.set_view_state(self.photo_view.view_state())
        self._update_diff()

    def set_mask(self, mask: Optional[np.ndarray]) -> None:
        """Compare only the pixels of this (H, W) bool mask (e.g. the regions with materials); None = all."""
        self._mask = None if mask is None else np.asarray(mask, dtype=bool)
        self._update_diff()

    def set_diff_scale(self, codes: Optional[float]) -> None:
        """Fix the full-colour difference in codes (None: automatic, 99th percentile)."""
        self._fixed_scale = None if codes is None else float(codes)
        self._update_diff()

    def set_metrics(self, metrics: Optional[dict]) -> None:
        """The caller's error figures (e.g. ``{"rmse_linear": 0.004, "max_linear": 0.03}``), shown as text."""
        self._metrics = dict(metrics or {})
        self._update_text()

    # -- results -----------------------------------------------------------------
    def compared_pixels(self) -> Optional[np.ndarray]:
        """(H, W) bool of the pixels compared, or None without both images."""
        if self._photo is None or self._render is None or self._photo.shape != self._render.shape:
            return None
        valid = np.ones(self._photo.shape[:2], dtype=bool)
        if self._mask is not None and self._mask.shape == valid.shape:
            valid &= self._mask
        if self._rendered is not None and self._rendered.shape == valid.shape:
            valid &= self._rendered
        return valid

    def difference(self) -> Optional[np.ndarray]:
        """(H, W) float: render - photo, mean over the channels, in codes (NaN where not compared)."""
        valid = self.compared_pixels()
        if valid is None:
            return None
        d = self._render.astype(np.float64).mean(axis=2) - self._photo.astype(np.float64).mean(axis=2)
        d[~valid] = np.nan
        return d

    def error_figures(self) -> dict:
        """``{"rmse_codes", "max_codes", "pixels"}`` over the compared pixels (per-channel differences)."""
        return dict(self._figures)

    def diff_scale(self) -> float:
        return self._scale

    def metrics_text(self) -> str:
        return self._metrics_label.text()

    # -- internals ----------------------------------------------------------------
    def _update_diff(self) -> None:
        valid = self.compared_pixels()
        if valid is None:
            self.diff_view.set_image(None)
            self._figures = {}
            self._update_text()
            return
        d = self.difference()
        dc = self._render.astype(np.float64) - self._photo.astype(np.float64)
        n = int(valid.sum())
        if n:
            e = dc[valid]
            self._figures = {"rmse_codes": float(np.sqrt(np.mean(e * e))), "max_codes": float(np.max(np.abs(e))),
                             "pixels": n}
            auto = float(np.percentile(np.abs(d[valid]), 99))
        else:
            self._figures = {"pixels": 0}
            auto = 1.0
        self._scale = self._fixed_scale if self._fixed_scale is not None else max(auto, 1.0)
        self.diff_view.set_image(diverging_rgb(np.nan_to_num(d), self._scale, valid))
        if self.photo_view.image_shape() is not None:
            self.diff_view.set_view_state(self.photo_view.view_state())
        self._update_text()

    def _update_text(self) -> None:
        lines = []
        f = self._figures
        if f.get("pixels"):
            lines.append(f"photo vs render over {f['pixels']} pixels: RMSE {f['rmse_codes']:.2f} codes, "
                         f"max {f['max_codes']:.0f} codes; difference map full colour at "
                         f"+-{self._scale:.1f} codes (red: render brighter, blue: darker)")
        elif f:
            lines.append("no pixels to compare (the mask and the rendered pixels do not overlap)")
        if self._metrics:
            lines.append(format_metrics(self._metrics))
        self._metrics_label.setText("\n".join(lines))

    def _sync_from(self, source: PhotoView, state: dict) -> None:
        if self._syncing:
            return
        self._syncing = True
        try:
            for view in self.views():
                if view is not source and view.image_shape() is not None:
                    view.set_view_state(state)
        finally:
            self._syncing = False
