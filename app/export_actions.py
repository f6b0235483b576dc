"""The main window's export actions: File ▸ Export material(s) and File ▸ Export report.

:class:`ExportActions` is a mixin of :class:`~reflectlab.app.main_window.MainWindow`: it holds the
export dialog, the export of fitted regions (:func:`~reflectlab.core.pipelines.export.export_parts`)
and the measurement report (:func:`~reflectlab.core.pipelines.report.write_report`), each run in a
worker through the window's ``_run``.  It uses the window's ``session``, ``settings``,
``current_scan``, ``loaded_calibration``, ``log`` and ``error``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from PySide6.QtWidgets import QFileDialog, QMessageBox

from ..core.errors import ReflectLabError


class ExportActions:
    """File ▸ Export material(s) and Export report, mixed into the main window."""

    def _export_ids_for(self, key) -> list:
        """The fitted material regions a tree item stands for (a region, or every one of a scan)."""
        if not key:
            return []
        if key[0] == "region":
            r = self.session.regions.get(key[1])
            return [r.id] if r is not None and r.purpose == "material" and r.fit is not None else []
        if key[0] == "scan":
            return [r.id for r in self.session.fitted_regions(key[1])]
        return []

    def export_dialog(self, region_ids=None):
        """File ▸ Export material(s): choose regions, format and folder, then export in a worker."""
        from .export_dialog import ExportDialog

        regions = [(r.id, r.name, r.scan_name, r.fit is not None)
                   for r in self.session.regions.values() if r.purpose == "material"]
        if not any(fitted for *_, fitted in regions):
            self.error("nothing to export yet: fit a material region first (Fit ▸ Fit region or Fit all)")
            return None
        if not region_ids:
            region_ids = [r.id for r in self.session.fitted_regions(self.current_scan)] if self.current_scan else []
        folder = self.settings.get("export/folder") or (str(self.session.path.parent) if self.session.path
                                                        else str(Path.home()))
        dialog = ExportDialog(regions, region_ids, folder, self.session.light is not None
                              and self.session.light.attenuation is not None, self)
        self._export_dialog = dialog

        def accepted():
            c = dialog.choice()
            self.settings.set("export/folder", str(c.folder))
            self.export_regions(c.region_ids, c.fmt, c.folder, combine=c.combine, suffix=c.suffix or None,
                                scene_name=c.scene_name)

        dialog.accepted.connect(accepted)
        dialog.open()
        return dialog

    def export_regions(self, region_ids, fmt: str, folder, combine: bool = True, suffix=None,
                       scene_name: Optional[str] = None, overwrite: Optional[bool] = None):
        """Export fitted regions with :func:`~reflectlab.core.pipelines.export.export_parts` in a worker.

        ``overwrite``: None asks before replacing existing files, True replaces, False refuses.
        """
        from ..core.pipelines.export import (FORMATS, ExportPart, export_parts, planned_outputs, region_part,
                                             session_region_inputs)

        try:
            inputs = session_region_inputs(self.session, list(region_ids))
            f = FORMATS[fmt]
            scans = sorted({self.session.regions[rid].scan_name for rid in region_ids})
            scene = scene_name or (scans[0] if len(scans) == 1 else "session")
            targets = planned_outputs(fmt, folder, [ExportPart(n, None) for n, *_ in inputs], combine, scene,
                                      suffix)
        except (ReflectLabError, KeyError) as exc:
            self.error(f"export: {exc}")
            return None
        existing = [t for t in targets if t.exists()]
        if existing and overwrite is not True:
            if overwrite is False or QMessageBox.question(
                    self, "Replace files?", "These exist already and would be replaced:\n"
                    + "\n".join(str(t) for t in existing)) != QMessageBox.Yes:
                self.log("export cancelled: " + ", ".join(t.name for t in existing) + " exist(s) already",
                         level="warn")
                return None
        light = self.session.light
        with_mesh = f.mesh != "no"
        source = str(self.settings.get("calibration/path") or "the session's light") if light is not None else ""

        def work(ctx):
            from ..core.progress import check, sub_progress

            parts = []
            for k, (name, fit, scan, mask) in enumerate(inputs):
                check(ctx.cancel)
                ctx.progress(0.6 * k / len(inputs), f"surface of {name}")
                parts.append(region_part(name, fit, scan, mask, with_mesh))
            return export_parts(fmt, folder, parts, combine=combine, scene_name=scene, suffix=suffix,
                                light=light, light_source=source, progress=sub_progress(ctx.progress, 0.6, 1.0),
                                cancel=ctx.cancel)

        def done(result):
            self.log(f"exported {len(inputs)} region(s) as {f.title}: " + ", ".join(str(p) for p in result.written))
            for note in result.notes:
                self.log(f"  approximation: {note}")
            self.last_export = result

        return self._run("export", work, done)

    def export_report_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Export the measurement report into folder")
        if folder:
            self.export_report(folder)

    def export_report(self, folder):
        """Write the measurement report of the shown scan's fitted regions into ``folder`` (in a worker).

        The same report as ``reflectlab report`` (core.pipelines.report.write_report), recorded as a GUI session.
        """
        from ..core.io.export.report import inputs_from_session
        from ..core.pipelines.report import write_report

        scan = self.current_scan if self.current_scan and self.session.fitted_regions(self.current_scan) else None
        cal = self.loaded_calibration if self.loaded_calibration is not None and \
            self.session.light is self.loaded_calibration.light else None
        try:
            inputs = inputs_from_session(self.session, scan, calibration=cal, invocation="GUI session",
                                         calibration_path=self.settings.get("calibration/path") if cal else None)
        except ReflectLabError as exc:
            self.error(str(exc))
            return None

        def work(ctx):
            return write_report(folder, inputs, progress=ctx.progress if ctx else None,
                                cancel=ctx.cancel if ctx else None)

        return self._run("report", work, lambda res: self.log(f"report written: {res.html_path}"))

