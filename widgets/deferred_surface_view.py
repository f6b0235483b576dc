"""DeferredSurfaceView: the 3D view's place in the window, filled once VTK is imported.

Importing pyvista, pyvistaqt and VTK takes about a second on a quiet 2-core
machine -- half of the workstation's start-up (issue 15 item 5).  The window
does not wait for it: this widget stands where the
:class:`~reflectlab.widgets.surface_view.SurfaceView` goes, shows "3D view:
loading", imports the VTK modules in a background thread (:meth:`start_loading`;
imports only -- no widget is created off the GUI thread), and builds the real
view on the GUI thread when they are in.

Everything else is the SurfaceView's: its signals (``pointPicked``,
``selectionEdited``) are re-emitted here, and any attribute this widget does
not have is the view's (:meth:`view` builds it at once, waiting for the
import, if it is needed before the background import is done).
"""
from __future__ import annotations

import threading
from typing import Optional

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget


def _import_vtk_modules(extra=()) -> None:
    import importlib

    import reflectlab.widgets.surface_view  # noqa: F401  (pyvista, pyvistaqt, VTK)

    for name in extra:
        importlib.import_module(name)


class DeferredSurfaceView(QWidget):
    """A :class:`SurfaceView` built after the window is up (see the module docstring)."""

    pointPicked = Signal(int, int, object)
    selectionEdited = Signal(object, str)
    #: the real view is built (process-wide settings that follow from it are the application's, app/main.py)
    built = Signal()
    _imported = Signal()

    def __init__(self, parent: Optional[QWidget] = None) -> None:
        super().__init__(parent)
        self._real = None
        self._thread: Optional[threading.Thread] = None
        self._import_error: Optional[BaseException] = None
        self._closed = False
        self.extra_modules: tuple = ()
        # The view's key, a label the application lays out beside the view (SurfaceView.legend_label):
        # here from the start, handed to the view when it is built.
        self.legend_label = QLabel("")
        self.legend_label.setObjectName("surfaceLegend")
        self.legend_label.setWordWrap(True)
        self.legend_label.setTextFormat(Qt.TextFormat.RichText)
        self.legend_label.setFixedHeight(2 * self.legend_label.fontMetrics().lineSpacing() + 4)
        self._layout = QVBoxLayout(self)
        self._layout.setContentsMargins(0, 0, 0, 0)
        self._placeholder = QLabel("3D view: loading")
        self._placeholder.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self._layout.addWidget(self._placeholder)
        # queued: the import thread emits, the GUI thread builds
        self._imported.connect(self._on_imported, Qt.ConnectionType.QueuedConnection)

    def start_loading(self) -> None:
        """Import the VTK modules in a background thread; the view is built when they are in.

        :attr:`extra_modules` are imported in the same thread afterwards (modules the first
        fit would otherwise import in its worker, holding the GIL away from the GUI).
        """
        if self._thread is not None or self._real is not None or self._closed:
            return      # (a window closed before its start-up timer fired builds no view)

        def work():
            try:
                _import_vtk_modules(tuple(self.extra_modules))
            except BaseException as exc:  # shown when the view is needed
                self._import_error = exc
            try:
                self._imported.emit()
            except RuntimeError:
                pass    # the widget was deleted while the modules were imported: there is no view to build

        self._thread = threading.Thread(target=work, name="import-vtk", daemon=True)
        self._thread.start()

    def is_built(self) -> bool:
        return self._real is not None

    def view(self):
        """The real :class:`SurfaceView` (built now if it is not yet)."""
        if self._real is None:
            if self._thread is not None:
                self._thread.join()
            if self._import_error is not None:
                raise self._import_error
            from PySide6.QtWidgets import QApplication

            from .surface_view import SurfaceView

            before = QApplication.focusWidget()
            real = SurfaceView(self)
            own_label, real.legend_label = real.legend_label, self.legend_label
            own_label.deleteLater()
            real.pointPicked.connect(self.pointPicked.emit)
            real.selectionEdited.connect(self.selectionEdited.emit)
            self._layout.removeWidget(self._placeholder)
            self._placeholder.deleteLater()
            self._layout.addWidget(real)
            self._real = real
            self.built.emit()
            # The interactor must not take the keyboard from where the user is (its key handling
            # would swallow the window's single-key tool shortcuts).
            # (Its native GL window, created now, also takes the window's activation on X11.)
            win = self.window()
            if win.isVisible() and QApplication.activeWindow() is not win:
                win.activateWindow()
            now = QApplication.focusWidget()
            if now is not before and (now is None or now is real or real.isAncestorOf(now)):
                if before is not None:
                    before.setFocus()
                elif now is not None:
                    now.clearFocus()
        return self._real

    def _on_imported(self) -> None:
        if not self._closed and self._real is None:
            self.view()

    def __getattr__(self, name: str):
        # Only for names this widget (and QWidget) does not have: they are the view's.
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.view(), name)

    def close(self) -> bool:
        """Release the view's VTK context (if it was built) and close.

        A window closed within its first second waits here for the VTK import to end (bounded), so
        that no thread of the window outlives it.
        """
        self._closed = True
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=60.0)
        if self._real is not None:
            self._real.close()
        return super().close()
