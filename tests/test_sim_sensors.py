"""The ``sensors`` input: noisy GNSS, IMU and wheel speed, seeded per episode (mdnex/sim/sensors.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mdnex.metrics import golden as G
from mdnex.metrics.config import metric_config
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.sim import contract
from mdnex.sim.observation import INPUTS, SENSOR_FIELDS, Actions, Observations
from mdnex.sim.sensors import (
    MEASURED_SCENE_0061,
    SENSOR_MODEL,
    URBAN_CANYON_TAG,
    SensorModel,
    episode_noise,
    episode_seed,
    has_canyon_tag,
)


@pytest.fixture(scope="module")
def rules():
    return load_rules("v2")


def _scene(eid: str, rules, n: int = 81, v: float = 8.0):
    return G.golden_scene(eid, G.profile_path(np.full(n, v)), metric_config(rules), rules.rollout)


def _sensor_rollout(eids, rules, steps: int = 40) -> dict[str, list[np.ndarray]]:
    sim = BatchRollout.from_scenes([_scene(e, rules) for e in eids], rules, frozenset({"sensors", "ego"}))
    got = {e: [] for e in eids}
    for _ in range(steps):
        if sim.done:
            break
        rows = sim.query_rows()
        obs = sim.observations(rows)
        for k, e in enumerate(obs.episode_ids):
            got[e].append(obs.sensors[k].copy())
        sim.step(sim.expert_actions(rows), rows)
    return got


def test_same_episode_gets_the_same_sensors_with_any_batch_mates(rules):
    alone = _sensor_rollout(["ep-a"], rules)["ep-a"]
    mixed = _sensor_rollout(["ep-b", "ep-a", "ep-c"], rules)
    assert len(alone) >= 30
    np.testing.assert_array_equal(np.array(alone), np.array(mixed["ep-a"]))
    assert not np.array_equal(np.array(mixed["ep-a"]), np.array(mixed["ep-b"]), equal_nan=True)


def test_the_seed_depends_on_the_episode_id_only():
    # SHA-256 of the id, not Python's salted hash(): every process and worker agrees
    assert episode_seed("ep-a") == episode_seed("ep-a") != episode_seed("ep-b")
    assert episode_seed("ep-a") == 0xb34b7bc63d255e92
    short, long = episode_noise("ep-a", 50, 0.1), episode_noise("ep-a", 400, 0.1)
    np.testing.assert_array_equal(short.gnss_offset, long.gnss_offset[:50])
    np.testing.assert_array_equal(short.yaw_rate, long.yaw_rate[:50])
    assert short.wheel_scale == long.wheel_scale


def test_sensors_are_the_simulated_state_plus_the_episode_noise(rules):
    sim = BatchRollout.from_scenes([_scene("ep-a", rules)], rules, frozenset({"sensors", "ego"}))
    noise = episode_noise("ep-a", int(sim.n_frames[0]), sim.cfg.dt_s)
    for _ in range(30):
        if sim.done:
            break
        obs = sim.observations()
        s, t = obs.sensors[0], sim.t
        assert obs.sensors.shape == (1, len(SENSOR_FIELDS)) and obs.sensors.dtype == np.float64
        if np.isfinite(noise.gnss_offset[t]).all():
            np.testing.assert_allclose(s[:2], obs.pose[0, :2] + noise.gnss_offset[t], atol=1e-9)
        else:
            assert np.isnan(s[:2]).all()
        ego = obs.ego[0]
        assert s[2] == pytest.approx(float(ego[2]) + noise.yaw_rate[t], abs=1e-5)
        assert s[3] == pytest.approx(float(ego[1]) + noise.accel[t], abs=1e-4)
        assert s[4] == pytest.approx(max(float(ego[0]) * (1 + noise.wheel_scale) + noise.wheel_white[t], 0), abs=1e-4)
        assert s[5] == float(noise.degraded[t])
        exp = sim.expert_actions()
        sim.step(Actions(steer_rad=exp.steer_rad, speed_norm=exp.speed_norm * 0.9))
    assert sim.t >= 20


def test_gnss_noise_statistics_follow_the_model():
    m = SENSOR_MODEL
    e = episode_noise("stats", 200_000, 0.1)              # 20,000 s of 10 Hz fixes
    open_, canyon = ~e.degraded, e.degraded
    white = e.gnss_offset - e.gnss_bias
    np.testing.assert_allclose(np.nanstd(white[open_], axis=0), m.gnss_white_m, rtol=0.03)
    np.testing.assert_allclose(np.nanstd(white[canyon], axis=0), m.gnss_canyon_white_m, rtol=0.03)
    # Gauss-Markov bias: stationary std and correlation e^-1 after one time constant
    np.testing.assert_allclose(e.gnss_bias.std(axis=0), m.gnss_bias_m, rtol=0.2)
    lag = int(m.gnss_bias_tau_s * m.gnss_rate_hz)
    b = e.gnss_bias[:, 0]
    rho = np.corrcoef(b[:-lag], b[lag:])[0, 1]
    assert rho == pytest.approx(np.exp(-1.0), abs=0.1)
    a = np.exp(-1.0 / lag)                                # slow: small steps between fixes
    assert np.std(np.diff(b)) == pytest.approx(m.gnss_bias_m * np.sqrt(2 * (1 - a)), rel=0.05)
    # dropouts (NaN rows) and urban-canyon share
    drop = np.isnan(e.gnss_offset).any(axis=1)
    assert np.isnan(e.gnss_offset[drop]).all()
    assert drop[open_].mean() == pytest.approx(m.gnss_dropout, abs=0.005)
    assert drop[canyon].mean() == pytest.approx(m.gnss_canyon_dropout, abs=0.02)
    assert canyon.mean() == pytest.approx(m.canyon_share, abs=0.05)
    # IMU: white noise around a constant per-episode bias
    assert np.std(e.yaw_rate) == pytest.approx(m.imu_yaw_rate_white_radps, rel=0.03)
    assert np.mean(e.yaw_rate) == pytest.approx(e.yaw_rate_bias, abs=1e-4)
    assert np.std(e.accel) == pytest.approx(m.imu_accel_white_mps2, rel=0.03)
    assert np.std(e.wheel_white) == pytest.approx(m.wheel_white_mps, rel=0.03)


def test_per_episode_constants_spread_as_configured_and_tags_degrade():
    m = SENSOR_MODEL
    eps = [episode_noise(f"ep-{i}", 2, 0.1) for i in range(600)]
    assert np.std([e.wheel_scale for e in eps]) == pytest.approx(m.wheel_scale_error, rel=0.15)
    assert np.std([e.yaw_rate_bias for e in eps]) == pytest.approx(m.imu_yaw_rate_bias_radps, rel=0.15)
    assert np.std([e.accel_bias for e in eps]) == pytest.approx(m.imu_accel_bias_mps2, rel=0.15)
    assert episode_noise("x", 300, 0.1, urban_canyon=True).degraded.all()
    assert has_canyon_tag(["synthetic", URBAN_CANYON_TAG]) and not has_canyon_tag(None)
    # a 20 Hz step holds each 10 Hz fix for two frames
    e = episode_noise("hold", 40, 0.05)
    np.testing.assert_array_equal(e.gnss_bias[0::2], e.gnss_bias[1::2])
    quiet = episode_noise("x", 100, 0.1, SensorModel(gnss_dropout=0.0, canyon_mean_s=1e-9))
    assert np.isfinite(quiet.gnss_offset).all() and not quiet.degraded.any()


def test_sensors_are_on_the_sensor_track_and_dropped_unless_declared(rules):
    assert "sensors" in INPUTS and contract.INPUT_FIELDS["sensors"] == ("sensors",)
    assert contract.track_of({"sensors", "ego"}) == contract.Track.SENSOR
    sim = BatchRollout.from_scenes([_scene("ep-a", rules)], rules, frozenset({"sensors", "ego"}))
    obs = sim.observations()
    assert obs.sensors is not None
    assert contract.restrict(obs, frozenset({"ego"})).sensors is None
    assert contract.restrict(obs, frozenset({"sensors"})).sensors is not None
    assert BatchRollout.from_scenes([_scene("ep-a", rules)], rules, frozenset({"ego"})).observations().sensors is None
    with pytest.raises(ValueError):
        Observations(episode_ids=("a",), frame_index=np.zeros(1, np.int32), pose=np.zeros((1, 3)),
                     sensors=np.zeros((1, 5)))


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    from episode_factory import write_dataset

    import mdnex

    root = write_dataset(tmp_path_factory.mktemp("sensors") / "ds", n_episodes=1, n_frames=60)
    return mdnex.open_dataset(root)


def _plugin(inputs):
    from mdnex.plugin import LoadedModel, ModelPlugin

    class Rec(ModelPlugin):
        name = "rec"
        description = "records"

        def __init__(self):
            super().__init__()
            self.seen = []

        def reset(self, episodes):
            pass

        def act(self, obs):
            self.seen.append(obs)
            n = len(obs)
            return Actions(steer_rad=np.zeros(n), speed_norm=np.full(n, 0.2))

    Rec.inputs = frozenset(inputs)
    p = Rec()
    return p, LoadedModel(plugin=p, cls=Rec, spec="rec", checkpoint=None, kwargs={})


def test_only_a_plugin_declaring_sensors_receives_them(stored):
    from mdnex.eval.loop import run_closed_loop, run_open_loop

    ep = stored.episode(stored.episodes["episode_id"].iloc[0])
    for run in (run_closed_loop, run_open_loop):
        p, m = _plugin({"ego"})
        run([ep], m, load_rules("v2"))
        assert p.seen and all(o.sensors is None for o in p.seen)
        p, m = _plugin({"sensors"})
        run([ep], m, load_rules("v2"))
        assert p.seen and all(o.sensors is not None and o.sensors.shape == (len(o), 6) for o in p.seen)
        assert all(o.ego is None for o in p.seen)


def test_open_loop_sensors_are_the_logged_state_plus_the_same_noise(stored):
    from mdnex.eval.episodes import load_logged, logged_observations

    ep = stored.episode(stored.episodes["episode_id"].iloc[0])
    lg = load_logged(ep, frozenset({"sensors"}))
    fr = ep.frames(["frame_index", "x_m", "y_m", "speed_mps"])
    noise = episode_noise(ep.episode_id, len(fr), 0.1)
    obs = logged_observations([lg, lg], [3, 7], frozenset({"sensors"}), 13)
    for k, r in enumerate((3, 7)):
        s = obs.sensors[k]
        if np.isfinite(s[0]):
            np.testing.assert_allclose(s[:2], fr[["x_m", "y_m"]].to_numpy()[r] + noise.gnss_offset[r], atol=1e-9)
        assert s[4] == pytest.approx(max(fr["speed_mps"].iloc[r] * (1 + noise.wheel_scale) + noise.wheel_white[r], 0))
    # frame 0: closed loop starts at the logged pose, so both GNSS fixes agree
    sim = BatchRollout([ep], load_rules("v2"), frozenset({"sensors"}))
    np.testing.assert_allclose(sim.observations().sensors[0, [0, 1, 5]], lg.sensors[0, [0, 1, 5]], atol=1e-6)


def test_bench_measures_the_documented_figures_on_scene_0061(realdata):
    from bench.sensors import measure

    if not (realdata / "nuscenes" / "can_bus" / "scene-0061_meta.json").is_file():
        from conftest import oracle_missing

        oracle_missing("scene-0061 CAN bus files not found")
    got = measure(realdata)
    for k, v in MEASURED_SCENE_0061.items():
        assert got[k] == pytest.approx(v, rel=0.05, abs=2e-4), k
    assert 0.29 < got["wheel_radius_m"] < 0.32          # a Renault Zoe wheel
    assert SENSOR_MODEL.imu_yaw_rate_white_radps == pytest.approx(got["imu_yaw_rate_white_radps"], rel=0.1)
    assert SENSOR_MODEL.imu_accel_white_mps2 == pytest.approx(got["imu_accel_white_mps2"], rel=0.1)
