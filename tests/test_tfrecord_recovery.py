"""Damaged and truncated TFRecords: the intact records before the damage are read and convert,
the damage is one line naming file and byte offset, and ``resync`` goes on after it."""

from __future__ import annotations

import gzip
import json
import pickle
import struct

import numpy as np
import pytest
from click.testing import CliRunner

from mdnex.cli import main
from mdnex.io import tfrecord as tr
from mdnex.io import waymo_protos as wp

pytestmark = pytest.mark.chaos

SIZES = (10, 300, 5000, 70_001, 1, 2500)
HEADER_BYTES = 12
FOOTER_BYTES = 4
SCENARIO_STEPS = 91
FRAMES = 60
FRAME_DT_US = 100_000


def _file(tmp_path, name: str = "f.tfrecord", sizes=SIZES) -> tuple:
    """A TFRecord file of random payloads: (path, payloads, record offsets, raw bytes)."""
    rng = np.random.default_rng(len(name))
    payloads = [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in sizes]
    p = tmp_path / name
    tr.write_records(p, payloads)
    return p, payloads, tr.record_offsets(p), bytearray(p.read_bytes())


def _read_until_damage(path, **kw) -> tuple[list[int], tr.TFRecordDamage | None]:
    got: list[int] = []
    try:
        for off, _ in tr.iter_records(path, **kw):
            got.append(off)
    except tr.TFRecordDamage as e:
        return got, e
    return got, None


# --- (a) bit flips ------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [0, 3, 5])
def test_payload_bit_flip_yields_records_before_it(tmp_path, k):
    p, payloads, offs, raw = _file(tmp_path)
    raw[offs[k] + HEADER_BYTES] ^= 0x08
    p.write_bytes(bytes(raw))
    got, err = _read_until_damage(p)
    assert got == offs[:k]
    assert err is not None and err.offset == offs[k] and not err.at_end
    assert str(err) == f"{p}: record at byte offset {offs[k]}: payload CRC mismatch ({SIZES[k]} bytes)"
    # the cheap header walk does not read payloads: it keeps the chain of records
    assert list(tr.iter_offsets(p)) == offs


def test_length_bit_flip_breaks_the_chain(tmp_path):
    p, _, offs, raw = _file(tmp_path)
    raw[offs[2] + 1] ^= 0x01
    p.write_bytes(bytes(raw))
    got, err = _read_until_damage(p)
    assert got == offs[:2] and err.offset == offs[2]
    assert str(err) == f"{p}: record at byte offset {offs[2]}: length CRC mismatch (corrupt or not a TFRecord file)"
    with pytest.raises(tr.TFRecordDamage, match=f"byte offset {offs[2]}: length CRC mismatch"):
        list(tr.iter_offsets(p))


# --- (b) truncation -------------------------------------------------------------------------------------
def test_truncated_mid_payload_names_where_it_ends(tmp_path):
    p, _, offs, raw = _file(tmp_path)
    cut = offs[3] + HEADER_BYTES + 1000
    p.write_bytes(bytes(raw[:cut]))
    need = HEADER_BYTES + SIZES[3] + FOOTER_BYTES
    msg = (f"{p}: record at byte offset {offs[3]}: truncated payload (the file ends at byte {cut}; "
           f"the record needs {need} bytes, has {cut - offs[3]})")
    for reader in (lambda: _read_until_damage(p), lambda: _offsets_until_damage(p)):
        got, err = reader()
        assert got == offs[:3] and err.at_end and str(err) == msg


def _offsets_until_damage(path) -> tuple[list[int], tr.TFRecordDamage | None]:
    got: list[int] = []
    try:
        for off in tr.iter_offsets(path):
            got.append(off)
    except tr.TFRecordDamage as e:
        return got, e
    return got, None


def test_truncated_mid_header(tmp_path):
    p, _, offs, raw = _file(tmp_path)
    p.write_bytes(bytes(raw[:offs[4] + 5]))
    got, err = _read_until_damage(p)
    assert got == offs[:4]
    assert str(err) == (f"{p}: record at byte offset {offs[4]}: truncated header "
                        f"(the file ends at byte {offs[4] + 5}; 5 of 12 header bytes)")


def test_read_record_at_reports_damage_and_reads_gzip(tmp_path):
    p, payloads, offs, raw = _file(tmp_path)
    gz = tmp_path / "f.tfrecord.gz"
    gz.write_bytes(gzip.compress(bytes(raw)))
    assert tr.read_record_at(gz, offs[4]) == payloads[4]
    raw[offs[1] + HEADER_BYTES + 7] ^= 0x40
    p.write_bytes(bytes(raw))
    with pytest.raises(tr.TFRecordDamage, match=f"{p}: record at byte offset {offs[1]}: payload CRC mismatch"):
        tr.read_record_at(p, offs[1])
    assert tr.read_record_at(p, offs[2]) == payloads[2]


# --- (c) resync -------------------------------------------------------------------------------------------
def _resync(path, offsets_only: bool = False) -> tuple[list[int], list[tr.TFRecordSkip]]:
    skipped: list[tr.TFRecordSkip] = []
    if offsets_only:
        return list(tr.iter_offsets(path, resync=True, skipped=skipped)), skipped
    return [off for off, _ in tr.iter_records(path, resync=True, skipped=skipped)], skipped


@pytest.mark.parametrize("where", ["payload", "length", "footer"])
def test_resync_skips_exactly_the_damaged_record(tmp_path, where):
    p, payloads, offs, raw = _file(tmp_path)
    k = 2
    byte = {"payload": offs[k] + HEADER_BYTES + 3, "length": offs[k] + 2, "footer": offs[k + 1] - 1}[where]
    raw[byte] ^= 0x80
    p.write_bytes(bytes(raw))
    skipped: list[tr.TFRecordSkip] = []
    got = list(tr.iter_records(p, resync=True, skipped=skipped))
    assert [o for o, _ in got] == offs[:k] + offs[k + 1:]
    assert [pl for _, pl in got] == payloads[:k] + payloads[k + 1:]
    (s,) = skipped
    assert (s.offset, s.end, s.at_end) == (offs[k], offs[k + 1], False)
    assert str(s).startswith(f"{p}: record at byte offset {offs[k]}: ")
    assert str(s).endswith(f"; skipped bytes {offs[k]}-{offs[k + 1]} ({offs[k + 1] - offs[k]} bytes, "
                           "to the next valid record)")


def test_resync_over_junk_zeros_and_a_chance_header(tmp_path):
    """Junk between records, a long run of zero bytes, and inside the junk a valid-looking header
    whose payload CRC fails: the scan finds the real next record."""
    _, payloads, offs, raw = _file(tmp_path)
    rng = np.random.default_rng(7)
    fake_len = 40
    head = struct.pack("<Q", fake_len)
    fake = head + struct.pack("<I", tr.masked_crc32c(head)) + bytes(fake_len) + b"\0\0\0\0"
    junk = rng.integers(0, 256, 3000, dtype=np.uint8).tobytes() + fake + bytes(3 << 20) + b"\x01\x02\x03"
    p = tmp_path / "junk.tfrecord"
    p.write_bytes(bytes(raw[:offs[3]]) + junk + bytes(raw[offs[3]:]))
    want = offs[:3] + [o + len(junk) for o in offs[3:]]
    for offsets_only in (False, True):
        got, skipped = _resync(p, offsets_only)
        assert got == want
        assert [(s.offset, s.end) for s in skipped] == [(offs[3], offs[3] + len(junk))]
        assert "length CRC mismatch" in str(skipped[0])
    assert [pl for _, pl in tr.iter_records(p, resync=True)] == payloads


def test_resync_truncated_and_all_junk(tmp_path):
    p, _, offs, raw = _file(tmp_path)
    cut = offs[5] + 9
    p.write_bytes(bytes(raw[:cut]))
    got, skipped = _resync(p)
    assert got == offs[:5]
    assert [(s.offset, s.end, s.at_end) for s in skipped] == [(offs[5], cut, True)]
    assert str(skipped[0]).endswith(f"skipped bytes {offs[5]}-{cut} ({cut - offs[5]} bytes, to the end of the file)")
    junk = tmp_path / "junk"
    junk.write_bytes(b"this is not a tfrecord file at all")
    got, skipped = _resync(junk)
    assert got == [] and [(s.offset, s.end) for s in skipped] == [(0, 34)]


def test_resync_in_gzip_uses_decompressed_offsets(tmp_path):
    _, payloads, offs, raw = _file(tmp_path)
    raw[offs[1] + 3] ^= 0x10
    gz = tmp_path / "d.tfrecord.gz"
    gz.write_bytes(gzip.compress(bytes(raw)))
    for offsets_only in (False, True):
        got, skipped = _resync(gz, offsets_only)
        assert got == offs[:1] + offs[2:]
        assert [(s.offset, s.end) for s in skipped] == [(offs[1], offs[2])]
    # a cut gzip stream cannot be resynchronised: reading ends at the record that cannot be decompressed
    comp = gzip.compress(bytes(_file(tmp_path, "g.tfrecord")[3]))
    cut = tmp_path / "cut.tfrecord.gz"
    cut.write_bytes(comp[:len(comp) // 2])
    got, err = _read_until_damage(cut, resync=True)
    assert err is not None and "unreadable" in str(err) and got == offs[:len(got)] and got


def test_damage_errors_pickle(tmp_path):
    """Work items run in worker processes: their errors must cross back intact."""
    skip = tr.TFRecordSkip(tmp_path / "x", 10, "payload CRC mismatch (3 bytes)", 40, False)
    dmg = tr.TFRecordDamage(tmp_path / "x", 10, "truncated header", at_end=True)
    for e in (skip, dmg):
        back = pickle.loads(pickle.dumps(e))
        assert type(back) is type(e) and str(back) == str(e) and back.offset == 10 and back.at_end == e.at_end
    assert pickle.loads(pickle.dumps(skip)).end == 40


# --- (d) end to end: WOMD Scenario file ----------------------------------------------------------------
def _scenario(k: int) -> bytes:
    """A small 9.1 s Scenario: SDC plus two straight-driving tracks and one lane."""
    sc = wp.Scenario(scenario_id=f"scn-{k}", current_time_index=10, sdc_track_index=0)
    t_s = np.arange(SCENARIO_STEPS) * 0.1
    sc.timestamps_seconds.extend(t_s.tolist())
    for j in range(3):
        track = sc.tracks.add(id=100 + j, object_type=1)
        for t in t_s:
            track.states.add(center_x=(5.0 + k) * t, center_y=4.0 * j, center_z=0.0, heading=0.0, length=4.5,
                             width=2.0, height=1.6, velocity_x=5.0 + k, velocity_y=0.0, valid=True)
    lane = sc.map_features.add(id=7)
    lane.lane.type = 2
    for x in range(0, 80, 5):
        lane.lane.polyline.add(x=float(x), y=0.0, z=0.0)
    return sc.SerializeToString()


def _convert(inputs, out, *extra):
    args = ["convert", "waymo", *[a for p in inputs for a in ("--input", str(p))], "--out", str(out), "-q", *extra]
    return CliRunner().invoke(main, args)


def _episodes(out) -> list[str]:
    return sorted(p.name for p in (out / "episodes").iterdir() if not p.name.startswith("."))


def _failed_lines(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.startswith("failed: ")]


@pytest.fixture
def womd(tmp_path):
    p = tmp_path / "raw" / "training.tfrecord-00000-of-00001"
    p.parent.mkdir()
    tr.write_records(p, [_scenario(k) for k in range(5)])
    return p, tr.record_offsets(p), p.read_bytes()


def test_womd_damaged_middle_scenario_then_resync_then_repair(womd, tmp_path):
    p, offs, good = womd
    raw = bytearray(good)
    raw[offs[2] + 1] ^= 0x04  # the length field of scenario 2: the chain of records breaks there
    p.write_bytes(bytes(raw))
    out = tmp_path / "ds"
    r = _convert([p], out)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert _episodes(out) == ["scn-0", "scn-1"]
    assert _failed_lines(r.output) == [
        f"failed: {p}: record at byte offset {offs[2]}: length CRC mismatch (corrupt or not a TFRecord file)"]
    assert "3 items, 2 converted, 0 already done, 1 failed; 2 episodes written" in r.output
    ledger = {e["item"]: e for e in (json.loads(f.read_text()) for f in (out / "ledger").glob("*.json"))}
    assert ledger[f"{p}@{offs[2]}"]["status"] == "failed"

    r = _convert([p], out, "--resync")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert _episodes(out) == ["scn-0", "scn-1", "scn-3", "scn-4"]
    assert _failed_lines(r.output) == [
        f"failed: {p}: record at byte offset {offs[2]}: length CRC mismatch (corrupt or not a TFRecord file); "
        f"skipped bytes {offs[2]}-{offs[3]} ({offs[3] - offs[2]} bytes, to the next valid record)"]
    assert "5 items, 2 converted, 2 already done, 1 failed" in r.output

    p.write_bytes(good)
    r = _convert([p], out)
    assert r.exit_code == 0, r.output
    assert _episodes(out) == [f"scn-{k}" for k in range(5)]
    from mdnex.io.writer import DatasetWriter

    assert DatasetWriter(out, "t").failures() == {}


def test_womd_payload_damage_fails_only_its_record(womd, tmp_path):
    """A payload CRC mismatch leaves the CRC-checked length chain intact: only that scenario fails."""
    p, offs, good = womd
    raw = bytearray(good)
    raw[offs[2] + 500] ^= 0x01
    p.write_bytes(bytes(raw))
    r = _convert([p], tmp_path / "ds")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert _episodes(tmp_path / "ds") == ["scn-0", "scn-1", "scn-3", "scn-4"]
    n = offs[3] - offs[2] - HEADER_BYTES - FOOTER_BYTES
    assert _failed_lines(r.output) == [
        f"failed: {p}: record at byte offset {offs[2]}: payload CRC mismatch ({n} bytes)"]


def test_womd_truncated_file(womd, tmp_path):
    p, offs, good = womd
    cut = offs[3] + 777
    p.write_bytes(good[:cut])
    r = _convert([p], tmp_path / "ds")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert _episodes(tmp_path / "ds") == ["scn-0", "scn-1", "scn-2"]
    need = offs[4] - offs[3]
    assert _failed_lines(r.output) == [
        f"failed: {p}: record at byte offset {offs[3]}: truncated payload (the file ends at byte {cut}; "
        f"the record needs {need} bytes, has 777)"]


# --- (e) end to end: perception segment ------------------------------------------------------------------
def _frame(k: int) -> bytes:
    """Frame k of a 6 s straight drive at 8 m/s with one labelled car 20 m ahead."""
    fr = wp.Frame(timestamp_micros=1_600_000_000_000_000 + k * FRAME_DT_US)
    fr.context.name = "seg-recovery"
    x = 8.0 * k * FRAME_DT_US * 1e-6
    fr.pose.transform.extend([1.0, 0, 0, x, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0])
    lab = fr.laser_labels.add(type=1, id="car-1")
    lab.box.center_x, lab.box.length, lab.box.width, lab.box.height = 20.0, 4.5, 2.0, 1.6
    lab.metadata.speed_x = 0.0
    return fr.SerializeToString()


@pytest.fixture
def segment(tmp_path):
    p = tmp_path / "raw" / "segment-recovery_with_camera_labels.tfrecord"
    p.parent.mkdir()
    tr.write_records(p, [_frame(k) for k in range(FRAMES)])
    return p, tr.record_offsets(p), p.read_bytes()


def test_segment_with_damaged_frame_keeps_the_prefix_then_resyncs(segment, tmp_path):
    import mdnex

    p, offs, good = segment
    k = 45
    raw = bytearray(good)
    raw[offs[k] + 30] ^= 0x20
    p.write_bytes(bytes(raw))
    out = tmp_path / "ds"
    r = _convert([p], out)
    assert r.exit_code == 1 and "Traceback" not in r.output
    n = offs[k + 1] - offs[k] - HEADER_BYTES - FOOTER_BYTES
    assert _failed_lines(r.output) == [
        f"failed: {p}: record at byte offset {offs[k]}: payload CRC mismatch ({n} bytes); "
        f"converted the {k} frames (4.4 s) kept, tagged truncated_source"]
    assert "2 items, 1 converted, 0 already done, 1 failed; 1 episodes written" in r.output
    ds = mdnex.open_dataset(out)
    row = ds.episodes.iloc[0]
    assert row["episode_id"] == "seg-recovery" and row["n_frames"] == k and "truncated_source" in list(row["tags"])

    # with --resync the frames after the damaged one come back; the one-frame hole is bridged
    r = _convert([p], out, "--resync")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert _failed_lines(r.output) == [
        f"failed: {p}: record at byte offset {offs[k]}: payload CRC mismatch ({n} bytes); "
        f"skipped bytes {offs[k]}-{offs[k + 1]} ({offs[k + 1] - offs[k]} bytes, to the next valid record); "
        f"converted the {FRAMES} frames (5.9 s) kept, tagged truncated_source"]
    ep = mdnex.open_dataset(out).episode("seg-recovery")
    frames = ep.frames()
    assert len(frames) == FRAMES and int(frames["pose_interpolated"].sum()) == 1

    # repaired: converts whole, without the tag, and the damage entry is resolved
    p.write_bytes(good)
    r = _convert([p], out)
    assert r.exit_code == 0, r.output
    row = mdnex.open_dataset(out).episodes.iloc[0]
    assert row["n_frames"] == FRAMES and "truncated_source" not in list(row["tags"])
    from mdnex.io.writer import DatasetWriter

    assert DatasetWriter(out, "t").failures() == {}


def test_segment_damaged_early_is_refused_unless_resync(segment, tmp_path):
    p, offs, good = segment
    k = 20
    raw = bytearray(good)
    raw[offs[k] + 2] ^= 0x01
    p.write_bytes(bytes(raw))
    r = _convert([p], tmp_path / "ds")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert _failed_lines(r.output) == [
        f"failed: {p}: record at byte offset {offs[k]}: length CRC mismatch (corrupt or not a TFRecord file); "
        "the intact frames span 1.9 s, under the 4 s a damaged segment needs: segment not converted"]
    assert _episodes(tmp_path / "ds") == []
    r = _convert([p], tmp_path / "ds", "--resync")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert _episodes(tmp_path / "ds") == ["seg-recovery"]
    assert _failed_lines(r.output)[0].startswith(f"failed: {p}: record at byte offset {offs[k]}: length CRC mismatch")
    assert "1 failed" in r.output and "Traceback" not in r.output


def test_segment_truncated(segment, tmp_path):
    import mdnex

    p, offs, good = segment
    cut = offs[50] + 20
    p.write_bytes(good[:cut])
    r = _convert([p], tmp_path / "ds")
    assert r.exit_code == 1 and "Traceback" not in r.output
    need = offs[51] - offs[50]
    (line,) = _failed_lines(r.output)
    assert line == (f"failed: {p}: record at byte offset {offs[50]}: truncated payload (the file ends at byte {cut}; "
                    f"the record needs {need} bytes, has 20); converted the 50 frames (4.9 s) kept, tagged "
                    "truncated_source")
    ds = mdnex.open_dataset(tmp_path / "ds")
    row = ds.episodes.iloc[0]
    assert row["n_frames"] == 50 and "truncated_source" in list(row["tags"])
    damage = ds.episode("seg-recovery").lineage["source_damage"]
    assert damage == {"errors": [line.split(f"{p}: ", 1)[1].split("; converted")[0]], "resync": False,
                      "frames_read": 50, "frames_kept": 50, "span_kept_s": 4.9}


def test_segment_window_longer_than_the_kept_frames(segment, tmp_path):
    p, offs, good = segment
    p.write_bytes(good[:offs[50] + 20])
    r = _convert([p], tmp_path / "ds", "--window-s", "5.5")
    assert r.exit_code == 1 and "Traceback" not in r.output
    (line,) = _failed_lines(r.output)
    assert line.startswith(f"failed: {p}: record at byte offset {offs[50]}: truncated payload")
    assert line.endswith("; the 4.9 s of intact frames hold no 5.5 s window: segment not converted")
    assert _episodes(tmp_path / "ds") == []
