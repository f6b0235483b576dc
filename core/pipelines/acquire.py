"""Acquire: a new scan from a connected digitizer, or the rest of one a lost link cut off.

One procedure for ``reflectlab scan`` and the workstation's device panel (and
the calibration wizard, which scans through the panel's controller).  It
works with any digitizer backend (:mod:`reflectlab.core.digitizer.backend`):
the serial protocol, the in-process virtual lab, a vendor's SDK.

:func:`acquire`
    One new scan: connect if needed, apply the settings, scan, bring it in.
    ``acquire(digitizer, settings={"exposure": e}, progress=p, cancel=c)`` is
    the ``acquire_one(exposure) -> Scan`` an exposure bracket wraps.
:func:`resume`
    Finish the scan the link cut off: wait for it if the device was still
    scanning, then fetch only what is missing (``or_new_scan``: take a new
    scan when the device no longer holds it, as the workstation's *Scan*
    button does after a *Reconnect*).
:func:`acquire_into`
    The command line's whole procedure: either of the above into a scan
    folder, saved atomically.  A scan cut off on the way is kept beside the
    folder in ``SCAN_DIR.partial`` (:mod:`reflectlab.core.digitizer.partial`)
    and ``resume=True`` (``reflectlab scan --resume``) finishes it, in a
    later process, with only the missing byte ranges; the partial file is
    removed once the scan folder is written.

Qt-free; progress is ``progress(fraction, message)`` and ``cancel`` a
:class:`~reflectlab.core.progress.CancelToken`, both passed down to the
backend.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Union

from ..digitizer.backend import DeviceIdentity, Digitizer, ScanGone, plugin_errors
from ..digitizer.errors import LinkError
from ..digitizer.partial import KeptTransfer, partial_path_for
from ..digitizer.transfer import TransferStats
from ..errors import FormatError
from ..progress import CancelToken, check, report
from ..model.scan import Scan

SettingValues = Mapping[str, Union[float, str]]


def acquire(digitizer: Digitizer, settings: Optional[SettingValues] = None, *, progress=None,
            cancel: Optional[CancelToken] = None) -> Scan:
    """One new scan from ``digitizer`` with ``settings`` applied first.

    Parameters
    ----------
    digitizer : Digitizer
        Any backend's digitizer; connected here if it is not yet.
    settings : mapping, optional
        Setting names and values (numbers, or choice names such as
        ``scan_mode="fast"``), checked by the backend before the scan.
    progress, cancel
        Progress callable and cancel token, passed to the backend.

    Returns
    -------
    Scan
        The scan, as the digitizer delivered it (checked on arrival).

    Raises
    ------
    LinkError
        The device or its link failed (the message says what to do); if the
        link was lost, ``digitizer.kept()`` describes what :func:`resume`
        can finish.
    Cancelled
        Through ``cancel``.
    """
    check(cancel)
    with plugin_errors(digitizer):
        if not digitizer.connected:
            report(progress, 0.0, "connecting")
            digitizer.connect()
        if settings:
            digitizer.set_settings(settings)
        scan = digitizer.acquire(progress=progress, cancel=cancel)
    return _checked(digitizer, scan)


def resume(digitizer: Digitizer, kept: Optional[KeptTransfer] = None, *, or_new_scan: bool = False,
           settings: Optional[SettingValues] = None, progress=None, cancel: Optional[CancelToken] = None) -> Scan:
    """Finish the scan a lost link cut off.

    Parameters
    ----------
    digitizer : Digitizer
        The digitizer that was cut off (in this process it remembers what it
        kept), connected here if it is not.
    kept : KeptTransfer, optional
        A cut-off scan read from a partial-scan file (another process's);
        default: what ``digitizer`` itself kept.
    or_new_scan : bool
        When there is nothing to finish, or the device no longer holds that
        scan, take a new one (with ``settings``) instead of raising.
    settings, progress, cancel
        As for :func:`acquire` (the settings apply only to a new scan: the
        cut-off one was taken with its own).

    Raises
    ------
    ScanGone
        Nothing to finish, or the device no longer holds it (or is another
        device), and ``or_new_scan`` is false.
    LinkError, Cancelled
        As for :func:`acquire`.
    """
    check(cancel)
    try:
        with plugin_errors(digitizer):
            if not digitizer.can_resume:
                raise ScanGone(f"the {digitizer.name} digitizer backend cannot finish a cut-off scan")
            if kept is not None:
                digitizer.restore(kept)
            elif digitizer.kept() is None:
                raise ScanGone("there is no cut-off scan to finish")
            if not digitizer.connected:
                report(progress, 0.0, "connecting")
                digitizer.connect()
            scan = digitizer.resume(progress=progress, cancel=cancel)
        return _checked(digitizer, scan)
    except ScanGone:
        if not or_new_scan:
            raise
    return acquire(digitizer, settings, progress=progress, cancel=cancel)


def acquire_bracket(digitizer: Digitizer, k: int, settings: Optional[SettingValues] = None, *, camera=None,
                    progress=None, cancel: Optional[CancelToken] = None):
    """A multi-exposure (HDR) scan: up to ``k`` scans at exposures planned from the first, merged.

    Parameters
    ----------
    digitizer : Digitizer
        Any backend with an ``exposure`` setting; connected here if it is not.
    k : int
        Most scans to take (2..8); the plan (:func:`reflectlab.core.method.hdr.plan_bracket`)
        stops early when nothing clips any more.
    settings : mapping, optional
        Settings for every scan of the bracket; its ``exposure``, if given, is
        the first scan's (default: the device's current exposure).
    camera : CameraCalibration, optional
        Recorded in every scan of the bracket (unless the device delivers its own), so the merge
        linearises their codes through it.
    progress, cancel
        As for :func:`acquire`.

    Returns
    -------
    merged : Scan
        Float32 linear with a per-pixel noise sigma (:func:`reflectlab.core.method.hdr.merge_bracket`).
    scans : list of Scan
        The bracket as acquired, each checked on arrival.
    plan : BracketPlan

    Raises
    ------
    FormatError
        ``k`` outside 2..8, or the backend has no exposure setting.
    LinkError, Cancelled
        As for :func:`acquire`.
    """
    from ..model.camera import linearise_scan
    from ..method.hdr import hdr_scan

    if not 2 <= int(k) <= 8:
        raise FormatError(f"a bracket is 2..8 scans (3-5 is usual), got {k}")
    with plugin_errors(digitizer):
        if not digitizer.connected:
            report(progress, 0.0, "connecting")
            digitizer.connect()
        specs = {spec.name: spec for spec in digitizer.setting_specs()}
        if "exposure" not in specs:
            raise FormatError(f"the {digitizer.name} digitizer has no exposure setting: it cannot take a bracket")
        spec = specs["exposure"]
        given = dict(settings or {})
        first = given.pop("exposure", None)
        first = float(digitizer.get_settings()["exposure"]) if first is None else \
            (spec.parse(first) if isinstance(first, str) else float(first))
        why = spec.check(first)
        if why:
            raise FormatError(f"--setting {why}")

    def acquire_one(exposure: float) -> Scan:
        scan = acquire(digitizer, {**given, "exposure": float(exposure)}, cancel=cancel)
        linearise_scan(scan, camera)
        return scan

    return hdr_scan(acquire_one, int(k), first, (spec.minimum, spec.maximum), progress=progress, cancel=cancel)


def _checked(digitizer: Digitizer, scan) -> Scan:
    """``scan`` if it passes the scan loader's checks (a plug-in's scan is trusted no more than a file)."""
    from ..io.scan_io import validate_scan

    source = f"the scan from the {digitizer.name} digitizer at {digitizer.address}"
    if not isinstance(scan, Scan):
        raise LinkError(f"{source} is a {type(scan).__name__}, not a Scan: the backend is faulty")
    return validate_scan(scan, source)


@dataclass
class Acquired:
    """What :func:`acquire_into` did.

    Attributes
    ----------
    scan : Scan
    output : Path
        The scan folder written.
    identity : DeviceIdentity
        The device that took it.
    resumed : bool
        Whether a cut-off scan was finished (``kept`` says what of it was kept).
    kept : KeptTransfer or None
        The partial scan resumed from.
    transfer : TransferStats or None
        What the transfer cost (backends with a link).
    elapsed_s : float
        Wall time of the acquisition.
    bracket : (list of Scan, BracketPlan) or None
        A multi-exposure scan's bracket and plan (``scan`` is then their merge).
    note : str
        What was done to the scan on the way (its camera calibration), for the log; "" if nothing.
    """

    scan: Scan
    output: Path
    identity: DeviceIdentity
    resumed: bool = False
    kept: Optional[KeptTransfer] = None
    transfer: Optional[TransferStats] = None
    elapsed_s: float = 0.0
    bracket: Optional[tuple] = None
    note: str = ""


class ScanCutOff(LinkError):
    """The scan was cut off and its partial transfer kept on disk (:attr:`partial_path`)."""

    def __init__(self, message: str, partial_path: Path) -> None:
        super().__init__(message)
        self.partial_path = partial_path


def acquire_into(digitizer: Digitizer, output: Union[str, os.PathLike], settings: Optional[SettingValues] = None,
                 *, resume_partial: bool = False, bracket: Optional[int] = None, camera=None,
                 camera_source: str = "", progress=None, cancel: Optional[CancelToken] = None) -> Acquired:
    """A scan into the scan folder ``output``: new, or finishing the one kept in ``output``'s partial file.

    Parameters
    ----------
    digitizer : Digitizer
        Not yet connected, or connected.
    output : path
        The scan folder to write (replaced atomically).
    settings : mapping, optional
        Settings of a new scan (refused with ``resume_partial``: a cut-off
        scan was taken with its own).
    resume_partial : bool
        Finish the cut-off scan kept in ``SCAN_DIR.partial``
        (:func:`~reflectlab.core.digitizer.partial.partial_path_for`).
    bracket : int, optional
        Take a multi-exposure scan of up to this many exposures instead
        (:func:`acquire_bracket`); not with ``resume_partial``.  A bracket cut
        off by a lost link is not kept: its scans are not resumable one by one.
    camera : CameraCalibration, optional
        Recorded in the scan's manifest (the codes stay raw; the calibration linearises them),
        unless the device delivered a scan with its own; ``camera_source`` names it in the note.
    progress, cancel
        As for :func:`acquire`.

    Raises
    ------
    ScanCutOff
        The link was lost (or the transfer cancelled or interrupted) and the
        scan kept in the partial file; the message names it and the command
        that finishes it.
    ScanGone
        ``resume_partial`` and the device no longer holds that scan (the
        partial file is then removed: it can never be finished).  Another
        device than the one that took it is a :class:`ScanCutOff` (the file
        stays).
    FormatError
        ``resume_partial`` without a partial file, or a damaged one.
    LinkError, Cancelled
        As for :func:`acquire`.
    """
    from ..model.camera import linearise_scan
    from ..io.scan_io import save_scan

    output = Path(output)
    partial = partial_path_for(output)
    kept = None
    if resume_partial:
        if settings:
            raise FormatError("settings apply to a new scan; the cut-off scan is finished as it was taken "
                              "(drop --setting, or scan anew without --resume)")
        if bracket is not None:
            raise FormatError("a cut-off scan is finished as it was taken, not as a bracket (drop --bracket)")
        kept = KeptTransfer.load(partial)
        if kept.backend != digitizer.name:
            raise FormatError(f"{partial} holds a scan taken with the {kept.backend!r} digitizer backend; resume "
                              f"it with --backend {kept.backend}")
    t0 = time.monotonic()
    try:
        if kept is not None:
            try:
                scan = resume(digitizer, kept, progress=progress, cancel=cancel)
            except ScanGone as exc:
                if not exc.final:
                    raise  # another device: the file stays for the one that took the scan
                _remove(partial)
                raise ScanGone(f"{exc}; {partial} was removed") from None
        elif bracket is not None:
            scan, *taken = acquire_bracket(digitizer, bracket, settings, camera=camera, progress=progress,
                                           cancel=cancel)
        else:
            scan = acquire(digitizer, settings, progress=progress, cancel=cancel)
    except BaseException as exc:
        if bracket is not None:
            raise
        left = _keep(digitizer, partial)
        if left is None:
            raise
        if isinstance(exc, LinkError):
            raise ScanCutOff(f"{exc}. The scan is kept in {partial} ({left.describe()}): run the same command "
                             f"with --resume to finish it", partial) from None
        exc.partial_path = partial  # Ctrl-C, Cancelled: the file is kept all the same (the CLI says so)
        raise
    elapsed = time.monotonic() - t0
    note = "" if bracket is not None else (linearise_scan(scan, camera, camera_source) or "")
    if bracket is not None and camera is not None:
        note = f"bracket linearised through the camera calibration of {camera_source or 'the given file'}"
    save_scan(scan, output)
    if kept is not None or partial.exists():
        _remove(partial)  # finished: a later --resume has nothing to finish
    stats = getattr(digitizer, "transfer_stats", None)
    return Acquired(scan=scan, output=output, identity=_identity_after(digitizer, scan), resumed=kept is not None,
                    kept=kept, transfer=stats() if callable(stats) else None, elapsed_s=elapsed,
                    bracket=tuple(taken) if bracket is not None else None, note=note)


def _identity_after(digitizer: Digitizer, scan: Scan) -> DeviceIdentity:
    """Who took ``scan`` (asked once it is saved; a link lost just now must not cost the scan)."""
    try:
        with plugin_errors(digitizer):
            return digitizer.identify()
    except LinkError:
        return DeviceIdentity(scan.meta.device, scan.meta.serial_number)


def _keep(digitizer: Digitizer, partial: Path) -> Optional[KeptTransfer]:
    """Write what ``digitizer`` kept of a cut-off scan to ``partial``; return it (None: nothing kept)."""
    try:
        left = digitizer.kept()
    except Exception:  # noqa: BLE001  (a backend's failure must not hide the original error)
        return None
    if left is None:
        return None
    try:
        left.save(partial)
    except OSError:
        return None  # a full disk: the original error is what the user needs to read
    return left


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


__all__ = ["acquire", "resume", "acquire_into", "Acquired", "ScanCutOff"]
