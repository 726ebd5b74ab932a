"""Atomic writes and resume: a writer killed mid-episode leaves no half episode; a rerun resumes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import mdnex
from mdnex import paths
from mdnex.io.validate import validate_dataset

TESTS = Path(__file__).resolve().parent

WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    import pyarrow.parquet as pq
    from episode_factory import make_episode
    from mdnex.io.writer import DatasetWriter

    slow = sys.argv[2] == "slow"
    real_write = pq.write_table
    def write_then_stall(table, where, **kw):
        real_write(table, where, **kw)
        if slow and "episodes/.tmp-ep-0002" in str(where):
            print("STALLED", flush=True)
            time.sleep(60)
    pq.write_table = write_then_stall
    w = DatasetWriter(sys.argv[1], command="test")
    for i in range(4):
        if w.is_done(f"item-{{i}}"):
            print("SKIP", i, flush=True)
            continue
        w.write_item(f"item-{{i}}", [make_episode(f"ep-{{i:04d}}", n=60, seed=i)])
    w.finalize()
    print("DONE", flush=True)
""").format(tests=str(TESTS))


def test_kill_mid_episode_then_resume(tmp_path):
    root = tmp_path / "ds"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(root), "slow"], stdout=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    for line in proc.stdout:
        if line.startswith("STALLED") or time.time() > deadline:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    visible = sorted(p.name for p in (root / paths.EPISODES_DIR).iterdir() if not p.name.startswith("."))
    assert visible == ["ep-0000", "ep-0001"]  # the half-written ep-0002 is not visible
    assert not (root / paths.MANIFEST).exists()
    ledger = {json.loads(p.read_text())["item"] for p in (root / paths.LEDGER_DIR).glob("*.json")}
    assert ledger == {"item-0", "item-1"}

    out = subprocess.run([sys.executable, str(script), str(root), "fast"], capture_output=True, text=True, check=True)
    assert "SKIP 0" in out.stdout and "SKIP 1" in out.stdout and "DONE" in out.stdout
    assert not [p for p in (root / paths.EPISODES_DIR).iterdir() if p.name.startswith(".")]  # temp cleaned
    assert len(mdnex.open_dataset(root)) == 4
    assert validate_dataset(root) == []


def test_failed_item_keeps_its_message_and_is_retried(tmp_path):
    from episode_factory import make_episode

    from mdnex.io.writer import DatasetWriter

    w = DatasetWriter(tmp_path / "ds", command="test")
    w.record_failure("scene-0001", "can_bus/scene-0001_pose.json: broken JSON\n(line 3)")
    assert w.failures() == {"scene-0001": "can_bus/scene-0001_pose.json: broken JSON (line 3)"}
    assert not w.is_done("scene-0001")
    w.write_item("scene-0001", [make_episode("ep-1", n=30)])
    assert w.is_done("scene-0001") and w.failures() == {}
    m = w.finalize()
    assert m["counts"]["episodes"] == 1 and m["counts"]["failed_items"] == 0


def test_atomic_file_guarantees(tmp_path):
    """The one atomic writer: fixed or fresh temp name, shared-file mode, no temp left on error."""
    import pytest

    from mdnex.io.atomic import AtomicFile, fresh_tmp_dir, write_bytes_atomic

    target = tmp_path / "sub" / "a.bin"
    write_bytes_atomic(target, b"one")                       # creates the folder, fsyncs
    write_bytes_atomic(target, b"two", fsync=False, tmp=target.with_name(".tmp-a.bin"))
    assert target.read_bytes() == b"two" and sorted(p.name for p in target.parent.iterdir()) == ["a.bin"]
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask   # not mkstemp's 0600
    with pytest.raises(RuntimeError):
        with AtomicFile(target) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("writer died")
    assert target.read_bytes() == b"two" and sorted(p.name for p in target.parent.iterdir()) == ["a.bin"]
    d = fresh_tmp_dir(tmp_path / "out")
    (d / "x").write_text("stale")
    assert fresh_tmp_dir(tmp_path / "out") == d and not any(d.iterdir())
    assert d.name == f"{paths.TMP_PREFIX}out-{os.getpid()}"
