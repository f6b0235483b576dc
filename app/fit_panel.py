"""The fit panel: settings of the active region's fit, its results, and the live plots.

Settings: beta_t (the highlight threshold of the separation), the estimator
(``default`` or the paper's formulas), interreflection detection on/off and its
k-sigma tolerance.  Results: Rd, Rs, n with their 1-sigma uncertainties and the
pixel counts they rest on; plots: I/L(r) against cos(alpha) with the fitted
line and the flagged pixels, the highlight I_s/L(r) against beta with the
fitted Rs cos^n(beta), and the light fall-off L(r).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QGroupBox, QHBoxLayout, QLabel,
                               QPushButton, QTabWidget, QTextBrowser, QVBoxLayout, QWidget)

from ..core.light_model import Attenuation
from ..core.reflectance import ESTIMATORS, FitSettings, ReflectanceFit
from ..core.separation import DIFFUSE, HIGHLIGHT, INTERREFLECTION
from ..widgets.plots import CosinePlot, FalloffPlot, HighlightPlot


def _vec(v, digits: int = 3) -> str:
    return "[" + ", ".join(f"{x:.{digits}f}" for x in np.asarray(v, float)) + "]"


def fit_summary_html(name: str, fit: ReflectanceFit, stale: bool = False) -> str:
    """The fit's figures as a small HTML table (value ± 1 sigma, counts)."""
    c = fit.counts
    rows = [("Rd", _vec(fit.Rd), _vec(fit.Rd_sigma, 4)), ("Rs", _vec(fit.Rs), _vec(fit.Rs_sigma, 4)),
            ("n", f"{fit.n:.1f}", f"{fit.n_sigma:.1f}")]
    table = "".join(f"<tr><td><b>{k}</b></td><td>{v}</td><td>± {s}</td></tr>" for k, v, s in rows)
    counts = (f"region {c.get('region', 0)} px → diffuse-only {c.get('diffuse_only', 0)} "
              f"(used {c.get('diffuse_used', 0)}), highlight {c.get('highlight', 0)} "
              f"(used {c.get('highlight_used', 0)}), interreflection {c.get('interreflection', 0)}, "
              f"saturated {c.get('saturated', 0)}, unusable {c.get('unusable', 0)}")
    rms = fit.residuals.get("cosine_fit_rms_relative")
    extra = f"<br>cosine-fit RMS / Rd: {_vec(rms, 4)}" if rms is not None else ""
    warn = "<br><span style='color:#b06000'>the region or settings changed since this fit: fit again</span>" \
        if stale else ""
    s = fit.settings
    return (f"<b>{name}</b> — estimator {s.estimator}, β<sub>t</sub> = {s.beta_threshold_deg:g}°, detection "
            f"{'on' if s.interreflection_detection else 'off'}<table>{table}</table>{counts}{extra}{warn}")


class FitPanel(QWidget):
    """Fit settings, results and plots.

    Signals: ``settingsEdited(object FitSettings)``, ``fitRequested()``, ``fitAllRequested()``,
    ``previewRequested()``.
    """

    settingsEdited = Signal(object)
    fitRequested = Signal()
    fitAllRequested = Signal()
    previewRequested = Signal()

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self._updating = False
        lay = QVBoxLayout(self)
        box = QGroupBox("Fit settings (active region)")
        form = QFormLayout(box)
        self.beta_spin = QDoubleSpinBox()
        self.beta_spin.setRange(1.0, 89.0)
        self.beta_spin.setDecimals(1)
        self.beta_spin.setSuffix(" °")
        self.beta_spin.setValue(20.0)
        self.beta_spin.setToolTip("highlight threshold beta_t: pixels with beta <= beta_t are highlight pixels")
        form.addRow("β threshold", self.beta_spin)
        self.estimator_combo = QComboBox()
        self.estimator_combo.addItems(ESTIMATORS)
        self.estimator_combo.setToolTip("default: weighted least squares and a joint Rs/n fit; "
                                        "paper: the paper's formulas (METHOD §5)")
        form.addRow("Estimator", self.estimator_combo)
        self.detection_check = QCheckBox("detect interreflection")
        self.detection_check.setChecked(True)
        form.addRow(self.detection_check)
        self.tolerance_spin = QDoubleSpinBox()
        self.tolerance_spin.setRange(0.5, 20.0)
        self.tolerance_spin.setValue(3.0)
        self.tolerance_spin.setSuffix(" σ")
        form.addRow("Detection tolerance", self.tolerance_spin)
        lay.addWidget(box)
        row = QHBoxLayout()
        self.fit_button = QPushButton("Fit region")
        self.fit_button.setObjectName("fitButton")
        self.fit_all_button = QPushButton("Fit all")
        self.preview_button = QPushButton("Preview")
        self.preview_button.setObjectName("previewButton")
        for b in (self.fit_button, self.fit_all_button, self.preview_button):
            row.addWidget(b)
        lay.addLayout(row)
        # a fixed-height browser: new results never re-layout the window (which would
        # resize and re-render the 3D view)
        self.results = QTextBrowser()
        self.results.setObjectName("fitResults")
        self.results.setFixedHeight(150)
        self.results.setHtml("no fit yet: select a region of uniform reflectance and press Fit")
        lay.addWidget(self.results)
        self.plots = QTabWidget()
        self.cosine_plot = CosinePlot()
        self.highlight_plot = HighlightPlot()
        self.falloff_plot = FalloffPlot()
        self.plots.addTab(self.cosine_plot, "I/L vs cos α")
        self.plots.addTab(self.highlight_plot, "highlight vs β")
        self.plots.addTab(self.falloff_plot, "L(r)")
        lay.addWidget(self.plots, 1)

        for w in (self.beta_spin, self.tolerance_spin):
            w.valueChanged.connect(self._emit_settings)
        self.estimator_combo.currentTextChanged.connect(self._emit_settings)
        self.detection_check.toggled.connect(self._emit_settings)
        self.fit_button.clicked.connect(self.fitRequested.emit)
        self.fit_all_button.clicked.connect(self.fitAllRequested.emit)
        self.preview_button.clicked.connect(self.previewRequested.emit)

    def settings(self, base: Optional[FitSettings] = None) -> FitSettings:
        from dataclasses import replace

        return replace(base or FitSettings(), beta_threshold_deg=self.beta_spin.value(),
                       estimator=self.estimator_combo.currentText(),
                       interreflection_detection=self.detection_check.isChecked(),
                       tolerance_sigma=self.tolerance_spin.value())

    def _emit_settings(self, *_):
        if not self._updating:
            self.settingsEdited.emit(self.settings())

    def show_settings(self, s: FitSettings) -> None:
        self._updating = True
        try:
            self.beta_spin.setValue(s.beta_threshold_deg)
            self.estimator_combo.setCurrentText(s.estimator)
            self.detection_check.setChecked(s.interreflection_detection)
            self.tolerance_spin.setValue(s.tolerance_sigma)
        finally:
            self._updating = False

    def show_fit(self, name: str, fit: Optional[ReflectanceFit], stale: bool = False) -> None:
        if fit is None:
            self.results.setHtml(f"<b>{name}</b>: not fitted yet — press Fit")
            self.cosine_plot.clear_data()
            self.highlight_plot.clear_data()
            return
        self.results.setHtml(fit_summary_html(name, fit, stale))
        p = fit.pixels
        diffuse = (p.cls == DIFFUSE) | (p.cls == INTERREFLECTION)
        self.cosine_plot.set_data(p.cos_alpha[diffuse], p.I_over_L[diffuse], p.cls[diffuse] == INTERREFLECTION,
                                  np.asarray(fit.Rd, float))
        hl = p.cls == HIGHLIGHT
        self.highlight_plot.set_data(p.beta_deg[hl], p.Is_over_L[hl], np.asarray(fit.Rs, float), float(fit.n))

    def show_falloff(self, attenuation_doc: Optional[dict]) -> None:
        if not attenuation_doc or "r_bins_mm" not in attenuation_doc:
            self.falloff_plot.clear_data()
            return
        att = Attenuation(*(np.asarray(attenuation_doc[k], float) for k in ("kq", "kl", "kc")))
        self.falloff_plot.set_data(np.asarray(attenuation_doc["r_bins_mm"], float),
                                   np.asarray(attenuation_doc["L_bins"], float), att)
