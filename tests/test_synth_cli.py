"""``mdnex synth`` on the command line: determinism, argument errors, unwritable output."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from mdnex.cli import main
from mdnex.synth.run import SynthConfig, synthesize


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(tmp_path):
    # short scenes keep the test fast; every product and image path is still exercised
    cfg = SynthConfig(scenes=2, seed=7, segment_s=3.0, scenario_s=3.0)
    synthesize(tmp_path / "a", cfg)
    synthesize(tmp_path / "b", cfg, workers=2)   # the worker count must not change a byte
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert len(a) > 60 and a == b
    assert any(k.endswith(".jpg") for k in a) and any(".tfrecord" in k for k in a)
    assert not any(Path(k).name.startswith(".tmp-") for k in a), "temporary files left behind"
    res = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "c"), "--scenes", "1", "--seed", "8", "-q",
                               "--formats", "nuscenes", "--no-images"])
    assert res.exit_code == 0, res.output
    c = _digest(tmp_path / "c")
    key = "nuscenes/v1.0-synth/ego_pose.json"
    assert c[key] != a[key], "a different seed must give a different world"


@pytest.mark.parametrize("args", [
    ["--scenes", "0"], ["--scenes", "x"], ["--seed", "-1"], ["--formats", "kitti"], ["--formats", ""],
])
def test_invalid_arguments_are_usage_errors(tmp_path, args):
    res = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "o"), *args])
    assert res.exit_code == 2
    assert "Usage:" in res.output and "Traceback" not in res.output


def test_missing_out_is_a_usage_error():
    res = CliRunner().invoke(main, ["synth"])
    assert res.exit_code == 2 and "--out" in res.output


def test_unwritable_output_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    res = CliRunner().invoke(main, ["synth", "--out", str(blocker / "sub"), "--scenes", "1", "-q"])
    assert res.exit_code != 0
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "sub" in lines[0]
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        res = CliRunner().invoke(main, ["synth", "--out", str(ro / "x"), "--scenes", "1", "-q"])
        assert res.exit_code != 0 and res.output.startswith("error:")
