"""``mdnex reproduce --data`` on the real Waymo files: every stage, reuse on rerun, one-line errors."""

from __future__ import annotations

import json
import shutil

from click.testing import CliRunner

from mdnex.cli import main
from mdnex.leaderboard.reproduce import eval_dir


def test_reproduce_on_real_waymo_files(realdata, tmp_path):
    data = tmp_path / "waymo"
    shutil.copytree(realdata / "waymo", data)
    out = tmp_path / "out"
    args = ["reproduce", "--data", str(data), "--out", str(out), "--models", "expert,random", "-q"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    st = json.loads((out / "stages.json").read_text())
    names = [s["name"] for s in st["stages"]]
    assert names == ["convert-waymo", "subset", "evaluate-expert", "evaluate-random", "evaluate-expert-reactive",
                     "evaluate-random-reactive", "report"]
    assert all(s["status"] == "done" and s["wall_s"] > 0 and s["peak_rss_mb"] > 50 for s in st["stages"])
    # the one-frame perception file cannot make an episode: a recorded partial conversion
    assert "pvps_data_one_frame" in st["stages"][0]["warning"]
    assert "| PhysNav-DG | reported |" in res.output
    assert "| XYZ-Drive | reported |" in res.output and "| expert | measured |" in res.output
    expert = json.loads((out / eval_dir("v2", "log") / "expert" / "summary.json").read_text())
    assert expert["sr"] == 1.0 and expert["episodes"] >= 1 and expert["agents"] == "log"
    reactive = json.loads((out / eval_dir("v2", "reactive") / "random" / "summary.json").read_text())
    assert reactive["agents"] == "reactive"
    # per-scenario SR / CR, one table per agent mode (real logs: every episode unlabelled)
    assert "Per scenario: SR % / collision rate" in res.output and "reactive agents" in res.output
    assert "unlabelled (" in (out / "scenarios.md").read_text() and (out / "scenarios.csv").exists()
    html = (out / "report" / "index.html").read_text()
    assert "Pipeline stages" in html and "evaluate-random" in html
    assert (out / "leaderboard.md").exists() and (out / "comparison.md").exists()
    res2 = CliRunner().invoke(main, args)
    assert res2.exit_code == 0, res2.output
    st2 = json.loads((out / "stages.json").read_text())
    assert [s["status"] for s in st2["stages"]] == ["reused"] * 7


def test_reproduce_bad_input_is_one_line(realdata, tmp_path):
    data = tmp_path / "bad"
    data.mkdir()
    blob = (realdata / "waymo" / "womd_scenario_input.tfrecord").read_bytes()
    (data / "cut.tfrecord").write_bytes(blob[: len(blob) // 2])
    res = CliRunner().invoke(main, ["reproduce", "--data", str(data), "--out", str(tmp_path / "o"),
                                    "--models", "expert", "-q"])
    assert res.exit_code != 0
    err = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "Traceback" not in res.output, res.output
