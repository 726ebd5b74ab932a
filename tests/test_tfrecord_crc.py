"""CRC32C backends: the compiled ``google-crc32c`` (a dependency) and the numpy fallback give the
same values, and the fallback takes over when no compiled package can be imported."""

from __future__ import annotations

import struct
import sys

import numpy as np
import pytest

from mdnex.io import tfrecord as tr

# (data, CRC32C): RFC 3720 B.4 iSCSI test vectors and the common check value
VECTORS = [
    (b"", 0x00000000),
    (b"a", 0xC1D04330),
    (b"123456789", 0xE3069283),
    (bytes(32), 0x8A9136AA),
    (b"\xff" * 32, 0x62A8AB43),
    (bytes(range(32)), 0x46DD794E),
    (bytes(range(31, -1, -1)), 0x113FDB5C),
]


def _numpy_only(monkeypatch) -> None:
    """Make both compiled CRC32C packages unimportable."""
    monkeypatch.setitem(sys.modules, "google_crc32c", None)
    monkeypatch.setitem(sys.modules, "crc32c", None)


@pytest.mark.parametrize("data,want", VECTORS)
def test_known_vectors_both_backends(data, want):
    assert tr._crc32c_pure(data) == want
    assert tr.crc32c(data) == want


def test_compiled_backend_is_in_use():
    import google_crc32c  # a dependency of mdnex (pyproject.toml)

    assert google_crc32c.implementation == "c"
    assert tr.CRC_BACKEND == "native" and tr._NATIVE is not None


def test_random_buffers_agree():
    native = tr._native_crc32c()
    rng = np.random.default_rng(7)
    # around the scalar/vector switch, the 1024-byte lane size, and a few multi-lane sizes
    sizes = [1, 3, 4, 5, 7, 8, 9, 12, 100, 1023, 1024, 1025, tr._SMALL - 1, tr._SMALL, tr._SMALL + 1,
             8191, 65536, 65537, 300_001, 1 << 20]
    sizes += rng.integers(1, 200_000, 20).tolist()
    for n in sizes:
        data = rng.integers(0, 256, int(n), dtype=np.uint8).tobytes()
        assert native(data) == tr._crc32c_pure(data), n
        assert tr.crc32c(data) == tr._crc32c_pure(data), n


def test_buffer_types_accepted():
    data = b"123456789"
    for buf in (data, bytearray(data), memoryview(data)):
        assert tr.crc32c(buf) == 0xE3069283


def test_fallback_when_package_absent(monkeypatch):
    _numpy_only(monkeypatch)
    assert tr._native_crc32c() is None
    monkeypatch.setattr(tr, "_NATIVE", tr._native_crc32c())
    for data, want in VECTORS:
        assert tr.crc32c(data) == want
    rng = np.random.default_rng(3)
    data = rng.integers(0, 256, 50_000, dtype=np.uint8).tobytes()
    assert tr.crc32c(data) == tr._crc32c_pure(data)


def test_framed_bytes_identical_across_backends(monkeypatch, tmp_path):
    rng = np.random.default_rng(11)
    payloads = [rng.integers(0, 256, int(n), dtype=np.uint8).tobytes() for n in (0, 1, 17, 5000, 70_000)]
    native = b"".join(tr.frame_record(p) for p in payloads)
    monkeypatch.setattr(tr, "_NATIVE", None)
    fallback = b"".join(tr.frame_record(p) for p in payloads)
    assert native == fallback
    head = struct.pack("<Q", 17)
    assert tr.masked_crc32c(head) == struct.unpack("<I", tr.frame_record(bytes(17))[8:12])[0]
    path = tmp_path / "x.tfrecord"
    path.write_bytes(native)
    assert tr.read_records(path) == payloads
