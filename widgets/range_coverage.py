"""A bar of the distance range the light-colour calibration needs and what the plate scans cover.

The horizontal axis is the distance r from the lamp in mm.  The required
(working) range is a grey band; each plate scan's usable pixels cover an
interval drawn in green above it; the parts of the required range no scan
covers yet are hatched red.  Plain data in (:meth:`set_data`), no knowledge of
scans or fits.
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

from PySide6.QtCore import QRectF, Qt
from PySide6.QtGui import QBrush, QColor, QPainter, QPen
from PySide6.QtWidgets import QSizePolicy, QWidget

Interval = Tuple[float, float]


class RangeCoverageBar(QWidget):
    """Required range of r (mm), intervals covered per scan, and the missing parts."""

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.required: Optional[Interval] = None
        self.scans: list = []
        self.missing: list = []
        self.setMinimumHeight(64)
        self.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Fixed)

    def set_data(self, required_mm: Optional[Interval], scan_ranges_mm: Sequence[Interval],
                 missing_mm: Sequence[Interval]) -> None:
        """Show the required range, one covered interval per scan, and the missing sub-ranges (all mm)."""
        self.required = None if required_mm is None else (float(required_mm[0]), float(required_mm[1]))
        self.scans = [(float(a), float(b)) for a, b in scan_ranges_mm]
        self.missing = [(float(a), float(b)) for a, b in missing_mm]
        self.update()

    def _axis(self) -> Interval:
        vals = [x for iv in self.scans + ([self.required] if self.required else []) for x in iv]
        if not vals:
            return 0.0, 1000.0
        lo, hi = min(vals), max(vals)
        pad = 0.05 * max(hi - lo, 1.0)
        return lo - pad, hi + pad

    def paintEvent(self, ev) -> None:  # noqa: N802
        p = QPainter(self)
        p.setRenderHint(QPainter.Antialiasing)
        w, h = float(self.width()), float(self.height())
        p.fillRect(self.rect(), QColor(250, 250, 250))
        lo, hi = self._axis()
        left, right = 8.0, w - 8.0

        def x(r: float) -> float:
            return left + (right - left) * (r - lo) / max(hi - lo, 1e-9)

        band_y, band_h = h - 34.0, 12.0
        if self.required is not None:
            a, b = self.required
            p.fillRect(QRectF(x(a), band_y, x(b) - x(a), band_h), QColor(200, 200, 200))
            for m0, m1 in self.missing:
                p.fillRect(QRectF(x(m0), band_y, x(m1) - x(m0), band_h), QBrush(QColor(220, 40, 40), Qt.BDiagPattern))
                p.setPen(QPen(QColor(200, 30, 30), 1))
                p.drawRect(QRectF(x(m0), band_y, x(m1) - x(m0), band_h))
        row_h = max(3.0, min(8.0, (band_y - 6.0) / max(len(self.scans), 1) - 2.0))
        for i, (a, b) in enumerate(self.scans):
            y = 4.0 + i * (row_h + 2.0)
            p.fillRect(QRectF(x(a), y, max(x(b) - x(a), 2.0), row_h), QColor(40, 160, 70))
        # the r axis with ticks every 100 mm (or coarser)
        p.setPen(QPen(QColor(60, 60, 60), 1))
        p.drawLine(int(left), int(h - 20), int(right), int(h - 20))
        span = hi - lo
        step = 100.0 if span < 1200 else 250.0
        t = step * (int(lo // step) + 1)
        while t < hi and x(t) < right - 75:   # no tick label under the axis title
            p.drawLine(int(x(t)), int(h - 22), int(x(t)), int(h - 18))
            p.drawText(QRectF(x(t) - 30, h - 18, 60, 16), Qt.AlignHCenter, f"{t:.0f}")
            t += step
        p.drawText(QRectF(right - 60, h - 18, 60, 16), Qt.AlignRight, "r (mm)")
        p.end()
