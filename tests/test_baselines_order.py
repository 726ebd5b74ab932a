"""The five baselines run closed- and open-loop; SR order expert >= pure-pursuit > constant-velocity > random."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mdnex.eval import evaluate
from mdnex.models.baselines.physnav_dg import AdaptiveKF, red_stop_distance_m
from mdnex.models.baselines.tracking import DenseRoute
from mdnex.plugin import load_model
from test_eval_world import world_ds  # noqa: F401  (fixture)

BASELINES = ("expert", "pure-pursuit", "physnav-dg", "constant-velocity", "random")


@pytest.fixture(scope="module")
def closed_loop(world_ds, tmp_path_factory):
    root = tmp_path_factory.mktemp("cl")
    return {m: evaluate(world_ds, m, root / m, quiet=True) for m in BASELINES}


def test_closed_loop_order(closed_loop):
    sr = {m: s["sr"] for m, s in closed_loop.items()}
    assert sr["expert"] == 1.0 and closed_loop["expert"]["collision_rate"] == 0.0
    assert sr["expert"] >= sr["pure-pursuit"] > sr["constant-velocity"] > sr["random"], sr
    assert sr["physnav-dg"] > sr["constant-velocity"], sr
    assert closed_loop["expert"]["privileged"] and not closed_loop["pure-pursuit"]["privileged"]
    for s in closed_loop.values():
        assert s["episodes"] == 9 and s["plugin_faults"]["episodes"] == 0
        for k in ("sr_ci95", "spl", "infractions", "rules_hash", "dataset_fingerprint", "model", "hardware",
                  "package_version", "latency"):
            assert k in s
    assert closed_loop["physnav-dg"]["explanations"]["with_explanation"] > 0


def test_open_loop_order(world_ds, tmp_path):
    l2 = {}
    for m in BASELINES:
        s = evaluate(world_ds, m, tmp_path / m, mode="open-loop", quiet=True)
        l2[m] = s["open_loop"]["l2_stp3_3s_m"]
        assert s["open_loop"]["frames"] == 9 * 81
    assert l2["expert"] < 0.05  # labels reproduce the (smoothed) logged path to centimetres
    assert l2["expert"] < l2["pure-pursuit"] < l2["constant-velocity"] < l2["random"], l2


def test_random_is_seeded_and_batch_independent(world_ds, tmp_path):
    a = evaluate(world_ds, "random", tmp_path / "a", quiet=True, batch_size=9)
    b = evaluate(world_ds, "random", tmp_path / "b", quiet=True, batch_size=2)
    c = evaluate(world_ds, "random", tmp_path / "c", quiet=True, model_kwargs={"seed": 7})
    for k in ("sr", "spl", "collision_rate"):
        assert a[k] == b[k]
    assert a["model"]["config_hash"] != c["model"]["config_hash"]
    pa = pd.read_parquet(tmp_path / "a" / "episodes" / "left-1-w01.parquet")
    pb = pd.read_parquet(tmp_path / "b" / "episodes" / "left-1-w01.parquet")
    np.testing.assert_array_equal(pa["steer_rad"], pb["steer_rad"])


def test_dense_route_passes_through_waypoints():
    t = np.linspace(0, np.pi / 2, 30)
    route = pd.DataFrame({"waypoint_index": np.arange(3), "station_m": [10.0, 20.0, 23.56],
                          "x_m": 15 * np.sin([10 / 15, 20 / 15, np.pi / 2]),
                          "y_m": 15 * (1 - np.cos([10 / 15, 20 / 15, np.pi / 2])),
                          "yaw_rad": [10 / 15, 20 / 15, np.pi / 2], "is_goal": [False, False, True]})
    r = DenseRoute.from_route(route)
    for _, w in route.iterrows():
        assert np.min(np.hypot(r.x - w.x_m, r.y - w.y_m)) < 0.3
    # the Hermite curve follows the arc between waypoints (radius 15 m)
    on_arc = r.station <= r.goal_station_m
    rad = np.hypot(r.x[on_arc], r.y[on_arc] - 15.0)
    assert np.max(np.abs(rad - 15.0)) < 0.3
    assert abs(r.length_m - 15 * np.pi / 2) < 0.5
    del t


def test_adaptive_filter_learns_measurement_noise():
    rng = np.random.default_rng(0)
    for sd in (0.02, 0.3):
        kf = AdaptiveKF(dt_s=0.1, window=20)
        est = []
        for k in range(300):
            x_true = 8.0 * 0.1 * k
            z = np.array([x_true + rng.normal(0, sd), rng.normal(0, sd), 0.0, 8.0, 0.0, np.nan])
            kf.step(z)
            est.append(np.sqrt(kf.R[0]))
        assert np.median(est[100:]) == pytest.approx(sd, rel=0.6, abs=0.02), (sd, np.median(est[100:]))
    # the filter tracks the motion with the noisy localisation
    assert abs(kf.s[0] - 8.0 * 0.1 * 299) < 0.5 and abs(kf.s[3] - 8.0) < 0.3


def test_red_stop_line_in_corridor():
    from mdnex import constants as C

    bev = np.zeros((len(C.BEV_LAYERS), 256, 256), np.uint8)
    assert red_stop_distance_m(bev) == float("inf")
    bev[C.BEV_LAYERS.index("signal_red"), 127 - 80, 110:145] = 1  # 8 m ahead, across the lane
    assert red_stop_distance_m(bev) == pytest.approx(8.0)
    side = np.zeros_like(bev)
    side[C.BEV_LAYERS.index("signal_red"), 127 - 80, 0:60] = 1    # another lane, on the left
    assert red_stop_distance_m(side) == float("inf")


def test_physnav_explains_and_is_idempotent(world_ds):
    import mdnex
    from mdnex.eval.episodes import load_logged, logged_observations
    from mdnex.sim.contract import episode_info
    from mdnex.metrics.rules import load_rules

    ds = mdnex.open_dataset(world_ds)
    ep = ds.episode("left-1-w01")
    m = load_model("physnav-dg")
    m.plugin.reset([episode_info(ep, load_rules(), False)])
    lg = load_logged(ep, m.inputs)
    for r in range(3):
        obs = logged_observations([lg], [r], m.inputs, 13)
        a1 = m.plugin.act(obs)
    a2 = m.plugin.act(obs)  # the same frame again: the same answer
    assert a1.steer_rad[0] == a2.steer_rad[0] and a1.explanation == a2.explanation
    assert a1.explanation[0].startswith("The car ") and 0.0 <= a1.confidence[0] <= 1.0
