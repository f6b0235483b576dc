"""The architecture's arrows (pyproject.toml [tool.importlinter]) checked by import-linter."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    return subprocess.run([exe, "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_layers_and_core_purity_contracts_are_kept():
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "9 kept, 0 broken" in out.stdout, out.stdout


def test_contracts_catch_a_core_module_importing_qt(tmp_path, monkeypatch):
    # The contracts are not vacuous: a copy of the tree with one core module importing Qt and one
    # importing the app breaks both.
    tree = tmp_path / "tree"
    shutil.copytree(ROOT, tree, ignore=shutil.ignore_patterns(".git", ".venv", "*.egg-info", "__pycache__",
                                                              "docs", "benchmarks", "tests", "resources"))
    bad = tree / "core" / "zz_bad_import.py"
    bad.write_text("import PySide6.QtCore\nfrom reflectlab.app import main\n", encoding="utf-8")
    # import-linter finds the packages through the import system: point reflectlab.* at the copy.
    shim = tmp_path / "shim"
    (shim / "reflectlab").mkdir(parents=True)  # a namespace package found before the editable install
    for name in ("core", "app", "widgets", "exporters"):
        (shim / "reflectlab" / name).symlink_to(tree / name, target_is_directory=True)
    monkeypatch.setenv("PYTHONPATH", str(shim))
    out = _lint(tree)
    assert out.returncode != 0, out.stdout + out.stderr
    assert "2 broken" in out.stdout, out.stdout
