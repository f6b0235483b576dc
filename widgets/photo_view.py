"""PhotoView: the scan's colour image with region and class overlays, selectable.

A :class:`QGraphicsView` shows the image; scene coordinates are image pixels,
pixel ``(u, v)`` covering ``[u, u + 1) x [v, v + 1)``.  Selections are turned
into masks by :mod:`reflectlab.core.model.selection` in pixel-index units (pixel
centre at ``(u, v)``), so a box or lasso selects the pixels whose centres it
encloses and a brush the pixels whose centres lie within its radius of the
stroke.

The view knows nothing of sessions: it shows what it is given and emits what
the user did.  Signals:

``selectionEdited(object delta, str op)``
    on mouse release after a box / lasso / brush drag: ``delta`` is an
    ``(H, W)`` bool mask, ``op`` is ``"add"`` or ``"subtract"`` (Ctrl held at
    the press, or :meth:`set_mode` ``("subtract")``).  Not emitted for an
    empty delta.
``pixelClicked(int u, int v)``
    left click (press and release within a few pixels) on the image with
    tool ``"none"``.
``pixelHovered(int u, int v)``
    the pixel under the cursor (``-1, -1`` outside the image).
``zoomChanged(object state)``
    after the user zoomed (wheel) or panned; ``state`` is :meth:`view_state`.
    Programmatic :meth:`set_view_state` does not emit, so views synchronised
    through this signal cannot loop.

A heat map (:meth:`set_heatmap`: one float per pixel, NaN = none) is drawn
over the other overlays in the colours of :func:`heat_rgba`, with a colour
bar in the view's top-right corner that states what the values are.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np
from PySide6.QtCore import QPoint, QPointF, QRectF, Qt, Signal
from PySide6.QtGui import (QBrush, QColor, QFont, QFontMetrics, QImage, QLinearGradient, QPainter, QPainterPath, QPen,
                           QPixmap, QTransform)
from PySide6.QtWidgets import (QFrame, QGraphicsEllipseItem, QGraphicsPathItem, QGraphicsPixmapItem,
                               QGraphicsScene, QGraphicsView, QVBoxLayout, QWidget)

from reflectlab.core.model.selection import box_mask, brush_mask, polygon_mask

from .selection_tools import SelectionToolMixin
from .overlay_colors import MARKER_COLOR, overlay_rgba, to_display_rgb8

TOOLS = ("none", "box", "lasso", "brush")
#: A press and release closer than this (widget pixels) is a click, not a drag.
CLICK_SLOP_PX = 4
ZOOM_STEP = 1.25
ZOOM_RANGE = (0.02, 200.0)


#: Anchors of the heat map's colour scale (inferno-like: dark purple -> red -> orange -> pale yellow),
#: far from the region tint and the class colours.
HEAT_ANCHORS = np.array([(0, 0, 4), (87, 16, 110), (188, 55, 84), (249, 142, 9), (252, 255, 164)], np.float64)
#: Opacity of the heat map over the photo colours.
HEAT_ALPHA = 0.85


def heat_colors(t: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours of values ``t`` in [0, 1] on the heat scale (clipped)."""
    t = np.clip(np.nan_to_num(np.asarray(t, np.float64)), 0.0, 1.0)
    x = t * (len(HEAT_ANCHORS) - 1)
    i = np.minimum(x.astype(np.int64), len(HEAT_ANCHORS) - 2)
    f = (x - i)[..., None]
    return np.round(HEAT_ANCHORS[i] * (1 - f) + HEAT_ANCHORS[i + 1] * f).astype(np.uint8)


def heat_rgba(values: np.ndarray, vmax: float) -> np.ndarray:
    """(H, W, 4) uint8 RGBA of a heat map: 0..``vmax`` on the heat scale, NaN transparent."""
    v = np.asarray(values, np.float64)
    out = np.zeros(v.shape + (4,), np.uint8)
    has = np.isfinite(v)
    out[has, :3] = heat_colors(v[has] / max(float(vmax), 1e-300))
    out[has, 3] = int(round(255 * HEAT_ALPHA))
    return out


def heat_range(values: np.ndarray) -> float:
    """The top of the colour scale: the 99th percentile of the finite values (a few hot pixels do not
    wash out the rest), or 1 without any."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 1.0
    top = float(np.percentile(v, 99.0))
    return top if top > 0 else max(float(v.max()), 1e-12)


class HeatLegend(QWidget):
    """The heat map's colour bar: the label (what and in which units) and the scale 0..vmax."""

    def __init__(self, parent: QWidget) -> None:
        super().__init__(parent)
        self.label = ""
        self.vmax = 1.0
        #: a heat map is shown (else the bar keeps its room empty, see PhotoView.reserve_colour_bar)
        self.active = False
        self.setAttribute(Qt.WidgetAttribute.WA_TransparentForMouseEvents)
        self.setFixedSize(250, 62)

    def set_scale(self, label: str, vmax: float) -> None:
        self.label, self.vmax = str(label), float(vmax)
        fm = QFontMetrics(self._font())
        # room for the title, and for "0" and the maximum under the bar, at any font size
        self.setFixedSize(max(180, fm.horizontalAdvance(self.label) + 20,
                              fm.horizontalAdvance(f"0    {self.vmax:.3g}") + 20), 2 * fm.height() + 26)
        self.update()

    def _font(self) -> QFont:
        font = QFont(self.font())
        font.setPointSizeF(max(7.0, font.pointSizeF() * 0.9))
        return font

    def layout_problems(self) -> list:
        """Texts that do not fit (for the GUI tests' geometry check)."""
        if not self.isVisible() or not self.active:
            return []
        fm = QFontMetrics(self._font())
        need = max(fm.horizontalAdvance(self.label), fm.horizontalAdvance(f"0  {self.vmax:.3g}")) + 16
        return [f"colour bar {self.label!r}: needs {need} px, has {self.width()}"] if need > self.width() else []

    def text(self) -> str:
        """What the colour bar says (for tests and tooltips)."""
        return f"{self.label}: 0 - {self.vmax:.3g}"

    def paintEvent(self, ev):  # noqa: N802
        if not self.active:
            return
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(20, 20, 24, 215))
        p.setPen(QColor(235, 235, 235))
        p.setFont(self._font())
        fm = p.fontMetrics()
        w, line = self.width(), fm.height()
        p.drawText(8, 4 + fm.ascent(), self.label)
        grad = QLinearGradient(8, 0, w - 8, 0)
        for k, rgb in enumerate(HEAT_ANCHORS):
            grad.setColorAt(k / (len(HEAT_ANCHORS) - 1), QColor(*(int(c) for c in rgb)))
        bar_top = 6 + line
        p.fillRect(8, bar_top, w - 16, 12, QBrush(grad))
        base = bar_top + 14 + fm.ascent()
        p.drawText(8, base, "0")
        top = f"{self.vmax:.3g}"
        p.drawText(w - 8 - fm.horizontalAdvance(top), base, top)
        p.end()


def rgb_to_qimage(rgb: np.ndarray) -> QImage:
    """A deep-copied QImage of an (H, W, 3) uint8 or (H, W, 4) uint8 RGBA array."""
    arr = np.ascontiguousarray(rgb)
    h, w = arr.shape[:2]
    fmt = QImage.Format.Format_RGBA8888 if arr.shape[2] == 4 else QImage.Format.Format_RGB888
    img = QImage(arr.data, w, h, arr.strides[0], fmt)
    return img.copy()  # the QImage must not outlive `arr`'s buffer


class _Canvas(QGraphicsView):
    """The graphics view; forwards mouse and wheel events to its PhotoView."""

    def __init__(self, owner: "PhotoView") -> None:
        super().__init__(owner)
        self._owner = owner
        self.setFrameShape(QFrame.Shape.NoFrame)
        self.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.setVerticalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.setTransformationAnchor(QGraphicsView.ViewportAnchor.NoAnchor)
        self.setResizeAnchor(QGraphicsView.ViewportAnchor.AnchorViewCenter)
        self.setDragMode(QGraphicsView.DragMode.NoDrag)
        self.setMouseTracking(True)
        self.setBackgroundBrush(QBrush(QColor(40, 40, 44)))

    def mousePressEvent(self, ev):  # noqa: N802
        self._owner._on_press(ev)

    def mouseMoveEvent(self, ev):  # noqa: N802
        self._owner._on_move(ev)

    def mouseReleaseEvent(self, ev):  # noqa: N802
        self._owner._on_release(ev)

    def wheelEvent(self, ev):  # noqa: N802
        self._owner._on_wheel(ev)

    def resizeEvent(self, ev):  # noqa: N802
        super().resizeEvent(ev)
        self._owner._on_resize()


class PhotoView(SelectionToolMixin, QWidget):
    """The colour image with region + class overlays, markers, selection tools, zoom and pan."""

    selectionEdited = Signal(object, str)
    pixelClicked = Signal(int, int)
    pixelHovered = Signal(int, int)
    zoomChanged = Signal(object)

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self._scene = QGraphicsScene(self)
        self._view = _Canvas(self)
        self._view.setProperty("pans", True)   # a zoomed image scrolls sideways on purpose
        self._view.setScene(self._scene)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self._view)

        self._image_item = QGraphicsPixmapItem()
        self._image_item.setTransformationMode(Qt.TransformationMode.FastTransformation)
        self._overlay_item = QGraphicsPixmapItem()
        self._overlay_item.setZValue(1)
        self._stroke_item = QGraphicsPathItem()
        self._stroke_item.setZValue(3)
        self._cursor_item = QGraphicsEllipseItem()
        self._cursor_item.setZValue(4)
        self._cursor_item.setVisible(False)
        for item in (self._image_item, self._overlay_item, self._stroke_item, self._cursor_item):
            self._scene.addItem(item)
        self._marker_items: list = []

        self._shape: Optional[Tuple[int, int]] = None
        self._region: Optional[np.ndarray] = None
        self._classes: Optional[np.ndarray] = None
        self._heat: Optional[np.ndarray] = None
        self._heat_vmax = 1.0
        # the colour bar sits under the image, never over it
        self.heat_legend = HeatLegend(self)
        self.heat_legend.setVisible(False)
        self._reserve_bar = False
        lay.addWidget(self.heat_legend, 0, Qt.AlignmentFlag.AlignRight)   # takes no room while hidden
        self._tool = "none"
        self._mode = "add"
        self._brush_radius_px = 5.0
        self._user_zoomed = False
        # drag state
        self._drag: Optional[str] = None          # "select" | "pan" | "click"
        self._drag_op = "add"
        self._press_widget = QPoint()
        self._last_widget = QPoint()
        self._points: List[Tuple[float, float]] = []   # scene coordinates

    # -- public API ----------------------------------------------------------
    @property
    def canvas(self) -> QWidget:
        """The widget that receives the mouse events (the graphics view's viewport)."""
        return self._view.viewport()

    def image_shape(self) -> Optional[Tuple[int, int]]:
        """(H, W) of the image shown, or None."""
        return self._shape

    def set_image(self, rgb: Optional[np.ndarray]) -> None:
        """Show an (H, W, 3) RGB image (uint8; uint16 is scaled for display); None clears the view."""
        if rgb is None:
            self._image_item.setPixmap(QPixmap())
            self._overlay_item.setPixmap(QPixmap())
            self._shape = None
            self._heat = None
            self._hide_legend()
            return
        img8 = to_display_rgb8(rgb)
        new_shape = img8.shape[:2]
        changed = new_shape != self._shape
        self._shape = (int(new_shape[0]), int(new_shape[1]))
        self._image_item.setPixmap(QPixmap.fromImage(rgb_to_qimage(img8)))
        if changed:
            if self._region is not None and self._region.shape != self._shape:
                self._region = None
            if self._classes is not None and self._classes.shape != self._shape:
                self._classes = None
            if self._heat is not None and self._heat.shape != self._shape:
                self._heat = None
                self._hide_legend()
            h, w = self._shape
            # Room to pan well past the edges; the scroll bars are off.
            self._scene.setSceneRect(QRectF(-4.0 * w, -4.0 * h, 9.0 * w, 9.0 * h))
            self._user_zoomed = False
            self.fit_to_window()
        self._update_overlay()

    def set_region(self, mask: Optional[np.ndarray]) -> None:
        """Tint the pixels of an (H, W) bool region mask (None: no region)."""
        self._region = None if mask is None else self._checked(mask, "region mask").astype(bool)
        self._update_overlay()

    def region(self) -> Optional[np.ndarray]:
        """A copy of the (H, W) bool region mask tinted now (None: no region shown)."""
        return None if self._region is None else self._region.copy()

    def set_classes(self, class_map: Optional[np.ndarray]) -> None:
        """Tint the pixels by class code (uint8 (H, W); see overlay_colors.CLASS_COLORS); None hides them."""
        self._classes = None if class_map is None else self._checked(class_map, "class map").astype(np.uint8)
        self._update_overlay()

    def set_heatmap(self, values: Optional[np.ndarray], label: str = "", vmax: Optional[float] = None) -> None:
        """Draw a heat map of (H, W) float ``values`` (NaN: not drawn) over the other overlays.

        ``label`` says what the values are, with their units (the colour bar shows it);
        the scale runs from 0 to ``vmax`` (default :func:`heat_range`).  None hides it.
        """
        if values is None:
            self._heat = None
            self._hide_legend()
        else:
            self._heat = self._checked(values, "heat map").astype(np.float64)
            self._heat_vmax = float(vmax) if vmax is not None else heat_range(self._heat)
            self.heat_legend.set_scale(label, self._heat_vmax)
            self.heat_legend.active = True
            self.heat_legend.update()
            self.heat_legend.setVisible(True)
            self._place_legend()
        self._update_overlay()

    def heatmap(self) -> Optional[Tuple[np.ndarray, float, str]]:
        """(values, vmax, label) of the heat map shown, or None."""
        if self._heat is None:
            return None
        return self._heat, self._heat_vmax, self.heat_legend.label

    def set_markers(self, points_uv: Sequence[Tuple[float, float]]) -> None:
        """Draw a ring-and-cross marker centred on each pixel ``(u, v)`` (replaces the previous ones)."""
        for item in self._marker_items:
            self._scene.removeItem(item)
        self._marker_items = []
        pen = QPen(QColor(*MARKER_COLOR))
        pen.setCosmetic(True)
        pen.setWidthF(2.0)
        for u, v in points_uv:
            x, y = float(u) + 0.5, float(v) + 0.5
            path = QPainterPath()
            r = 3.0
            path.addEllipse(QPointF(x, y), r, r)
            path.moveTo(x - 2 * r, y)
            path.lineTo(x + 2 * r, y)
            path.moveTo(x, y - 2 * r)
            path.lineTo(x, y + 2 * r)
            item = QGraphicsPathItem(path)
            item.setPen(pen)
            item.setZValue(2)
            self._scene.addItem(item)
            self._marker_items.append(item)

    def markers(self) -> List[Tuple[float, float]]:
        """The marker positions ``(u, v)`` shown."""
        out = []
        for item in self._marker_items:
            c = item.path().boundingRect().center()
            out.append((c.x() - 0.5, c.y() - 0.5))
        return out

    def set_tool(self, tool: str) -> None:
        """``"none"`` (click / pan), ``"box"``, ``"lasso"`` or ``"brush"``."""
        if tool not in TOOLS:
            raise ValueError(f"unknown photo-view tool {tool!r}: use one of {', '.join(TOOLS)}")
        self._tool = tool
        self._cancel_drag()
        self._cursor_item.setVisible(False)
        self._view.viewport().setCursor(Qt.CursorShape.ArrowCursor if tool == "none"
                                        else Qt.CursorShape.CrossCursor)


    # view state ------------------------------------------------------------
    def zoom(self) -> float:
        """Widget pixels per image pixel."""
        return float(self._view.transform().m11())

    def view_state(self) -> dict:
        """``{"zoom": widget px per image px, "center_uv": [x, y]}`` (image coordinates of the view centre)."""
        vp = self._view.viewport()
        c = self._view.mapToScene(vp.width() // 2, vp.height() // 2)
        return {"zoom": self.zoom(), "center_uv": [float(c.x()), float(c.y())]}

    def set_view_state(self, state: dict) -> None:
        """Apply a :meth:`view_state` (from this or another view); does not emit ``zoomChanged``."""
        z = float(np.clip(float(state["zoom"]), *ZOOM_RANGE))
        self._view.setTransform(QTransform.fromScale(z, z))
        cx, cy = state["center_uv"]
        self._view.centerOn(QPointF(float(cx), float(cy)))
        self._user_zoomed = True

    def fit_to_window(self) -> None:
        """Zoom so that the whole image fits the view, centred."""
        if self._shape is None:
            return
        h, w = self._shape
        vp = self._view.viewport().size()
        if vp.width() < 2 or vp.height() < 2:
            return
        z = float(np.clip(min(vp.width() / w, vp.height() / h), *ZOOM_RANGE))
        self._view.setTransform(QTransform.fromScale(z, z))
        self._view.centerOn(QPointF(w / 2.0, h / 2.0))

    def zoom_by(self, factor: float, anchor_widget: Optional[QPointF] = None) -> None:
        """Zoom by ``factor`` keeping the image point under ``anchor_widget`` (default: centre) fixed."""
        vp = self._view.viewport()
        if anchor_widget is None:
            anchor_widget = QPointF(vp.width() / 2.0, vp.height() / 2.0)
        before = self._view.mapToScene(anchor_widget.toPoint())
        z = float(np.clip(self.zoom() * factor, *ZOOM_RANGE))
        self._view.setTransform(QTransform.fromScale(z, z))
        after = self._view.mapToScene(anchor_widget.toPoint())
        self._pan_scene(before.x() - after.x(), before.y() - after.y())
        self._user_zoomed = True
        self.zoomChanged.emit(self.view_state())

    def image_to_widget(self, u: float, v: float) -> QPoint:
        """Canvas (widget) position of the centre of pixel ``(u, v)``; for tests and tooltips."""
        return self._view.mapFromScene(QPointF(float(u) + 0.5, float(v) + 0.5))

    def widget_to_image(self, pos) -> Tuple[float, float]:
        """Image coordinates ``(x, y)`` (pixel ``(u, v)`` covers ``[u, u+1) x [v, v+1)``) of a canvas position."""
        p = self._view.mapToScene(QPoint(int(round(pos.x())), int(round(pos.y()))))
        return float(p.x()), float(p.y())

    def grab_image(self) -> np.ndarray:
        """(h, w, 3) uint8 screenshot of the view as shown."""
        img = self.grab().toImage().convertToFormat(QImage.Format.Format_RGB888)
        h, w = img.height(), img.width()
        ptr = img.constBits()
        arr = np.frombuffer(ptr, dtype=np.uint8, count=img.bytesPerLine() * h).reshape(h, img.bytesPerLine())
        return arr[:, :w * 3].reshape(h, w, 3).copy()

    # -- internals ------------------------------------------------------------
    def _checked(self, arr, what: str) -> np.ndarray:
        a = np.asarray(arr)
        if self._shape is None:
            raise ValueError(f"{what} given before an image: call set_image first")
        if a.shape != self._shape:
            raise ValueError(f"{what} has shape {a.shape} but the image is {self._shape}: "
                             "pass a mask in the scan's pixel grid")
        return a

    def _update_overlay(self) -> None:
        if self._shape is None or (self._region is None and self._classes is None and self._heat is None):
            self._overlay_item.setPixmap(QPixmap())
            return
        rgba = overlay_rgba(self._shape, self._region, self._classes)
        if self._heat is not None:
            heat = heat_rgba(self._heat, self._heat_vmax)
            on = heat[..., 3] > 0
            rgba[on] = heat[on]
        self._overlay_item.setPixmap(QPixmap.fromImage(rgb_to_qimage(rgba)))

    def reserve_colour_bar(self, on: bool = True) -> None:
        """Keep the colour bar's room under the image even while no heat map is shown, so that
        switching the heat map on does not shrink (and re-fit) the image."""
        self._reserve_bar = bool(on)
        if on and not self.heat_legend.active:
            self.heat_legend.set_scale("", 1.0)
        self.heat_legend.setVisible(on or self.heat_legend.active)

    def _hide_legend(self) -> None:
        self.heat_legend.active = False
        self.heat_legend.update()
        self.heat_legend.setVisible(self._reserve_bar)

    def _place_legend(self) -> None:
        pass   # the colour bar is laid out under the image (it used to float over its top right corner)

    def resizeEvent(self, ev):  # noqa: N802
        super().resizeEvent(ev)
        self._place_legend()

    def _pan_scene(self, dx: float, dy: float) -> None:
        z = self.zoom()
        self._scroll_widget(dx * z, dy * z)

    def _scroll_widget(self, dx: float, dy: float) -> None:
        # The scroll bars hold the view's offset in whole widget pixels: moving
        # them directly keeps a drag exact (centerOn would round every step).
        hb, vb = self._view.horizontalScrollBar(), self._view.verticalScrollBar()
        hb.setValue(hb.value() + int(round(dx)))
        vb.setValue(vb.value() + int(round(dy)))

    def _on_wheel(self, ev) -> None:
        steps = ev.angleDelta().y() / 120.0
        if steps and self._shape is not None:
            self.zoom_by(ZOOM_STEP ** steps, ev.position())
        ev.accept()

    def _on_resize(self) -> None:
        if not self._user_zoomed:
            self.fit_to_window()

    def _scene_pos(self, ev) -> QPointF:
        p = ev.position()
        return self._view.mapToScene(QPoint(int(round(p.x())), int(round(p.y()))))

    def _pixel_of(self, scene_pos: QPointF) -> Tuple[int, int]:
        if self._shape is None:
            return -1, -1
        u, v = int(np.floor(scene_pos.x())), int(np.floor(scene_pos.y()))
        h, w = self._shape
        if 0 <= u < w and 0 <= v < h:
            return u, v
        return -1, -1

    def _on_press(self, ev) -> None:
        pos = ev.position().toPoint()
        self._press_widget = pos
        self._last_widget = pos
        if ev.button() == Qt.MouseButton.MiddleButton:
            self._drag = "pan"
        elif ev.button() == Qt.MouseButton.LeftButton:
            if self._tool == "none":
                self._drag = "click"
            elif self._shape is not None:
                self._drag = "select"
                ctrl = bool(ev.modifiers() & Qt.KeyboardModifier.ControlModifier)
                self._drag_op = "subtract" if (ctrl or self._mode == "subtract") else "add"
                sp = self._scene_pos(ev)
                self._points = [(sp.x(), sp.y())]
                self._update_stroke()
        ev.accept()

    def _on_move(self, ev) -> None:
        pos = ev.position().toPoint()
        sp = self._scene_pos(ev)
        self.pixelHovered.emit(*self._pixel_of(sp))
        if self._tool == "brush":
            r = self._brush_radius_px
            self._cursor_item.setRect(QRectF(sp.x() - r, sp.y() - r, 2 * r, 2 * r))
            pen = QPen(QColor(255, 255, 255))
            pen.setCosmetic(True)
            self._cursor_item.setPen(pen)
            self._cursor_item.setVisible(True)
        if self._drag == "click" and (pos - self._press_widget).manhattanLength() > CLICK_SLOP_PX:
            self._drag = "pan"   # a drag with tool "none" pans
            self._last_widget = self._press_widget
        if self._drag == "pan":
            d = pos - self._last_widget
            self._scroll_widget(-d.x(), -d.y())
            self.zoomChanged.emit(self.view_state())
        elif self._drag == "select":
            self._points.append((sp.x(), sp.y()))
            self._update_stroke()
        self._last_widget = pos
        ev.accept()

    def _on_release(self, ev) -> None:
        drag, self._drag = self._drag, None
        if drag == "pan":
            # The last move may not have been delivered before the release.
            self._on_move_pan_to(ev.position().toPoint())
        elif drag == "click" and ev.button() == Qt.MouseButton.LeftButton:
            u, v = self._pixel_of(self._scene_pos(ev))
            if u >= 0:
                self.pixelClicked.emit(u, v)
        elif drag == "select":
            sp = self._scene_pos(ev)
            self._points.append((sp.x(), sp.y()))
            delta = self._delta_mask(self._points, (ev.position().toPoint() - self._press_widget).manhattanLength())
            self._points = []
            self._update_stroke()
            if delta is not None and delta.any():
                self.selectionEdited.emit(delta, self._drag_op)
        ev.accept()

    def _on_move_pan_to(self, pos: QPoint) -> None:
        d = pos - self._last_widget
        if d.x() or d.y():
            self._scroll_widget(-d.x(), -d.y())
            self.zoomChanged.emit(self.view_state())
        self._last_widget = pos

    def _delta_mask(self, pts_scene, moved_px: int) -> Optional[np.ndarray]:
        # Scene coordinates -> pixel-index units (pixel centre at integers).
        pts = np.asarray(pts_scene, dtype=np.float64) - 0.5
        shape = self._shape
        if self._tool == "box":
            if moved_px <= CLICK_SLOP_PX:
                return None
            (u0, v0), (u1, v1) = pts[0], pts[-1]
            return box_mask(shape, u0, v0, u1, v1)
        if self._tool == "lasso":
            return polygon_mask(shape, pts)
        if self._tool == "brush":
            return brush_mask(shape, pts, self._brush_radius_px)
        return None

    def _update_stroke(self) -> None:
        path = QPainterPath()
        pts = self._points
        colour = QColor(255, 80, 80) if self._drag_op == "subtract" else QColor(80, 255, 160)
        pen = QPen(colour)
        brush = QBrush(Qt.BrushStyle.NoBrush)
        if pts:
            if self._tool == "box":
                (x0, y0), (x1, y1) = pts[0], pts[-1]
                path.addRect(QRectF(QPointF(x0, y0), QPointF(x1, y1)).normalized())
                pen.setCosmetic(True)
                pen.setStyle(Qt.PenStyle.DashLine)
            elif self._tool == "lasso":
                path.moveTo(*pts[0])
                for p in pts[1:]:
                    path.lineTo(*p)
                path.closeSubpath()
                pen.setCosmetic(True)
                pen.setStyle(Qt.PenStyle.DashLine)
            else:  # brush: a translucent stroke of the brush's width
                path.moveTo(*pts[0])
                for p in pts[1:]:
                    path.lineTo(*p)
                if len(pts) == 1:
                    path.lineTo(pts[0][0] + 1e-3, pts[0][1])
                colour.setAlpha(110)
                pen = QPen(colour, 2 * self._brush_radius_px, Qt.PenStyle.SolidLine,
                           Qt.PenCapStyle.RoundCap, Qt.PenJoinStyle.RoundJoin)
        self._stroke_item.setPen(pen)
        self._stroke_item.setBrush(brush)
        self._stroke_item.setPath(path)

    def _cancel_drag(self) -> None:
        self._drag = None
        self._points = []
        self._update_stroke()
