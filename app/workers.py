"""Long work off the GUI thread: scans, transfers, fits, renders.

A :class:`Task` runs ``fn(ctx)`` in its own :class:`QThread`.  ``ctx`` carries a
core-style progress callable (``ctx.progress(fraction, message)``), a
:class:`~reflectlab.core.progress.CancelToken` (``ctx.cancel``) that core
functions check between chunks, and ``ctx.publish(obj)`` for intermediate
results (a progressive render).  The task's signals arrive on the GUI thread:
``progressed(fraction, message)``, ``published(obj)``, ``succeeded(result)``,
``failed(message)``, ``cancelled()``, ``done()`` (always last).

Workers return numpy arrays and core results only; VTK and widgets are touched
by the slots on the GUI thread.  Progress is throttled (at most every 50 ms) so
that a chatty core function cannot flood the event loop.

:class:`TaskManager` owns the running tasks: the status bar shows its
progress, its ``cancel_all`` is the Cancel button, and ``shutdown`` (called
when the window closes) cancels everything and waits for the threads.
"""
from __future__ import annotations

import time
import traceback
import weakref
from typing import Callable, List, Optional

from PySide6.QtCore import QObject, QThread, Signal

from ..core.errors import Cancelled, ReflectLabError
from ..core.progress import CancelToken

#: Every QThread this module started (tests check that none outlives its test).
_ALL_THREADS: "weakref.WeakSet[QThread]" = weakref.WeakSet()


class TaskContext:
    """What a task function gets: ``progress``, ``cancel``, ``publish``."""

    def __init__(self, task: "Task") -> None:
        self._task = task
        self.cancel = task.token
        self._last = 0.0

    def progress(self, fraction: float, message: str = "") -> None:
        now = time.monotonic()
        if fraction >= 1.0 or now - self._last >= 0.05:
            self._last = now
            self._task.progressed.emit(float(fraction), str(message))

    def publish(self, obj) -> None:
        self._task.published.emit(obj)


class _Thread(QThread):
    def __init__(self, task: "Task") -> None:
        super().__init__()
        self._task = task
        self.setObjectName(f"task:{task.name}")

    def run(self) -> None:  # runs in the new thread
        self._task._run()


class Task(QObject):
    """One piece of long work in its own thread (see the module docstring)."""

    progressed = Signal(float, str)
    published = Signal(object)
    succeeded = Signal(object)
    failed = Signal(str)
    cancelled = Signal()
    done = Signal()

    def __init__(self, name: str, fn: Callable[[TaskContext], object], parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.name = name
        self.fn = fn
        self.token = CancelToken()
        self.result = None
        self.error: Optional[str] = None
        self._thread: Optional[_Thread] = None

    def start(self) -> "Task":
        self._thread = _Thread(self)
        _ALL_THREADS.add(self._thread)
        self._thread.finished.connect(self._on_finished)
        self._thread.start()
        return self

    def _run(self) -> None:
        ctx = TaskContext(self)
        try:
            self.result = self.fn(ctx)
        except Cancelled:
            self.error = "cancelled"
            self.cancelled.emit()
        except ReflectLabError as exc:
            self.error = str(exc)
            self.failed.emit(str(exc))
        except Exception as exc:  # an unexpected bug: show it in words, keep the trace in the log
            self.error = f"{type(exc).__name__}: {exc}"
            self.failed.emit(f"internal error in {self.name}: {type(exc).__name__}: {exc}\n"
                             + traceback.format_exc(limit=6))
        else:
            if self.token.cancelled:
                self.cancelled.emit()
            else:
                self.succeeded.emit(self.result)

    def _on_finished(self) -> None:
        # GUI thread: the thread has ended; release it before telling anyone
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.wait()
            thread.deleteLater()
        self.done.emit()

    def cancel(self) -> None:
        self.token.cancel()

    def is_running(self) -> bool:
        return self._thread is not None and self._thread.isRunning()

    def wait(self, timeout_s: float) -> bool:
        """Block until the thread ends (GUI thread only at shutdown); True if it did."""
        thread = self._thread
        if thread is None:
            return True
        return thread.wait(int(max(0.0, timeout_s) * 1000))


class TaskManager(QObject):
    """The running tasks; signals ``busy(bool)`` and ``progressed(name, fraction, message)``."""

    busy = Signal(bool)
    progressed = Signal(str, float, str)

    def __init__(self, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.tasks: List[Task] = []
        self.closing = False

    def run(self, name: str, fn: Callable[[TaskContext], object], *, on_success: Optional[Callable] = None,
            on_error: Optional[Callable] = None, on_cancel: Optional[Callable] = None,
            on_publish: Optional[Callable] = None, on_progress: Optional[Callable] = None,
            on_done: Optional[Callable] = None) -> Task:
        """Start ``fn`` in a worker thread and connect the callbacks (called on the GUI thread)."""
        if self.closing:
            raise ReflectLabError("the window is closing; no new work is started")
        task = Task(name, fn, self)
        task.progressed.connect(lambda f, m, n=name: self.progressed.emit(n, f, m))
        if on_progress:
            task.progressed.connect(on_progress)
        if on_success:
            task.succeeded.connect(on_success)
        if on_error:
            task.failed.connect(on_error)
        if on_cancel:
            task.cancelled.connect(on_cancel)
        if on_publish:
            task.published.connect(on_publish)
        task.done.connect(lambda t=task: self._finished(t))
        if on_done:
            task.done.connect(on_done)
        was_busy = bool(self.tasks)
        self.tasks.append(task)
        task.start()
        if not was_busy:
            self.busy.emit(True)
        return task

    def _finished(self, task: Task) -> None:
        if task in self.tasks:
            self.tasks.remove(task)
        task.deleteLater()
        if not self.tasks:
            self.busy.emit(False)

    def running(self, name: Optional[str] = None) -> List[Task]:
        return [t for t in self.tasks if name is None or t.name == name]

    def cancel_all(self) -> None:
        for t in list(self.tasks):
            t.cancel()

    def shutdown(self, timeout_s: float = 4.0) -> bool:
        """Cancel every task and wait for the threads (at most ``timeout_s`` in all)."""
        self.closing = True
        self.cancel_all()
        deadline = time.monotonic() + timeout_s
        ok = True
        for t in list(self.tasks):
            ok = t.wait(deadline - time.monotonic()) and ok
        return ok


# ---------------------------------------------------------------------------- jobs
# Plain functions run by tasks: core calls in, numpy and core results out.

def mesh_job(scan):
    """(vertices_mm, faces, vertex_rgb uint8, pixel_of_vertex, shape) of a scan, for SurfaceView.set_mesh."""
    import numpy as np

    from ..core.surface.grid_mesh import mesh_from_grid

    mesh = mesh_from_grid(scan.points_mm, scan.valid(), scan.viewpoint_mm)
    pv = mesh.pixel_of_vertex
    rgb = display_rgb(scan.image)[pv[:, 0], pv[:, 1]]
    return mesh.vertices_mm, mesh.faces, np.ascontiguousarray(rgb), pv, scan.shape


def display_rgb(image):
    """An RGB image as 8-bit codes for display (16-bit scans are scaled)."""
    import numpy as np

    from ..core.io.imageio import display_rgb8

    if image.dtype == np.uint8:
        return image
    if image.dtype == np.float32:
        return display_rgb8(image)   # an HDR scan's linear image: shown as its reference exposure
    return (image.astype(np.float64) / 257.0 + 0.5).clip(0, 255).astype(np.uint8)


def render_preview(scan, region_materials, light, *, bounces: int = 3, samples: int = 64,
                   max_samples: int = 1024, ctx: Optional[TaskContext] = None):
    """Render ``scan``'s surface with the fitted materials, progressively (core.pipelines.preview.preview_frames).

    Parameters
    ----------
    scan : Scan
    region_materials : list of (mask (H, W) bool, Material); a pixel takes the first region holding it,
        pixels in no region render black (no material: they emit nothing and still block light).
    light : Light with attenuation.
    bounces, samples, max_samples : orders of interreflection; gather directions per receiver in the
        first frame and in the last (each frame doubles them).

    Every frame but the last is published through ``ctx.publish`` as
    ``(rgb uint8, rendered (H, W) bool, fraction of the schedule, metrics dict)``.

    Returns
    -------
    reflectlab.core.model.session.Preview
    """
    from ..core.pipelines.preview import preview_frames
    from ..core.model.session import Preview

    last = None
    for frame in preview_frames(scan, list(region_materials), light, bounces=bounces, samples=samples,
                                max_samples=max_samples, progress=ctx.progress if ctx else None,
                                cancel=ctx.cancel if ctx else None):
        last = frame
        if ctx is not None and not frame.final:
            fraction = frame.metrics["samples"] / max(int(max_samples), 1)
            ctx.publish((display_rgb(frame.codes), frame.rendered, fraction, dict(frame.metrics)))
    return Preview(scan.meta.scan_id, last.total, display_rgb(last.codes), dict(last.metrics))


def interreflection_fraction(interreflection_map, intensity):
    """(H, W) float: the modelled interreflection as a percentage of the observed intensity, in the
    channel where that share is largest (a dark channel beside a bright neighbour shows); NaN where no
    estimate exists or nothing was observed."""
    import numpy as np

    imap = np.asarray(interreflection_map, np.float64)
    obs = np.asarray(intensity, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(obs > 0, imap / obs, np.nan)
    has = np.isfinite(frac).any(axis=2)
    out = np.full(frac.shape[:2], np.nan)
    out[has] = 100.0 * np.nanmax(frac[has], axis=1)
    return out
