"""The virtual digitizer: a deterministic device state machine (``device``), the virtual
lab bench in front of it (``lab``), and its pty/TCP server with the simulator-only
lab-control channel (``server``)."""
from .device import VirtualDigitizer
from .lab import SceneCatalog, VirtualLab, scan_source_for, synth_scan_source
from .server import TOKEN_ENV, DigitizerSimulator, LabControlServer, PtyTransport, TcpTransport, lab_control

__all__ = ["VirtualDigitizer", "VirtualLab", "SceneCatalog", "scan_source_for", "synth_scan_source",
           "DigitizerSimulator", "LabControlServer", "PtyTransport", "TcpTransport", "lab_control", "TOKEN_ENV"]
