"""The report as one A4 PDF page, drawn with matplotlib (vector figures, embedded TrueType fonts).

The page a person files in a lab notebook: a column of rows, each row one or more blocks side by
side -- text (the numbers of ``report.json`` set in a monospaced font, so the columns of a table line
up) and the HTML page's figures drawn smaller in a compact style (:data:`PAGE_RC`):

* the materials with their 1σ uncertainties | the uncertainty budget (one compact table: each source's
  share of each parameter);
* the calibration used | its L(r) curve;
* the class map | photo, render and their difference;
* the fits, a row per material;
* provenance (hashes, versions, the command line or GUI session).

Two materials fit on one page; a report of more regions goes on over a second page (the packing of
:func:`_pages`: a text block split where it meets the foot of a page, a figure shrunk a little to
stay, a heading kept with what follows).  matplotlib's PdfPages needs no browser, so a report from a
headless lab PC or a CI run has its PDF too.
"""
from __future__ import annotations

import io
import re
import textwrap
from dataclasses import dataclass, replace
from typing import Callable, List, Optional, Sequence, Tuple

import matplotlib
import numpy as np
from matplotlib.backends.backend_pdf import PdfPages

from . import report_figures as rf
from .report_figures import format_pm
from .report_html import compensation_text

A4_IN = (8.27, 11.69)
MARGIN_IN = 0.4
LINE_IN = 0.145          # a line of 7.5 pt text with its leading
WRAP = 118               # characters per line of monospaced 7.5 pt text across the page
#: the page's text sizes (pt): tables, provenance
TABLE_PT, SMALL_PT = 6.3, 5.4
#: the figures' style on the page: the HTML page's (report_figures.RC), smaller
PAGE_RC = {**rf.RC, "font.size": 5.8, "axes.titlesize": 6.0, "figure.titlesize": 6.8, "axes.labelsize": 5.8, "legend.fontsize": 5.4,
           "xtick.labelsize": 5.2, "ytick.labelsize": 5.2, "lines.linewidth": 0.9, "axes.linewidth": 0.5,
           "xtick.major.width": 0.5, "ytick.major.width": 0.5, "xtick.major.size": 2.0, "ytick.major.size": 2.0,
           "axes.titlepad": 2.5, "axes.labelpad": 1.5, "legend.handlelength": 1.2, "legend.borderpad": 0.2,
           "legend.labelspacing": 0.25}
#: DejaVu Sans Mono's advance, in em
MONO_EM = 0.602


@dataclass
class Block:
    """A piece of a page: its height, how to draw it into a subfigure, and how it may be fitted onto a page.

    keep_with_next : a heading, never left alone at the foot of a page.
    lines, size, weight, mono : a text block's wrapped lines and style (it may be split between pages).
    min_scale : a figure may be drawn down to this share of its height to stay on the page.
    """

    height_in: float
    draw: Callable
    keep_with_next: bool = False
    lines: Optional[List[str]] = None
    size: float = 7.5
    weight: str = "normal"
    mono: bool = True
    min_scale: float = 1.0


def _line_in(size: float) -> float:
    return LINE_IN * size / 7.5


def _text(lines: List[str], size: float, weight: str, mono: bool) -> Block:
    def draw(fig, rect=(0, 0, 1, 1)):
        ax = fig.add_axes(rect)
        ax.axis("off")
        ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", fontsize=size, weight=weight,
                family="DejaVu Sans Mono" if mono else "DejaVu Sans", linespacing=1.25, transform=ax.transAxes)
    return Block(_line_in(size) * len(lines) + 0.05, draw, lines=lines, size=size, weight=weight, mono=mono)


def _text_block(lines: Sequence[str], *, size: float = 7.5, weight: str = "normal", mono: bool = True,
                width_in: Optional[float] = None) -> Block:
    """Lines of text wrapped to ``width_in`` (default: the page's width) at ``size`` pt."""
    wrap = WRAP if width_in is None else max(20, int(width_in * 72.0 / (MONO_EM * size * (1.0 if mono else 0.95))))
    if width_in is None and size != 7.5:
        wrap = int(WRAP * 7.5 / size)
    wrapped: List[str] = []
    for line in lines:
        wrapped += textwrap.wrap(line, wrap, subsequent_indent="    ", break_long_words=True,
                                 replace_whitespace=False) or [""]
    return _text(wrapped, size, weight, mono)


def _row(cells: Sequence[Tuple[float, Block]], gap_in: float = 0.15) -> Block:
    """Blocks side by side, ``(width_in, block)`` each, as tall as the tallest; a figure cell keeps its room."""
    height = max(b.height_in for _, b in cells)

    def draw(fig):
        widths = []
        for k, (w, _) in enumerate(cells):
            widths += ([gap_in] if k else []) + [w]
        if all(b.lines is not None for _, b in cells):
            # text only: no subfigures (a constrained layout of subfigures without laid-out axes has no
            # solution: kiwisolver aborts the process), each text in its own axes at its place
            x = 0.0
            for w, block in zip(widths, [c for cell in cells for c in (None, cell[1])][1:]):
                if block is not None:
                    block.draw(fig, (x / sum(widths), 0.0, w / sum(widths), 1.0))
                x += w
            return
        subs = np.atleast_1d(fig.subfigures(1, len(widths), width_ratios=widths, wspace=0.0))
        for (_, block), sf in zip(cells, subs[::2]):
            block.draw(sf)
    return Block(height, draw, min_scale=min(b.min_scale for _, b in cells))


def _split_text(block: Block, room_in: float):
    """(the lines that fit in ``room_in``, the rest) of a text block, or None when fewer than 3 lines fit."""
    n = int((room_in - 0.05) / _line_in(block.size))
    if block.lines is None or n < 3 or n >= len(block.lines):
        return None
    return (_text(block.lines[:n], block.size, block.weight, block.mono),
            _text(block.lines[n:], block.size, block.weight, block.mono))


def _heading(text: str) -> Block:
    def draw(fig):
        ax = fig.add_axes((0, 0, 1, 1))
        ax.axis("off")
        ax.text(0.0, 0.22, text, fontsize=8.5, weight="bold", va="bottom", transform=ax.transAxes)
        ax.axhline(0.1, color="#999999", lw=0.5)
    return Block(0.24, draw, keep_with_next=True)


def _pm(v, s, digits: int = 4) -> str:
    return format_pm(v, s, digits)


def _get(seq, k):
    try:
        return seq[k]
    except (TypeError, IndexError, KeyError):
        return None


def _material_lines(m: dict) -> List[str]:
    """A material as a small table: n, then Rd and Rs per channel with their 1σ, then its pixels."""
    unc = m.get("uncertainty") or {}
    c = m.get("counts") or {}
    s = m.get("settings") or {}
    rr = m.get("r_range_mm")
    out = [f"{m['name']}:  n = {_pm(m['n'], unc.get('n'))}   (βt {s.get('beta_threshold_deg', 'n/a')}°, "
           f"estimator {s.get('estimator', 'default')}" + (f"; r = {rr[0]:.0f}-{rr[1]:.0f} mm)" if rr else ")"),
           f"  {'':<6} {'Rd (diffuse)':>18} {'Rs (specular)':>18}"]
    for k, ch in enumerate(("red", "green", "blue")):
        out.append(f"  {ch:<6} {_pm(m['Rd'][k], _get(unc.get('Rd'), k)):>18} "
                   f"{_pm(m['Rs'][k], _get(unc.get('Rs'), k)):>18}")
    if c:
        out.append(f"  pixels {c.get('region')}: {c.get('diffuse_used')} for Rd, {c.get('highlight_used')} for n "
                   f"and Rs; {c.get('interreflection', 0)} interreflection, {c.get('saturated', 0)} saturated, "
                   f"{c.get('unusable', 0)} unusable")
    if m.get("compensation"):
        out.append("  " + compensation_text(m["compensation"]))
    return out


def _relative_pct(sigma, value) -> float:
    """The largest of a parameter's per-channel 1σ as a percentage of its value (NaN when unknown)."""
    sig = np.atleast_1d(np.asarray(sigma if sigma is not None else np.nan, float))
    val = np.abs(np.atleast_1d(np.asarray(value if value is not None else np.nan, float)))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(val > 0, 100.0 * sig / val, np.nan)
    return float(np.nanmax(rel)) if np.isfinite(rel).any() else float("nan")


def _pct(x: float) -> str:
    return "" if not np.isfinite(x) else (f"{x:.2f}" if x < 0.995 else f"{x:.1f}" if x < 99.5 else f"{x:.0f}")


def compact_budget_lines(materials: Sequence[dict]) -> List[str]:
    """The materials' uncertainty budgets as one compact table: a row per source, a column per material
    and parameter, each cell the source's 1σ in % of the value (the largest of R, G, B).

    The per-channel values and the corrections are in report.json and on the HTML page.
    """
    cols = []   # (material name, parameter, value, budget parameter dict)
    for m in materials:
        for pname, pdoc in ((m.get("uncertainty_budget") or {}).get("parameters") or {}).items():
            cols.append((m["name"], pname, m.get(pname), pdoc))
    if not cols:
        return []
    sources: dict = {}
    for *_, pdoc in cols:
        for sname, src in (pdoc.get("sources") or {}).items():
            sources.setdefault(sname, src.get("type", ""))
    cw = 7
    # the source column as wide as its longest name (normals_smoothing, diffuse_baseline), within reason
    nw = min(max([16] + [len(n) for n in sources]), 20)
    groups: List[Tuple[str, int]] = []
    for name, *_ in cols:
        if groups and groups[-1][0] == name:
            groups[-1] = (name, groups[-1][1] + 1)
        else:
            groups.append((name, 1))
    head1 = " " * (nw + 3) + "".join(f"{name[:cw * k - 1]:>{cw * k}}" for name, k in groups)
    head2 = f"{'source':<{nw}} {'':2}" + "".join(f"{p:>{cw}}" for _, p, _, _ in cols)
    out = ["1σ per source in % of the value", head1, head2]
    for sname, kind in sources.items():
        cells = [_pct(_relative_pct(((pdoc.get("sources") or {}).get(sname) or {}).get("sigma"), value))
                 for _, _, value, pdoc in cols]
        out.append(f"{sname[:nw]:<{nw}} {kind:2}" + "".join(f"{c:>{cw}}" for c in cells))
    out.append(f"{'combined':<{nw}} {'':2}" + "".join(f"{_pct(_relative_pct(pdoc.get('combined'), value)):>{cw}}"
                                                  for _, _, value, pdoc in cols))
    k = (materials[0].get("uncertainty_budget") or {}).get("coverage_factor")
    out.append("max of R, G, B; A statistical, B other")
    if k:
        out.append(f"intervals: k = {k:g}")   # its own line: the table's column is narrow
    return out


def _calibration_lines(cal: Optional[dict]) -> List[str]:
    if cal is None:
        return ["No light was given."]
    P, s = cal["position_mm"], cal.get("position_uncertainty_mm") or [None] * 3
    method = f", {cal['position_method']} method" if cal.get("position_method") else ""
    out = [f"P = [{', '.join(_pm(P[i], _get(s, i), 5) for i in range(3))}] mm (1σ){method}; from the "
           f"{cal.get('source')}"]
    if cal.get("created_utc"):
        d = cal.get("digitizer") or {}
        out.append(f"made {cal['created_utc']} ({cal.get('age_days_at_scan', float('nan')):.1f} days old at the "
                   f"{'scan' if cal.get('age_reference') == 'scan' else 'report'}), digitizer {d.get('model') or '?'} "
                   f"serial {d.get('serial_number') or '?'} firmware {d.get('firmware') or '?'}, lamp: "
                   f"{cal.get('lamp') or '(not named)'}")
    att = cal.get("attenuation")
    if att:
        unc = att.get("uncertainty") or {}
        out.append(f"  {'':<6} {'kq (1/mm²)':>18} {'kl (1/mm)':>20} {'kc':>16}")
        for k, ch in enumerate(("red", "green", "blue")):
            out.append(f"  {ch:<6} " + " ".join(f"{_pm(att[c][k], _get(unc.get(c), k), 4):>{w}}"
                                              for c, w in (("kq", 18), ("kl", 20), ("kc", 16))))
    for w in cal.get("warnings") or []:
        out.append(f"WARNING: {w}")
    return out


def _provenance_lines(prov: dict) -> List[str]:
    """Provenance for the page: the inputs' folder is written once as $D (report.json has every path in full)."""
    import os

    sw = prov.get("software") or {}
    inputs = prov.get("inputs") or []
    paths = [str(rec["path"]) for rec in inputs if rec.get("path")]
    try:
        common = os.path.commonpath(paths) if paths else ""
    except ValueError:       # paths on different drives
        common = ""
    if common in paths and len(paths) > 1 or common == os.sep:
        common = os.path.dirname(common) if common != os.sep else ""
    # the folder itself, not a longer name that starts with it
    pattern = re.compile(re.escape(common) + r"(?=[/\\\s:;]|$)")
    short = (lambda t: pattern.sub("$D", t)) if len(common) > 12 else (lambda t: t)
    out = [f"created {prov.get('created_utc')}; ReflectLab {sw.get('reflectlab')}, {sw.get('implementation')} "
           f"{sw.get('python')} on {sw.get('platform')}",
           "packages: " + ", ".join(f"{k} {v}" for k, v in (sw.get("packages") or {}).items())]
    if len(common) > 12:
        out.append(f"$D = {common}")
    out.append(f"invocation: {short(str(prov.get('invocation')))}")
    for rec in inputs:
        out.append(f"{rec['role']}: sha256 {rec.get('sha256') or 'missing'}  {short(str(rec['path']))}")
    for role, digest in (prov.get("memory_digests") or {}).items():
        out.append(f"{role}: sha256 {digest}")
    return out


#: the page's figure heights (in): L(r), class map and comparison, one material's two fit figures
ROW_IN = {"attenuation": 1.55, "images": 1.5, "fits": 1.27}


def report_blocks(doc: dict, figures) -> List[Block]:
    """The page's blocks in reading order: text from ``doc``, figures from ``figures`` (report._Figures)."""
    by_name = {name: (draw, size) for name, _, draw, size in figures.items}
    width = A4_IN[0] - 2 * MARGIN_IN
    scan = doc.get("scan")
    blocks: List[Block] = [_text_block([doc["title"]], size=12, weight="bold", mono=False)]
    meta = [f"Measurement report, ReflectLab {doc['provenance']['software']['reflectlab']}, written {doc['created_utc']}"]
    if scan:
        meta.append(f"Scan {scan['name']} (id {scan['scan_id']}), {scan['shape_px'][1]}x{scan['shape_px'][0]} px, "
                    f"acquired {scan['acquired_utc']} with {scan['device']} {scan.get('serial_number') or ''}")
    blocks.append(_text_block(meta, size=6.8, mono=False, width_in=width))
    if doc.get("warnings"):
        blocks.append(_text_block([f"WARNING: {w}" for w in doc["warnings"]], size=TABLE_PT, width_in=width))
    # 1. the materials | their budget (below them when the table of several materials is too wide)
    blocks.append(_heading("1. Materials (1σ) and their uncertainty budget"))
    mat_lines: List[str] = []
    for m in doc["materials"]:
        mat_lines += _material_lines(m) + [""]
    budget = compact_budget_lines(doc["materials"])
    budget_in = max((len(x) for x in budget[1:-1]), default=0) * MONO_EM * TABLE_PT / 72.0 + 0.05
    if budget and budget_in <= width - 3.6:
        blocks.append(_row([(width - budget_in - 0.15, _text_block(mat_lines[:-1], size=TABLE_PT,
                                                                    width_in=width - budget_in - 0.15)),
                            (budget_in, _text_block(budget, size=TABLE_PT, width_in=budget_in))]))
    else:
        blocks.append(_text_block(mat_lines[:-1], size=TABLE_PT, width_in=width))
        if budget:
            blocks.append(_text_block(budget, size=TABLE_PT, width_in=width))
    # 2. the calibration used | its L(r)
    blocks.append(_heading("2. Calibration used"))
    cal_in = width - 3.3 - 0.15 if "attenuation" in by_name else width
    cal_text = _text_block(_calibration_lines(doc.get("calibration")), size=TABLE_PT, width_in=cal_in)
    if "attenuation" in by_name:
        blocks.append(_row([(cal_in, cal_text), (3.3, _figure_cell(by_name["attenuation"][0], ROW_IN["attenuation"]))]))
    else:
        blocks.append(cal_text)
    # 3. the pixel classes | photo, render and their difference
    comp = doc.get("comparison") or {}
    blocks.append(_heading("3. Pixel classes; photo and render"))
    if "comparison" in by_name:
        mr = comp.get("mean_relative_pct") or []
        blocks.append(_text_block([f"render: {comp.get('render')}; {comp.get('pixels', 0):,} region pixels, "
                                   f"{comp.get('rms_relative_pct', float('nan')):.1f} % RMS difference in luminance; "
                                   "render/photo - 1: " + ", ".join(f"{x:+.1f}" for x in mr) + " % (R, G, B)"],
                                  size=TABLE_PT, width_in=width))
    else:
        blocks.append(_text_block([f"photo and render not shown: {comp.get('omitted', '')}"], size=TABLE_PT,
                                  width_in=width))
    classes = by_name.get("classes")
    images = [(2.6 if "comparison" in by_name else width,
               _figure_cell(lambda f: classes[0](f, below=True), ROW_IN["images"]))] if classes else []
    if "comparison" in by_name:
        images.append((width - (2.75 if images else 0.0), _figure_cell(by_name["comparison"][0], ROW_IN["images"])))
    if images:
        blocks.append(_row(images) if len(images) > 1 else images[0][1])
    # 4. the fits: a row per material (its diffuse-only and highlight pixels)
    fits = sorted({n.split("_", 1)[1] for n in by_name if n.startswith(("cosine_", "highlight_"))}, key=int)
    if fits:
        blocks.append(_heading("4. Fits"))
        for i in fits:
            cells = [(width / 2 - 0.075, _figure_cell(by_name[n][0], ROW_IN["fits"]))
                     for n in (f"cosine_{i}", f"highlight_{i}") if n in by_name]
            blocks.append(_row(cells) if len(cells) > 1 else replace(cells[0][1]))
    blocks.append(_heading("5. Provenance"))
    blocks.append(_text_block(_provenance_lines(doc["provenance"]), size=SMALL_PT, width_in=width))
    return blocks


def _figure_cell(draw: Callable, height_in: float) -> Block:
    """A figure drawn into its cell of the page, in the page's compact style."""
    def styled(fig):
        with matplotlib.rc_context(PAGE_RC):
            draw(fig)
    return Block(height_in, styled, min_scale=0.8)


def _pages(blocks: Sequence[Block]) -> List[List[Block]]:
    """The blocks packed onto pages: a text block is split where it meets the foot of a page, a figure
    may shrink to ``min_scale`` of its height to stay, a heading moves on with the block after it."""
    usable = A4_IN[1] - 2 * MARGIN_IN
    pages: List[List[Block]] = [[]]
    todo = list(blocks)
    while todo:
        b = todo.pop(0)
        room = usable - sum(x.height_in for x in pages[-1])
        if b.height_in <= room or not pages[-1]:
            pages[-1].append(b)
            continue
        parts = _split_text(b, room)
        if parts is not None:
            pages[-1].append(parts[0])
            todo.insert(0, parts[1])
        elif b.height_in * b.min_scale <= room:
            pages[-1].append(replace(b, height_in=room))
            continue
        else:
            todo.insert(0, b)
        carry = [pages[-1].pop()] if pages[-1] and pages[-1][-1].keep_with_next else []
        pages.append(carry)
    return [p for p in pages if p]


def page_figures(doc: dict, figures):
    """The report's A4 pages as matplotlib figures, one at a time (draw under :data:`report_figures.RC`)."""
    pages = _pages(report_blocks(doc, figures))
    for k, page in enumerate(pages):
        fig = rf.new_figure(*A4_IN)
        # the layout's pads are around every axes; the page margin is two empty columns
        fig.get_layout_engine().set(w_pad=0.01, h_pad=0.01, hspace=0.0, wspace=0.0)
        heights = [b.height_in for b in page]
        rest = max(A4_IN[1] - 2 * MARGIN_IN - sum(heights), 1e-3)
        grid = fig.subfigures(len(page) + 2, 3, height_ratios=[MARGIN_IN] + heights + [rest + MARGIN_IN],
                              width_ratios=[MARGIN_IN, A4_IN[0] - 2 * MARGIN_IN, MARGIN_IN])
        subs = grid[1:-1, 1]
        for block, sf in zip(page, subs):
            block.draw(sf)
        fig.text(0.5, 0.012, f"{doc['title']} - page {k + 1} of {len(pages)}", ha="center", fontsize=6,
                 color="#666666")
        yield fig


def report_pdf(doc: dict, figures) -> bytes:
    """The PDF bytes of the report: the A4 portrait page(s) of the blocks of :func:`report_blocks`."""
    buf = io.BytesIO()
    # the style must be in force while drawing; the collector is held off in the layout (rf.collector_paused)
    with matplotlib.rc_context(rf.RC), rf.vector_points(), rf.collector_paused():
        with PdfPages(buf, metadata={"Title": doc["title"], "Creator": "ReflectLab", "CreationDate": None}) as pdf:
            for fig in page_figures(doc, figures):
                pdf.savefig(fig, dpi=rf.RASTER_DPI)
    return buf.getvalue()
