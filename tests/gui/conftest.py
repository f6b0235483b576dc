"""GUI test frame: PySide6 through qtpy, a real X display (pytest-xvfb), and leak checks.

The autouse fixture ``no_leftovers`` fails any test that leaves behind a
running QThread, a thread-pool job, an active QTimer, a visible top-level
window or a Python thread that it started.
"""
from __future__ import annotations

import gc
import os
import threading
import time

os.environ.setdefault("QT_API", "pyside6")
# VTK needs a GL context: the tests run on the X display pytest-xvfb starts, never offscreen.
if os.environ.get("QT_QPA_PLATFORM") == "offscreen":
    del os.environ["QT_QPA_PLATFORM"]

import pytest  # noqa: E402


def _process_events(app, rounds: int = 3) -> None:
    from PySide6.QtCore import QCoreApplication, QEvent

    for _ in range(rounds):
        app.processEvents()
        QCoreApplication.sendPostedEvents(None, QEvent.DeferredDelete)


def _leftovers(before_threads: set) -> list:
    import shiboken6
    from PySide6.QtCore import QThread, QThreadPool, QTimer
    from PySide6.QtWidgets import QApplication

    problems = []
    app = QApplication.instance()
    # A _DummyThread stands for a thread Python did not start (a QThread that called
    # into Python); those are covered by the QThread check below.
    threads = [t for t in threading.enumerate() if t not in before_threads and t.is_alive()
               and not isinstance(t, threading._DummyThread)]
    if threads:
        problems.append("Python threads left running: " + ", ".join(t.name for t in threads))
    if QThreadPool.globalInstance().activeThreadCount():
        problems.append(f"{QThreadPool.globalInstance().activeThreadCount()} thread-pool jobs still running")
    qthreads, timers = [], []
    for obj in gc.get_objects():
        try:
            if isinstance(obj, QThread):
                if shiboken6.isValid(obj) and obj.isRunning() and obj is not app.thread():
                    qthreads.append(obj.objectName() or repr(obj))
            elif isinstance(obj, QTimer):
                if shiboken6.isValid(obj) and obj.isActive():
                    timers.append(obj.objectName() or f"QTimer({obj.interval()} ms, parent "
                                  f"{type(obj.parent()).__name__ if obj.parent() else None})")
        except (RuntimeError, ReferenceError):
            continue
    if qthreads:
        problems.append("QThreads still running: " + ", ".join(qthreads))
    if timers:
        problems.append("QTimers still active: " + ", ".join(timers))
    if app is not None:
        windows = [w for w in app.topLevelWidgets() if shiboken6.isValid(w) and w.isVisible()]
        if windows:
            problems.append("top-level windows left open: " + ", ".join(
                f"{type(w).__name__} {w.windowTitle()!r}" for w in windows))
    return problems


@pytest.fixture(autouse=True, scope="session")
def gui_process():
    """The process-wide settings the workstation's start makes (app.main.prepare_process), once."""
    from reflectlab.app.main import prepare_process

    prepare_process()
    yield


@pytest.fixture(autouse=True)
def no_leftovers():
    """Fail the test if it leaves threads, thread-pool jobs, timers or windows behind."""
    before = set(threading.enumerate())
    yield
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance()
    deadline = time.monotonic() + 3.0
    while True:
        if app is not None:
            _process_events(app)
        gc.collect()
        problems = _leftovers(before)
        if not problems or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    if problems:
        pytest.fail("the test left things behind:\n  " + "\n  ".join(problems), pytrace=False)


@pytest.fixture(autouse=True)
def gui_thread_gc(no_leftovers, qapp):
    """The cyclic collector in the GUI thread only, as the workstation runs it (app/gui_thread_gc.py).

    Requests ``no_leftovers`` so that its timer is stopped before that fixture looks for active ones.
    """
    from reflectlab.app.gui_thread_gc import GuiThreadCollector

    collector = GuiThreadCollector()
    yield collector
    collector.stop()
    collector.deleteLater()


@pytest.fixture
def app_settings(tmp_path):
    from reflectlab.app.settings import AppSettings

    return AppSettings(str(tmp_path / "settings.ini"))
