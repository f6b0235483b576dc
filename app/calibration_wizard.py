"""The guided light calibration: from connecting the digitizer to a saved calibration file.

A :class:`CalibrationWizard` (QWizard) takes a user who has never calibrated
the light through it in one pass:

1. **Digitizer** — connect (the built-in virtual digitizer's port is filled in).
2. **Light position** — a drawing of a good layout of the three cylinders;
   Scan; the cylinders are found and fitted automatically
   (:func:`~reflectlab.core.cylinder_segmentation.segment_cylinders`), their
   fit residuals listed, their highlight streaks detected and the endpoints
   proposed in the 3D view, where the user confirms or re-picks them; Solve
   (:func:`~reflectlab.core.light_position.estimate_light_position`) shows P
   with its uncertainty, the light planes and the rays in 3D.  A layout that
   cannot locate the light is refused with the core's message, which names the
   cylinder and says how to move it.
3. **Light colour** — the white plate at successive distances; after each scan
   the bar shows the distance range from the lamp the lab needs (the working
   range, from the cylinder scan, editable) and what the plate scans cover,
   the text says what is still missing, and once three distances are in, the
   fall-off is fitted (:func:`~reflectlab.core.light_color.fit_attenuation`)
   and plotted live with its residuals.
4. **Summary** — P, kq, kl, kc with their uncertainties, the date, the lamp and
   the digitizer; saved (atomically) to a calibration file that later sessions
   load (Calibrate ▸ Load calibration), with a warning when it is old or the
   digitizer differs.

Every scan goes into the session the moment it arrives (so it is autosaved, and
cancelling the wizard loses nothing); the wizard's state lives on the main
window (:class:`CalibrationState`), so going back keeps what was done and a
wizard opened again resumes where the last one stopped.  Every step can be
redone (scan again, re-pick, remove a plate scan).  The fits run in worker
tasks with progress and Cancel; a digitizer that stops answering mid-step is
reported on the page with a Reconnect button, and the scans made so far stay.
With the virtual digitizer the page's "Place ... (virtual lab)" buttons do
what a person does by hand in the lab, through the simulator's lab-control
channel.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QAbstractItemView, QComboBox, QDoubleSpinBox, QFileDialog, QFormLayout, QGridLayout,
                               QHBoxLayout, QHeaderView, QLabel, QLineEdit, QPushButton, QSpinBox, QSplitter,
                               QTableWidget, QTableWidgetItem, QTextBrowser, QVBoxLayout, QWidget, QWizard,
                               QWizardPage)

from ..core.errors import ReflectLabError
from ..widgets.layout_diagram import CylinderLayoutDiagram
from ..widgets.plots import FalloffPlot
from ..widgets.range_coverage import RangeCoverageBar
from ..widgets.surface_view import SurfaceView
from .device_panel import ProgressStrip
from .workers import mesh_job

PAGE_CONNECT, PAGE_CYLINDERS, PAGE_PLATE, PAGE_SUMMARY = range(4)
ERROR_STYLE = "color: #b00020;"
WARN_STYLE = "color: #9a5b00;"
OK_STYLE = "color: #1b6e20;"


# ---------------------------------------------------------------------------- state
@dataclass
class PlateScan:
    """One white-plate scan of the wizard: its session name and its usable pixels' distances r (mm)."""

    name: str
    scan: object
    r_mm: np.ndarray
    error: str = ""
    r_bins_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    L_bins: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def summary(self) -> tuple:
        if self.r_mm.size == 0:
            return float("nan"), (float("nan"), float("nan")), 0
        return (float(np.median(self.r_mm)), (float(np.percentile(self.r_mm, 1)), float(np.percentile(self.r_mm, 99))),
                int(self.r_mm.size))


@dataclass
class CalibrationState:
    """What the wizard has done so far (kept by the main window; a reopened wizard resumes)."""

    cylinder_scan_name: Optional[str] = None
    cylinder_scan: object = None
    segments: list = field(default_factory=list)
    observations: list = field(default_factory=list)   # CylinderObservation or None, per segment
    problems: Dict[int, str] = field(default_factory=dict)  # segment index -> what is wrong
    picks: Dict[int, list] = field(default_factory=dict)    # segment index -> [[u, v], [u, v]] (the user's)
    region_ids: Dict[int, int] = field(default_factory=dict)  # segment index -> session region id
    mesh: object = None
    light_result: object = None
    light_error: str = ""
    plates: List[PlateScan] = field(default_factory=list)
    plates_light_mm: Optional[np.ndarray] = None  # the P the plates' distances were computed for
    working_range_mm: Optional[tuple] = None
    coverage: object = None
    attenuation: object = None
    attenuation_error: str = ""
    saved_path: Optional[str] = None
    saved_revision: int = -1

    @property
    def light_position_mm(self) -> Optional[np.ndarray]:
        return None if self.light_result is None else np.asarray(self.light_result.position_mm, float)


def plate_scan(name: str, scan, light_position_mm, bin_width_mm: float = 5.0) -> PlateScan:
    """A plate scan's usable pixels: their distances r and the L(r) samples they give before any fit.

    The samples are per ``bin_width_mm`` of r, ``L = sum(I cos a) / sum(cos^2 a)`` (the least-squares L
    of ``I = L cos a`` in the bin, as the attenuation fit bins them), so the plot shows each new
    scan's samples at once.  A scan without usable plate pixels comes back with the reason.
    """
    from ..core.light_color import usable_plate_pixels

    try:
        r, ca, inten = usable_plate_pixels(scan, light_position_mm)[:3]
    except ReflectLabError as exc:
        return PlateScan(name, scan, np.zeros(0), str(exc))
    k = np.floor(r / bin_width_mm).astype(np.int64)
    keys, inv = np.unique(k, return_inverse=True)
    num = np.stack([np.bincount(inv, weights=inten[:, c] * ca, minlength=keys.size) for c in range(3)], 1)
    den = np.bincount(inv, weights=ca * ca, minlength=keys.size)
    rb = np.bincount(inv, weights=r * ca * ca, minlength=keys.size) / den
    return PlateScan(name, scan, np.asarray(r, float), "", rb, num / den[:, None])


def _cylinder_geometry(fit) -> tuple:
    """(centre, axis, radius, length) of a fitted cylinder, for SurfaceView.set_cylinders."""
    ext = (fit.to_dict().get("axial_extent_mm") or [-50.0, 50.0])
    d = np.asarray(fit.axis_direction, float)
    centre = np.asarray(fit.axis_point_mm, float) + d * 0.5 * (ext[0] + ext[1])
    return centre, d, float(fit.radius_mm), float(abs(ext[1] - ext[0])) or 100.0


def _fmt(v, digits: int = 1) -> str:
    return "[" + ", ".join(f"{x:.{digits}f}" for x in np.asarray(v, float).ravel()) + "]"


# ---------------------------------------------------------------------------- pages
class _StepPage(QWizardPage):
    """A wizard page with a message line, a progress strip with Cancel, and tasks."""

    def __init__(self, wizard: "CalibrationWizard", title: str, subtitle: str) -> None:
        super().__init__()
        self.wiz = wizard
        self.setTitle(title)
        self.setSubTitle(subtitle)
        self.task = None
        self.message = QLabel("")
        self.message.setWordWrap(True)
        self.message.setTextInteractionFlags(Qt.TextSelectableByMouse)
        self.message.setObjectName("wizardMessage")
        self.progress = ProgressStrip()
        self.progress.setRange(0, 1000)
        self.progress_label = QLabel("")
        self.cancel_button = QPushButton("Cancel step")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(self.cancel_task)
        self.reconnect_button = QPushButton("Reconnect")
        self.reconnect_button.setVisible(False)
        self.reconnect_button.clicked.connect(self._reconnect)

    def status_row(self) -> QWidget:
        w = QWidget()
        lay = QHBoxLayout(w)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.progress, 1)
        lay.addWidget(self.progress_label, 1)
        lay.addWidget(self.cancel_button)
        lay.addWidget(self.reconnect_button)
        return w

    @property
    def state(self) -> CalibrationState:
        return self.wiz.state

    def say(self, text: str, style: str = "") -> None:
        self.message.setStyleSheet(style)
        self.message.setText(text)

    @property
    def busy(self) -> bool:
        return self.task is not None or self.wiz.device.busy

    def run(self, name: str, fn, on_success) -> bool:
        if self.task is not None:
            self.say(f"wait for the {self.task.name} to finish (or press Cancel step)", WARN_STYLE)
            return False

        holder: dict = {}

        def done():
            if self.task is not holder.get("task"):
                return  # already finished (its result started the next task)
            self.task = None
            self.cancel_button.setEnabled(False)
            self.progress_label.setText("")
            self.progress.setValue(0)
            self.completeChanged.emit()

        def succeeded(result):
            done()  # this task is over: its result may start the next one
            on_success(result)

        def failed(message: str):
            self.say(f"{name}: {message}", ERROR_STYLE)

        def cancelled():
            self.say(f"{name} cancelled: nothing already scanned was lost", WARN_STYLE)

        try:
            self.task = holder["task"] = self.wiz.tasks.run(
                f"calibration: {name}", fn, on_success=succeeded, on_error=failed, on_cancel=cancelled,
                on_done=done, on_progress=self._on_progress)
        except ReflectLabError as exc:
            self.say(str(exc), ERROR_STYLE)
            return False
        self.cancel_button.setEnabled(True)
        self.progress.setValue(0)
        self.completeChanged.emit()
        return True

    def _on_progress(self, fraction: float, message: str) -> None:
        self.progress.setValue(int(round(1000 * fraction)))
        self.progress_label.setText(message)

    def cancel_task(self) -> None:
        if self.task is not None:
            self.task.cancel()
        elif self.wiz.device.busy:
            self.wiz.device.cancel()

    def scan(self) -> None:
        """Ask the digitizer for a scan; its result arrives in :meth:`accept_scan`."""
        dev = self.wiz.device
        if not dev.connected:
            self.say("the digitizer is not connected: go back to the first page and connect it "
                     "(or press Reconnect)", ERROR_STYLE)
            self.reconnect_button.setVisible(dev.driver is not None)
            return
        if self.task is not None:
            self.say(f"wait for the {self.task.name} to finish first", WARN_STYLE)
            return
        self.wiz.expect_scan(self)
        if dev.scan():
            self.say("scanning…")
            self.cancel_button.setEnabled(True)
            self.completeChanged.emit()

    def device_failed(self, message: str) -> None:
        """The digitizer reported a failure (a lost link, a refused command, a cancelled scan)."""
        self.cancel_button.setEnabled(self.task is not None)
        lost = not self.wiz.device.connected or self.wiz.device.state in ("error", "disconnected")
        kept = self.kept_text()
        if lost:
            self.say(f"the digitizer stopped answering ({message}). {kept} Check the cable and the power, "
                     "then press Reconnect and scan again.", ERROR_STYLE)
            self.reconnect_button.setVisible(True)
        else:
            self.say(f"{message}. {kept}", WARN_STYLE)
        self.completeChanged.emit()

    def kept_text(self) -> str:
        return "Nothing already scanned was lost."

    def _reconnect(self) -> None:
        if self.wiz.device.reconnect():
            self.say("reconnecting…")

    def device_ready(self) -> None:
        if self.reconnect_button.isVisible() and self.wiz.device.connected:
            self.reconnect_button.setVisible(False)
            self.say("reconnected: scan again", OK_STYLE)
        self.completeChanged.emit()

    def place(self, command: str) -> None:
        reply = self.wiz.place(command)
        if reply.startswith("ok"):
            self.say(f"virtual lab: {reply[3:]}; now press Scan")
        else:
            self.say(f"virtual lab: {reply}", ERROR_STYLE)


class ConnectPage(_StepPage):
    """Step 1: connect the digitizer."""

    def __init__(self, wizard: "CalibrationWizard") -> None:
        super().__init__(wizard, "1 · Connect the digitizer",
                         "The calibration scans three cylinders and a white plate; the digitizer must be "
                         "connected first.")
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


class CylinderPage(_StepPage):
    """Step 2: the light position from three cylinders."""

    COLUMNS = ("cylinder", "radius (mm)", "fit RMS (mm)", "points", "streak samples", "endpoints", "status")

    def __init__(self, wizard: "CalibrationWizard") -> None:
        super().__init__(wizard, "2 · Light position: three cylinders",
                         "The light is where the highlight streaks of three cylinders point to (METHOD §3).")
        outer = QHBoxLayout(self)
        split = QSplitter(Qt.Horizontal)
        outer.addWidget(split)
        left = QWidget()
        lay = QVBoxLayout(left)
        lay.setContentsMargins(0, 0, 0, 0)
        text = QLabel(
            "<ol style='margin-left:-20px'>"
            "<li>Place three glossy cylinders in front of the digitizer, about as far away as the objects you "
            "will measure: one upright, two tilted about 20° either way, spread sideways and in depth (not in "
            "one line), each showing its highlight streak to the digitizer.</li>"
            "<li>Press <b>Scan</b>: the cylinders are found and fitted, their streaks detected and the endpoints "
            "proposed (spheres in the 3D view).</li>"
            "<li>Check the endpoints. To re-pick one cylinder's, select its row, press <b>Re-pick</b> and click "
            "the two ends of its streak in the 3D view.</li>"
            "<li>Press <b>Solve</b>.</li></ol>")
        text.setWordWrap(True)
        lay.addWidget(text)
        self.diagram = CylinderLayoutDiagram()
        lay.addWidget(self.diagram)
        row = QHBoxLayout()
        self.place_button = QPushButton("Place cylinders (virtual lab)")
        self.place_button.setVisible(wizard.bench is not None)
        self.scan_button = QPushButton("Scan cylinders")
        self.scan_button.setObjectName("wizardScanCylinders")
        row.addWidget(self.place_button)
        row.addWidget(self.scan_button)
        lay.addLayout(row)
        self.table = QTableWidget(0, len(self.COLUMNS))
        self.table.setHorizontalHeaderLabels(self.COLUMNS)
        self.table.setSelectionBehavior(QAbstractItemView.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SingleSelection)
        self.table.setEditTriggers(QAbstractItemView.NoEditTriggers)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeToContents)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.verticalHeader().setVisible(False)
        self.table.setMinimumHeight(110)
        lay.addWidget(self.table)
        row2 = QHBoxLayout()
        self.repick_button = QPushButton("Re-pick endpoints")
        self.detected_button = QPushButton("Use detected endpoints")
        self.method_combo = QComboBox()
        self.method_combo.addItems(["streak", "paper"])
        self.method_combo.setToolTip("streak: all of each streak (default); paper: the three-plane construction "
                                     "from the endpoints (METHOD §3)")
        self.solve_button = QPushButton("Solve")
        self.solve_button.setObjectName("wizardSolve")
        for w in (self.repick_button, self.detected_button, QLabel("method"), self.method_combo, self.solve_button):
            row2.addWidget(w)
        lay.addLayout(row2)
        self.result_label = QLabel("")
        self.result_label.setWordWrap(True)
        self.result_label.setTextInteractionFlags(Qt.TextSelectableByMouse)
        self.result_label.setObjectName("wizardLightResult")
        lay.addWidget(self.result_label)
        lay.addWidget(self.message)
        lay.addWidget(self.status_row())
        split.addWidget(left)
        self.view = SurfaceView()
        self.view.setMinimumWidth(360)
        split.addWidget(self.view)
        split.setSizes([520, 480])
        self._pending: list = []
        self._picking: Optional[int] = None

        self.place_button.clicked.connect(lambda: self.place("cylinders"))
        self.scan_button.clicked.connect(self.scan)
        self.repick_button.clicked.connect(self.start_repick)
        self.detected_button.clicked.connect(self.use_detected)
        self.solve_button.clicked.connect(self.solve)
        self.view.pointPicked.connect(self._on_pick)
        self.table.itemSelectionChanged.connect(self._update_buttons)

    # -- the page's life ------------------------------------------------------
    def initializePage(self) -> None:  # noqa: N802 (QWizardPage API)
        self._show_state()

    def cleanupPage(self) -> None:  # noqa: N802 -- going back keeps everything
        pass

    def isComplete(self) -> bool:  # noqa: N802
        return self.state.light_result is not None and self.task is None and not self.wiz.device.busy

    def kept_text(self) -> str:
        n = 1 if self.state.cylinder_scan is not None else 0
        return f"The scans made so far are kept ({n} cylinder scan in the session)." if n else \
            "Nothing already scanned was lost."

    # -- scan and detection ----------------------------------------------------
    def accept_scan(self, scan) -> None:
        wiz = self.wiz
        name = wiz.session.add_scan(scan, "cylinders", wiz.placement())
        st = self.state
        st.cylinder_scan_name, st.cylinder_scan = name, scan
        st.segments, st.observations, st.problems, st.picks, st.region_ids = [], [], {}, {}, {}
        st.light_result, st.light_error, st.mesh = None, "", None
        self._show_state()
        self.find_cylinders()

    def find_cylinders(self) -> None:
        scan = self.state.cylinder_scan
        if scan is None:
            return

        def work(ctx):
            from ..core.cylinder_segmentation import segment_cylinders
            from ..core.light_position import observe_cylinders
            from ..core.progress import sub_progress

            mesh = mesh_job(scan)
            segments = segment_cylinders(scan, progress=sub_progress(ctx.progress, 0.0, 0.3), cancel=ctx.cancel)
            problems = {}
            obs = observe_cylinders(scan, [s.mask for s in segments], names=[s.name for s in segments],
                                    on_error=lambda i, exc: problems.__setitem__(i, str(exc)),
                                    progress=sub_progress(ctx.progress, 0.3, 1.0), cancel=ctx.cancel)
            return mesh, segments, obs, problems

        def done(result):
            mesh, segments, obs, problems = result
            st = self.state
            if scan is not st.cylinder_scan:
                return  # a newer scan arrived meanwhile
            st.mesh, st.segments, st.observations, st.problems = mesh, segments, obs, problems
            session = self.wiz.session
            for i, seg in enumerate(segments):
                region = session.add_region(st.cylinder_scan_name, "cylinder", seg.name, seg.mask)
                st.region_ids[i] = region.id
            self._show_state(new_mesh=True)
            if problems:
                listed = "; ".join(problems[i] for i in sorted(problems))
                usable = len(segments) - len(problems)
                more = ("" if usable >= 3 else " The light position needs three cylinders with a streak: fix the "
                        "layout and scan again.")
                self.say(f"{listed}.{more}", ERROR_STYLE if usable < 3 else WARN_STYLE)
            else:
                skipped = list(getattr(segments, "skipped", []))
                other = (f" ({len(skipped)} other surface{'s' if len(skipped) != 1 else ''} left out: "
                         + "; ".join(f"{sk.pixel_count} px at u {sk.centroid_uv[0]:.0f}, v {sk.centroid_uv[1]:.0f}: "
                                     f"{sk.reason}" for sk in skipped[:3]) + ")") if skipped else ""
                self.say(f"found {len(segments)} cylinders, each with a highlight streak{other}; check the proposed "
                         "endpoints (re-pick any that are off), then press Solve", OK_STYLE)

        self.run("finding the cylinders", work, done)

    # -- endpoints ----------------------------------------------------------------
    def _selected(self) -> Optional[int]:
        rows = self.table.selectionModel().selectedRows() if self.table.selectionModel() else []
        return rows[0].row() if rows else None

    def start_repick(self) -> None:
        i = self._selected()
        st = self.state
        if i is None or i >= len(st.segments):
            self.say("select a cylinder's row first, then press Re-pick", WARN_STYLE)
            return
        self._picking, self._pending = i, []
        self.view.set_tool("pick")
        self.say(f"click the two ends of {st.segments[i].name}'s highlight streak in the 3D view")

    def _on_pick(self, v: int, u: int, xyz) -> None:
        i = self._picking
        if i is None:
            return
        st = self.state
        if not st.segments[i].mask[int(v), int(u)]:
            self.say(f"that point is not on {st.segments[i].name}: click on its streak", WARN_STYLE)
            return
        self._pending.append(([float(u), float(v)], np.asarray(xyz, float)))
        if len(self._pending) < 2:
            self.say(f"first end of {st.segments[i].name} picked; click the other end")
            self._show_markers()
            return
        st.picks[i] = [p for p, _ in self._pending]
        self._picked_mm = getattr(self, "_picked_mm", {})
        self._picked_mm[i] = np.array([x for _, x in self._pending])
        self._picking, self._pending = None, []
        self.view.set_tool("none")
        if i in st.region_ids and st.region_ids[i] in self.wiz.session.regions:
            self.wiz.session.set_endpoints(st.region_ids[i], st.picks[i])
        st.light_result = None
        self.say(f"{st.segments[i].name}: endpoints picked by you; press Solve", OK_STYLE)
        self._show_state()

    def use_detected(self) -> None:
        i = self._selected()
        st = self.state
        if i is None or i not in st.picks:
            self.say("select a cylinder whose endpoints you re-picked", WARN_STYLE)
            return
        st.picks.pop(i)
        getattr(self, "_picked_mm", {}).pop(i, None)
        if i in st.region_ids and st.region_ids[i] in self.wiz.session.regions:
            self.wiz.session.set_endpoints(st.region_ids[i], [])
        st.light_result = None
        self._show_state()

    # -- solve --------------------------------------------------------------------
    def solve(self) -> None:
        st = self.state
        if st.cylinder_scan is None or not st.segments:
            self.say("scan the cylinders first", WARN_STYLE)
            return
        good = [i for i in range(len(st.segments)) if i not in st.problems]
        if len(good) < 3:
            self.say("the light position needs three cylinders with a highlight streak; "
                     + "; ".join(st.problems.values()), ERROR_STYLE)
            return
        scan = st.cylinder_scan
        masks = [st.segments[i].mask for i in good]
        names = [st.segments[i].name for i in good]
        picks = [st.picks.get(i) for i in good]
        method = self.method_combo.currentText()

        def work(ctx):
            from ..core.light_position import estimate_light_position

            return estimate_light_position(scan, masks, picks, method=method, names=names, progress=ctx.progress,
                                           cancel=ctx.cancel)

        def done(res):
            if scan is not st.cylinder_scan:
                return
            st.light_result, st.light_error = res, ""
            self.wiz.session.set_light(res.to_light(), light_position=res.to_dict())
            self.wiz.session.attenuation_fit = None
            self._show_state()
            self.view.reset_camera(extra_points_mm=[res.position_mm])   # the light in view, with the planes
            skipped = [st.segments[i].name for i in st.problems]
            note = f" ({', '.join(skipped)} left out: no streak)" if skipped else ""
            self.say(f"light position solved from {len(masks)} cylinders{note}: press Next for the light colour",
                     OK_STYLE)

        if self.run("solving for the light position", work, done):
            st.light_error = ""

    # -- views ----------------------------------------------------------------------
    def _show_markers(self) -> None:
        st = self.state
        pts = []
        for i, ob in enumerate(st.observations):
            if i in getattr(self, "_picked_mm", {}):
                pts.extend(self._picked_mm[i])
            elif ob is not None and (self._picking != i):
                pts.extend(np.asarray(ob.endpoints.points_mm, float))
        pts.extend(x for _, x in self._pending)
        self.view.set_markers(np.asarray(pts, float).reshape(-1, 3))

    def _show_state(self, new_mesh: bool = False) -> None:
        st = self.state
        self.table.setRowCount(len(st.segments))
        for i, seg in enumerate(st.segments):
            ob = st.observations[i] if i < len(st.observations) else None
            fit = ob.fit if ob is not None else seg.fit
            streak = ob.streak if ob is not None else None
            if i in st.picks:
                ends = "picked by you"
            elif ob is not None:
                ends = "detected"
            else:
                ends = "—"
            status = st.problems.get(i, "ok")
            cells = (seg.name, f"{fit.radius_mm:.2f}", f"{fit.rms_residual_mm:.3f}", str(int(fit.point_count)),
                     str(int(streak.sample_count)) if streak is not None else "0", ends, status)
            for c, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if c == len(cells) - 1:
                    item.setToolTip(text)
                    if i in st.problems:
                        item.setForeground(Qt.red)
                self.table.setItem(i, c, item)
        if new_mesh and st.mesh is not None:
            self.view.set_mesh(*st.mesh)
        elif st.mesh is None and self.view.has_mesh():
            self.view.clear()
        if self.view.has_mesh():
            fits = [(ob.fit if ob is not None else seg.fit) for ob, seg in zip(st.observations, st.segments)]
            self.view.set_cylinders([_cylinder_geometry(f) for f in fits])
            self._show_markers()
            res = st.light_result
            if res is not None:
                P = np.asarray(res.position_mm, float)
                rays, planes = [], []
                for c in res.cylinders:
                    for p in np.asarray(c.observation.endpoints.points_mm, float):
                        rays.append((P, p))
                    planes.append((np.asarray(c.plane.point_mm, float), np.asarray(c.plane.normal, float), P))
                self.view.set_light(P, rays)
                self.view.set_planes(planes)
            else:
                self.view.set_light(None, None)
                self.view.set_planes([])
        res = st.light_result
        if res is not None:
            unc = res.uncertainty_mm
            self.result_label.setText(
                f"<b>P = {_fmt(res.position_mm, 2)} mm</b> ± {_fmt(unc, 2)} mm (1σ) by the {res.method} method; "
                f"{res.sample_count} streak samples ({res.outlier_count} down-weighted), residual RMS "
                f"{res.residual_rms:.2f} ({res.residual_unit}); planes at least {res.min_plane_angle_deg:.1f}° "
                f"apart, condition number {res.condition_number:.1f}")
        else:
            self.result_label.setText("light position: not solved yet")
        self._update_buttons()
        self.completeChanged.emit()

    def _update_buttons(self) -> None:
        st = self.state
        i = self._selected()
        self.repick_button.setEnabled(i is not None)
        self.detected_button.setEnabled(i is not None and i in st.picks)
        self.solve_button.setEnabled(len(st.segments) - len(st.problems) >= 3)


class PlatePage(_StepPage):
    """Step 3: the light's colour and fall-off from the white plate at several distances."""

    COLUMNS = ("scan", "median r (mm)", "r range (mm)", "usable pixels")

    def __init__(self, wizard: "CalibrationWizard") -> None:
        super().__init__(wizard, "3 · Light colour: the white plate at several distances",
                         "The white plate (Rd = 1) gives L(r) = I / cos α at its pixels' distances r from the "
                         "lamp (METHOD §4).")
        grid = QGridLayout(self)
        text = QLabel(
            "Put the white reference plate in front of the digitizer, facing the lamp, and scan it; move it to "
            "the next distance from the lamp and scan again. The bar shows the distances from the lamp this lab "
            "needs (grey: the working range, from the cylinders' distances, widened 20 %; edit it if your objects "
            "sit elsewhere), what each scan covers (green) and what is still missing (red).")
        text.setWordWrap(True)
        grid.addWidget(text, 0, 0, 1, 2)
        rng = QHBoxLayout()
        rng.addWidget(QLabel("working range r"))
        self.lo_spin = QDoubleSpinBox()
        self.hi_spin = QDoubleSpinBox()
        for s in (self.lo_spin, self.hi_spin):
            s.setRange(10.0, 10000.0)
            s.setDecimals(0)
            s.setSingleStep(10.0)
            s.setSuffix(" mm")
            rng.addWidget(s)
        rng.addStretch(1)
        grid.addLayout(rng, 1, 0, 1, 2)
        row = QHBoxLayout()
        self.plate_spin = QSpinBox()
        self.plate_spin.setRange(1, wizard.plate_count())
        self.place_button = QPushButton("Place plate (virtual lab)")
        self.plate_label = QLabel("distance")
        for w in (self.plate_label, self.plate_spin, self.place_button):
            w.setVisible(wizard.bench is not None)
        self.scan_button = QPushButton("Scan plate")
        self.scan_button.setObjectName("wizardScanPlate")
        self.remove_button = QPushButton("Remove selected scan")
        for w in (self.plate_label, self.plate_spin, self.place_button, self.scan_button, self.remove_button):
            row.addWidget(w)
        row.addStretch(1)
        grid.addLayout(row, 2, 0, 1, 2)
        self.coverage_bar = RangeCoverageBar()
        grid.addWidget(self.coverage_bar, 3, 0, 1, 2)
        self.advice = QLabel("")
        self.advice.setWordWrap(True)
        self.advice.setObjectName("wizardCoverageAdvice")
        grid.addWidget(self.advice, 4, 0, 1, 2)
        self.table = QTableWidget(0, len(self.COLUMNS))
        self.table.setHorizontalHeaderLabels(self.COLUMNS)
        self.table.setSelectionBehavior(QAbstractItemView.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SingleSelection)
        self.table.setEditTriggers(QAbstractItemView.NoEditTriggers)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.Stretch)
        self.table.verticalHeader().setVisible(False)
        grid.addWidget(self.table, 5, 0)
        self.plot = FalloffPlot()
        self.plot.setMinimumHeight(200)
        grid.addWidget(self.plot, 5, 1)
        self.fit_label = QLabel("")
        self.fit_label.setWordWrap(True)
        self.fit_label.setTextInteractionFlags(Qt.TextSelectableByMouse)
        self.fit_label.setObjectName("wizardFitResult")
        grid.addWidget(self.fit_label, 6, 0, 1, 2)
        grid.addWidget(self.message, 7, 0, 1, 2)
        grid.addWidget(self.status_row(), 8, 0, 1, 2)
        grid.setColumnStretch(0, 2)
        grid.setColumnStretch(1, 3)

        self.place_button.clicked.connect(lambda: self.place(f"plate {self.plate_spin.value()}"))
        self.scan_button.clicked.connect(self.scan)
        self.remove_button.clicked.connect(self.remove_selected)
        self.lo_spin.editingFinished.connect(self._range_edited)
        self.hi_spin.editingFinished.connect(self._range_edited)

    def initializePage(self) -> None:  # noqa: N802
        st = self.state
        P = st.light_position_mm
        if st.working_range_mm is None and P is not None and st.cylinder_scan is not None:
            from ..core.calibration import working_range_mm

            masks = [s.mask for s in st.segments] or None
            st.working_range_mm = tuple(float(x) for x in working_range_mm(st.cylinder_scan, P, masks))
        if st.working_range_mm is not None:
            for s, x in zip((self.lo_spin, self.hi_spin), st.working_range_mm):
                s.blockSignals(True)
                s.setValue(x)
                s.blockSignals(False)
        if P is not None and st.plates and (st.plates_light_mm is None or not np.allclose(P, st.plates_light_mm)):
            # the light moved (solved again): the plates' distances and the fit follow it
            self.recompute_all()
        elif st.coverage is None and st.working_range_mm is not None:
            self.refit()   # no plate yet: the whole range is missing, and the text says where to start
        else:
            self._show_state()

    def cleanupPage(self) -> None:  # noqa: N802
        pass

    def isComplete(self) -> bool:  # noqa: N802
        st = self.state
        return (st.coverage is not None and st.coverage.complete and st.attenuation is not None
                and self.task is None and not self.wiz.device.busy)

    def kept_text(self) -> str:
        n = len(self.state.plates)
        return f"The scans made so far are kept ({n} plate scan{'s' if n != 1 else ''})." if n else \
            "Nothing already scanned was lost."

    # -- scans ----------------------------------------------------------------------
    def accept_scan(self, scan) -> None:
        wiz = self.wiz
        name = wiz.session.add_scan(scan, "plate", wiz.placement())
        P = self.state.light_position_mm
        if P is None:
            self.say("solve the light position first (Back)", ERROR_STYLE)
            return

        def work(ctx):
            return plate_scan(name, scan, P)   # a scan without usable plate pixels is listed with why

        def done(plate):
            self.state.plates.append(plate)
            self.state.plates_light_mm = P
            if plate.error:
                self.say(f"{plate.name}: {plate.error}", ERROR_STYLE)
            else:
                med, (a, b), n = plate.summary()
                self.say(f"{plate.name}: {n} usable plate pixels at r = {a:.0f}–{b:.0f} mm from the lamp "
                         f"(median {med:.0f} mm)")
            self.refit()

        self.run("measuring the plate's distances", work, done)

    def remove_selected(self) -> None:
        rows = self.table.selectionModel().selectedRows()
        if not rows:
            self.say("select a plate scan's row first", WARN_STYLE)
            return
        plate = self.state.plates.pop(rows[0].row())
        self.say(f"{plate.name} left out of the calibration (it stays in the session)")
        self.refit()

    def recompute_all(self) -> None:
        st = self.state
        P = st.light_position_mm
        plates = list(st.plates)

        def work(ctx):
            return [plate_scan(p.name, p.scan, P) for p in plates]

        def done(out):
            st.plates, st.plates_light_mm = out, P
            self.refit()

        self.run("measuring the plates' distances", work, done)

    def _range_edited(self) -> None:
        lo, hi = self.lo_spin.value(), self.hi_spin.value()
        if hi <= lo * 1.05:
            self.say("the working range's upper end must be above its lower end", ERROR_STYLE)
            return
        self.state.working_range_mm = (lo, hi)
        self.refit()

    def refit(self) -> None:
        """Update the coverage, and fit the fall-off when the scans allow it."""
        from ..core.calibration import plate_coverage

        st = self.state
        usable = [p for p in st.plates if p.r_mm.size]
        st.attenuation, st.attenuation_error = None, ""
        if st.working_range_mm is not None:
            st.coverage = plate_coverage([p.r_mm for p in usable], st.working_range_mm)
        self._show_state()
        if len(usable) < 1:
            return
        if st.coverage is not None and len(st.coverage.distinct_distances_mm) < 3:
            self.fit_label.setText("fall-off: needs three or more distinct distances from the lamp")
            return
        scans = [p.scan for p in usable]
        P = st.light_position_mm

        def work(ctx):
            from ..core.light_color import fit_attenuation

            return fit_attenuation(scans, P, progress=ctx.progress, cancel=ctx.cancel)

        def done(fit):
            if [id(p.scan) for p in st.plates if p.r_mm.size] != [id(x) for x in scans]:
                return  # the scan list changed meanwhile; the newer refit decides
            st.attenuation = fit
            light = self.wiz.session.light
            if light is not None:
                doc = fit.to_dict()
                new = replace(light, attenuation=fit.attenuation, document=dict(light.document))
                new.document["attenuation"] = doc
                shown = dict(doc)
                shown["r_bins_mm"] = np.asarray(fit.r_bins_mm).tolist()
                shown["L_bins"] = np.asarray(fit.L_bins).tolist()
                self.wiz.session.set_light(new, attenuation_fit=shown)
            self._show_state()
            if st.coverage is not None and st.coverage.complete:
                self.say("the working range is covered and the fall-off fitted: press Next", OK_STYLE)

        def failed(message):
            st.attenuation_error = message
            self._show_state()

        if self.run("fitting the fall-off", work, done):
            self.task.failed.connect(failed)

    def _show_state(self) -> None:
        st = self.state
        self.table.setRowCount(len(st.plates))
        for i, p in enumerate(st.plates):
            med, (a, b), n = p.summary()
            cells = (p.name, f"{med:.0f}" if n else "—", f"{a:.0f}–{b:.0f}" if n else "—",
                     str(n) if n else "none: " + p.error)
            for c, text in enumerate(cells):
                item = QTableWidgetItem(text)
                item.setToolTip(text)
                self.table.setItem(i, c, item)
        ranges = [p.summary()[1] for p in st.plates if p.r_mm.size]
        cov = st.coverage
        self.coverage_bar.set_data(st.working_range_mm, ranges, cov.missing if cov is not None else [])
        if cov is not None:
            self.advice.setStyleSheet(OK_STYLE if cov.complete else WARN_STYLE)
            self.advice.setText(cov.advice)
        elif st.working_range_mm is None:
            self.advice.setText("solve the light position first (Back): the distances are measured from the lamp")
        fit = st.attenuation
        if fit is not None:
            att = fit.attenuation
            unc = fit.uncertainty
            rows = "".join(
                f"<tr><td>{ch}</td><td>{att.kq[c]:.3e} ± {unc[c, 0]:.1e}</td><td>{att.kl[c]:.3e} ± {unc[c, 1]:.1e}"
                f"</td><td>{att.kc[c]:.4f} ± {unc[c, 2]:.4f}</td><td>{100 * fit.residual_rms_relative[c]:.2f} %</td>"
                f"<td>{100 * fit.L_relative_uncertainty_max[c]:.2f} %</td></tr>"
                for c, ch in enumerate("RGB"))
            self.fit_label.setText(
                "<table cellspacing=4><tr><th></th><th>kq (1/mm²)</th><th>kl (1/mm)</th><th>kc</th>"
                f"<th>residual RMS</th><th>max σ(L)/L</th></tr>{rows}</table>"
                f"{fit.used} pixels in {fit.bins} bins over r = {fit.range_mm[0]:.0f}–{fit.range_mm[1]:.0f} mm")
            self.plot.set_data(np.asarray(fit.r_bins_mm, float), np.asarray(fit.L_bins, float), att)
        else:
            if st.attenuation_error:
                self.fit_label.setText(f"<span style='{ERROR_STYLE}'>fall-off not fitted: "
                                       f"{st.attenuation_error}</span>")
            elif not st.plates:
                self.fit_label.setText("fall-off: no plate scans yet")
            samples = [p for p in st.plates if p.r_bins_mm.size]
            if samples:   # the samples so far, before the fit can be made
                self.plot.set_data(np.concatenate([p.r_bins_mm for p in samples]),
                                   np.concatenate([p.L_bins for p in samples]), None)
            else:
                self.plot.clear_data()
        self.completeChanged.emit()


class SummaryPage(_StepPage):
    """Step 4: the calibration, saved to a file that later sessions load."""

    def __init__(self, wizard: "CalibrationWizard") -> None:
        super().__init__(wizard, "4 · Summary: save the calibration",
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
        from ..core.calibration import calibration_from

        st = self.state
        wiz = self.wiz
        scans = [{"kind": "cylinders", "scan_id": st.cylinder_scan.meta.scan_id, "name": st.cylinder_scan_name}]
        scans += [{"kind": "plate", "scan_id": p.scan.meta.scan_id, "name": p.name} for p in st.plates
                  if p.r_mm.size]
        return calibration_from(st.light_result, st.attenuation, digitizer=wiz.device.identity or {},
                                lamp=self.lamp_edit.text().strip(), scans=scans,
                                working_range_mm=st.working_range_mm, coverage=st.coverage,
                                segmentation=st.segments if hasattr(st.segments, "to_dict") else None)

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
            f"</p><p>date {cal.created_utc}; digitizer {ident.get('model', '?')} serial "
            f"{ident.get('serial_number', '?')} firmware {ident.get('firmware', '?')}; lamp "
            f"{cal.lamp or '(not named)'}</p>")
        self.completeChanged.emit()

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
        self._scan_page: Optional[_StepPage] = None
        self.pages = [ConnectPage(self), CylinderPage(self), PlatePage(self), SummaryPage(self)]
        for i, page in enumerate(self.pages):
            self.setPage(i, page)
        self.resize(1200, 820)
        self.device.failed.connect(self._on_failed)
        self.device.busyChanged.connect(self._on_busy)
        self.device.identityChanged.connect(self._on_identity)
        self._previous_sink = getattr(window, "scan_sink", None)
        window.scan_sink = self._sink
        self.finished.connect(self._on_finished)
        self._start = PAGE_CONNECT
        if self.device.connected and self.device.identity:
            self._start = PAGE_CYLINDERS if self.state.light_result is None else (
                PAGE_PLATE if self.state.attenuation is None else PAGE_SUMMARY)
        self.setStartId(PAGE_CONNECT)

    # -- helpers the pages use ----------------------------------------------------
    def default_port(self) -> str:
        panel = getattr(self.main, "device_panel", None)
        return panel.port_combo.currentText() if panel is not None else ""

    def default_baud(self) -> int:
        panel = getattr(self.main, "device_panel", None)
        return int(panel.baud_spin.value()) if panel is not None else 921600

    def plate_count(self) -> int:
        from .device_panel import PLATE_COUNT

        return PLATE_COUNT

    def settings_get(self, key: str):
        return self.main.settings.get(key)

    def default_calibration_path(self) -> str:
        last = str(self.main.settings.get("calibration/path") or "")
        if last:
            return last
        return str(Path(self.main.settings.qs.fileName()).parent / "reflectlab-calibration.json")

    def placement(self) -> str:
        return self.bench.placement if self.bench is not None else ""

    def place(self, command: str) -> str:
        panel = getattr(self.main, "device_panel", None)
        if panel is not None:
            return panel.place(command)
        if self.bench is None:
            return "error no virtual lab: place it by hand"
        return self.bench.control(command)

    def expect_scan(self, page: _StepPage) -> None:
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
        page.accept_scan(scan)
        return True

    def _current_step(self) -> Optional[_StepPage]:
        page = self.currentPage()
        return page if isinstance(page, _StepPage) else None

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
        for sig, slot in ((self.device.failed, self._on_failed),
                          (self.device.busyChanged, self._on_busy), (self.device.identityChanged, self._on_identity)):
            try:
                sig.disconnect(slot)
            except (RuntimeError, TypeError):
                pass
        for page in self.pages:
            if page.task is not None:
                page.task.cancel()
        view = self.pages[PAGE_CYLINDERS].view
        view.close()
