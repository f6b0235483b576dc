"""Framing of the digitizer link: COBS with 0x00 delimiters and a CRC-32 per frame.

Wire format (specified byte for byte with examples in ``docs/protocol.md``)::

    frame on the wire = COBS(body) 0x00
    body              = type:u8  request_id:u16le  payload:N bytes  crc:u32le
    crc               = CRC-32 (IEEE 802.3, as zlib.crc32) of type..payload

COBS (consistent overhead byte stuffing) removes every 0x00 from the body, so
0x00 only ever appears as the frame delimiter.  A receiver that starts in the
middle of a frame, sees garbage, or loses a byte discards at most the frame in
progress: the next 0x00 resynchronises it, and the CRC rejects the damaged
piece.  The decoder keeps at most :data:`MAX_ENCODED` bytes of an unfinished
frame, so garbage without delimiters cannot make it grow without bound.
"""
from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass
from typing import List

#: Version of the device protocol this code speaks (sent in IDENTIFY).
PROTOCOL_VERSION = 1

#: Largest payload of one frame, bytes (a DATA frame carries 4 + chunk bytes).
MAX_PAYLOAD = 8192
_HEADER = struct.Struct("<BH")
#: Body = 3 header bytes + payload + 4 CRC bytes.
MAX_BODY = _HEADER.size + MAX_PAYLOAD + 4
#: COBS adds one byte per 254 plus one: the largest encoded frame without its delimiter.
MAX_ENCODED = MAX_BODY + MAX_BODY // 254 + 2
#: Bytes a frame with an N-byte payload needs on the wire at most, beyond N.
FRAME_OVERHEAD = _HEADER.size + 4 + 1 + 1  # header, CRC, COBS code byte, delimiter (+1 per 254)


class MsgType(enum.IntEnum):
    """Message type byte.  Responses are the request type with bit 7 set."""

    IDENTIFY = 0x01
    GET_SETTINGS = 0x02
    SET_SETTINGS = 0x03
    START_SCAN = 0x04
    STATUS = 0x05
    ABORT = 0x06
    READ = 0x07
    READ_ENCODED = 0x09
    ENCODING_INFO = 0x0A
    IDENTIFY_REPLY = 0x81
    SETTINGS_REPLY = 0x82
    SET_SETTINGS_REPLY = 0x83
    START_SCAN_REPLY = 0x84
    STATUS_REPLY = 0x85
    ABORT_REPLY = 0x86
    DATA = 0x87
    READ_DONE = 0x88
    ENCODING_INFO_REPLY = 0x8A
    ERROR = 0x7F


class FrameError(ValueError):
    """A received body is not a valid frame (bad COBS, too short, CRC mismatch)."""


@dataclass(frozen=True)
class Frame:
    """One decoded frame: message type, request id and payload bytes."""

    type: int
    request_id: int
    payload: bytes


def crc32(data: bytes) -> int:
    """CRC-32 (IEEE 802.3, reflected, init/xorout 0xFFFFFFFF) of ``data``."""
    return zlib.crc32(data) & 0xFFFFFFFF


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``: the result holds no 0x00 byte."""
    out = bytearray()
    for block in bytes(data).split(b"\x00"):
        # every block but the last is followed by an (implied) zero
        while len(block) >= 254:
            out.append(0xFF)
            out += block[:254]
            block = block[254:]
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Decode one COBS block sequence (without its delimiter).

    Raises
    ------
    FrameError
        If a code byte is zero or points past the end.
    """
    if b"\x00" in data:
        raise FrameError("COBS data holds a zero byte")
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        j = i + code
        if j > n:
            raise FrameError("COBS block runs past the end of the frame")
        out += data[i + 1:j]
        i = j
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(msg_type: int, request_id: int, payload: bytes = b"") -> bytes:
    """The wire bytes of one frame, delimiter included."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds the frame limit {MAX_PAYLOAD}")
    body = _HEADER.pack(int(msg_type), int(request_id) & 0xFFFF) + bytes(payload)
    body += struct.pack("<I", crc32(body))
    return cobs_encode(body) + b"\x00"


def decode_body(encoded: bytes) -> Frame:
    """Decode the bytes between two delimiters into a :class:`Frame`.

    Raises
    ------
    FrameError
        For bad COBS, a body shorter than header + CRC, or a CRC mismatch.
    """
    body = cobs_decode(encoded)
    if len(body) < _HEADER.size + 4:
        raise FrameError(f"frame of {len(body)} bytes is shorter than header + CRC")
    (crc,) = struct.unpack_from("<I", body, len(body) - 4)
    if crc32(body[:-4]) != crc:
        raise FrameError("CRC mismatch")
    msg_type, request_id = _HEADER.unpack_from(body, 0)
    return Frame(msg_type, request_id, body[_HEADER.size:-4])


@dataclass
class DecoderStats:
    """Counters of a :class:`FrameDecoder`: what it accepted and what it threw away."""

    frames: int = 0
    rejected: int = 0          # COBS or CRC failures
    oversize: int = 0          # pieces longer than MAX_ENCODED, dropped unread
    empty: int = 0             # back-to-back delimiters
    bytes_in: int = 0


class FrameDecoder:
    """Incremental frame decoder: feed it bytes as they arrive, get whole frames.

    It never raises on bad input: damaged pieces are counted in :attr:`stats`
    and dropped; decoding resumes after the next 0x00.
    """

    def __init__(self, max_encoded: int = MAX_ENCODED) -> None:
        self.max_encoded = int(max_encoded)
        self._pending = bytearray()
        self._skipping = False  # inside an oversize piece: drop until the next delimiter
        self.stats = DecoderStats()

    @property
    def pending(self) -> int:
        """Bytes held of the frame in progress."""
        return len(self._pending)

    def reset(self) -> None:
        """Forget the frame in progress (after a reconnect)."""
        self._pending.clear()
        self._skipping = False

    def feed(self, data: bytes) -> List[Frame]:
        """Consume ``data``; return the frames completed by it, in order."""
        self.stats.bytes_in += len(data)
        frames: List[Frame] = []
        pieces = bytes(data).split(b"\x00")
        for k, piece in enumerate(pieces):
            last = k == len(pieces) - 1
            if last:
                # no delimiter yet: keep (bounded) for the next feed
                if self._skipping:
                    continue
                if len(self._pending) + len(piece) > self.max_encoded:
                    self.stats.oversize += 1
                    self._pending.clear()
                    self._skipping = True
                else:
                    self._pending += piece
                continue
            if self._skipping:
                self._skipping = False
                self._pending.clear()
                continue
            if self._pending:
                piece = bytes(self._pending) + piece
                self._pending.clear()
            if not piece:
                self.stats.empty += 1
                continue
            if len(piece) > self.max_encoded:
                self.stats.oversize += 1
                continue
            try:
                frames.append(decode_body(piece))
                self.stats.frames += 1
            except FrameError:
                self.stats.rejected += 1
        return frames

