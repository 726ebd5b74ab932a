"""TFRecord framing: read and write records with masked CRC32C checks.

Each record is ``uint64 length | uint32 masked_crc(length) | payload | uint32 masked_crc(payload)``
(little-endian, no file header). CRC32C uses the Castagnoli polynomial; the ``crc32c`` or
``google-crc32c`` package is used when installed, otherwise a vectorised numpy implementation
(slicing-by-8 over many independent chunks, combined with GF(2) shift operators).

A damaged record raises :class:`MdnexError` naming the file and the record's byte offset.
Gzip-compressed files (``.gz`` / gzip magic) are read transparently; offsets then refer to
the decompressed stream.
"""

from __future__ import annotations

import gzip
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from mdnex.errors import MdnexError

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
    try:
        import crc32c as _c  # type: ignore[import-not-found]
        return lambda d: _c.crc32c(bytes(d))
    except ImportError:
        pass
    try:
        import google_crc32c as _g  # type: ignore[import-not-found]
        return lambda d: _g.value(bytes(d))
    except ImportError:
        return None


_NATIVE = _native_crc32c()
CRC_BACKEND = "native" if _NATIVE else "numpy"


def crc32c(data: bytes) -> int:
    """CRC32C of ``data`` as an unsigned 32-bit int."""
    return _NATIVE(data) if _NATIVE else _crc32c_pure(data)


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC32C: rotate right by 15 and add 0xA282EAD8 (mod 2**32)."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def _open(path: Path):
    f = open(path, "rb")
    magic = f.read(2)
    f.seek(0)
    if magic == b"\x1f\x8b":
        f.close()
        return gzip.open(path, "rb")
    return f


def iter_records(path: str | os.PathLike, verify: bool = True) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte_offset, payload)`` for every record of a TFRecord file.

    Raises MdnexError (file and offset) on truncation, an implausible length or a CRC mismatch.
    """
    path = Path(path)
    try:
        f = _open(path)
    except OSError as err:
        raise MdnexError(path, f"cannot open TFRecord file: {err.strerror or err}") from None
    with f:
        offset = 0
        while True:
            try:
                header = f.read(_HEADER.size)
            except (OSError, EOFError) as err:
                raise MdnexError(path, f"record at byte offset {offset}: unreadable ({err})") from None
            if not header:
                return
            if len(header) < _HEADER.size:
                raise MdnexError(path, f"record at byte offset {offset}: truncated header "
                                       f"({len(header)} of {_HEADER.size} bytes)")
            length, len_crc = _HEADER.unpack(header)
            if verify and masked_crc32c(header[:8]) != len_crc:
                raise MdnexError(path, f"record at byte offset {offset}: length CRC mismatch "
                                       "(corrupt or not a TFRecord file)")
            if length > MAX_RECORD_BYTES:
                raise MdnexError(path, f"record at byte offset {offset}: implausible length {length}")
            try:
                payload = f.read(length)
                footer = f.read(_FOOTER.size)
            except (OSError, EOFError) as err:
                raise MdnexError(path, f"record at byte offset {offset}: unreadable ({err})") from None
            if len(payload) < length or len(footer) < _FOOTER.size:
                raise MdnexError(path, f"record at byte offset {offset}: truncated payload "
                                       f"({len(payload)} of {length} bytes)")
            if verify and masked_crc32c(payload) != _FOOTER.unpack(footer)[0]:
                raise MdnexError(path, f"record at byte offset {offset}: payload CRC mismatch "
                                       f"({length} bytes)")
            yield offset, payload
            offset += _HEADER.size + length + _FOOTER.size


def read_records(path: str | os.PathLike, verify: bool = True) -> list[bytes]:
    """All payloads of a TFRecord file, in order."""
    return [p for _, p in iter_records(path, verify)]


def read_record_at(path: str | os.PathLike, offset: int, verify: bool = True) -> bytes:
    """The payload of the record starting at ``offset`` (uncompressed files only)."""
    path = Path(path)
    with open(path, "rb") as f:
        f.seek(offset)
        header = f.read(_HEADER.size)
        if len(header) < _HEADER.size:
            raise MdnexError(path, f"record at byte offset {offset}: truncated header")
        length, len_crc = _HEADER.unpack(header)
        if verify and masked_crc32c(header[:8]) != len_crc:
            raise MdnexError(path, f"record at byte offset {offset}: length CRC mismatch")
        if length > MAX_RECORD_BYTES:
            raise MdnexError(path, f"record at byte offset {offset}: implausible length {length}")
        payload, footer = f.read(length), f.read(_FOOTER.size)
    if len(payload) < length or len(footer) < _FOOTER.size:
        raise MdnexError(path, f"record at byte offset {offset}: truncated payload")
    if verify and masked_crc32c(payload) != _FOOTER.unpack(footer)[0]:
        raise MdnexError(path, f"record at byte offset {offset}: payload CRC mismatch ({length} bytes)")
    return payload


def record_offsets(path: str | os.PathLike) -> list[int]:
    """Byte offsets of all records, checking only the length CRCs (payloads are skipped)."""
    path = Path(path)
    size = path.stat().st_size
    out: list[int] = []
    with open(path, "rb") as f:
        offset = 0
        while offset < size:
            f.seek(offset)
            header = f.read(_HEADER.size)
            if len(header) < _HEADER.size:
                raise MdnexError(path, f"record at byte offset {offset}: truncated header")
            length, len_crc = _HEADER.unpack(header)
            if masked_crc32c(header[:8]) != len_crc:
                raise MdnexError(path, f"record at byte offset {offset}: length CRC mismatch")
            end = offset + _HEADER.size + length + _FOOTER.size
            if end > size:
                raise MdnexError(path, f"record at byte offset {offset}: truncated payload")
            out.append(offset)
            offset = end
    return out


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
        self._tmp = self.path.with_name(f".tmp-{self.path.name}")
        self._f = open(self._tmp, "wb")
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
            os.replace(self._tmp, self.path)

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "TFRecordWriter":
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
