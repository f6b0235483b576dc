"""The measurement report: JSON provenance, class CSV, and the plots as SVG and PNG."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np

from reflectlab.core.export.report import Plot, classes_csv, write_report
from reflectlab.core.imageio import read_image
from reflectlab.core.material import Material
from reflectlab.core.reflectance import PixelTable


def _pixels(material, n_diff=300, n_high=120, seed=0):
    rng = np.random.default_rng(seed)
    n = n_diff + n_high
    cls = np.r_[np.ones(n_diff, np.uint8), np.full(n_high, 2, np.uint8)]
    cls[:20] = 3
    ca = rng.uniform(0.3, 1.0, n)
    beta = np.r_[rng.uniform(20, 60, n_diff), rng.uniform(0, 20, n_high)]
    lobe = material.Rs[None, :] * np.cos(np.radians(beta))[:, None] ** material.n
    i_over_l = material.Rd[None, :] * ca[:, None] + lobe + rng.normal(0, 0.002, (n, 3))
    is_l = np.full((n, 3), np.nan)
    is_l[cls == 2] = (i_over_l - material.Rd[None, :] * ca[:, None])[cls == 2]
    v, u = np.divmod(np.arange(n), 40)
    return PixelTable(v, u, cls, ca, beta, np.full(n, 600.0), i_over_l, is_l)


def test_report_files_and_provenance(tmp_path):
    mat = Material([0.5, 0.3, 0.2], [0.2, 0.2, 0.1], 60.0, "paint",
                   {"uncertainty": {"Rd": [0.001] * 3, "Rs": [0.002] * 3, "n": 1.5},
                    "counts": {"region": 420, "diffuse_used": 280}, "residuals": {"cosine_fit_rms": [0.002] * 3},
                    "settings": {"beta_threshold_deg": 20.0, "estimator": "default", "tolerance_sigma": 3.0},
                    "scan_id": "scan-1", "light_position_mm": [1, 2, 3], "r_range_mm": [590, 610]})
    px = _pixels(mat)
    cm = np.zeros((12, 40), np.uint8)
    cm[px.v, px.u] = px.cls
    doc = write_report(tmp_path / "rep", mat, cm, px, ["scan-1"], "m.json", "light.json")
    back = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert back == json.loads(json.dumps(doc))
    assert back["provenance"]["scan_ids"] == ["scan-1"] and back["estimator"] == "default"
    assert back["thresholds"]["beta_threshold_deg"] == 20.0 and back["uncertainty"]["n"] == 1.5
    assert back["region"] == {"pixels": 420, "shape_px": [12, 40], "bbox_px": [0, 0, 39, 10]}
    assert back["software"]["name"] == "ReflectLab"
    rows = (tmp_path / "rep" / "classes.csv").read_text().splitlines()
    assert len(rows) == 421 and rows[1] == "0,0,3,interreflection"
    for name in ("cosine", "lobe"):
        svg = ET.parse(tmp_path / "rep" / f"{name}.svg").getroot()
        assert svg.tag.endswith("svg")
        circles = [e for e in svg.iter() if e.tag.endswith("circle")]
        assert len(circles) == (3 * 300 if name == "cosine" else 3 * 120)
        png = read_image(tmp_path / "rep" / f"{name}.png")
        assert png.shape == (420, 640, 3) and (png < 128).any() and png.mean() > 200
    assert sorted(back["files"]["plots"]) == ["cosine.png", "cosine.svg", "lobe.png", "lobe.svg"]


def test_plot_svg_and_png_put_a_point_at_the_same_place():
    from reflectlab.core.export.report import Series

    plot = Plot("t", "x", "y", [Series(np.array([0.0, 1.0, 0.5]), np.array([0.0, 1.0, 0.25]), (255, 0, 0))])
    svg = ET.fromstring(plot.svg())
    cx = sorted(float(e.get("cx")) for e in svg.iter() if e.tag.endswith("circle"))
    png = plot.png()
    red = (png[:, :, 0] > 200) & (png[:, :, 1] < 80)
    cols = np.nonzero(red.any(axis=0))[0]
    assert abs(cols.min() - cx[0]) <= 3 and abs(cols.max() - cx[-1]) <= 3


def test_classes_csv_is_row_major():
    cm = np.array([[0, 2], [1, 0]], np.uint8)
    assert classes_csv(cm).splitlines() == ["u,v,class_code,class_name", "1,0,2,highlight", "0,1,1,diffuse_only"]
