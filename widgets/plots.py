"""Live plots of a reflectance fit (pyqtgraph).

``CosinePlot``     I / L(r) against cos(alpha) per channel, with the fitted
                   lines through the origin (slope Rd, METHOD eq. 2) and the
                   flagged (interreflection) pixels marked with crosses.
``HighlightPlot``  the specular part I_s / L(r) against beta, with the fitted
                   Rs cos^n(beta) per channel.
``FalloffPlot``    samples of L(r) against r per channel, with the fitted
                   L(r) = 1 / (kq r^2 + kl r + kc).
``ConvergencePlot`` the interreflection compensation's largest relative
                   parameter change per iteration (log scale), per region if
                   given, with the tolerance line.

Large pixel sets are thinned to ``max_points`` per series for drawing (a
seeded, reproducible subset; the title says so), the fitted curves use all of
the fit's numbers.  The drawn data are kept as plain arrays
(:attr:`series`) so that a test or a report can read what is shown.
"""
from __future__ import annotations

import os
from typing import Dict, Optional

os.environ.setdefault("PYQTGRAPH_QT_LIB", "PySide6")

import numpy as np
import pyqtgraph as pg
from PySide6.QtWidgets import QWidget

CHANNEL_COLORS = ((230, 60, 50), (60, 190, 70), (70, 120, 255))
CHANNEL_NAMES = ("R", "G", "B")
FLAG_COLOR = (230, 40, 200)
MAX_POINTS = 20000


def _thin(n: int, max_points: int) -> np.ndarray:
    """Indices of a reproducible subset of at most ``max_points`` of ``n``."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(0).choice(n, size=max_points, replace=False))


def _as_channels(a, n: int, what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and n and arr.shape[0] == n:
        arr = np.repeat(arr[:, None], 3, axis=1)
    if arr.shape != (n, 3):
        raise ValueError(f"{what} has shape {arr.shape}, expected ({n}, 3): one value per pixel and channel")
    return arr


class _FitPlot(pg.PlotWidget):
    def __init__(self, parent: Optional[QWidget] = None, *, max_points: int = MAX_POINTS) -> None:
        super().__init__(parent, background=(25, 25, 30))
        self.max_points = int(max_points)
        self.showGrid(x=True, y=True, alpha=0.25)
        # The key sits in its own row under the x axis, never over the data (a legend box inside
        # a plot this size covered the points); entries run side by side.
        item = self.getPlotItem()
        legend = pg.LegendItem(offset=None, colCount=2, labelTextSize="8pt", verSpacing=-6)
        item.layout.addItem(legend, 4, 1)
        item.legend = legend
        # Values are shown as they are: no SI-prefix rescaling ("(x0.001)" with ticks 0-800)
        for side in ("left", "bottom"):
            self.getAxis(side).enableAutoSIPrefix(False)
        self.setMinimumSize(240, 200)
        #: What is drawn: name -> (x, y) arrays.
        self.series: Dict[str, tuple] = {}

    def clear_data(self) -> None:
        self.clear()
        self.series = {}

    def _scatter(self, name: str, x, y, colour, symbol="o", size=3, legend: Optional[str] = None) -> None:
        item = pg.ScatterPlotItem(x=x, y=y, pen=None, brush=pg.mkBrush(*colour, 150), size=size, symbol=symbol,
                                  name=legend)
        if symbol == "x":
            item.setPen(pg.mkPen(*colour, width=1))
            item.setBrush(pg.mkBrush(*colour, 220))
        self.addItem(item)
        self.series[name] = (np.asarray(x), np.asarray(y))

    def _curve(self, name: str, x, y, colour, legend: Optional[str] = None) -> None:
        self.plot(x, y, pen=pg.mkPen(*colour, width=2.5), name=legend)
        self.series[name] = (np.asarray(x), np.asarray(y))


class CosinePlot(_FitPlot):
    """I / L(r) against cos(alpha) with the fitted lines Rd cos(alpha) and the flagged pixels."""

    def __init__(self, parent: Optional[QWidget] = None, **kw) -> None:
        super().__init__(parent, **kw)
        self.setLabel("bottom", "cos α")
        self.setLabel("left", "I / L(r)")
        self.setTitle("diffuse-only pixels")

    def set_data(self, cos_alpha, I_over_L, flagged, Rd) -> None:  # noqa: N803 (the paper's symbols)
        """Show the pixels and the fit.

        Parameters
        ----------
        cos_alpha : (N,) float
        I_over_L : (N, 3) float, intensity over the light falloff at the pixel
        flagged : (N,) bool, pixels flagged as interreflected (excluded from the fit)
        Rd : (3,) float, fitted diffuse reflectance (slope of the line through 0)
        """
        self.clear_data()
        ca = np.asarray(cos_alpha, dtype=np.float64).ravel()
        n = ca.size
        y = _as_channels(I_over_L, n, "I_over_L")
        fl = np.zeros(n, bool) if flagged is None else np.asarray(flagged, dtype=bool).ravel()
        if fl.shape != (n,):
            raise ValueError(f"flagged has {fl.size} entries for {n} pixels")
        rd = np.asarray(Rd, dtype=np.float64).reshape(3)
        keep = _thin(n, self.max_points)
        ok = keep[~fl[keep]]
        bad = keep[fl[keep]]
        for c in range(3):
            self._scatter(f"pixels_{CHANNEL_NAMES[c]}", ca[ok], y[ok, c], CHANNEL_COLORS[c])
        if bad.size:
            self._scatter("flagged", np.tile(ca[bad], 3), y[bad].T.ravel(), FLAG_COLOR, symbol="x", size=6,
                          legend=f"flagged ({int(fl.sum())})")
        xs = np.array([0.0, 1.0])
        for c in range(3):
            self._curve(f"fit_{CHANNEL_NAMES[c]}", xs, rd[c] * xs, CHANNEL_COLORS[c],
                        legend=f"Rd {CHANNEL_NAMES[c]} = {rd[c]:.3f}")
        thinned = " (drawn: %d)" % keep.size if keep.size < n else ""
        # short: the fit dock is narrow at 1280x800 (the axis label says what is plotted)
        self.setTitle(f"diffuse-only: {n}, flagged {int(fl.sum())}{thinned}")
        self.setXRange(0.0, 1.0, padding=0.02)


class HighlightPlot(_FitPlot):
    """I_s / L(r) against beta with the fitted Rs cos^n(beta)."""

    def __init__(self, parent: Optional[QWidget] = None, **kw) -> None:
        super().__init__(parent, **kw)
        self.setLabel("bottom", "β (°)")
        self.setLabel("left", "I<sub>s</sub> / L(r)")
        self.setTitle("highlight pixels")

    def set_data(self, beta_deg, Is_over_L, Rs, n) -> None:  # noqa: N803
        """Show the highlight pixels and the lobe.

        Parameters
        ----------
        beta_deg : (N,) float, angle between the mirror direction and the view
        Is_over_L : (N, 3) float, specular intensity over L(r)
        Rs : (3,) float, fitted specular reflectance
        n : float, fitted sharpness
        """
        self.clear_data()
        b = np.asarray(beta_deg, dtype=np.float64).ravel()
        y = _as_channels(Is_over_L, b.size, "Is_over_L")
        rs = np.asarray(Rs, dtype=np.float64).reshape(3)
        keep = _thin(b.size, self.max_points)
        for c in range(3):
            self._scatter(f"pixels_{CHANNEL_NAMES[c]}", b[keep], y[keep, c], CHANNEL_COLORS[c])
        top = float(np.max(b)) if b.size else 10.0
        xs = np.linspace(0.0, max(top, 1e-3), 200)
        lobe = np.cos(np.radians(xs)).clip(0.0) ** float(n)
        for c in range(3):
            self._curve(f"fit_{CHANNEL_NAMES[c]}", xs, rs[c] * lobe, CHANNEL_COLORS[c],
                        legend=f"Rs {CHANNEL_NAMES[c]} = {rs[c]:.3f}")
        thinned = " (drawn: %d)" % keep.size if keep.size < b.size else ""
        self.setTitle(f"highlight pixels: {b.size}, n = {float(n):.1f}{thinned}")


class FalloffPlot(_FitPlot):
    """Samples of L(r) against r with the fitted attenuation per channel."""

    def __init__(self, parent: Optional[QWidget] = None, **kw) -> None:
        super().__init__(parent, **kw)
        self.setLabel("bottom", "r", units="mm")
        self.setLabel("left", "L(r) (linear intensity)")
        self.setTitle("light falloff")
        # r is in mm already: no SI prefix scaling of the axis ("kmm"); L is a plain linear
        # intensity ratio, shown as it is (not as "x0.001")
        self.getAxis("bottom").enableAutoSIPrefix(False)
        self.getAxis("left").enableAutoSIPrefix(False)

    def set_data(self, r_mm, L, attenuation=None) -> None:  # noqa: N803
        """Show L(r) samples (B,) x (B, 3) and, if given, the fitted ``Attenuation`` (its ``.L(r)``)."""
        self.clear_data()
        r = np.asarray(r_mm, dtype=np.float64).ravel()
        y = _as_channels(L, r.size, "L")
        for c in range(3):
            self._scatter(f"samples_{CHANNEL_NAMES[c]}", r, y[:, c], CHANNEL_COLORS[c], size=6)
        if attenuation is not None and r.size:
            lo, hi = float(r.min()), float(r.max())
            span = max(hi - lo, 1.0)
            xs = np.linspace(max(lo - 0.05 * span, 1e-6), hi + 0.05 * span, 200)
            fitted = np.asarray(attenuation.L(xs), dtype=np.float64).reshape(len(xs), -1)
            if fitted.shape[1] == 1:
                fitted = np.repeat(fitted, 3, axis=1)
            for c in range(3):
                self._curve(f"fit_{CHANNEL_NAMES[c]}", xs, fitted[:, c], CHANNEL_COLORS[c],
                            legend=f"L(r) {CHANNEL_NAMES[c]}")
        self.setTitle(f"light falloff: {r.size} samples" + ("" if attenuation is not None else " (no fit)"))


REGION_COLORS = ((255, 170, 60), (90, 200, 255), (200, 120, 255), (120, 230, 120), (255, 110, 150), (220, 220, 90))


class ConvergencePlot(_FitPlot):
    """The compensation loop's relative parameter change per iteration (log y) and the tolerance."""

    def __init__(self, parent: Optional[QWidget] = None, **kw) -> None:
        super().__init__(parent, **kw)
        self.setLabel("bottom", "iteration")
        self.setLabel("left", "relative change")
        self.setLogMode(x=False, y=True)
        # the values are plain ratios: no SI prefix ("m", "µ") on the log axis
        self.getAxis("left").enableAutoSIPrefix(False)
        self.setTitle("interreflection compensation: not run")
        #: The tolerance line's value (None before set_data).
        self.tolerance: Optional[float] = None

    def clear_data(self) -> None:
        super().clear_data()
        self.tolerance = None

    def set_data(self, changes, tolerance: float, per_region: Optional[Dict[str, object]] = None,
                 converged: Optional[bool] = None) -> None:
        """Show the change of every iteration.

        Parameters
        ----------
        changes : (K,) float, the largest relative change of any parameter (all regions and
            the surroundings) from iteration k-1 to k, k = 1..K.
        tolerance : float, the loop's relative tolerance (drawn as a horizontal line).
        per_region : {name: (K,) float}, optional, each region's own largest change.
        converged : bool, optional, said in the title.
        """
        self.clear_data()
        ch = np.asarray(changes, dtype=np.float64).ravel()
        k = np.arange(1, ch.size + 1, dtype=np.float64)
        # a log axis cannot show 0: an exact repeat is drawn at a floor far below the tolerance
        floor = float(tolerance) * 1e-3 if tolerance > 0 else 1e-12
        # the key is in the title: a legend box inside a plot this short covers the curves
        names: list = []
        for j, (name, vals) in enumerate((per_region or {}).items()):
            v = np.asarray(vals, dtype=np.float64).ravel()
            if v.size != ch.size:
                raise ValueError(f"region {name!r} has {v.size} changes for {ch.size} iterations")
            colour = REGION_COLORS[j % len(REGION_COLORS)]
            self.plot(k, np.maximum(v, floor), pen=pg.mkPen(*colour, width=1.5, style=pg.QtCore.Qt.DashLine),
                      symbol="o", symbolSize=5, symbolBrush=pg.mkBrush(*colour), symbolPen=None)
            names.append(f"<span style='color:#{colour[0]:02x}{colour[1]:02x}{colour[2]:02x}'>- - {name}</span>")
            self.series[f"region_{name}"] = (k.copy(), v)
        self.plot(k, np.maximum(ch, floor), pen=pg.mkPen(240, 240, 240, width=2.5), symbol="o", symbolSize=8,
                  symbolBrush=pg.mkBrush(240, 240, 240), symbolPen=None)
        self.series["change"] = (k.copy(), ch.copy())
        self.tolerance = float(tolerance)
        line = pg.InfiniteLine(pos=np.log10(max(float(tolerance), 1e-300)), angle=0,
                               pen=pg.mkPen(255, 90, 90, width=1.5, style=pg.QtCore.Qt.DotLine),
                               label=f"tolerance {float(tolerance):g}",
                               labelOpts={"position": 0.08, "color": (255, 120, 120), "anchors": [(0, 1), (0, 1)]})
        self.addItem(line)
        self.series["tolerance"] = (np.array([1.0, max(float(ch.size), 1.0)]), np.full(2, float(tolerance)))
        state = "" if converged is None else (", converged" if converged else ", NOT converged")
        key = "  ".join(["<span style='color:#f0f0f0'>— largest change</span>"] + names)
        self.setTitle(f"compensation: {ch.size} iterations{state}<br><span style='font-size:8pt'>{key}</span>")
        if ch.size:
            self.setXRange(0.5, ch.size + 0.5, padding=0.0)
            lo = min(float(np.min(np.maximum(ch, floor))), float(tolerance)) / 3.0
            hi = max(float(np.max(ch)), float(tolerance)) * 3.0
            self.setYRange(np.log10(lo), np.log10(hi), padding=0.0)
