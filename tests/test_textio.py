"""core.io.textio: the one bounded reader of input files, and exact number text for text formats."""
from __future__ import annotations

import math

import pytest

from reflectlab.core.errors import FormatError, LimitError
from reflectlab.core.io.export.obj_mtl import read_mtl
from reflectlab.core.io.textio import finite_repr, read_bounded_bytes, read_bounded_text


def test_the_reader_refuses_what_is_not_a_readable_file_of_bounded_size(tmp_path):
    f = tmp_path / "a.mtl"
    f.write_bytes(b"x" * 10)
    assert read_bounded_bytes(f, "MTL file", 10) == b"x" * 10
    with pytest.raises(LimitError, match=r"MTL file .*a\.mtl is larger than 9 bytes; not a library"):
        read_bounded_bytes(f, "MTL file", 9, "; not a library")
    with pytest.raises(FormatError, match=r"MTL file .*nope\.mtl does not exist"):
        read_bounded_bytes(tmp_path / "nope.mtl", "MTL file", 10)
    with pytest.raises(FormatError, match="is a folder, expected a file"):
        read_bounded_bytes(tmp_path, "MTL file", 10)
    f.write_bytes(b"\xff\xfe bad")
    with pytest.raises(FormatError, match="is not UTF-8 text"):
        read_bounded_text(f, "MTL file", 100)
    f.write_text("newmtl é\nKd 0.5 0.5 0.5\n", encoding="utf-8")
    assert read_bounded_text(f, "MTL file", 100).startswith("newmtl é")


def test_a_file_that_grows_after_the_size_check_is_still_refused(tmp_path, monkeypatch):
    f = tmp_path / "grows.bin"
    f.write_bytes(b"y" * 64)
    real_stat = type(f).stat

    def small_stat(self, *a, **k):  # the size seen before the read: within the limit
        st = real_stat(self, *a, **k)
        return type("S", (), {"st_size": 8, "st_mode": st.st_mode})()

    monkeypatch.setattr(type(f), "stat", small_stat)
    with pytest.raises(LimitError, match="larger than 16 bytes"):
        read_bounded_bytes(f, "file", 16)


def test_read_mtl_goes_through_the_bounded_reader(tmp_path):
    f = tmp_path / "m.mtl"
    f.write_bytes(b"newmtl a\nKd 0.5 0.4 0.3\n\xff")
    with pytest.raises(FormatError, match=r"MTL file .*m\.mtl is not UTF-8 text"):
        read_mtl(f)


def test_finite_repr_reads_back_exactly_and_refuses_nan_and_infinity():
    for x in (0.1, 1 / 3, 1e-300, -2.5e17, 103.0):
        assert float(finite_repr(x, "a USD file")) == x
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(FormatError, match="to a USD file"):
            finite_repr(bad, "a USD file")
