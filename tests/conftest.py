"""Shared fixtures: small scans and temporary scan folders."""
from __future__ import annotations

import gc
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # for analytic_lab

from reflectlab.core.model.scan import Scan, ScanMeta  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def garbage_collected_in_the_main_thread():
    """Each module's garbage collected in the main thread when the module ends.

    The whole suite runs in one process, the GUI tests first: garbage a module leaves (its module
    fixtures' windows, VTK and Qt objects in reference cycles) would otherwise wait for the next
    automatic collection, which may start in a worker thread of a later module (a render's, a fit's)
    and destroy Qt or VTK objects there -- the hazard app/gui_thread_gc.py keeps out of the
    workstation (a CI run aborted in tests/test_report.py's fixture after tests/test_render_fast.py).
    """
    yield
    gc.collect()


@pytest.fixture
def small_scan() -> Scan:
    """A 12x10 tilted-plane scan with a hole, 8-bit, deterministic."""
    h, w = 10, 12
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([uu * 0.5 - 3, 2.5 - vv * 0.5, -600 + 0.1 * uu], axis=-1).astype(np.float32)
    pts[2, 3] = np.nan
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return Scan(pts, img, np.array([0.0, 0.0, 20.0]), ScanMeta(device="test", saturation_level=250))
