"""``reflectlab export``: every format through the CLI, the report, and every error path."""
from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from reflectlab.core.cli import main
from reflectlab.core.io.export.gltf import read_glb
from reflectlab.core.io.export.obj_mtl import read_mtl
from reflectlab.core.io.imageio import write_mask, write_png
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.material import Material
from reflectlab.core.io.scan_io import save_scan


@pytest.fixture
def files(tmp_path, small_scan):
    mat = Material([0.5, 0.3, 0.2], [0.2, 0.2, 0.1], 80.0, "paint",
                   {"settings": {"beta_threshold_deg": 20.0, "estimator": "default"},
                    "counts": {"region": 3}, "scan_id": small_scan.meta.scan_id, "class_map": "m.classes.png"})
    mat.save(tmp_path / "m.json")
    cm = np.zeros(small_scan.shape, np.uint8)
    cm[2:4, 3:6] = [[1, 2, 1], [3, 4, 5]]
    write_png(tmp_path / "m.classes.png", cm)
    Light(np.array([-131.8, -41.4, -112.8]), None, Attenuation([4e-6] * 3, [1e-4] * 3, [0.2] * 3)).save(
        tmp_path / "light.json")
    Light(np.array([1.0, 2, 3])).save(tmp_path / "nolight.json")
    save_scan(small_scan, tmp_path / "scan")
    write_mask(tmp_path / "region.png", np.ones(small_scan.shape, bool))
    return tmp_path


def _run(files, *argv):
    return main(["export", str(files / "m.json"), *argv])


def test_export_every_format(files, capsys):
    scan = ["--scan", str(files / "scan"), "--region", str(files / "region.png")]
    assert _run(files, "--format", "mtl", "-o", str(files / "o.mtl")) == 0
    assert read_mtl(files / "o.mtl")["paint"].n == 80.0
    assert _run(files, "--format", "mtl", "-o", str(files / "o.obj"), *scan) == 0
    assert (files / "o.obj").read_text().count("\nf ") > 10
    assert _run(files, "--format", "gltf", "-o", str(files / "o.glb"), *scan) == 0
    mats, mesh = read_glb(files / "o.glb")
    assert mats[0].n == pytest.approx(80.0) and mesh is not None
    assert _run(files, "--format", "mtlx", "-o", str(files / "o.mtlx")) == 0
    assert _run(files, "--format", "usda", "-o", str(files / "o.usda"), *scan) == 0
    assert "UsdPreviewSurface" in (files / "o.usda").read_text()
    assert _run(files, "--format", "light", "-o", str(files / "l.json"), "--light", str(files / "light.json")) == 0
    assert json.loads((files / "l.json").read_text())["format"] == "reflectlab.light_export"
    capsys.readouterr()
    rc = _run(files, "--format", "vtk", "-o", str(files / "s.vtp"), "--light", str(files / "light.json"))
    out, err = capsys.readouterr()
    if importlib.util.find_spec("vtk") and importlib.util.find_spec("pyvista"):
        assert rc == 0 and "preview sphere" in out
        assert (files / "s.vtp").stat().st_size > 1000
    else:  # the gui-free environment of .ci/test-without-gui: a clear message, nothing written
        assert rc == 2 and "pip install 'reflectlab[gui]'" in err
        assert not (files / "s.vtp").exists()


def test_export_report_without_scan_has_page_json_and_csv(files, capsys):
    assert _run(files, "--format", "report", "-o", str(files / "rep")) == 0
    assert "no fit plots for paint" in capsys.readouterr().out
    doc = json.loads((files / "rep" / "report.json").read_text())
    assert doc["format"] == "reflectlab.report" and doc["provenance"]["software"]["reflectlab"]
    mat = doc["materials"][0]
    assert mat["region"]["pixels"] == 6 and mat["scan_id"] and not mat["plots"]
    assert doc["files"]["figures"] == ["figures/classes.svg"] and (files / "rep" / "report.html").is_file()
    rows = (files / "rep" / "classes.csv").read_text().splitlines()
    assert rows[0] == "u,v,region,class_code,class_name" and rows[1] == "3,2,paint,1,diffuse_only"
    assert len(rows) == 7


@pytest.mark.parametrize("argv, message", [
    (["--format", "gltf", "-o", "x.png"], "writes FILE.glb or FILE.gltf, not x.png: name the output x.glb"),
    (["--format", "usda", "-o", "x.usdc"], "name the output x.usda (or x.usd)"),
    (["--format", "mtl", "-o", "x.obj"], "an OBJ needs a mesh"),
    (["--format", "light", "-o", "x.json"], "needs the light"),
    (["--format", "vtk", "-o", "x.vtp"], "needs the light"),
    (["--format", "gltf", "-o", "x.glb", "--scan", "s"], "go together"),
])
def test_export_error_messages(files, capsys, argv, message):
    assert _run(files, *argv) == 2
    assert message in capsys.readouterr().err


def test_export_light_without_attenuation(files, capsys):
    assert _run(files, "--format", "light", "-o", str(files / "l.json"), "--light", str(files / "nolight.json")) == 2
    assert "light-color" in capsys.readouterr().err


def test_export_missing_material(files, capsys):
    assert main(["export", str(files / "none.json"), "--format", "mtl", "-o", str(files / "a.mtl")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_export_several_materials_into_one_file(files, capsys):
    """Two fitted regions of one scan: one glTF, one MTL, one USD holding both, each with its surface."""
    other = Material([0.1, 0.6, 0.2], [0.05, 0.05, 0.05], 20.0, "green", {})
    other.save(files / "g.json")
    from reflectlab.core.io.scan_io import load_scan

    shape = load_scan(files / "scan").shape
    half = np.zeros(shape, bool)
    half[:, : shape[1] // 2] = True
    write_mask(files / "left.png", half)
    write_mask(files / "right.png", ~half)
    mats = [str(files / "m.json"), str(files / "g.json")]
    scan = ["--scan", str(files / "scan"), "--region", str(files / "left.png"), "--region", str(files / "right.png")]
    assert main(["export", *mats, "--format", "gltf", "-o", str(files / "two.glb"), *scan]) == 0
    from reflectlab.core.io.export.gltf import read_gltf

    materials, _ = read_gltf(files / "two.glb")
    assert sorted(m.name for m in materials) == ["green", "paint"]
    assert main(["export", *mats, "--format", "mtl", "-o", str(files / "two.mtl")]) == 0
    assert set(read_mtl(files / "two.mtl")) == {"paint", "green"}
    assert main(["export", *mats, "--format", "usda", "-o", str(files / "two.usda"), *scan]) == 0
    text = (files / "two.usda").read_text()
    assert "paint" in text and "green" in text
    capsys.readouterr()
    # one mask for two materials: said, nothing written
    assert main(["export", *mats, "--format", "gltf", "-o", str(files / "bad.glb"), "--scan", str(files / "scan"),
                 "--region", str(files / "left.png")]) == 2
    assert "one --region per material" in capsys.readouterr().err
    assert not (files / "bad.glb").exists()


def test_export_report_with_plots_from_an_analytic_scan(tmp_path):
    from analytic_lab import Cyl, Lab, render

    from reflectlab.core.method.reflectance import fit_reflectance
    from reflectlab.core.model.fit_result import FitSettings, save_fit

    lab = Lab(width=160, height=120, objects=[Cyl((0, -100, -600), (0, 1, 0), 60, 200, Rd=(0.5, 0.35, 0.2),
                                                  Rs=(0.3, 0.3, 0.3), n=60)])
    scan, labels, _, _ = render(lab)
    light = Light(np.array(lab.light), None, Attenuation(lab.kq, lab.kl, lab.kc))
    light.save(tmp_path / "light.json")
    save_scan(scan, tmp_path / "scan")
    region = labels == 1
    write_mask(tmp_path / "region.png", region)
    fit = fit_reflectance(scan, region, light, FitSettings())
    save_fit(fit, tmp_path / "m.json", name="cyl")
    assert main(["export", str(tmp_path / "m.json"), "--format", "report", "-o", str(tmp_path / "rep"),
                 "--scan", str(tmp_path / "scan"), "--region", str(tmp_path / "region.png"),
                 "--light", str(tmp_path / "light.json")]) == 0
    doc = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert {"figures/cosine_1.svg", "figures/highlight_1.svg"} <= set(doc["files"]["figures"])
    assert doc["scan"]["scan_id"] == scan.meta.scan_id
    mat = doc["materials"][0]
    assert mat["counts"]["highlight_used"] == fit.counts["highlight_used"]
    assert mat["region"]["pixels"] == int(region.sum())
    assert mat["n"] == pytest.approx(60, rel=0.05)


def test_import_cli_range_grid_pcd_and_errors(tmp_path, capsys):
    from test_import import _grid, _pcd, _range_ply

    from reflectlab.core.io.scan_io import load_scan

    pts, rgb = _grid()
    (tmp_path / "r.ply").write_bytes(_range_ply(pts, rgb))
    (tmp_path / "c.pcd").write_bytes(_pcd(pts, rgb))
    assert main(["import", str(tmp_path / "r.ply"), "--viewpoint", "0,0,20", "-o", str(tmp_path / "s1")]) == 0
    assert load_scan(tmp_path / "s1").valid().sum() == np.isfinite(pts).all(axis=2).sum()
    assert main(["import", str(tmp_path / "c.pcd"), "-o", str(tmp_path / "s2")]) == 0
    assert np.allclose(load_scan(tmp_path / "s2").viewpoint_mm, [0, 0, 20])
    capsys.readouterr()
    assert main(["import", str(tmp_path / "r.ply"), "-o", str(tmp_path / "s3")]) == 2
    assert "--viewpoint" in capsys.readouterr().err
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    assert main(["import", str(tmp_path / "x.xyz"), "-o", str(tmp_path / "s4")]) == 2
    assert "--type" in capsys.readouterr().err
