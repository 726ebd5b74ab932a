"""The five baselines run closed- and open-loop; SR order expert >= pure-pursuit > constant-velocity > random."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from test_eval_world import world_ds  # noqa: F401  (fixture)

from mdnex.eval import EvalConfig, evaluate
from mdnex.models.baselines.nav_filter import AdaptiveKF, RawLocaliser
from mdnex.models.baselines.tracking import DenseRoute
from mdnex.plugin import ModelSpec, load_model
from mdnex.sim.observation import SENSOR_FIELDS

BASELINES = ("expert", "pure-pursuit", "physnav-dg", "constant-velocity", "random")


@pytest.fixture(scope="module")
def closed_loop(world_ds, tmp_path_factory):
    root = tmp_path_factory.mktemp("cl")
    return {m: evaluate(world_ds, m, root / m, EvalConfig(quiet=True)) for m in BASELINES}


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
        s = evaluate(world_ds, m, tmp_path / m, EvalConfig(mode="open-loop", quiet=True))
        l2[m] = s["open_loop"]["l2_stp3_3s_m"]
        assert s["open_loop"]["frames"] == 9 * 81
    assert l2["expert"] < 0.05  # labels reproduce the (smoothed) logged path to centimetres
    assert l2["expert"] < l2["pure-pursuit"] < l2["constant-velocity"] < l2["random"], l2


def test_random_is_seeded_and_batch_independent(world_ds, tmp_path):
    a = evaluate(world_ds, "random", tmp_path / "a", EvalConfig(quiet=True, batch_size=9))
    b = evaluate(world_ds, "random", tmp_path / "b", EvalConfig(quiet=True, batch_size=2))
    c = evaluate(world_ds, ModelSpec.of("random", kwargs={"seed": 7}), tmp_path / "c", EvalConfig(quiet=True))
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


def _sensor_row(x, y, v, w, degraded=0.0):
    row = np.zeros(len(SENSOR_FIELDS))
    row[[SENSOR_FIELDS.index(k) for k in ("gnss_x_m", "gnss_y_m", "wheel_speed_mps", "imu_yaw_rate_radps",
                                          "gnss_degraded")]] = (x, y, v, w, degraded)
    return row


def test_adaptive_filter_learns_gnss_noise():
    rng = np.random.default_rng(0)
    for sd in (0.4, 2.0):
        kf = AdaptiveKF(dt_s=0.1, window=20)
        kf.start(0.0, 0.0, 0.0, 8.0)
        est = []
        for k in range(300):
            kf.step(_sensor_row(8.0 * 0.1 * k + rng.normal(0, sd), rng.normal(0, sd), 8.0, 0.0))
            est.append(np.sqrt(kf.R[0]))
        assert np.median(est[100:]) == pytest.approx(sd, rel=0.5), (sd, np.median(est[100:]))
    assert abs(kf.s[0] - 8.0 * 0.1 * 299) < 1.0 and abs(kf.s[3] - 8.0) < 0.3


def test_filter_beats_the_raw_sensors_in_an_urban_canyon():
    """5 m GNSS noise (the canyon level) with 30 % dropouts: fusion with wheel speed, gyro and the lane
    keeps the position error far below the raw fix's."""
    rng = np.random.default_rng(1)
    kf, raw = AdaptiveKF(dt_s=0.1), RawLocaliser(dt_s=0.1)
    for loc in (kf, raw):
        loc.start(0.0, 0.0, 0.0, 8.0)
    err_kf, err_raw = [], []
    for k in range(1, 200):
        x = 8.0 * 0.1 * k
        gx, gy = (np.nan, np.nan) if rng.random() < 0.3 else (x + rng.normal(0, 5), rng.normal(0, 5))
        row = _sensor_row(gx, gy, 8.0 + rng.normal(0, 0.05), rng.normal(0, 0.006), 1.0)
        err_kf.append(np.hypot(*(kf.step(row, (x, 0.0, 0.0))[:2] - (x, 0.0))))
        err_raw.append(np.hypot(*(raw.step(row)[:2] - (x, 0.0))))
    assert np.sqrt(np.mean(np.square(err_kf[50:]))) < 0.3 * np.sqrt(np.mean(np.square(err_raw[50:])))


def test_physnav_is_given_no_localisation_and_its_flags_switch_branches():
    from mdnex.models.baselines.physnav_dg import PhysNavDGModel
    from mdnex.sim.contract import LOCALISATION_ESTIMATED, Track, localisation_of, track_of

    assert not PhysNavDGModel.inputs & {"pose", "goal", "bev", "agents", "signals"}
    assert localisation_of(PhysNavDGModel.inputs) == LOCALISATION_ESTIMATED
    assert track_of(PhysNavDGModel.inputs) == Track.SENSOR
    full, blind = PhysNavDGModel(), PhysNavDGModel(semantic=False, filter=False)
    assert full.cue_model is not None and blind.cue_model is None
    assert full.training_lineage()["train_episode_ids"] and blind.training_lineage() is None
    assert full.config_hash() != blind.config_hash()


def test_cue_speed_stops_for_red_and_yields_but_runs_a_late_yellow():
    from mdnex.models.baselines.physnav_dg import PhysNavDGModel

    m = PhysNavDGModel(semantic=False)
    none = np.zeros(4)
    far = np.array([30.0, 30.0, 30.0])
    assert m._cue_speed(none, far, 10.0) == (np.inf, None)
    v, cause = m._cue_speed(np.array([0.9, 0, 0, 0]), np.array([10.0, 40, 40]), 8.0)
    assert cause == "red" and v == pytest.approx(np.sqrt(2 * 3.0 * 9.0))
    # yellow 6 m ahead at 12 m/s: comfortable braking (3 m/s^2) cannot stop, so it goes on
    assert m._cue_speed(np.array([0, 0.9, 0, 0]), np.array([6.0, 40, 40]), 12.0) == (np.inf, None)
    v, cause = m._cue_speed(np.array([0, 0, 0.2, 0.8]), np.array([40.0, 40, 4.0]), 5.0)
    assert cause == "vru" and v == 0.0


def test_physnav_explains_and_is_idempotent(world_ds):
    import mdnex
    from mdnex.eval.episodes import load_logged, logged_observations
    from mdnex.metrics.rules import load_rules
    from mdnex.sim.contract import episode_info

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
