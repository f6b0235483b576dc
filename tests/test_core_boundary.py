"""core/ must stay free of Qt and VTK: everything there runs headless."""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

FORBIDDEN = ("PySide6", "PyQt5", "PyQt6", "shiboken6", "qtpy", "vtk", "vtkmodules", "pyvista", "pyvistaqt",
             "pyqtgraph", "superqt")
CORE = Path(__file__).resolve().parents[1] / "core"


def _imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module


def test_core_sources_import_no_gui_toolkit():
    offenders = []
    files = sorted(CORE.rglob("*.py"))
    assert files, "core/ has no Python files"
    for path in files:
        for lineno, name in _imports(path):
            if name.split(".")[0] in FORBIDDEN:
                offenders.append(f"{path.relative_to(CORE.parent)}:{lineno} imports {name}")
    assert not offenders, "core/ must not import Qt/VTK:\n" + "\n".join(offenders)


def test_importing_every_core_module_loads_no_gui_toolkit():
    # Catches indirect imports too: load every module, then look at sys.modules.
    code = (
        "import importlib, pkgutil, sys\n"
        "import reflectlab.core as c\n"
        "for m in pkgutil.walk_packages(c.__path__, 'reflectlab.core.'):\n"
        "    if not m.name.endswith('__main__'):\n"
        "        importlib.import_module(m.name)\n"
        f"bad = sorted(n for n in sys.modules if n.split('.')[0] in {FORBIDDEN!r})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"importing reflectlab.core loaded {out.stdout.strip()}"


def test_no_bare_top_level_packages_installed():
    import importlib.util

    import reflectlab.core

    assert Path(reflectlab.core.__file__).resolve().parent == CORE
    for bare in ("core", "app", "widgets"):
        spec = importlib.util.find_spec(bare)
        assert spec is None or "site-packages" not in str(spec.origin or ""), f"a bare '{bare}' is installed"


# A module loaded by name (importlib.import_module("reflectlab.widgets...")) is an import the linter cannot
# see: core names no module of the packages above it, in code, strings or comments. What core needs from
# them (the VTK scene writer) reaches it through the entry-point group reflectlab.exporters.
_ABOVE_CORE = re.compile(r"\b(?:reflectlab\.)?(?:app|widgets|exporters)[./][A-Za-z_]")


def test_core_names_no_module_above_it():
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if _ABOVE_CORE.search(line):
                offenders.append(f"{path.relative_to(CORE.parent)}:{lineno}: {line.strip()}")
    assert not offenders, "core/ names modules of app/, widgets/ or exporters/:\n" + "\n".join(offenders)


def test_the_module_scan_catches_a_hidden_import():
    # the pattern is not vacuous: the line the export pipeline had before the registry matches it
    assert _ABOVE_CORE.search('importlib.import_module("reflectlab.widgets.vtk_scene")')
    assert _ABOVE_CORE.search("see app/main_window.py")
    assert not _ABOVE_CORE.search("its views (models emit, widgets listen)")
