"""``mdnex ablate``: id resolution, the stage plan, and one real train + evaluate run."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

import mdnex.models.xyz_drive  # noqa: F401  (the model the ablations train)
from mdnex.errors import MdnexError
from mdnex.leaderboard.ablate import AblateConfig, plan, resolve_ids
from mdnex.leaderboard.reproduce import eval_dir


def test_ids_follow_table1_and_always_include_full():
    ids = resolve_ids(None)
    assert ids[:4] == ("Full", "A1", "A2", "A3") and len(ids) == 16 and ids[-1] == "G2"
    assert resolve_ids(("c2", "A1")) == ("Full", "C2", "A1")
    with pytest.raises(MdnexError, match="unknown ablation id 'Z9'"):
        resolve_ids(("Z9",))


def test_plan_trains_then_evaluates_each_id(tmp_path):
    cfg = AblateConfig(dataset=tmp_path / "ds", out=tmp_path / "out", ids=("Full", "E1"), steps=5, eval_limit=3)
    st = plan(cfg)
    assert [s.name for s in st] == ["train-full", "evaluate-full", "train-e1", "evaluate-e1"]
    tr = st[2].kwargs
    assert tr["dataset"] == str(tmp_path / "ds") and tr["ablation"] == "E1" and st[0].kwargs["ablation"] is None
    assert tr["options"]["max_steps"] == 5
    ev = st[3].kwargs
    assert ev["checkpoint"] == tr["out"] and ev["model"] == "xyz-drive"
    assert ev["config"]["split"] == "test" and ev["config"]["limit"] == 3
    assert st[3].after == ("train-e1",)


def test_ablate_full_run_writes_table1(tmp_path):
    from test_leaderboard_dataset import write_drivable_dataset

    from mdnex.cli import main

    ds = write_drivable_dataset(tmp_path / "ds", n_logs=2, n_test=1)
    out = tmp_path / "abl"
    res = CliRunner().invoke(main, ["ablate", str(ds), "--out", str(out), "--quick", "--only", "Full",
                                    "--steps", "1", "--limit", "1", "-q"])
    assert res.exit_code == 0, res.output
    rows = {r["id"]: r for r in json.loads((out / "table1.json").read_text())[0]["rows"]}
    assert len(rows) == 16 and rows["Full"]["episodes"] == 1
    assert 0.0 <= rows["Full"]["sr_measured"] <= 1.0 and rows["Full"]["sr_reported"] == 0.95
    assert rows["A1"]["sr_measured"] is None and rows["A1"]["sr_reported"] == 0.90
    assert json.loads((out / eval_dir("v2") / "full" / "ablation.json").read_text())["id"] == "Full"
    assert (out / "checkpoints" / "full.safetensors").stat().st_size > 1000
    assert "| Full | full model | 95.0 |" in res.output
