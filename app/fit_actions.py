"""The main window's Fit menu: region fits, the interreflection compensation and the preview render.

:class:`FitActions` is a mixin of :class:`~reflectlab.app.main_window.MainWindow`: it holds the fit
of one region or of every region of a scan (:func:`~reflectlab.core.pipelines.measure.measure`), the
compensated fit of all regions of a scan together, the per-pixel interreflection overlay, and the
preview render of the scan with the fitted materials, each run in a worker through the window's
``_run``.  It uses the window's ``session``, ``settings``, ``fit_panel``, ``tasks``, the views,
``current_scan``, ``active_region``, ``log`` and ``error``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from ..core.errors import ReflectLabError
from .workers import display_rgb, interreflection_fraction, render_preview


class FitActions:
    """Fit ▸ Fit region, Fit all, the compensation, the interreflection overlay and Preview, mixed into the main window."""

    def _light_for_fit(self):
        light = self.session.light
        if light is None or light.attenuation is None:
            self.error("the light is not calibrated: scan the three cylinders (Calibrate ▸ Estimate light "
                       "position), then the white plate (Calibrate ▸ Fit light colour), or load a light file")
            return None
        return light

    def fit_region(self, region_id: Optional[int] = None) -> None:
        rid = region_id if isinstance(region_id, int) else self.active_region
        region = self.session.regions.get(rid) if rid is not None else None
        if region is None:
            self.error("select a region of uniform reflectance first (box, lasso or brush in either view)")
            return
        if region.purpose != "material":
            self.error(f"{region.name} is a {region.purpose} region; fit a material region of an object scan")
            return
        if region.pixel_count == 0:
            self.error(f"{region.name} is empty: select its pixels first")
            return
        if self.fit_panel.compensation_enabled():
            # the compensation fits all regions of the scan together (each one lights the others)
            self.fit_compensated(region.scan_name)
            return
        light = self._light_for_fit()
        if light is None:
            return
        from ..core.pipelines.measure import RegionInput, measure

        scan = self.session.scans[region.scan_name].scan
        mask, settings, name = region.mask.copy(), replace(region.settings), region.name

        def work(ctx):
            return measure(scan, [RegionInput(name, mask, settings)], light, progress=ctx.progress,
                           cancel=ctx.cancel).regions[0].fit

        def done(fit):
            if rid not in self.session.regions:
                return
            self.session.set_fit(rid, fit)
            if not np.array_equal(self.session.regions[rid].mask, mask):
                self.session.regions[rid].fit_stale = True
            c = fit.counts
            spec = (f"Rs [{', '.join(f'{x:.3f}' for x in fit.Rs)}], n {fit.n:.1f} ± {fit.n_sigma:.1f}"
                    if getattr(fit.settings, "highlight", True) else "matte (Rs = 0, n not fitted)")
            self.log(f"fit {name}: Rd [{', '.join(f'{x:.3f}' for x in fit.Rd)}], {spec} from "
                     f"{c['diffuse_used']} diffuse and {c['highlight_used']} highlight pixels "
                     f"({c['interreflection']} flagged as interreflection)")

        self._run("fit", work, done)

    def fit_all(self) -> None:
        if self.current_scan is None:
            return
        if self.fit_panel.compensation_enabled():
            self.fit_compensated(self.current_scan)
            return
        for r in self.session.regions_of(self.current_scan, "material"):
            if r.pixel_count:
                self.fit_region(r.id)

    def fit_compensated(self, scan_name: str) -> None:
        """Fit every material region of ``scan_name`` together with interreflection compensation.

        Runs in a worker; on success every region's fit becomes its compensated fit and the
        session keeps the loop's record (iterations, changes, surroundings, the per-pixel
        estimate).  On an error or a cancel the previous fits stay as they were.
        """
        if self.tasks.running("compensation"):
            self.error("a compensation is already running: wait for it or press Cancel")
            return
        regions = [r for r in self.session.regions_of(scan_name, "material") if r.pixel_count > 0]
        if not regions:
            self.error(f"{scan_name} has no material region with pixels: select a region of uniform "
                       "reflectance first")
            return
        light = self._light_for_fit()
        if light is None:
            return
        try:
            cs = self.fit_panel.compensation_settings()
        except ReflectLabError as exc:
            self.error(str(exc))
            return
        scan = self.session.scans[scan_name].scan
        ids = [r.id for r in regions]
        masks = [r.mask.copy() for r in regions]
        settings = [replace(r.settings) for r in regions]
        names = [r.name for r in regions]
        if len(set(names)) != len(names):
            names = [f"{r.name} #{r.id}" for r in regions]
        self.log(f"compensating interreflection on {scan_name}: {len(regions)} region(s) "
                 f"({', '.join(names)}), {cs.bounces} bounces, surroundings {cs.source()}")

        from ..core.pipelines.measure import RegionInput, measure

        def work(ctx):
            return measure(scan, [RegionInput(n, m, st) for n, m, st in zip(names, masks, settings)], light,
                           compensate=True, compensation=cs, scan_name=scan_name, region_ids=ids,
                           progress=ctx.progress, cancel=ctx.cancel)

        def done(measurement):
            alive = [i for i, rid in enumerate(ids) if rid in self.session.regions]
            if not alive or scan_name not in self.session.scans:
                return
            res = measurement.result
            self.session.set_compensation(measurement.record, {ids[i]: res.regions[i].fit for i in alive})
            for i in alive:
                if not np.array_equal(self.session.regions[ids[i]].mask, masks[i]):
                    self.session.regions[ids[i]].fit_stale = True
            ch = ", ".join(f"{c:.2g}" for c in res.changes)
            self.log(f"compensation of {scan_name}: {res.status()}; change per iteration {ch}; "
                     f"surroundings {res.surroundings.get('source')}; {res.seconds:.1f} s",
                     level="info" if res.converged else "warn")
            for r in res.regions:
                for flag in r.flags:
                    self.log(f"  warning: {flag}", level="warn")
            for r in res.regions:
                self.log(f"  {r.name}: Rd detection only [{', '.join(f'{x:.3f}' for x in r.initial.Rd)}] → "
                         f"compensated [{', '.join(f'{x:.3f}' for x in r.fit.Rd)}]; modelled interreflection "
                         f"{', '.join(f'{100 * x:.1f}%' for x in r.mean_relative)} of the observed")
            from ..core.method.compensation import LIMITS

            self.log(f"  limits: {LIMITS}")

        def failed(message):
            self.log(f"compensation of {scan_name} failed, the previous fits are kept: {message}", level="error")

        def cancelled():
            self.log(f"compensation of {scan_name} cancelled: the previous fits are kept", level="warn")

        self._run("compensation", work, done, on_error=failed, on_cancel=cancelled)

    def _compensation_record(self, scan_name: Optional[str]):
        return self.session.compensations.get(scan_name) if scan_name else None

    def set_interreflection_overlay(self, on: bool) -> None:
        """Show (or hide) the compensation's per-pixel interreflection estimate in the photo and 3D views."""
        on = bool(on)
        for w in (self.act_ir_overlay, self.fit_panel.overlay_check):
            if w.isChecked() != on:
                w.blockSignals(True)
                w.setChecked(on)
                w.blockSignals(False)
        self._update_heatmap()
        self._update_region_views()

    def interreflection_overlay_on(self) -> bool:
        return self.act_ir_overlay.isChecked()

    def _update_heatmap(self) -> None:
        rec = self._compensation_record(self.current_scan)
        values = None
        if self.interreflection_overlay_on() and rec is not None and rec.interreflection_map is not None:
            scan = self.session.scans[self.current_scan].scan
            values = interreflection_fraction(rec.interreflection_map, scan.intensity())
        elif self.interreflection_overlay_on() and self.current_scan is not None:
            self.statusBar().showMessage("no interreflection estimate for this scan: switch the compensation on "
                                         "and press Fit all", 6000)
        from .fit_panel import OVERLAY_LABEL

        self.photo_view.set_heatmap(values, OVERLAY_LABEL)
        if self._surface_scan is not None and self._surface_scan == self.current_scan:
            self.surface_view.set_heatmap(values, "interreflection / observed (%)")

    def _on_compensation_changed(self, scan_name: str) -> None:
        if scan_name == self.current_scan:
            self.fit_panel.show_convergence(self._compensation_record(scan_name).summary
                                            if self._compensation_record(scan_name) else None)
            self._update_heatmap()

    def preview(self) -> None:
        if self.current_scan is None:
            self.error("show a scan first")
            return
        light = self._light_for_fit()
        if light is None:
            return
        fitted = self.session.fitted_regions(self.current_scan)
        if not fitted:
            self.error(f"no region of {self.current_scan} is fitted: fit a region first (Fit ▸ Fit region)")
            return
        name = self.current_scan
        scan = self.session.scans[name].scan
        pairs = [(r.mask.copy(), r.fit.material(r.name)) for r in fitted]
        bounces = int(self.settings.get("preview/bounces"))
        samples = int(self.settings.get("preview/samples"))
        max_samples = int(self.settings.get("preview/max_samples"))
        self.central_tabs.setCurrentIndex(1)
        self.preview_view.set_photo(display_rgb(scan.image))

        def work(ctx):
            return render_preview(scan, pairs, light, bounces=bounces, samples=samples, max_samples=max_samples,
                                  ctx=ctx)

        union = np.zeros(scan.shape, bool)
        for mask, _ in pairs:
            union |= mask
        self.preview_view.set_mask(union)

        def partial(item):
            # a progressive frame: the whole image, refined frame by frame, with its figures
            rgb, rendered, fraction, metrics = item
            if name == self.current_scan:
                self.preview_view.set_render(rgb, None, fraction)
                self.preview_view.set_metrics(metrics)

        def done(prev):
            prev.scan_name = name
            self.session.set_preview(prev)
            m = prev.metrics
            self.log(f"preview of {name} with {len(pairs)} material(s): RMSE {m['rmse_linear']:.4f} linear "
                     f"intensity ({m['rmse_codes']:.2f} codes), max {m['max_codes']:.0f} codes over "
                     f"{m['pixels']} region pixels")

        self._run("preview", work, done, on_publish=partial)

