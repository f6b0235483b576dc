"""The workstation's default virtual digitizer runs as a child process.

Rendering a new placement of the virtual lab happens in the child, so the GUI's
event loop does not stall while it renders (in-process it did, ~140 ms at
320x240), and the child is gone when the bench stops.
"""
from __future__ import annotations

import time

from PySide6.QtCore import Qt

from reflectlab.app.main import settle_startup
from reflectlab.app.device_panel import ProcessBench
from reflectlab.app.main_window import MainWindow
from reflectlab.core.digitizer import DigitizerDriver
from test_workstation import StallMeter


def test_child_process_bench_speaks_the_protocol_and_the_lab_channel():
    bench = ProcessBench(scene="calib_cylinders", size=(64, 48), quality="fast", scan_seconds=0.2)
    try:
        assert bench.address.startswith("/dev/")
        assert bench.placement == "calib_cylinders"
        assert bench.control("plate 2").startswith("ok")
        assert bench.placement.startswith("plate_2")
        assert bench.wait_rendered(120).startswith("ok rendered")
        drv = DigitizerDriver(bench.address)
        try:
            drv.connect()
            assert drv.identify().model
            scan = drv.acquire()
            assert scan.shape == (48, 64)
        finally:
            drv.close()
    finally:
        proc = bench._proc
        bench.stop()
    assert proc.poll() is not None


def test_placing_an_object_does_not_stall_the_gui(qtbot, app_settings, tmp_path):
    bench = ProcessBench(scene="calib_cylinders", size=(320, 240), quality="fast", scan_seconds=0.2)
    w = MainWindow(bench=bench, settings=app_settings, autosave_dir=tmp_path / "a", confirm_close=False)
    settle_startup(w)   # as the workstation's start does
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    qtbot.wait(1500)  # let the window's first (software-GL) frames pass: start-up is not what is measured
    with StallMeter() as meter:
        assert bench.control("object paper_pair").startswith("ok")
        t0 = time.perf_counter()
        # the child renders while the GUI keeps ticking
        while time.perf_counter() - t0 < 1.5:
            qtbot.wait(20)
    meter.check("a placement render in the child")
    assert bench.wait_rendered(120).startswith("ok rendered paper_pair")
    proc = bench._proc
    w.close()
    qtbot.waitUntil(lambda: proc.poll() is not None, timeout=10000)


def test_the_child_starts_without_waiting_and_the_window_connects_when_it_is_ready(qtbot, app_settings, tmp_path):
    # reflectlab-gui's start-up (issue 15 item 5): the child is started first, the window is up
    # before the child serves, and connects once it does.
    from reflectlab.app import process_bench
    from reflectlab.app.main import build_parser, create_window, start_bench
    from reflectlab.core.digitizer.sim import TOKEN_ENV

    assert process_bench.TOKEN_ENV == TOKEN_ENV
    args = build_parser().parse_args(["--settings", str(tmp_path / "s.ini"), "--sim-size", "64x48",
                                      "--sim-quality", "fast", "--autosave-dir", str(tmp_path / "a")])
    bench = start_bench(args)
    assert isinstance(bench, ProcessBench)
    w = create_window(args, confirm_close=False, bench=bench)
    settle_startup(w)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitUntil(lambda: w.device_panel.controller.identity is not None, timeout=60000)
    assert w.device_panel.current_url() == bench.address
    # the 3D view is built once VTK is in, and any use builds it at once
    assert w.surface_view.has_mesh() is False and w.surface_view.is_built()
    proc = bench._proc
    w.close()
    qtbot.waitUntil(lambda: proc.poll() is not None, timeout=10000)
