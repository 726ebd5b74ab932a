"""Scale-out: a local 2-CPU Ray cluster and a 2-process pool give exactly the single-process results."""

from __future__ import annotations

import json

import pytest
from test_eval_world import world_ds  # noqa: F401  (fixture)

from mdnex.eval import EvalConfig, evaluate

KEYS = ("sr", "spl", "collision_rate", "sr_ci95", "spl_ci95", "collision_rate_ci95", "infractions", "episodes")


def _outcomes(out):
    recs = {}
    for p in sorted((out / "episodes").glob("*.json")):
        d = json.loads(p.read_text())
        recs[p.stem] = (d["status"], d["summary"], d["outcome"])
    return recs


@pytest.fixture(scope="module")
def local_run(world_ds, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    return out, evaluate(world_ds, "physnav-dg", out, EvalConfig(batch_size=3, quiet=True))


def test_process_pool_matches_single_process(world_ds, local_run, tmp_path):
    out1, s1 = local_run
    s2 = evaluate(world_ds, "physnav-dg", tmp_path / "pool", EvalConfig(batch_size=3, workers=2, quiet=True))
    assert {k: s1[k] for k in KEYS} == {k: s2[k] for k in KEYS}
    assert _outcomes(out1) == _outcomes(tmp_path / "pool")


def test_ray_matches_local(world_ds, local_run, tmp_path, ray_module):
    ray = ray_module
    out1, s1 = local_run
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        s2 = evaluate(world_ds, "physnav-dg", tmp_path / "ray",
                      EvalConfig(batch_size=3, workers=2, executor="ray", quiet=True))
    finally:
        ray.shutdown()
    assert s2["run"]["executor"] == "ray"
    assert {k: s1[k] for k in KEYS} == {k: s2[k] for k in KEYS}
    assert _outcomes(out1) == _outcomes(tmp_path / "ray")
