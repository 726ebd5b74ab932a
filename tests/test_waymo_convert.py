"""Waymo CLI: globs, fault tolerance (a corrupt file fails alone), resume, windows."""

from __future__ import annotations

import json

from click.testing import CliRunner

from mdnex.cli import main


def test_corrupt_file_fails_alone_and_resume(realdata, tmp_path):
    good = realdata / "waymo/womd_scenario_input.tfrecord"
    data = bytearray(good.read_bytes())
    data[700_000] ^= 0xFF
    bad = tmp_path / "corrupt.tfrecord"
    bad.write_bytes(bytes(data))
    junk = tmp_path / "junk.tfrecord"
    junk.write_bytes(b"this is not a tfrecord file at all")
    out = tmp_path / "ds"
    r = CliRunner().invoke(main, ["convert", "waymo", "--input", str(good), "--input", str(tmp_path / "*.tfrecord"),
                                  "--out", str(out), "-q"])
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    assert f"{bad}: record at byte offset 0: payload CRC mismatch" in r.output
    assert f"{junk}: record at byte offset 0:" in r.output
    assert "3 items, 1 converted" in r.output
    ledger = [json.loads(p.read_text()) for p in (out / "ledger").glob("*.json")]
    assert sorted(e["status"] for e in ledger) == ["done", "failed", "failed"]
    r2 = CliRunner().invoke(main, ["convert", "waymo", "--input", str(good), "--out", str(out), "-q"])
    assert r2.exit_code == 0 and "1 already done" in r2.output
    # Repairing the damaged file and rerunning converts it and clears its failure.
    bad.write_bytes(good.read_bytes())
    junk.unlink()
    r3 = CliRunner().invoke(main, ["convert", "waymo", "--input", str(tmp_path / "*.tfrecord"),
                                   "--out", str(out), "-q"])
    assert r3.exit_code == 0, r3.output
    from mdnex.io.writer import DatasetWriter

    assert set(DatasetWriter(out, "t").failures()) == {str(junk)}


def test_missing_input_is_one_line(tmp_path):
    r = CliRunner().invoke(main, ["convert", "waymo", "--input", str(tmp_path / "nope*.tfrecord"),
                                  "--out", str(tmp_path / "ds")])
    assert r.exit_code == 2 and "no input matches" in r.output and "Traceback" not in r.output


def test_windows(realdata, tmp_path):
    import mdnex

    r = CliRunner().invoke(main, ["convert", "waymo", "--input", str(realdata / "waymo/womd_scenario_input.tfrecord"),
                                  "--out", str(tmp_path / "ds"), "--window-s", "4", "--stride-s", "2", "-q"])
    assert r.exit_code == 0, r.output
    ds = mdnex.open_dataset(tmp_path / "ds")
    assert list(ds.episodes["n_frames"]) == [41, 41, 41]
    assert list(ds.episodes["window_start_frame"]) == [0, 20, 40]
