"""Packaging: every package installs under the reflectlab namespace, nothing bare."""
from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"core": "reflectlab.core", "app": "reflectlab.app", "widgets": "reflectlab.widgets",
          "exporters": "reflectlab.exporters", "resources": "reflectlab.resources"}


def _source_packages() -> set:
    found = set()
    for top, name in MAPPED.items():
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top)
            found.add(".".join([name, *rel.parts]) if rel.parts else name)
    return found


def test_every_package_is_listed_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert set(config["packages"]) == _source_packages()
    assert all(k.startswith("reflectlab.") for k in config["package-dir"])


def test_wheel_holds_only_the_namespaced_packages_and_the_scenes(tmp_path):
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                          "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    wheel = next(tmp_path.glob("reflectlab-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops <= {"reflectlab", next(t for t in tops if t.endswith(".dist-info"))}, tops
    for pkg in _source_packages():
        assert pkg.replace(".", "/") + "/__init__.py" in names, pkg
    assert "reflectlab/resources/scenes/paper_pair.json" in names
    assert "reflectlab/core/cli/cmd_fit.py" in names
    # the VTK scene writer reaches core only through this entry point (core/io/export/registry.py)
    wheel_zip = zipfile.ZipFile(wheel)
    eps = wheel_zip.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
    assert "[reflectlab.exporters]" in eps and "vtk = reflectlab.exporters.vtk_scene:write_scene_parts" in eps, eps
