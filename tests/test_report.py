"""The measurement report: from a small virtual-lab scan to an HTML page a real browser renders, a PDF and JSON.

The lab: the paper's white and red cylinders (160 x 120 px, one bounce of
interreflection), the light of its truth file, and a calibration whose
attenuation is fitted from three synthesised white-plate scans (so the L(r)
samples the page plots are real fit input, not drawn from the truth).
"""
from __future__ import annotations

import hashlib
import json
import re
import shutil
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from scipy import ndimage

from reflectlab.core.model.calibration import Calibration
from reflectlab.core.cli import main
from reflectlab.core.io.export import report_figures as rf
from reflectlab.core.io.export.provenance import input_record
from reflectlab.core.io.export.report import inputs_from_session
from reflectlab.core.pipelines.report import write_report
from reflectlab.core.io.imageio import write_mask
from reflectlab.core.method.light_color import fit_attenuation
from reflectlab.core.model.light_model import Light
from reflectlab.core.model.light_file import load_light
from reflectlab.core.method.reflectance import fit_reflectance
from reflectlab.core.model.fit_result import FitSettings, PixelTable, save_fit
from reflectlab.core.lab.resources import scene_path
from reflectlab.core.io.scan_io import load_scan
from reflectlab.core.lab.scene import load_scene
from reflectlab.core.model.session import CompensationRecord, Session
from reflectlab.core.lab.synth import load_truth, object_mask, save_synth, synthesize

SMALL = {"digitizer": {"width_px": 160, "height_px": 120}, "render": {"bounces": 1, "samples": 16}}
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("report_lab")
    save_synth(synthesize(load_scene(scene_path("paper_pair"), overrides=SMALL)), root / "scan")
    truth = load_truth(root / "scan")
    (root / "light.json").write_text(json.dumps(truth["light"]))
    light = load_light(root / "light.json")
    plates = []
    for i in (1, 3, 5):
        save_synth(synthesize(load_scene(scene_path(f"plate_{i}"), overrides=SMALL)), root / f"plate_{i}")
        plates.append(load_scan(root / f"plate_{i}"))
    att = fit_attenuation(plates, light.position_mm)
    att_doc = att.to_dict()
    att_doc.update(r_bins_mm=att.r_bins_mm.tolist(), L_bins=att.L_bins.tolist())
    cov = np.diag([0.4, 0.3, 0.5]) ** 2
    cal_light = Light(light.position_mm, cov, att.attenuation, {})
    cal = Calibration(cal_light, "2026-11-03T09:12:00Z", {"model": "ReflectLab virtual digitizer",
                                                         "serial_number": "VL-0001", "firmware": "1.0"},
                      "halogen 50 W", {"method": "streak", "residual_rms": 0.01, "residual_unit": "rad"},
                      att_doc, [], (380.0, 900.0))
    cal.save(root / "calibration.json")
    cal_light.save(root / "light.json")          # the same light as a plain light file
    scan = load_scan(root / "scan")
    for name in ("white_cylinder", "red_cylinder"):
        mask = ndimage.binary_erosion(object_mask(root / "scan", name), iterations=2)
        write_mask(root / f"{name}.png", mask)
        # the white cylinder's file has the fit's uncertainty budget, the red one's (as older files) none
        fit = fit_reflectance(scan, mask, cal_light, FitSettings(), budget=name == "white_cylinder")
        save_fit(fit, root / f"{name}.material.json", name=name)
    return root


def _report_cli(lab, out, *extra):
    return main(["report", "--scan", str(lab / "scan"), "--material",
                 f"{lab / 'white_cylinder.material.json'}:{lab / 'white_cylinder.png'}",
                 "--material", f"{lab / 'red_cylinder.material.json'}:{lab / 'red_cylinder.png'}",
                 "--light", str(lab / "calibration.json"), "-o", str(out), *extra])


@pytest.fixture(scope="module")
def written(lab, tmp_path_factory):
    out = tmp_path_factory.mktemp("report_out") / "rep"
    assert _report_cli(lab, out, "--render-samples", "8") == 0
    return out


def test_report_cli_writes_page_pdf_json_and_figures(lab, written, capsys):
    doc = json.loads((written / "report.json").read_text())
    assert doc["format"] == "reflectlab.report" and doc["version"] == 2
    names = [m["name"] for m in doc["materials"]]
    assert names == ["white_cylinder", "red_cylinder"]
    white = doc["materials"][0]
    truth = json.loads((lab / "white_cylinder.material.json").read_text())
    assert white["Rd"] == truth["Rd"] and white["uncertainty"] == truth["uncertainty"] and white["plots"]
    # the plots' re-run reproduces both files (the white one's values carry its budget's corrections)
    assert doc["warnings"] == []
    cal = doc["calibration"]
    assert cal["source"] == "calibration file" and cal["lamp"] == "halogen 50 W"
    assert cal["digitizer"]["serial_number"] == "VL-0001"
    # the calibration is dated 2026-11-03, the scan today: its age is counted at the scan
    assert cal["age_reference"] == "scan" and cal["age_days_at_scan"] > 1
    comp = doc["comparison"]
    assert comp["render"] == "rendered for this report" and comp["pixels"] > 3000
    # the fitted materials re-render the photo: a bounce of interreflection, 16 samples, a few % apart
    assert 0 < comp["rms_relative_pct"] < 15 and all(abs(x) < 6 for x in comp["mean_relative_pct"])
    assert sorted(doc["files"]["figures"]) == sorted(
        f"figures/{n}.svg" for n in ("attenuation", "classes", "cosine_1", "highlight_1", "cosine_2",
                                     "highlight_2", "comparison"))
    for fig in doc["files"]["figures"]:
        data = (written / fig).read_bytes()
        assert ET.fromstring(data).tag.endswith("svg")
        assert len(data) < 500_000, (fig, len(data))
    pdf = (written / "report.pdf").read_bytes()
    assert pdf.startswith(b"%PDF")
    # one A4 page a person files in a lab notebook: two materials, their budget, the calibration, the class
    # map, photo vs render, the four fit figures and the provenance (the page objects: /Type /Page, not /Pages)
    assert len(re.findall(rb"/Type\s*/Page\b(?!s)", pdf)) == 1
    assert re.search(rb"/MediaBox\s*\[\s*0\s+0\s+595\.44\s+841\.68\s*\]", pdf), "A4 portrait"
    rows = (written / "classes.csv").read_text().splitlines()
    assert rows[0] == "u,v,region,class_code,class_name"
    assert len(rows) - 1 == sum(m["region"]["pixels"] for m in doc["materials"])


def test_provenance_hashes_every_input_and_records_the_command(lab, written):
    prov = json.loads((written / "report.json").read_text())["provenance"]
    by_role = {r["role"]: r for r in prov["inputs"]}
    assert set(by_role) >= {"scan", "calibration", "material white_cylinder", "region mask red_cylinder"}
    cal = by_role["calibration"]
    assert cal["sha256"] == hashlib.sha256((lab / "calibration.json").read_bytes()).hexdigest()
    scan = by_role["scan"]
    assert scan["kind"] == "folder" and {f["path"] for f in scan["files"]} >= {"scan.json", "points.npy",
                                                                                 "image.png"}
    assert scan["sha256"] == input_record("scan", lab / "scan")["sha256"]
    assert prov["invocation"].startswith("reflectlab report --scan ")
    assert f"--light {lab / 'calibration.json'}" in prov["invocation"]
    pk = prov["software"]["packages"]
    assert pk["numpy"] == np.__version__ and pk["matplotlib"] != "not installed"


def test_html_is_self_contained_and_shows_the_numbers(written):
    page = (written / "report.html").read_text()
    assert "src=\"http" not in page and "<script" not in page and "<link" not in page
    assert page.count("data:image/svg+xml;base64,") == 7
    doc = json.loads((written / "report.json").read_text())
    assert rf.format_pm(doc["materials"][0]["n"], doc["materials"][0]["uncertainty"]["n"]) in page
    assert doc["provenance"]["inputs"][0]["sha256"] in page
    assert "halogen 50 W" in page and "VL-0001" in page
    # the white cylinder's real budget (core.method.fit_budget) is tabulated, with the corrections it applied
    budget = doc["materials"][0]["uncertainty_budget"]
    assert budget and doc["materials"][1]["uncertainty_budget"] is None
    assert page.count("Uncertainty budget") == 1
    for source in budget["parameters"]["Rd"]["sources"]:
        assert f"<td>{source}</td>" in page
    for name in (budget.get("corrections") or {}).get("n", {}):
        assert page.count(f"<td>correction {name}</td>") == 1


def test_report_renders_in_headless_chromium(written, tmp_path):
    # not skipped when missing: .ci/install-deps installs both, and a green run must mean a browser looked
    assert CHROMIUM, "no chromium on PATH: install Debian's chromium (bash .ci/install-deps does)"
    from playwright import sync_api
    problems, shot = [], tmp_path / "report.png"
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"])
        try:
            page = browser.new_page(viewport={"width": 900, "height": 1200})
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
                    if m.type in ("error", "warning") else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
            page.goto((written / "report.html").as_uri())
            page.wait_for_load_state("load")
            images = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth, "
                                   "i.naturalHeight, i.getBoundingClientRect().width])")
            headings = page.evaluate("Array.from(document.querySelectorAll('h2')).map(h => h.textContent)")
            overflow = page.evaluate("document.documentElement.scrollWidth > window.innerWidth")
            page.screenshot(path=str(shot), full_page=True)
            # printed (the browser's own "Print to PDF"): the @media print layout on one A4 page
            pdf = page.pdf(format="A4")
            page.emulate_media(media="print")
            boxes = page.evaluate("Object.fromEntries(['fig-classes', 'fig-comparison', 'fig-cosine_1', "
                                  "'fig-highlight_1', 'fig-cosine_2', 'fig-attenuation', 'provenance'].map(i => "
                                  "[i, document.getElementById(i).getBoundingClientRect().toJSON()]))")
            page.set_viewport_size({"width": 718, "height": 1047})     # A4 less the 10 mm margins, at 96 dpi
            page.screenshot(path=str(tmp_path / "report_print.png"), full_page=True)
        finally:
            browser.close()
    assert problems == []
    # one A4 page a person files: the page objects (/Type /Page, not /Pages), A4 portrait
    assert len(re.findall(rb"/Type\s*/Page\b(?!s)", pdf)) == 1
    assert re.search(rb"/MediaBox\s*\[\s*0\s+0\s+59[56](\.\d+)?\s+84[23](\.\d+)?\s*\]", pdf), "A4 portrait"
    # ... laid out as the PDF: class map beside photo/render, a material's two fits in a row, the next below
    def beside(left, right):
        return boxes[right]["left"] >= boxes[left]["right"] and boxes[right]["top"] < boxes[left]["bottom"]
    assert beside("fig-classes", "fig-comparison") and beside("fig-cosine_1", "fig-highlight_1")
    assert boxes["fig-cosine_2"]["top"] >= boxes["fig-cosine_1"]["bottom"]
    assert boxes["fig-attenuation"]["width"] < 0.6 * boxes["provenance"]["width"]   # beside the calibration
    assert len(images) == 7
    for complete, w, h, shown in images:
        assert complete and w > 300 and h > 100 and shown > 500   # decoded, and drawn at page width
    assert headings == ["1. Materials", "2. Calibration used", "3. Pixel classes", "4. Fits",
                        "5. Photo and render", "6. Provenance"]
    assert not overflow
    assert shot.stat().st_size > 50_000


def test_export_format_report_is_the_same_report(lab, tmp_path, capsys):
    out = tmp_path / "exp"
    assert main(["export", str(lab / "white_cylinder.material.json"), "--format", "report", "-o", str(out),
                 "--scan", str(lab / "scan"), "--region", str(lab / "white_cylinder.png"),
                 "--light", str(lab / "light.json"), ]) == 0
    doc = json.loads((out / "report.json").read_text())
    assert [m["name"] for m in doc["materials"]] == ["white_cylinder"] and doc["materials"][0]["plots"]
    assert doc["calibration"]["source"] == "light file" and doc["calibration"]["created_utc"] is None
    assert doc["warnings"] == []
    assert (out / "report.html").is_file() and (out / "report.pdf").is_file()
    assert "wrote" in capsys.readouterr().out


def test_report_of_a_material_alone_says_what_is_missing(lab, tmp_path, capsys):
    out = tmp_path / "alone"
    assert main(["report", "--material", str(lab / "red_cylinder.material.json"), "-o", str(out), "--no-pdf"]) == 0
    text = capsys.readouterr().out
    assert "no fit plots for red_cylinder" in text and "no photo vs render" in text
    doc = json.loads((out / "report.json").read_text())
    assert doc["files"]["pdf"] is None and not (out / "report.pdf").exists()
    # the class map beside the material file is still shown
    assert doc["files"]["figures"] == ["figures/classes.svg"]
    assert "No fit plots" in (out / "report.html").read_text()


def test_report_errors_name_the_remedy(lab, tmp_path, capsys):
    assert main(["report", "-o", str(tmp_path / "r")]) == 2
    assert "give --session SESSION, or --material" in capsys.readouterr().err
    assert main(["report", "--material", f"{lab / 'red_cylinder.material.json'}:{lab / 'red_cylinder.png'}",
                 "-o", str(tmp_path / "r")]) == 2
    assert "add --scan SCAN" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert _report_cli(lab, tmp_path / "file") == 2
    assert "is a file; give a folder" in capsys.readouterr().err
    assert main(["report", "--session", str(tmp_path / "none"), "-o", str(tmp_path / "r")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_session_report_uses_its_preview_and_records_a_gui_session(lab, tmp_path):
    scan = load_scan(lab / "scan")
    light = load_light(lab / "calibration.json")
    s = Session()
    name = s.add_scan(scan, "object", "paper_pair")
    region = s.add_region(name, "material", "white", np.asarray(
        ndimage.binary_erosion(object_mask(lab / "scan", "white_cylinder"), iterations=2)))
    s.set_light(light)
    fit = fit_reflectance(scan, region.mask, light, FitSettings())
    summary = {"region_ids": [region.id], "regions": {str(region.id): {
        "name": "white", "initial": {"Rd": [0.83, 0.86, 0.9]}, "mean_relative": [0.05, 0.04, 0.03]}}}
    s.set_compensation(CompensationRecord(name, summary), {region.id: fit})
    inputs = inputs_from_session(s, invocation="GUI session", render_samples=4)
    assert inputs.memory_digests and inputs.inputs == []       # unsaved: the scan's arrays are hashed
    result = write_report(tmp_path / "gui", inputs, formats=("html",))
    doc = result.document
    assert doc["provenance"]["invocation"] == "GUI session" and doc["comparison"]["samples"] == 4
    assert result.html_path.is_file() and result.pdf_path is None
    page = result.html_path.read_text()
    assert "modelled interreflection 5.0 %, 4.0 %, 3.0 % of the observed intensity" in page
    assert "Rd without compensation 0.8300, 0.8600, 0.9000" in page
    s.save(tmp_path / "sess")
    assert main(["report", "--session", str(tmp_path / "sess"), "--render-samples", "0", "--no-pdf", "-o",
                 str(tmp_path / "cli")]) == 0
    doc = json.loads((tmp_path / "cli" / "report.json").read_text())
    assert doc["materials"][0]["name"] == "white" and doc["comparison"]["omitted"].startswith("rendering was turned")
    assert doc["provenance"]["inputs"][0]["role"] == "session"


def test_a_million_pixel_table_gives_a_small_svg():
    rng = np.random.default_rng(3)
    n = 1_000_000
    ca = rng.uniform(0.2, 1, n)
    cls = np.where(rng.uniform(size=n) < 0.9, 1, 3).astype(np.uint8)
    i_l = 0.5 * ca[:, None] + rng.normal(0, 0.01, (n, 3))
    px = PixelTable(np.zeros(n, int), np.zeros(n, int), cls, ca, np.full(n, 40.0), np.full(n, 600.0), i_l,
                    np.full((n, 3), np.nan))
    from reflectlab.core.model.material import Material

    mat = Material([0.5] * 3, [0.1] * 3, 50.0, "m", {"uncertainty": {"Rd": [1e-4] * 3}})
    data = rf.drawn_figure(lambda f: rf.draw_cosine_fit(f, px, mat, name="m"), 6.8, 2.7)
    assert len(data) < 500_000
    text = data.decode("utf-8")
    assert "<image" in text                      # the used pixels became a density image


def test_format_pm_rounds_to_the_uncertainty():
    assert rf.format_pm(0.819839, 0.00046) == "0.81984 ± 0.00046"
    assert rf.format_pm(113.204, 0.83) == "113.20 ± 0.83"
    assert rf.format_pm(0.5, None) == "0.5"
    assert rf.format_pm(float("nan"), 0.1) == "n/a"
    assert rf.format_pm(3.9853e-7, 4.3e-9) == "(3.985 ± 0.043)e-07"
    assert rf.format_pm(0.0018003, 4.9e-6) == "(1.8003 ± 0.0049)e-03"
    assert rf.format_pm(-131.8, 0.4) == "-131.80 ± 0.40"


def test_classes_csv_is_row_major_per_region():
    from reflectlab.core.io.export.report import ReportRegion, classes_csv
    from reflectlab.core.model.material import Material

    mat = Material([0.5] * 3, [0.1] * 3, 50.0)
    cm = np.array([[0, 2], [1, 0]], np.uint8)
    rows = classes_csv([ReportRegion("a,b", mat, class_map=cm), ReportRegion("c", mat)]).splitlines()
    assert rows == ["u,v,region,class_code,class_name", '1,0,"a,b",2,highlight', '0,1,"a,b",1,diffuse_only']


def test_figures_never_load_a_gui_backend():
    # MPLBACKEND names a GUI backend, as on a desktop; the report draws on Agg and never imports pyplot
    import os
    import subprocess
    import sys

    code = ("import sys\n"
            "from reflectlab.core.io.export import report_figures as rf\n"
            "from reflectlab.core.model.light_model import Attenuation\n"
            "data = rf.drawn_figure(lambda f: rf.draw_attenuation(f, Attenuation([1e-6]*3, [1e-3]*3, [1]*3), "
            "working_range_mm=(400, 800)), 6, 3)\n"
            "assert data.lstrip().startswith(b'<?xml'), data[:40]\n"
            "print(','.join(sorted(n for n in sys.modules if n.split('.')[0] in "
            "('PySide6', 'PyQt5', 'PyQt6', 'tkinter', 'gi') or n == 'matplotlib.pyplot')))\n")
    env = dict(os.environ, MPLBACKEND="QtAgg")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_no_text_or_legend_is_clipped_and_no_legend_covers_data(lab):
    import matplotlib

    from reflectlab.core.io.export import report as rep
    from reflectlab.core.pipelines.preview import render_regions

    inputs = rep.inputs_from_files(
        [("", lab / f"{n}.material.json", lab / f"{n}.png") for n in ("white_cylinder", "red_cylinder")],
        scan=lab / "scan", light=lab / "calibration.json", render_samples=2)
    comparison, _ = rep._comparison(inputs, render_regions, None, None)
    figs = rep._figures(inputs, rep.calibration_summary(inputs), comparison)
    assert len(figs.items) == 7
    for name, _, draw, (w, h) in figs.items:
        with matplotlib.rc_context(rf.RC):
            fig = rf.new_figure(w, h)
            draw(fig)
            fig.canvas.draw()
            renderer = fig.canvas.get_renderer()
            page = fig.bbox.padded(1.0)
            # what is drawn: each axes with its ticks, labels and title; the figure's own texts and legends
            boxes = [(f"axes {ax.get_label() or i}", ax.get_tightbbox(renderer)) for i, ax in enumerate(fig.axes)]
            in_axes = {id(t) for ax in fig.axes for t in ax.findobj(matplotlib.text.Text)}
            in_legends = {id(t) for lg in fig.legends for t in lg.findobj(matplotlib.text.Text)}
            boxes += [(t.get_text(), t.get_window_extent(renderer)) for t in fig.findobj(matplotlib.text.Text)
                      if id(t) not in in_axes | in_legends and t.get_visible() and t.get_text().strip()]
            boxes += [("legend", lg.get_window_extent(renderer)) for lg in fig.legends]
            for what, box in boxes:
                assert page.contains(box.x0, box.y0) and page.contains(box.x1, box.y1), (name, what, box)
            data = [ax.get_window_extent(renderer) for ax in fig.axes if ax.get_label() != "<colorbar>"]
            for legend in fig.legends:
                lb = legend.get_window_extent(renderer)
                assert all(not lb.overlaps(ax) for ax in data), (name, "legend over the data")
            assert not any(ax.get_legend() for ax in fig.axes), name


def test_the_uncertainty_budget_is_shown_when_the_material_has_one(lab, tmp_path):
    doc = json.loads((lab / "red_cylinder.material.json").read_text())
    doc["uncertainty_budget"] = {"coverage_factor": 2.0, "parameters": {
        "Rd": {"unit": "1", "sources": {
            "statistical": {"sigma": [1e-4, 2e-4, 3e-4], "type": "A", "method": "WLS covariance"},
            "light position": {"sigma": [0.004, 0.004, 0.005], "type": "B", "method": "P moved by its 1 sigma"}},
               "combined": [0.004, 0.004, 0.005], "combination": "root-sum-square"},
        "n": {"unit": "1", "sources": {"statistical": {"sigma": 0.58, "type": "A", "method": "Gauss-Newton"}},
              "combined": 0.58}}}
    shutil.copy(lab / "red_cylinder.material.classes.png", tmp_path / "red_cylinder.material.classes.png")
    (tmp_path / "red_cylinder.material.json").write_text(json.dumps(doc))
    assert main(["report", "--material", str(tmp_path / "red_cylinder.material.json"), "--no-pdf",
                 "-o", str(tmp_path / "r")]) == 0
    page = (tmp_path / "r" / "report.html").read_text()
    assert "Uncertainty budget" in page and "P moved by its 1 sigma" in page and "0.004, 0.004, 0.005" in page
    assert "<td>light position</td><td>B</td>" in page
    from reflectlab.core.io.export.report_pdf import compact_budget_lines

    rows = compact_budget_lines([{**doc, "name": "red"}])    # the PDF's compact table of the same budget
    # the light position's share: its largest 1 sigma over R, G, B in % of the value
    share = max(100 * s / v for s, v in zip([0.004, 0.004, 0.005], doc["Rd"]))
    expected = f"{share:.2f}" if share < 0.995 else f"{share:.1f}"
    row = next(r for r in rows if r.startswith("light position"))
    assert row.split()[2:4] == ["B", expected], row
    end = next(i for i, r in enumerate(rows) if r.startswith("combined"))
    assert len({len(r) for r in rows[1:end + 1]}) == 1         # aligned columns, the heads to the combined row
    back = json.loads((tmp_path / "r" / "report.json").read_text())
    assert back["materials"][0]["uncertainty_budget"] == doc["uncertainty_budget"]
    # without a budget the page has no budget table
    assert main(["report", "--material", str(lab / "red_cylinder.material.json"), "--no-pdf",
                 "-o", str(tmp_path / "r2")]) == 0
    assert "Uncertainty budget" not in (tmp_path / "r2" / "report.html").read_text()


def test_shrunk_averages_blocks_and_ignores_nan():
    img = np.arange(16, dtype=float).reshape(4, 4)
    img[0, 0] = np.nan
    out = rf.shrunk(img, max_px=2)
    assert out.shape == (2, 2)
    assert out[0, 0] == pytest.approx((1 + 4 + 5) / 3) and out[1, 1] == pytest.approx((10 + 11 + 14 + 15) / 4)
    assert rf.shrunk(img, max_px=4).shape == (4, 4)
    rgb = np.ones((601, 300, 3))
    assert rf.shrunk(rgb).shape == (200, 100, 3)


def test_pdf_pages_split_text_and_keep_headings_with_what_follows():
    from reflectlab.core.io.export import report_pdf as rp

    def fig_block(h):
        return rp.Block(h, lambda f: None, min_scale=0.8)

    usable = rp.A4_IN[1] - 2 * rp.MARGIN_IN
    text = rp._text_block([f"line {i}" for i in range(40)])
    pages = rp._pages([fig_block(usable - 2.0), text, rp._heading("next"), fig_block(4.0)])
    lines = [b.lines for p in pages for b in p if b.lines]
    assert sum(len(x) for x in lines) == 40 and len(lines) == 2     # the text went on over the page break
    assert all(sum(b.height_in for b in p) <= usable + 1e-9 for p in pages)
    headed = [p for p in pages if any(b.keep_with_next for b in p)][0]
    assert not headed[-1].keep_with_next                             # a heading never ends a page
    # a figure a little too tall for the rest of the page shrinks onto it
    pages = rp._pages([fig_block(usable - 3.0), fig_block(3.3)])
    assert len(pages) == 1 and pages[0][1].height_in == pytest.approx(3.0)


def test_a_material_reported_with_another_light_is_flagged(lab, tmp_path, capsys):
    doc = json.loads((lab / "calibration.json").read_text())
    doc["light"]["kc"] = [1.2 * x for x in doc["light"]["kc"]]     # a lamp 20 % brighter than the fit's
    (tmp_path / "other.json").write_text(json.dumps(doc))
    assert main(["report", "--scan", str(lab / "scan"), "--material",
                 f"{lab / 'red_cylinder.material.json'}:{lab / 'red_cylinder.png'}", "--light",
                 str(tmp_path / "other.json"), "--no-pdf", "--render-samples", "0", "-o", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "warning: red_cylinder: the fit re-run for the plots gives Rd" in out
    page = (tmp_path / "r" / "report.html").read_text()
    assert "not the one it was fitted with" in page
    # the same light: no warning
    assert main(["report", "--scan", str(lab / "scan"), "--material",
                 f"{lab / 'red_cylinder.material.json'}:{lab / 'red_cylinder.png'}", "--light",
                 str(lab / "calibration.json"), "--no-pdf", "--render-samples", "0", "-o", str(tmp_path / "r2")]) == 0
    assert json.loads((tmp_path / "r2" / "report.json").read_text())["warnings"] == []


def test_a_materials_json_of_several_regions_is_reported(lab, tmp_path, capsys):
    assert main(["fit", str(lab / "scan"), "--region", str(lab / "white_cylinder.png"), "--region",
                 str(lab / "red_cylinder.png"), "--light", str(lab / "calibration.json"),
                 "-o", str(tmp_path / "materials.json")]) == 0
    capsys.readouterr()
    assert main(["report", "--scan", str(lab / "scan"), "--material", str(tmp_path / "materials.json"),
                 "--light", str(lab / "calibration.json"), "--no-pdf", "--render-samples", "0",
                 "-o", str(tmp_path / "r")]) == 0
    doc = json.loads((tmp_path / "r" / "report.json").read_text())
    assert [m["name"] for m in doc["materials"]] == ["white_cylinder", "red_cylinder"]
    assert all(m["plots"] for m in doc["materials"]) and doc["warnings"] == []
    assert [r["role"] for r in doc["provenance"]["inputs"]].count("materials materials.json") == 1
    # the same file as if compensated: numbers, compensation and class maps, no plots (and why)
    md = json.loads((tmp_path / "materials.json").read_text())
    md["compensation"] = {"history": [{"regions": [{"Rd": [0.9, 0.9, 0.9]}, {"Rd": [0.8, 0.4, 0.3]}]}]}
    for m in md["materials"]:
        m["interreflection"] = {"mean_relative": [0.05, 0.04, 0.03], "remaining_excess_relative": [0, 0, 0]}
    (tmp_path / "materials.json").write_text(json.dumps(md))
    assert main(["report", "--scan", str(lab / "scan"), "--material", str(tmp_path / "materials.json"),
                 "--light", str(lab / "calibration.json"), "--no-pdf", "--render-samples", "0",
                 "-o", str(tmp_path / "c")]) == 0
    assert "no fit plots for white_cylinder: a compensated fit" in capsys.readouterr().out
    page = (tmp_path / "c" / "report.html").read_text()
    assert "Rd without compensation 0.9000" in page and "figures/classes.svg" in json.dumps(
        json.loads((tmp_path / "c" / "report.json").read_text())["files"])
    assert main(["report", "--scan", str(lab / "scan"), "--material",
                 f"{tmp_path / 'materials.json'}:{lab / 'red_cylinder.png'}", "-o", str(tmp_path / "x")]) == 2
    assert "holds several regions: give it without a mask" in capsys.readouterr().err
