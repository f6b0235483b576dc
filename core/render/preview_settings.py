"""The preview's render settings, one place for every render of a scan with its fitted materials.

Used by the workstation's Preview tab and ``reflectlab render --preview``
(:mod:`reflectlab.core.pipelines.preview`, the procedure) and by the measurement
report's photo-vs-render figure (:mod:`reflectlab.core.io.export.report`, which may
not import the procedures), so the report shows what the Preview tab shows.
"""
from __future__ import annotations

#: orders of interreflection
PREVIEW_BOUNCES = 3
#: gather directions per receiver in the first frame (each later frame doubles them)
PREVIEW_SAMPLES = 64
#: gather directions per receiver in the last frame
PREVIEW_MAX_SAMPLES = 1024
#: receiver spacing (pixels) of the first frame
PREVIEW_STEP = 8
