"""The virtual lab bench in front of the virtual digitizer.

What a person does by hand in a real lab -- putting the three cylinders in
front of the digitizer, moving the white plate to the next distance, placing
the object -- is a *placement*: the name of the scene the next scan sees.  It
is set through the simulator-only lab-control channel, never through the
device protocol.

Rendering a full scene takes tens of seconds, so each placement is rendered
once (in a background thread, started as soon as the scene is placed) and the
resulting payload cached.  ``scan_source`` maps a scene name to a
:class:`~reflectlab.core.scan.Scan`; tests inject a small deterministic one,
the default renders the shipped scene with the virtual lab's synthesiser.
"""
from __future__ import annotations

import inspect
import threading
from dataclasses import dataclass
from typing import Callable, Dict, Optional

from ...progress import CancelToken
from ...scan import Scan
from ..payload import payload_sha256, scan_to_payload

ScanSource = Callable[..., Scan]


def synth_scan_source(scene: str, progress=None, cancel=None) -> Scan:
    """Render the shipped scene ``scene`` (a scene file path, or a placement such as ``plate_at_510mm``)."""
    from ...synth import synthesize
    from .placements import load_placement

    return synthesize(load_placement(scene), progress=progress, cancel=cancel).scan


def scan_source_for(width_px=None, height_px=None, bounces=None, samples=None):
    """A scan source rendering the shipped scenes at another size/quality (``None``: as shipped).

    Used for quicker virtual scans (``reflectlab digitizer-sim --size 320x240 --quality fast``).
    """
    if width_px is None and bounces is None and samples is None:
        return None
    overrides: dict = {}
    if width_px is not None:
        overrides["digitizer"] = {"width_px": int(width_px), "height_px": int(height_px or int(width_px) * 3 // 4)}
    render = {k: v for k, v in (("bounces", bounces), ("samples", samples)) if v is not None}
    if render:
        overrides["render"] = render

    def source(scene: str, progress=None, cancel=None) -> Scan:
        from ...synth import synthesize
        from .placements import load_placement

        return synthesize(load_placement(scene, overrides), progress=progress, cancel=cancel).scan

    return source


def _takes_progress(fn) -> bool:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.kind is p.VAR_KEYWORD or p.name == "progress" for p in params)


@dataclass
class Rendered:
    """A placement's scan as the device will send it."""

    scene: str
    scan: Scan
    payload: bytes
    sha256: bytes


class RenderJob:
    """The (possibly still running) rendering of one placement."""

    def __init__(self, scene: str, source: ScanSource, background: bool) -> None:
        self.scene = scene
        self.fraction = 0.0
        self.result: Optional[Rendered] = None
        self.error: Optional[str] = None
        self._cancel = CancelToken()
        self._done = threading.Event()
        self._source = source
        self._thread: Optional[threading.Thread] = None
        if background:
            self._thread = threading.Thread(target=self._run, name=f"render-{scene}", daemon=True)
            self._thread.start()
        else:
            self._run()

    def _progress(self, fraction: float, message: str = "") -> None:
        self.fraction = float(fraction)

    def _run(self) -> None:
        try:
            if _takes_progress(self._source):
                scan = self._source(self.scene, progress=self._progress, cancel=self._cancel)
            else:
                scan = self._source(self.scene)
            payload = scan_to_payload(scan)
            self.result = Rendered(self.scene, scan, payload, payload_sha256(payload))
        except Exception as exc:  # the device reports it as SCAN_FAILED with this text
            self.error = f"scene {self.scene!r} could not be scanned: {exc}"
        finally:
            self.fraction = 1.0
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def cancel(self) -> None:
        self._cancel.cancel()

    def join(self, timeout: Optional[float] = None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
        return self._done.is_set()


class VirtualLab:
    """The scene in front of the digitizer and the cache of rendered placements.

    Parameters
    ----------
    scan_source : callable
        ``scan_source(scene_name, progress=None, cancel=None) -> Scan``
        (a one-argument callable is accepted too).  Default:
        :func:`synth_scan_source`.
    scene : str, optional
        Initial placement.
    background : bool
        Render in a background thread (the server) or inline (state-machine tests).
    """

    def __init__(self, scan_source: Optional[ScanSource] = None, scene: Optional[str] = None,
                 background: bool = True) -> None:
        self.scan_source = scan_source or synth_scan_source
        self.background = background
        self._lock = threading.Lock()
        self._jobs: Dict[str, RenderJob] = {}
        self.scene: Optional[str] = None
        if scene:
            self.place(scene)

    def place(self, scene: str) -> None:
        """Put ``scene`` in front of the digitizer; start rendering it if not cached."""
        with self._lock:
            self.scene = str(scene)
            job = self._jobs.get(self.scene)
            if job is None or (job.done() and job.error is not None):
                self._jobs[self.scene] = RenderJob(self.scene, self.scan_source, self.background)

    def clear(self) -> None:
        """Take everything away: the next scan sees nothing."""
        with self._lock:
            self.scene = None

    def job(self) -> Optional[RenderJob]:
        """The rendering of the current placement (``None`` if nothing is placed)."""
        with self._lock:
            return self._jobs.get(self.scene) if self.scene else None

    def cached(self) -> list:
        """Scene names whose rendering finished."""
        with self._lock:
            return [name for name, job in self._jobs.items() if job.done() and job.result is not None]

    def close(self, timeout: float = 5.0) -> None:
        """Cancel and join rendering threads."""
        with self._lock:
            jobs = list(self._jobs.values())
        for job in jobs:
            job.cancel()
        for job in jobs:
            job.join(timeout)
