"""Conformance: golden episodes on a straight two-lane road with hand-checked outcomes.

Road: eastbound lane centred on y = 0 (the ego's), westbound lane on y = 3.5, drivable
y in [-1.75, 5.25]. Ego (Renault Zoe defaults): length 4.084 m, width 1.73 m, box centre
1.35 m ahead of the rear axle, so its front bumper is 3.392 m ahead of the pose.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mdnex.geometry.boxes import box_corners
from mdnex.metrics import golden as G
from mdnex.metrics.config import metric_config
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.sim.observation import Actions

N = 81  # an 8 s window


@pytest.fixture(scope="module")
def rules():
    # the conformance cases of rules v1 (goal gate at the expert's time, logged-path route);
    # rules v2 changes only the route and the goal test, covered by tests/test_rules_v2.py
    return load_rules("v1")


@pytest.fixture(scope="module")
def cfg(rules):
    return metric_config(rules)


def run(rules, scene, model_path=None, actions=None):
    """Roll one scene out under a model following ``model_path`` (or the expert labels)."""
    sim = BatchRollout.from_scenes([scene], rules)
    if model_path is None and actions is None:
        return sim.run(lambda s, o: s.expert_actions())[0]
    acts = actions if actions is not None else G.path_actions(model_path, rules.rollout)
    return sim.run(G.scripted_policy({scene.episode_id: acts}))[0]


def names(outcome):
    return [(i.name, i.severity, i.detail) for i in outcome.infractions]


def test_expert_on_clear_road_succeeds(rules, cfg):
    log = G.profile_path(np.full(N, 8.0))
    o = run(rules, G.golden_scene("clear", log, cfg, rules.rollout))
    assert o.success and o.termination == "goal" and o.infractions == ()
    # goal = logged pose at 6.0 s (48 m); reached within 2 m, so at 46.4 m after 5.8 s
    assert o.optimal_length_m == pytest.approx(48.0)
    assert o.termination_step == 58 and o.path_length_m == pytest.approx(46.4)
    assert o.spl == 1.0 and o.stale_share == 0.0


def test_head_on_contact_is_at_fault_front(rules, cfg):
    # the log stops at 15 m for a wrong-way car that comes down the ego lane at 5 m/s and stops at x = 25
    t = np.arange(N) * 0.1
    log = G.profile_path(G.stop_profile(N, 8.0, 3.75))
    car = G.Agent("oncoming", np.column_stack([np.maximum(50 - 5 * t, 25.0), np.zeros(N)]), np.pi)
    scene = G.golden_scene("head-on", log, cfg, rules.rollout, agents=[car])
    o = run(rules, scene, G.profile_path(np.full(N, 8.0)))
    # ego front 0.8 k + 3.392 meets the car's west face 50 - 0.5 k - 2.25 first at k = 35 (3.5 s)
    assert names(o) == [("CONTACT", "minor", "ACTIVE_FRONT"), ("AT_FAULT_COLLISION", "major", "ACTIVE_FRONT")]
    assert o.infractions[0].step == 35 and o.infractions[0].agent_id == "oncoming"
    assert o.termination == "at_fault_collision" and not o.success and o.spl == 0.0
    # the expert itself never touches the car
    assert run(rules, scene).infractions == ()


def test_rear_ended_while_stopped_is_contact_not_at_fault(rules, cfg):
    # log: ego cruises at 8 m/s with a follower 12 m behind; the model stops within 1.5 s (at 6 m)
    log = G.profile_path(np.full(N, 8.0))
    follower = G.Agent("follower", log + [-12.0 + 1.35, 0.0])
    scene = G.golden_scene("rear-ended", log, cfg, rules.rollout, agents=[follower])
    o = run(rules, scene, G.profile_path(G.stop_profile(N, 8.0, 1.5)))
    contact = [i for i in o.infractions if i.name == "CONTACT"]
    assert len(contact) == 1 and contact[0].detail == "STOPPED_EGO" and contact[0].agent_id == "follower"
    assert not o.has("AT_FAULT_COLLISION")
    # the stopped model then makes no progress: 6 m of the expert's 64 m
    assert o.termination == "no_progress" and o.has("NO_PROGRESS", "major")
    assert o.progress_ratio == pytest.approx(6.0 / 64.0, abs=0.01)


@pytest.mark.parametrize("beyond_m, off", [(0.5, True), (0.2, False)])
def test_off_road_threshold(rules, cfg, beyond_m, off):
    # drift right until the right corners stand beyond_m outside the drivable edge y = -1.75
    log = G.profile_path(np.full(N, 8.0))
    target_y = -1.75 - beyond_m + 1.73 / 2
    path = log.copy()
    path[:, 1] = G.lane_change(path[:, 0], 2.0, 30.0, target_y)
    o = run(rules, G.golden_scene("off-road", log, cfg, rules.rollout), path)
    x, y, yaw, _ = o.trajectory.T
    cx, cy = x + 1.35 * np.cos(yaw), y + 1.35 * np.sin(yaw)
    low = box_corners(cx, cy, yaw, 4.084, 1.73)[..., 1].min(axis=1)
    assert o.has("OFF_ROAD") == off
    if off:
        assert o.termination == "off_road" and not o.success
        step = [i.step for i in o.infractions if i.name == "OFF_ROAD"][0]
        # the first step whose lowest box corner is more than 0.3 m beyond y = -1.75 (raster: 0.1 m)
        assert low[step] < -2.05 + 0.1 and low[step - 1] > -2.05 - 0.1 and step == len(o.trajectory) - 1
    else:
        assert o.success and o.infractions == () and low.min() > -2.05 + 0.05


def test_wrong_way_driving(rules, cfg):
    # the model moves into the westbound lane and keeps driving east
    log = G.profile_path(np.full(N, 8.0))
    path = log.copy()
    path[:, 1] = G.lane_change(path[:, 0], 4.0, 12.0, 3.5)
    o = run(rules, G.golden_scene("wrong-way", log, cfg, rules.rollout), path)
    ww = [i for i in o.infractions if i.name == "WRONG_WAY"]
    assert [i.severity for i in ww] == ["minor", "major"]
    assert ww[0].value >= 2.0 and ww[1].value >= 6.0
    assert o.termination == "wrong_way" and not o.success
    # by hand from the trajectory: wrong way once the box centre is in the westbound lane
    # (y > 1.75, its 3.5 m wide band, beyond the 0.1 m raster edge); events when the 1 s sum of
    # step lengths reaches 2 m, 6 m
    x, y, yaw, _ = o.trajectory.T
    cy = y + 1.35 * np.sin(yaw)
    step_len = np.r_[0.0, np.hypot(np.diff(x), np.diff(y))]
    wrong = np.where(cy > 1.75 + 0.05, step_len, 0.0)
    window = np.convolve(wrong, np.ones(10))[: len(wrong)]
    assert ww[0].step == np.argmax(window >= 2.0) and ww[1].step == np.argmax(window >= 6.0)


def _signals(state: str, lane="lane-east", stop_x=30.0):
    return pd.DataFrame({"frame_index": np.arange(N, dtype=np.int32), "lane_id": lane, "state": state,
                         "stop_x_m": stop_x, "stop_y_m": 0.0})


@pytest.mark.parametrize("state, ran", [("red", True), ("green", False)])
def test_red_light(rules, cfg, state, ran):
    # log stops with its bumper 1.6 m before the stop line at x = 30; the model keeps 8 m/s
    log = G.profile_path(G.stop_profile(N, 8.0, 6.25))  # stops at 25.0 m
    scene = G.golden_scene("signal", log, cfg, rules.rollout, signals=_signals(state))
    o = run(rules, scene, G.profile_path(np.full(N, 8.0)))
    assert o.has("RED_LIGHT") == ran
    if ran:
        # bumper 0.8 k + 3.392 passes 30 between k = 33 and 34
        ev = [i for i in o.infractions if i.name == "RED_LIGHT"][0]
        assert ev.step == 34 and ev.detail == "lane-east" and o.termination == "red_light"
    # the expert that stops never runs it
    assert not run(rules, scene).has("RED_LIGHT")


def test_red_light_crossed_in_the_log_is_not_judged(rules, cfg):
    log = G.profile_path(np.full(N, 8.0))
    scene = G.golden_scene("log-runs-red", log, cfg, rules.rollout, signals=_signals("red"))
    assert scene.stop_log_red.tolist() == [True]  # the log itself crosses it on red
    o = run(rules, scene)
    assert not o.has("RED_LIGHT") and o.success


def test_no_progress(rules, cfg):
    log = G.profile_path(np.full(N, 8.0))
    o = run(rules, G.golden_scene("stalled", log, cfg, rules.rollout), G.profile_path(np.zeros(N)))
    assert o.termination == "no_progress" and o.termination_step == N - 1
    # braking from the logged 8 m/s at 8 m/s^2 still rolls 0.1 * (7.2 + 6.4 + ... + 0.8) = 3.6 m
    assert o.path_length_m == pytest.approx(3.6) and o.progress_ratio == pytest.approx(3.6 / 64.0)
    assert names(o) == [("NO_PROGRESS", "major", "")]


def test_timeout(rules, cfg):
    # half the expert's speed: 32.8 m (braking from 8 to 4 m/s takes 0.5 s) of 64 m, goal (48 m) missed
    log = G.profile_path(np.full(N, 8.0))
    o = run(rules, G.golden_scene("slow", log, cfg, rules.rollout), G.profile_path(np.full(N, 4.0)))
    assert o.termination == "timeout" and o.progress_ratio == pytest.approx(32.8 / 64.0)
    assert names(o) == [("TIMEOUT", "major", "")] and o.spl == 0.0


def test_stationary_expert(rules, cfg):
    # the log waits behind a parked car 8 m ahead for the whole window: L_opt ~ 0
    log = G.profile_path(np.zeros(N))
    parked = G.Agent("parked", np.tile([8.0 + 1.35, 0.0], (N, 1)))
    scene = G.golden_scene("waiting", log, cfg, rules.rollout, agents=[parked])
    o = run(rules, scene)
    assert o.success and o.optimal_length_m == pytest.approx(0.0) and o.spl == 1.0
    assert o.termination_step == 40  # the goal test opens 2 s before the goal time (6 s)
    # a model that creeps into the parked car hits a stopped track: at fault
    creep = G.profile_path(np.full(N, 1.0))
    c = run(rules, scene, creep)
    assert ("AT_FAULT_COLLISION", "major", "STOPPED_TRACK") in names(c) and c.termination == "at_fault_collision"


def test_nan_action_fails_only_that_episode(rules, cfg):
    log = G.profile_path(np.full(N, 8.0))
    a = G.golden_scene("nan", log, cfg, rules.rollout)
    b = G.golden_scene("fine", log, cfg, rules.rollout)
    sim = BatchRollout.from_scenes([a, b], rules)
    for _ in range(5):
        sim.step(sim.expert_actions())
    acts = sim.expert_actions()
    sim.step(Actions(steer_rad=[np.nan, acts.steer_rad[1]], speed_norm=acts.speed_norm))
    assert sim.active.tolist() == [False, True]
    while not sim.done:
        sim.step(sim.expert_actions())
    oa, ob = sim.outcomes()
    assert oa.termination == "invalid_output" and oa.termination_step == 5 and names(oa)[0][0] == "INVALID_OUTPUT"
    assert ob.success


@pytest.mark.parametrize("steer, speed", [(0.0, 1.5), (0.0, -0.1), (2.0, 0.5), (np.inf, 0.5)])
def test_out_of_range_actions_are_invalid(rules, cfg, steer, speed):
    log = G.profile_path(np.full(N, 8.0))
    sim = BatchRollout.from_scenes([G.golden_scene("range", log, cfg, rules.rollout)], rules)
    sim.step(Actions(steer_rad=[steer], speed_norm=[speed]))
    assert sim.done and sim.outcomes()[0].termination == "invalid_output"


def test_steering_beyond_the_limit_is_clipped_not_invalid(rules, cfg):
    log = G.profile_path(np.full(N, 8.0))
    sim = BatchRollout.from_scenes([G.golden_scene("clip", log, cfg, rules.rollout)], rules)
    sim.step(Actions(steer_rad=[1.0], speed_norm=[8.0 / 30.0]))
    assert sim.active[0] and sim.steer[0] == pytest.approx(rules.rollout.max_steer_rad)


def test_fail_episode_marks_plugin_errors(rules, cfg):
    log = G.profile_path(np.full(N, 8.0))
    sim = BatchRollout.from_scenes([G.golden_scene("crash", log, cfg, rules.rollout)], rules)
    sim.step(sim.expert_actions())
    sim.fail_episode(0, "plugin raised RuntimeError: boom")
    o = sim.outcomes()[0]
    assert o.termination == "invalid_output" and "boom" in o.infractions[0].detail and o.termination_step == 1


def test_off_route(rules, cfg):
    # a sharp left turn away from the straight logged path
    log = G.profile_path(np.full(N, 8.0))
    acts = np.tile([0.3, 8.0 / 30.0], (N, 1))
    o = run(rules, G.golden_scene("off-route", log, cfg, rules.rollout, map_df=G.straight_road().iloc[:0]),
            actions=acts)
    assert o.termination == "off_route" and o.has("OFF_ROUTE", "major")


def test_overspeed_is_minor_and_counts_toward_collision_rate(rules, cfg):
    from mdnex.metrics.aggregate import collision_flag

    log = G.profile_path(np.full(N, 8.0))
    scene = G.golden_scene("fast", log, cfg, rules.rollout, speed_limit_mps=8.0)
    o = run(rules, scene, G.profile_path(np.full(N, 11.0)))
    ev = [i for i in o.infractions if i.name == "OVERSPEED"]
    # accelerating at 4 m/s^2 from 8 m/s, 10.4 m/s at step 6 is the first speed above 8 + 2.23
    assert len(ev) == 1 and ev[0].severity == "minor" and ev[0].step == 6 and ev[0].value == pytest.approx(2.4)
    assert o.success and collision_flag(o, cfg)
    # 10 m/s is within the 2.23 m/s margin
    assert not run(rules, scene, G.profile_path(np.full(N, 10.0))).has("OVERSPEED")


def test_hit_from_behind_while_moving_is_active_rear(rules, cfg):
    # the model drives 6 m/s where the log drove 8 m/s; the follower (8 m/s) catches up
    log = G.profile_path(np.full(N, 8.0))
    follower = G.Agent("follower", log + [-12.0 + 1.35, 0.0])
    o = run(rules, G.golden_scene("rear", log, cfg, rules.rollout, agents=[follower]),
            G.profile_path(np.full(N, 6.0)))
    contact = [i for i in o.infractions if i.name == "CONTACT"]
    assert [c.detail for c in contact] == ["ACTIVE_REAR"] and not o.has("AT_FAULT_COLLISION")
    assert 3.5 < contact[0].time_s < 4.2


@pytest.mark.parametrize("drift_m, at_fault", [(0.0, False), (1.2, True)])
def test_side_contact_is_active_lateral(rules, cfg, drift_m, at_fault):
    # a cyclist crosses south into the ego's left flank at 4.0 s (the log, at 10 m/s, is past);
    # the ego is at fault only when it has left its lane position by more than 1.0 m
    t = np.arange(N) * 0.1
    log = G.profile_path(np.full(N, 10.0))
    yc = 1.70 + drift_m + 2.0 * (4.0 - t)
    cyclist = G.Agent("cyclist", np.column_stack([np.full(N, 33.35), yc]), -np.pi / 2, "cyclist", 1.8, 0.7)
    path = G.profile_path(np.full(N, 8.0))
    path[:, 1] = G.lane_change(path[:, 0], 5.0, 20.0, drift_m)
    o = run(rules, G.golden_scene("side", log, cfg, rules.rollout, agents=[cyclist]), path)
    contact = [i for i in o.infractions if i.name == "CONTACT"]
    assert len(contact) == 1 and contact[0].detail == "ACTIVE_LATERAL" and contact[0].step in (39, 40)
    assert o.has("AT_FAULT_COLLISION", "major") == at_fault
    assert (o.termination == "at_fault_collision") == at_fault


def test_one_object_is_minor_two_are_major(rules, cfg):
    # two cones on the lane centre at 20 m and 30 m: the first bump is minor, the second ends the episode
    log = G.profile_path(G.stop_profile(N, 8.0, 4.0))  # the log stops at 16 m, before the cones
    cones = [G.Agent(f"cone{k}", np.tile([x, 0.0], (N, 1)), 0.0, "traffic_cone", 0.4, 0.4)
             for k, x in enumerate((22.0, 32.0))]
    o = run(rules, G.golden_scene("cones", log, cfg, rules.rollout, agents=cones), G.profile_path(np.full(N, 8.0)))
    fault = [(i.agent_id, i.severity, i.detail) for i in o.infractions if i.name == "AT_FAULT_COLLISION"]
    assert fault == [("cone0", "minor", "STOPPED_TRACK"), ("cone1", "major", "STOPPED_TRACK")]
    assert o.termination == "at_fault_collision"
