"""Open-loop metrics: action errors and L2 / collision under the ST-P3 and UniAD conventions."""

from __future__ import annotations

import numpy as np
import pytest

from mdnex.metrics import golden as G
from mdnex.metrics.config import metric_config
from mdnex.metrics.openloop import episode_open_loop, open_loop_record, pool_open_loop
from mdnex.metrics.rules import load_rules

N = 81


@pytest.fixture(scope="module")
def rules():
    return load_rules()


@pytest.fixture(scope="module")
def scene(rules):
    cfg = metric_config(rules)
    log = G.profile_path(np.full(N, 8.0))
    lead = G.Agent("lead", log + [12.0 + 1.35, 0.0])   # box centre 12 m ahead of the ego box centre
    return G.golden_scene("ol", log, cfg, rules.rollout, agents=[lead])


def _pooled(scene, steer, speed, rules):
    return pool_open_loop([open_loop_record(episode_open_loop(scene, steer, speed, rules), rules)], rules)


def test_expert_predictions_score_zero(rules, scene):
    res = _pooled(scene, scene.labels[:, 0], scene.labels[:, 1], rules)
    assert res["steer_mse_rad2"] == 0 and res["speed_norm_mae"] == 0
    assert res["samples"] == N - 30
    for h in ("1s", "2s", "3s"):
        assert res[f"l2_stp3_{h}_m"] < 1e-9 and res[f"l2_uniad_{h}_m"] < 1e-9
        assert res[f"cr_stp3_{h}"] == 0 and res[f"cr_uniad_{h}"] == 0


def test_faster_predictions_by_hand(rules, scene):
    # 11 m/s instead of 8: the rollout accelerates 0.4 m/s per step, v_k = min(8 + 0.4 k, 11)
    speed = np.full(N, 11.0 / 30.0)
    res = _pooled(scene, scene.labels[:, 0], speed, rules)
    assert res["speed_norm_mae"] == pytest.approx(3.0 / 30.0)
    v = np.minimum(8 + 0.4 * np.arange(1, 31), 11.0)
    ahead = np.cumsum(v * 0.1) - 0.8 * np.arange(1, 31)   # extra distance after k steps [m]
    assert res["l2_uniad_1s_m"] == pytest.approx(ahead[9])                    # at 1.0 s
    assert res["l2_stp3_1s_m"] == pytest.approx((ahead[4] + ahead[9]) / 2)    # mean of 0.5 s, 1.0 s
    assert res["l2_stp3_3s_m"] == pytest.approx(np.mean(ahead[4::5]))
    # bumper-to-bumper gap to the lead: 12 - 4.084 / 2 - 4.5 / 2 = 7.708 m, closed after 3.0 s only
    assert ahead[24] < 7.708 < ahead[29]
    assert res["cr_uniad_3s"] == 1.0 and res["cr_uniad_2s"] == 0.0
    assert res["cr_stp3_3s"] == pytest.approx(1 / 6)


def test_nan_predictions_count_only_where_finite(rules, scene):
    steer = scene.labels[:, 0].copy()
    steer[::2] = np.nan
    r = episode_open_loop(scene, steer, scene.labels[:, 1], rules)
    assert len(r["steer_err"]) == N // 2
    with pytest.raises(ValueError):
        episode_open_loop(scene, steer[:-1], scene.labels[:, 1], rules)


def test_records_pool_like_one_long_run(rules, scene):
    fast, slow = np.full(N, 11.0 / 30.0), np.full(N, 7.0 / 30.0)
    a = open_loop_record(episode_open_loop(scene, scene.labels[:, 0], fast, rules), rules)
    b = open_loop_record(episode_open_loop(scene, scene.labels[:, 0], slow, rules), rules)
    both, ra, rb = pool_open_loop([a, b], rules), pool_open_loop([a], rules), pool_open_loop([b], rules)
    assert both["samples"] == ra["samples"] + rb["samples"]
    for key in ("l2_uniad_3s_m", "l2_stp3_2s_m", "speed_norm_mae"):
        assert both[key] == pytest.approx((ra[key] + rb[key]) / 2)   # equal sample counts
    assert both["cr_uniad_3s"] == pytest.approx((ra["cr_uniad_3s"] + rb["cr_uniad_3s"]) / 2)
