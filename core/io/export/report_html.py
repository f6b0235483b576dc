"""The report as one self-contained HTML page (figures embedded as SVG data URIs; prints on A4).

Built from the ``report.json`` document and the figures' SVG bytes only, so the
page shows exactly the numbers the JSON holds.  No script, no external file, no
web font: it opens the same in any browser years later and prints with the
browser's own "Print to PDF": on screen one readable column, printed (``@media
print``) one A4 page laid out as ``report.pdf`` (a report of two materials; more
regions go on over a second page).
"""
from __future__ import annotations

import base64
import html
from typing import Iterable, List, Optional, Sequence, Tuple

import numpy as np

from .report_figures import format_pm

CSS = """
* { box-sizing: border-box; }
body { font-family: "DejaVu Sans", "Helvetica Neue", Arial, sans-serif; font-size: 10pt; color: #1a1a1a;
       max-width: 200mm; margin: 0 auto; padding: 6mm 4mm; line-height: 1.35; }
h1 { font-size: 15pt; margin: 0 0 2mm 0; }
h2 { font-size: 11.5pt; margin: 5mm 0 1.5mm 0; border-bottom: 1px solid #bbb; padding-bottom: 0.8mm; }
h3 { font-size: 10pt; margin: 3mm 0 1mm 0; }
h2, h3 { break-after: avoid; page-break-after: avoid; }
p { margin: 1mm 0; }
.meta { color: #444; font-size: 9pt; }
table { border-collapse: collapse; margin: 1mm 0 2mm 0; font-size: 9pt; }
th, td { border: 1px solid #ccc; padding: 0.6mm 1.6mm; text-align: left; vertical-align: top; }
th { background: #f1f3f6; font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
table.kv th { width: 42mm; }
.warn { background: #fff4d6; border-left: 3px solid #e0a000; padding: 1mm 2mm; margin: 1mm 0; }
.note { color: #555; font-size: 8.5pt; }
figure { margin: 2mm 0 3mm 0; break-inside: avoid; page-break-inside: avoid; }
figure img { width: 100%; height: auto; display: block; }
figcaption { font-size: 8.5pt; color: #444; margin-top: 0.5mm; }
code, .hash { font-family: "DejaVu Sans Mono", Consolas, monospace; font-size: 8pt; word-break: break-all; }
section { break-inside: auto; }
.channel-r { color: #c0392b; } .channel-g { color: #228b45; } .channel-b { color: #2a62b8; }
""" + """
@page { size: A4; margin: 10mm; }
@media print {
  /* One A4 page, laid out as the PDF (report_pdf.py): materials | budget, calibration | L(r), class map |
     photo, render, difference, the fits a row per material, provenance small at the foot.  The screen
     view above keeps its one wide column. */
  body { max-width: none; margin: 0; padding: 0; font-size: 6.2pt; line-height: 1.1; }
  h1 { font-size: 10pt; margin: 0 0 0.5mm 0; }
  h2 { font-size: 7.4pt; margin: 0.8mm 0 0.4mm 0; padding-bottom: 0.2mm; }
  h3 { font-size: 7pt; margin: 0.4mm 0 0.2mm 0; }
  p { margin: 0.3mm 0; }
  .meta { font-size: 6.2pt; }
  .note, figcaption { font-size: 5.2pt; }
  table { font-size: 5.8pt; margin: 0.2mm 0 0.4mm 0; }
  th, td { padding: 0 0.8mm; }
  table.kv th { width: 17mm; }
  .warn { padding: 0.3mm 1mm; margin: 0.3mm 0; }
  code, .hash { font-size: 5.2pt; }
  figure { margin: 0; }
  figcaption { margin-top: 0; line-height: 1.1; }
  .material, .calibration, .fit-row, .figures { display: grid; gap: 0 3mm; align-items: start; }
  /* values | facts; with a budget: values over facts | budget */
  .material { grid-template-columns: auto 1fr; }
  .material.with-budget { grid-template-columns: 1fr 1fr; grid-template-areas: "values budget" "facts budget"; }
  .with-budget .values { grid-area: values; } .with-budget .facts { grid-area: facts; }
  .with-budget .budget { grid-area: budget; }
  /* how each source was obtained stays on the screen and in report.json: printed, the table alone */
  .budget .methods, .screen-only { display: none; }
  .calibration { grid-template-columns: 1fr 1fr; }
  table.kv th { width: auto; white-space: nowrap; }
  .material, .calibration, .fit-row, figure, table, .warn { break-inside: avoid;
                                                                           page-break-inside: avoid; }
  /* the class map and the photo/render/difference strip share a row in proportion to their widths */
  .figures { grid-template-columns: 44fr 56fr; }
  #classes { grid-column: 1; grid-row: 1; } #comparison { grid-column: 2; grid-row: 1; }
  #fits { grid-column: 1 / -1; grid-row: 2; }
  .fit-row { grid-template-columns: 1fr 1fr; }
  figure img { max-height: 23mm; object-fit: contain; }
  #classes img, #comparison img { max-height: 25mm; }
  #comparison p { font-size: 5.6pt; }
  /* the L(r) curve may grow to the height of the calibration's tables beside it */
  .calibration img { max-height: 34mm; }
  #provenance { font-size: 5.2pt; }
  #provenance table { font-size: 5pt; }
  #provenance code { font-size: 4.6pt; }
  /* a digest on one line, a role on one line: only the paths wrap (long paths cost lines, not digests) */
  #provenance .hash { font-size: 4.6pt; white-space: nowrap; word-break: normal; }
  #provenance td:first-child { white-space: nowrap; }
}
"""

CHANNEL_ROWS = (("red", "channel-r"), ("green", "channel-g"), ("blue", "channel-b"))


def esc(text) -> str:
    """HTML-escaped text."""
    return html.escape(str(text), quote=True)


def data_uri(data: bytes, mime: str) -> str:
    """A ``data:`` URI of bytes (figures embedded in the page)."""
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _pick(seq, k):
    try:
        return seq[k]
    except (TypeError, IndexError, KeyError):
        return None


def _num(x, fmt: str = "{:.4g}") -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "n/a"
    return fmt.format(x) if np.isfinite(x) else "n/a"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]], cls: str = "") -> str:
    """A table of already-escaped cells (cells starting with '<td' are taken as they are)."""
    head = "".join(f"<th>{h}</th>" for h in header)
    body = []
    for row in rows:
        body.append("<tr>" + "".join(c if c.startswith("<td") else f"<td>{c}</td>" for c in row) + "</tr>")
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def _kv(rows: Iterable[Tuple[str, ...]]) -> str:
    """A key-value table of already-escaped cells; a row's optional third item is its class."""
    out = []
    for row in rows:
        cls = f' class="{esc(row[2])}"' if len(row) > 2 else ""
        out.append(f"<tr{cls}><th>{row[0]}</th><td>{row[1]}</td></tr>")
    return '<table class="kv"><tbody>' + "".join(out) + "</tbody></table>"


def _figure(svgs: dict, name: str) -> str:
    if name not in svgs:
        return ""
    caption, data = svgs[name]
    return (f'<figure id="fig-{esc(name)}"><img alt="{esc(caption)}" src="{data_uri(data, "image/svg+xml")}">'
            f"<figcaption>{esc(caption)}</figcaption></figure>")


# --------------------------------------------------------------------------------------- sections
def _material_section(m: dict) -> str:
    unc = m.get("uncertainty") or {}
    rows = []
    for k, (label, cls) in enumerate(CHANNEL_ROWS):
        rows.append([f'<td class="{cls}">{label}</td>',
                     f'<td class="num">{esc(format_pm(m["Rd"][k], _pick(unc.get("Rd"), k)))}</td>',
                     f'<td class="num">{esc(format_pm(m["Rs"][k], _pick(unc.get("Rs"), k)))}</td>'])
    counts = m.get("counts") or {}
    res = m.get("residuals") or {}
    settings = m.get("settings") or {}
    budget = m.get("uncertainty_budget")
    out = [f"<div class='material{' with-budget' if budget else ''}'><div class='values'>",
           f"<h3>{esc(m['name'])}</h3>",
           f"<p><i>n</i> = {esc(format_pm(m['n'], unc.get('n')))} &nbsp; (exponent of cos<sup><i>n</i></sup>"
           f"&nbsp;<i>&beta;</i>; uncertainties are 1&sigma;)</p>",
           _table(["channel", "R<sub>d</sub> (diffuse)", "R<sub>s</sub> (specular)"], rows), "</div>"]
    facts = []
    if counts:
        facts.append(("pixels", f"{counts.get('region', 'n/a')} in the region: {counts.get('diffuse_used', 'n/a')} "
                      f"used for R<sub>d</sub>, {counts.get('highlight_used', 'n/a')} for <i>n</i> and "
                      f"R<sub>s</sub>, {counts.get('interreflection', 0)} flagged as interreflection, "
                      f"{counts.get('saturated', 0)} saturated, {counts.get('unusable', 0)} unusable"))
    if res.get("cosine_fit_rms_relative") is not None:
        facts.append(("residuals", "cosine fit RMS " + ", ".join(
            _num(100 * float(x), "{:.2f}") + " %" for x in res["cosine_fit_rms_relative"]) + " of R<sub>d</sub> (R, G, B)"))
    if settings:
        facts.append(("fit", f"estimator {esc(settings.get('estimator', 'default'))}, &beta;<sub>t</sub> = "
                      f"{_num(settings.get('beta_threshold_deg'), '{:g}')}&deg;, interreflection detection "
                      f"{'on' if settings.get('interreflection_detection', True) else 'off'} "
                      f"({_num(settings.get('tolerance_sigma'), '{:g}')}&sigma;)"))
    if m.get("r_range_mm"):
        facts.append(("distance", f"r = {_num(m['r_range_mm'][0], '{:.0f}')}-{_num(m['r_range_mm'][1], '{:.0f}')} "
                      "mm from the lamp"))
    if m.get("reference"):
        facts.append(("reference", esc(m["reference"])))
    if m.get("undetermined"):
        facts.append(("undetermined", "R<sub>s</sub>, <i>n</i>: " + esc(m["undetermined"].get("reason", ""))))
    for w in (m.get("plausibility") or {}).get("warnings") or []:
        facts.append(("plausibility", f"<span class='warn'>{esc(w)}</span>"))
    comp = m.get("compensation")
    if comp:
        facts.append(("compensation", esc(compensation_text(comp))))
    if m.get("material_file"):
        # printed, the path is left to the provenance table (it lists the file with its SHA-256)
        facts.append(("file", f"<code>{esc(m['material_file'])}</code>", "screen-only"))
    if not m.get("plots"):
        facts.append(("plots", "no fit plots: " + esc(m.get("plots_note") or "the per-pixel table needs the scan, "
                                                     "the region mask and the light")))
    out.append(f"<div class='facts'>{_kv(facts)}</div>")
    if budget:
        out.append(f"<div class='budget'>{_budget_table(budget)}</div>")
    out.append("</div>")
    return "\n".join(out)


def compensation_text(comp: dict) -> str:
    """One line on a compensated fit: the modelled interreflection's share and the fit without compensation."""
    parts = ["fitted with interreflection compensation (METHOD §8)"]
    mr = comp.get("mean_relative")
    if mr:
        parts.append("modelled interreflection " + ", ".join(_num(100 * float(x), "{:.1f}") + " %" for x in mr)
                     + " of the observed intensity (R, G, B)")
    rd0 = (comp.get("initial") or {}).get("Rd")
    if rd0:
        parts.append("Rd without compensation " + ", ".join(_num(x, "{:.4f}") for x in rd0))
    return "; ".join(parts)


def _sigma_text(sigma) -> str:
    arr = np.atleast_1d(np.asarray(sigma, dtype=float)) if sigma is not None else np.array([np.nan])
    return ", ".join(_num(x, "{:.2g}") for x in arr)


def _budget_table(budget: dict) -> str:
    """The per-source uncertainty budget (``uncertainty_budget`` of a material or light document).

    A row per source, a column per parameter (1 sigma; R, G, B where per channel), the
    combined 1 sigma and the corrections added to the values; how each source was
    obtained follows in small print (once per source), so the table stays one screen high.
    """
    params = budget.get("parameters") or {}
    if not params:
        return ""
    k = budget.get("coverage_factor", 2.0)
    names = list(params)
    sources: dict = {}
    for p in params.values():
        for sname, src in (p.get("sources") or {}).items():
            entry = sources.setdefault(sname, {"type": src.get("type", ""), "methods": []})
            if src.get("method") and src["method"] not in entry["methods"]:
                entry["methods"].append(src["method"])
    rows = []
    for sname, entry in sources.items():
        cells = [f'<td class="num">{_sigma_text(((params[n].get("sources") or {}).get(sname) or {}).get("sigma"))}'
                 "</td>" if sname in (params[n].get("sources") or {}) else "<td></td>" for n in names]
        rows.append([esc(sname), esc(entry["type"])] + cells)
    rows.append(["<b>combined</b>", ""] + [f'<td class="num"><b>{_sigma_text(params[n].get("combined"))}</b></td>'
                                            for n in names])
    corrections: dict = {}
    for pname, corr in (budget.get("corrections") or {}).items():
        for cname, amount in corr.items():
            corrections.setdefault(cname, {})[pname] = amount
    for cname, by_param in corrections.items():
        rows.append([f"correction {esc(cname)}", ""] +
                    [f'<td class="num">{_sigma_text(by_param[n])}</td>' if n in by_param else "<td></td>"
                     for n in names])
    methods = "; ".join(f"<b>{esc(n)}</b>: {esc(' / '.join(e['methods']))}" for n, e in sources.items()
                        if e["methods"])
    return (f"<p class='note'>Uncertainty budget: 1&sigma; per source (R, G, B where per channel; type A "
            f"statistical, B by other means); expanded interval k = {_num(k, '{:g}')} in report.json; "
            "corrections are already added to the values.</p>" +
            _table(["source", "type"] + [esc(n) for n in names], rows) +
            (f"<p class='note methods'>{methods}.</p>" if methods else ""))


def _calibration_section(cal: Optional[dict], svgs: dict) -> str:
    if cal is None:
        return "<p>No light was given: the calibration is not shown.</p>"
    P = cal["position_mm"]
    s = cal.get("position_uncertainty_mm") or [None] * 3
    rows = [("light position P", " ".join(f"{'xyz'[i]} = {esc(format_pm(P[i], _pick(s, i)))}" for i in range(3))
             + " mm" + (" (1&sigma;)" if cal.get("position_uncertainty_mm") else " (no covariance recorded)"))]
    if cal.get("position_method"):
        rows.append(("estimated by", esc(f"{cal['position_method']} method, residual RMS "
                                         f"{_num(cal.get('position_residual_rms'), '{:.3g}')} "
                                         f"{cal.get('position_residual_unit') or ''}")))
    rows.append(("from", esc(cal.get("source", ""))))
    if cal.get("created_utc"):
        ref = "at the scan" if cal.get("age_reference") == "scan" else "today"
        rows.append(("made", f"{esc(cal['created_utc'])} ({_num(cal.get('age_days_at_scan'), '{:.1f}')} days old {ref})"))
    if cal.get("digitizer"):
        d = cal["digitizer"]
        rows.append(("digitizer", esc(f"{d.get('model') or '?'}, serial {d.get('serial_number') or '?'}, firmware "
                                      f"{d.get('firmware') or '?'}")))
    if cal.get("lamp") is not None:
        rows.append(("lamp", esc(cal.get("lamp") or "(not named)")))
    if cal.get("working_range_mm"):
        wr = cal["working_range_mm"]
        rows.append(("working range", f"r = {_num(wr[0], '{:.0f}')}-{_num(wr[1], '{:.0f}')} mm"))
    out = ["<div class='calibration'><div>", _kv(rows)]
    att = cal.get("attenuation")
    if att:
        unc = att.get("uncertainty") or {}
        res = att.get("residual_rms_relative") or [None] * 3
        trows = []
        for k, (label, cls) in enumerate(CHANNEL_ROWS):
            trows.append([f'<td class="{cls}">{label}</td>'] +
                         [f'<td class="num">{esc(format_pm(att[c][k], _pick(unc.get(c), k), 4))}</td>'
                          for c in ("kq", "kl", "kc")] +
                         [f'<td class="num">{_num(100 * float(res[k]), "{:.2f}") + " %" if res[k] is not None else "n/a"}</td>'])
        rng = att.get("range_mm")
        out.append("<p>Attenuation 1/L(r) = k<sub>q</sub> r<sup>2</sup> + k<sub>l</sub> r + k<sub>c</sub>"
                   + (f", fitted over r = {_num(rng[0], '{:.0f}')}-{_num(rng[1], '{:.0f}')} mm" if rng else "")
                   + ":</p>")
        out.append(_table(["channel", "k<sub>q</sub> (1/mm&sup2;)", "k<sub>l</sub> (1/mm)", "k<sub>c</sub>",
                           "residual RMS"], trows))
    else:
        out.append("<p class='warn'>The light has no attenuation L(r): run the light colour calibration.</p>")
    for w in cal.get("warnings") or []:
        out.append(f"<p class='warn'>{esc(w)}</p>")
    if cal.get("uncertainty_budget"):
        out.append(_budget_table(cal["uncertainty_budget"]))
    out += ["</div>", _figure(svgs, "attenuation"), "</div>"]
    return "\n".join(out)


def _comparison_section(comp: dict, svgs: dict) -> str:
    if comp.get("omitted"):
        return f"<p>Not shown: {esc(comp['omitted'])}.</p>"
    mr = comp.get("mean_relative_pct") or []
    how = comp.get("render", "")
    if comp.get("bounces") is not None:
        how += f" by the preview's renderer, {comp['bounces']} bounce(s) x {comp.get('samples')} samples"
    text = (f"<p>Render: {esc(how)}. Over {comp.get('pixels', 0):,} region pixels the "
            f"render differs from the photo by {_num(comp.get('rms_relative_pct'), '{:.1f}')} % RMS in luminance; "
            "summed over the regions, render / photo - 1 = " +
            ", ".join(_num(x, "{:+.1f}") + " %" for x in mr) + " (R, G, B).</p>")
    return text + _figure(svgs, "comparison")


def _provenance_section(prov: dict) -> str:
    sw = prov.get("software") or {}
    out = [_kv([("created", esc(prov.get("created_utc", ""))),
                ("invocation", f"<code>{esc(prov.get('invocation', ''))}</code>"),
                ("ReflectLab", esc(sw.get("reflectlab", ""))),
                ("Python", esc(f"{sw.get('implementation', '')} {sw.get('python', '')} on {sw.get('platform', '')}")),
                ("packages", esc(", ".join(f"{k} {v}" for k, v in (sw.get("packages") or {}).items())))])]
    rows = []
    for rec in prov.get("inputs") or []:
        size = f"{rec['bytes']:,} B" + (f", {len(rec['files'])} files" if rec.get("files") else "") \
            if rec.get("bytes") is not None else "missing"
        rows.append([esc(rec["role"]), f"<code>{esc(rec['path'])}</code>",
                     f"<span class='hash'>{esc(rec.get('sha256') or 'missing')}</span>", f'<td class="num">{size}</td>'])
    for role, digest in (prov.get("memory_digests") or {}).items():
        rows.append([esc(role), "(not saved)", f"<span class='hash'>{esc(digest)}</span>", "<td></td>"])
    if rows:
        out.append("<p class='note'>SHA-256 of every input; a folder's is the SHA-256 of its sorted "
                   "\"path&nbsp;&nbsp;digest\" lines (each file's digest is in report.json).</p>")
        out.append(_table(["input", "path", "SHA-256", "size"], rows))
    return "\n".join(out)


def report_html(doc: dict, svgs: Sequence[Tuple[str, str, bytes]]) -> str:
    """The page for a ``report.json`` document and the figures ``[(name, caption, svg bytes), ...]``."""
    figs = {name: (caption, data) for name, caption, data in svgs}
    scan = doc.get("scan")
    head = [f"<h1>{esc(doc['title'])}</h1>",
            f"<p class='meta'>Measurement report, ReflectLab {esc(doc['provenance']['software']['reflectlab'])}, "
            f"written {esc(doc['created_utc'])}</p>"]
    if scan:
        head.append(f"<p class='meta'>Scan <b>{esc(scan['name'])}</b> (id <code>{esc(scan['scan_id'])}</code>), "
                    f"{scan['shape_px'][1]}&times;{scan['shape_px'][0]} px, acquired {esc(scan['acquired_utc'])} with "
                    f"{esc(scan['device'])}{' serial ' + esc(scan['serial_number']) if scan.get('serial_number') else ''}"
                    f", encoding {esc(scan['encoding'])}, exposure {_num(scan['exposure'], '{:g}')}</p>")
    head += [f"<p class='warn'>{esc(w)}</p>" for w in doc.get("warnings") or []]
    body: List[str] = ["<section><h2>1. Materials</h2>",
                       "<p class='note'>Eq. (1): I = L(r) (R<sub>d</sub> cos&nbsp;&alpha; + R<sub>s</sub> "
                       "cos<sup><i>n</i></sup>&nbsp;&beta;); linear RGB, the white plate has R<sub>d</sub> = 1.</p>"]
    body += [_material_section(m) for m in doc["materials"]]
    body.append("</section><section><h2>2. Calibration used</h2>")
    body.append(_calibration_section(doc.get("calibration"), figs))
    # sections 3-5 in one grid: printed, the class map and the photo/render strip share a row above the fits
    body.append("</section><div class='figures'><section id='classes'><h2>3. Pixel classes</h2>")
    body.append(_figure(figs, "classes") or "<p>No class map was given.</p>")
    body.append("</section><section id='fits'><h2>4. Fits</h2>")
    fits = [n for n in figs if n.startswith(("cosine_", "highlight_"))]
    # a row per material: its cosine and highlight fits are named with the same number
    rows = {n.split("_", 1)[1]: [] for n in fits}
    for n in fits:
        rows[n.split("_", 1)[1]].append(_figure(figs, n))
    body.append("".join(f"<div class='fit-row'>{''.join(r)}</div>" for r in rows.values()) or
                "<p>No fit plots: they need the scan, each region's mask and the light (the fit is re-run with "
                "the material file's settings).</p>")
    body.append("</section><section id='comparison'><h2>5. Photo and render</h2>")
    body.append(_comparison_section(doc.get("comparison") or {}, figs))
    body.append("</section></div><section id='provenance'><h2>6. Provenance</h2>")
    body.append(_provenance_section(doc["provenance"]))
    body.append("</section>")
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<meta name='generator' content='ReflectLab {esc(doc['provenance']['software']['reflectlab'])}'>"
            f"<title>{esc(doc['title'])}</title><style>{CSS}</style></head>\n<body>\n" + "\n".join(head) + "\n"
            + "\n".join(body) + "\n</body></html>\n")
