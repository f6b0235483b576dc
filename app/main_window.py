"""The workstation's main window: a whole lab session in one window.

Layout: the session (scans, calibration, regions, results) and the device in
docks on the left; the 3D view and the photo view side by side in the centre
(the preview in a second tab); the fit settings, results and plots on the
right; the log at the bottom; a status bar with progress and Cancel.

The window is a client of the Qt-free :class:`~reflectlab.core.model.session.Session`:
user actions become session changes (through QUndoStack commands for every
selection and pick), the session announces them, and ``_on_<event>`` handlers
update the views.  Long work runs in :mod:`.workers` tasks; their results come
back to handlers on the GUI thread, the only thread that touches widgets or VTK.

The window itself is the shell: it builds the views, docks, menus and status bar, wires
them to the session, and holds the scan, region and tree handling.  The menu actions are
mixins it inherits, one module each: :mod:`.session_actions` (File ▸ New/Open/Save, the
autosave), :mod:`.calibration_actions` (the Calibrate menu, light and calibration files),
:mod:`.fit_actions` (the Fit menu, the compensation, the preview) and
:mod:`.export_actions` (File ▸ Export material(s) and Export report).

The measurement, as the menus order it:

1. Device ▸ Connect (the virtual digitizer is pre-selected), place the three
   cylinders, Scan; select each cylinder (box/lasso/brush, in either view),
   optionally pick its highlight endpoints; Calibrate ▸ Estimate light position.
2. Place the white plate at two or more distances, Scan each;
   Calibrate ▸ Fit light colour.
3. Place the object, Scan; select one region per material; Fit ▸ Fit region
   (or Fit all); Fit ▸ Preview renders the scan with the fitted materials.
4. File ▸ Save (a session folder, or .zip).
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Optional

import numpy as np
from PySide6.QtCore import QByteArray, QPoint, Qt, QTimer
from PySide6.QtGui import QAction, QActionGroup, QImage, QKeySequence, QPainter, QUndoStack
from PySide6.QtWidgets import (QDockWidget, QFileDialog, QHBoxLayout, QInputDialog, QLabel,
                               QHeaderView, QMainWindow, QMessageBox, QPlainTextEdit, QPushButton, QSizePolicy,
                               QSplitter,
                               QTabBar, QTabWidget, QTreeWidget, QTreeWidgetItem, QVBoxLayout, QWidget)

from ..core.errors import ReflectLabError
from ..core.model.session import AutosaveStore, Session
from ..widgets.photo_view import PhotoView
from ..widgets.preview_view import PreviewView
from ..widgets.deferred_surface_view import DeferredSurfaceView
from ..widgets.progress_strip import ProgressStrip
from .calibration_actions import CalibrationActions
from .device_panel import DeviceController, DevicePanel, VirtualBench, kind_of_placement
from .export_actions import ExportActions
from .fit_actions import FitActions
from .fit_panel import FitPanel
from .session_actions import SessionActions
from .settings import AppSettings
from .undo import AddRegionCommand, EndpointsCommand, RegionMaskCommand, RemoveRegionCommand
from .workers import TaskManager, display_rgb, mesh_job

TOOLS = (("none", "Navigate", "N"), ("box", "Box select", "B"), ("lasso", "Lasso select", "L"),
         ("brush", "Brush", "R"), ("pick", "Pick endpoint", "P"))
#: The toolbar's short labels of the tools (the menu keeps the long ones).
TOOL_SHORT = {"box": "Box", "lasso": "Lasso", "pick": "Pick"}


def _captioned(view: QWidget, title: str, hint: str, name: str, below: Optional[QWidget] = None) -> QWidget:
    """``view`` under a one-line caption: its name in bold and a short hint (elided when narrow, whole in the
    tooltip); ``below``: a widget under the view (its key)."""
    box = QWidget()
    lay = QVBoxLayout(box)
    lay.setContentsMargins(2, 2, 2, 0)
    lay.setSpacing(2)
    caption = _ElidedLabel(f"<b>{title}</b> — {hint}", f"{title}: {hint}")
    caption.setObjectName(name)
    lay.addWidget(caption)
    lay.addWidget(view, 1)
    if below is not None:
        lay.addWidget(below)
    return box


class _ElidedLabel(QLabel):
    """A one-line label that elides its plain text to its width (the whole text in the tooltip)."""

    def __init__(self, rich: str, plain: str) -> None:
        super().__init__()
        self._rich, self._plain = rich, plain
        self.setToolTip(plain)
        self.setProperty("elides", True)
        self.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Fixed)
        self.setMinimumWidth(40)

    def resizeEvent(self, ev) -> None:  # noqa: N802
        super().resizeEvent(ev)
        fits = self.fontMetrics().horizontalAdvance(self._plain) + 8 <= self.width()
        self.setText(self._rich if fits else self.fontMetrics().elidedText(self._plain, Qt.ElideRight,
                                                                             self.width() - 4))


def _short_endpoints_state(long: str) -> str:
    """The session tree's cell for a cylinder region's endpoints (its tooltip has ``long``,
    :meth:`MainWindow._endpoints_state`): "picked", "detected" (or the solve's word), "at solve"."""
    if long.endswith("picked"):
        return "picked"
    if long.startswith("endpoints:"):
        return "at solve"
    return long.split("endpoints", 1)[-1].strip() or long


def _scrolling(widget: QWidget, width_px: int = 0, wrapped_height: bool = False):
    """``widget`` in a scroll area that fits its width (so a tall panel scrolls instead of setting the
    window's minimum height, and nothing is off to the side: the panel's minimum width is the dock's);
    ``width_px``: the width it asks for first (its dock's initial width); ``wrapped_height``: the panel is
    at least as tall as its word-wrapped labels need at that width (a form of wrapping labels; the fit
    panel, whose plots fill the rest, keeps its plain minimum height)."""
    from PySide6.QtCore import QEvent, QSize
    from PySide6.QtWidgets import QFrame, QScrollArea

    class _Area(QScrollArea):
        def sizeHint(self) -> QSize:  # noqa: N802
            hint = super().sizeHint()
            return QSize(max(width_px, self.minimumSizeHint().width()), hint.height()) if width_px else hint

        def resizeEvent(self, ev) -> None:  # noqa: N802
            super().resizeEvent(ev)
            self._fit_widget()

        def eventFilter(self, obj, ev) -> bool:  # noqa: N802
            # a label that wraps onto more lines (a device's identity arriving) makes the panel taller
            if obj is self.widget() and ev.type() == QEvent.LayoutRequest:
                self._fit_widget()
            return super().eventFilter(obj, ev)

        def _fit_widget(self) -> None:
            # The widget takes the viewport's width and at least its height (more only down to its
            # minimum, wrapped text included: then it scrolls). Not widgetResizable, which asks the panel's
            # preferred height-for-width and got the plots' (QGraphicsView) size hints: a 1700 px panel in a
            # 1000 px dock.
            inner = self.widget()
            if inner is None:
                return
            vp = self.viewport().size()
            need = inner.minimumSizeHint().height()
            lay = inner.layout()
            if wrapped_height and lay is not None and lay.hasHeightForWidth():
                need = max(need, lay.minimumHeightForWidth(vp.width()))
            size = QSize(vp.width(), max(vp.height(), need))
            if inner.size() != size:
                inner.resize(size)

        def minimumSizeHint(self) -> QSize:  # noqa: N802
            # the panel's own minimum width plus the vertical scroll bar: never cut on the right
            inner = self.widget().minimumSizeHint() if self.widget() is not None else QSize(0, 0)
            return QSize(inner.width() + self.verticalScrollBar().sizeHint().width() + 2, 120)

    area = _Area()
    area.setWidget(widget)
    area.setWidgetResizable(False)
    area.setFrameShape(QFrame.NoFrame)
    area.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
    area.setObjectName(f"{widget.objectName() or type(widget).__name__}Scroll")
    widget.installEventFilter(area)
    return area


class MainWindow(SessionActions, CalibrationActions, FitActions, ExportActions, QMainWindow):
    """The workstation window (the shell; the menu actions come from the mixins it inherits).

    Parameters
    ----------
    bench : VirtualBench, optional; the built-in virtual digitizer (stopped when the window closes).
    port : str, optional; the port or URL pre-selected in the device panel.
    settings : AppSettings, optional.
    autosave_dir : path, optional; where autosaves go (default: beside the settings).
    session_path : path, optional; a session to open.
    confirm_close : bool; ask before discarding unsaved changes.
    """

    def __init__(self, bench: Optional[VirtualBench] = None, port: str = "", settings: Optional[AppSettings] = None,
                 autosave_dir=None, session_path=None, confirm_close: bool = True) -> None:
        super().__init__()
        self.setObjectName("ReflectLabMainWindow")
        self.bench = bench
        self.settings = settings or AppSettings()
        self.confirm_close = confirm_close
        self.session = Session()
        self.undo_stack = QUndoStack(self)
        self.tasks = TaskManager(self)
        self.device = DeviceController(self.tasks, self)
        self.current_scan: Optional[str] = None
        self.active_region: Optional[int] = None
        self.tool = "none"
        self._meshes: dict = {}
        #: Object scans whose own geometry a worker has prepared (or is preparing) for their fits
        self._geometry_prepared: set = set()
        self._surface_scan: Optional[str] = None  # the scan whose mesh the 3D view holds
        self._surface_overlay = (None, None)  # the region mask and class map the 3D view shows
        self._closed = False
        #: The calibration wizard's progress (kept, so that a wizard opened again resumes) and,
        #: while it waits for a scan, where scans go instead of the default handling.
        self.calibration_state = None
        self.scan_sink = None
        self.wizard = None
        self.loaded_calibration = None
        self.last_export = None   # the ExportResult of the last export
        self.port_question = None   # the question asked when a remembered port is another device
        if autosave_dir is None:
            autosave_dir = self.settings.data_dir() / "reflectlab-autosave"
        self.autosave = AutosaveStore(autosave_dir)
        self._autosaved_revision = -1

        self._build_views()
        self._build_docks(port)
        self._build_status()
        self._build_actions()
        self._connect_session()
        self._autosave_timer = QTimer(self)
        self._autosave_timer.timeout.connect(self.autosave_now)
        interval = int(self.settings.get("autosave/interval_s"))
        if interval > 0:
            self._autosave_timer.start(interval * 1000)
        geometry = self.settings.qs.value("window/geometry")
        if isinstance(geometry, QByteArray):
            self.restoreGeometry(geometry)
        else:
            self.resize(1500, 950)
        state = self.settings.qs.value("window/state")
        if isinstance(state, QByteArray):
            self.restoreState(state)
        else:
            self._dock_sizes_pending = True   # applied once the window is shown (see showEvent)
        self.set_view_layout("tabs" if str(self.settings.get("view/layout")) == "tabs" else "side")
        self._update_title()
        if bench is not None and getattr(bench, "ready", lambda: True)():
            self.log(f"ReflectLab workstation ready; virtual digitizer on {bench.address}")
        else:
            self.log("ReflectLab workstation ready" + ("; the virtual digitizer is starting" if bench else ""))
        if self.autosave.available():
            self.log("an autosave from an earlier session that did not close cleanly was found: "
                     "File ▸ Recover autosave restores it", level="warn")
        if self.autosave.others_running():
            self.log("another ReflectLab window is running: each window autosaves into its own slot, and a "
                     "session open in one is not saved over from another", level="info")
        if session_path:
            self.open_session(session_path)
        elif self.settings.get("calibration/path"):
            # a later session starts from the last saved calibration (warned about when old)
            self.load_calibration(self.settings.get("calibration/path"), quiet_missing=True)
            self.session.mark_clean()   # nothing of the user's yet: closing need not ask
        # say what to do next, from the state (a loaded calibration or session skips what is done)
        self.log("next: " + self.next_step())
        self.device.identityChanged.connect(self._check_calibration_device)

    # ------------------------------------------------------------------ building
    def _build_views(self) -> None:
        self.photo_view = PhotoView()
        self.photo_view.setObjectName("photoView")
        self.photo_view.reserve_colour_bar()   # the interreflection overlay's bar must not move the image
        # The 3D view is built once VTK is imported in the background (after the window is up):
        # the import is half of the start-up (issue 15 item 5).
        self.surface_view = DeferredSurfaceView()
        self.surface_view.setObjectName("surfaceView")
        # scipy.optimize too (the lobe fit's): imported there, not by the first fit's worker
        self.surface_view.extra_modules = ("scipy.optimize",)
        QTimer.singleShot(0, self.surface_view.start_loading)
        self.preview_view = PreviewView()
        self.preview_view.setObjectName("previewView")
        # photo | 3D, each with its caption; side by side, or one at a time behind a tab bar (View menu).
        # The two views are never re-parented between the modes: a VTK render window moved to another
        # parent loses its GL context.
        self.photo_box = _captioned(self.photo_view, "Photo", "the colour image; select with box, lasso or brush",
                                    "photoCaption")
        self.surface_box = _captioned(self.surface_view, "3D surface", "drag: rotate, wheel: zoom, Shift+drag: pan",
                                      "surfaceCaption", below=self.surface_view.legend_label)
        self.view_split = QSplitter(Qt.Horizontal)
        self.view_split.setObjectName("viewSplit")
        self.view_split.setChildrenCollapsible(False)
        self.view_split.addWidget(self.photo_box)
        self.view_split.addWidget(self.surface_box)
        self.view_split.setSizes([600, 600])
        self.view_tabs = QTabBar()
        self.view_tabs.setObjectName("viewTabs")
        self.view_tabs.addTab("Photo")
        self.view_tabs.addTab("3D surface")
        self.view_tabs.setVisible(False)
        self._view_layout = "side"
        self.view_tabs.currentChanged.connect(self._on_view_tab)
        scan_page = QWidget()
        sl = QVBoxLayout(scan_page)
        sl.setContentsMargins(0, 0, 0, 0)
        sl.setSpacing(0)
        sl.addWidget(self.view_tabs)
        sl.addWidget(self.view_split, 1)
        self.central_tabs = QTabWidget()
        self.central_tabs.setObjectName("centralTabs")
        self.central_tabs.addTab(scan_page, "Scan")
        self.central_tabs.addTab(self.preview_view, "Preview")
        self.setCentralWidget(self.central_tabs)
        self.photo_view.selectionEdited.connect(lambda d, op: self._on_selection_edited(d, op, "photo view"))
        self.surface_view.selectionEdited.connect(lambda d, op: self._on_selection_edited(d, op, "3D view"))
        self.photo_view.pixelClicked.connect(self._on_pixel_clicked)
        self.surface_view.pointPicked.connect(lambda v, u, xyz: self._on_pick(u, v))

    def set_view_layout(self, mode: str) -> None:
        """``"side"``: photo | 3D side by side; ``"tabs"``: one at a time, chosen by a tab bar."""
        tabs = mode == "tabs"
        self._view_layout = "tabs" if tabs else "side"
        self.view_tabs.setVisible(tabs)
        if tabs:
            self._on_view_tab(self.view_tabs.currentIndex())
        else:
            self.photo_box.setVisible(True)
            self.surface_box.setVisible(True)
        for name, action in getattr(self, "view_layout_actions", {}).items():
            action.setChecked(name == mode)
        self.settings.set("view/layout", mode)

    def view_layout(self) -> str:
        return self._view_layout

    def _on_view_tab(self, index: int) -> None:
        if self._view_layout != "tabs":
            return
        self.photo_box.setVisible(index == 0)
        self.surface_box.setVisible(index == 1)

    def _build_docks(self, port: str) -> None:
        # session
        panel = QWidget()
        lay = QVBoxLayout(panel)
        self.tree = QTreeWidget()
        self.tree.setObjectName("sessionTree")
        self.tree.setHeaderLabels(["Session", ""])
        # whole names, the values in the rest of the width (short cells: see _refresh_tree)
        self.tree.setIndentation(14)
        self.tree.header().setSectionResizeMode(0, QHeaderView.ResizeToContents)
        self.tree.header().setSectionResizeMode(1, QHeaderView.Stretch)
        self.tree.header().setStretchLastSection(True)
        self.tree.itemSelectionChanged.connect(self._on_tree_selection)
        self.tree.itemDoubleClicked.connect(self._on_tree_double_click)
        self.tree.setContextMenuPolicy(Qt.CustomContextMenu)
        self.tree.customContextMenuRequested.connect(self._on_tree_menu)
        lay.addWidget(self.tree, 1)
        row = QHBoxLayout()
        self.new_region_button = QPushButton("New region")
        self.new_region_button.clicked.connect(self.new_region)
        self.remove_region_button = QPushButton("Remove")
        self.remove_region_button.clicked.connect(self.remove_region)
        row.addWidget(self.new_region_button)
        row.addWidget(self.remove_region_button)
        lay.addLayout(row)
        self.session_dock = self._dock("Session", panel, Qt.LeftDockWidgetArea)
        self.session_dock.visibilityChanged.connect(lambda shown: shown and self._fit_session_dock())
        # device
        # The list starts on --port, else on the virtual digitizer; a remembered real port is tried
        # (and kept only if it identifies as the remembered device) by connect_at_start.
        self.device_panel = DevicePanel(self.device, self.bench, port or (self.bench.address if self.bench else
                                                                          self.settings.get("device/port")))
        self.device_dock = self._dock("Device", _scrolling(self.device_panel, 230, wrapped_height=True),
                                      Qt.LeftDockWidgetArea)
        self.device.scanned.connect(self._on_scanned)
        self.device.failed.connect(lambda m: self.log(m, level="error"))
        self.device.bracketTaken.connect(self.log)   # an HDR scan's exposures, before the scan is filed
        self.device.stateChanged.connect(lambda s, d: self.statusBar().showMessage(f"digitizer: {s} {d}", 4000))
        self.device_panel.placementChanged.connect(lambda p: self.log(f"virtual lab: {p} placed in front of "
                                                                      "the digitizer"))
        # fit
        self.fit_panel = FitPanel()
        self.fit_panel.show_settings(self._default_settings())
        # the fit panel scrolls (its settings, results and plots are taller than a 800 px screen) and
        # collapses (View ▸ Fit panel, Ctrl+Shift+P, or the dock's close button)
        # The panel's forms wrap a field under its label when the dock is narrow (the panel's own
        # layout is left as it is; only the wrap policy is set from here).
        from PySide6.QtWidgets import QFormLayout

        for form in self.fit_panel.findChildren(QFormLayout):
            form.setRowWrapPolicy(QFormLayout.WrapLongRows)
        self.fit_dock = self._dock("Fit", _scrolling(self.fit_panel, 340), Qt.RightDockWidgetArea)
        self.fit_panel.settingsEdited.connect(self._on_settings_edited)
        self.fit_panel.fitRequested.connect(self.fit_region)
        self.fit_panel.fitAllRequested.connect(self.fit_all)
        self.fit_panel.previewRequested.connect(self.preview)
        self.fit_panel.overlayToggled.connect(self.set_interreflection_overlay)
        # log
        self.log_view = QPlainTextEdit()
        self.log_view.setObjectName("logView")
        self.log_view.setReadOnly(True)
        self.log_view.setMaximumBlockCount(5000)
        # the log shares the left column with the session and the device (the views keep the height);
        # the status bar shows its latest error and the next step
        self.log_dock = self._dock("Log", self.log_view, Qt.LeftDockWidgetArea)
        self.tabifyDockWidget(self.session_dock, self.device_dock)
        self.tabifyDockWidget(self.device_dock, self.log_dock)
        self.session_dock.raise_()
        self.log_view.setMinimumHeight(40)

    _dock_sizes_pending = False

    def showEvent(self, ev) -> None:  # noqa: N802
        super().showEvent(ev)
        if self._dock_sizes_pending:
            self._dock_sizes_pending = False
            QTimer.singleShot(0, self, self._default_dock_sizes)

    def resizeEvent(self, ev) -> None:  # noqa: N802
        super().resizeEvent(ev)
        self._update_hint()
        if hasattr(self, "tree"):
            self._fit_session_dock()

    def _default_dock_sizes(self) -> None:
        """The views take most of the window: narrow side docks, a short log."""
        w = max(self.width(), 1000)
        fit_min = self.fit_dock.widget().minimumSizeHint().width()
        left = max(min(250, int(0.17 * w)), min(self._session_dock_need(), self.width() // 4))
        self.resizeDocks([self.session_dock, self.fit_dock],
                         [left, max(fit_min, min(440, int(0.26 * w)))], Qt.Horizontal)

    def _dock(self, title: str, widget: QWidget, area) -> QDockWidget:
        dock = QDockWidget(title, self)
        dock.setObjectName(f"dock{title}")
        dock.setWidget(widget)
        self.addDockWidget(area, dock)
        return dock

    def _build_status(self) -> None:
        sb = self.statusBar()
        self.hint_label = QLabel("")
        self.hint_label.setObjectName("nextStepHint")
        self.hint_label.setMinimumWidth(200)
        self.hint_label.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        sb.addWidget(self.hint_label, 1)
        self.progress_label = QLabel("")
        self.progress_label.setFixedWidth(320)
        self.progress_bar = ProgressStrip()
        self.progress_bar.setRange(0, 1000)
        self.progress_bar.setFixedWidth(220)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setObjectName("statusCancel")
        self.cancel_button.clicked.connect(self.cancel_work)
        for w in (self.progress_label, self.progress_bar, self.cancel_button):
            sb.addPermanentWidget(w)
        self._set_busy(False)
        self.tasks.busy.connect(self._set_busy)
        self.tasks.progressed.connect(self._on_progress)

    def _action(self, menu, text: str, slot, shortcut=None, checkable: bool = False, tip: str = "") -> QAction:
        a = QAction(text, self)
        if shortcut:
            a.setShortcut(QKeySequence(shortcut))
        a.setCheckable(checkable)
        if tip:
            a.setStatusTip(tip)
            a.setToolTip(tip)
        if slot is not None:
            a.triggered.connect(slot)
        menu.addAction(a)
        return a

    def _build_actions(self) -> None:
        mb = self.menuBar()
        m = mb.addMenu("&File")
        self.act_new = self._action(m, "&New session", self.new_session, QKeySequence.New)
        self.act_open = self._action(m, "&Open session…", self.open_session_dialog, QKeySequence.Open)
        self.recent_menu = m.addMenu("Open &recent")
        self.act_save = self._action(m, "&Save", self.save_session, QKeySequence.Save)
        self.act_save_as = self._action(m, "Save &as…", self.save_session_as, QKeySequence.SaveAs)
        self.act_recover = self._action(m, "Recover autosave", self.recover_autosave)
        m.addSeparator()
        self._action(m, "Import scan folder…", self.import_scan_dialog)
        self.act_export = self._action(m, "&Export material(s)…", self.export_dialog, "Ctrl+E",
                                       tip="the fitted materials (with their surfaces, the light) as OBJ/MTL, glTF, "
                                           "MaterialX, USD, a VTK scene, a light file or a report")
        self._action(m, "Export &report…", self.export_report_dialog,
                     tip="the measurement report of the shown scan's fitted regions: HTML page, PDF, JSON")
        m.addSeparator()
        self._action(m, "&Quit", self.close, QKeySequence.Quit)
        self._fill_recent()

        m = mb.addMenu("&Edit")
        self.act_undo = self.undo_stack.createUndoAction(self, "&Undo")
        self.act_undo.setShortcut(QKeySequence.Undo)
        self.act_redo = self.undo_stack.createRedoAction(self, "&Redo")
        self.act_redo.setShortcuts([QKeySequence.Redo, QKeySequence("Ctrl+Y")])
        m.addAction(self.act_undo)
        m.addAction(self.act_redo)
        m.addSeparator()
        self._action(m, "New region", self.new_region, "Ctrl+Shift+N")
        self._action(m, "Remove region", self.remove_region, "Ctrl+Del")
        self._action(m, "Rename region…", self.rename_region, "F2")
        self.act_invert = self._action(m, "&Invert selection", lambda: self._edit_region(None, "invert"), "Ctrl+I")
        self.act_clear = self._action(m, "&Clear selection", lambda: self._edit_region(None, "clear"),
                                      "Ctrl+Shift+A")
        self._action(m, "Clear endpoint picks", self.clear_endpoints)
        m.addSeparator()
        self._action(m, "Reset preferences", self.reset_settings)

        m = mb.addMenu("&Tools")
        group = QActionGroup(self)
        self.tool_actions = {}
        tb = self.addToolBar("Tools")
        tb.setObjectName("toolbarTools")
        for name, text, key in TOOLS:
            a = self._action(m, text, lambda checked=False, n=name: self.set_tool(n), key, checkable=True)
            a.setIconText(TOOL_SHORT.get(name, text))
            a.setToolTip(f"{text} ({key})")
            group.addAction(a)
            tb.addAction(a)
            self.tool_actions[name] = a
        self.tool_actions["none"].setChecked(True)
        m.addSeparator()
        self.act_subtract = self._action(m, "Subtract mode", self._on_subtract_toggled, "X", checkable=True,
                                         tip="drags remove from the region (Ctrl+drag does too)")
        self.act_subtract.setIconText("Subtract")
        tb.addAction(self.act_subtract)
        tb.addSeparator()
        # The toolbar's Undo/Redo keep a short label (the menu's say what they undo); the detail
        # is in the tooltip, so that the toolbar does not grow with every edit.
        self.tb_undo = QAction("Undo", self)
        self.tb_undo.triggered.connect(self.undo_stack.undo)
        self.tb_redo = QAction("Redo", self)
        self.tb_redo.triggered.connect(self.undo_stack.redo)
        self.undo_stack.canUndoChanged.connect(self.tb_undo.setEnabled)
        self.undo_stack.canRedoChanged.connect(self.tb_redo.setEnabled)
        self.undo_stack.undoTextChanged.connect(
            lambda t: self.tb_undo.setToolTip(f"Undo {t} (Ctrl+Z)" if t else "nothing to undo"))
        self.undo_stack.redoTextChanged.connect(
            lambda t: self.tb_redo.setToolTip(f"Redo {t} (Ctrl+Shift+Z)" if t else "nothing to redo"))
        for a, tip in ((self.tb_undo, "nothing to undo"), (self.tb_redo, "nothing to redo")):
            a.setEnabled(False)
            a.setToolTip(tip)
            tb.addAction(a)
            button = tb.widgetForAction(a)
            button.setFixedWidth(max(56, button.fontMetrics().horizontalAdvance("Redo") + 24))

        m = mb.addMenu("&Device")
        self._action(m, "Connect", self.device_panel._on_connect, "Ctrl+Shift+C")
        self._action(m, "Disconnect", self.device.disconnect_device)
        self._action(m, "Reconnect", self.device.reconnect)
        self.act_scan = self._action(m, "&Scan", self.device_panel._on_scan, "F5")
        self._action(m, "Cancel", self.cancel_work, "Ctrl+.")
        tb2 = self.addToolBar("Measure")
        tb2.setObjectName("toolbarMeasure")
        tb2.addAction(self.act_scan)

        m = mb.addMenu("&Calibrate")
        self.act_wizard = self._action(m, "Calibration &wizard…", self.open_calibration_wizard, "Ctrl+Shift+W",
                                       tip="a guided calibration of the light: cylinders, white plate, saved file")
        self._action(m, "Load calibration…", self.load_calibration_dialog)
        m.addSeparator()
        self.act_light_pos = self._action(m, "Estimate &light position", self.estimate_light_position, "Ctrl+L",
                                          tip="from the cylinder regions of the current cylinders scan")
        self.act_light_color = self._action(m, "Fit light &colour", self.fit_light_color, "Ctrl+K",
                                            tip="from every white-plate scan of the session")
        self._action(m, "Load light file…", self.load_light_dialog)
        self._action(m, "Save light file…", self.save_light_dialog)
        self.act_wizard.setIconText("Calibrate…")
        self.act_light_pos.setIconText("Light position")
        self.act_light_color.setIconText("Light colour")
        tb2.addAction(self.act_wizard)
        tb2.addAction(self.act_light_pos)
        tb2.addAction(self.act_light_color)

        m = mb.addMenu("F&it")
        self.act_fit = self._action(m, "&Fit region", self.fit_region, "Ctrl+F")
        self.act_fit_all = self._action(m, "Fit &all regions", self.fit_all, "Ctrl+Shift+F")
        self.act_preview = self._action(m, "&Preview", self.preview, "Ctrl+R")
        self.act_fit_all.setIconText("Fit all")
        self.act_export.setIconText("Export…")
        tb2.addAction(self.act_fit)
        tb2.addAction(self.act_fit_all)
        tb2.addAction(self.act_preview)
        tb2.addAction(self.act_export)

        m = mb.addMenu("&View")
        for dock in (self.session_dock, self.device_dock, self.fit_dock, self.log_dock):
            m.addAction(dock.toggleViewAction())
        self.fit_dock.toggleViewAction().setText("Fit panel")
        self.fit_dock.toggleViewAction().setShortcut(QKeySequence("Ctrl+Shift+P"))
        m.addSeparator()
        layout_group = QActionGroup(self)
        self.view_layout_actions = {}
        for mode, text in (("side", "Photo and 3D side by side"), ("tabs", "Photo and 3D in tabs")):
            a = self._action(m, text, lambda checked=False, md=mode: self.set_view_layout(md), checkable=True)
            layout_group.addAction(a)
            self.view_layout_actions[mode] = a
        m.addSeparator()
        self._action(m, "Show scan", lambda: self.central_tabs.setCurrentIndex(0), "Ctrl+1")
        self._action(m, "Show preview", lambda: self.central_tabs.setCurrentIndex(1), "Ctrl+2")
        m.addSeparator()
        self.act_ir_overlay = self._action(m, "&Interreflection overlay", self.set_interreflection_overlay,
                                           "Ctrl+Shift+I", checkable=True,
                                           tip="the compensation's per-pixel interreflection estimate as a share "
                                               "of the observed intensity, in the photo and 3D views")

    def _connect_session(self) -> None:
        s = self.session
        s.scans_changed.connect(self._on_scans_changed)
        s.regions_changed.connect(self._on_regions_changed)
        s.region_changed.connect(self._on_region_changed)
        s.fit_changed.connect(self._on_fit_changed)
        s.light_changed.connect(self._on_light_changed)
        s.preview_changed.connect(self._on_preview_changed)
        s.compensation_changed.connect(self._on_compensation_changed)
        s.dirty_changed.connect(lambda d: self._update_title())
        s.path_changed.connect(lambda p: self._update_title())
        for sig in (s.scans_changed, s.regions_changed, s.region_changed, s.fit_changed, s.light_changed,
                    s.preview_changed):
            sig.connect(self._update_hint)

    def _disconnect_session(self) -> None:
        for sig in (self.session.scans_changed, self.session.regions_changed, self.session.region_changed,
                    self.session.fit_changed, self.session.light_changed, self.session.preview_changed,
                    self.session.compensation_changed, self.session.dirty_changed, self.session.path_changed):
            sig.disconnect()

    # ------------------------------------------------------------------ helpers
    def log(self, message: str, level: str = "info") -> None:
        stamp = time.strftime("%H:%M:%S")
        prefix = {"error": "error: ", "warn": "note: "}.get(level, "")
        self.log_view.appendPlainText(f"{stamp}  {prefix}{message}")
        if level == "error":
            self.statusBar().showMessage(message.splitlines()[0], 8000)

    def _default_settings(self):
        from ..core.model.fit_result import FitSettings

        return FitSettings(beta_threshold_deg=float(self.settings.get("fit/beta_t_deg")),
                           estimator=str(self.settings.get("fit/estimator")),
                           interreflection_detection=bool(self.settings.get("fit/detection")))

    def _update_title(self) -> None:
        name = self.session.path.name if self.session.path else "untitled"
        self.setWindowTitle(f"ReflectLab — {name}{' *' if self.session.dirty else ''}")

    def next_step(self) -> str:
        """What the user should do next, from the session's state (the hint in the log and status bar)."""
        s = self.session
        light = s.light
        if light is None:
            return ("calibrate the light with Calibrate ▸ Calibration wizard (Ctrl+Shift+W), or by hand: press Scan "
                    "(F5) to scan the three calibration cylinders, select each with the lasso (L) and estimate the "
                    "light position (Ctrl+L); README: 'A measurement in the workstation'")
        if light.attenuation is None:
            return ("calibrate the light's colour: place the white plate at three or more distances from the lamp, "
                    "scan each and press Calibrate ▸ Fit light colour (Ctrl+K)")
        objects = [rec.name for rec in s.scans.values() if rec.kind == "object"]
        if not objects:
            return "the light is calibrated: place the object in front of the digitizer and press Scan (F5)"
        scan = self.current_scan if self.current_scan in objects else objects[-1]
        regions = [r for r in s.regions_of(scan, "material") if r.pixel_count]
        if not regions:
            return (f"select a region of uniform material on {scan} (lasso L, box B or brush R in the photo or the "
                    "3D view; Ctrl+Shift+N starts the next region)")
        if any(r.fit is None or r.fit_stale for r in regions):
            return "fit the regions: Fit ▸ Fit all regions (Ctrl+Shift+F)"
        if scan not in s.previews:
            return ("compare a render with the photo: Fit ▸ Preview (Ctrl+R); or export the materials: File ▸ "
                    "Export material(s) (Ctrl+E)")
        return "export the materials: File ▸ Export material(s) (Ctrl+E); save the session: File ▸ Save (Ctrl+S)"

    def _update_hint(self, *_args) -> None:
        if self._closed or not hasattr(self, "hint_label"):
            return
        text = self.next_step()
        self.hint_label.setToolTip("next: " + text)
        metrics = self.hint_label.fontMetrics()
        self.hint_label.setText(metrics.elidedText("next: " + text, Qt.ElideRight, self.hint_label.width() - 4))

    def _set_busy(self, busy: bool) -> None:
        self.progress_bar.setVisible(busy)
        self.cancel_button.setVisible(busy)
        if not busy:
            self.progress_label.setText("")
            self.progress_bar.reset()

    def _on_progress(self, name: str, fraction: float, message: str) -> None:
        self.progress_bar.setValue(int(round(1000 * fraction)))
        self.progress_label.setText(f"{name}: {message}")

    def cancel_work(self) -> None:
        self.tasks.cancel_all()

    def _run(self, name: str, fn, on_success, **kw):
        try:
            return self.tasks.run(name, fn, on_success=on_success,
                                  on_error=kw.pop("on_error", lambda m: self.log(f"{name}: {m}", level="error")),
                                  on_cancel=kw.pop("on_cancel", lambda: self.log(f"{name} cancelled", level="warn")),
                                  **kw)
        except ReflectLabError as exc:
            self.log(str(exc), level="error")
            return None

    def error(self, message: str) -> None:
        self.log(message, level="error")

    # ------------------------------------------------------------------ scans
    def _on_scanned(self, scan) -> None:
        if self.scan_sink is not None and self.scan_sink(scan):
            return  # the calibration wizard asked for this scan and files it itself
        # what stood in front: the in-process virtual lab's scene, the built-in bench's placement; a real
        # digitizer's scan is an object scan (the bench's placement says nothing about it)
        dev = self.device
        placement = (dev.url if dev.backend == "virtual" else self.bench.placement
                     if self.bench is not None and self.device_panel.is_virtual(dev.url, dev.backend) else "")
        kind = kind_of_placement(placement) if placement else "object"
        name = self.session.add_scan(scan, kind, placement)
        self.log(f"scan {name} received: {scan.shape[1]}x{scan.shape[0]} px, {int(scan.valid().sum())} measured "
                 f"points ({kind})")
        self.show_scan(name)

    def add_scan(self, scan, kind: str = "object", placement: str = "", name: Optional[str] = None) -> str:
        """Add a scan (from a file or a test) and show it."""
        name = self.session.add_scan(scan, kind, placement, name)
        self.show_scan(name)
        return name

    def import_scan_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Import scan folder")
        if not folder:
            return
        from ..core.io.scan_io import load_scan

        try:
            scan = load_scan(folder)
        except ReflectLabError as exc:
            self.error(str(exc))
            return
        kind, ok = QInputDialog.getItem(self, "Scan kind", "What does the scan show?",
                                        ["object", "cylinders", "plate", "chart"], 0, False)
        if ok:
            self.add_scan(scan, kind, name=Path(folder).name)

    def show_scan(self, name: Optional[str]) -> None:
        """Show a scan in the photo and 3D views (its mesh is built in a worker)."""
        self.current_scan = name
        if name is None or name not in self.session.scans:
            self.current_scan = None
            self.photo_view.set_image(None)
            self._select_region(None)
            self.fit_panel.show_convergence(None)
            return
        rec = self.session.scans[name]
        self.photo_view.set_image(display_rgb(rec.scan.image))
        self.preview_view.set_photo(display_rgb(rec.scan.image))
        prev = self.session.previews.get(name)
        if prev is not None:
            union = np.zeros(rec.scan.shape, bool)
            for r in self.session.fitted_regions(name):
                union |= r.mask
            self.preview_view.set_mask(union)
            self.preview_view.set_render(prev.rgb)
            self.preview_view.set_metrics(prev.metrics)
        # a material region first: that is what the fit panel offers to fit
        regions = sorted(self.session.regions_of(name), key=lambda r: r.purpose != "material")
        self._select_region(regions[0].id if regions else None)
        comp = self._compensation_record(name)
        self.fit_panel.show_convergence(comp.summary if comp is not None else None)
        if comp is not None:
            self.fit_panel.show_compensation_used(comp.summary)
        self._update_heatmap()
        if name in self._meshes:
            self._show_mesh(name)
            self._prepare_geometry(name)
        else:
            if self._surface_scan is not None:
                self.surface_view.clear()
                self._surface_scan = None
            scan = rec.scan
            self._run("mesh", lambda ctx: mesh_job(scan), lambda result, n=name: self._on_mesh(n, result))
        self._update_scene_extras()
        self._refresh_tree()
        self._update_hint()

    def _on_mesh(self, name: str, result) -> None:
        self._meshes[name] = result
        if name == self.current_scan and not self._closed:
            self._show_mesh(name)
        if not self._closed:
            self._prepare_geometry(name)

    def _prepare_geometry(self, name: str) -> None:
        """Prepare an object scan's own part of its regions' fits in a worker, once per scan shown.

        What the fit of any region needs from the scan alone -- every pixel's normal, the angular
        pitch, the shadow test's mesh and BVH (``core.method.separation.prepare_scan``, about
        0.13 s CPU at 640x480) -- is kept by the scan's content, so each fit of a region of it, and
        each refit, then pays for the region only (issue 15 item 5).  Started after the scan's 3D
        mesh, so that the view is not delayed.  Cancelled with the other tasks (the Cancel button,
        closing the window); a cancelled or failed preparation costs nothing but time, as the
        first fit computes what it needs itself, and is tried again the next time the scan is shown.
        """
        rec = self.session.scans.get(name)
        if rec is None or rec.kind != "object" or name in self._geometry_prepared or self.tasks.closing:
            return
        from ..core.method.separation import prepare_scan

        scan = rec.scan
        self._geometry_prepared.add(name)

        def work(ctx):
            prepare_scan(scan, cancel=ctx.cancel)

        def not_done(message=None, n=name):
            self._geometry_prepared.discard(n)
            if message:
                self.log(f"the scan's geometry was not prepared ({message}); its first fit computes it",
                         level="warn")

        self._run("scan geometry", work, lambda _result: None, on_error=not_done, on_cancel=not_done)

    def _show_mesh(self, name: str) -> None:
        vertices, faces, rgb, pv, shape = self._meshes[name]
        self.surface_view.set_mesh(vertices, faces, rgb, pv, shape)
        self._surface_scan = name
        self._surface_overlay = (None, None)
        self._update_region_views()
        self._update_scene_extras()
        self._update_heatmap()

    def _update_scene_extras(self) -> None:
        if self._surface_scan is None or self._surface_scan != self.current_scan:
            return
        rec = self.session.scans.get(self.current_scan) if self.current_scan else None
        light = self.session.light
        if rec is not None and rec.kind == "cylinders" and self.session.light_position:
            self.surface_view.set_cylinders(self.session.cylinder_geometry())
        else:
            self.surface_view.set_cylinders([])
        if light is not None:
            rays = []
            for c in (self.session.light_position or {}).get("cylinders", []) if rec and rec.kind == "cylinders" else []:
                for p in c.get("endpoints_mm", []):
                    rays.append((np.asarray(light.position_mm, float), np.asarray(p, float)))
            self.surface_view.set_light(np.asarray(light.position_mm, float), rays or None)
        else:
            self.surface_view.set_light(None, None)

    # ------------------------------------------------------------------ regions
    def _select_region(self, region_id: Optional[int]) -> None:
        self.active_region = region_id
        self._update_region_views()
        region = self.session.regions.get(region_id) if region_id is not None else None
        if region is not None:
            self.fit_panel.show_settings(region.settings)
            self._show_fit_in_panel(region)
        self._select_tree_item(("region", region_id) if region_id is not None else None)

    def _update_region_views(self) -> None:
        region = self.session.regions.get(self.active_region) if self.active_region is not None else None
        if region is None or region.scan_name != self.current_scan:
            shape = self.session.scans[self.current_scan].scan.shape if self.current_scan else None
            empty = np.zeros(shape, bool) if shape else None
            surface = self._surface_scan is not None and self._surface_scan == self.current_scan
            if empty is not None:
                self.photo_view.set_region(empty)
                if surface:
                    self.surface_view.set_region(empty)
            self.photo_view.set_classes(None)
            self.photo_view.set_markers([])
            if surface:
                self.surface_view.set_classes(None)
                self.surface_view.set_markers(np.zeros((0, 3)))
                self._surface_overlay = (None, None)
            return
        self.photo_view.set_region(region.mask)
        cmap = region.fit.class_map if region.fit is not None and not region.fit_stale else None
        if self.interreflection_overlay_on() and self._compensation_record(region.scan_name) is not None:
            cmap = None   # the heat map replaces the class tint while it is shown
        self.photo_view.set_classes(cmap)
        pts = [(float(u), float(v)) for u, v in region.endpoints_px]
        self.photo_view.set_markers(pts)
        if self._surface_scan != region.scan_name:
            return
        if self._surface_overlay[0] is not region.mask:
            self.surface_view.set_region(region.mask)
        if self._surface_overlay[1] is not cmap:
            self.surface_view.set_classes(cmap)
        self._surface_overlay = (region.mask, cmap)
        scan = self.session.scans[region.scan_name].scan
        xyz = []
        for u, v in pts:
            p = scan.points_mm[int(round(v)), int(round(u))]
            if np.isfinite(p).all():
                xyz.append(p)
        self.surface_view.set_markers(np.asarray(xyz, float).reshape(-1, 3))

    def new_region(self, purpose: Optional[str] = None) -> Optional[int]:
        if self.current_scan is None:
            self.error("scan something first (or open a session): a region belongs to a scan")
            return None
        region = self.session.new_region(self.current_scan, purpose if isinstance(purpose, str) else None)
        region.settings = self._default_settings() if region.purpose == "material" else region.settings
        self.undo_stack.push(AddRegionCommand(self.session, region))
        self._select_region(region.id)
        return region.id

    def remove_region(self) -> None:
        if self.active_region is None:
            return
        self.undo_stack.push(RemoveRegionCommand(self.session, self.active_region))
        regions = self.session.regions_of(self.current_scan) if self.current_scan else []
        self._select_region(regions[-1].id if regions else None)

    def rename_region(self) -> None:
        region = self.session.regions.get(self.active_region) if self.active_region is not None else None
        if region is None:
            return
        text, ok = QInputDialog.getText(self, "Rename region", "Name:", text=region.name)
        if ok and text.strip():
            self.session.rename_region(region.id, text.strip())

    def _ensure_region(self) -> Optional[int]:
        region = self.session.regions.get(self.active_region) if self.active_region is not None else None
        if region is not None and region.scan_name == self.current_scan:
            return region.id
        return self.new_region()

    def _on_selection_edited(self, delta, op: str, where: str) -> None:
        self._edit_region(delta, op, where)

    def _edit_region(self, delta, op: str, where: str = "") -> None:
        if self.current_scan is None:
            return
        rid = self._ensure_region()
        if rid is None:
            return
        self.undo_stack.push(RegionMaskCommand.edit(self.session, rid, delta, op, where))

    def clear_endpoints(self) -> None:
        if self.active_region is not None:
            self.undo_stack.push(EndpointsCommand(self.session, self.active_region, [], "clear endpoint picks"))

    def _on_pixel_clicked(self, u: int, v: int) -> None:
        if self.tool == "pick":
            self._on_pick(u, v)

    def _on_pick(self, u: float, v: float) -> None:
        region = self.session.regions.get(self.active_region) if self.active_region is not None else None
        if region is None or region.scan_name != self.current_scan:
            # the pick belongs to the cylinder region under it, if any
            for r in self.session.regions_of(self.current_scan or "", "cylinder"):
                if r.mask[int(v), int(u)]:
                    region = r
                    break
        if region is None:
            self.error("select the cylinder's region first, then pick its highlight endpoints")
            return
        if region.purpose != "cylinder":
            self.error(f"{region.name} is a material region; endpoints are picked on cylinder regions "
                       "(scans of the three cylinders)")
            return
        if region.id != self.active_region:
            self._select_region(region.id)
        self.undo_stack.push(EndpointsCommand.pick(self.session, region.id, u, v))

    def set_tool(self, tool: str) -> None:
        self.tool = tool
        self.photo_view.set_tool("none" if tool == "pick" else tool)
        self.surface_view.set_tool(tool)
        r = float(self.settings.get("view/brush_radius_px"))
        self.photo_view.set_brush_radius_px(r)
        self.surface_view.set_brush_radius_px(r)
        if tool in self.tool_actions and not self.tool_actions[tool].isChecked():
            self.tool_actions[tool].setChecked(True)

    def _on_subtract_toggled(self, checked: bool) -> None:
        for view in (self.photo_view, self.surface_view):
            if hasattr(view, "set_mode"):
                view.set_mode("subtract" if checked else "add")

    # ------------------------------------------------------------------ session events
    def _on_scans_changed(self) -> None:
        self._refresh_tree()

    def _on_regions_changed(self) -> None:
        if self.active_region is not None and self.active_region not in self.session.regions:
            self.active_region = None
        self._refresh_tree()
        self._update_region_views()

    def _on_region_changed(self, region_id: int) -> None:
        if region_id == self.active_region:
            self._update_region_views()
            region = self.session.regions[region_id]
            self._show_fit_in_panel(region)
        self._refresh_tree()

    def _on_fit_changed(self, region_id: int) -> None:
        # Overlays and plots are redrawn in separate event-loop turns, so that no single
        # turn blocks the GUI for long (the responsiveness test measures it).
        if region_id == self.active_region:
            region = self.session.regions[region_id]
            cmap = region.fit.class_map if region.fit is not None and not region.fit_stale else None
            if self.interreflection_overlay_on() and self._compensation_record(region.scan_name) is not None:
                cmap = None
            QTimer.singleShot(0, self, lambda: self.photo_view.set_classes(cmap))
            QTimer.singleShot(20, self, self._update_region_views)   # the 3D view: one re-render
            QTimer.singleShot(40, self, lambda rid=region_id: self._show_fit_of(rid))
        QTimer.singleShot(60, self, self._refresh_tree)

    def _show_fit_of(self, region_id: int) -> None:
        region = self.session.regions.get(region_id)
        if region is not None and region_id == self.active_region and not self._closed:
            self._show_fit_in_panel(region)

    def _show_fit_in_panel(self, region) -> None:
        if region.purpose != "material":
            self.fit_panel.show_calibration_region(region.name, region.purpose)
            return
        entry = self.session.compensation_of(region.id)
        rec = self._compensation_record(region.scan_name)
        self.fit_panel.show_fit(region.name, region.fit, region.fit_stale, entry,
                                rec.summary if (rec is not None and entry is not None) else None)

    def _on_light_changed(self) -> None:
        self.fit_panel.show_falloff(self.session.attenuation_fit)
        self._update_scene_extras()
        self._refresh_tree()

    def _on_preview_changed(self, scan_name: str) -> None:
        prev = self.session.previews[scan_name]
        if scan_name == self.current_scan:
            self.preview_view.set_render(prev.rgb)
            self.preview_view.set_metrics(prev.metrics)
        self._refresh_tree()

    def _on_settings_edited(self, settings) -> None:
        region = self.session.regions.get(self.active_region) if self.active_region is not None else None
        if region is None:
            return
        self.session.set_settings(region.id, replace(region.settings, beta_threshold_deg=settings.beta_threshold_deg,
                                                      estimator=settings.estimator,
                                                      interreflection_detection=settings.interreflection_detection,
                                                      tolerance_sigma=settings.tolerance_sigma,
                                                      highlight=settings.highlight))

    # ------------------------------------------------------------------ tree
    def _refresh_tree(self) -> None:
        self.tree.blockSignals(True)
        try:
            self.tree.clear()
            s = self.session
            # Short cells (the side dock is narrow: nothing scrolled off to the side); the whole story of a row
            # is in its tooltip.
            def row(parent, name: str, value: str, tip: str = "") -> QTreeWidgetItem:
                item = QTreeWidgetItem(parent, [name, value])
                for col in (0, 1):
                    item.setToolTip(col, tip or (f"{name}: {value}" if value else name))
                return item

            scans = row(self.tree, "Scans", str(len(s.scans)))
            for rec in s.scans.values():
                it = row(scans, rec.name, rec.kind)
                it.setData(0, Qt.UserRole, ("scan", rec.name))
                for r in s.regions_of(rec.name):
                    if r.fit is not None:
                        state, long = ("fit stale", "fit stale: the region or its settings changed since") \
                            if r.fit_stale else (f"n={r.fit.n:.0f}", f"fitted, n = {r.fit.n:.1f}")
                    elif r.purpose == "cylinder":
                        long = self._endpoints_state(r)
                        state = _short_endpoints_state(long)
                    else:
                        state, long = "not fitted", "not fitted yet"
                    row(it, r.name, state, f"{r.name}: {r.pixel_count} px, {long}").setData(0, Qt.UserRole,
                                                                                          ("region", r.id))
            cal = row(self.tree, "Calibration", "")
            lp = s.light_position
            if s.light is not None:
                pos = row(cal, "Light position", "mm")
                unc = s.light.position_uncertainty_mm
                for k, axis in enumerate("xyz"):
                    row(pos, axis, f"{s.light.position_mm[k]:.1f}" + (f" ± {unc[k]:.1f}" if unc is not None else ""),
                        f"light position {axis} (mm, ± 1 sigma)")
                if s.light.attenuation is not None:
                    row(cal, "Light colour", "calibrated")
                else:
                    row(cal, "Light colour", "not yet", "light colour: not yet calibrated: scan the white plate")
            else:
                row(cal, "Light", "not calibrated")
            if lp:
                row(cal, "Method", f"{lp.get('method')} ({lp.get('sample_count')})",
                    f"light position: {lp.get('method')} method, {lp.get('sample_count')} samples")
            prev = row(self.tree, "Previews", str(len(s.previews)))
            for p in s.previews.values():
                rmse = p.metrics.get('rmse_codes', float('nan'))
                row(prev, p.scan_name, f"{rmse:.1f} codes", f"preview of {p.scan_name}: RMSE {rmse:.1f} codes, "
                                                            "photo vs render")
            self.tree.expandAll()
            self._fit_session_dock()
            self._select_tree_item(("region", self.active_region) if self.active_region is not None else
                                   (("scan", self.current_scan) if self.current_scan else None))
        finally:
            self.tree.blockSignals(False)

    def _session_dock_need(self) -> int:
        """The left docks' width at which the session tree's two columns fit without scrolling sideways."""
        header = self.tree.header()
        tree = (sum(max(self.tree.sizeHintForColumn(c), header.sectionSizeHint(c)) for c in (0, 1))
                + 2 * self.tree.frameWidth() + self.tree.verticalScrollBar().sizeHint().width() + 28)
        # the dock around the tree: its frame, the panel's margins
        around = self.session_dock.width() - self.tree.width() if self.session_dock.width() > self.tree.width() else 24
        return tree + around

    def _fit_session_dock(self) -> None:
        """Widen the left docks so that the session tree's two columns fit (never narrower, at most a quarter of
        the window): its cells are short, but a scan's name is its name."""
        if not self.tree.isVisible():
            return
        target = min(self._session_dock_need(), self.width() // 4)
        if target > self.session_dock.width():
            self.resizeDocks([self.session_dock], [target], Qt.Horizontal)

    def _endpoints_state(self, region) -> str:
        """What the tree says of a cylinder region's streak endpoints: picked by the user, detected by the
        last solve, or to be detected (no picks: the estimator finds them on the streak itself)."""
        if len(region.endpoints_px) == 2:
            return "2 endpoints picked"
        for c in (self.session.light_position or {}).get("cylinders", []):
            if c.get("name") == region.name and c.get("endpoints_px"):
                return f"{len(c['endpoints_px'])} endpoints {c.get('endpoints_source') or 'detected'}"
        return "endpoints: detected at solve"

    def _all_items(self, parent) -> list:
        out = []
        for i in range(parent.childCount()):
            out.append(parent.child(i))
            out += self._all_items(parent.child(i))
        return out

    def _select_tree_item(self, key) -> None:
        if key is None:
            return
        was = self.tree.blockSignals(True)
        try:
            it = self._find_item(self.tree.invisibleRootItem(), key)
            if it is not None:
                self.tree.setCurrentItem(it)
        finally:
            self.tree.blockSignals(was)

    def _find_item(self, parent, key):
        for i in range(parent.childCount()):
            c = parent.child(i)
            if c.data(0, Qt.UserRole) == key:
                return c
            found = self._find_item(c, key)
            if found is not None:
                return found
        return None

    def _on_tree_selection(self) -> None:
        items = self.tree.selectedItems()
        if not items:
            return
        key = items[0].data(0, Qt.UserRole)
        if not key:
            return
        if key[0] == "scan" and key[1] != self.current_scan:
            self.show_scan(key[1])
        elif key[0] == "region":
            r = self.session.regions.get(key[1])
            if r is None:
                return
            if r.scan_name != self.current_scan:
                self.show_scan(r.scan_name)
            self._select_region(r.id)

    def _on_tree_double_click(self, item, column) -> None:
        key = item.data(0, Qt.UserRole)
        if key and key[0] == "region":
            self.rename_region()

    def _on_tree_menu(self, pos) -> None:
        from PySide6.QtWidgets import QMenu

        item = self.tree.itemAt(pos)
        key = item.data(0, Qt.UserRole) if item is not None else None
        ids = self._export_ids_for(key)
        menu = QMenu(self)
        act = menu.addAction("Export material(s)…", lambda: self.export_dialog(ids))
        act.setEnabled(bool(ids))
        if key and key[0] == "region":
            menu.addAction("Rename…", self.rename_region)
        menu.popup(self.tree.viewport().mapToGlobal(pos))
        self._tree_menu = menu

    # ------------------------------------------------------------------ preferences and layout
    def reset_settings(self) -> None:
        self.settings.reset()
        self._fill_recent()
        self.fit_panel.show_settings(self._default_settings())
        self.log("preferences reset to their defaults")

    def central_area(self):
        """The rectangle of the views (the central widget), in window coordinates."""
        cw = self.centralWidget()
        return cw.geometry()

    # ------------------------------------------------------------------ device at start
    def connect_at_start(self, port: str = "") -> None:
        """Connect as a plain start should: ``port`` if given; else a remembered real digitizer only if it
        answers IDENTIFY with the remembered serial number (else the user is asked); else the virtual one."""
        panel = self.device_panel
        if port:
            panel.select_url(port)
            panel._on_connect()
            return
        remembered = str(self.settings.get("device/port") or "")
        serial = str(self.settings.get("device/serial") or "")
        if remembered and serial and not panel.is_virtual(remembered):
            self.log(f"trying the remembered digitizer {remembered} (serial {serial})")
            self.device.connect_to(remembered, panel.baud_spin.value(), expect_serial=serial,
                                   on_mismatch=self._on_remembered_port_mismatch)
            return
        if self.bench is not None:
            panel.select_url(self.bench.address)
            panel._on_connect()

    def _on_remembered_port_mismatch(self, message: str) -> None:
        self.log(message, level="warn")
        panel = self.device_panel
        if self.bench is None:
            panel._on_error(message + ": choose the digitizer's port and press Connect")
            return
        panel.select_url(self.bench.address)
        box = QMessageBox(QMessageBox.Question, "Which digitizer?",
                          message + ".\n\nConnect to the built-in virtual digitizer instead? (No: choose a port "
                          "in the Device tab.)", QMessageBox.Yes | QMessageBox.No, self)
        box.setObjectName("portQuestion")
        box.finished.connect(lambda r: panel._on_connect() if r == QMessageBox.Yes else
                             self.device_dock.raise_())
        self.port_question = box
        box.open()

    def _remember_device(self) -> None:
        """Remember a real digitizer's port and serial number (the virtual one is never remembered:
        its pty changes every start and may belong to another program next time)."""
        url = self.device.url if self.device.identity else ""
        # only a serial port is remembered (the start reconnects to it by its serial number)
        if url and self.device.backend == "serial" and not self.device_panel.is_virtual(url):
            self.settings.set("device/port", url)
            self.settings.set("device/serial", str(self.device.identity.get("serial_number", "")))
        elif url:
            self.settings.set("device/port", "")
            self.settings.set("device/serial", "")

    # ------------------------------------------------------------------ screenshots
    def screenshot(self) -> np.ndarray:
        """(H, W, 3) uint8 of the whole window, with the 3D view's GL content painted in."""
        img = self.grab().toImage().convertToFormat(QImage.Format_RGB888)
        if self.surface_view.isVisible() and self.surface_view.render_widget().isVisible():
            shot = np.ascontiguousarray(self.surface_view.screenshot()[..., :3])
            h, w = shot.shape[:2]
            q = QImage(shot.data, w, h, 3 * w, QImage.Format_RGB888).copy()
            gl = self.surface_view.render_widget()
            pos = gl.mapTo(self, QPoint(0, 0))
            size = gl.size()
            painter = QPainter(img)
            painter.drawImage(pos, q.scaled(size.width(), size.height()))
            painter.end()
        ptr = img.constBits()
        arr = np.frombuffer(ptr, np.uint8, img.sizeInBytes()).reshape(img.height(), img.bytesPerLine())
        return arr[:, :img.width() * 3].reshape(img.height(), img.width(), 3).copy()

    # ------------------------------------------------------------------ closing
    def closeEvent(self, event) -> None:  # noqa: N802
        if self._closed:
            event.accept()
            return
        if not self._maybe_discard():
            event.ignore()
            return
        self._closed = True
        self._autosave_timer.stop()
        if self.wizard is not None:
            self.wizard.reject()   # its scans are in the session already; this ends its tasks and 3D view
        self.settings.set("window/geometry", self.saveGeometry())
        self.settings.set("window/state", self.saveState())
        self._remember_device()
        self.settings.sync()
        self.tasks.shutdown(4.0)
        self.device.close()
        if self.bench is not None:
            self.bench.stop()
        # a clean exit needs no crash recovery
        self.autosave.clear()
        self.autosave.close()
        self.session.release()
        for view in (self.surface_view, self.preview_view, self.photo_view):
            try:
                view.close()
            except RuntimeError:
                pass
        event.accept()
