"""Digitizer backends: one interface for every kind of digitizer, and their registry.

A *backend* is a class derived from :class:`Digitizer`.  One instance drives
one device, named by an *address* whose meaning is the backend's (a pyserial
URL for ``serial``, a scene for ``virtual``, whatever a vendor SDK uses to
name its devices).  The interface is what the acquire pipeline
(:mod:`reflectlab.core.pipelines.acquire`), the CLI (``reflectlab ports``,
``reflectlab scan --backend NAME``) and the workstation's device panel use;
nothing of them reaches below it.

==========================  ====================================================
member                      does
==========================  ====================================================
``name``, ``title``         the backend's registry name and its words for people
``list_devices()``          (classmethod) the devices it can reach now
``connect()``               open the device, return its :class:`DeviceIdentity`
``identify()``              ask the connected device again who it is
``setting_specs()``         the settings it has (:class:`~.messages.SettingSpec`)
``get_settings()``          every setting by name, as the device holds it
``set_settings(mapping)``   change some (values checked first); return all
``acquire(progress=,        one scan with the current settings -> ``Scan``
cancel=)``
``close()``                 release the device (a kept cut-off scan stays)
``reconnect(cancel=)``      after a lost link: open again until it answers
``can_resume``,             optional: finish a scan cut off by a lost link (the
``resume()``,               serial backend's transfers resume by byte offset)
``kept()``/``restore()``
==========================  ====================================================

Built in: ``serial`` (:mod:`.serial_backend`, the ReflectLab protocol over any
pyserial URL) and ``virtual`` (:mod:`.virtual_backend`, the virtual lab in this
process, no link).  Third-party backends register a :class:`Digitizer`
subclass under the entry-point group :data:`ENTRY_POINT_GROUP` in their
package's metadata::

    [project.entry-points."reflectlab.digitizer_backends"]
    acme = "acme_reflectlab:AcmeDigitizer"

(docs/backends.md has a complete example).  A backend whose entry point does
not load, or loads something that is not a :class:`Digitizer`, is listed by
:func:`backend_problems` with the reason and otherwise ignored: one broken
plug-in never stops the others.
"""
from __future__ import annotations

import abc
import contextlib
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Dict, List, Mapping, Optional, Sequence, Tuple, Type, Union

from .errors import LinkError, NoDeviceError
from .messages import SettingSpec
from ..plugins import entry_points

if TYPE_CHECKING:  # pragma: no cover
    from ..progress import CancelToken, ProgressFn
    from ..model.scan import Scan
    from .partial import KeptTransfer

#: The entry-point group third-party backends register in.
ENTRY_POINT_GROUP = "reflectlab.digitizer_backends"
#: What a backend name may look like (it is typed on command lines and shown in lists).
NAME_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")
#: Most devices one backend may list (a list is shown whole in the GUI and the CLI).
MAX_DEVICES = 256


@dataclass(frozen=True)
class DeviceIdentity:
    """Who a connected device is.

    ``to_dict()`` is the form sessions and calibration files keep (``model``,
    ``serial_number``, ``firmware`` and the backend's ``extra`` keys).
    """

    model: str
    serial_number: str
    firmware: str = ""
    extra: Mapping[str, Union[str, int, float]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"model": self.model, "serial_number": self.serial_number, "firmware": self.firmware,
                **dict(self.extra)}

    def text(self) -> str:
        """One line for people: ``model · serial S · firmware F``."""
        parts = [self.model, f"serial {self.serial_number}"]
        if self.firmware:
            parts.append(f"firmware {self.firmware}")
        parts += [f"{k.replace('_', ' ')} {v}" for k, v in self.extra.items()]
        return " · ".join(parts)


@dataclass(frozen=True)
class DeviceChoice:
    """One device a backend can reach: its ``address`` (what ``connect`` takes) and words for people."""

    address: str
    label: str = ""
    detail: str = ""

    def to_dict(self) -> dict:
        return {"address": self.address, "label": self.label or self.address, "detail": self.detail}


class Digitizer(abc.ABC):
    """One digitizer, whatever drives it (see the module docstring for the members).

    Parameters
    ----------
    address : str
        The device, in the backend's own terms (:meth:`list_devices` lists them).
    **options
        Backend-specific options (the serial backend's baud rate, timeouts...);
        a backend refuses an option it does not know (``TypeError``).

    Notes
    -----
    Methods are synchronous and may block; callers run them off the GUI
    thread.  ``acquire`` and ``resume`` report ``progress(fraction, message)``
    and honour ``cancel`` (:class:`~reflectlab.core.progress.CancelToken`,
    raising :class:`~reflectlab.core.errors.Cancelled`).  Failures of the
    device or its link raise :class:`~.errors.LinkError` (or a subclass) with
    a message naming the device and what to do.
    """

    #: Registry name (``reflectlab scan --backend NAME``).
    name: ClassVar[str] = ""
    #: A few words for people ("ReflectLab serial protocol").
    title: ClassVar[str] = ""
    #: Whether :meth:`resume` can finish a scan cut off by a lost link.
    can_resume: ClassVar[bool] = False

    def __init__(self, address: str, **options) -> None:
        if options:
            raise TypeError(f"the {self.name or type(self).__name__} digitizer backend takes no option "
                            + ", ".join(sorted(options)))
        self.address = str(address)

    # -- discovery ----------------------------------------------------------
    @classmethod
    def list_devices(cls) -> List[DeviceChoice]:
        """The devices this backend can reach now (default: none it can find by itself)."""
        return []

    # -- the device ---------------------------------------------------------
    @abc.abstractmethod
    def connect(self) -> DeviceIdentity:
        """Open the device and return who it is (:class:`~.errors.NoDeviceError` if nothing answers)."""

    @abc.abstractmethod
    def identify(self) -> DeviceIdentity:
        """Ask the connected device who it is."""

    @property
    @abc.abstractmethod
    def connected(self) -> bool:
        """Whether the device is open."""

    @abc.abstractmethod
    def setting_specs(self) -> Sequence[SettingSpec]:
        """The settings this device has: name, unit, range or named choices, default."""

    @abc.abstractmethod
    def get_settings(self) -> Dict[str, float]:
        """Every setting by name, as the device holds it."""

    @abc.abstractmethod
    def set_settings(self, settings: Mapping[str, Union[float, str]]) -> Dict[str, float]:
        """Change some settings (numbers, or choice names); return all of them after the change.

        Implementations check the values first (:func:`check_settings`).
        """

    @abc.abstractmethod
    def acquire(self, progress: "Optional[ProgressFn]" = None, cancel: "Optional[CancelToken]" = None) -> "Scan":
        """Take one scan with the current settings and bring it to the host."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device (safe to call twice, and on a device never connected)."""

    def reconnect(self, cancel: "Optional[CancelToken]" = None) -> DeviceIdentity:
        """After a lost link: open the device again (default: close, then connect once)."""
        self.close()
        return self.connect()

    # -- a scan cut off by a lost link (optional) -----------------------------
    def kept(self) -> "Optional[KeptTransfer]":
        """The cut-off scan this digitizer could still finish, or ``None``."""
        return None

    def restore(self, kept: "KeptTransfer") -> None:
        """Take back a cut-off scan kept on disk, so that :meth:`resume` finishes it."""
        raise LinkError(f"the {self.name} digitizer backend cannot resume a cut-off scan; scan again")

    def resume(self, progress: "Optional[ProgressFn]" = None, cancel: "Optional[CancelToken]" = None) -> "Scan":
        """Finish the cut-off scan (:meth:`kept`); :class:`ScanGone` if the device no longer holds it."""
        raise LinkError(f"the {self.name} digitizer backend cannot resume a cut-off scan; scan again")

    # -- context manager ----------------------------------------------------
    def __enter__(self) -> "Digitizer":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ScanGone(LinkError):
    """A cut-off scan cannot be finished here: the device no longer holds it (``final``), or this is
    another device than the one that took it (not final: the right device may still finish it)."""

    def __init__(self, message: str, final: bool = True) -> None:
        super().__init__(message)
        self.final = bool(final)


@contextlib.contextmanager
def plugin_errors(digitizer: "Digitizer"):
    """Turn a plug-in's own exceptions (its SDK's ``RuntimeError``, ``OSError``...) into a
    :class:`LinkError` naming the backend, so that they reach the user as words, not a traceback.

    ReflectLab's own errors, cancels, interrupts and ``MemoryError`` pass unchanged; so does everything
    from the built-in backends (whose other exceptions are bugs to see whole).
    """
    from ..errors import ReflectLabError

    try:
        yield
    except (ReflectLabError, MemoryError):
        raise
    except Exception as exc:  # noqa: BLE001
        if type(digitizer).__module__.startswith("reflectlab."):
            raise
        raise LinkError(f"the {digitizer.name} digitizer backend ({type(digitizer).__module__}) failed at "
                        f"{digitizer.address}: {type(exc).__name__}: {exc}; see the backend's documentation") from exc


def check_settings(specs: Sequence[SettingSpec], settings: Mapping[str, Union[float, str]]) -> Dict[str, float]:
    """Setting names and values -> checked float values by name.

    Values may be numbers or, for choice settings, names (``scan_mode="fast"``).

    Raises
    ------
    LinkError
        Naming an unknown setting (and the known ones) or a value out of range.
    """
    by_name = {s.name: s for s in specs}
    out: Dict[str, float] = {}
    for name, value in settings.items():
        spec = by_name.get(name)
        if spec is None:
            raise LinkError(f"unknown digitizer setting {name!r}; known: {', '.join(by_name) or 'none'}")
        try:
            v = spec.parse(value) if isinstance(value, str) else float(value)
        except (TypeError, ValueError) as exc:
            raise LinkError(str(exc)) from None
        why = spec.check(v)
        if why:
            raise LinkError(f"digitizer setting {why}")
        out[name] = v
    return out


# -- the registry ------------------------------------------------------------------
def _builtin() -> Dict[str, Type[Digitizer]]:
    # imported here: the serial backend pulls in pyserial's handlers, the virtual one the lab
    from .serial_backend import SerialDigitizer
    from .virtual_backend import VirtualDigitizerBackend

    return {SerialDigitizer.name: SerialDigitizer, VirtualDigitizerBackend.name: VirtualDigitizerBackend}


def _entry_points() -> list:
    return entry_points(ENTRY_POINT_GROUP)


def _load_all() -> Tuple[Dict[str, Type[Digitizer]], Dict[str, str]]:
    backends = _builtin()
    problems: Dict[str, str] = {}
    for ep in _entry_points():
        where = f"entry point {ep.name} = {ep.value}"
        if not NAME_RE.match(ep.name):
            problems[ep.name] = f"{where}: the name must be lower-case letters, digits, '-' or '_'"
            continue
        if ep.name in backends:
            # a plug-in never replaces a built-in (or an earlier plug-in) of the same name
            problems[ep.name] = f"{where}: the name {ep.name!r} is taken; ignored"
            continue
        try:
            cls = ep.load()
        except Exception as exc:  # noqa: BLE001  (a broken plug-in must not break the others)
            problems[ep.name] = f"{where} does not load: {type(exc).__name__}: {exc}"
            continue
        if not (isinstance(cls, type) and issubclass(cls, Digitizer)) or getattr(cls, "__abstractmethods__", None):
            problems[ep.name] = (f"{where} is not a complete reflectlab Digitizer subclass"
                                 + (f" (missing {', '.join(sorted(cls.__abstractmethods__))})"
                                    if isinstance(cls, type) and getattr(cls, "__abstractmethods__", None) else ""))
            continue
        backends[ep.name] = cls
    return backends, problems


def available_backends() -> Dict[str, Type[Digitizer]]:
    """Every backend that loads, by name: the built-in ones first, then the entry points' (read anew each
    call, so a package installed meanwhile appears)."""
    return _load_all()[0]


def backend_problems() -> Dict[str, str]:
    """Entry points of :data:`ENTRY_POINT_GROUP` that did not give a backend, with the reason."""
    return _load_all()[1]


def backend_class(name: str) -> Type[Digitizer]:
    """The backend called ``name``; :class:`NoDeviceError` naming the known ones otherwise."""
    builtin = _builtin().get(name)
    if builtin is not None:
        return builtin  # no need to read every installed package's entry points (26 ms)
    backends, problems = _load_all()
    cls = backends.get(name)
    if cls is None:
        why = f" ({problems[name]})" if name in problems else ""
        raise NoDeviceError(f"no digitizer backend {name!r}{why}; known: {', '.join(backends)} "
                            "('reflectlab ports --backends' lists them)")
    return cls


def open_digitizer(backend: str, address: str, **options) -> Digitizer:
    """A :class:`Digitizer` of ``backend`` for ``address`` (not yet connected)."""
    cls = backend_class(backend)
    try:
        return cls(address, **options)
    except TypeError as exc:
        raise NoDeviceError(f"digitizer backend {backend!r}: {exc}") from None
    except (LinkError, MemoryError):
        raise
    except Exception as exc:  # noqa: BLE001  (a plug-in's own failure, in words)
        if cls.__module__.startswith("reflectlab."):
            raise
        raise NoDeviceError(f"digitizer backend {backend!r} could not be set up for {address}: "
                            f"{type(exc).__name__}: {exc}") from None


def list_devices(backend: str) -> List[DeviceChoice]:
    """The devices ``backend`` can reach now (at most :data:`MAX_DEVICES`; a backend that fails to list
    raises :class:`LinkError` naming it)."""
    cls = backend_class(backend)
    try:
        found = list(cls.list_devices())
    except LinkError:
        raise
    except Exception as exc:  # noqa: BLE001  (a plug-in's own failure, in words)
        raise LinkError(f"digitizer backend {backend!r} could not list its devices: "
                        f"{type(exc).__name__}: {exc}") from None
    return [d for d in found if isinstance(d, DeviceChoice)][:MAX_DEVICES]


__all__ = ["ENTRY_POINT_GROUP", "Digitizer", "DeviceIdentity", "DeviceChoice", "ScanGone", "check_settings",
           "plugin_errors",
           "available_backends", "backend_problems", "backend_class", "open_digitizer", "list_devices"]
