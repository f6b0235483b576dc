"""Python's cyclic garbage collector, run in the GUI thread only.

The interpreter runs a collection in whichever thread happens to allocate when a generation's
threshold is passed. When that is a worker thread (a fit, an export writing its report) and the
garbage holds Qt objects -- a closed dialog's wrappers, widgets in a reference cycle -- their C++
destructors run in the worker: Qt does not allow that, and PySide's destructor waits for the GIL
from inside the collection, so the worker hangs and every wait on it with it (seen in
tests/gui/test_day_in_lab.py: the export's report stuck in matplotlib's layout, its thread in
``QObject::~QObject`` under ``gc_collect_main``). The workstation therefore turns automatic
collection off and collects from a timer in the GUI thread, with the interpreter's own thresholds
(pyqtgraph's GarbageCollector does the same for the same reason).
"""
from __future__ import annotations

import gc
from typing import Optional

from PySide6.QtCore import QObject, QTimer

#: How often the GUI thread looks whether a generation is due (the interpreter's thresholds decide).
INTERVAL_MS = 1000


class GuiThreadCollector(QObject):
    """Automatic collection off while this lives; the due generations collected by a GUI-thread timer.

    Create it in the GUI thread; :meth:`stop` (or the end of its parent) ends the timer, and
    :meth:`stop` turns automatic collection back on if it was on before.
    """

    def __init__(self, interval_ms: int = INTERVAL_MS, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.setObjectName("gui-thread-gc")
        self._was_enabled = gc.isenabled()
        self._thresholds = gc.get_threshold()
        gc.disable()
        self._timer = QTimer(self)
        self._timer.setObjectName("gui-thread-gc")
        self._timer.timeout.connect(self.collect_due)
        self._timer.start(interval_ms)

    def collect_due(self) -> int:
        """Collect the oldest generation whose count passed its threshold (as the interpreter would).

        Returns
        -------
        the number of unreachable objects found (0 when nothing was due).
        """
        counts = gc.get_count()
        for generation in (2, 1, 0):
            if counts[generation] > self._thresholds[generation] > 0:
                return gc.collect(generation)
        return 0

    def stop(self) -> None:
        """End the timer and give collection back to the interpreter (if it had it before)."""
        self._timer.stop()
        if self._was_enabled:
            gc.enable()
