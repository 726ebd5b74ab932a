"""Aggregates: SR / SPL / collision-rate composition, per-infraction rates, log-clustered CIs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mdnex.metrics.aggregate import paired_bootstrap, summarize
from mdnex.metrics.bootstrap import BootstrapSettings, cluster_bootstrap
from mdnex.metrics.outcome import EpisodeOutcome, Infraction
from mdnex.metrics.rules import load_rules


def outcome(eid, log, success, spl=1.0, infractions=(), source="nuscenes", tags=("day",), path=50.0):
    term = "goal" if success else (infractions[-1].name.lower() if infractions else "timeout")
    return EpisodeOutcome(episode_id=eid, log_id=log, source=source, tags=tags, success=success,
                          spl=spl if success else 0.0, goal_reached=success, termination=term, termination_step=60,
                          termination_time_s=6.0, path_length_m=path, optimal_length_m=48.0, progress_ratio=1.0,
                          infractions=tuple(infractions), stale_share=0.0, queries=60, log_inconsistent=0,
                          trajectory=np.zeros((61, 4)))


def ev(name, severity="major", step=10):
    return Infraction(name, step, step * 0.1, severity)


@pytest.fixture(scope="module")
def rules():
    return load_rules()


def test_summary_fields_and_composition(rules):
    outs = [
        outcome("a", "L1", True, 0.9),
        outcome("b", "L1", True, 0.7, [ev("OVERSPEED", "minor")]),            # success, but a rule violation
        outcome("c", "L2", False, infractions=[ev("CONTACT", "minor"), ev("AT_FAULT_COLLISION")]),
        outcome("d", "L2", False, infractions=[ev("OFF_ROUTE")], source="waymo", tags=("night",)),
    ]
    s = summarize(outs, rules, "fp-123", {"name": "expert"})
    assert s["episodes"] == 4 and s["logs"] == 2
    assert s["sr"] == 0.5 and s["spl"] == pytest.approx((0.9 + 0.7) / 4)
    # collision rate: contact or a traffic rule (overspeed counts, leaving the route does not)
    assert s["collision_rate"] == 0.5 and s["cr_contact"] == 0.25 and s["cr_at_fault"] == 0.25
    assert s["infractions"]["OVERSPEED"] == 0.25 and s["infractions"]["OFF_ROUTE"] == 0.25
    assert s["infractions_major"]["OVERSPEED"] == 0.0
    assert s["events_per_km"]["CONTACT"] == pytest.approx(1 / 0.2)
    for k in ("sr_ci95", "spl_ci95", "collision_rate_ci95"):
        lo, hi = s[k]
        assert lo <= s[k[:-5]] <= hi
    assert s["rules_version"] == rules.version and s["rules_hash"] == rules.hash
    assert s["dataset_fingerprint"] == "fp-123" and s["model"] == {"name": "expert"}
    assert s["by_source"]["groups"]["waymo"]["sr"] == 0.0 and s["by_source"]["macro"]["sr"] == pytest.approx(1 / 3)
    assert s["by_tag"]["groups"]["night"]["episodes"] == 1
    assert s["terminations"] == {"at_fault_collision": 1, "goal": 2, "off_route": 1}
    json.dumps(s, allow_nan=False)  # summary.json is strict JSON


def test_single_and_empty_runs_are_strict_json(rules):
    one = summarize([outcome("a", "L1", True)], rules, "fp", "m")
    assert one["sr"] == 1.0 and one["sr_ci95"] == [1.0, 1.0] and one["sr_std"] is None
    none = summarize([], rules, "fp", "m")
    assert none["episodes"] == 0 and none["sr"] is None
    json.dumps(one, allow_nan=False), json.dumps(none, allow_nan=False)


def test_bootstrap_resamples_logs_not_episodes():
    # two logs of 50 identical windows each: episode-level resampling would give a narrow CI,
    # log-level resampling can only produce 0, 0.5 or 1
    v = {"x": np.r_[np.ones(50), np.zeros(50)]}
    logs = ["A"] * 50 + ["B"] * 50
    ci = cluster_bootstrap(v, logs, BootstrapSettings(4000, 0.95, 0))["x"]
    assert ci == [0.0, 1.0]
    single = cluster_bootstrap(v, ["A"] * 100, BootstrapSettings(1000, 0.95, 0))["x"]
    assert single == [0.5, 0.5]


def test_bootstrap_ci_shrinks_with_more_logs():
    rng = np.random.default_rng(0)
    small = rng.random(20) < 0.8
    big = rng.random(2000) < 0.8
    s = BootstrapSettings(2000, 0.95, 0)
    w_small = np.diff(cluster_bootstrap({"x": small.astype(float)}, [str(i) for i in range(20)], s)["x"])
    w_big = np.diff(cluster_bootstrap({"x": big.astype(float)}, [str(i) for i in range(2000)], s)["x"])
    assert w_big[0] < w_small[0] / 5


def test_paired_bootstrap(rules):
    a = [outcome(f"e{i}", f"L{i // 2}", True) for i in range(40)]
    b = [outcome(f"e{i}", f"L{i // 2}", i % 4 != 0) for i in range(40)]  # B fails every 4th episode
    same = paired_bootstrap(a, a, rules)
    assert same["sr"]["delta"] == 0.0 and same["sr"]["ci95"] == [0.0, 0.0] and same["sr"]["p_value"] == 1.0
    d = paired_bootstrap(a, b, rules)
    assert d["episodes"] == 40 and d["sr"]["delta"] == pytest.approx(0.25)
    assert d["sr"]["ci95"][0] > 0 and d["sr"]["p_value"] < 0.01
    with pytest.raises(ValueError):
        paired_bootstrap(a, [outcome("other", "L", True)], rules)


def test_outcome_validation():
    with pytest.raises(ValueError):
        outcome("x", "L", True, spl=1.5)
    with pytest.raises(ValueError):
        Infraction("BUMPED", 1, 0.1, "major")
    with pytest.raises(ValueError):
        Infraction("CONTACT", 1, 0.1, "severe")
