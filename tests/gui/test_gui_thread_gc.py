"""The cyclic garbage collector runs in the GUI thread only while the workstation runs (app/gui_thread_gc.py).

A worker that makes garbage holding Qt objects must never be the thread that collects it: a Qt
object destroyed by a collection in a worker had hung the day-in-the-lab walk (the export's
thread waiting for the GIL inside ``QObject::~QObject``).
"""
from __future__ import annotations

import gc
import threading

from PySide6.QtCore import QObject

from reflectlab.app.gui_thread_gc import GuiThreadCollector


class _Cycle:
    """A reference cycle holding a Qt object: only the cyclic collector frees it."""

    def __init__(self):
        self.me = self
        self.qt = QObject()


def _collecting_threads():
    """(list of the threads' names in which collections start, the gc callback to remove afterwards)."""
    names = []

    def note(phase, _info):
        if phase == "start":
            names.append(threading.current_thread().name)

    gc.callbacks.append(note)
    return names, note


def test_garbage_made_in_a_worker_is_collected_in_the_gui_thread(qtbot, gui_thread_gc):
    names, note = _collecting_threads()
    try:
        alive = []

        def work():
            # far more cyclic garbage than generation 0's threshold: the interpreter would collect in here
            for _ in range(20 * gc.get_threshold()[0]):
                _Cycle()
            alive.append(_Cycle())
            alive.clear()

        worker = threading.Thread(target=work, name="worker")
        worker.start()
        worker.join(30)
        assert not worker.is_alive()
        assert "worker" not in names, names           # no collection in the worker
        assert gc.get_count()[0] > gc.get_threshold()[0]
        # the GUI thread's timer collects what is due
        qtbot.waitUntil(lambda: gc.get_count()[0] < gc.get_threshold()[0], timeout=10000)
        assert names and set(names) == {threading.main_thread().name}, names
    finally:
        gc.callbacks.remove(note)


def test_stopping_gives_collection_back_to_the_interpreter(qtbot):
    assert not gc.isenabled()                         # the autouse fixture's collector runs
    inner = GuiThreadCollector()
    assert inner.collect_due() >= 0 and not gc.isenabled()
    inner.stop()
    assert not gc.isenabled()                         # it was off when this one started: it stays off
    inner.deleteLater()
