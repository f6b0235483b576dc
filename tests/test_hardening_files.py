"""Hostile and clumsy files: each is refused with a message naming the file and field, never a traceback.

Regression tests of issue 17 ("Files"): validation of every loaded number,
the one image/array budget, the readers' header checks, the CLI's top-level
handler.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from reflectlab.core.errors import FormatError
from reflectlab.core.scan import Scan, ScanMeta
from reflectlab.core.scan_io import load_scan, save_scan, validate_scan, validate_scan_metadata


def _edit_image_spec(folder, **changes):
    doc = json.loads((folder / "scan.json").read_text())
    doc["image"].update(changes)
    (folder / "scan.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("fields, message", [
    ({"exposure": float("inf")}, "exposure must be a finite number"),
    ({"exposure": float("nan")}, "exposure must be a finite number"),
    ({"exposure": 0.0}, "exposure must be >= 1e-06"),
    ({"exposure": -1.0}, "exposure must be >= 1e-06"),
    ({"exposure": "2"}, "exposure must be a number"),
    ({"exposure": True}, "exposure must be a number"),
    ({"saturation_level": 1e12}, "saturation_level must be <= 255"),
    ({"saturation_level": 0}, "saturation_level must be >= 1"),
    ({"saturation_level": 200.5}, "saturation_level must be a whole number"),
    ({"encoding": "gamma:-1"}, "gamma must be a number"),
    ({"encoding": 3}, "encoding must be text"),
    ({"device": "x" * 1000}, "device is 1000 characters long"),
    ({"device": "bad\ud800name"}, "not valid Unicode"),
    ({"extra": []}, "extra must be an object"),
    ({"extra": {"a": float("nan")}}, "extra.a is nan"),
])
def test_scan_metadata_is_validated_field_by_field(fields, message):
    with pytest.raises(FormatError, match=message) as info:
        validate_scan_metadata(fields, 255, "device reply")
    assert str(info.value).startswith("device reply: ")


def test_scan_metadata_refuses_deep_extra():
    deep: dict = {}
    node = deep
    for _ in range(100):
        node["a"] = {}
        node = node["a"]
    with pytest.raises(FormatError, match="nested more than 32 levels"):
        validate_scan_metadata({"extra": deep}, 65535, "device reply")


def test_valid_metadata_gives_scan_meta():
    meta = validate_scan_metadata({"device": "d", "serial_number": "S1", "encoding": "SRGB",
                                   "saturation_level": 4000.0, "exposure": 2, "scan_id": "abc",
                                   "extra": {"k": [1, 2.5, None, "t"]}}, 65535, "reply")
    assert meta.saturation_level == 4000 and isinstance(meta.saturation_level, int)
    assert meta.exposure == 2.0 and meta.encoding == "srgb" and meta.scan_id == "abc"


@pytest.mark.parametrize("change, message", [
    ({"exposure": None}, "exposure must be a number"),
    ({"saturation_level": 1e12}, "saturation_level must be <= 255"),
    ({"bits": "8"}, "image.bits must be the number 8 or 16, found '8'"),
])
def test_scan_manifest_numbers_are_validated(small_scan, tmp_path, change, message):
    folder = save_scan(small_scan, tmp_path / "s")
    _edit_image_spec(folder, **change)
    with pytest.raises(FormatError, match=message) as info:
        load_scan(folder)
    assert "scan.json" in str(info.value)


def test_non_finite_exposure_is_refused_before_writing(small_scan, tmp_path):
    # --exposure inf used to be written as null, and the scan then failed to load.
    small_scan.meta.exposure = float("inf")
    with pytest.raises(FormatError, match="exposure must be a finite number"):
        save_scan(small_scan, tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_cli_import_scan_refuses_infinite_exposure(small_scan, tmp_path, capsys):
    from reflectlab.core.cli import main
    from reflectlab.core.imageio import write_png

    np.save(tmp_path / "xyz.npy", small_scan.points_mm)
    write_png(tmp_path / "rgb.png", small_scan.image)
    code = main(["import-scan", "--xyz", str(tmp_path / "xyz.npy"), "--image", str(tmp_path / "rgb.png"),
                 "--viewpoint", "0,0,20",
                 "--exposure", "inf", "-o", str(tmp_path / "out")])
    assert code == 2 and "exposure must be a finite number" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_float16_point_grid_is_refused(small_scan, tmp_path):
    from reflectlab.core.imageio import write_png
    from reflectlab.core.scan_io import import_scan

    np.save(tmp_path / "xyz.npy", small_scan.points_mm.astype(np.float16))
    write_png(tmp_path / "rgb.png", small_scan.image)
    with pytest.raises(FormatError, match="float16 is too coarse"):
        import_scan(tmp_path / "xyz.npy", tmp_path / "rgb.png", [0, 0, 20])


def test_points_behind_the_viewpoint_are_refused(small_scan):
    # The plane lies at z = -600; a viewpoint amid the points (z = -600, centre) has half of them behind it.
    scan = Scan(small_scan.points_mm, small_scan.image, [0.0, 0.0, -600.0], ScanMeta())
    with pytest.raises(FormatError, match="lie behind the viewpoint"):
        validate_scan(scan, "scan X")
    validate_scan(small_scan, "scan X")  # the plane seen from z = +20 is in front


def test_loaded_scan_with_viewpoint_among_points_is_refused(small_scan, tmp_path):
    folder = save_scan(small_scan, tmp_path / "s")
    doc = json.loads((folder / "scan.json").read_text())
    doc["viewpoint_mm"] = [0.0, 0.0, -600.0]
    (folder / "scan.json").write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="behind the viewpoint"):
        load_scan(folder)
