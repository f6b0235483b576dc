"""The measurement report's figures, drawn with matplotlib (vector SVG / PDF).

Every figure is drawn by a ``draw_*`` function into a matplotlib container
(a :class:`~matplotlib.figure.Figure` or a ``SubFigure``), so that the same
drawing serves a standalone SVG (:func:`figure_svg`) and a panel of the PDF page.
Only the object-oriented API is used with the Agg canvas set explicitly
(:func:`new_figure`): pyplot is never imported, so no GUI backend is ever
loaded, whatever ``MPLBACKEND`` says, and a GUI process that calls the report
keeps its own event loop to itself.

Conventions: symbols typeset with mathtext ($\\alpha$, $\\beta$, $R_d$);
legends sit outside the axes (below them), never over the data; axes carry
units; tick labels never use an offset or a hidden multiplier.  Scatter plots
with more points than ``max_points`` per class become a density image (a
raster inside the vector figure), so a figure of a million-pixel region stays a
few hundred kB: the size is set by the figure, not by the data.
"""
from __future__ import annotations

import contextlib
import contextvars
import gc
import io
import math
from typing import Optional, Sequence

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap, TwoSlopeNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ...model.fit_result import DIFFUSE, HIGHLIGHT, INTERREFLECTION, OUTSIDE, SATURATED, UNUSABLE

CHANNELS = ("red", "green", "blue")
CHANNEL_COLOURS = ("#c0392b", "#228b45", "#2a62b8")
FLAG_COLOUR = "#e08a00"
SAT_COLOUR = "#7f7f7f"
#: class code -> (display colour, legend text); outside is transparent.
CLASS_STYLE = {DIFFUSE: ("#4c78c0", "diffuse-only, used for $R_d$"),
               HIGHLIGHT: ("#f0c330", r"highlight ($\beta \leq \beta_t$), used for $n$, $R_s$"),
               INTERREFLECTION: ("#e05040", "diffuse-only, flagged interreflection"),
               SATURATED: ("#c050d0", "saturated"),
               UNUSABLE: ("#a8a8a8", "unusable (grazing, shadow, no normal)")}
#: points per class and channel above which a scatter becomes a density image
MAX_POINTS = 3000
#: points above which a scatter is drawn as a raster inside the vector figure (the axes, text and
#: fitted curves stay vector): a marker costs about 150 bytes of SVG
RASTER_POINTS = 300
RASTER_DPI = 200
#: the threshold in force (:func:`vector_points`); a context variable, so that threads do not share it
_raster_points = contextvars.ContextVar("raster_points", default=RASTER_POINTS)
RC = {"font.size": 8.0, "axes.titlesize": 8.5, "axes.labelsize": 8.0, "legend.fontsize": 7.5,
      "xtick.labelsize": 7.0, "ytick.labelsize": 7.0, "axes.formatter.useoffset": False,
      "axes.formatter.limits": (-4, 5), "svg.fonttype": "path", "svg.hashsalt": "reflectlab-report",
      "image.interpolation": "nearest", "lines.linewidth": 1.3, "figure.titlesize": 9.0}


@contextlib.contextmanager
def vector_points():
    """Draw every scatter as vector markers (the PDF: its markers are shared objects, and rasterising
    inside a PDF page costs a page-sized raster per artist)."""
    token = _raster_points.set(2 ** 62)
    try:
        yield
    finally:
        _raster_points.reset(token)


def _rasterize(n: int) -> bool:
    return n > _raster_points.get()


def new_figure(width_in: float, height_in: float) -> Figure:
    """A figure on the Agg canvas with constrained layout (the one way figures are made here)."""
    with matplotlib.rc_context(RC):
        fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


@contextlib.contextmanager
def collector_paused():
    """Python's cyclic collector held off while matplotlib lays out and draws (and given back after).

    Constrained layout builds kiwisolver constraints, and kiwisolver's C++ allocates Python objects
    while it holds raw pointers to others: a collection starting there (any allocation may start one)
    frees the previous layouts' solver objects under it. Seen twice in CI, both times in this layout
    (``kiwisolver::make_terms``): once the process aborted, once the collection destroyed Qt objects
    in a worker and hung. A report's drawing makes no lasting cycles, so nothing piles up meanwhile.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def figure_bytes(fig: Figure, fmt: str = "svg") -> bytes:
    """The figure as SVG or PDF bytes (no creation date, so the same figure gives the same bytes)."""
    buf = io.BytesIO()
    meta = {"Date": None} if fmt == "svg" else {"CreationDate": None}
    with matplotlib.rc_context(RC), collector_paused():
        fig.savefig(buf, format=fmt, metadata=meta, dpi=RASTER_DPI)
    return buf.getvalue()


def drawn_figure(draw, width_in: float, height_in: float, fmt: str = "svg") -> bytes:
    """``draw(fig)`` on a new figure of the given size, as SVG or PDF bytes (the report's style applies)."""
    with matplotlib.rc_context(RC):
        fig = new_figure(width_in, height_in)
        draw(fig)
        return figure_bytes(fig, fmt)


def format_pm(value: float, sigma: Optional[float], digits: int = 4) -> str:
    """``value ± sigma`` with the value rounded to the sigma's second significant digit.

    Without a finite sigma, ``value`` with ``digits`` significant digits and no ± part.
    """
    value = float(value)
    if not np.isfinite(value):
        return "n/a"
    if sigma is None or not np.isfinite(float(sigma)) or float(sigma) <= 0:
        return f"{value:.{digits}g}"
    sigma = float(sigma)
    decimals = max(0, 1 - int(math.floor(math.log10(sigma))))
    if decimals <= 6 and abs(value) < 1e6:
        return f"{value:.{decimals}f} ± {sigma:.{decimals}f}"
    # tiny or huge: a shared power of ten, "(3.985 ± 0.043)e-07"
    exp = int(math.floor(math.log10(abs(value) if value != 0 else sigma)))
    mv, ms = value / 10 ** exp, sigma / 10 ** exp
    dec = max(0, 1 - int(math.floor(math.log10(ms))))
    return f"({mv:.{dec}f} ± {ms:.{dec}f})e{exp:+03d}"


# ---------------------------------------------------------------------------- scatter helpers
def _channel_cmap(k: int) -> LinearSegmentedColormap:
    return LinearSegmentedColormap.from_list(f"ch{k}", ["#ffffff", CHANNEL_COLOURS[k]])


def _points_or_density(ax, x, y, k: int, label: str, max_points: int, extent) -> object:
    """Scatter ``(x, y)`` in channel ``k``'s colour, or a density image above ``max_points``.

    Returns the legend handle, in grey: one legend serves the three channel panels.
    """
    n = int(x.size)
    if n <= max_points:
        ax.scatter(x, y, s=4, color=CHANNEL_COLOURS[k], alpha=0.55, linewidths=0, zorder=3,
                   rasterized=_rasterize(n))
        return Line2D([], [], ls="", marker="o", ms=3.5, color="#555555", label=f"{label} ({n:,})")
    (x0, x1), (y0, y1) = extent
    counts, _, _ = np.histogram2d(y, x, bins=(120, 160), range=((y0, y1), (x0, x1)))
    shown = np.where(counts > 0, np.log1p(counts), np.nan)
    ax.imshow(shown, origin="lower", extent=(x0, x1, y0, y1), aspect="auto", cmap=_channel_cmap(k),
              vmin=0, interpolation="nearest", zorder=3, rasterized=True)
    return Patch(color="#777777", label=f"{label}: density of {n:,} pixels (log scale)")


def _decimated(x, y, max_points: int, seed: int = 0):
    """At most ``max_points`` of the pairs, chosen at random but reproducibly; and the total count."""
    n = int(x.size)
    if n <= max_points:
        return x, y, n
    idx = np.sort(np.random.default_rng(seed).choice(n, max_points, replace=False))
    return x[idx], y[idx], n


def _ylimit(values: Sequence[np.ndarray], lines: Sequence[np.ndarray]) -> float:
    """Top of a y axis: the 99.5th percentile of the points (a few outliers do not squash the rest)."""
    pts = np.concatenate([v[np.isfinite(v)] for v in values] or [np.zeros(1)])
    top = float(np.percentile(pts, 99.5)) if pts.size else 0.0
    for line in lines:
        top = max(top, float(np.nanmax(line)) if np.isfinite(line).any() else 0.0)
    return 1.08 * top if top > 0 else 1.0


def _legend_below(fig, handles, ncols: int) -> None:
    handles = [h for h in handles if h is not None]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=ncols, frameon=False,
                   handlelength=1.6, columnspacing=1.4)


# ---------------------------------------------------------------------------- fit figures
def draw_cosine_fit(fig, pixels, material, *, name: str = "", max_points: int = MAX_POINTS) -> None:
    """I/L(r) against cos(alpha) per channel: used and flagged diffuse-only pixels and the line R_d cos(alpha).

    Saturated pixels (a lower bound of I) are drawn as grey triangles; the highlight
    pixels are not (their I holds the lobe).
    """
    unc = (material.document.get("uncertainty") or {})
    rd_sigma = unc.get("Rd") or [None] * 3
    axes = fig.subplots(1, 3, sharey=True)
    used, flag, sat = (pixels.cls == c for c in (DIFFUSE, INTERREFLECTION, SATURATED))
    ca = pixels.cos_alpha
    x0 = max(0.0, float(np.nanmin(ca[used | flag])) - 0.03) if (used | flag).any() else 0.0
    top = _ylimit([pixels.I_over_L[used | flag].ravel()], [material.Rd * 1.0])
    grid = np.linspace(x0, 1.0, 50)
    handles = []
    for k, ax in enumerate(axes):
        h_used = (_points_or_density(ax, ca[used], pixels.I_over_L[used, k], k, "used", max_points,
                                     ((x0, 1.0), (0.0, top))) if used.any() else None)
        h_flag = h_sat = None
        if flag.any():
            fx, fy, nf = _decimated(ca[flag], pixels.I_over_L[flag, k], max_points)
            # under the used pixels: the fit rests on those, and the flagged ones lie apart from them
            ax.scatter(fx, fy, s=8, marker="x", color=FLAG_COLOUR, linewidths=0.5, alpha=0.6, zorder=2,
                       rasterized=_rasterize(fx.size))
            h_flag = Line2D([], [], ls="", marker="x", ms=4, color=FLAG_COLOUR,
                            label=f"flagged interreflection ({nf:,}{'' if nf == fx.size else f', {fx.size:,} drawn'})")
        if sat.any():
            sx, sy, ns = _decimated(ca[sat], pixels.I_over_L[sat, k], max_points)
            ax.scatter(sx, sy, s=9, marker="^", color=SAT_COLOUR, linewidths=0, alpha=0.8, zorder=2,
                       rasterized=_rasterize(sx.size))
            h_sat = Line2D([], [], ls="", marker="^", ms=4, color=SAT_COLOUR, label=f"saturated, lower bound ({ns:,})")
        ax.plot(grid, material.Rd[k] * grid, color="black", lw=1.2, zorder=4)
        ax.set_xlim(x0, 1.0)
        ax.set_ylim(0.0, top)
        ax.set_title(f"{CHANNELS[k]}\n$R_d$ = {format_pm(material.Rd[k], rd_sigma[k])}", color=CHANNEL_COLOURS[k])
        ax.set_xlabel(r"$\cos\alpha$")
        ax.grid(alpha=0.25, lw=0.5)
        if k == 0:
            ax.set_ylabel(r"$I\,/\,L(r)$")
            handles = [h_used, h_flag, h_sat, Line2D([], [], color="black", label=r"fit $R_d\cos\alpha$")]
    if name:
        fig.suptitle(f"{name}: diffuse-only pixels")
    _legend_below(fig, handles, ncols=4)


def draw_highlight_fit(fig, pixels, material, *, name: str = "", beta_t_deg: Optional[float] = None,
                       max_points: int = MAX_POINTS) -> None:
    """I_s/L(r) against beta per channel on the used highlight pixels and the curve R_s cos^n(beta)."""
    unc = (material.document.get("uncertainty") or {})
    rs_sigma = unc.get("Rs") or [None] * 3
    n_sigma = unc.get("n")
    axes = fig.subplots(1, 3, sharey=True)
    sel = (pixels.cls == HIGHLIGHT) & np.isfinite(pixels.Is_over_L).all(axis=1)
    beta = pixels.beta_deg
    right = float(beta_t_deg) if beta_t_deg else (float(beta[sel].max()) if sel.any() else 20.0)
    right = max(right, float(beta[sel].max()) if sel.any() else 0.0) * 1.02 or 1.0
    grid = np.linspace(0.0, right, 200)
    curves = [material.Rs[k] * np.cos(np.radians(grid)) ** material.n for k in range(3)]
    top = _ylimit([pixels.Is_over_L[sel].ravel()], curves)
    bottom = min(0.0, float(np.percentile(pixels.Is_over_L[sel], 0.5)) * 1.1) if sel.any() else 0.0
    handles = []
    for k, ax in enumerate(axes):
        h = (_points_or_density(ax, beta[sel], pixels.Is_over_L[sel, k], k, "highlight pixels", max_points,
                                ((0.0, right), (bottom, top))) if sel.any() else None)
        ax.plot(grid, curves[k], color="black", lw=1.2, zorder=4)
        if beta_t_deg:
            ax.axvline(float(beta_t_deg), color="#666666", ls="--", lw=0.8, zorder=1)
        ax.axhline(0.0, color="#999999", lw=0.5, zorder=1)
        ax.set_xlim(0.0, right)
        ax.set_ylim(bottom, top)
        ax.set_title(f"{CHANNELS[k]}\n$R_s$ = {format_pm(material.Rs[k], rs_sigma[k])}", color=CHANNEL_COLOURS[k])
        ax.set_xlabel(r"$\beta$ (deg)")
        ax.grid(alpha=0.25, lw=0.5)
        if k == 0:
            ax.set_ylabel(r"$I_s\,/\,L(r)$")
            handles = [h, Line2D([], [], color="black", label=rf"fit $R_s\cos^n\beta$, $n$ = {format_pm(material.n, n_sigma)}"),
                       Line2D([], [], color="#666666", ls="--", lw=0.8, label=r"$\beta_t$") if beta_t_deg else None]
    if name:
        fig.suptitle(f"{name}: highlight pixels")
    _legend_below(fig, handles, ncols=3)


# ---------------------------------------------------------------------------- calibration
def draw_attenuation(fig, attenuation, *, r_bins_mm=None, L_bins=None, working_range_mm=None,
                     region_ranges_mm: Sequence = ()) -> None:
    """L(r) per channel: the fitted curve, the binned plate samples it rests on, the working range and the regions' r."""
    ax = fig.subplots(1, 1)
    spans = [np.asarray(r, float) for r in region_ranges_mm if r is not None]
    candidates = [np.asarray(working_range_mm, float)] if working_range_mm is not None else []
    if r_bins_mm is not None and len(r_bins_mm):
        candidates.append(np.array([np.min(r_bins_mm), np.max(r_bins_mm)], float))
    candidates += spans
    lo = min(c[0] for c in candidates) if candidates else 200.0
    hi = max(c[1] for c in candidates) if candidates else 1000.0
    if working_range_mm is None and (r_bins_mm is None or not len(r_bins_mm)):
        # only the regions' distances: widen, so that the curve's fall-off shows around them
        lo, hi = 0.75 * lo, 1.3 * hi
    pad = 0.05 * (hi - lo)
    r = np.linspace(max(lo - pad, 1.0), hi + pad, 300)
    L = attenuation.L(r)
    handles = []
    if working_range_mm is not None:
        ax.axvspan(*working_range_mm, color="#e8eef7", zorder=0)
        handles.append(Patch(color="#e8eef7", label=f"working range {working_range_mm[0]:.0f}-"
                                                     f"{working_range_mm[1]:.0f} mm"))
    for i, s in enumerate(spans):
        ax.axvspan(s[0], s[1], color="#f6e3b4", alpha=0.8, zorder=0.5)
    if spans:
        handles.append(Patch(color="#f6e3b4", label="r of the measured regions"))
    for k in range(3):
        ax.plot(r, L[:, k], color=CHANNEL_COLOURS[k], zorder=3)
        if r_bins_mm is not None and L_bins is not None and len(r_bins_mm):
            ax.plot(np.asarray(r_bins_mm), np.asarray(L_bins)[:, k], ls="", marker="o", ms=2.5,
                    mfc="none", mec=CHANNEL_COLOURS[k], mew=0.7, zorder=4)
    handles += [Line2D([], [], color=CHANNEL_COLOURS[k], label=f"{CHANNELS[k]}") for k in range(3)]
    ax.set_title(r"fitted $L(r) = 1\,/\,(k_q r^2 + k_l r + k_c)$ per channel")
    if r_bins_mm is not None and len(r_bins_mm):
        handles.append(Line2D([], [], ls="", marker="o", ms=3, mfc="none", mec="black",
                              label="plate samples (binned)"))
    ax.set_xlim(r[0], r[-1])
    ax.set_ylim(0.0, 1.08 * float(np.nanmax(L)))
    ax.set_xlabel(r"$r$, distance from the lamp (mm)")
    ax.set_ylabel(r"$L(r)$ (linear intensity)")
    ax.grid(alpha=0.25, lw=0.5)
    _legend_below(fig, handles, ncols=3)


# ---------------------------------------------------------------------------- images
def display_rgb(linear_full_scale: np.ndarray) -> np.ndarray:
    """Linear intensity as a fraction of full scale -> sRGB-encoded floats in [0, 1] for display."""
    x = np.clip(np.nan_to_num(np.asarray(linear_full_scale, float)), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def crop_box(masks: Sequence[np.ndarray], shape, margin_frac: float = 0.08):
    """``(v0, v1, u0, u1)`` slicing bounds around the union of ``masks`` with a margin (whole image if empty)."""
    h, w = shape
    union = np.zeros((h, w), bool)
    for m in masks:
        if m is not None:
            union |= np.asarray(m, bool)
    if not union.any():
        return 0, h, 0, w
    vv, uu = np.nonzero(union)
    mv = int(math.ceil(margin_frac * (vv.max() - vv.min() + 1))) + 2
    mu = int(math.ceil(margin_frac * (uu.max() - uu.min() + 1))) + 2
    return max(0, vv.min() - mv), min(h, vv.max() + mv + 1), max(0, uu.min() - mu), min(w, uu.max() + mu + 1)


#: longest side, in pixels, of an image shown in a figure (a panel is about 2 in wide: 300 px is
#: 150 dpi in print); larger crops are averaged down in blocks so that the figure stays small
MAX_IMAGE_PX = 300


def shrunk(image: np.ndarray, max_px: int = MAX_IMAGE_PX, factor: Optional[int] = None) -> np.ndarray:
    """``image`` (H, W[, C]) averaged over f x f blocks (NaN ignored) so that its longest side is <= ``max_px``.

    ``factor`` gives f itself; a remainder of fewer than f rows or columns is dropped.
    """
    img = np.asarray(image, float)
    f = int(factor) if factor else int(math.ceil(max(img.shape[:2]) / float(max_px)))
    if f <= 1:
        return img
    h, w = (img.shape[0] // f) * f, (img.shape[1] // f) * f
    blocks = img[:h, :w].reshape(h // f, f, w // f, f, *img.shape[2:])
    with np.errstate(invalid="ignore"):
        count = np.isfinite(blocks).sum(axis=(1, 3))
        total = np.nansum(blocks, axis=(1, 3))
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _image_axes(ax, title: str) -> None:
    ax.set_title(title)
    ax.set_xticks([])
    ax.set_yticks([])


def draw_class_map(fig, class_maps: Sequence[np.ndarray], photo_display: Optional[np.ndarray], names: Sequence[str],
                   box, legend_below: bool = False) -> None:
    """The regions' pixel classes over the grey photo, cropped to ``box``; legend with each class's share
    (beside the map, or below it: ``legend_below``, in a narrow panel)."""
    v0, v1, u0, u1 = box
    # both layers on one grid of f x f blocks (the crop trimmed to whole blocks): the photo averaged,
    # the classes sampled (every f-th pixel keeps the map's edges crisp and its colours pure)
    f = max(1, int(math.ceil(max(v1 - v0, u1 - u0) / float(MAX_IMAGE_PX))))
    v1, u1 = v0 + max(1, (v1 - v0) // f) * f, u0 + max(1, (u1 - u0) // f) * f
    ax = fig.subplots(1, 1)
    if photo_display is not None:
        ax.imshow(shrunk(photo_display[v0:v1, u0:u1].mean(axis=2), factor=f), cmap="gray", vmin=0, vmax=1,
                  interpolation="nearest")
    combined = np.zeros(class_maps[0].shape, np.uint8)
    for cm in class_maps:
        combined = np.where((combined == OUTSIDE) & (cm != OUTSIDE), cm, combined)
    codes = sorted(CLASS_STYLE)
    lut = np.zeros((max(codes) + 1, 4))
    for c in codes:
        lut[c] = matplotlib.colors.to_rgba(CLASS_STYLE[c][0], 0.85)
    ax.imshow(lut[combined[v0:v1:f, u0:u1:f]], interpolation="nearest")
    _image_axes(ax, "")
    total = int(np.count_nonzero(combined))
    handles = [Patch(color=CLASS_STYLE[c][0], label=f"{CLASS_STYLE[c][1]}: {int((combined == c).sum()):,}"
                     f" ({100.0 * (combined == c).sum() / max(total, 1):.0f} %)")
               for c in codes if (combined == c).any()]
    fig.legend(handles=handles, loc="outside lower center" if legend_below else "outside right center",
               frameon=False, title=f"{total:,} pixels of " + ", ".join(names),
               title_fontsize=matplotlib.rcParams["legend.fontsize"])


def draw_comparison(fig, photo_display: np.ndarray, render_display: np.ndarray, difference: np.ndarray, box,
                    limit_pct: float, rms_pct: float, note: str = "") -> None:
    """Photo | render | (render - photo) / photo in %, cropped to ``box``; the difference with its colour bar."""
    v0, v1, u0, u1 = box
    axes = fig.subplots(1, 3)
    axes[0].imshow(shrunk(photo_display[v0:v1, u0:u1]), interpolation="nearest")
    _image_axes(axes[0], "photo")
    axes[1].imshow(shrunk(render_display[v0:v1, u0:u1]), interpolation="nearest")
    _image_axes(axes[1], "render" + (f"\n{note}" if note else ""))
    lim = max(float(limit_pct), 0.5)
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="#d9d9d9")
    im = axes[2].imshow(shrunk(difference[v0:v1, u0:u1]), cmap=cmap, norm=TwoSlopeNorm(0.0, -lim, lim),
                        interpolation="nearest")
    _image_axes(axes[2], f"(render $-$ photo) / photo\nRMS {rms_pct:.1f} %")
    cb = fig.colorbar(im, ax=axes[2], shrink=0.85, pad=0.02, extend="both")
    cb.set_label("difference (%)")
    cb.ax.tick_params(labelsize=6.5)
