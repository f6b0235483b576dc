"""Where the GUI tests write their screenshots.

By default a temporary folder (printed by the tests that write there), so that running the tests never
changes docs/. To regenerate the pictures in docs/screenshots, run the GUI tests with
``REFLECTLAB_SCREENSHOTS=docs/screenshots`` (README, "Regenerating the screenshots").
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

_env = os.environ.get("REFLECTLAB_SCREENSHOTS", "").strip()
#: The folder screenshots go to (created on first use by the tests).
SHOTS = Path(_env).resolve() if _env else Path(tempfile.gettempdir()) / f"reflectlab-screenshots-{os.getpid()}"
