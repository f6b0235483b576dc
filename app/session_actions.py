"""The main window's session-file actions: new, open, save, save as, autosave and recovery.

:class:`SessionActions` is a mixin of :class:`~reflectlab.app.main_window.MainWindow`: it holds
File ▸ New/Open/Save/Save as/Open recent, the periodic autosave and its recovery, and the swap of
the window's :class:`~reflectlab.core.model.session.Session` for another one (asking first when
the current one has unsaved changes).  It uses the window's ``session``, ``settings``, ``autosave``,
``recent_menu``, ``confirm_close``, ``log`` and ``error``, and the view state that a new session
resets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication, QFileDialog, QMessageBox

from ..core.errors import ReflectLabError
from ..core.model.session import Session


class SessionActions:
    """File ▸ New, Open, Open recent, Save, Save as, the autosave and its recovery, mixed into the main window."""

    def _maybe_discard(self) -> bool:
        if not self.session.dirty or not self.confirm_close:
            return True
        answer = QMessageBox.question(self, "Unsaved changes", "The session has unsaved changes. Save them?",
                                      QMessageBox.Save | QMessageBox.Discard | QMessageBox.Cancel)
        if answer == QMessageBox.Save:
            return self.save_session()
        return answer == QMessageBox.Discard

    def _replace_session(self, session: Session) -> None:
        self._disconnect_session()
        if session is not self.session:
            self.session.release()
        self.session = session
        self._connect_session()
        self.undo_stack.clear()
        self._meshes.clear()
        self._geometry_prepared.clear()      # another session's scans under the same names
        if self._surface_scan is not None:
            self.surface_view.clear()
            self._surface_scan = None
        self.current_scan = None
        self.active_region = None
        self._on_light_changed()
        # the measurement, not the calibration: the newest object scan (with its regions) if there is one
        objects = [rec.name for rec in session.scans.values() if rec.kind == "object"]
        first = objects[-1] if objects else next(iter(session.scans), None)
        self.show_scan(first)
        self._update_title()

    def new_session(self) -> None:
        if self._maybe_discard():
            self._replace_session(Session())
            self.autosave.clear()
            self.log("new session")

    def open_session_dialog(self) -> None:
        if not self._maybe_discard():
            return
        path = QFileDialog.getExistingDirectory(self, "Open session folder")
        if path:
            self.open_session(path)

    def open_session(self, path) -> bool:
        try:
            session = Session.load(path)
        except Exception as exc:  # noqa: BLE001 - a bad file must never take the window down
            self.error(f"cannot open the session: {_load_error_text(exc)}")
            self.settings.remove_recent(path)
            self._fill_recent()
            return False
        self._replace_session(session)
        self.settings.add_recent(path)
        self._fill_recent()
        self.log(f"opened {path}: {len(session.scans)} scans, {len(session.regions)} regions")
        warning = session.hold(path)
        if warning:
            self.log(warning, level="warn")
        return True

    def save_session(self) -> bool:
        if self.session.path is None:
            return self.save_session_as()
        return self.save_session_to(self.session.path)

    def save_session_as(self) -> bool:
        path, _ = QFileDialog.getSaveFileName(self, "Save session as", "measurement.rlsession",
                                              "Session folder (*.rlsession);;Session archive (*.zip)")
        if not path:
            return False
        return self.save_session_to(path)

    def save_session_to(self, path) -> bool:
        """Save (on the GUI thread: the user waits for it, and the result must be on disk when it returns)."""
        QApplication.setOverrideCursor(Qt.WaitCursor)
        try:
            self.session.save(path)
        except (ReflectLabError, OSError) as exc:
            self.error(f"cannot save the session to {path}: {exc}")
            return False
        finally:
            QApplication.restoreOverrideCursor()
        self.settings.add_recent(path)
        self._fill_recent()
        self.autosave.clear()
        self.log(f"session saved to {path}")
        warning = self.session.hold(path)
        if warning:
            self.log(warning, level="warn")
        return True

    def autosave_now(self) -> Optional[Path]:
        if not self.session.dirty or self._closed:
            return None
        try:
            where = self.autosave.save(self.session)
        except (ReflectLabError, OSError) as exc:
            self.log(f"autosave failed: {exc}", level="warn")
            return None
        self.statusBar().showMessage(f"autosaved ({where.name})", 3000)
        return where

    def recover_autosave(self) -> bool:
        try:
            session = self.autosave.recover()
        except Exception as exc:  # noqa: BLE001 - a bad autosave must never take the window down
            self.error(_load_error_text(exc))
            return False
        self._replace_session(session)
        self.log("recovered the newest autosave; save it to keep it")
        return True

    def _fill_recent(self) -> None:
        self.recent_menu.clear()
        items = self.settings.recent_sessions()
        for p in items:
            a = self.recent_menu.addAction(p)
            a.triggered.connect(lambda checked=False, path=p: self._maybe_discard() and self.open_session(path))
        self.recent_menu.setEnabled(bool(items))


def _load_error_text(exc: BaseException) -> str:
    """The message of a failed open/recover: the core's own, or one line for anything unexpected."""
    if isinstance(exc, ReflectLabError):
        return str(exc)
    if isinstance(exc, OSError):
        return f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else "")
    if isinstance(exc, MemoryError):
        return "out of memory while reading it"
    if isinstance(exc, RecursionError):
        return "its data are nested too deeply"
    return f"unexpected {type(exc).__name__}: {str(exc)[:200]} (please report this)"
