"""Entry point of the workstation: ``reflectlab-gui`` and ``python -m reflectlab.app``.

With no arguments the workstation starts the built-in virtual digitizer in this
process on a pseudo-terminal, with the demo lab in front of it (the three
calibration cylinders placed), and connects to it through the real serial
protocol.  ``--port URL`` drives a real digitizer (a device path, a pty, or any
pyserial URL such as ``socket://host:5000``) instead.
"""
from __future__ import annotations

import argparse
import gc
import os
import sys
from typing import Optional, Sequence

# pyvistaqt goes through qtpy: make it use PySide6 before anything imports Qt.
os.environ.setdefault("QT_API", "pyside6")


def prepare_process() -> None:
    """The GUI process's process-wide settings, made once at start, before any window.

    Worker threads (transfer decoding, fits) run Python code too; a shorter GIL switch interval
    than the default 5 ms lets the GUI thread in sooner, which keeps event-loop gaps well under
    100 ms while they run.
    """
    sys.setswitchinterval(0.001)


def settle_startup(window=None) -> None:
    """Once the main window is built: move what start-up made out of the cyclic collector's reach.

    Everything built so far (Qt wrappers, VTK, pyqtgraph) lives as long as the window, so a full
    collection triggered by a worker's allocations would walk it and hold the GIL (and the GUI)
    for tens of milliseconds.  The 3D view of ``window`` is built after start
    (widgets/deferred_surface_view.py); its VTK wrappers are moved out of reach too, when it is built.
    """
    gc.freeze()
    if window is not None:
        window.surface_view.built.connect(gc.freeze)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="reflectlab-gui",
        description="ReflectLab workstation: measure reflectance (Rd, Rs, n) with interreflection detection. "
        "Without --port it starts the built-in virtual digitizer with the demo lab.")
    p.add_argument("session", nargs="?", help="a session folder (or .zip) to open")
    p.add_argument("--port", metavar="URL", help="the digitizer's port or pyserial URL (default: the virtual "
                   "digitizer)")
    p.add_argument("--baud", type=int, default=921600, help="line rate (default 921600)")
    p.add_argument("--sim-size", metavar="WxH", help="virtual digitizer: render the lab at this resolution "
                   "(default: the scenes' own 640x480); e.g. 320x240 for quicker scans")
    p.add_argument("--sim-quality", choices=("full", "fast"), default="full",
                   help="virtual digitizer: 'fast' renders one bounce with 16 samples instead of the scenes' own")
    p.add_argument("--sim-scene", default="calib_cylinders", help="first placement in the virtual lab")
    p.add_argument("--no-connect", action="store_true", help="do not connect at start")
    p.add_argument("--settings", metavar="INI", help="preferences file (default: the user's QSettings)")
    p.add_argument("--autosave-dir", metavar="DIR", help="where autosaves are kept")
    return p


def parse_size(text: Optional[str]):
    if not text:
        return None, None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"reflectlab-gui: error: --sim-size must be WxH, e.g. 320x240; got {text!r}")
    if w < 16 or h < 12:
        raise SystemExit(f"reflectlab-gui: error: --sim-size {text} is too small (at least 16x12)")
    return w, h


def start_bench(args: argparse.Namespace):
    """The virtual digitizer's child process, started without waiting for it (None with ``--port``).

    Started first, it boots on the other core while this process imports the GUI: the
    child's start-up is off the window's critical path (issue 15 item 5).
    """
    if args.port:
        return None
    from .process_bench import ProcessBench

    w, h = parse_size(args.sim_size)
    return ProcessBench(scene=args.sim_scene, size=(w, h) if w else None, quality=args.sim_quality,
                        baud=args.baud, wait=False)


def create_window(args: argparse.Namespace, confirm_close: bool = True, bench=None):
    """The main window for parsed arguments (starting the virtual bench if no port is given).

    ``bench``: a virtual digitizer already started by :func:`start_bench`.
    """
    if bench is None:
        bench = start_bench(args)
    from .main_window import MainWindow
    from .settings import AppSettings

    window = MainWindow(bench=bench, port=args.port or "", settings=AppSettings(args.settings),
                        autosave_dir=args.autosave_dir, session_path=args.session, confirm_close=confirm_close)
    window.device_panel.baud_spin.setValue(args.baud)
    if not args.no_connect:
        if bench is not None:
            # the window is up before the child serves: connect as a plain start does once it does
            window.device_panel.when_bench_ready(lambda: window.connect_at_start(args.port or ""))
        else:
            window.connect_at_start(args.port or "")
    return window


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    prepare_process()
    bench = start_bench(args)
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("ReflectLab")
    app.setOrganizationName("ReflectLab")
    from .gui_thread_gc import GuiThreadCollector

    GuiThreadCollector(parent=app)   # garbage with Qt objects in it is never collected in a worker thread
    window = create_window(args, bench=bench)
    settle_startup(window)
    window.show()
    return app.exec()


if __name__ == "__main__":
    raise SystemExit(main())
