"""Which digitizer a start connects to, and the port list (issue 14, item 2).

Two virtual digitizers run at once, as on a shared machine: the workstation's own and "another
program's" (another serial number) on another pty.
"""
from __future__ import annotations

import socket
import threading
from dataclasses import replace

import pytest
from PySide6.QtWidgets import QMessageBox

from reflectlab.app.device_panel import VirtualBench, scan_source_for
from reflectlab.app.main_window import MainWindow

SOURCE = dict(width_px=32, height_px=24, bounces=1, samples=4)


@pytest.fixture
def other_device():
    """Another program's digitizer on this machine: serial OTHER-42."""
    bench = VirtualBench(scene="calib_cylinders", scan_source=scan_source_for(**SOURCE), scan_seconds=0.2)
    bench.sim.device.info = replace(bench.sim.device.info, serial_number="OTHER-42")
    yield bench
    bench.stop()


def _window(qtbot, app_settings, tmp_path):
    bench = VirtualBench(scene="calib_cylinders", scan_source=scan_source_for(**SOURCE), scan_seconds=0.2)
    w = MainWindow(bench=bench, settings=app_settings, autosave_dir=tmp_path / "autosave", confirm_close=False)
    qtbot.addWidget(w)
    w.show()
    qtbot.waitExposed(w)
    return w


def _connected(qtbot, w, timeout=15000):
    qtbot.waitUntil(lambda: w.device.connected and w.device.identity is not None and not w.device.busy,
                    timeout=timeout)


def test_a_plain_start_connects_to_the_virtual_digitizer_not_a_stale_port(qtbot, app_settings, tmp_path,
                                                                           other_device):
    # the last session used a virtual digitizer whose pty now belongs to the other program: not remembered
    app_settings.set("device/port", "")
    w = _window(qtbot, app_settings, tmp_path)
    try:
        w.connect_at_start()
        _connected(qtbot, w)
        assert w.device.url == w.bench.address and w.device.identity["serial_number"] == "VD910-0001"
        label = w.device_panel.port_combo.itemText(0)
        assert w.bench.address in label and "virtual digitizer" in label
        w.close()
        assert app_settings.get("device/port") == ""   # the virtual digitizer's pty is never remembered
    finally:
        w.close()


def test_a_remembered_port_is_used_only_if_it_identifies_as_the_remembered_device(qtbot, app_settings, tmp_path,
                                                                                 other_device):
    app_settings.set("device/port", other_device.address)
    app_settings.set("device/serial", "OTHER-42")
    w = _window(qtbot, app_settings, tmp_path)
    try:
        w.connect_at_start()
        _connected(qtbot, w)
        assert w.device.url == other_device.address and w.device.identity["serial_number"] == "OTHER-42"
        w.close()
        assert app_settings.get("device/port") == other_device.address
    finally:
        w.close()
    # now it identifies as someone else: not used, the user is asked, Yes connects to the virtual one
    app_settings.set("device/serial", "MINE-7")
    w = _window(qtbot, app_settings, tmp_path)
    try:
        w.connect_at_start()
        qtbot.waitUntil(lambda: w.port_question is not None and w.port_question.isVisible(), timeout=15000)
        text = w.port_question.text()
        assert "OTHER-42" in text and "MINE-7" in text and "virtual digitizer" in text
        assert not w.device.connected or w.device.identity is None
        w.port_question.done(QMessageBox.Yes)
        _connected(qtbot, w)
        assert w.device.url == w.bench.address
    finally:
        w.close()


def test_a_choice_from_the_list_takes_even_while_another_port_is_being_tried(qtbot, app_settings, tmp_path):
    # a port that accepts the connection and never answers (another program's device that ignores us)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    conns = []
    stop = threading.Event()

    def accept():
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                conns.append(server.accept()[0])
            except OSError:
                pass

    t = threading.Thread(target=accept, name="silent-port")
    t.start()
    w = _window(qtbot, app_settings, tmp_path)
    try:
        silent = f"socket://127.0.0.1:{server.getsockname()[1]}"
        panel = w.device_panel
        panel.port_combo.setEditText(silent)
        assert panel.current_url() == silent   # typed text is taken as typed
        panel._on_connect()
        qtbot.waitUntil(lambda: w.device.busy, timeout=5000)
        panel.port_combo.setCurrentIndex(0)    # the user picks the virtual digitizer from the list
        assert panel.current_url() == w.bench.address
        panel._on_connect()
        _connected(qtbot, w, 30000)
        assert w.device.url == w.bench.address
    finally:
        w.close()
        stop.set()
        t.join()
        for c in conns:
            c.close()
        server.close()
