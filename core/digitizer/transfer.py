"""Windowed, offset-addressed bulk transfer of a scan payload (host side, no I/O).

The model is ZMODEM's streaming with repositioning and MAVLink-FTP's burst
read, not stop-and-wait:

* The host keeps up to ``max_queue`` READ requests (and at most
  ``window_bytes``) outstanding.  The device serves them in order, streaming
  DATA frames (each carrying its byte offset) and a READ_DONE per request,
  so the line never idles waiting for acknowledgements.
* Because the device serves requests in order, a gap is detected by the next
  good frame: a DATA frame at an offset beyond the expected one, a READ_DONE
  short of it, or a frame of a later request.  The missing byte range simply
  stays "not received" and is requested again later, by offset.
* Silence with requests outstanding (a stall, a lost request) ends after
  ``silence_s``: the outstanding requests are re-issued.  Consecutive silent
  periods are counted; the driver turns too many into "disconnected".
* The whole payload is checked against the device's SHA-256 at the end.
* Everything received is kept in :class:`BulkReceiver`; after a reconnect the
  same receiver continues with only the missing ranges (resume).
* The chunk size adapts to the link: the receiver estimates the per-byte loss
  rate from lost frames and picks the chunk length minimising the expected
  wire time per payload byte, ``(L + h) / (L (1 - p)^(L + h))`` (h = frame
  overhead): long chunks on a clean line, short ones on a noisy one.

Only bytes not yet received are ever written into the buffer, so a late
duplicate can never overwrite good data; every DATA frame has passed the
frame CRC, and the whole payload must match the SHA-256 before it is used.

Nothing a device says is trusted for memory: the buffer grows with the bytes
that actually arrive inside requested ranges (a STATUS announcing 4 GB
allocates nothing), and a DATA frame of a request this receiver did not
issue, outside its request's range or longer than the chunk asked for is
ignored and counted (:attr:`TransferStats.ignored_frames`), never progress.
"""
from __future__ import annotations

import bisect
import hashlib
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Deque, Dict, List, Optional, Tuple

#: Frame bytes beyond a DATA chunk: offset 4, header 3, CRC 4, COBS code 1, delimiter 1.
DATA_OVERHEAD = 13
INITIAL_CHUNK = 256
CHUNK_CANDIDATES = (64, 96, 128, 160, 192, 256, 320, 384, 512, 768, 1024, 1536, 2048, 3072, 4096)


class RangeSet:
    """A set of byte offsets stored as sorted disjoint half-open intervals."""

    def __init__(self) -> None:
        self._starts: List[int] = []
        self._ends: List[int] = []

    def __len__(self) -> int:
        return len(self._starts)

    @property
    def total(self) -> int:
        """Number of offsets in the set."""
        return sum(e - s for s, e in zip(self._starts, self._ends))

    def intervals(self) -> List[Tuple[int, int]]:
        """The intervals, sorted."""
        return list(zip(self._starts, self._ends))

    def clear(self) -> None:
        self._starts.clear()
        self._ends.clear()

    def missing(self, start: int, end: int) -> List[Tuple[int, int]]:
        """Sub-intervals of ``[start, end)`` not in the set."""
        out = []
        pos = start
        i = bisect.bisect_right(self._ends, start)
        while pos < end and i < len(self._starts):
            s, e = self._starts[i], self._ends[i]
            if s >= end:
                break
            if s > pos:
                out.append((pos, s))
            pos = max(pos, e)
            i += 1
        if pos < end:
            out.append((pos, end))
        return out

    def add(self, start: int, end: int) -> None:
        """Add ``[start, end)``, merging with touching intervals."""
        if end <= start:
            return
        i = bisect.bisect_left(self._ends, start)
        j = bisect.bisect_right(self._starts, end)
        if i < j:
            start = min(start, self._starts[i])
            end = max(end, self._ends[j - 1])
        self._starts[i:j] = [start]
        self._ends[i:j] = [end]


@dataclass
class TransferStats:
    """What a transfer cost; ``to_dict()`` for logs and the benchmark."""

    size_bytes: int = 0
    received_bytes: int = 0
    chunks_received: int = 0       # DATA frames that brought new bytes
    duplicate_chunks: int = 0      # DATA frames that brought nothing new
    requests_sent: int = 0
    gaps_detected: int = 0         # byte ranges found missing and requested again
    timeouts: int = 0              # silent periods with requests outstanding
    reconnects: int = 0
    checksum_failures: int = 0
    ignored_frames: int = 0        # DATA of no issued request, outside its range, or longer than asked
    chunks_received_per_link: List[int] = field(default_factory=lambda: [0])
    chunk_size: int = 0
    elapsed_s: float = 0.0
    encoding: str = "raw"          # "raw" payload, or "zstream" (the encoded stream of zstream.py)
    payload_bytes: int = 0         # bytes of the raw scan payload (size_bytes is what crossed the line)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Request:
    request_id: int
    start: int
    end: int
    chunk: int
    cursor: int


class BulkReceiver:
    """Host-side state of one scan transfer: buffer, received ranges, outstanding READs.

    Parameters
    ----------
    scan_number, size, sha256 :
        The scan in the device's buffer, from STATUS.
    max_chunk, max_queue :
        The device's limits, from IDENTIFY.
    chunk : int, optional
        Fixed chunk length; ``None`` adapts it to the observed loss rate.
    window_bytes : int
        Most payload bytes requested but not yet received.
    chunks_per_request : int
        Chunks asked for by one READ.
    encoding : int
        0: the bytes are the raw payload; else the transfer encoding of the
        stream (``size``/``sha256`` are then the stream's).
    identity : (scan_number, size, sha256), optional
        The scan as STATUS describes it (default: the arguments), for :meth:`matches`.
    """

    def __init__(self, scan_number: int, size: int, sha256: bytes, max_chunk: int, max_queue: int,
                 chunk: Optional[int] = None, window_bytes: int = 65536, chunks_per_request: int = 32,
                 encoding: int = 0, identity: Optional[Tuple[int, int, bytes]] = None) -> None:
        self.scan_number = int(scan_number)
        self.size = int(size)
        self.sha256 = bytes(sha256)
        self.encoding = int(encoding)
        self.identity = ((int(identity[0]), int(identity[1]), bytes(identity[2])) if identity is not None
                         else (self.scan_number, self.size, self.sha256))
        self.max_chunk = max(16, int(max_chunk))
        self.max_queue = max(1, int(max_queue))
        self.adaptive = chunk is None
        # Adaptive transfers start short: until the loss rate is known, a window of long
        # chunks on a noisy line would be mostly lost; on a clean line the first dozen
        # short chunks cost a few milliseconds before the chunk grows to max_chunk.
        self.chunk = min(self.max_chunk, int(chunk)) if chunk else min(self.max_chunk, INITIAL_CHUNK)
        self.window_bytes = int(window_bytes)
        self.chunks_per_request = int(chunks_per_request)
        # grows with what arrives (see _reserve), so a size claim alone allocates nothing
        self.buffer = bytearray()
        self.received = RangeSet()
        self._queue: Deque[_Request] = deque()
        self._issued: Dict[int, Tuple[int, int, int]] = {}
        self._hold = False  # the device refused a READ: wait for frames before asking again
        self.stats = TransferStats(size_bytes=self.size, chunk_size=self.chunk,
                                   encoding="zstream" if self.encoding else "raw",
                                   payload_bytes=self.identity[1])
        # loss estimate of device->host frames, for the chunk size
        self._ok_frames = 0.0
        self._lost_frames = 0.0
        self._byte_loss = 0.0

    # -- bookkeeping --------------------------------------------------------
    @property
    def complete(self) -> bool:
        """Every byte received."""
        return self.received.total >= self.size

    @property
    def fraction(self) -> float:
        return self.received.total / self.size if self.size else 1.0

    @property
    def outstanding(self) -> int:
        """READ requests in flight."""
        return len(self._queue)

    @property
    def in_flight_bytes(self) -> int:
        """Payload bytes requested and not yet arrived (or found missing)."""
        return sum(r.end - r.cursor for r in self._queue)

    def in_flight_wire_bytes(self) -> int:
        """Wire bytes the device still has to send for the outstanding requests."""
        total = 0
        for r in self._queue:
            n = r.end - r.cursor
            total += n + (-(-n // r.chunk)) * DATA_OVERHEAD + 12 + n // 254
        return total

    def matches(self, scan_number: int, size: int, sha256: bytes) -> bool:
        """Whether the device still holds the scan this receiver is assembling."""
        return self.identity == (int(scan_number), int(size), bytes(sha256))

    def new_link(self) -> None:
        """Forget requests in flight (after a reconnect); keep what was received."""
        self._queue.clear()
        self._issued.clear()
        self.stats.reconnects += 1
        self.stats.chunks_received_per_link.append(0)

    def restart(self) -> None:
        """Throw the data away (after a whole-payload checksum failure)."""
        self.received.clear()
        self._queue.clear()

    def verify(self) -> bool:
        """Whether the assembled payload matches the device's SHA-256."""
        ok = len(self.buffer) == self.size and hashlib.sha256(self.buffer).digest() == self.sha256
        if not ok:
            self.stats.checksum_failures += 1
        return ok

    # -- planning -----------------------------------------------------------
    def plan(self) -> List[Tuple[int, int, int]]:
        """The READs to send now: a list of ``(offset, length, chunk)``.

        Call :meth:`sent` with the request id of each one sent.
        """
        out: List[Tuple[int, int, int]] = []
        if self._hold:
            return out
        in_flight = sum(r.end - r.cursor for r in self._queue)
        busy = sorted((r.cursor, r.end) for r in self._queue)
        per_request = max(self.chunk, min(self.chunk * self.chunks_per_request, self.window_bytes // 4))
        for start, end in self.received.missing(0, self.size):
            for s, e in _subtract(start, end, busy):
                while s < e:
                    length = min(e - s, per_request)
                    if len(self._queue) + len(out) >= self.max_queue:
                        return out
                    if (self._queue or out) and in_flight + length > self.window_bytes:
                        return out
                    out.append((s, length, self.chunk))
                    in_flight += length
                    s += length
        return out

    def sent(self, request_id: int, offset: int, length: int, chunk: int) -> None:
        """Record a READ put on the wire."""
        self._queue.append(_Request(request_id, offset, offset + length, chunk, offset))
        self._issued[request_id] = (offset, offset + length, chunk)
        self.stats.requests_sent += 1

    # -- receiving ----------------------------------------------------------
    def on_data(self, request_id: int, offset: int, data: bytes) -> bool:
        """Accept one DATA frame; return whether it brought new bytes.

        Frames of requests this receiver did not issue on this link, or
        outside their request's range, are ignored.
        """
        span = self._issued.get(request_id)
        end = offset + len(data)
        if (span is None or not data or offset < span[0] or end > span[1] or end > self.size
                or len(data) > span[2]):
            self.stats.ignored_frames += 1
            return False
        self._hold = False
        self._advance(request_id, offset, end)
        new = False
        self._reserve(end)
        for s, e in self.received.missing(offset, end):
            self.buffer[s:e] = data[s - offset:e - offset]
            self.received.add(s, e)
            new = True
        if new:
            self.stats.chunks_received += 1
            self.stats.chunks_received_per_link[-1] += 1
        else:
            self.stats.duplicate_chunks += 1
        self.stats.received_bytes = self.received.total
        return new

    def on_done(self, request_id: int, end_offset: int) -> None:
        """Accept a READ_DONE: the request is finished; whatever of it is missing is a gap."""
        span = self._issued.get(request_id)
        if span is None:
            return
        end_offset = min(max(int(end_offset), span[0]), span[1])
        self._advance(request_id, end_offset, end_offset, done=True)

    def _reserve(self, end: int) -> None:
        """Grow the buffer to hold ``[0, end)`` (``end`` is within the payload's size)."""
        if end > len(self.buffer):
            self.buffer.extend(bytes(end - len(self.buffer)))

    def on_rejected(self, request_id: int) -> None:
        """The device refused a READ (queue full, busy): request it again once frames flow."""
        self._queue = deque(r for r in self._queue if r.request_id != request_id)
        self._hold = True

    def on_silence(self) -> None:
        """Nothing arrived for too long: every outstanding request is considered lost."""
        if self._queue:
            self.stats.timeouts += 1
        self._queue.clear()
        self._hold = False

    def _advance(self, request_id: int, offset: int, end: int, done: bool = False) -> None:
        self._hold = False
        if not any(r.request_id == request_id for r in self._queue):
            return  # a late frame of a request already finished or given up
        # Requests are served in order: everything before this frame that has
        # not arrived is lost.
        while self._queue and self._queue[0].request_id != request_id:
            lost = self._queue.popleft()
            if lost.cursor < lost.end:
                self.stats.gaps_detected += 1
                if lost.cursor > lost.start:  # tail of a served request: frames lost on the way back
                    self._note_loss(lost.end - lost.cursor, lost.chunk)
        req = self._queue[0]
        if offset > req.cursor:
            self.stats.gaps_detected += 1
            self._note_loss(offset - req.cursor, req.chunk)
        if end > req.cursor:
            if not done:
                self._note_ok(req.chunk)
            req.cursor = end
        if done or req.cursor >= req.end:
            self._queue.popleft()

    # -- chunk size adaptation ----------------------------------------------
    def _note_ok(self, chunk: int) -> None:
        self._ok_frames += 1
        self._maybe_adapt(chunk)

    def _note_loss(self, nbytes: int, chunk: int) -> None:
        self._lost_frames += max(1, -(-nbytes // max(1, chunk)))
        self._maybe_adapt(chunk)

    def _maybe_adapt(self, chunk: int) -> None:
        n = self._ok_frames + self._lost_frames
        if not self.adaptive or n < 12 or chunk != self.chunk:
            return
        frame_loss = min(self._lost_frames / n, 0.999)
        frame_bytes = chunk + DATA_OVERHEAD + chunk / 254.0
        byte_loss = 1.0 - (1.0 - frame_loss) ** (1.0 / frame_bytes)
        # exponential memory across chunk-size changes
        self._byte_loss = byte_loss if self._byte_loss == 0.0 else 0.5 * (self._byte_loss + byte_loss)
        self._ok_frames = self._lost_frames = 0.0
        self.chunk = best_chunk(self._byte_loss, self.max_chunk)
        self.stats.chunk_size = self.chunk


def best_chunk(byte_loss: float, max_chunk: int) -> int:
    """Chunk length minimising the expected wire bytes per payload byte at ``byte_loss``."""
    best, best_cost = None, float("inf")
    for length in CHUNK_CANDIDATES:
        if length > max_chunk:
            break
        frame = length + DATA_OVERHEAD + length / 254.0
        cost = frame / (length * (1.0 - byte_loss) ** frame)
        if cost < best_cost:
            best, best_cost = length, cost
    return best or max_chunk


def _subtract(start: int, end: int, busy: List[Tuple[int, int]]) -> List[Tuple[int, int]]:
    """``[start, end)`` minus the sorted intervals ``busy``."""
    out = []
    pos = start
    for s, e in busy:
        if e <= pos or s >= end:
            continue
        if s > pos:
            out.append((pos, s))
        pos = max(pos, e)
    if pos < end:
        out.append((pos, end))
    return out
