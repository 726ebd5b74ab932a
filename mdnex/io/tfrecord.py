"""TFRecord framing: read and write records with masked CRC32C checks.

Each record is ``uint64 length | uint32 masked_crc(length) | payload | uint32 masked_crc(payload)``
(little-endian, no file header). CRC32C uses the Castagnoli polynomial, computed by the compiled
``google-crc32c`` package (a dependency; the ``crc32c`` package is used instead when only it is
installed); without either, a vectorised numpy implementation (slicing-by-8 over many independent
chunks, combined with GF(2) shift operators) gives the same values.

A damaged record (truncation, implausible length, CRC mismatch) raises :class:`TFRecordDamage`
naming the file and the record's byte offset, after the intact records before it have been
yielded. With ``resync`` the reader instead scans forward to the next valid record (length CRC,
sane length and payload CRC all match; the 12-byte header test runs vectorised over all
positions of a block first) and reports each skipped stretch as a :class:`TFRecordSkip`.
Gzip-compressed files (``.gz`` / gzip magic) are read transparently; offsets then refer to
the decompressed stream, and a damaged gzip stream itself ends reading (nothing after it can
be decompressed).
"""

from __future__ import annotations

import contextlib
import gzip
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO, cast

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from mdnex.errors import MdnexError
from mdnex.io.atomic import AtomicFile
from mdnex.paths import TMP_PREFIX

_POLY = 0x82F63B78
_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
MAX_RECORD_BYTES = 1 << 34
"""A length field above this [bytes] is treated as corruption, not as a huge record."""


def _make_tables() -> np.ndarray:
    """(8, 256) uint32 slicing-by-8 tables; row 0 is the classic byte table."""
    t = np.zeros((8, 256), dtype=np.uint32)
    crc = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        crc = np.where(crc & 1, (crc >> 1) ^ np.uint32(_POLY), crc >> 1).astype(np.uint32)
    t[0] = crc
    for k in range(1, 8):
        t[k] = (t[k - 1] >> 8) ^ t[0][t[k - 1] & 0xFF]
    return t


_T = _make_tables()
_T0_LIST = _T[0].tolist()
_CHUNK = 1024
"""Bytes per independent lane of the vectorised CRC (a multiple of 8)."""
_SMALL = 4096
"""Inputs shorter than this [bytes] use the scalar table loop."""


def _crc_scalar(data: bytes, crc: int = 0) -> int:
    """Raw reflected CRC register update (no init/xor-out), one table lookup per byte."""
    t = _T0_LIST
    for b in data:
        crc = t[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


def _shift_columns(n_bytes: int) -> np.ndarray:
    """(32,) uint32: images of the 32 unit registers after ``n_bytes`` zero bytes (a GF(2) matrix)."""
    cols = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)
    for _ in range(n_bytes):
        cols = _T[0][cols & 0xFF] ^ (cols >> 8)
    return cols


_BITS = np.arange(32, dtype=np.uint32)
_COLS_CHUNK = _shift_columns(_CHUNK)


def _apply(cols: np.ndarray, regs: np.ndarray) -> np.ndarray:
    """Apply the GF(2) operator given by ``cols`` (32,) to registers (N,) uint32."""
    bits = ((regs[:, None] >> _BITS[None, :]) & 1).astype(bool)
    return np.bitwise_xor.reduce(np.where(bits, cols[None, :], np.uint32(0)), axis=1).astype(np.uint32)


def _compose(cols: np.ndarray) -> np.ndarray:
    """Columns of the operator applied twice."""
    return _apply(cols, cols)


def _crc_vector(data: bytes) -> int:
    """Raw CRC register (init 0) of ``data`` via independent lanes combined by shift operators."""
    n = len(data)
    lanes = -(-n // _CHUNK)
    n_lanes = 1 << (lanes - 1).bit_length()
    pad = n_lanes * _CHUNK - n
    # Leading zero bytes leave a zero-initialised register unchanged, so front padding is free.
    buf = np.zeros(n_lanes * _CHUNK, dtype=np.uint8)
    buf[pad:] = np.frombuffer(data, dtype=np.uint8)
    words = buf.reshape(n_lanes, _CHUNK // 8, 8)
    lo = words[:, :, 0:4].copy().view("<u4")[:, :, 0]
    hi = words[:, :, 4:8]
    t = _T
    reg = np.zeros(n_lanes, dtype=np.uint32)
    for s in range(_CHUNK // 8):
        x = reg ^ lo[:, s]
        h = hi[:, s]
        reg = (t[7][x & 0xFF] ^ t[6][(x >> 8) & 0xFF] ^ t[5][(x >> 16) & 0xFF] ^ t[4][x >> 24]
               ^ t[3][h[:, 0]] ^ t[2][h[:, 1]] ^ t[1][h[:, 2]] ^ t[0][h[:, 3]])
    cols = _COLS_CHUNK
    while len(reg) > 1:
        reg = _apply(cols, reg[0::2]) ^ reg[1::2]
        cols = _compose(cols)
    return int(reg[0])


def _crc32c_pure(data: bytes) -> int:
    """CRC32C (init and xor-out 0xFFFFFFFF) without native helpers."""
    data = bytes(data)
    if len(data) < _SMALL:
        return _crc_scalar(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    # For a reflected CRC, init 0xFFFFFFFF equals init 0 with the first 4 bytes complemented.
    head = bytes(b ^ 0xFF for b in data[:4])
    return _crc_vector(head + data[4:]) ^ 0xFFFFFFFF


def _native_crc32c():
    """A compiled CRC32C, or None: ``google-crc32c`` (a dependency of mdnex) when its C extension
    loads, else the ``crc32c`` package; its pure-Python mode would be slower than the numpy lanes."""
    try:
        import google_crc32c as _g  # type: ignore[import-not-found]
        if getattr(_g, "implementation", "c") == "c":
            return _g.value
    except ImportError:
        pass
    try:
        import crc32c as _c  # type: ignore[import-not-found]
        return _c.crc32c
    except ImportError:
        return None


_NATIVE = _native_crc32c()
CRC_BACKEND = "native" if _NATIVE else "numpy"
"""Which CRC32C is in use: ``native`` (compiled package) or ``numpy`` (the fallback)."""


def crc32c(data: bytes) -> int:
    """CRC32C of ``data`` (bytes or any contiguous buffer) as an unsigned 32-bit int."""
    if _NATIVE is not None:
        return _NATIVE(data if type(data) is bytes else bytes(data))
    return _crc32c_pure(data)


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC32C: rotate right by 15 and add 0xA282EAD8 (mod 2**32)."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


class TFRecordDamage(MdnexError):
    """A record that cannot be read, as one line naming the file and the record's byte offset.

    ``offset``: where the record starts [bytes; the decompressed stream for gzip]; ``reason``: what
    is wrong; ``at_end``: the data ends inside the record, so nothing follows it to resync to.
    """

    def __init__(self, path: str | os.PathLike, offset: int, reason: str, at_end: bool = False, note: str = ""):
        self.offset, self.reason, self.at_end, self.note = offset, reason, at_end, note
        super().__init__(path, f"record at byte offset {offset}: {reason}" + (f"; {note}" if note else ""))

    def __reduce__(self):
        return type(self), (self.where, self.offset, self.reason, self.at_end, self.note)


class TFRecordSkip(TFRecordDamage):
    """A stretch ``[offset, end)`` [bytes] that a resync skipped: a damaged record and everything up to
    the next valid record (``to_end``: up to the end of the data)."""

    def __init__(self, path: str | os.PathLike, offset: int, reason: str, end: int, to_end: bool):
        self.end = end
        tail = "to the end of the file" if to_end else "to the next valid record"
        super().__init__(path, offset, reason, at_end=to_end,
                         note=f"skipped bytes {offset}-{end} ({end - offset} bytes, {tail})")

    def __reduce__(self):
        return type(self), (self.where, self.offset, self.reason, self.end, self.at_end)


_UNREADABLE = (OSError, EOFError, zlib.error)
"""Errors of reading the file or its gzip stream: nothing after them can be read."""
_SCAN_BLOCK = 1 << 20
"""Bytes of header positions tested per numpy pass of the resync scan."""
_LENGTH_TOP_BYTE_MAX = MAX_RECORD_BYTES >> 32
"""A sane length field has byte 4 at most this and bytes 5-7 zero (the scan's cheap pre-filter)."""
_EMPTY_LENGTH_CRC = np.frombuffer(_FOOTER.pack(masked_crc32c(bytes(8))), np.uint8)
"""The 4 header CRC bytes of a zero-length record."""


def _open(path: Path) -> tuple[BinaryIO, int | None]:
    """The file (a gzip stream when it has the gzip magic) and its size [bytes] (None for gzip)."""
    f = open(path, "rb")
    if f.read(2) == b"\x1f\x8b":
        f.close()
        return gzip.open(path, "rb"), None
    f.seek(0)
    return f, os.fstat(f.fileno()).st_size


class _Stream:
    """Forward reader of a TFRecord byte stream (decompressed for gzip) by absolute offset [bytes].

    Bytes stay buffered until :meth:`drop`, so the resync scan can look ahead and step back within
    what it holds; the file itself is only ever read or sought forward (cheap for gzip too). The
    buffer is a list of the chunks as read, so a record read in one piece comes back uncopied.
    """

    def __init__(self, f: BinaryIO, size: int | None):
        self._f, self._size = f, size
        self._base = 0
        """Offset of the first buffered byte."""
        self._end = 0
        """Offset after the last buffered byte (where the file is positioned)."""
        self._chunks: list[bytes] = []

    def size_exceeded(self, end: int) -> bool:
        """Whether a plain file is shorter than ``end`` [bytes] (always False for gzip: size unknown)."""
        return self._size is not None and end > self._size

    def get(self, pos: int, n: int) -> bytes:
        """Bytes ``[pos, pos + n)``, fewer at the end of the data; ``pos`` must not lie before the buffer."""
        if pos > self._end:
            self.drop(pos)
        if pos + n > self._end:
            data = self._f.read(pos + n - self._end)
            if data:
                self._chunks.append(data)
                self._end += len(data)
        start = self._base
        for i, chunk in enumerate(self._chunks):  # noqa: B007 - i, the chunk holding pos, is read below
            if pos < start + len(chunk):
                break
            start += len(chunk)
        else:
            return b""
        lo = pos - start
        if lo + n <= len(chunk):
            return chunk if (lo, n) == (0, len(chunk)) else chunk[lo:lo + n]
        return b"".join([chunk[lo:], *self._chunks[i + 1:]])[:n]

    def drop(self, pos: int) -> int:
        """Forget the bytes before ``pos`` (seeking there unread if past the buffer); returns
        ``min(pos, end of data)``."""
        if pos >= self._end:
            reached = pos
            if pos > self._end:
                reached = self._f.seek(pos)
                reached = reached if self._size is None else min(reached, self._size)
            self._chunks.clear()
            self._base = self._end = pos
            return reached
        while self._base + len(self._chunks[0]) <= pos:
            self._base += len(self._chunks.pop(0))
        if pos > self._base:
            self._chunks[0] = self._chunks[0][pos - self._base:]
            self._base = pos
        return pos

    def end_of_data(self) -> int:
        """The length of the data [bytes] (reads a gzip stream to its end)."""
        return self._size if self._size is not None else self.drop(1 << 62)


class _Bad(Exception):
    """Internal: the record at hand is damaged (``reason``, ``at_end`` as in :class:`TFRecordDamage`)."""

    def __init__(self, reason: str, at_end: bool = False):
        super().__init__(reason)
        self.reason, self.at_end = reason, at_end


def _record_at(src: _Stream, pos: int, read_payload: bool, verify: bool) -> tuple[int, bytes | None] | None:
    """``(length, payload)`` of the record at ``pos`` (payload None when skipped unread, which checks
    only the length CRC); None at the end of the data. Raises :class:`_Bad` for a damaged record."""
    header = src.get(pos, _HEADER.size)
    if not header:
        return None
    if len(header) < _HEADER.size:
        raise _Bad(f"truncated header (the file ends at byte {pos + len(header)}; "
                   f"{len(header)} of {_HEADER.size} header bytes)", at_end=True)
    length, len_crc = _HEADER.unpack(header)
    if verify and masked_crc32c(header[:8]) != len_crc:
        raise _Bad("length CRC mismatch (corrupt or not a TFRecord file)")
    if length > MAX_RECORD_BYTES:
        raise _Bad(f"implausible length {length}")
    end = pos + _HEADER.size + length + _FOOTER.size
    if read_payload:
        payload = src.get(pos + _HEADER.size, length)
        footer = src.get(pos + _HEADER.size + length, _FOOTER.size)
        reached = pos + _HEADER.size + len(payload) + len(footer)
    else:
        payload, footer = None, b""
        reached = src.drop(end)
    if reached < end:
        raise _Bad(f"truncated payload (the file ends at byte {reached}; the record needs {end - pos} bytes, "
                   f"has {reached - pos})", at_end=True)
    if payload is not None and verify and masked_crc32c(payload) != _FOOTER.unpack(footer)[0]:
        raise _Bad(f"payload CRC mismatch ({length} bytes)")
    return length, payload


def _header_candidates(block: bytes) -> np.ndarray:
    """Offsets in ``block`` (ascending) where 12 bytes form a valid header: the masked CRC of the
    8 length bytes equals the next 4, and the length is at most about MAX_RECORD_BYTES (exact check
    later). All positions at once: byte pre-filters over the whole block, then one slicing-by-8
    step for each position left.
    """
    a = np.frombuffer(block, np.uint8)
    n = len(a) - _HEADER.size + 1
    if n <= 0:
        return np.zeros(0, np.int64)
    top_zero = (a[5:5 + n] == 0) & (a[6:6 + n] == 0) & (a[7:7 + n] == 0)
    low_zero = (a[0:n] == 0) & (a[1:1 + n] == 0) & (a[2:2 + n] == 0) & (a[3:3 + n] == 0) & (a[4:4 + n] == 0)
    # length 0 has one fixed CRC, so runs of zero bytes need no CRC work
    empty = top_zero & low_zero
    for k, byte in enumerate(_EMPTY_LENGTH_CRC):
        empty &= a[8 + k:8 + k + n] == byte
    idx = np.flatnonzero(top_zero & ~low_zero & (a[4:4 + n] <= _LENGTH_TOP_BYTE_MAX))
    win = sliding_window_view(a, _HEADER.size)[idx]
    x = np.ascontiguousarray(win[:, 0:4]).view("<u4")[:, 0] ^ np.uint32(0xFFFFFFFF)
    stored = np.ascontiguousarray(win[:, 8:12]).view("<u4")[:, 0]
    t = _T  # bytes 5-7 are zero here and the tables map 0 to 0, so 5 of the 8 lookups remain
    crc = (t[7][x & 0xFF] ^ t[6][(x >> 8) & 0xFF] ^ t[5][(x >> 16) & 0xFF] ^ t[4][x >> 24]
           ^ t[3][win[:, 4]]) ^ np.uint32(0xFFFFFFFF)
    masked = ((crc >> 15) | (crc << 17)) + np.uint32(_MASK_DELTA)
    return np.union1d(np.flatnonzero(empty), idx[masked == stored])


def _next_valid(src: _Stream, start: int) -> int | None:
    """Offset [bytes] of the first valid record at or after ``start`` (length CRC, sane length and
    payload CRC all match), or None when the data ends first."""
    pos = start
    while True:
        src.drop(pos)
        block = src.get(pos, _SCAN_BLOCK + _HEADER.size - 1)
        if len(block) < _HEADER.size:
            return None
        for off in _header_candidates(block).tolist():
            at = pos + off
            length = _HEADER.unpack(src.get(at, _HEADER.size))[0]
            if src.size_exceeded(at + _HEADER.size + length + _FOOTER.size):
                continue  # a chance CRC match whose payload would run past the end of the file
            try:
                if _record_at(src, at, True, True) is not None:
                    return at
            except _Bad:
                continue
        pos += len(block) - _HEADER.size + 1


@contextlib.contextmanager
def _stream(path: Path) -> Iterator[_Stream]:
    """The file as a :class:`_Stream`; a file that cannot be opened is one line naming it."""
    try:
        f, size = _open(path)
    except OSError as err:
        raise MdnexError(path, f"cannot open TFRecord file: {err.strerror or err}") from None
    with f:
        yield _Stream(f, size)


def _walk(path: str | os.PathLike, read_payload: bool, verify: bool, resync: bool,
          skipped: list[TFRecordDamage] | None) -> Iterator[tuple[int, bytes | None]]:
    """``(offset, payload or None)`` of each record; damage raises :class:`TFRecordDamage` after the
    records before it, or with ``resync`` is skipped up to the next valid record (appended to ``skipped``)."""
    path = Path(path)
    with _stream(path) as src:
        pos = 0
        while True:
            try:
                src.drop(pos)
                rec = _record_at(src, pos, read_payload, verify)
            except _UNREADABLE as err:
                raise TFRecordDamage(path, pos, f"unreadable ({err})") from None
            except _Bad as bad:
                if not resync:
                    raise TFRecordDamage(path, pos, bad.reason, bad.at_end) from None
                try:
                    nxt = None if bad.at_end else _next_valid(src, pos + 1)
                    end = src.end_of_data() if nxt is None else nxt
                except _UNREADABLE as err:
                    raise TFRecordDamage(path, pos, f"{bad.reason}; the data after it is unreadable ({err})") from None
                if skipped is not None:
                    skipped.append(TFRecordSkip(path, pos, bad.reason, end, to_end=nxt is None))
                if nxt is None:
                    return
                pos = nxt
                continue
            if rec is None:
                return
            length, payload = rec
            yield pos, payload
            pos += _HEADER.size + length + _FOOTER.size


def iter_records(path: str | os.PathLike, verify: bool = True, resync: bool = False,
                 skipped: list[TFRecordDamage] | None = None) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte_offset, payload)`` for every record of a TFRecord file.

    A damaged record (truncation, implausible length, CRC mismatch) raises :class:`TFRecordDamage`
    (file and offset) after the intact records before it. With ``resync`` it is skipped instead:
    reading goes on at the next valid record and each skipped stretch is appended to ``skipped``.
    """
    for offset, payload in _walk(path, True, verify, resync, skipped):
        yield offset, cast(bytes, payload)


def iter_offsets(path: str | os.PathLike, resync: bool = False,
                 skipped: list[TFRecordDamage] | None = None) -> Iterator[int]:
    """Byte offsets of the records, checking only the length CRCs (payloads are skipped unread);
    damage and ``resync`` as in :func:`iter_records` (the resync scan does check payload CRCs)."""
    for offset, _ in _walk(path, False, True, resync, skipped):
        yield offset


def read_records(path: str | os.PathLike, verify: bool = True) -> list[bytes]:
    """All payloads of a TFRecord file, in order."""
    return [p for _, p in iter_records(path, verify)]


def read_record_at(path: str | os.PathLike, offset: int, verify: bool = True) -> bytes:
    """The payload of the record starting at ``offset`` [bytes] (gzip: decompresses up to it)."""
    path = Path(path)
    with _stream(path) as src:
        try:
            src.drop(offset)
            rec = _record_at(src, offset, True, verify)
        except _UNREADABLE as err:
            raise TFRecordDamage(path, offset, f"unreadable ({err})") from None
        except _Bad as bad:
            raise TFRecordDamage(path, offset, bad.reason, bad.at_end) from None
    if rec is None:
        raise TFRecordDamage(path, offset, "no record there (the file ends before it)", at_end=True)
    return cast(bytes, rec[1])


def record_offsets(path: str | os.PathLike) -> list[int]:
    """Byte offsets of all records, checking only the length CRCs (payloads are skipped)."""
    return list(iter_offsets(path))


def frame_record(payload: bytes) -> bytes:
    """One framed record (header + payload + footer) as bytes."""
    payload = bytes(payload)
    head = struct.pack("<Q", len(payload))
    return (head + struct.pack("<I", masked_crc32c(head)) + payload
            + struct.pack("<I", masked_crc32c(payload)))


class TFRecordWriter:
    """Write records to a TFRecord file (atomic: written to a temp name, renamed on close)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._target = AtomicFile(self.path, self.path.with_name(f"{TMP_PREFIX}{self.path.name}"))
        self._f = open(self._target.tmp, "wb")
        self.count = 0

    def write(self, payload: bytes) -> int:
        """Append one record; returns its byte offset."""
        offset = self._f.tell()
        self._f.write(frame_record(payload))
        self.count += 1
        return offset

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
            self._target.commit()

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()
        self._target.abort()

    def __enter__(self) -> TFRecordWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_records(path: str | os.PathLike, payloads: Iterable[bytes]) -> int:
    """Write all ``payloads`` as one TFRecord file; returns the number of records."""
    with TFRecordWriter(path) as w:
        for p in payloads:
            w.write(p)
        return w.count
