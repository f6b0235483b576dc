"""The exporter registry: writers core cannot hold (the VTK scene) found by format name, and its errors."""
from __future__ import annotations

import importlib
import tomllib
from pathlib import Path

import numpy as np
import pytest

from reflectlab.core.errors import ReflectLabError
from reflectlab.core.io.export import registry
from reflectlab.core.io.export.mesh import preview_sphere
from reflectlab.core.model.light_model import Attenuation, Light
from reflectlab.core.model.material import Material
from reflectlab.core.pipelines.export import ExportPart, write_export

ROOT = Path(__file__).resolve().parents[1]
LIGHT = Light(np.array([-131.8, -41.4, -112.8]), None, Attenuation([4e-6] * 3, [1e-4] * 3, [0.2] * 3))
PART = ExportPart("paint", Material([0.5, 0.3, 0.2], [0.2, 0.2, 0.1], 80.0, "paint"), preview_sphere())


class _EntryPoint:
    """What importlib.metadata gives for one declared entry point (name, value, load)."""

    def __init__(self, name, value, load):
        self.name, self.value, self._load = name, value, load

    def load(self):
        return self._load()


@pytest.fixture
def empty_registry(monkeypatch):
    monkeypatch.setattr(registry, "_registered", {})
    return registry


def test_a_registered_writer_gets_the_path_light_and_parts(empty_registry, tmp_path):
    calls = []

    def writer(path, light, pairs):
        calls.append((path, light, pairs))
        path.write_bytes(b"scene")
        return path

    registry.register_exporter("vtk", writer)
    result = write_export("vtk", tmp_path / "s.vtp", [PART], LIGHT)
    assert result.written == [tmp_path / "s.vtp"] and (tmp_path / "s.vtp").read_bytes() == b"scene"
    (path, light, pairs), = calls
    assert light is LIGHT and pairs == [(PART.material, PART.mesh)]


def test_without_a_supplier_the_error_says_what_to_install(empty_registry, monkeypatch, tmp_path):
    monkeypatch.setattr(registry, "_entry_points", lambda: [])
    with pytest.raises(ReflectLabError, match=r"pip install 'reflectlab\[gui\]'.*reflectlab.exporters|"
                                              r"reflectlab.exporters.*pip install 'reflectlab\[gui\]'"):
        write_export("vtk", tmp_path / "s.vtp", [PART], LIGHT)
    assert not (tmp_path / "s.vtp").exists()


def test_a_writer_that_does_not_load_names_the_missing_package(empty_registry, monkeypatch, tmp_path):
    def load():
        raise ModuleNotFoundError("No module named 'pyvista'")

    monkeypatch.setattr(registry, "_entry_points", lambda: [_EntryPoint("vtk", "somewhere:write", load)])
    with pytest.raises(ReflectLabError, match=r"pip install 'reflectlab\[gui\]' \(No module named 'pyvista'\)"):
        write_export("vtk", tmp_path / "s.vtp", [PART], LIGHT)


def test_two_suppliers_or_a_non_callable_are_refused(empty_registry, monkeypatch):
    monkeypatch.setattr(registry, "_entry_points", lambda: [_EntryPoint("vtk", "a:w", lambda: print),
                                                            _EntryPoint("vtk", "b:w", lambda: print)])
    with pytest.raises(ReflectLabError, match="a:w, b:w"):
        registry.exporter("vtk", "pip install x")
    monkeypatch.setattr(registry, "_entry_points", lambda: [_EntryPoint("vtk", "a:w", lambda: 42)])
    with pytest.raises(ReflectLabError, match="not callable"):
        registry.exporter("vtk", "pip install x")
    with pytest.raises(ValueError):
        registry.register_exporter("VTK scene", print)
    with pytest.raises(TypeError):
        registry.register_exporter("vtk", 42)


def test_the_declared_vtk_entry_point_names_the_scene_writer():
    # pyproject's entry point resolves without VTK (the writer imports pyvista only when it writes)
    eps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["reflectlab.exporters"]
    module, attr = eps["vtk"].split(":")
    writer = getattr(importlib.import_module(module), attr)
    assert callable(writer) and writer.__name__ == "write_scene_parts"
