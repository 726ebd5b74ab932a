"""The closed-loop simulator on stored episodes: observations, held controls, expert consistency."""

from __future__ import annotations

import numpy as np
import pytest

from mdnex.io.reader import Dataset
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.sim import bicycle
from mdnex.sim.observation import Actions

INPUTS = frozenset({"camera", "goal", "ego", "can"})


@pytest.fixture(scope="module")
def rules():
    # observations compared with the stored (logged-pose) frame columns: rules v1's contract.
    # Rules v2 observations (navigation route, simulated CAN, latest camera) are tested in
    # tests/test_rules_v2.py.
    return load_rules("v1")


@pytest.fixture
def episodes(tiny_dataset):
    return list(Dataset(tiny_dataset))


def test_first_observation_matches_the_log(rules, episodes):
    sim = BatchRollout(episodes, rules, INPUTS)
    assert sim.query_rows().tolist() == [0, 1]
    obs = sim.observations()
    for k, ep in enumerate(episodes):
        f = ep.frames()
        assert obs.episode_ids[k] == ep.episode_id and obs.frame_index[k] == 0
        assert np.allclose(obs.pose[k], f.loc[0, ["x_m", "y_m", "yaw_rad"]].to_numpy(float))
        cols = ["wp_x_ego_m", "wp_y_ego_m", "wp_east_m", "wp_north_m", "wp_rel_yaw_rad"]
        assert np.allclose(obs.goal[k], f.loc[0, cols].to_numpy(float), atol=1e-4)
        assert obs.ego[k, 0] == pytest.approx(f.loc[0, "speed_mps"], rel=1e-6)
        assert obs.camera_jpeg[k] == ep.camera_jpeg([0])[0]
        assert not obs.camera_stale[k]
        assert np.isnan(obs.can[k]).all()  # these episodes carry no CAN


def test_expert_labels_reproduce_the_logged_path(rules, episodes):
    # 20 s episodes: replaying frames.steer_rad / speed_norm through the simulator
    sim = BatchRollout(episodes, rules, INPUTS)
    outs = sim.run(lambda s, o: s.expert_actions())
    for o, sc in zip(outs, sim.scenes):
        assert o.success and o.infractions == () and o.spl == 1.0
        err = np.hypot(*(o.trajectory[:, :2] - sc.ego_log[: len(o.trajectory), :2]).T)
        assert err.max() < 0.05
        assert o.stale_share == 0.0
    # and to the last frame, open loop, with the same labels
    for sc in sim.scenes:
        lab = sc.labels
        tr = bicycle.replay(*sc.ego_log[0], lab[:-1, 0], lab[:-1, 1] * rules.rollout.v_max_mps, sc.wheelbase_m,
                            rules.rollout)
        assert np.hypot(*(tr[-1, :2] - sc.ego_log[-1, :2])) < 0.05


def test_goal_observation_tracks_the_simulated_pose(rules, episodes):
    sim = BatchRollout(episodes[:1], rules, INPUTS)
    wp = episodes[0].route()
    while sim.t < 30:
        sim.step(sim.expert_actions())
    obs = sim.observations()
    f = episodes[0].frames()
    # on the logged path the observation equals the stored columns of that frame
    assert np.allclose(obs.goal[0], f.loc[30, ["wp_x_ego_m", "wp_y_ego_m", "wp_east_m", "wp_north_m",
                                                 "wp_rel_yaw_rad"]].to_numpy(float), atol=0.05)
    assert obs.frame_index[0] == 30 and len(wp) > 2


def test_deviation_makes_the_camera_stale_and_controls_hold(rules, episodes):
    sim = BatchRollout(episodes[:1], rules, INPUTS)
    # full left lock at the logged speed: the camera of the log soon shows the wrong place
    stale = []
    while not sim.done and sim.t < 40:
        acts = sim.expert_actions()
        sim.step(Actions(steer_rad=np.full(1, 0.5), speed_norm=acts.speed_norm))
        if not sim.done:
            stale.append(bool(sim.observations().camera_stale[0]))
    assert not stale[0] and any(stale)
    o = sim.outcomes()[0] if sim.done else None
    assert o is None or o.stale_share > 0


def test_rows_not_queried_hold_their_controls(rules, episodes):
    sim = BatchRollout(episodes, rules, frozenset({"goal"}))
    sim.step(Actions(steer_rad=[0.1, 0.0], speed_norm=[0.3, 0.3]))
    # only episode 1 is asked now; episode 0 keeps steering 0.1
    sim.step(Actions(steer_rad=[0.2], speed_norm=[0.3]), rows=np.array([1]))
    assert sim.steer.tolist() == [0.1, 0.2]
    assert sim.queries.tolist() == [1, 2]


def test_wrong_batch_size_is_refused(rules, episodes):
    sim = BatchRollout(episodes, rules, frozenset({"goal"}))
    with pytest.raises(ValueError):
        sim.step(Actions(steer_rad=[0.0], speed_norm=[0.2]))
    with pytest.raises(ValueError):
        BatchRollout(episodes, rules, frozenset({"lidar"}))


def test_slow_camera_episodes_are_queried_on_camera_frames_only(rules):
    import dataclasses

    from mdnex.metrics import golden as G
    from mdnex.metrics.config import metric_config
    from mdnex.metrics.scene import query_frames

    cfg = metric_config(rules)
    every5 = np.zeros(81, bool)
    every5[::5] = True
    assert query_frames(every5, cfg).tolist() == every5.tolist()
    ten_hz = np.ones(81, bool)
    ten_hz[7] = False  # a dropped image in a 10 Hz stream: still queried every frame
    assert query_frames(ten_hz, cfg).all()
    late = np.zeros(81, bool)
    late[3::5] = True
    assert query_frames(late, cfg)[0]  # frame 0 always starts the episode with a query

    scene = G.golden_scene("2hz", G.profile_path(np.full(81, 8.0)), cfg, rules.rollout)
    scene = dataclasses.replace(scene, query=every5)
    sim = BatchRollout.from_scenes([scene], rules)
    asked = []
    while not sim.done:
        rows = sim.query_rows()
        asked.append(len(rows))
        sim.step(sim.expert_actions(rows) if len(rows) else None, rows)
    o = sim.outcomes()[0]
    assert o.success and o.queries == sum(asked) == len(range(0, o.termination_step, 5))


def test_bad_episode_is_a_one_line_error(rules, tiny_dataset):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mdnex import paths
    from mdnex.errors import MdnexError
    from mdnex.format import schema as S

    ep = list(Dataset(tiny_dataset))[0]
    p = paths.table_path(tiny_dataset, ep.episode_id, "frames")
    t = pq.read_table(p).to_pandas()
    t.loc[3, "x_m"] = np.nan  # a lost pose in the middle of the log
    pq.write_table(S.conform(pa.Table.from_pandas(t, preserve_index=False), S.FRAMES, "frames"), p)
    with pytest.raises(MdnexError) as e:
        BatchRollout([ep], rules, frozenset({"goal"}))
    assert ep.episode_id in str(e.value) and "frame 3" in str(e.value) and "\n" not in str(e.value)


def test_bev_needs_a_valid_region_raster(rules, episodes):
    from mdnex.errors import MdnexError

    sim = BatchRollout(episodes, rules, frozenset({"bev"}))
    with pytest.raises(MdnexError) as e:  # these test episodes store a placeholder region
        sim.observations()
    assert episodes[0].episode_id in str(e.value) and "region" in str(e.value)


def test_next_waypoint_ties_are_decided_alike_in_converter_and_simulator():
    from mdnex.geometry.route import next_waypoints

    wp = np.array([10.0, 20.0, 30.0, 31.5])
    # an ego exactly 2 m before a waypoint, and the same station with float noise either side
    for s in (18.0, 18.0 - 1e-12, 18.0 + 1e-12, np.nextafter(18.0, 0.0)):
        assert next_waypoints(np.array([s]), wp).tolist() == [2]
    assert next_waypoints(np.array([17.99]), wp).tolist() == [1]
    # the simulator's padded form gives the same answer as the converter's one-route form
    padded = np.array([[10.0, 20.0, 30.0, 31.5, np.inf], [10.0, 12.0, np.inf, np.inf, np.inf]])
    assert next_waypoints(np.array([18.0 - 1e-12, 10.0 + 1e-13]), padded, np.array([4, 2])).tolist() == [2, 1]
