"""Transcript testing of the driver, in the manner of pymeasure's ``expected_protocol``.

:class:`ScriptedSerial` is a loopback fake serial port holding a transcript of
exchanges ``(bytes the host must write, bytes the device answers)``.  It
fails at once if the host writes a byte that differs from the transcript,
and :meth:`ScriptedSerial.assert_consumed` fails unless every exchange was
used and every answer read.  :func:`expected_protocol` wraps a
:class:`~.driver.DigitizerDriver` around one::

    with expected_protocol([(b"...IDENTIFY...", b"...IDENTIFY_REPLY...")]) as dz:
        dz.identify()
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator, List, Optional, Sequence, Tuple

Exchange = Tuple[Optional[bytes], Optional[bytes]]


def _hex(data: bytes) -> str:
    return " ".join(f"{b:02x}" for b in data)


class TranscriptMismatch(AssertionError):
    """The host wrote bytes the transcript does not expect."""


class ScriptedSerial:
    """A fake serial port that plays one side of a byte transcript.

    Parameters
    ----------
    exchanges : sequence of (host_bytes, device_bytes)
        ``host_bytes`` may be ``None`` for a device message the host did not
        ask for; ``device_bytes`` may be ``None`` for a request that gets no
        answer (the host must then time out and retry, which is the next
        exchange).
    timeout : float
        Read timeout when nothing is available, seconds.
    """

    def __init__(self, exchanges: Sequence[Exchange], timeout: float = 0.02) -> None:
        self.exchanges: List[Exchange] = [(bytes(h) if h is not None else None, bytes(d) if d is not None else None)
                                          for h, d in exchanges]
        self.timeout = timeout
        self.is_open = True
        self._index = 0
        self._written = bytearray()
        self._readable = bytearray()
        self.error: Optional[TranscriptMismatch] = None
        self._release_unsolicited()

    def _release_unsolicited(self) -> None:
        while self._index < len(self.exchanges) and self.exchanges[self._index][0] is None:
            self._readable += self.exchanges[self._index][1] or b""
            self._index += 1

    # -- the pyserial surface the driver uses --------------------------------
    @property
    def in_waiting(self) -> int:
        return len(self._readable)

    def read(self, size: int = 1) -> bytes:
        if not self._readable:
            if self.timeout:
                time.sleep(self.timeout)
            return b""
        out = bytes(self._readable[:size])
        del self._readable[:size]
        return out

    def write(self, data) -> int:
        data = bytes(data)
        self._written += data
        while self._written:
            if self._index >= len(self.exchanges):
                self._fail(f"host wrote {_hex(bytes(self._written))} after the transcript ended")
            expected = self.exchanges[self._index][0]
            n = min(len(expected), len(self._written))
            if bytes(self._written[:n]) != expected[:n]:
                self._fail(f"exchange {self._index}: host wrote {_hex(bytes(self._written))}, "
                           f"transcript expects {_hex(expected)}")
            if len(self._written) < len(expected):
                break
            del self._written[:len(expected)]
            self._readable += self.exchanges[self._index][1] or b""
            self._index += 1
            self._release_unsolicited()
        return len(data)

    def _fail(self, message: str) -> None:
        self.error = TranscriptMismatch(message)
        raise self.error

    def reset_input_buffer(self) -> None:
        self._readable.clear()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False

    # -- checks ---------------------------------------------------------------
    def assert_consumed(self) -> None:
        """Fail unless every exchange happened and every answer was read."""
        if self.error is not None:
            raise self.error
        if self._index < len(self.exchanges):
            raise AssertionError(f"transcript not consumed: exchange {self._index} of {len(self.exchanges)} "
                                 f"(host bytes {_hex(self.exchanges[self._index][0] or b'')}) never happened")
        if self._written:
            raise AssertionError(f"host wrote unexpected trailing bytes {_hex(bytes(self._written))}")
        if self._readable:
            raise AssertionError(f"device bytes left unread: {_hex(bytes(self._readable))}")


@contextmanager
def expected_protocol(exchanges: Sequence[Exchange], **driver_kwargs) -> Iterator:
    """A :class:`~.driver.DigitizerDriver` on a :class:`ScriptedSerial`, port open, no handshake.

    On leaving the block (without an exception) the transcript must be consumed.
    """
    from .driver import DigitizerDriver

    port = ScriptedSerial(exchanges)
    driver = DigitizerDriver("scripted://", opener=lambda url: port, **driver_kwargs)
    driver._open_port()
    driver.scripted_port = port
    yield driver
    port.assert_consumed()


# -- a scripted device on a real pseudo-terminal -------------------------------
class ScriptedDevice:
    """A minimal well-behaved digitizer, meant to be subclassed into a hostile one.

    It answers IDENTIFY, START_SCAN (done at once), STATUS (a finished scan
    of ``payload``), ABORT and READ (DATA frames of the asked chunk in order, then READ_DONE).  A test
    overrides :meth:`identify_reply`, :meth:`status_reply`, :meth:`serve_read`
    or :meth:`idle` to make it lie, flood, trickle or fall silent.  Every
    method returns the wire bytes to send (``b""``: nothing).

    Parameters
    ----------
    payload : bytes
        The scan payload in the device's buffer.
    max_chunk, max_queue : int
        Announced in IDENTIFY.
    """

    def __init__(self, payload: bytes = b"", max_chunk: int = 1024, max_queue: int = 8,
                 scan_number: int = 1) -> None:
        import hashlib

        self.payload = bytes(payload)
        self.sha256 = hashlib.sha256(self.payload).digest()
        self.max_chunk = max_chunk
        self.max_queue = max_queue
        self.scan_number = scan_number
        self.requests: List[object] = []  # decoded requests, in order

    # -- replies (override) ---------------------------------------------------
    def identify_reply(self, rid: int) -> bytes:
        from .messages import CAP_RESUME, CAP_SHA256, CAP_WINDOWED_READ, DeviceInfo, encode_message
        from .protocol import PROTOCOL_VERSION

        info = DeviceInfo(PROTOCOL_VERSION, CAP_WINDOWED_READ | CAP_RESUME | CAP_SHA256, self.max_chunk,
                          self.max_queue, "scripted", "S-1", "test")
        return encode_message(info, rid)

    def status_reply(self, rid: int) -> bytes:
        from .messages import DeviceState, StatusReply, encode_message

        return encode_message(StatusReply(DeviceState.READY, 100, 0, self.scan_number, len(self.payload),
                                          self.sha256, ""), rid)

    def serve_read(self, rid: int, read) -> bytes:
        from .messages import Data, ReadDone, encode_message

        out = bytearray()
        end = min(read.offset + read.length, len(self.payload))
        for o in range(read.offset, end, max(1, read.chunk)):
            out += encode_message(Data(o, self.payload[o:min(end, o + read.chunk)]), rid)
        out += encode_message(ReadDone(end), rid)
        return bytes(out)

    def idle(self, now: float) -> bytes:
        """Bytes sent unasked, called about every 10 ms."""
        return b""

    # -- dispatch -------------------------------------------------------------
    def on_frame(self, frame) -> bytes:
        from .messages import (Abort, AbortReply, DeviceState, Identify, MessageError, Read, StartScan,
                               StartScanReply, Status, decode_message, encode_message)

        try:
            msg = decode_message(frame)
        except MessageError:
            return b""
        self.requests.append(msg)
        if isinstance(msg, Identify):
            return self.identify_reply(frame.request_id)
        if isinstance(msg, Status):
            return self.status_reply(frame.request_id)
        if isinstance(msg, StartScan):
            return encode_message(StartScanReply(self.scan_number, 0), frame.request_id)
        if isinstance(msg, Abort):
            return encode_message(AbortReply(DeviceState.READY), frame.request_id)
        if isinstance(msg, Read):
            return self.serve_read(frame.request_id, msg)
        return b""


class PtyDevice:
    """Runs a :class:`ScriptedDevice` on the master side of a pseudo-terminal.

    The driver opens :attr:`path` as an ordinary serial port, so a test sees
    the driver exactly as a user's device would (pyserial, termios, timing).
    The slave stays open here too, so the driver can close and reopen the path
    (its reconnects) without the pty going away.
    """

    def __init__(self, device: ScriptedDevice) -> None:
        import os
        import threading
        import tty

        from .protocol import FrameDecoder

        self.device = device
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self._decoder = FrameDecoder()
        self._out = bytearray()
        self._stop = threading.Event()
        self.bytes_sent = 0
        self._thread = threading.Thread(target=self._run, name="pty-device", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import os
        import select

        while not self._stop.is_set():
            readable, _, _ = select.select([self.master], [self.master] if self._out else [], [], 0.01)
            if readable:
                try:
                    data = os.read(self.master, 65536)
                except (BlockingIOError, OSError):
                    data = b""
                for frame in self._decoder.feed(data):
                    self._out += self.device.on_frame(frame)
            self._out += self.device.idle(time.monotonic())
            if self._out:
                try:
                    n = os.write(self.master, bytes(self._out[:65536]))
                except (BlockingIOError, OSError):
                    n = 0
                del self._out[:n]
                self.bytes_sent += n
                # nobody reading (the driver gave up or is reconnecting): do not hoard
                if len(self._out) > (1 << 22):
                    del self._out[:]

    def close(self) -> None:
        import os

        self._stop.set()
        self._thread.join(2.0)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "PtyDevice":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- one case under a time and memory bound ------------------------------------
def run_bounded(fn, time_s: float, memory_mb: float) -> dict:
    """Run ``fn()`` in a forked child under an address-space limit and a time limit.

    The child starts :mod:`tracemalloc` and limits its address space
    (``RLIMIT_AS``) to what it already maps plus ``4 * memory_mb`` (so an
    attempt to allocate gigabytes fails there instead of on the machine);
    the parent kills it after ``time_s``.  Returns a dict: ``outcome``
    (``"returned"``, ``"raised"``, ``"hung"`` or ``"died"``), ``error``
    (exception class name), ``message``, ``result`` (repr), ``elapsed_s`` and
    ``peak_mb`` (traced Python/numpy allocations).
    """
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_bounded_child, args=(fn, memory_mb, child), daemon=True)
    t0 = time.monotonic()
    proc.start()
    child.close()
    report = None
    if parent.poll(time_s):
        try:
            report = parent.recv()
        except EOFError:
            report = None
    proc.join(0.5 if report is not None else 0.0)
    if proc.is_alive():
        proc.kill()
        proc.join(2.0)
    parent.close()
    if report is None:
        hung = time.monotonic() - t0 >= time_s
        return {"outcome": "hung" if hung else "died", "error": "", "message": "",
                "result": "", "elapsed_s": time.monotonic() - t0, "peak_mb": float("nan"),
                "exitcode": proc.exitcode}
    return report


def _bounded_child(fn, memory_mb: float, conn) -> None:
    import resource
    import tracemalloc

    try:
        with open("/proc/self/statm") as f:
            mapped = int(f.read().split()[0]) * resource.getpagesize()
        limit = mapped + int(4 * memory_mb * (1 << 20)) + (256 << 20)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    except (OSError, ValueError):
        pass
    tracemalloc.start()
    t0 = time.monotonic()
    out = {"outcome": "returned", "error": "", "message": "", "result": ""}
    try:
        out["result"] = repr(fn())[:300]
    except BaseException as exc:  # the point is to report whatever happened
        out.update(outcome="raised", error=type(exc).__name__, message=str(exc)[:2000])
    out["elapsed_s"] = time.monotonic() - t0
    out["peak_mb"] = tracemalloc.get_traced_memory()[1] / (1 << 20)
    tracemalloc.stop()
    try:
        conn.send(out)
    finally:
        conn.close()
        import os

        os._exit(0)  # no atexit handlers, no pytest teardown in the child
