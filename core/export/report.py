"""Measurement report: JSON with provenance, CSV of per-pixel classes, plots as PNG and SVG.

Files written by :func:`write_report` into a folder::

    report.json     format "reflectlab.report", version 1 (below)
    classes.csv     u,v,class_code,class_name for every region pixel (row-major)
    cosine.svg/png  I/L against cos(alpha) per channel, pixels by class, the fit Rd cos(alpha)
    lobe.svg/png    I_s/L against beta on the highlight pixels, the fit Rs cos(beta)^n

``report.json``::

    {"format": "reflectlab.report", "version": 1, "created_utc": "...",
     "software": {"name": "ReflectLab", "version": "0.1.0"},
     "material": {"name", "Rd", "Rs", "n"},
     "uncertainty": {"Rd", "Rs", "n"},           # 1 sigma, from the fit
     "reference": "Rd and Rs are relative to the white plate ...",
     "plausibility": {...the material's energy check, see core/plausibility.py...},
     "undetermined": {...} | null,               # Rs, n not determined by the highlight (and why)
     "estimator": "default" | "paper",
     "thresholds": {"beta_threshold_deg", "tolerance_sigma", "min_cos_alpha", "min_cos_view",
                    "interreflection_detection", "scales_px"},
     "counts": {...the fit's counts...},
     "residuals": {...the fit's residuals...},
     "region": {"pixels": N, "bbox_px": [u0, v0, u1, v1], "shape_px": [H, W]} | null,
     "r_range_mm": [a, b],
     "provenance": {"scan_ids": [...], "material_file", "light_file", "light_position_mm",
                    "class_map"},
     "files": {"classes_csv", "plots": [...]}}

The plots are drawn by this module (SVG as text, PNG with OpenCV), so the
report needs no plotting library; they need the per-pixel table of a fit
(:class:`reflectlab.core.reflectance.PixelTable`), and are left out (and
listed as such in ``files``) when only a material file and its class map are
at hand.
"""
from __future__ import annotations

import datetime as _dt
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Union
from xml.sax.saxutils import escape

import cv2
import numpy as np

from .. import __version__
from ..errors import FormatError
from ..imageio import write_png
from ..jsonio import atomic_write_bytes, atomic_write_json
from ..material import Material
from ..plausibility import REFERENCE_NOTE
from ..separation import CLASS_NAMES, DIFFUSE, HIGHLIGHT, INTERREFLECTION, SATURATED

PathLike = Union[str, os.PathLike]
REPORT_FORMAT = "reflectlab.report"
REPORT_VERSION = 1
CHANNEL_COLOURS = [(200, 30, 30), (30, 150, 30), (30, 60, 200)]
CLASS_MARKERS = {DIFFUSE: "used", INTERREFLECTION: "interreflection", SATURATED: "saturated", HIGHLIGHT: "highlight"}


# ------------------------------------------------------------------------------------------- plots
@dataclass
class Series:
    """Points or a line: x, y arrays, an RGB colour (0-255), ``kind`` "points" | "line", a legend label."""

    x: np.ndarray
    y: np.ndarray
    colour: tuple
    kind: str = "points"
    label: str = ""
    hollow: bool = False


@dataclass
class Plot:
    """A 2-D scatter/line plot drawn identically as SVG text and as a PNG raster."""

    title: str
    xlabel: str
    ylabel: str
    series: list = field(default_factory=list)
    width: int = 640
    height: int = 420
    margin: tuple = (70, 20, 40, 55)  # left, right, top, bottom

    def limits(self):
        xs = np.concatenate([s.x[np.isfinite(s.x) & np.isfinite(s.y)] for s in self.series] or [np.zeros(1)])
        ys = np.concatenate([s.y[np.isfinite(s.x) & np.isfinite(s.y)] for s in self.series] or [np.zeros(1)])
        if xs.size == 0:
            xs = ys = np.zeros(1)
        x0, x1 = float(xs.min()), float(xs.max())
        y0, y1 = min(0.0, float(ys.min())), float(ys.max())
        if x1 <= x0:
            x0, x1 = x0 - 0.5, x0 + 0.5
        if y1 <= y0:
            y1 = y0 + 1.0
        pad = 0.04 * (y1 - y0)
        return x0, x1, y0, y1 + pad

    def _map(self, lim):
        x0, x1, y0, y1 = lim
        left, right, top, bottom = self.margin
        pw, ph = self.width - left - right, self.height - top - bottom

        def f(x, y):
            return left + (np.asarray(x) - x0) / (x1 - x0) * pw, top + (1 - (np.asarray(y) - y0) / (y1 - y0)) * ph
        return f

    @staticmethod
    def ticks(a: float, b: float, count: int = 5) -> list:
        step = (b - a) / count
        mag = 10 ** math.floor(math.log10(step))
        step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= step), default=step)
        start = math.ceil(a / step) * step
        return [start + k * step for k in range(int((b - start) / step + 1e-9) + 1)]

    def svg(self) -> str:
        """The plot as a standalone SVG document."""
        lim = self._map(self.limits()), self.limits()
        f, (x0, x1, y0, y1) = lim
        left, right, top, bottom = self.margin
        w, h = self.width, self.height
        out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" '
               'font-family="sans-serif" font-size="12">', f'<rect width="{w}" height="{h}" fill="white"/>',
               f'<rect x="{left}" y="{top}" width="{w - left - right}" height="{h - top - bottom}" '
               'fill="none" stroke="black"/>',
               f'<text x="{w / 2}" y="{top - 15}" text-anchor="middle" font-size="14">{escape(self.title)}</text>',
               f'<text x="{w / 2}" y="{h - 10}" text-anchor="middle">{escape(self.xlabel)}</text>',
               f'<text x="15" y="{h / 2}" text-anchor="middle" transform="rotate(-90 15 {h / 2})">'
               f'{escape(self.ylabel)}</text>']
        for t in self.ticks(x0, x1):
            px, _ = f(t, y0)
            out.append(f'<line x1="{px:.2f}" y1="{h - bottom}" x2="{px:.2f}" y2="{h - bottom + 5}" stroke="black"/>'
                       f'<text x="{px:.2f}" y="{h - bottom + 18}" text-anchor="middle">{t:g}</text>')
        for t in self.ticks(y0, y1):
            _, py = f(x0, t)
            out.append(f'<line x1="{left - 5}" y1="{py:.2f}" x2="{left}" y2="{py:.2f}" stroke="black"/>'
                       f'<text x="{left - 8}" y="{py + 4:.2f}" text-anchor="end">{t:g}</text>')
        for k, s in enumerate(self.series):
            ok = np.isfinite(s.x) & np.isfinite(s.y)
            px, py = f(s.x[ok], s.y[ok])
            col = "rgb({},{},{})".format(*s.colour)
            if s.kind == "line":
                pts = " ".join(f"{a:.2f},{b:.2f}" for a, b in zip(px, py))
                out.append(f'<polyline points="{pts}" fill="none" stroke="{col}" stroke-width="1.5"/>')
            else:
                fill = "none" if s.hollow else col
                out.extend(f'<circle cx="{a:.2f}" cy="{b:.2f}" r="1.6" fill="{fill}" stroke="{col}" '
                           'stroke-width="0.6"/>' for a, b in zip(px, py))
            if s.label:
                ly = top + 14 + 15 * k
                out.append(f'<text x="{left + 10}" y="{ly}" fill="{col}">{escape(s.label)}</text>')
        out.append("</svg>")
        return "\n".join(out) + "\n"

    def png(self) -> np.ndarray:
        """The plot as an RGB uint8 image (same layout as :meth:`svg`)."""
        f = self._map(self.limits())
        x0, x1, y0, y1 = self.limits()
        left, right, top, bottom = self.margin
        w, h = self.width, self.height
        img = np.full((h, w, 3), 255, np.uint8)
        font = cv2.FONT_HERSHEY_SIMPLEX
        cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
        cv2.putText(img, self.title, (left, top - 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, self.xlabel, (w // 2 - 4 * len(self.xlabel), h - 10), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, self.ylabel, (4, top - 2), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for t in self.ticks(x0, x1):
            px = int(round(float(f(t, y0)[0])))
            cv2.line(img, (px, h - bottom), (px, h - bottom + 5), (0, 0, 0), 1)
            cv2.putText(img, f"{t:g}", (px - 12, h - bottom + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for t in self.ticks(y0, y1):
            py = int(round(float(f(x0, t)[1])))
            cv2.line(img, (left - 5, py), (left, py), (0, 0, 0), 1)
            cv2.putText(img, f"{t:g}", (8, py + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for k, s in enumerate(self.series):
            ok = np.isfinite(s.x) & np.isfinite(s.y)
            px, py = f(s.x[ok], s.y[ok])
            pts = np.stack([px, py], axis=1).round().astype(np.int32)
            if s.kind == "line":
                if len(pts) > 1:
                    cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, s.colour, 1, cv2.LINE_AA)
            else:
                for a, b in pts:
                    cv2.circle(img, (int(a), int(b)), 2, s.colour, 1 if s.hollow else -1, cv2.LINE_AA)
            if s.label:
                cv2.putText(img, s.label, (left + 10, top + 14 + 15 * k), font, 0.4, s.colour, 1, cv2.LINE_AA)
        return img


def cosine_plot(pixels, material: Material) -> Plot:
    """I/L against cos(alpha) for the diffuse-only pixels, per channel, with Rd cos(alpha)."""
    plot = Plot("diffuse-only pixels: I/L against cos(alpha)", "cos(alpha)", "I / L(r)")
    grid = np.linspace(0, 1, 101)
    for k, ch in enumerate("RGB"):
        col = CHANNEL_COLOURS[k]
        for code, hollow in ((DIFFUSE, False), (INTERREFLECTION, True)):
            sel = pixels.cls == code
            if sel.any():
                plot.series.append(Series(pixels.cos_alpha[sel], pixels.I_over_L[sel, k], col, "points",
                                          f"{ch} {CLASS_MARKERS[code]} ({int(sel.sum())})" if k == 0 else "", hollow))
        plot.series.append(Series(grid, material.Rd[k] * grid, col, "line",
                                  f"{ch}: Rd = {material.Rd[k]:.4g} (rel. to plate)"))
    return plot


def lobe_plot(pixels, material: Material) -> Plot:
    """I_s/L against beta for the used highlight pixels, per channel, with Rs cos(beta)^n."""
    plot = Plot(f"highlight pixels: I_s/L against beta (n = {material.n:.4g})", "beta (deg)", "I_s / L(r)")
    sel = (pixels.cls == HIGHLIGHT) & np.isfinite(pixels.Is_over_L).all(axis=1)
    top = float(pixels.beta_deg[sel].max()) if sel.any() else 20.0
    grid = np.linspace(0, max(top, 1e-3), 200)
    for k, ch in enumerate("RGB"):
        col = CHANNEL_COLOURS[k]
        if sel.any():
            plot.series.append(Series(pixels.beta_deg[sel], pixels.Is_over_L[sel, k], col, "points",
                                      f"highlight ({int(sel.sum())})" if k == 0 else ""))
        plot.series.append(Series(grid, material.Rs[k] * np.cos(np.radians(grid)) ** material.n, col, "line",
                                  f"{ch}: Rs = {material.Rs[k]:.4g}"))
    return plot


# ------------------------------------------------------------------------------------------ report
def classes_csv(class_map: np.ndarray) -> str:
    """``u,v,class_code,class_name`` for every pixel with a non-zero class, row-major."""
    cm = np.asarray(class_map)
    if cm.ndim != 2:
        raise FormatError(f"a class map is one code per pixel (H x W), found shape {cm.shape}")
    v, u = np.nonzero(cm)
    lines = ["u,v,class_code,class_name"]
    lines += [f"{a},{b},{c},{CLASS_NAMES.get(int(c), 'unknown')}" for a, b, c in zip(u, v, cm[v, u])]
    return "\n".join(lines) + "\n"


def report_dict(material: Material, class_map: Optional[np.ndarray] = None, scan_ids: Sequence[str] = (),
                material_file: Optional[str] = None, light_file: Optional[str] = None, files: Optional[dict] = None
                ) -> dict:
    """The ``report.json`` document (see the module docstring)."""
    doc = material.document or {}
    settings = doc.get("settings") or {}
    region = None
    if class_map is not None:
        v, u = np.nonzero(np.asarray(class_map))
        region = {"pixels": int(v.size), "shape_px": list(np.asarray(class_map).shape),
                  "bbox_px": [int(u.min()), int(v.min()), int(u.max()), int(v.max())] if v.size else None}
    ids = list(scan_ids) or ([doc["scan_id"]] if doc.get("scan_id") else [])
    return {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "software": {"name": "ReflectLab", "version": __version__},
        "material": {"name": material.name, "Rd": material.Rd.tolist(), "Rs": material.Rs.tolist(),
                     "n": float(material.n)},
        "uncertainty": doc.get("uncertainty"),
        "reference": REFERENCE_NOTE,
        "plausibility": doc.get("plausibility"),
        "undetermined": doc.get("undetermined"),
        "estimator": settings.get("estimator"),
        "thresholds": {k: settings.get(k) for k in ("beta_threshold_deg", "tolerance_sigma", "min_cos_alpha",
                                                    "min_cos_view", "interreflection_detection", "scales_px")},
        "counts": doc.get("counts"), "residuals": doc.get("residuals"),
        "region": region, "r_range_mm": doc.get("r_range_mm"),
        "provenance": {"scan_ids": ids, "material_file": material_file, "light_file": light_file,
                       "light_position_mm": doc.get("light_position_mm"), "class_map": doc.get("class_map")},
        "files": files or {},
    }


def write_report(folder: PathLike, material: Material, class_map: Optional[np.ndarray] = None, pixels=None,
                 scan_ids: Sequence[str] = (), material_file: Optional[str] = None,
                 light_file: Optional[str] = None) -> dict:
    """Write report.json, classes.csv and the plots into ``folder``; return the report document.

    Parameters
    ----------
    material : the fitted material (its ``document`` holds counts, residuals, settings).
    class_map : (H, W) uint8 class codes (``*.classes.png``), optional.
    pixels : :class:`~reflectlab.core.reflectance.PixelTable` of the fit, optional (needed for plots).
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise FormatError(f"report output {folder} is a file; give a folder")
    folder.mkdir(parents=True, exist_ok=True)
    files: dict = {"classes_csv": None, "plots": [],
                   "plots_omitted": None if pixels is not None else "no per-pixel table: give the scan, region "
                   "and light to draw the plots"}
    if class_map is not None:
        atomic_write_bytes(folder / "classes.csv", classes_csv(class_map).encode("ascii"))
        files["classes_csv"] = "classes.csv"
    if pixels is not None:
        for name, plot in (("cosine", cosine_plot(pixels, material)), ("lobe", lobe_plot(pixels, material))):
            atomic_write_bytes(folder / f"{name}.svg", plot.svg().encode("utf-8"))
            write_png(folder / f"{name}.png", plot.png())
            files["plots"] += [f"{name}.svg", f"{name}.png"]
    doc = report_dict(material, class_map, scan_ids, material_file, light_file, files)
    atomic_write_json(folder / "report.json", doc)
    return doc
