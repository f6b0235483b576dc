"""The guided light calibration: from connecting the digitizer to a saved calibration file.

A :class:`CalibrationWizard` (QWizard) takes a user who has never calibrated
the light through it in one pass:

1. **Digitizer** — connect (the built-in virtual digitizer's port is filled in).
2. **Light position** — a drawing of a good layout of the three cylinders;
   Scan; the cylinders are found and fitted automatically
   (:func:`~reflectlab.core.method.cylinder_segmentation.segment_cylinders`), their
   fit residuals listed, their highlight streaks detected and the endpoints
   proposed in the 3D view, where the user confirms or re-picks them; Solve
   (:func:`~reflectlab.core.method.light_position.estimate_light_position`) shows P
   with its uncertainty, the light planes and the rays in 3D.  A layout that
   cannot locate the light is refused with the core's message, which names the
   cylinder and says how to move it.
3. **Camera** (optional) — the ColorChecker scanned under the lamp; the
   camera's response curve, white balance and colour matrix fitted
   (:meth:`~reflectlab.core.pipelines.calibrate.CalibrationRun.fit_camera`)
   with the mean and largest Delta E00; it needs the light position (the
   chart's lighting) and comes before the plates, which are measured through
   it.  Skipped for a camera whose images are linear already.
4. **Light colour** — the white plate at successive distances; after each scan
   the bar shows the distance range from the lamp the lab needs (the working
   range, from the cylinder scan, editable) and what the plate scans cover,
   the text says what is still missing, and once three distances are in, the
   fall-off is fitted (:func:`~reflectlab.core.method.light_color.fit_attenuation`)
   and plotted live with its residuals.
5. **Summary** — P, kq, kl, kc with their uncertainties, the camera calibration
   if one was made, the date, the lamp and the digitizer; saved (atomically) to a calibration file that later sessions
   load (Calibrate ▸ Load calibration), with a warning when it is old or the
   digitizer differs.

Every scan goes into the session the moment it arrives (so it is autosaved, and
cancelling the wizard loses nothing); the wizard's state lives on the main
window (:class:`CalibrationState`), so going back keeps what was done and a
wizard opened again resumes where the last one stopped.  Every step of the
calibration itself is a step of :class:`~reflectlab.core.pipelines.calibrate.CalibrationRun`
(the procedure ``reflectlab calibrate`` runs whole), so the wizard and the CLI
give the same numbers for the same scans.  Every step can be
redone (scan again, re-pick, remove a plate scan).  The fits run in worker
tasks with progress and Cancel; a digitizer that stops answering mid-step is
reported on the page with a Reconnect button, and the scans made so far stay.
With the virtual digitizer the page's "Place ... (virtual lab)" buttons do
what a person does by hand in the lab, through the simulator's lab-control
channel.

Modules: this one holds the wizard and its first and last pages;
:mod:`.calibration_light_position`, :mod:`.calibration_camera` and
:mod:`.calibration_light_colour` the measuring pages, :mod:`.calibration_steps` their common base and
:mod:`.calibration_state` the plain data they fill.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from PySide6.QtWidgets import (QFileDialog, QFormLayout, QHBoxLayout, QLabel, QLineEdit, QPushButton, QSpinBox,
                               QTextBrowser, QVBoxLayout, QWizard)

from ..core.errors import ReflectLabError
from .calibration_camera import CameraPage
from .calibration_light_colour import PlatePage
from .calibration_light_position import CylinderPage
from .calibration_state import CalibrationState
from .calibration_steps import ERROR_STYLE, OK_STYLE, StepPage, _fmt

PAGE_CONNECT, PAGE_CYLINDERS, PAGE_CAMERA, PAGE_PLATE, PAGE_SUMMARY = range(5)


# ---------------------------------------------------------------------------- pages
class ConnectPage(StepPage):
    """Step 1: connect the digitizer."""

    def __init__(self, wizard: "CalibrationWizard") -> None:
        super().__init__(wizard, "1 · Connect the digitizer",
                         "The calibration scans three cylinders, optionally a colour chart, and a white plate; the "
                         "digitizer must be connected first.")
        lay = QFormLayout(self)
        self.port_edit = QLineEdit(wizard.default_port())
        self.port_edit.setObjectName("wizardPort")
        lay.addRow("Port (or URL)", self.port_edit)
        self.baud_spin = QSpinBox()
        self.baud_spin.setRange(9600, 12_000_000)
        self.baud_spin.setValue(wizard.default_baud())
        lay.addRow("Baud", self.baud_spin)
        self.connect_button = QPushButton("Connect")
        self.connect_button.setObjectName("wizardConnect")
        lay.addRow(self.connect_button)
        self.identity_label = QLabel("—")
        self.identity_label.setWordWrap(True)
        lay.addRow("Device", self.identity_label)
        hint = QLabel("With the built-in virtual digitizer its port is filled in: press Connect. With a real "
                      "digitizer choose its serial port (Device panel ▸ Refresh lists them).")
        hint.setWordWrap(True)
        lay.addRow(hint)
        lay.addRow(self.message)
        lay.addRow(self.status_row())
        self.connect_button.clicked.connect(self._connect)
        self.update_identity()

    def _connect(self) -> None:
        url = self.port_edit.text().strip()
        if not url:
            self.say("type the port (e.g. /dev/ttyUSB0) or a URL (socket://host:port) first", ERROR_STYLE)
            return
        self.wiz.expect_scan(self)
        if self.wiz.device.connect_to(url, self.baud_spin.value()):
            self.say("connecting…")

    def update_identity(self) -> None:
        ident = self.wiz.device.identity
        if ident:
            self.identity_label.setText(f"{ident['model']} · serial {ident['serial_number']} · "
                                        f"firmware {ident['firmware']}")
            self.say("connected: press Next", OK_STYLE)
        else:
            self.identity_label.setText("—")
        self.completeChanged.emit()

    def device_ready(self) -> None:
        self.update_identity()

    def isComplete(self) -> bool:  # noqa: N802
        return self.wiz.device.connected and bool(self.wiz.device.identity) and not self.wiz.device.busy


class SummaryPage(StepPage):
    """Step 5: the calibration, saved to a file that later sessions load."""

    def __init__(self, wizard: "CalibrationWizard") -> None:
        super().__init__(wizard, "5 · Summary: save the calibration",
                         "Later sessions load this file (Calibrate ▸ Load calibration) instead of calibrating "
                         "again; they warn when it is old or the digitizer differs.")
        lay = QVBoxLayout(self)
        self.text = QTextBrowser()
        self.text.setObjectName("wizardSummary")
        lay.addWidget(self.text, 1)
        form = QFormLayout()
        self.lamp_edit = QLineEdit(str(wizard.settings_get("calibration/lamp") or ""))
        self.lamp_edit.setPlaceholderText("e.g. halogen 50 W, bench 2")
        form.addRow("Lamp", self.lamp_edit)
        path_row = QHBoxLayout()
        self.path_edit = QLineEdit(wizard.default_calibration_path())
        self.path_edit.setObjectName("wizardCalibrationPath")
        self.browse_button = QPushButton("Browse…")
        path_row.addWidget(self.path_edit, 1)
        path_row.addWidget(self.browse_button)
        form.addRow("Calibration file", path_row)
        lay.addLayout(form)
        self.save_button = QPushButton("Save calibration")
        self.save_button.setObjectName("wizardSave")
        lay.addWidget(self.save_button)
        lay.addWidget(self.message)
        self.browse_button.clicked.connect(self._browse)
        self.save_button.clicked.connect(self.save)
        self.lamp_edit.textChanged.connect(lambda _t: self.initializePage())

    def calibration(self):
        return self.state.run.calibration(digitizer=self.wiz.device.identity or {},
                                          lamp=self.lamp_edit.text().strip())

    def initializePage(self) -> None:  # noqa: N802
        st = self.state
        if st.light_result is None or st.attenuation is None:
            self.text.setHtml("the light position and the light colour are not both calibrated: go back")
            return
        cal = self.calibration()
        res, fit = st.light_result, st.attenuation
        att, unc = fit.attenuation, fit.uncertainty
        ident = cal.digitizer
        rows = "".join(
            f"<tr><td>{ch}</td><td>{att.kq[c]:.4e} ± {unc[c, 0]:.1e}</td><td>{att.kl[c]:.4e} ± {unc[c, 1]:.1e}</td>"
            f"<td>{att.kc[c]:.4f} ± {unc[c, 2]:.4f}</td></tr>" for c, ch in enumerate("RGB"))
        self.text.setHtml(
            f"<h3>Light calibration</h3><p><b>P = {_fmt(res.position_mm, 2)} mm</b> ± {_fmt(res.uncertainty_mm, 2)} "
            f"mm (1σ), {res.method} method, from {len(res.cylinders)} cylinders ({res.sample_count} streak "
            f"samples) of scan {st.cylinder_scan_name}</p>"
            "<p>L(r) = 1 / (kq r² + kl r + kc), r in mm, linear intensity:</p>"
            f"<table cellspacing=6><tr><th></th><th>kq (1/mm²)</th><th>kl (1/mm)</th><th>kc</th></tr>{rows}</table>"
            f"<p>from {len(cal.scans) - 1} plate scans, {fit.used} pixels over r = {fit.range_mm[0]:.0f}–"
            f"{fit.range_mm[1]:.0f} mm (working range {st.working_range_mm[0]:.0f}–{st.working_range_mm[1]:.0f} "
            f"mm); largest 1σ error of L: {', '.join(f'{100 * x:.2f} %' for x in fit.L_relative_uncertainty_max)}"
            f"</p>{self._camera_html()}<p>date {cal.created_utc}; digitizer {ident.get('model', '?')} serial "
            f"{ident.get('serial_number', '?')} firmware {ident.get('firmware', '?')}; lamp "
            f"{cal.lamp or '(not named)'}</p>")
        self.completeChanged.emit()

    def _camera_html(self) -> str:
        import html

        cam = self.state.run.camera
        if cam is None:
            return "<p>No camera calibration: the camera's images are taken as linear.</p>"
        return ("<h3>Camera calibration</h3><p>" + "<br>".join(html.escape(x) for x in cam.summary_lines()[:3])
                + "</p><p>The plate scans were linearised through it; the file keeps it.</p>")

    def _browse(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save calibration", self.path_edit.text(),
                                              "Calibration files (*.json)")
        if path:
            self.path_edit.setText(path)

    def save(self) -> bool:
        st = self.state
        if st.light_result is None or st.attenuation is None:
            self.say("nothing to save: the light is not fully calibrated", ERROR_STYLE)
            return False
        path = self.path_edit.text().strip()
        if not path:
            self.say("choose where to save the calibration file", ERROR_STYLE)
            return False
        try:
            cal = self.calibration()
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            cal.save(path)
        except (OSError, ReflectLabError) as exc:
            self.say(f"could not save the calibration to {path}: {exc}; choose another place", ERROR_STYLE)
            return False
        st.saved_path = path
        self.wiz.calibration_saved(cal, path)
        self.say(f"saved to {path}", OK_STYLE)
        return True

    def isComplete(self) -> bool:  # noqa: N802
        return self.state.light_result is not None and self.state.attenuation is not None

    def validatePage(self) -> bool:  # noqa: N802 -- Finish saves
        return self.save()


# ---------------------------------------------------------------------------- the wizard
class CalibrationWizard(QWizard):
    """The guided light calibration (see the module docstring).

    Parameters
    ----------
    window : MainWindow
        Provides the device controller, the task manager, the session, the
        virtual bench (if any) and the settings; its :class:`CalibrationState`
        (``window.calibration_state``) is created on first use and kept.
    """

    def __init__(self, window) -> None:
        super().__init__(window)
        self.setObjectName("calibrationWizard")
        self.main = window
        self.device = window.device
        self.tasks = window.tasks
        self.session = window.session
        self.bench = window.bench
        if getattr(window, "calibration_state", None) is None:
            window.calibration_state = CalibrationState()
        self.state: CalibrationState = window.calibration_state
        self.setWindowTitle("Calibrate the light")
        self.setWizardStyle(QWizard.ClassicStyle)
        self.setOption(QWizard.NoBackButtonOnStartPage, True)
        self.setOption(QWizard.NoCancelButtonOnLastPage, False)
        self.setButtonText(QWizard.CancelButton, "Close")
        self._scan_page: Optional[StepPage] = None
        #: The session names of the scans this wizard filed, in order.
        self.filed: list = []
        self.pages = [ConnectPage(self), CylinderPage(self), CameraPage(self), PlatePage(self), SummaryPage(self)]
        for i, page in enumerate(self.pages):
            self.setPage(i, page)
        self.resize(1200, 820)
        #: the device's signals this wizard listens to, until it finishes (then disconnected, once)
        self._device_links = [(self.device.failed, self._on_failed), (self.device.busyChanged, self._on_busy),
                              (self.device.identityChanged, self._on_identity)]
        for sig, slot in self._device_links:
            sig.connect(slot)
        self._previous_sink = getattr(window, "scan_sink", None)
        window.scan_sink = self._sink
        self.finished.connect(self._on_finished)
        self._start = PAGE_CONNECT
        if self.device.connected and self.device.identity:
            run = self.state.run
            self._start = PAGE_CYLINDERS if self.state.light_result is None else (
                PAGE_SUMMARY if self.state.attenuation is not None else
                PAGE_PLATE if run.plates or run.camera is not None else PAGE_CAMERA)
        self.setStartId(PAGE_CONNECT)

    # -- helpers the pages use ----------------------------------------------------
    def default_port(self) -> str:
        panel = getattr(self.main, "device_panel", None)
        return panel.current_url() if panel is not None else ""

    def default_baud(self) -> int:
        panel = getattr(self.main, "device_panel", None)
        return int(panel.baud_spin.value()) if panel is not None else 921600

    def lab_controls(self):
        """The virtual lab's shared state (the device tab's :class:`~.device_panel.LabControls`), or None."""
        panel = getattr(self.main, "device_panel", None)
        return getattr(panel, "lab", None)

    def settings_get(self, key: str):
        return self.main.settings.get(key)

    def default_calibration_path(self) -> str:
        last = str(self.main.settings.get("calibration/path") or "")
        if last:
            return last
        return str(self.main.settings.data_dir() / "reflectlab-calibration.json")

    def placement(self) -> str:
        return self.bench.placement if self.bench is not None else ""

    def place(self, command: str) -> str:
        panel = getattr(self.main, "device_panel", None)
        if panel is not None:
            return panel.place(command)
        if self.bench is None:
            return "error no virtual lab: place it by hand"
        return self.bench.control(command)

    def expect_scan(self, page: StepPage) -> None:
        self._scan_page = page

    def calibration_saved(self, cal, path: str) -> None:
        self.main.settings.set("calibration/path", str(path))
        self.main.settings.set("calibration/lamp", cal.lamp)
        self.main.log(f"calibration saved to {path}: P = {_fmt(cal.light.position_mm, 2)} mm")

    # -- device events ----------------------------------------------------------------
    def _sink(self, scan) -> bool:
        page = self._scan_page
        if page is None or not hasattr(page, "accept_scan") or isinstance(page, ConnectPage):
            return False
        self._scan_page = None
        page.say("scan received")
        before = set(self.session.scans)
        page.accept_scan(scan)
        for name in set(self.session.scans) - before:
            rec = self.session.scans[name]
            self.filed.append(name)
            self.main.log(f"calibration wizard: scan {name} received ({rec.kind}, {scan.shape[1]}x{scan.shape[0]} "
                          f"px, {int(scan.valid().sum())} measured points)")
        return True

    def _current_step(self) -> Optional[StepPage]:
        page = self.currentPage()
        return page if isinstance(page, StepPage) else None

    def _on_failed(self, message: str) -> None:
        page = self._scan_page or self._current_step()
        if page is not None:
            page.device_failed(message)

    def _on_busy(self, busy: bool) -> None:
        page = self._current_step()
        if page is not None and not busy:
            page.device_ready()
        for p in self.pages:
            p.completeChanged.emit()

    def _on_identity(self, _text: str) -> None:
        self.pages[PAGE_CONNECT].update_identity()

    def showEvent(self, ev) -> None:  # noqa: N802
        super().showEvent(ev)
        # resume where the last wizard stopped (the earlier pages stay reachable with Back)
        while self.currentId() < self._start and self.currentPage().isComplete():
            self.next()
        self._start = PAGE_CONNECT

    def _on_finished(self, _result: int) -> None:
        if getattr(self.main, "scan_sink", None) == self._sink:
            self.main.scan_sink = self._previous_sink
        # finished can come twice (Finish, then the window's close): disconnect once, since PySide warns on
        # disconnecting a slot that is no longer connected
        links, self._device_links = self._device_links, []
        for sig, slot in links:
            try:
                sig.disconnect(slot)
            except (RuntimeError, TypeError):   # the device model already gone
                pass
        for page in self.pages:
            if page.task is not None:
                page.task.cancel()
        view = self.pages[PAGE_CYLINDERS].view
        view.close()
        # the workstation shows what the wizard measured (the last scan it filed) unless the user
        # is looking at a scan of their own there
        if self.filed and not self.main._closed and (self.main.current_scan is None
                                                      or self.main.current_scan in self.filed):
            last = next((n for n in reversed(self.filed) if n in self.session.scans), None)
            if last is not None:
                self.main.show_scan(last)
