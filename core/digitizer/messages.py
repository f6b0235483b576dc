"""Messages of the digitizer protocol and their byte codecs.

Every message is a small dataclass with ``TYPE`` (its :class:`MsgType`),
``to_payload()`` and ``from_payload(bytes)``.  :func:`encode_message` puts one
in a frame with a request id; :func:`decode_message` turns a received
:class:`~.protocol.Frame` back into a message.  All integers are little
endian; ``str8`` is one length byte followed by that many UTF-8 bytes.  The
byte layout of each message, with a hex example, is in ``docs/protocol.md``.

Requests (host -> device) and their replies (device -> host):

==================  ==========================  ==================================
request             reply                       purpose
==================  ==========================  ==================================
IDENTIFY 0x01       IDENTIFY_REPLY 0x81         versioned handshake
GET_SETTINGS 0x02   SETTINGS_REPLY 0x82         read every setting
SET_SETTINGS 0x03   SET_SETTINGS_REPLY 0x83     change settings; returns all
START_SCAN 0x04     START_SCAN_REPLY 0x84       begin one scan (device busy ~2.5 s)
STATUS 0x05         STATUS_REPLY 0x85           idle / scanning / ready / error
ABORT 0x06          ABORT_REPLY 0x86            stop scanning, drop queued reads
READ 0x07           DATA 0x87 ..., READ_DONE    stream a byte range of the scan
ENCODING_INFO 0x0A  ENCODING_INFO_REPLY 0x8A    size/SHA-256 of the scan's encoded stream
READ_ENCODED 0x09   DATA 0x87 ..., READ_DONE    stream a byte range of the encoded stream
any                 ERROR 0x7F                  code + text instead of a reply
==================  ==========================  ==================================
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar, Dict, Optional, Tuple

from .protocol import Frame, MsgType, encode_frame


class MessageError(ValueError):
    """A frame's payload does not have the layout of its message type."""


class DeviceState(enum.IntEnum):
    """The device's own state, as reported by STATUS."""

    IDLE = 0
    SCANNING = 1
    READY = 2
    ERROR = 3


class ErrorCode(enum.IntEnum):
    """Codes of an ERROR reply."""

    UNKNOWN_COMMAND = 1
    BAD_LENGTH = 2
    BAD_VERSION = 3
    BUSY = 4
    NO_SCAN = 5
    BAD_RANGE = 6
    BAD_SETTING = 7
    OUT_OF_RANGE = 8
    QUEUE_FULL = 9
    SCAN_FAILED = 10
    STALE_SCAN = 11
    UNKNOWN_ENCODING = 12


#: Capability bits of IDENTIFY_REPLY.
CAP_WINDOWED_READ = 1 << 0   # READ streams many DATA frames; several READs may be queued
CAP_RESUME = 1 << 1          # a finished scan survives a reconnect and is read by offset
CAP_SHA256 = 1 << 2          # STATUS carries the SHA-256 of the whole scan payload
CAP_ZSTREAM = 1 << 3         # ENCODING_INFO / READ_ENCODED serve the compressed stream (zstream.py, encoding 1)


@dataclass(frozen=True)
class SettingSpec:
    """One device setting: wire id, name, unit, allowed range or named choices."""

    id: int
    name: str
    unit: str
    minimum: float
    maximum: float
    default: float
    choices: Tuple[Tuple[str, int], ...] = ()

    def parse(self, text: str) -> float:
        """The wire value of ``text`` (a number, or a choice name)."""
        names = dict(self.choices)
        if text in names:
            return float(names[text])
        try:
            value = float(text)
        except ValueError:
            hint = f"one of {', '.join(names)}" if names else f"a number in {self.minimum:g}..{self.maximum:g} {self.unit}"
            raise ValueError(f"setting {self.name} must be {hint}, got {text!r}") from None
        return value

    def check(self, value: float) -> Optional[str]:
        """``None`` if ``value`` is allowed, else the reason."""
        if not math.isfinite(value):
            return f"{self.name} must be finite"
        if self.choices and value not in [float(v) for _, v in self.choices]:
            return f"{self.name} must be one of " + ", ".join(f"{n} ({v})" for n, v in self.choices)
        if not (self.minimum <= value <= self.maximum):
            return f"{self.name} = {value:g} is outside {self.minimum:g}..{self.maximum:g} {self.unit}"
        return None

    def describe(self, value: float) -> str:
        """Human text of a wire value (choice name or number with unit)."""
        for n, v in self.choices:
            if float(v) == value:
                return n
        return f"{value:g} {self.unit}".strip()


#: The device's settings.  Values travel as float32.
SETTINGS: Tuple[SettingSpec, ...] = (
    SettingSpec(1, "laser_power", "%", 0.0, 100.0, 50.0),
    SettingSpec(2, "focus_distance_mm", "mm", 500.0, 2500.0, 600.0),
    SettingSpec(3, "exposure", "", 0.0625, 16.0, 1.0),
    SettingSpec(4, "gain", "", 1.0, 8.0, 1.0),
    SettingSpec(5, "scan_mode", "", 0.0, 1.0, 0.0, (("fine", 0), ("fast", 1))),
)
SETTINGS_BY_ID: Dict[int, SettingSpec] = {s.id: s for s in SETTINGS}
SETTINGS_BY_NAME: Dict[str, SettingSpec] = {s.name: s for s in SETTINGS}


def _str8(text: str) -> bytes:
    raw = text.encode("utf-8")[:255]
    # never cut a multi-byte character in half
    raw = raw.decode("utf-8", "ignore").encode("utf-8")
    return bytes([len(raw)]) + raw


def _read_str8(buf: bytes, pos: int, what: str) -> Tuple[str, int]:
    if pos >= len(buf):
        raise MessageError(f"{what}: missing string length")
    n = buf[pos]
    end = pos + 1 + n
    if end > len(buf):
        raise MessageError(f"{what}: string of {n} bytes runs past the end")
    try:
        return buf[pos + 1:end].decode("utf-8"), end
    except UnicodeDecodeError:
        raise MessageError(f"{what}: string is not UTF-8") from None


def _unpack(fmt: struct.Struct, payload: bytes, what: str, exact: bool = True) -> tuple:
    if len(payload) < fmt.size or (exact and len(payload) != fmt.size):
        raise MessageError(f"{what}: payload of {len(payload)} bytes, expected {fmt.size}")
    return fmt.unpack_from(payload, 0)


class _Empty:
    """A message without payload."""

    def to_payload(self) -> bytes:
        return b""

    @classmethod
    def from_payload(cls, payload: bytes):
        if payload:
            raise MessageError(f"{cls.__name__}: expected no payload, got {len(payload)} bytes")
        return cls()


# -- requests -----------------------------------------------------------------
@dataclass(frozen=True)
class Identify:
    """IDENTIFY: host's protocol version (u16)."""

    TYPE: ClassVar[int] = MsgType.IDENTIFY
    host_version: int = 1
    _S: ClassVar = struct.Struct("<H")

    def to_payload(self) -> bytes:
        return self._S.pack(self.host_version)

    @classmethod
    def from_payload(cls, payload: bytes) -> "Identify":
        return cls(*_unpack(cls._S, payload, "IDENTIFY"))


@dataclass(frozen=True)
class GetSettings(_Empty):
    """GET_SETTINGS: no payload."""

    TYPE: ClassVar[int] = MsgType.GET_SETTINGS


def _pack_settings(values: Dict[int, float]) -> bytes:
    out = bytearray([len(values)])
    for sid, value in values.items():
        out += struct.pack("<Bf", sid, value)
    return bytes(out)


def _unpack_settings(payload: bytes, what: str) -> Dict[int, float]:
    if not payload:
        raise MessageError(f"{what}: missing count byte")
    n = payload[0]
    if len(payload) != 1 + 5 * n:
        raise MessageError(f"{what}: {n} settings need {1 + 5 * n} bytes, got {len(payload)}")
    values: Dict[int, float] = {}
    for k in range(n):
        sid, value = struct.unpack_from("<Bf", payload, 1 + 5 * k)
        values[sid] = value
    return values


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


@dataclass(frozen=True)
class SetSettings:
    """SET_SETTINGS: count u8, then count x (id u8, value f32)."""

    TYPE: ClassVar[int] = MsgType.SET_SETTINGS
    values: Dict[int, float] = field(default_factory=dict)

    def to_payload(self) -> bytes:
        return _pack_settings(self.values)

    @classmethod
    def from_payload(cls, payload: bytes) -> "SetSettings":
        return cls(_unpack_settings(payload, "SET_SETTINGS"))


@dataclass(frozen=True)
class StartScan(_Empty):
    """START_SCAN: no payload."""

    TYPE: ClassVar[int] = MsgType.START_SCAN


@dataclass(frozen=True)
class Status(_Empty):
    """STATUS: no payload."""

    TYPE: ClassVar[int] = MsgType.STATUS


@dataclass(frozen=True)
class Abort(_Empty):
    """ABORT: no payload."""

    TYPE: ClassVar[int] = MsgType.ABORT


@dataclass(frozen=True)
class Read:
    """READ: scan_number u32, offset u32, length u32, chunk u16.

    The device answers with DATA frames of ``chunk`` bytes (the last one
    shorter) covering ``[offset, offset + length)`` in order, then READ_DONE,
    all carrying this request's id.
    """

    TYPE: ClassVar[int] = MsgType.READ
    scan_number: int
    offset: int
    length: int
    chunk: int
    _S: ClassVar = struct.Struct("<IIIH")

    def to_payload(self) -> bytes:
        return self._S.pack(self.scan_number, self.offset, self.length, self.chunk)

    @classmethod
    def from_payload(cls, payload: bytes) -> "Read":
        return cls(*_unpack(cls._S, payload, "READ"))


@dataclass(frozen=True)
class EncodingInfo:
    """ENCODING_INFO: scan_number u32, encoding u8 (1: the zstream of zstream.py)."""

    TYPE: ClassVar[int] = MsgType.ENCODING_INFO
    scan_number: int
    encoding: int
    _S: ClassVar = struct.Struct("<IB")

    def to_payload(self) -> bytes:
        return self._S.pack(self.scan_number, self.encoding)

    @classmethod
    def from_payload(cls, payload: bytes) -> "EncodingInfo":
        return cls(*_unpack(cls._S, payload, "ENCODING_INFO"))


@dataclass(frozen=True)
class ReadEncoded:
    """READ_ENCODED: scan_number u32, offset u32, length u32, chunk u16, encoding u8.

    As READ, but the range is of the scan's encoded stream (ENCODING_INFO gives
    its size); answered by DATA frames and READ_DONE exactly like READ.
    """

    TYPE: ClassVar[int] = MsgType.READ_ENCODED
    scan_number: int
    offset: int
    length: int
    chunk: int
    encoding: int
    _S: ClassVar = struct.Struct("<IIIHB")

    def to_payload(self) -> bytes:
        return self._S.pack(self.scan_number, self.offset, self.length, self.chunk, self.encoding)

    @classmethod
    def from_payload(cls, payload: bytes) -> "ReadEncoded":
        return cls(*_unpack(cls._S, payload, "READ_ENCODED"))


# -- replies ------------------------------------------------------------------
@dataclass(frozen=True)
class DeviceInfo:
    """IDENTIFY_REPLY: protocol u16, capabilities u32, max_chunk u16, max_queue u8,
    model str8, serial_number str8, firmware str8."""

    TYPE: ClassVar[int] = MsgType.IDENTIFY_REPLY
    protocol_version: int
    capabilities: int
    max_chunk: int
    max_queue: int
    model: str
    serial_number: str
    firmware: str
    _S: ClassVar = struct.Struct("<HIHB")

    def to_payload(self) -> bytes:
        return (self._S.pack(self.protocol_version, self.capabilities, self.max_chunk, self.max_queue)
                + _str8(self.model) + _str8(self.serial_number) + _str8(self.firmware))

    @classmethod
    def from_payload(cls, payload: bytes) -> "DeviceInfo":
        head = _unpack(cls._S, payload, "IDENTIFY_REPLY", exact=False)
        pos = cls._S.size
        model, pos = _read_str8(payload, pos, "IDENTIFY_REPLY model")
        serial, pos = _read_str8(payload, pos, "IDENTIFY_REPLY serial number")
        firmware, pos = _read_str8(payload, pos, "IDENTIFY_REPLY firmware")
        if pos != len(payload):
            raise MessageError(f"IDENTIFY_REPLY: {len(payload) - pos} trailing bytes")
        return cls(*head, model, serial, firmware)

    def to_dict(self) -> dict:
        return {"model": self.model, "serial_number": self.serial_number, "firmware": self.firmware,
                "protocol_version": self.protocol_version, "capabilities": self.capabilities,
                "max_chunk": self.max_chunk, "max_queue": self.max_queue}


@dataclass(frozen=True)
class SettingsReply:
    """SETTINGS_REPLY / SET_SETTINGS_REPLY: every setting, same layout as SET_SETTINGS."""

    TYPE: ClassVar[int] = MsgType.SETTINGS_REPLY
    values: Dict[int, float] = field(default_factory=dict)

    def to_payload(self) -> bytes:
        return _pack_settings(self.values)

    @classmethod
    def from_payload(cls, payload: bytes) -> "SettingsReply":
        return cls(_unpack_settings(payload, "SETTINGS_REPLY"))

    def named(self) -> Dict[str, float]:
        """The values by setting name (unknown ids by number)."""
        return {SETTINGS_BY_ID[k].name if k in SETTINGS_BY_ID else str(k): v for k, v in self.values.items()}


@dataclass(frozen=True)
class SetSettingsReply(SettingsReply):
    """SET_SETTINGS_REPLY: all settings after the change."""

    TYPE: ClassVar[int] = MsgType.SET_SETTINGS_REPLY

    @classmethod
    def from_payload(cls, payload: bytes) -> "SetSettingsReply":
        return cls(_unpack_settings(payload, "SET_SETTINGS_REPLY"))


@dataclass(frozen=True)
class StartScanReply:
    """START_SCAN_REPLY: scan_number u32, expected duration_ms u32."""

    TYPE: ClassVar[int] = MsgType.START_SCAN_REPLY
    scan_number: int
    duration_ms: int
    _S: ClassVar = struct.Struct("<II")

    def to_payload(self) -> bytes:
        return self._S.pack(self.scan_number, self.duration_ms)

    @classmethod
    def from_payload(cls, payload: bytes) -> "StartScanReply":
        return cls(*_unpack(cls._S, payload, "START_SCAN_REPLY"))


@dataclass(frozen=True)
class StatusReply:
    """STATUS_REPLY: state u8, progress_pct u8, error_code u16, scan_number u32,
    scan_size u32, scan_sha256 32 bytes, error_text str8.

    ``scan_number``/``scan_size``/``scan_sha256`` describe the scan in the
    device's buffer (zeros when there is none); ``error_*`` the last failure.
    """

    TYPE: ClassVar[int] = MsgType.STATUS_REPLY
    state: DeviceState
    progress_pct: int
    error_code: int
    scan_number: int
    scan_size: int
    scan_sha256: bytes
    error_text: str = ""
    _S: ClassVar = struct.Struct("<BBHII32s")

    def to_payload(self) -> bytes:
        return self._S.pack(int(self.state), self.progress_pct, self.error_code, self.scan_number,
                            self.scan_size, self.scan_sha256) + _str8(self.error_text)

    @classmethod
    def from_payload(cls, payload: bytes) -> "StatusReply":
        state, pct, code, number, size, sha = _unpack(cls._S, payload, "STATUS_REPLY", exact=False)
        text, pos = _read_str8(payload, cls._S.size, "STATUS_REPLY error text")
        if pos != len(payload):
            raise MessageError(f"STATUS_REPLY: {len(payload) - pos} trailing bytes")
        try:
            state = DeviceState(state)
        except ValueError:
            raise MessageError(f"STATUS_REPLY: unknown device state {state}") from None
        return cls(state, pct, code, number, size, sha, text)


@dataclass(frozen=True)
class AbortReply:
    """ABORT_REPLY: the device state u8 after aborting."""

    TYPE: ClassVar[int] = MsgType.ABORT_REPLY
    state: DeviceState
    _S: ClassVar = struct.Struct("<B")

    def to_payload(self) -> bytes:
        return self._S.pack(int(self.state))

    @classmethod
    def from_payload(cls, payload: bytes) -> "AbortReply":
        (state,) = _unpack(cls._S, payload, "ABORT_REPLY")
        try:
            return cls(DeviceState(state))
        except ValueError:
            raise MessageError(f"ABORT_REPLY: unknown device state {state}") from None


@dataclass(frozen=True)
class Data:
    """DATA: offset u32, then the chunk's bytes."""

    TYPE: ClassVar[int] = MsgType.DATA
    offset: int
    data: bytes

    def to_payload(self) -> bytes:
        return struct.pack("<I", self.offset) + self.data

    @classmethod
    def from_payload(cls, payload: bytes) -> "Data":
        if len(payload) < 4:
            raise MessageError(f"DATA: payload of {len(payload)} bytes has no offset")
        return cls(struct.unpack_from("<I", payload, 0)[0], bytes(payload[4:]))


@dataclass(frozen=True)
class ReadDone:
    """READ_DONE: end offset u32 of the READ just served."""

    TYPE: ClassVar[int] = MsgType.READ_DONE
    end_offset: int
    _S: ClassVar = struct.Struct("<I")

    def to_payload(self) -> bytes:
        return self._S.pack(self.end_offset)

    @classmethod
    def from_payload(cls, payload: bytes) -> "ReadDone":
        return cls(*_unpack(cls._S, payload, "READ_DONE"))


@dataclass(frozen=True)
class EncodingInfoReply:
    """ENCODING_INFO_REPLY: scan_number u32, encoding u8, encoded_size u32, encoded_sha256 32 bytes."""

    TYPE: ClassVar[int] = MsgType.ENCODING_INFO_REPLY
    scan_number: int
    encoding: int
    encoded_size: int
    encoded_sha256: bytes
    _S: ClassVar = struct.Struct("<IBI32s")

    def to_payload(self) -> bytes:
        return self._S.pack(self.scan_number, self.encoding, self.encoded_size, self.encoded_sha256)

    @classmethod
    def from_payload(cls, payload: bytes) -> "EncodingInfoReply":
        return cls(*_unpack(cls._S, payload, "ENCODING_INFO_REPLY"))


@dataclass(frozen=True)
class ErrorReply:
    """ERROR: request_type u8, code u16, text str8."""

    TYPE: ClassVar[int] = MsgType.ERROR
    request_type: int
    code: int
    text: str
    _S: ClassVar = struct.Struct("<BH")

    def to_payload(self) -> bytes:
        return self._S.pack(self.request_type, self.code) + _str8(self.text)

    @classmethod
    def from_payload(cls, payload: bytes) -> "ErrorReply":
        rtype, code = _unpack(cls._S, payload, "ERROR", exact=False)
        text, pos = _read_str8(payload, cls._S.size, "ERROR text")
        if pos != len(payload):
            raise MessageError(f"ERROR: {len(payload) - pos} trailing bytes")
        return cls(rtype, code, text)

    @property
    def code_name(self) -> str:
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"code {self.code}"


MESSAGE_CLASSES = {cls.TYPE: cls for cls in (
    Identify, GetSettings, SetSettings, StartScan, Status, Abort, Read, EncodingInfo, ReadEncoded,
    DeviceInfo, SettingsReply, SetSettingsReply, StartScanReply, StatusReply, AbortReply, Data, ReadDone,
    EncodingInfoReply, ErrorReply)}
REQUEST_TYPES = frozenset(int(t) for t in (MsgType.IDENTIFY, MsgType.GET_SETTINGS, MsgType.SET_SETTINGS,
                                           MsgType.START_SCAN, MsgType.STATUS, MsgType.ABORT, MsgType.READ,
                                           MsgType.ENCODING_INFO, MsgType.READ_ENCODED))


def encode_message(message, request_id: int) -> bytes:
    """The wire bytes (one frame, delimiter included) of ``message`` with ``request_id``."""
    return encode_frame(message.TYPE, request_id, message.to_payload())


def decode_message(frame: Frame):
    """The message object carried by ``frame``.

    Raises
    ------
    MessageError
        For an unknown type or a payload of the wrong layout.
    """
    cls = MESSAGE_CLASSES.get(frame.type)
    if cls is None:
        raise MessageError(f"unknown message type 0x{frame.type:02x}")
    return cls.from_payload(frame.payload)
