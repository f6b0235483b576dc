"""The fit panel: settings of the active region's fit, its results, and the live plots.

Settings: beta_t (the highlight threshold of the separation), the estimator
(``default`` or the paper's formulas), interreflection detection on/off and its
k-sigma tolerance.  Results: Rd, Rs, n with their 1-sigma uncertainties and the
pixel counts they rest on; plots: I/L(r) against cos(alpha) with the fitted
line and the flagged pixels, the highlight I_s/L(r) against beta with the
fitted Rs cos^n(beta), and the light fall-off L(r).

Interreflection compensation (METHOD §8, :mod:`reflectlab.core.method.compensation`):
the switch makes Fit region and Fit all fit every region of the scan together,
rendering the interreflected light from the current materials (1-3 bounces),
subtracting it and refitting until the parameters settle.  The results then
read "detection only → compensated"; the convergence tab plots the relative
parameter change per iteration against the tolerance, and the overlay switch
shows the per-pixel estimate in the photo and 3D views.
"""
from __future__ import annotations

import html

from typing import Optional

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFileDialog, QFormLayout, QGroupBox,
                               QHBoxLayout, QLabel, QPushButton, QSpinBox, QTabWidget, QTextBrowser, QVBoxLayout,
                               QWidget)

from ..core.method.compensation import LIMITS, CompensationSettings, status_text
from ..core.errors import ReflectLabError
from ..core.model.light_model import Attenuation
from ..core.model.material import Material, load_material
from ..core.model.fit_result import ESTIMATORS, FitSettings, ReflectanceFit
from ..core.model.fit_result import DIFFUSE, HIGHLIGHT, INTERREFLECTION
from ..widgets.plots import ConvergencePlot, CosinePlot, FalloffPlot, HighlightPlot

#: Choices of the surroundings' material (surfaces outside every region that light the regions).
SURROUNDINGS_CHOICES = ("fitted", "none", "stated")
#: What the colour bar of the interreflection overlay says.
OVERLAY_LABEL = "interreflection / observed (%, largest channel)"


def _vec(v, digits: int = 3) -> str:
    return "[" + ", ".join(f"{x:.{digits}f}" for x in np.asarray(v, float)) + "]"


def fit_summary_html(name: str, fit: ReflectanceFit, stale: bool = False,
                     compensation: Optional[dict] = None, summary: Optional[dict] = None) -> str:
    """The fit's figures as a small HTML table (value ± 1 sigma, counts).

    With ``compensation`` (the region's entry of a compensation summary, see core/model/session.py)
    and ``summary`` (the whole summary) the table reads "detection only → compensated" and the
    loop's figures and limits follow.
    """
    c = fit.counts
    if compensation is not None:
        ini = compensation.get("initial") or {}
        # the compensated fit's combined 1-sigma (statistical, render noise, surroundings model) when known
        unc = compensation.get("uncertainty") or {}
        s_rd = unc.get("Rd", fit.Rd_sigma)
        s_rs = unc.get("Rs", fit.Rs_sigma)
        s_n = unc.get("n", fit.n_sigma)
        rows = [("Rd", f"{_vec(ini.get('Rd', [np.nan] * 3))} → {_vec(fit.Rd)}", _vec(s_rd, 4)),
                ("Rs", f"{_vec(ini.get('Rs', [np.nan] * 3))} → {_vec(fit.Rs)}", _vec(s_rs, 4)),
                ("n", f"{float(ini.get('n', np.nan)):.1f} → {fit.n:.1f}",
                 f"{float(s_n if s_n is not None else np.nan):.1f}")]
        head = "<tr><td></td><td><i>detection only → compensated</i></td><td></td></tr>"
    else:
        rows = [("Rd", _vec(fit.Rd), _vec(fit.Rd_sigma, 4)), ("Rs", _vec(fit.Rs), _vec(fit.Rs_sigma, 4)),
                ("n", f"{fit.n:.1f}", f"{fit.n_sigma:.1f}")]
        head = ""
    if getattr(fit, "undetermined", None):
        # the highlight did not determine the lobe: Rd is measured, Rs and n are not (a compensation
        # carries such a region through its loop as matte, so this comes before the matte case)
        rows = rows[:1] + [("Rs, n", f"undetermined: {html.escape(fit.undetermined['reason'])}", "—")]
    elif not getattr(fit.settings, "highlight", True):
        # a matte region: its highlight was not fitted, so Rs and n are not measurements
        rows = rows[:1] + [("Rs, n", "not fitted: matte region (Rs = 0)", "—")]
    table = head + "".join(f"<tr><td><b>{k}</b></td><td>{v}</td><td>± {s}</td></tr>" for k, v, s in rows)
    counts = (f"region {c.get('region', 0)} px → diffuse-only {c.get('diffuse_only', 0)} "
              f"(used {c.get('diffuse_used', 0)}), highlight {c.get('highlight', 0)} "
              f"(used {c.get('highlight_used', 0)}), interreflection {c.get('interreflection', 0)}, "
              f"saturated {c.get('saturated', 0)}, unusable {c.get('unusable', 0)}")
    rms = fit.residuals.get("cosine_fit_rms_relative")
    extra = f"<br>cosine-fit RMS / Rd: {_vec(rms, 4)}" if rms is not None else ""
    warn = "<br><span style='color:#b06000'>the region or settings changed since this fit: fit again</span>" \
        if stale else ""
    comp = ""
    if compensation is not None:
        loop = (summary or {}).get("compensation") or {}
        sur = (summary or {}).get("surroundings") or {}
        changes = loop.get("change_per_iteration") or []
        mr = compensation.get("mean_relative")
        rem = compensation.get("remaining_excess_relative")
        status = loop.get("status") or status_text(loop)
        if not loop.get("converged"):
            status = f"<span style=color:#c03030>{status}</span>"
        flags = compensation.get("flags") or []
        budget = compensation.get("uncertainty_budget") or {}
        srcs = ", ".join(sorted({k for p in (budget.get("parameters") or {}).values() for k in (p.get("sources") or {})}))
        comp = (f"<br><b>compensated</b>: {loop.get('bounces')} bounces; {status}; "
                f"surroundings {sur.get('source', '?')} ({sur.get('pixels', 0)} px)"
                + (f"; {loop.get('seconds', 0):.1f} s" if loop.get("seconds") is not None else "")
                + (f"<br>± is the combined 1σ of: {srcs}" if srcs else "")
                + "".join(f"<br><span style='color:#c03030'>⚠ {html.escape(fl)}</span>" for fl in flags)
                + (f"<br>modelled interreflection / observed: {_pct(mr)}; remaining excess: {_pct(rem)}"
                   if mr is not None else "")
                + f"<br><i>limits: {loop.get('limits') or LIMITS}</i>")
    s = fit.settings
    if compensation is not None:
        # the compensated fit runs without detection (flagged pixels come back once their excess is
        # modelled); what counts is whether it ran before the loop
        det = (f"{'on' if (compensation.get('initial') or {}).get('detection', True) else 'off'} "
               "before compensation")
    else:
        det = "on" if s.interreflection_detection else "off"
    return (f"<b>{name}</b> — estimator {s.estimator}, β<sub>t</sub> = {s.beta_threshold_deg:g}°, detection "
            f"{det}{'' if s.highlight else ', matte'}"
            f"<table>{table}</table>{budget_html(fit)}{counts}{extra}{plausibility_html(fit)}{comp}{warn}")


def plausibility_html(fit: ReflectanceFit) -> str:
    """The plate reference of Rd and Rs, the energy check's warnings and the paper's unstable n, as HTML."""
    from ..core.model.plausibility import REFERENCE_NOTE, plausibility

    pl = plausibility(fit.Rd, fit.Rs, fit.n, fit.lit_incidence_deg(),
                      determined=getattr(fit, "undetermined", None) is None and fit.settings.highlight)
    out = f"<br><i>{html.escape(REFERENCE_NOTE)}</i>"
    warnings = list(pl["warnings"])
    pb = fit.residuals.get("paper_bins") if isinstance(fit.residuals.get("paper_bins"), dict) else None
    if pb and pb.get("n_unstable"):
        warnings.append("the paper's n is unstable (two halves of the highlight give n = "
                        + ", ".join(f"{x:.0f}" for x in pb.get("n_split_half", [])) + ")")
    for w in warnings:
        out += f"<br><span style='color:#b06000'>warning: {html.escape(w)}</span>"
    return out


#: Column heads of the budget table (relative for Rd and Rs: the largest channel).
BUDGET_TITLE = "uncertainty budget (1σ per source)"


def budget_html(fit: ReflectanceFit) -> str:
    """The fit's uncertainty budget as a compact table: a row per source (Rd and Rs as % of the value,
    largest channel; n absolute), the combined 1σ and the k = 2 interval ('' without a budget)."""
    b = getattr(fit, "budget", None)
    if b is None or "Rd" not in b:
        return ""
    names = [p for p in ("Rd", "Rs", "n") if p in b]
    values = {"Rd": np.asarray(fit.Rd, float), "Rs": np.asarray(fit.Rs, float), "n": float(fit.n)}

    def cell(p, sigma):
        sig = np.atleast_1d(np.asarray(sigma, float))
        if not np.isfinite(sig).any():
            return "—"
        if p == "n":
            return f"{float(sig[0]):.2g}"
        rel = sig / np.maximum(np.abs(np.atleast_1d(values[p])), 1e-300)
        return f"{100 * float(np.nanmax(rel)):.2g}%"

    sources = []
    for p in names:
        for src in b.sources(p):
            if src not in sources:
                sources.append(src)
    head = "<tr><td></td>" + "".join(f"<td><i>{p}</i></td>" for p in names) + "</tr>"
    rows = ""
    for src in sources:
        kinds = {b.sources(p)[src].kind for p in names if src in b.sources(p)}
        rows += (f"<tr><td>{src.replace('_', ' ')} ({'/'.join(sorted(kinds))})</td>"
                 + "".join(f"<td>{cell(p, b.sources(p)[src].sigma) if src in b.sources(p) else ''}</td>"
                           for p in names) + "</tr>")
    rows += ("<tr><td><b>combined 1σ</b></td>" + "".join(f"<td><b>{cell(p, b.combined(p))}</b></td>" for p in names)
             + "</tr>")
    lo, hi = b.interval("n", values["n"]) if "n" in names else (None, None)
    k2 = f"<br>k = 2: n in [{float(lo):.1f}, {float(hi):.1f}]" if lo is not None and np.isfinite(lo) else ""
    note = ""
    if "n" in names and b.dominant("n") == "interreflection":
        note = ("<br><span style='color:#b06000'>n and Rs are limited by interreflection in the highlight: "
                "turn on compensation</span>")
    return f"<br><b>{BUDGET_TITLE}</b><table>{head}{rows}</table>{k2}{note}"


def _pct(v) -> str:
    if v is None:
        return "n/a"
    return "[" + ", ".join("n/a" if x is None else f"{100 * float(x):.2f}%" for x in v) + "]"


def region_changes(history: list) -> dict:
    """{region name index: (K,) largest relative change of its Rd, Rs, n per iteration} from a summary's
    history (the same measure as the loop's ``change_per_iteration``, per region)."""
    out: dict = {}
    for prev, cur in zip(history[:-1], history[1:]):
        for j, (a, b) in enumerate(zip(prev["regions"], cur["regions"])):
            old = np.concatenate([np.asarray(a["Rd"], float), np.asarray(a["Rs"], float), [float(a["n"])]])
            new = np.concatenate([np.asarray(b["Rd"], float), np.asarray(b["Rs"], float), [float(b["n"])]])
            out.setdefault(j, []).append(float(np.max(np.abs(new - old) / np.maximum(np.abs(old), 1e-6))))
    return out


class FitPanel(QWidget):
    """Fit settings, results and plots.

    Signals: ``settingsEdited(object FitSettings)``, ``fitRequested()``, ``fitAllRequested()``,
    ``previewRequested()``, ``overlayToggled(bool)`` (the interreflection overlay switch).
    """

    settingsEdited = Signal(object)
    fitRequested = Signal()
    fitAllRequested = Signal()
    previewRequested = Signal()
    overlayToggled = Signal(bool)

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
        self.tolerance_spin = QDoubleSpinBox()
        self.tolerance_spin.setRange(0.5, 20.0)
        self.tolerance_spin.setValue(3.0)
        self.tolerance_spin.setSuffix(" σ")
        self.tolerance_spin.setToolTip("detection tolerance: k of the k-sigma rule")
        form.addRow(self.detection_check, self.tolerance_spin)
        self.highlight_check = QCheckBox("fit the highlight (Rs, n)")
        self.highlight_check.setChecked(True)
        self.highlight_check.setToolTip("off: the region is matte (Rs = 0): every usable pixel is diffuse-only, "
                                        "for regions that show no highlight")
        form.addRow(self.highlight_check)
        lay.addWidget(box)
        # interreflection compensation (all regions of the scan at once)
        cbox = QGroupBox("Interreflection compensation")
        cbox.setToolTip("All regions of the scan at once. Fit every region of the scan together: render the interreflected light from the "
                        "current materials on the scan's mesh, subtract it, refit, until the parameters settle "
                        f"(METHOD §8).\nLimits: {LIMITS}.")
        cform = QFormLayout(cbox)
        cform.setRowWrapPolicy(QFormLayout.WrapLongRows)   # a narrow dock: the field under its label
        self.compensate_check = QCheckBox("compensate interreflection")
        self.compensate_check.setObjectName("compensateCheck")
        self.compensate_check.setToolTip("on: Fit region and Fit all fit all regions of this scan together, "
                                         "with the interreflection modelled and subtracted")
        self.bounces_spin = QSpinBox()
        self.bounces_spin.setRange(1, 3)
        self.bounces_spin.setValue(3)
        self.bounces_spin.setSuffix(" bounces")
        self.bounces_spin.setToolTip("orders of interreflection rendered")
        cform.addRow(self.compensate_check, self.bounces_spin)
        srow = QHBoxLayout()
        self.surroundings_combo = QComboBox()
        self.surroundings_combo.addItems(SURROUNDINGS_CHOICES)
        self.surroundings_combo.setToolTip("the material of the surfaces outside every region that light the "
                                           "regions: fitted (from their own pixels), none (they only block light), "
                                           "or stated (a material file)")
        self.stated_button = QPushButton("Material…")
        self.stated_button.setToolTip("load the stated surroundings material (material.json)")
        self.stated_label = QLabel("")
        srow.addWidget(self.surroundings_combo, 1)
        srow.addWidget(self.stated_button)
        srow.addWidget(self.stated_label, 1)
        cform.addRow("Surroundings", srow)
        self.overlay_check = QCheckBox("overlay the estimate")
        self.overlay_check.setObjectName("overlayCheck")
        self.overlay_check.setToolTip("show the interreflection estimate: "
                                      "the modelled interreflection per pixel as a share of the observed "
                                      "intensity, in the photo and 3D views (View ▸ Interreflection overlay)")
        cform.addRow(self.overlay_check)
        lay.addWidget(cbox)
        self._stated: Optional[Material] = None
        self._set_compensation_enabled(False)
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
        self.convergence_plot = ConvergencePlot()
        # short tab names, so that all four show in the narrow dock (the tooltip says what each plots)
        for plot, name, tip in ((self.cosine_plot, "diffuse", "I / L(r) against cos α on the diffuse-only pixels"),
                                (self.highlight_plot, "highlight", "Is / L(r) against β on the highlight pixels"),
                                (self.falloff_plot, "L(r)", "the light's fall-off L(r): samples and fitted curves"),
                                (self.convergence_plot, "rounds", "the compensation's convergence, round by round")):
            self.plots.setTabToolTip(self.plots.addTab(plot, name), tip)
        lay.addWidget(self.plots, 1)

        for w in (self.beta_spin, self.tolerance_spin):
            w.valueChanged.connect(self._emit_settings)
        self.estimator_combo.currentTextChanged.connect(self._emit_settings)
        self.detection_check.toggled.connect(self._emit_settings)
        self.highlight_check.toggled.connect(self._emit_settings)
        self.compensate_check.toggled.connect(self._set_compensation_enabled)
        self.surroundings_combo.currentTextChanged.connect(self._on_surroundings)
        self.stated_button.clicked.connect(self._load_stated_dialog)
        self.overlay_check.toggled.connect(self.overlayToggled.emit)
        self.fit_button.clicked.connect(self.fitRequested.emit)
        self.fit_all_button.clicked.connect(self.fitAllRequested.emit)
        self.preview_button.clicked.connect(self.previewRequested.emit)

    def settings(self, base: Optional[FitSettings] = None) -> FitSettings:
        from dataclasses import replace

        return replace(base or FitSettings(), beta_threshold_deg=self.beta_spin.value(),
                       estimator=self.estimator_combo.currentText(),
                       interreflection_detection=self.detection_check.isChecked(),
                       tolerance_sigma=self.tolerance_spin.value(), highlight=self.highlight_check.isChecked())

    # -- compensation ---------------------------------------------------------
    def compensation_enabled(self) -> bool:
        return self.compensate_check.isChecked()

    def compensation_settings(self) -> CompensationSettings:
        """The loop's settings as chosen (raises ReflectLabError for "stated" without a material)."""
        choice = self.surroundings_combo.currentText()
        if choice == "stated":
            if self._stated is None:
                raise ReflectLabError("the surroundings are to be stated but no material is loaded: press "
                                      "Material… and choose a material.json, or choose fitted / none")
            sur = self._stated
        else:
            sur = choice
        return CompensationSettings(bounces=int(self.bounces_spin.value()), surroundings=sur)

    def set_stated_material(self, material: Optional[Material], label: str = "") -> None:
        """The surroundings' stated material (None: none loaded)."""
        self._stated = material
        self.stated_label.setText(f"stated: {label or (material.name if material else '')}" if material else "")
        if material is not None:
            self.surroundings_combo.setCurrentText("stated")

    def _load_stated_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Surroundings material", "", "Material files (*.json)")
        if not path:
            return
        try:
            self.set_stated_material(load_material(path), path)
        except ReflectLabError as exc:
            self.stated_label.setText(f"cannot load: {exc}")

    def _on_surroundings(self, text: str) -> None:
        self.stated_button.setEnabled(self.compensate_check.isChecked())
        if text == "stated" and self._stated is None:
            self.stated_label.setText("press Material… to choose the stated material")
        elif text != "stated":
            self.stated_label.setText("")

    def _set_compensation_enabled(self, on: bool) -> None:
        for w in (self.bounces_spin, self.surroundings_combo, self.stated_button):
            w.setEnabled(bool(on))

    def show_convergence(self, summary: Optional[dict]) -> None:
        """Plot a compensation summary's change per iteration (None clears the plot)."""
        loop = (summary or {}).get("compensation")
        if not loop or not loop.get("change_per_iteration"):
            self.convergence_plot.clear_data()
            self.convergence_plot.setTitle("interreflection compensation: not run on this scan")
            return
        names = [(summary.get("regions") or {}).get(str(rid), {}).get("name", f"region {rid}")
                 for rid in summary.get("region_ids", [])]
        per = region_changes(loop.get("history") or [])
        per_region = {names[j] if j < len(names) else f"region {j + 1}": v for j, v in per.items()
                      if len(v) == len(loop["change_per_iteration"])}
        self.convergence_plot.set_data(loop["change_per_iteration"], float(loop.get("tolerance", 1e-4)),
                                       per_region, bool(loop.get("converged")))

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
            self.highlight_check.setChecked(s.highlight)
        finally:
            self._updating = False

    def show_calibration_region(self, name: str, purpose: str) -> None:
        """A cylinder or plate region: it serves the light calibration and is not a material fit."""
        use = {"cylinder": "the light position (Calibrate ▸ Estimate light position, or the wizard)",
               "plate": "the light's colour and fall-off (Calibrate ▸ Fit light colour)"}.get(purpose, "calibration")
        self.results.setHtml(f"<b>{name}</b> is a calibration {purpose} region: it serves {use}, not a material "
                             "fit. Select a region of an object scan to fit its material.")
        self.cosine_plot.clear_data()
        self.highlight_plot.clear_data()
        self.fit_button.setEnabled(False)

    def show_compensation_used(self, summary: Optional[dict]) -> None:
        """Tick the compensation switch (with the loop's bounces and surroundings) for a scan that was
        fitted with it, so that a reopened session shows how its fits were made."""
        loop = (summary or {}).get("compensation") or {}
        if not loop:
            return
        self.compensate_check.setChecked(True)
        if loop.get("bounces"):
            self.bounces_spin.setValue(int(loop["bounces"]))
        source = str(((summary or {}).get("surroundings") or {}).get("source", ""))
        if source in ("fitted", "none"):
            self.surroundings_combo.setCurrentText(source)

    def show_fit(self, name: str, fit: Optional[ReflectanceFit], stale: bool = False,
                 compensation: Optional[dict] = None, summary: Optional[dict] = None) -> None:
        """Show a region's fit; ``compensation``/``summary`` when it is a compensated fit."""
        self.fit_button.setEnabled(True)
        if fit is None:
            self.results.setHtml(f"<b>{name}</b>: not fitted yet — press Fit")
            self.cosine_plot.clear_data()
            self.highlight_plot.clear_data()
            return
        self.results.setHtml(fit_summary_html(name, fit, stale, compensation, summary))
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
