"""The digitizer in the workstation: the virtual bench, the device controller, the device panel.

:class:`VirtualBench`
    The built-in virtual digitizer (:mod:`reflectlab.core.digitizer.sim`) served
    in this process on a pseudo-terminal, so that the workstation talks to it
    through the real serial protocol exactly as to a device; plus the
    simulator-only lab-control actions (place the cylinders, the white plate at
    distance k, an object).
:class:`DeviceController`
    Runs a digitizer of any backend (:mod:`reflectlab.core.digitizer.backend`:
    the serial protocol, the in-process virtual lab, installed plug-ins) in
    worker tasks, one command at a time, scanning through the acquire pipeline
    (:mod:`reflectlab.core.pipelines.acquire`), and turns its state changes
    (announced on the worker thread) into Qt signals.
:class:`DevicePanel`
    Backend and device (port) lists, connect/disconnect, identity and state,
    the connected device's settings, the scan button with transfer progress and
    cancel, the exposure bracket (off, or an HDR scan of 2..8 exposures merged
    into one linear image), errors in words, reconnect, and the lab actions when
    the device is the virtual one.
"""
from __future__ import annotations

import os

from typing import Callable, Optional

import numpy as np

from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtWidgets import (QComboBox, QDoubleSpinBox, QFormLayout, QGridLayout, QGroupBox, QHBoxLayout, QLabel,
                               QPushButton, QSizePolicy, QSpinBox, QStyle, QToolButton, QVBoxLayout, QWidget)

from ..core.digitizer.backend import DeviceIdentity, Digitizer, available_backends, list_devices, open_digitizer
from ..core.digitizer.messages import SETTINGS
from ..core.digitizer.serial_backend import SerialDigitizer
from ..core.errors import ReflectLabError
from ..core.pipelines.acquire import acquire as acquire_scan
from ..core.pipelines.acquire import acquire_bracket
from ..core.pipelines.acquire import resume as resume_scan
from ..widgets.progress_strip import ProgressStrip
from .workers import TaskManager

#: Scenes of the demo lab a user can place in front of the virtual digitizer.
OBJECT_SCENES = ("paper_pair", "paper_pair_alone", "corner", "dark_channel")
#: Where the white plate can go in the virtual lab (its centre's distance from the lamp, mm).
PLATE_RANGE_MM = (200.0, 1500.0)
#: The virtual lab's colour chart scene (the camera calibration's ColorChecker).
CHART_SCENE = "colorchecker"
#: The bracket choices of the scan controls: most exposures of an HDR scan (None: one exposure).
BRACKET_CHOICES = (None, 2, 3, 4, 5, 6, 7, 8)


def __getattr__(name: str):
    # scan_source_for is re-exported for the app and its tests, imported on first use: the
    # simulator's package is not needed to import the workstation (nor its pty code on Windows).
    if name == "scan_source_for":
        from ..core.digitizer.sim import scan_source_for

        return scan_source_for
    raise AttributeError(name)


from .process_bench import ProcessBench, _child_setup, pty_available  # noqa: E402,F401  (re-exported)


def _bench_ready(bench) -> bool:
    """A bench without a start-up (the in-process one) is always ready."""
    ready = getattr(bench, "ready", None)
    return True if ready is None else bool(ready())


class VirtualBench:
    """The virtual digitizer on a pty in this process, with the demo lab in front of it.

    Used where a test injects its own scan source; the workstation runs
    :class:`ProcessBench`.

    Parameters
    ----------
    scene : str, the first placement (default: the three calibration cylinders).
    scan_source : optional callable, see :class:`~reflectlab.core.digitizer.sim.VirtualLab`.
    baud : int, line rate the simulator paces its output to.
    scan_seconds : float, busy time of a fine scan.
    scene_dir : path, optional, a folder of scene files placeable by name.
    """

    def __init__(self, scene: str = "calib_cylinders", scan_source: Optional[Callable] = None, baud: int = 921600,
                 scan_seconds: float = 2.5, scene_dir=None) -> None:
        from ..core.digitizer.sim import DigitizerSimulator, PtyTransport, VirtualLab

        self.lab = VirtualLab(scan_source=scan_source, scene=scene, scene_dir=scene_dir)
        self.sim = DigitizerSimulator(PtyTransport(), self.lab, baud=baud, fine_scan_s=scan_seconds,
                                      fast_scan_s=min(0.5, scan_seconds))
        self.sim.start()
        self.baud = baud

    @property
    def address(self) -> str:
        return self.sim.address

    @property
    def placement(self) -> str:
        return self.lab.scene or ""

    def control(self, command: str) -> str:
        """One lab-control command (``place SCENE``, ``cylinders``, ``plate K``, ``object NAME``, ...)."""
        return self.sim.control(command)

    def stop(self) -> None:
        self.sim.stop()


def kind_of_placement(placement: str) -> str:
    """The scan kind a placement of the virtual lab gives."""
    if placement.startswith("calib_cylinders"):
        return "cylinders"
    if placement.startswith("plate_"):
        return "plate"
    if placement.startswith(CHART_SCENE):
        return "chart"
    return "object"


class DeviceController(QObject):
    """The digitizer behind the panel, of any backend; all its I/O runs in worker tasks.

    Whole procedures are the acquire pipeline's (:mod:`reflectlab.core.pipelines.acquire`): a new scan,
    or, after a lost link, the rest of the cut-off one.  The serial backend's driver announces its
    states; for other backends the controller announces them around its tasks.

    Signals: ``stateChanged(str state, str detail)``, ``identityChanged(str)``,
    ``settingsChanged(dict)``, ``specsChanged(object specs)`` (the connected digitizer's settings),
    ``scanProgress(float, str)``, ``scanned(object scan)``, ``failed(str)``, ``busyChanged(bool)``,
    ``bracketTaken(str)`` (before ``scanned`` of a bracket's merge: its exposures in words).
    """

    stateChanged = Signal(str, str)
    identityChanged = Signal(str)
    settingsChanged = Signal(dict)
    specsChanged = Signal(object)
    scanProgress = Signal(float, str)
    scanned = Signal(object)
    failed = Signal(str)
    busyChanged = Signal(bool)
    bracketTaken = Signal(str)
    _driverState = Signal(str, str)

    def __init__(self, tasks: TaskManager, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.tasks = tasks
        self.digitizer: Optional[Digitizer] = None
        #: the backend and address of the last connect
        self.backend = "serial"
        self.url = ""
        self.state = "disconnected"
        #: The connected digitizer's identity (model, serial_number, firmware, ...), or None.
        self.identity: Optional[dict] = None
        self._interrupted = False  # the last scan was cut off by a lost link
        self.busy = False
        self._task = None
        # the driver calls its listeners on the worker thread: hop to the GUI thread
        self._driverState.connect(self._on_driver_state, Qt.QueuedConnection)

    def _on_driver_state(self, state: str, detail: str) -> None:
        self.state = state
        self.stateChanged.emit(state, detail)

    def _listener(self, state, detail: str) -> None:
        self._driverState.emit(state.value, detail)

    def _announce(self, state: str, detail: str = "") -> None:
        """A state change of a backend without its own announcements (the serial driver has them)."""
        if not isinstance(self.digitizer, SerialDigitizer):
            self._on_driver_state(state, detail)

    def _run(self, name: str, fn, on_success=None) -> bool:
        if self.busy:
            self.failed.emit(f"the digitizer is busy ({self._task.name if self._task else 'working'}); "
                             "wait or cancel")
            return False
        self.busy = True
        self.busyChanged.emit(True)

        def done():
            self.busy = False
            self._task = None
            self.busyChanged.emit(False)

        self._task = self.tasks.run(name, fn, on_success=on_success, on_error=self._on_failed(name),
                                    on_cancel=lambda: self._cancelled(name), on_done=done,
                                    on_progress=self.scanProgress.emit if name == "scan" else None)
        return True

    def _on_failed(self, name: str):
        def failed(message: str) -> None:
            self._announce("error" if self.connected else "disconnected", message)
            self.failed.emit(message)
        return failed

    def _cancelled(self, name: str) -> None:
        self._announce("idle" if self.connected else "disconnected", f"{name} cancelled")
        self.failed.emit(f"{name} cancelled")

    @property
    def connected(self) -> bool:
        return self.digitizer is not None and self.digitizer.connected

    @property
    def driver(self) -> Optional[Digitizer]:
        """The digitizer (its old name here; ``None`` before the first connect)."""
        return self.digitizer

    def connect_to(self, url: str, baudrate: int = 921600, expect_serial: Optional[str] = None,
                   on_mismatch: Optional[Callable[[str], None]] = None, backend: str = "serial") -> bool:
        """Connect to ``url`` of ``backend`` in a worker (a connect still under way is cancelled: the new
        choice wins).

        With ``expect_serial`` the device is used only if it identifies with that serial number;
        otherwise it is closed again and ``on_mismatch(message)`` is called (on the GUI thread).
        """
        if self.busy and self._task is not None and self._task.name == "connect":
            # The user chose another port while the last one was still being tried (a port that
            # does not answer takes its retries): drop that attempt and connect to the new choice.
            old, task = self.digitizer, self._task
            task.cancel()
            if old is not None:
                old.close()
            task.done.connect(lambda: self.connect_to(url, baudrate, expect_serial, on_mismatch, backend))
            return True
        if self.busy:
            self.failed.emit(f"the digitizer is busy ({self._task.name if self._task else 'working'}); "
                             "wait or cancel, then connect")
            return False
        if self.digitizer is not None:
            self.digitizer.close()
        options = {"baudrate": baudrate, "listener": self._listener} if backend == "serial" else {}
        try:
            digitizer = open_digitizer(backend, url, **options)
        except ReflectLabError as exc:
            self.failed.emit(str(exc))
            return False
        self.digitizer, self.backend, self.url = digitizer, backend, url
        self._interrupted = False
        self._announce("connecting", url)

        def work(ctx):
            ident = digitizer.connect()
            if expect_serial is not None and ident.serial_number != expect_serial:
                digitizer.close()
                return ident, None, None
            return ident, digitizer.get_settings(), list(digitizer.setting_specs())

        def ok(result):
            ident, settings, specs = result
            if settings is None:
                message = (f"{url} answered as {ident.model} serial {ident.serial_number}, not the remembered "
                           f"digitizer (serial {expect_serial}); it was not used")
                self.identity = None
                self.identityChanged.emit("")
                self._announce("disconnected", "not the remembered digitizer")
                if on_mismatch is not None:
                    on_mismatch(message)
                return
            self._connected(ident, settings, specs)

        started = self._run("connect", work, ok)
        if started and expect_serial is not None and on_mismatch is not None and self._task is not None:
            self._task.failed.connect(lambda m: on_mismatch(f"{url} did not answer as the remembered digitizer "
                                                            f"(serial {expect_serial}): {m}"))
        return started

    def _connected(self, ident: DeviceIdentity, settings: dict, specs) -> None:
        self.identity = ident.to_dict()
        self.identityChanged.emit(ident.text())
        if specs is not None:
            self.specsChanged.emit(specs)
        self.settingsChanged.emit(settings)
        self._announce("idle", "connected")

    def disconnect_device(self) -> None:
        if self.busy and self._task is not None:
            self._task.cancel()
            return
        if self.digitizer is not None:
            self.digitizer.close()
        self._announce("disconnected", "closed")
        self.identity = None
        self.identityChanged.emit("")

    def reconnect(self) -> bool:
        if self.digitizer is None:
            self.failed.emit("connect to a digitizer first")
            return False
        digitizer = self.digitizer

        def work(ctx):
            ident = digitizer.reconnect(cancel=ctx.cancel)
            return ident, digitizer.get_settings(), None

        return self._run("reconnect", work, lambda r: self._connected(*r))

    def apply_settings(self, settings: dict) -> bool:
        if not self.connected:
            self.failed.emit("the digitizer is not connected: connect first, then apply the settings")
            return False
        digitizer = self.digitizer
        return self._run("settings", lambda ctx: digitizer.set_settings(settings), self.settingsChanged.emit)

    def scan(self, bracket: Optional[int] = None) -> bool:
        """A scan through the acquire pipeline: a new one, or after a lost link the rest of the cut-off one
        (the device may still be scanning it, or hold it ready; a kept partial transfer resumes with only
        the missing bytes; a device that no longer holds it makes a new one).

        ``bracket`` (2..8): a multi-exposure (HDR) scan instead
        (:func:`~reflectlab.core.pipelines.acquire.acquire_bracket`: the exposures planned from the
        first scan's clipping, merged into one float32 linear scan); ``bracketTaken`` then says which
        exposures were taken.  A scan cut off by a lost link is finished as it was taken (one exposure).
        """
        if not self.connected:
            self.failed.emit("the digitizer is not connected: press Connect (or check the cable and the port)")
            return False
        digitizer = self.digitizer
        interrupted = self._interrupted and digitizer.can_resume

        def work(ctx):
            if interrupted:
                return resume_scan(digitizer, or_new_scan=True, progress=ctx.progress, cancel=ctx.cancel)
            if bracket is not None:
                return acquire_bracket(digitizer, int(bracket), progress=ctx.progress, cancel=ctx.cancel)
            return acquire_scan(digitizer, progress=ctx.progress, cancel=ctx.cancel)

        def got(result):
            self._interrupted = False
            if isinstance(result, tuple):   # a bracket: (merged, scans, plan)
                scan, taken, plan = result
                self.bracketTaken.emit(bracket_words(scan, taken, plan))
            else:
                scan = result
            self._announce("idle", "scan received")
            self.scanned.emit(scan)

        def failed(message):
            # a scan cut off by a lost link is finished by the next Scan
            if not digitizer.connected or self.state in ("error", "disconnected"):
                self._interrupted = True

        ok = self._run("scan", work, got)
        if ok and self._task is not None:
            self._announce("scanning", "")
            self._task.failed.connect(failed)
        return ok

    def cancel(self) -> None:
        if self._task is not None:
            self._task.cancel()

    def close(self) -> None:
        """Close the device (call after the tasks have stopped)."""
        if self.digitizer is not None:
            try:
                self.digitizer.close()
            except ReflectLabError:
                pass


def bracket_words(merged, taken, plan) -> str:
    """What a bracket did, for the log: its exposures, why, and what the merge made of them."""
    hdr = (merged.meta.extra or {}).get("hdr", {}) if isinstance(merged.meta.extra, dict) else {}
    used = hdr.get("channels_used") or []
    clipped = hdr.get("channels_clipped_in_every_exposure", 0)
    exps = ", ".join(f"{float(s.meta.exposure):g}" for s in taken)
    return (f"HDR bracket of {len(taken)} exposures ({exps}): {plan.reason}; merged into one float32 linear "
            f"image" + (f", channels used per exposure {list(used)}" if used else "")
            + f", {clipped} channels clipped in every exposure")


class LabControls(QObject):
    """The virtual lab's hand-made state, shared by the device tab and the calibration wizard.

    ``plate_distance_mm`` is where the white plate goes next (its centre's distance from the lamp);
    ``placement`` what stands in front of the digitizer. Every view shows these and edits them
    through :meth:`set_plate_distance` / :meth:`place`, and follows ``changed``.
    """

    changed = Signal()
    failed = Signal(str)

    def __init__(self, bench=None, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.bench = bench
        self.plate_distance_mm = 570.0
        self.placement = bench.placement if bench is not None else ""

    def set_plate_distance(self, distance_mm: float) -> None:
        d = min(PLATE_RANGE_MM[1], max(PLATE_RANGE_MM[0], round(float(distance_mm), 1)))
        if d != self.plate_distance_mm:
            self.plate_distance_mm = d
            self.changed.emit()

    def eye_distance_mm(self, lamp_distance_mm: Optional[float] = None) -> Optional[float]:
        """The plate centre's distance from the digitizer for a lamp distance (None if impossible)."""
        from ..core.digitizer.sim.placements import plate_centre_mm, _lab_geometry

        try:
            c = plate_centre_mm(self.plate_distance_mm if lamp_distance_mm is None else lamp_distance_mm)
        except ReflectLabError:
            return None
        return float(np.linalg.norm(c - _lab_geometry()[1]))

    def lamp_distance_for_eye_mm(self, eye_distance_mm: float) -> float:
        from ..core.digitizer.sim.placements import plate_lamp_distance_mm

        return plate_lamp_distance_mm(eye_distance_mm)

    def place(self, command: str) -> str:
        """A lab-control command (``cylinders``, ``plate-at D``, ``object NAME``); returns the reply."""
        if self.bench is None:
            return "error no virtual lab: place it by hand"
        reply = self.bench.control(command)
        if reply.startswith("ok"):
            self.placement = self.bench.placement
            self.changed.emit()
        else:
            self.failed.emit(reply[len("error "):] if reply.startswith("error ") else reply)
        return reply

    def place_plate(self, distance_mm: Optional[float] = None) -> str:
        """Put the white plate ``distance_mm`` (default: the current choice) from the lamp."""
        if distance_mm is not None:
            self.set_plate_distance(distance_mm)
        return self.place(f"plate-at {self.plate_distance_mm:g}")


_SETTING_LABELS = {"laser_power": "Laser power (%)", "focus_distance_mm": "Focus distance (mm)",
                   "exposure": "Exposure", "gain": "Gain", "scan_mode": "Scan mode"}
_STATE_WORDS = {"disconnected": "not connected", "connecting": "connecting…", "idle": "ready",
                "scanning": "scanning…", "transferring": "transferring the scan…", "error": "device error"}


def _setting_widget(spec) -> QWidget:
    """The editor of one setting: a list of its choices, or a spin box over its range."""
    if spec.choices:
        w = QComboBox()
        for name, _value in spec.choices:
            w.addItem(name)
        return w
    w = QDoubleSpinBox()
    w.setDecimals(3)
    w.setRange(spec.minimum, spec.maximum)
    w.setValue(spec.default)
    return w


class DevicePanel(QWidget):
    """The device panel (see the module docstring).

    Signals: ``placementChanged(str)`` when a lab action placed something.
    """

    placementChanged = Signal(str)

    def __init__(self, controller: DeviceController, bench: Optional[VirtualBench] = None,
                 default_port: str = "", parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self.controller = controller
        self.bench = bench
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)

        link = QGroupBox("Link")
        form = QFormLayout(link)
        # the digitizer backends: built in (serial, virtual) and installed plug-ins
        self.backend_combo = QComboBox()
        self.backend_combo.setObjectName("backendCombo")
        for name, cls in available_backends().items():
            self.backend_combo.addItem(name, name)
            self.backend_combo.setItemData(self.backend_combo.count() - 1, cls.title, Qt.ToolTipRole)
        form.addRow("Backend", self.backend_combo)
        self.port_combo = QComboBox()
        self.port_combo.setEditable(True)
        self.port_combo.setObjectName("portCombo")
        # an icon button: the port list and its refresh share a row of a narrow dock
        self.refresh_button = QToolButton()
        self.refresh_button.setIcon(self.style().standardIcon(QStyle.SP_BrowserReload))
        self.refresh_button.setToolTip("Refresh the list of ports")
        self.refresh_button.setAccessibleName("Refresh")
        row = QHBoxLayout()
        row.addWidget(self.port_combo, 1)
        row.addWidget(self.refresh_button)
        form.addRow("Port", row)
        self.baud_spin = QSpinBox()
        self.baud_spin.setRange(9600, 12_000_000)
        self.baud_spin.setValue(int(getattr(bench, 'baud', 921600)) if bench is not None else 921600)
        form.addRow("Baud", self.baud_spin)
        buttons = QGridLayout()
        self.connect_button = QPushButton("Connect")
        self.connect_button.setObjectName("connectButton")
        self.disconnect_button = QPushButton("Disconnect")
        self.reconnect_button = QPushButton("Reconnect")
        for k, b in enumerate((self.connect_button, self.disconnect_button, self.reconnect_button)):
            buttons.addWidget(b, k // 2, k % 2)
        form.addRow(buttons)
        self.identity_label = QLabel("—")
        self.identity_label.setWordWrap(True)
        form.addRow("Device", self.identity_label)
        self.state_label = QLabel(_STATE_WORDS["disconnected"])
        self.state_label.setObjectName("deviceState")
        form.addRow("State", self.state_label)
        lay.addWidget(link)

        sett = QGroupBox("Settings")
        sform = QFormLayout(sett)
        self.apply_button = QPushButton("Apply settings")
        sform.addRow(self.apply_button)
        self._settings_form = sform
        self._specs: tuple = ()
        self.setting_widgets = {}
        self._on_specs(SETTINGS)  # the serial protocol's until a device says otherwise
        lay.addWidget(sett)

        scan = QGroupBox("Scan")
        sl = QVBoxLayout(scan)
        self.scan_button = QPushButton("Scan")
        self.scan_button.setObjectName("scanButton")
        # HDR: off, or the most exposures of a bracket (the acquire pipeline plans them from the first scan)
        self.bracket_combo = QComboBox()
        self.bracket_combo.setObjectName("bracketCombo")
        for k in BRACKET_CHOICES:
            self.bracket_combo.addItem("off (one exposure)" if k is None else f"{k} exposures (HDR)", k)
        self.bracket_combo.setToolTip(
            "an exposure bracket: up to K scans at exposures stepped from the first (down while highlights clip, "
            "else up for the dark parts), merged into one linear float image with per-pixel noise")
        # the label over the choice: "5 exposures (HDR)" takes the narrow dock's whole width
        sl.addWidget(QLabel("Bracket"))
        sl.addWidget(self.bracket_combo)
        self.scan_progress = ProgressStrip()
        self.scan_progress.setRange(0, 1000)
        self.scan_status = QLabel("")
        self.cancel_button = QPushButton("Cancel")
        row2 = QHBoxLayout()
        row2.addWidget(self.scan_button, 1)
        row2.addWidget(self.cancel_button)
        sl.addLayout(row2)
        sl.addWidget(self.scan_progress)
        sl.addWidget(self.scan_status)
        lay.addWidget(scan)

        self.error_label = QLabel("")
        self.error_label.setObjectName("deviceError")
        self.error_label.setWordWrap(True)
        self.error_label.setStyleSheet("color: #b00020;")
        lay.addWidget(self.error_label)

        self.lab = LabControls(bench, self)
        self.lab_box = QGroupBox("Virtual lab (simulator only)")
        ll = QFormLayout(self.lab_box)
        self.place_cylinders_button = QPushButton("Place the three cylinders")
        ll.addRow(self.place_cylinders_button)
        self.plate_spin = QDoubleSpinBox()
        self.plate_spin.setObjectName("plateDistanceLamp")
        self.plate_eye_spin = QDoubleSpinBox()
        self.plate_eye_spin.setObjectName("plateDistanceDigitizer")
        for sp in (self.plate_spin, self.plate_eye_spin):
            sp.setDecimals(0)
            sp.setSingleStep(10.0)
            sp.setSuffix(" mm")
            sp.setKeyboardTracking(False)
        self.plate_spin.setRange(*PLATE_RANGE_MM)
        self.plate_eye_spin.setRange(60.0, 2000.0)
        self.plate_spin.setToolTip("the white plate's centre, measured from the lamp (what the wizard proposes)")
        self.plate_eye_spin.setToolTip("the same placement measured from the digitizer, along its optical axis")
        ll.addRow("Plate from the lamp", self.plate_spin)
        ll.addRow("  from the digitizer", self.plate_eye_spin)
        self.place_plate_button = QPushButton("Place white plate")
        ll.addRow(self.place_plate_button)
        self.object_combo = QComboBox()
        self.object_combo.addItems(OBJECT_SCENES)
        self.place_object_button = QPushButton("Place object")
        self.place_chart_button = QPushButton("Place colour chart")
        self.place_chart_button.setObjectName("placeChartButton")
        self.place_chart_button.setToolTip("the ColorChecker (24 patches) facing between the lamp and the digitizer, "
                                           "for the camera calibration")
        ll.addRow(self.place_chart_button)
        ll.addRow("Object", self.object_combo)
        ll.addRow(self.place_object_button)
        self.placement_label = QLabel(bench.placement if bench else "")
        self.placement_label.setObjectName("placementLabel")
        ll.addRow("In front", self.placement_label)
        lay.addWidget(self.lab_box)
        self.lab_box.setVisible(bench is not None)
        lay.addStretch(1)
        # The panel fits the dock's width (a narrow side dock beside the views): a field that does not fit
        # beside its label goes under it, instead of the panel scrolling sideways.
        for f in (form, sform, ll):
            f.setRowWrapPolicy(QFormLayout.WrapLongRows)
        for combo in (self.backend_combo, self.bracket_combo, self.object_combo):
            combo.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
            combo.setMinimumContentsLength(8)
        # Text that changes while a scan streams in must not change the dock's width: a wider
        # dock resizes the 3D view, and every resize is a (software-GL) re-render.
        for label in (self.identity_label, self.state_label, self.scan_status, self.error_label, self.placement_label):
            label.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        self.port_combo.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
        self.port_combo.setMinimumContentsLength(8)
        # a long entry ("/dev/pts/3 — virtual digitizer (built-in)") is elided in a narrow dock: the
        # whole of it is in the tooltip and the open list
        self.port_combo.setProperty("elides", True)
        self.port_combo.currentIndexChanged.connect(self._on_port_shown)
        self.port_combo.view().setMinimumWidth(320)

        self.refresh_ports(default_port or (bench.address if bench is not None and _bench_ready(bench) else ""))
        self.refresh_button.clicked.connect(lambda: self.refresh_ports(self.port_combo.currentText()))
        self.backend_combo.currentIndexChanged.connect(lambda _i: self._on_backend_changed())
        self.connect_button.clicked.connect(self._on_connect)
        self.disconnect_button.clicked.connect(controller.disconnect_device)
        self.reconnect_button.clicked.connect(controller.reconnect)
        self.apply_button.clicked.connect(self._on_apply)
        self.scan_button.clicked.connect(self._on_scan)
        self.cancel_button.clicked.connect(controller.cancel)
        self.place_cylinders_button.clicked.connect(lambda: self.place("cylinders"))
        self.place_plate_button.clicked.connect(lambda: self.place(f"plate-at {self.lab.plate_distance_mm:g}"))
        self.place_object_button.clicked.connect(lambda: self.place(f"object {self.object_combo.currentText()}"))
        self.place_chart_button.clicked.connect(lambda: self.place(f"place {CHART_SCENE}"))
        self.plate_spin.valueChanged.connect(self.lab.set_plate_distance)
        self.plate_eye_spin.valueChanged.connect(
            lambda v: self.lab.set_plate_distance(self.lab.lamp_distance_for_eye_mm(v)))
        self.lab.changed.connect(self._on_lab_changed)
        self.lab.failed.connect(self._on_error)
        if bench is not None:
            self._on_lab_changed()
        controller.stateChanged.connect(self._on_state)
        controller.identityChanged.connect(lambda text: self.identity_label.setText(text or "—"))
        controller.specsChanged.connect(self._on_specs)
        controller.settingsChanged.connect(self._on_settings)
        controller.scanProgress.connect(self._on_progress)
        controller.failed.connect(self._on_error)
        controller.busyChanged.connect(self._on_busy)
        self._on_busy(False)

    # -- ports ----------------------------------------------------------------
    def _on_port_shown(self, _index: int = -1) -> None:
        # the whole entry in the tooltip; the field shows its start (the address), not its end
        self.port_combo.setToolTip(self.port_combo.currentText())
        if self.port_combo.lineEdit() is not None:
            self.port_combo.lineEdit().setCursorPosition(0)

    def current_backend(self) -> str:
        """The chosen backend's name."""
        return str(self.backend_combo.currentData() or "serial")

    def select_backend(self, name: str) -> None:
        i = self.backend_combo.findData(name)
        if i >= 0 and i != self.backend_combo.currentIndex():
            self.backend_combo.setCurrentIndex(i)

    def _on_backend_changed(self) -> None:
        serial = self.current_backend() == "serial"
        self.baud_spin.setEnabled(serial)
        self.refresh_ports()

    def refresh_ports(self, keep: str = "") -> None:
        """Fill the device list of the chosen backend: for serial the virtual digitizer (labelled) first, then
        every port the OS reports, each shown with its description; ``keep`` (an address) stays selected,
        added if it is not listed."""
        self.port_combo.clear()
        backend = self.current_backend()
        bench_ready = backend == "serial" and self.bench is not None and _bench_ready(self.bench)
        if bench_ready:
            self.port_combo.addItem(f"{self.bench.address} — virtual digitizer (built-in)", self.bench.address)
            self.port_combo.setItemData(0, "the built-in virtual digitizer (ReflectLab's simulator, started with "
                                           "the workstation)", Qt.ToolTipRole)
        try:
            devices = list_devices(backend)
        except ReflectLabError as exc:
            devices = []
            self._on_error(str(exc))
        for d in devices:
            if bench_ready and d.address == self.bench.address:
                continue
            self.port_combo.addItem(d.label or d.address, d.address)
            if d.detail:
                self.port_combo.setItemData(self.port_combo.count() - 1, d.detail, Qt.ToolTipRole)
        if keep:
            i = self.port_combo.findData(keep)
            if i < 0:
                self.port_combo.insertItem(0, keep, keep)
                i = 0
            self.port_combo.setCurrentIndex(i)

    def when_bench_ready(self, then: Optional[Callable[[], None]] = None) -> None:
        """Once the virtual digitizer's child serves its port: list it, select it, call ``then``.

        The window is up before the child is (it boots while the GUI imports); this polls it
        from the event loop, never blocking, and says so if it does not start.
        """
        from PySide6.QtCore import QTimer

        bench = self.bench
        if bench is None:
            return
        if _bench_ready(bench):
            self.refresh_ports(bench.address)
            if then is not None:
                then()
            return
        try:
            bench.check_alive()
        except RuntimeError as exc:
            self._on_error(str(exc))
            return
        self.error_label.setText("the virtual digitizer is starting…")
        QTimer.singleShot(50, lambda: self.when_bench_ready(then))

    def current_url(self) -> str:
        """The URL to connect to: the chosen list entry's port, or what the user typed."""
        text = self.port_combo.currentText().strip()
        i = self.port_combo.currentIndex()
        if i >= 0 and text == self.port_combo.itemText(i).strip():
            return str(self.port_combo.itemData(i) or text)
        return text

    def select_url(self, url: str, backend: str = "serial") -> None:
        """Select ``url`` of ``backend`` in the lists (added if it is not there)."""
        self.backend_combo.blockSignals(True)
        self.select_backend(backend)
        self.backend_combo.blockSignals(False)
        self.baud_spin.setEnabled(self.current_backend() == "serial")
        self.refresh_ports(url)

    def is_virtual(self, url: str, backend: str = "serial") -> bool:
        """Whether ``url`` is the built-in virtual digitizer (or any device of the in-process virtual lab)."""
        return backend == "virtual" or (backend == "serial" and self.bench is not None and url == self.bench.address)

    # -- actions --------------------------------------------------------------
    def _on_connect(self) -> None:
        url = self.current_url()
        if not url:
            self._on_error("choose a port (or type a URL such as socket://host:port) first")
            return
        self.error_label.setText("")
        self.controller.connect_to(url, self.baud_spin.value(), backend=self.current_backend())

    def _on_apply(self) -> None:
        values = {}
        for name, w in self.setting_widgets.items():
            values[name] = w.currentText() if isinstance(w, QComboBox) else w.value()
        self.controller.apply_settings(values)

    def _on_specs(self, specs) -> None:
        """The connected digitizer's settings: rebuild the form if they are not the ones shown."""
        specs = tuple(specs)
        if specs == self._specs:
            return
        self._specs = specs
        form = self._settings_form
        while form.rowCount() > 1:  # every setting's row; the Apply button's row is the last
            form.removeRow(0)
        self.setting_widgets = {}
        for row, spec in enumerate(specs):
            w = _setting_widget(spec)
            self.setting_widgets[spec.name] = w
            label = _SETTING_LABELS.get(spec.name, spec.name.replace("_", " ").capitalize()
                                        + (f" ({spec.unit})" if spec.unit else ""))
            form.insertRow(row, label, w)

    def bracket(self) -> Optional[int]:
        """The chosen bracket: the most exposures of an HDR scan, or None (one exposure)."""
        k = self.bracket_combo.currentData()
        return None if k is None else int(k)

    def _on_scan(self) -> None:
        self.error_label.setText("")
        self.scan_progress.setValue(0)
        self.controller.scan(bracket=self.bracket())

    def place(self, command: str) -> str:
        """A lab-control action on the virtual bench; returns its reply."""
        reply = self.lab.place(command)
        if reply.startswith("ok"):
            self.placementChanged.emit(self.lab.placement)
        return reply

    def _on_lab_changed(self) -> None:
        """Show the shared lab state (the wizard may have changed it)."""
        lab = self.lab
        for sp, value in ((self.plate_spin, lab.plate_distance_mm), (self.plate_eye_spin, lab.eye_distance_mm())):
            if value is not None and abs(sp.value() - value) > 0.5:
                sp.blockSignals(True)
                sp.setValue(value)
                sp.blockSignals(False)
        text = lab.placement
        from ..core.digitizer.sim.placements import plate_distances_mm

        try:
            dist = plate_distances_mm(text) if text.startswith("plate") else None
        except ReflectLabError:
            dist = None
        if dist is not None:
            text += f" ({dist[0]:.0f} mm from the lamp, {dist[1]:.0f} mm from the digitizer)"
        self.placement_label.setText(text)

    # -- controller -> view ---------------------------------------------------
    def _on_state(self, state: str, detail: str) -> None:
        words = _STATE_WORDS.get(state, state)
        self.state_label.setText(f"{words} ({detail})" if detail and state in ("error", "scanning") else words)
        if state == "transferring":
            self.scan_status.setText(detail)

    def _on_settings(self, settings: dict) -> None:
        for name, value in settings.items():
            w = self.setting_widgets.get(name)
            if w is None:
                continue
            if isinstance(w, QComboBox):
                spec = next(s for s in self._specs if s.name == name)
                names = [n for n, v in spec.choices if v == int(round(value))]
                if names:
                    w.setCurrentText(names[0])
            else:
                w.setValue(float(value))

    def _on_progress(self, fraction: float, message: str) -> None:
        self.scan_progress.setValue(int(round(1000 * fraction)))
        self.scan_status.setText(message)

    def _on_error(self, message: str) -> None:
        self.error_label.setText(message)

    def _on_busy(self, busy: bool) -> None:
        connected = self.controller.connected
        self.scan_button.setEnabled(not busy)
        self.cancel_button.setEnabled(busy)
        self.connect_button.setEnabled(not busy)
        self.apply_button.setEnabled(not busy)
        self.reconnect_button.setEnabled(not busy)
        self.disconnect_button.setEnabled(busy or connected)
