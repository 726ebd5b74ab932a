"""The evaluator on real logs: two nuScenes scenes (ScenarioNet export) and one WOMD scenario."""

from __future__ import annotations

import pytest
from click.testing import CliRunner
from conftest import oracle_missing

from mdnex.cli import main
from mdnex.eval import EvalConfig, evaluate


@pytest.fixture(scope="module")
def real_ds(realdata, tmp_path_factory):
    root = tmp_path_factory.mktemp("real")
    sn, womd = realdata / "scenarionet" / "nuscenes_0", realdata / "waymo" / "womd_scenario_input.tfrecord"
    if not sn.is_dir() or not womd.is_file():
        oracle_missing("real ScenarioNet / WOMD files not present")
    r1 = CliRunner().invoke(main, ["convert", "scenarionet", "--input", str(sn), "--out", str(root / "nus"), "-q"])
    r2 = CliRunner().invoke(main, ["convert", "waymo", "--input", str(womd), "--out", str(root / "womd"), "-q"])
    assert r1.exit_code == 0 and r2.exit_code == 0, r1.output + r2.output
    return {"nuscenes": root / "nus", "waymo": root / "womd"}


@pytest.mark.parametrize("source", ["nuscenes", "waymo"])
def test_expert_and_trackers_on_real_logs(real_ds, tmp_path, source):
    res = {m: evaluate(real_ds[source], m, tmp_path / m, EvalConfig(split="all", quiet=True))
           for m in ("expert", "pure-pursuit", "random")}
    assert res["expert"]["sr"] == 1.0 and res["expert"]["collision_rate"] == 0.0
    assert res["pure-pursuit"]["sr"] >= res["random"]["sr"]
    assert res["random"]["sr"] == 0.0
    ol = evaluate(real_ds[source], "expert", tmp_path / "ol", EvalConfig(split="all", mode="open-loop", quiet=True))
    # real paths are reproduced by the labels up to the rollout limits (jitter, stops), not exactly
    assert ol["open_loop"]["steer_mae_rad"] == 0.0 and ol["open_loop"]["l2_uniad_3s_m"] < 0.5
