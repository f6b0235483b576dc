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
