"""TFRecord framing and CRC32C: real Waymo files, corruption with offsets, round trips."""

from __future__ import annotations

import gzip
import os
import struct

import numpy as np
import pytest

from mdnex.errors import MdnexError
from mdnex.io import tfrecord as tr


def test_crc32c_known_vector_and_vector_path_agree():
    assert tr.crc32c(b"123456789") == 0xE3069283
    assert tr._crc32c_pure(b"123456789") == 0xE3069283
    rng = np.random.default_rng(0)
    for n in (0, 1, 5, 4095, 4096, 4097, 70_001, 1 << 17):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        ref = tr._crc_scalar(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
        assert tr._crc32c_pure(data) == ref, n


def test_masked_crc_definition():
    crc = tr.crc32c(b"abc")
    assert tr.masked_crc32c(b"abc") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


@pytest.mark.parametrize("name,size", [("womd_scenario_input.tfrecord", 996_519),
                                       ("pvps_data_one_frame.tfrecord", 2_168_758)])
def test_real_files_one_record_valid_crcs(realdata, name, size):
    recs = list(tr.iter_records(realdata / "waymo" / name))
    assert len(recs) == 1 and recs[0][0] == 0 and len(recs[0][1]) == size
    assert tr.record_offsets(realdata / "waymo" / name) == [0]


def test_corrupt_payload_byte_names_file_and_offset(realdata, tmp_path):
    data = bytearray((realdata / "waymo" / "womd_scenario_input.tfrecord").read_bytes())
    good = tr.frame_record(b"second record")
    data[5000] ^= 0x01
    p = tmp_path / "bad.tfrecord"
    p.write_bytes(bytes(good) + bytes(data))
    recs = tr.iter_records(p)
    assert next(recs)[1] == b"second record"
    with pytest.raises(MdnexError) as e:
        next(recs)
    msg = str(e.value)
    assert str(p) in msg and f"byte offset {len(good)}" in msg and "payload CRC mismatch" in msg
    assert "\n" not in msg


def test_corrupt_length_and_truncation(tmp_path):
    rec = bytearray(tr.frame_record(b"x" * 100))
    bad_len = bytearray(rec)
    bad_len[0] ^= 0x40
    (tmp_path / "a").write_bytes(bytes(bad_len))
    with pytest.raises(MdnexError, match="byte offset 0: length CRC mismatch"):
        tr.read_records(tmp_path / "a")
    (tmp_path / "b").write_bytes(bytes(rec) + bytes(rec[:60]))
    with pytest.raises(MdnexError, match=f"byte offset {len(rec)}: truncated payload"):
        tr.read_records(tmp_path / "b")
    (tmp_path / "c").write_bytes(bytes(rec) + bytes(rec[:5]))
    with pytest.raises(MdnexError, match="truncated header"):
        tr.read_records(tmp_path / "c")
    with pytest.raises(MdnexError, match="truncated"):
        tr.record_offsets(tmp_path / "b")


def test_write_read_round_trip_offsets_and_gzip(tmp_path):
    payloads = [os.urandom(n) for n in (0, 1, 10, 5000, 123_457)]
    p = tmp_path / "rt.tfrecord"
    assert tr.write_records(p, payloads) == len(payloads)
    got = list(tr.iter_records(p))
    assert [g[1] for g in got] == payloads
    offs = tr.record_offsets(p)
    assert offs == [g[0] for g in got]
    assert offs[1] == 16 and tr.read_record_at(p, offs[3]) == payloads[3]
    # Header layout: uint64 length, masked CRC of those 8 bytes.
    raw = p.read_bytes()
    assert struct.unpack("<Q", raw[offs[2]:offs[2] + 8])[0] == 10
    gz = tmp_path / "rt.tfrecord.gz"
    gz.write_bytes(gzip.compress(raw))
    assert tr.read_records(gz) == payloads


def test_writer_is_atomic_on_error(tmp_path):
    p = tmp_path / "w.tfrecord"
    with pytest.raises(RuntimeError):
        with tr.TFRecordWriter(p) as w:
            w.write(b"abc")
            raise RuntimeError("boom")
    assert not p.exists() and not list(tmp_path.iterdir())
