"""A drawing of how to place the three calibration cylinders (the wizard's instructions).

Two views of the bench as the user sets it up: from the digitizer (front: one
cylinder upright, two tilted about 20 degrees either way, so that no two axes
are parallel) and from above (top: the cylinders spread sideways and in depth,
not in one line), with the lamp and the digitizer marked.  It is a plain
painted widget, no data: the wizard shows it beside the instructions.
"""
from __future__ import annotations

import math
from typing import Optional

from PySide6.QtCore import QPointF, QRectF, Qt
from PySide6.QtGui import QBrush, QColor, QFont, QPainter, QPen, QPolygonF
from PySide6.QtWidgets import QSizePolicy, QWidget

#: The tilt the drawing shows (and the instructions recommend), degrees.
TILT_DEG = 20.0

_CYL = QColor(150, 160, 175)
_EDGE = QColor(60, 66, 80)
_STREAK = QColor(255, 250, 220)
_LAMP = QColor(255, 200, 40)
_TEXT = QColor(30, 30, 30)


class CylinderLayoutDiagram(QWidget):
    """Front and top views of a good cylinder layout, with the lamp and the digitizer."""

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.setMinimumSize(360, 190)
        self.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Preferred)

    def _cylinder(self, p: QPainter, base: QPointF, tilt_deg: float, height: float, width: float) -> None:
        a = math.radians(tilt_deg)
        up = QPointF(math.sin(a), -math.cos(a))
        side = QPointF(math.cos(a), math.sin(a))
        h = width / 2.0
        top = base + up * height
        body = QPolygonF([base - side * h, base + side * h, top + side * h, top - side * h])
        p.setPen(QPen(_EDGE, 1.5))
        p.setBrush(QBrush(_CYL))
        p.drawPolygon(body)
        # the highlight streak runs along the axis, off-centre towards the lamp (left)
        p.setPen(QPen(_STREAK, 3.0))
        p.drawLine(base - side * (0.35 * h) + up * (0.08 * height), top - side * (0.35 * h) - up * (0.08 * height))

    def paintEvent(self, ev) -> None:  # noqa: N802
        p = QPainter(self)
        p.setRenderHint(QPainter.Antialiasing)
        p.fillRect(self.rect(), QColor(248, 248, 246))
        w, h = self.width(), self.height()
        f = QFont(self.font())
        f.setPointSizeF(max(7.5, f.pointSizeF() * 0.9))
        p.setFont(f)
        half = w / 2.0
        # -- front view (as the digitizer sees the bench)
        p.setPen(_TEXT)
        p.drawText(QRectF(0, 4, half, 18), Qt.AlignHCenter, "from the digitizer")
        ground = h - 28.0
        cyl_h = max(40.0, h - 80.0)
        cyl_w = max(10.0, half / 12.0)
        for frac, tilt in ((0.25, 0.0), (0.5, -TILT_DEG), (0.75, TILT_DEG)):
            self._cylinder(p, QPointF(half * frac, ground), tilt, cyl_h, cyl_w)
        p.setPen(_TEXT)
        p.drawText(QRectF(0, ground + 4, half, 18), Qt.AlignHCenter,
                   f"one upright, two tilted ~{TILT_DEG:.0f}° either way")
        # -- top view (from above: digitizer at the bottom, lamp to the left)
        x0 = half
        p.setPen(QPen(QColor(200, 200, 200), 1))
        p.drawLine(QPointF(x0, 8), QPointF(x0, h - 8))
        p.setPen(_TEXT)
        p.drawText(QRectF(x0, 4, half, 18), Qt.AlignHCenter, "from above")
        cam = QPointF(x0 + half * 0.5, h - 30)
        p.setBrush(QBrush(QColor(90, 90, 100)))
        p.drawRect(QRectF(cam.x() - 14, cam.y() - 6, 28, 12))
        p.drawText(QRectF(cam.x() - 60, cam.y() + 7, 120, 16), Qt.AlignHCenter, "digitizer")
        lamp = QPointF(x0 + half * 0.12, h * 0.42)
        p.setBrush(QBrush(_LAMP))
        p.setPen(QPen(_EDGE, 1))
        p.drawEllipse(lamp, 7, 7)
        p.drawText(QRectF(lamp.x() - 30, lamp.y() + 9, 60, 16), Qt.AlignHCenter, "lamp")
        r = max(5.0, cyl_w / 2.0)
        spots = (QPointF(x0 + half * 0.34, h * 0.30), QPointF(x0 + half * 0.56, h * 0.46),
                 QPointF(x0 + half * 0.80, h * 0.26))
        p.setBrush(QBrush(_CYL))
        for s in spots:
            p.drawEllipse(s, r, r)
        p.setPen(QPen(QColor(120, 120, 120), 1, Qt.DashLine))
        for a, b in ((spots[0], spots[1]), (spots[1], spots[2])):
            p.drawLine(a, b)
        p.setPen(_TEXT)
        p.drawText(QRectF(x0 + 6, h * 0.58, half - 12, 36), Qt.AlignHCenter | Qt.TextWordWrap,
                   "spread sideways and in depth, not in one line; each shows its streak")
        p.end()
