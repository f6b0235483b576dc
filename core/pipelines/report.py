"""The measurement report procedure: the report writer with the preview's render.

:func:`reflectlab.core.io.export.report.write_report` writes the report's files; where the
inputs hold no render it needs one for the photo-vs-render figure, and rendering is a
procedure (:func:`reflectlab.core.pipelines.preview.render_regions`), which a format writer
does not run.  :func:`write_report` here joins the two; ``reflectlab report``, ``reflectlab
export --format report``, the export pipeline and the workstation's *File ▸ Export report*
call it.
"""
from __future__ import annotations

from typing import Optional, Sequence

from ..io.export.report import FORMATS, PathLike, ReportInputs, ReportResult
from ..io.export.report import write_report as write_report_files
from ..progress import CancelToken, ProgressFn
from .preview import render_regions


def write_report(folder: PathLike, inputs: ReportInputs, *, formats: Sequence[str] = FORMATS,
                 progress: Optional[ProgressFn] = None, cancel: Optional[CancelToken] = None) -> ReportResult:
    """Write the measurement report into ``folder``, rendering the regions when ``inputs`` has no render.

    The parameters, result and errors are those of
    :func:`reflectlab.core.io.export.report.write_report`; the render (when the inputs
    have a scan, region masks and a light with attenuation, and ``render_samples`` > 0)
    is :func:`~reflectlab.core.pipelines.preview.render_regions` with the inputs'
    ``render_bounces`` and ``render_samples``.
    """
    return write_report_files(folder, inputs, formats=formats, renderer=render_regions, progress=progress,
                              cancel=cancel)
