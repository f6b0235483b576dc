"""The virtual digitizer as a child process (the workstation's default bench).

A module of its own, light to import (no Qt, no numpy): ``reflectlab-gui`` starts
the child first, so that it boots on the other core while the GUI imports
(issue 15 item 5).  :mod:`reflectlab.app.device_panel` re-exports it.
"""
from __future__ import annotations

import os

# The name of the environment variable that hands the child its lab-control token; the same
# string as core.digitizer.sim.server.TOKEN_ENV (tests/gui/test_process_bench.py checks),
# written out so that starting the child imports nothing heavy.
TOKEN_ENV = "REFLECTLAB_LAB_TOKEN"

def pty_available() -> bool:
    """Whether this system has pseudo-terminals (POSIX); elsewhere the virtual digitizer is served on TCP."""
    if not hasattr(os, "openpty"):
        return False
    try:
        import termios  # noqa: F401
        import tty  # noqa: F401
    except ImportError:
        return False
    return True


def _child_setup() -> None:
    """In the simulator child before exec: lower its priority, and end it if the GUI dies."""
    os.nice(10)
    try:  # Linux: SIGTERM when the parent exits, so a killed GUI leaves no simulator behind
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class ProcessBench:
    """The virtual digitizer as a child process (``reflectlab digitizer-sim``) on a pty (TCP where there is none).

    The default bench of the workstation: the virtual lab renders each new
    placement in the child, so its rendering never competes with the GUI for
    this process's interpreter lock (in-process, a 320x240 placement stalled the
    event loop ~140 ms). The GUI talks to it exactly as to a real digitizer
    (the serial protocol on the pty) plus the simulator-only lab-control channel
    (TCP on 127.0.0.1).

    Parameters
    ----------
    scene : str, the first placement.
    size : (W, H) or None, render resolution (None: the scenes' own).
    quality : "full" or "fast" (one bounce, 16 samples).
    baud : int; scan_seconds : float, busy time of a fine scan.
    scene_dir : path, optional, a folder of scene files the lab-control channel may place by name.
    wait : bool, wait here until the child serves (False: see :meth:`ready`, :meth:`wait_ready`).
    """

    def __init__(self, scene: str = "calib_cylinders", size=None, quality: str = "full", baud: int = 921600,
                 scan_seconds: float = 2.5, start_timeout_s: float = 60.0, scene_dir=None,
                 wait: bool = True) -> None:
        import secrets
        import subprocess
        import sys
        import tempfile
        import time

        self._log = tempfile.TemporaryFile(mode="w+", encoding="utf-8")
        # Windows has no pseudo-terminals: there the child serves the same protocol on a local TCP
        # port (socket://127.0.0.1:N), which the driver opens like any pyserial URL.
        where = ["--pty"] if pty_available() else ["--tcp", "127.0.0.1:0"]
        cmd = [sys.executable, "-m", "reflectlab.core.cli", "digitizer-sim", *where, "--scene", scene,
               "--baud", str(int(baud)), "--control", "127.0.0.1:0", "--scan-seconds", str(float(scan_seconds)),
               "--quality", quality]
        if size is not None:
            cmd += ["--size", f"{int(size[0])}x{int(size[1])}"]
        if scene_dir is not None:
            cmd += ["--scene-dir", str(scene_dir)]
        # the lab-control port's per-run token: handed to the child in its environment (not on
        # its command line, which every local user can read), sent on every control connection
        self._token = secrets.token_urlsafe(24)
        env = {**os.environ, TOKEN_ENV: self._token}
        # stdout to a file, not a pipe: nobody reads it after start-up, and a full pipe would block the child.
        # The child renders at a lower priority: on a 2-core machine its render threads would
        # otherwise take the cores from the GUI, which must stay responsive.
        self._proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      env=env, preexec_fn=_child_setup if hasattr(os, "nice") else None)
        self.baud = baud
        self._address = self._control = ""
        self._deadline = time.monotonic() + start_timeout_s
        self._placement = scene
        if wait:
            self.wait_ready()

    def ready(self) -> bool:
        """True once the child serves its pty and its lab-control channel (never blocks)."""
        if not (self._address and self._control) and self._log is not None:
            self._log.seek(0)
            for line in self._log.read().splitlines():
                served = [k for k in ("PTY", "TCP") if f"serving on {k} " in line]
                if served:
                    self._address = line.split(f"serving on {served[0]} ", 1)[1].split()[0]
                elif "lab control (simulator only) on " in line:
                    self._control = line.rsplit(" ", 1)[1]
        return bool(self._address and self._control)

    def check_alive(self) -> None:
        """Raise :class:`RuntimeError` (with the child's last output) if the child ended or timed out."""
        import time

        if not self.ready() and (self._proc.poll() is not None or time.monotonic() > self._deadline):
            self._log.seek(0)
            out = self._log.read()[-800:]
            self.stop()
            raise RuntimeError(f"the virtual digitizer did not start (reflectlab digitizer-sim): "
                               f"{out or 'no output'}")

    def wait_ready(self) -> None:
        """Block until the child is ready (started with ``wait=False``, e.g. while the GUI imports).

        Raises
        ------
        RuntimeError
            The child ended or did not start in time (its last output in the message).
        """
        import time

        while not self.ready():
            self.check_alive()
            time.sleep(0.02)

    @property
    def address(self) -> str:
        self.wait_ready()
        return self._address

    @property
    def placement(self) -> str:
        return self._placement

    def control(self, command: str) -> str:
        """One lab-control command (``cylinders``, ``plate K``, ``object NAME``, ...); returns the reply."""
        from ..core.digitizer.sim import lab_control

        self.wait_ready()
        try:
            reply = lab_control(self._control, command, timeout_s=30.0, token=self._token)
        except OSError as exc:
            return f"error the virtual digitizer's lab-control channel did not answer ({exc})"
        if reply.startswith("ok"):
            scene = lab_control(self._control, "scene", timeout_s=10.0, token=self._token)
            if scene.startswith("ok "):
                self._placement = "" if scene[3:].strip() == "-" else scene[3:].strip()
        return reply

    def wait_rendered(self, timeout_s: float = 600.0) -> str:
        """Block until the current placement is rendered (``ok rendered SCENE`` or an error)."""
        from ..core.digitizer.sim import lab_control

        self.wait_ready()
        return lab_control(self._control, f"wait-rendered {timeout_s:g}", timeout_s=timeout_s + 30.0,
                           token=self._token)

    def stop(self) -> None:
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5.0)
            except Exception:
                proc.kill()
                proc.wait(5.0)
        log = getattr(self, "_log", None)
        if log is not None:
            log.close()
            self._log = None
