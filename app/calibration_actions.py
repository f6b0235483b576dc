"""The main window's calibration actions: the Calibrate menu and the light/calibration files.

:class:`CalibrationActions` is a mixin of :class:`~reflectlab.app.main_window.MainWindow`: it holds
the light-position estimate from the user's cylinder regions, the light-colour fit from the white-plate
scans (both :class:`~reflectlab.core.pipelines.calibrate.CalibrationRun` steps run in a worker through
the window's ``_run``), the guided calibration wizard, loading a saved calibration (and warning when it
was made with another digitizer), and loading/saving a light file.  It uses the window's ``session``,
``settings``, ``device``, ``current_scan``, ``wizard``, ``loaded_calibration``, ``log`` and ``error``.
"""

from __future__ import annotations

from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QFileDialog

from ..core.errors import ReflectLabError
from ..core.model.light_file import load_light


class CalibrationActions:
    """The Calibrate menu and File ▸ Load/Save light and Load calibration, mixed into the main window."""

    def estimate_light_position(self) -> None:
        rec = self.session.scans.get(self.current_scan) if self.current_scan else None
        if rec is None or rec.kind != "cylinders":
            cands = self.session.scans_of("cylinders")
            if not cands:
                self.error("no scan of the calibration cylinders: place the three cylinders, scan them, and "
                           "select each one (a region per cylinder)")
                return
            rec = cands[-1]
        regions = self.session.regions_of(rec.name, "cylinder")
        regions = [r for r in regions if r.pixel_count > 0]
        if len(regions) < 3:
            self.error(f"the light position needs three or more cylinder regions on {rec.name}; it has "
                       f"{len(regions)}: select each cylinder (New region, then box/lasso/brush)")
            return
        from ..core.pipelines.calibrate import CalibrationRun

        endpoints = [[list(p) for p in r.endpoints_px] if len(r.endpoints_px) == 2 else None for r in regions]
        run = CalibrationRun()   # steps 1-2 of the calibration, on the user's own cylinder regions
        run.set_cylinder_scan(rec.scan, rec.name)
        run.use_cylinder_regions([r.mask for r in regions], [r.name for r in regions], endpoints)

        def work(ctx):
            return run.solve_light(progress=ctx.progress, cancel=ctx.cancel)

        def done(res):
            self.session.set_light(run.light())
            pos = ", ".join(f"{x:.1f}" for x in res.position_mm)
            unc = ", ".join(f"{x:.2f}" for x in res.uncertainty_mm)
            picked = sum(1 for e in endpoints if e is not None)
            how = (f"; {picked} cylinder(s) with your endpoint picks, which the streak method takes only as its "
                   "starting construction (it fits every streak sample)" if picked and res.method == "streak" else "")
            self.log(f"light position [{pos}] mm ± [{unc}] (1σ) by the {res.method} method from "
                     f"{len(regions)} cylinders, {res.sample_count} streak samples{how}; now scan the white plate and "
                     "fit the light colour")

        self._run("light position", work, done)

    def fit_light_color(self) -> None:
        light = self.session.light
        if light is None:
            self.error("estimate the light position first (Calibrate ▸ Estimate light position)")
            return
        plates = self.session.scans_of("plate")
        if not plates:
            self.error("no white-plate scans: place the white plate at several distances from the lamp and scan "
                       "each (Device panel: Place white plate, Scan)")
            return
        from ..core.errors import CalibrationError
        from ..core.pipelines.calibrate import CalibrationRun
        from ..core.progress import sub_progress

        run = CalibrationRun(light=light)   # steps 4 and 6 of the calibration, from the light in use
        regions = []
        for p in plates:
            rs = [r for r in self.session.regions_of(p.name) if r.pixel_count > 0]
            regions.append(rs[0].mask.copy() if rs else None)

        def work(ctx):
            for i, (p, region) in enumerate(zip(plates, regions)):
                plate = run.add_plate(p.scan, p.name, region=region, cancel=ctx.cancel,
                                      progress=sub_progress(ctx.progress, 0.5 * i / len(plates),
                                                            0.5 * (i + 1) / len(plates)))
                if plate.error:
                    raise CalibrationError(plate.error)
            return run.fit_falloff(progress=sub_progress(ctx.progress, 0.5, 1.0), cancel=ctx.cancel)

        def done(fit):
            self.session.set_light(run.light())
            self.log(f"light colour from {len(plates)} plate scans, {fit.used} pixels over r = "
                     f"{fit.range_mm[0]:.0f}-{fit.range_mm[1]:.0f} mm; largest 1σ relative error of L: "
                     + ", ".join(f"{100 * x:.2f}%" for x in fit.L_relative_uncertainty_max))

        self._run("light colour", work, done)

    def open_calibration_wizard(self):
        """Open the guided calibration (non-modal; the session keeps every scan it makes)."""
        from .calibration_wizard import CalibrationWizard

        if self.wizard is not None and self.wizard.isVisible():
            self.wizard.raise_()
            return self.wizard
        self.wizard = CalibrationWizard(self)
        self.wizard.setAttribute(Qt.WA_DeleteOnClose, True)
        self.wizard.destroyed.connect(lambda *_: setattr(self, "wizard", None))
        self.wizard.show()
        return self.wizard

    def load_calibration_dialog(self) -> None:
        start = str(self.settings.get("calibration/path") or "")
        path, _ = QFileDialog.getOpenFileName(self, "Load calibration", start, "Calibration files (*.json)")
        if path:
            self.load_calibration(path)

    def load_calibration(self, path, quiet_missing: bool = False) -> list:
        """Use a saved calibration's light in this session; return (and log) its warnings."""
        from ..core.model.calibration import calibration_warnings, load_calibration
        from ..core.model.camera import camera_from_document

        if quiet_missing and not Path(path).is_file():
            return []
        try:
            cal = load_calibration(path)
        except ReflectLabError as exc:
            self.error(f"{exc}")
            return []
        self.session.set_light(cal.light)   # it carries its reports (light position, fall-off with its samples)
        self.loaded_calibration = cal
        # a calibration made with a camera calibration linearises the object scans (now and later ones)
        for note in self.session.set_camera(camera_from_document(cal.camera) if cal.camera is not None else None):
            self.log(note)
        self.settings.set("calibration/path", str(path))
        warnings = calibration_warnings(cal, digitizer=self.device.identity,
                                        max_age_days=float(self.settings.get("calibration/max_age_days")))
        self.log(f"calibration loaded from {path} (made {cal.created_utc}): P = "
                 + "[" + ", ".join(f"{x:.2f}" for x in cal.light.position_mm) + "] mm")
        for w in warnings:
            self.log(w, level="warn")
        return warnings

    def _check_calibration_device(self, _text: str = "") -> None:
        """When a digitizer connects, say so if the loaded calibration was made with another one."""
        from ..core.model.calibration import calibration_warnings

        cal = self.loaded_calibration
        if cal is None or not self.device.identity or self.session.light is not cal.light:
            return
        for w in calibration_warnings(cal, digitizer=self.device.identity, max_age_days=float("inf")):
            self.log(w, level="warn")

    def load_light_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Load light file", "", "Light files (*.json)")
        if path:
            self.load_light(path)

    def load_light(self, path) -> None:
        try:
            light = load_light(path)
        except ReflectLabError as exc:
            self.error(str(exc))
            return
        self.session.set_light(light)
        self.session.set_camera(None)   # a light file carries no camera calibration: later scans as taken
        self.log(f"light loaded from {path}")

    def save_light_dialog(self) -> None:
        if self.session.light is None:
            self.error("no light to save: calibrate first")
            return
        path, _ = QFileDialog.getSaveFileName(self, "Save light file", "light.json", "Light files (*.json)")
        if path:
            self.session.light.save(path)
            self.log(f"light saved to {path}")

