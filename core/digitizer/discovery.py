"""Finding the digitizer's port by what the device is, not by what the OS called it.

A USB serial adapter may come back as ``/dev/ttyUSB1`` after an unplug that
was ``/dev/ttyUSB0`` before; its USB vendor id, product id and serial number
stay the same.  :func:`find_ports` matches on those through
:func:`serial.tools.list_ports.comports`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, List, Optional

from serial.tools import list_ports

from .errors import NoDeviceError


@dataclass(frozen=True)
class PortInfo:
    """One candidate port."""

    device: str
    description: str = ""
    vid: Optional[int] = None
    pid: Optional[int] = None
    serial_number: Optional[str] = None
    manufacturer: Optional[str] = None
    product: Optional[str] = None
    location: Optional[str] = None

    @property
    def usb_id(self) -> str:
        """``VVVV:PPPP`` in hex, or ``""`` for a port without USB ids."""
        return f"{self.vid:04x}:{self.pid:04x}" if self.vid is not None and self.pid is not None else ""

    def to_dict(self) -> dict:
        return {"device": self.device, "description": self.description, "usb_id": self.usb_id,
                "serial_number": self.serial_number, "manufacturer": self.manufacturer, "product": self.product,
                "location": self.location}


def _from_pyserial(p) -> PortInfo:
    return PortInfo(device=p.device, description=p.description or "", vid=p.vid, pid=p.pid,
                    serial_number=p.serial_number, manufacturer=p.manufacturer, product=p.product,
                    location=p.location)


def list_candidate_ports(comports: Callable[[], Iterable] = list_ports.comports) -> List[PortInfo]:
    """Every serial port the OS reports, sorted by device name."""
    return sorted((_from_pyserial(p) for p in comports()), key=lambda p: p.device)


def parse_usb_id(text: str) -> tuple:
    """``"VVVV:PPPP"`` (hex) -> (vid, pid)."""
    try:
        vid, pid = text.split(":")
        return int(vid, 16), int(pid, 16)
    except ValueError:
        raise NoDeviceError(f"USB id must be VVVV:PPPP in hex (e.g. 0403:6001), got {text!r}") from None


def find_ports(vid: Optional[int] = None, pid: Optional[int] = None, serial_number: Optional[str] = None,
               comports: Callable[[], Iterable] = list_ports.comports) -> List[PortInfo]:
    """Ports whose USB vendor id, product id and serial number match (``None`` matches anything)."""
    out = []
    for p in list_candidate_ports(comports):
        if vid is not None and p.vid != vid:
            continue
        if pid is not None and p.pid != pid:
            continue
        if serial_number is not None and (p.serial_number or "") != serial_number:
            continue
        out.append(p)
    return out


def find_port(vid: Optional[int] = None, pid: Optional[int] = None, serial_number: Optional[str] = None,
              comports: Callable[[], Iterable] = list_ports.comports) -> str:
    """The device path of the single port matching; raise :class:`NoDeviceError` otherwise."""
    found = find_ports(vid, pid, serial_number, comports)
    want = ", ".join(f"{k}={v}" for k, v in (("vid", f"{vid:04x}" if vid is not None else None),
                                              ("pid", f"{pid:04x}" if pid is not None else None),
                                              ("serial", serial_number)) if v is not None) or "any"
    if not found:
        raise NoDeviceError(f"no serial port matches {want}; is the digitizer plugged in and powered? "
                            "('reflectlab ports' lists what is there)")
    if len(found) > 1:
        raise NoDeviceError(f"{len(found)} ports match {want} ({', '.join(p.device for p in found)}); "
                            "add the serial number to choose one")
    return found[0].device
