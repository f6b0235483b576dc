"""The compressed form of a scan payload on the link (transfer encoding 1, "RLZSTR" v1).

A range grid and its image are very redundant (smooth depth, large empty areas,
8-bit colour), so a device that announces ``CAP_ZSTREAM`` in IDENTIFY can serve
its scan payload also as this *encoded stream*, read by offset exactly like the
payload itself (READ_ENCODED instead of READ; same windowing, resume and
whole-stream SHA-256).  The stream is a table of independently decodable
blocks, each a range of the raw payload with its own filter, codec and CRC-32::

    offset   size  field
    0        8     magic b"RLZSTR\\x00\\x01" (stream name, NUL, stream version 1)
    8        4     raw_size     u32le: bytes of the raw payload
    12       4     block_count  u32le: N
    16       28*N  block table, N entries in raw order
    16+28N   ...   the encoded blocks, each at its enc_offset

    entry = codec u8        0 stored (the raw bytes), 1 zstd (one zstd frame)
            filter u8       0 none, 1 row delta (below); stored blocks have 0
            elem u8         integer width of the row delta: 1, 2 or 4 bytes
            stride u8       delta distance in elements (3: x/y/z or r/g/b)
            row_bytes u32le length of one row (the delta restarts each row)
            raw_offset u32le, raw_length u32le   the block's range of the raw payload
            enc_offset u32le, enc_length u32le   its encoded bytes in this stream
            crc u32le       CRC-32 (as zlib.crc32) of the block's raw bytes

The blocks tile the raw payload in order, without gaps or overlaps.  The
*row delta* reads each row as little-endian unsigned integers of ``elem``
bytes, ``x[0..n)``, and writes ``d[i] = x[i] - x[i - stride]`` modulo
``2^(8 elem)`` (``d[i] = x[i]`` for ``i < stride``); the ``d`` of all the
block's rows, in order, are then split into ``elem`` byte planes (first every
value's byte 0, then every byte 1, ...).  For the points section (float32
x/y/z, ``elem`` 4, ``stride`` 3) this predicts each coordinate's bit pattern
from the pixel to its left, so smooth depth leaves small differences and runs
of NaN leave zeros; for the image (``elem`` 1 or 2, ``stride`` 3) each channel
from its left neighbour.  Header and mask blocks are compressed unfiltered.  A
block that would not shrink is stored, so incompressible data costs only the
table (28 bytes per block).

Decoding checks everything before it allocates or writes: the magic, the raw
size against the one STATUS announced, the table's bounds and tiling, each
block's length (at most :data:`MAX_BLOCK`), a zstd frame that declares
exactly the block's length, and each block's CRC-32; the reassembled payload
is then checked against the SHA-256 in STATUS, as an uncompressed transfer is.
"""
from __future__ import annotations

import hashlib
import struct
import zlib
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from ..errors import FormatError

#: Transfer encoding number of this stream (ENCODING_INFO / READ_ENCODED).
ENCODING_ZSTD_ROWS = 1
MAGIC = b"RLZSTR\x00\x01"
_HEAD = struct.Struct("<8sII")
_ENTRY = struct.Struct("<BBBBIIIIII")
ENTRY_SIZE = _ENTRY.size  # 28
CODEC_STORED, CODEC_ZSTD = 0, 1
FILTER_NONE, FILTER_ROW_DELTA = 0, 1
#: Raw bytes per block the encoder aims at (whole rows; at least one row).
BLOCK_TARGET = 128 * 1024
#: Largest raw block a decoder accepts.
MAX_BLOCK = 8 << 20
#: zstd level of the encoder (measured: level 3 compresses the virtual lab's scans 2.9-8.6x at
#: ~25 MB/s in Python; level 9 gains 3 % at a quarter of the speed).
ZSTD_LEVEL = 3


@dataclass(frozen=True)
class Block:
    """One entry of the block table."""

    codec: int
    filter: int
    elem: int
    stride: int
    row_bytes: int
    raw_offset: int
    raw_length: int
    enc_offset: int
    enc_length: int
    crc: int


def _zstd():
    import zstandard

    return zstandard


# -- the row delta --------------------------------------------------------------
_UINT = {1: np.dtype("u1"), 2: np.dtype("<u2"), 4: np.dtype("<u4")}


def _rows(raw: bytes, elem: int, row_bytes: int) -> np.ndarray:
    return np.frombuffer(raw, dtype=_UINT[elem]).reshape(len(raw) // row_bytes, row_bytes // elem)


def row_delta(raw: bytes, elem: int, stride: int, row_bytes: int) -> bytes:
    """Filter 1 of ``raw`` (whole rows of ``row_bytes``): row deltas, then byte planes."""
    x = _rows(raw, elem, row_bytes)
    d = x.copy()
    d[:, stride:] -= x[:, :-stride]  # wraps modulo 2^(8 elem), as specified
    planes = d.view(np.uint8).reshape(-1, elem).T
    return np.ascontiguousarray(planes).tobytes()


def undo_row_delta(filtered: bytes, elem: int, stride: int, row_bytes: int) -> bytes:
    """Inverse of :func:`row_delta`."""
    n = len(filtered) // elem
    d = np.ascontiguousarray(np.frombuffer(filtered, dtype=np.uint8).reshape(elem, n).T).view(_UINT[elem])
    rows = d.reshape(len(filtered) // row_bytes, row_bytes // elem)
    per = rows.shape[1]
    if per % stride:
        # a tail shorter than the stride: sum the whole elements per residue class
        out = np.empty_like(rows)
        for r in range(stride):
            out[:, r::stride] = np.cumsum(rows[:, r::stride], axis=1, dtype=rows.dtype)
    else:
        out = np.cumsum(rows.reshape(rows.shape[0], per // stride, stride), axis=1,
                        dtype=rows.dtype).reshape(rows.shape)
    return out.tobytes()


# -- encoding (device side) -------------------------------------------------------
def _layout(payload: bytes) -> List[Tuple[int, int, int, int, int]]:
    """How to cut ``payload`` into blocks: ``(start, end, elem, stride, row_bytes)``, elem 0 = unfiltered."""
    from .payload import _split

    try:
        header, _ = _split(payload)
        h, w = int(header["height"]), int(header["width"])
        k = 2 if header["image_dtype"] == "uint16" else 1
        spans = {str(n): (int(o), int(L)) for n, o, L in header["sections"]}
    except Exception:  # not a payload we know: compress it as bytes
        return [(0, len(payload), 0, 1, 0)]
    plan = []
    pos = 0
    for name, (o, L) in sorted(spans.items(), key=lambda kv: kv[1][0]):
        if o < pos:
            return [(0, len(payload), 0, 1, 0)]
        if o > pos:
            plan.append((pos, o, 0, 1, 0))
        if name == "points" and L == h * w * 12:
            plan.append((o, o + L, 4, 3, w * 12))
        elif name == "image" and L == h * w * 3 * k:
            plan.append((o, o + L, k, 3, w * 3 * k))
        else:
            plan.append((o, o + L, 0, 1, 0))
        pos = o + L
    if pos < len(payload):
        plan.append((pos, len(payload), 0, 1, 0))
    return plan


def encode_stream(payload: bytes, level: int = ZSTD_LEVEL, block_target: int = BLOCK_TARGET) -> bytes:
    """The encoded stream of ``payload`` (deterministic: same payload, same bytes)."""
    zstd = _zstd()
    compressor = zstd.ZstdCompressor(level=level, write_content_size=True, write_checksum=False)
    entries: List[Tuple[int, int, int, int, int, int, int, int]] = []  # all but enc_offset/enc_length
    data: List[bytes] = []
    for start, end, elem, stride, row_bytes in _layout(payload):
        step = max(1, block_target // row_bytes) * row_bytes if elem else block_target
        for s in range(start, end, step):
            e = min(end, s + step)
            raw = payload[s:e]
            packed = compressor.compress(row_delta(raw, elem, stride, row_bytes) if elem else raw)
            crc = zlib.crc32(raw) & 0xFFFFFFFF
            if len(packed) < len(raw):
                entries.append((CODEC_ZSTD, FILTER_ROW_DELTA if elem else FILTER_NONE, elem or 1,
                                stride if elem else 1, row_bytes if elem else 0, s, e - s, crc))
                data.append(packed)
            else:  # would not shrink: stored as it is
                entries.append((CODEC_STORED, FILTER_NONE, 1, 1, 0, s, e - s, crc))
                data.append(raw)
    n = len(entries)
    table = bytearray()
    pos = _HEAD.size + ENTRY_SIZE * n
    for (codec, filt, elem, stride, row_bytes, s, raw_len, crc), enc in zip(entries, data):
        table += _ENTRY.pack(codec, filt, elem, stride, row_bytes, s, raw_len, pos, len(enc), crc)
        pos += len(enc)
    return _HEAD.pack(MAGIC, len(payload), n) + bytes(table) + b"".join(data)


def stream_sha256(stream: bytes) -> bytes:
    """The SHA-256 ENCODING_INFO_REPLY carries for ``stream``."""
    return hashlib.sha256(stream).digest()


# -- decoding (host side) ---------------------------------------------------------
def read_table(stream: bytes, raw_size: int) -> List[Block]:
    """The block table of ``stream``, checked against ``raw_size`` (FormatError if anything is off)."""
    if len(stream) < _HEAD.size or stream[:len(MAGIC)] != MAGIC:
        raise FormatError("the encoded scan stream has a bad magic; the device may speak another stream version")
    _, size, n = _HEAD.unpack_from(stream, 0)
    if size != raw_size:
        raise FormatError(f"the encoded scan stream decodes to {size} bytes, but the device announced {raw_size}")
    if n > raw_size + 1 or _HEAD.size + ENTRY_SIZE * n > len(stream):
        raise FormatError(f"the encoded scan stream's table of {n} blocks does not fit in its {len(stream)} bytes")
    blocks = [Block(*_ENTRY.unpack_from(stream, _HEAD.size + ENTRY_SIZE * i)) for i in range(n)]
    pos = 0
    for i, b in enumerate(blocks):
        why = _block_problem(b, pos, len(stream))
        if why:
            raise FormatError(f"block {i} of the encoded scan stream is invalid: {why}")
        pos += b.raw_length
    if pos != raw_size:
        raise FormatError(f"the encoded scan stream's blocks cover {pos} of {raw_size} bytes")
    return blocks


def _block_problem(b: Block, expected_offset: int, stream_len: int) -> Optional[str]:
    if b.raw_offset != expected_offset:
        return f"it starts at {b.raw_offset}, not {expected_offset} (blocks must tile the payload in order)"
    if not 0 < b.raw_length <= MAX_BLOCK:
        return f"raw length {b.raw_length} is outside 1..{MAX_BLOCK}"
    if b.enc_offset + b.enc_length > stream_len:
        return f"its bytes {b.enc_offset}+{b.enc_length} run past the stream's end"
    if b.codec == CODEC_STORED:
        if b.filter != FILTER_NONE or b.enc_length != b.raw_length:
            return "a stored block must be unfiltered and as long as its raw range"
    elif b.codec != CODEC_ZSTD:
        return f"unknown codec {b.codec}"
    if b.filter == FILTER_ROW_DELTA:
        if b.elem not in _UINT or b.stride < 1 or b.row_bytes < b.elem or b.row_bytes % b.elem \
                or b.raw_length % b.row_bytes:
            return (f"row delta with elem {b.elem}, stride {b.stride}, row_bytes {b.row_bytes} does not fit "
                    f"{b.raw_length} bytes")
    elif b.filter != FILTER_NONE:
        return f"unknown filter {b.filter}"
    return None


def decode_block(stream: bytes, b: Block) -> bytes:
    """The raw bytes of one block (FormatError on a bad frame or CRC)."""
    enc = stream[b.enc_offset:b.enc_offset + b.enc_length]
    if b.codec == CODEC_STORED:
        raw = enc
    else:
        zstd = _zstd()
        try:
            declared = zstd.frame_content_size(enc)
            if declared != b.raw_length:
                raise FormatError(f"its zstd frame declares {declared} bytes, the table {b.raw_length}")
            raw = zstd.ZstdDecompressor().decompress(enc, max_output_size=b.raw_length)
        except zstd.ZstdError as exc:
            raise FormatError(f"its zstd frame is damaged ({exc})") from None
        if len(raw) != b.raw_length:
            raise FormatError(f"it decompresses to {len(raw)} bytes, not {b.raw_length}")
        if b.filter == FILTER_ROW_DELTA:
            raw = undo_row_delta(raw, b.elem, b.stride, b.row_bytes)
    if zlib.crc32(raw) & 0xFFFFFFFF != b.crc:
        raise FormatError("its CRC-32 does not match")
    return raw


def decode_stream(stream: bytes, raw_size: int) -> bytes:
    """The raw payload of ``stream`` (FormatError naming the block if anything is off)."""
    blocks = read_table(stream, raw_size)
    out = bytearray(raw_size)
    for i, b in enumerate(blocks):
        try:
            out[b.raw_offset:b.raw_offset + b.raw_length] = decode_block(stream, b)
        except FormatError as exc:
            raise FormatError(f"block {i} of the encoded scan stream is invalid: {exc}") from None
    return bytes(out)
