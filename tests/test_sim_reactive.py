"""Reactive agents: logged paths with IDM speeds, the ego among the leaders (``--agents reactive``)."""

from __future__ import annotations

import numpy as np
import pytest
from test_eval_world import world_ds  # noqa: F401  (fixture)

from mdnex.metrics import golden as G
from mdnex.metrics.config import metric_config
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.sim.reactive import IDMParams, idm_accel

N = 120


@pytest.fixture(scope="module")
def rules():
    return load_rules("v2")


def _rear_end_scene(rules, cfg):
    # the log cruises at 8 m/s with a follower 12 m behind; the model stops within 1.5 s
    log = G.profile_path(np.full(N, 8.0))
    follower = G.Agent("follower", log + [-12.0 + 1.35, 0.0])
    pedestrian = G.Agent("walker", np.column_stack([np.linspace(5, 15, N), np.full(N, 6.0)]), 0.0, "pedestrian")
    return G.golden_scene("rear-ended", log, cfg, rules.rollout, agents=[follower, pedestrian])


def _stop(rules, scene, agents):
    sim = BatchRollout.from_scenes([scene], rules, agents=agents)
    acts = G.path_actions(G.profile_path(G.stop_profile(N, 8.0, 1.5)), rules.rollout)
    out = sim.run(G.scripted_policy({scene.episode_id: acts}))[0]
    return sim, out


def test_an_idm_follower_stops_behind_a_stopped_ego(rules):
    cfg = metric_config(rules)
    scene = _rear_end_scene(rules, cfg)
    _, logged = _stop(rules, scene, "log")
    assert any(i.name == "CONTACT" and i.agent_id == "follower" for i in logged.infractions)
    sim, reactive = _stop(rules, scene, "reactive")
    assert not any(i.name == "CONTACT" for i in reactive.infractions), reactive.infractions
    ck = sim.checker
    a = scene.agent_ids.index("follower")
    t = int(ck.term_step[0])
    ego_rear_bumper = sim.trajectory[0, t, 0] + scene.rear_axle_to_center_m - 0.5 * scene.length_m
    follower_front = ck.boxes[0, t, a, 0] + 0.5 * ck.boxes[0, t, a, 3]
    assert ck.agent_speed[0, t, a] < 0.2                              # it has come to rest ...
    assert 0.5 < ego_rear_bumper - follower_front < 6.0              # ... a few metres behind
    # pedestrians replay their logs
    p = scene.agent_ids.index("walker")
    np.testing.assert_allclose(ck.boxes[0, : t + 1, p, :2], scene.agent_boxes[: t + 1, p, :2])
    assert sim.reactive.replayed == 1


def test_reactive_agents_replay_the_log_when_nothing_is_ahead(rules):
    cfg = metric_config(rules)
    log = G.profile_path(np.full(N, 8.0))
    lead = G.Agent("lead", log + [30.0, 0.0])           # 30 m ahead at the ego's speed, free road
    scene = G.golden_scene("free", log, cfg, rules.rollout, agents=[lead])
    sim = BatchRollout.from_scenes([scene], rules, agents="reactive")
    sim.run(lambda s, o: s.expert_actions())
    a = scene.agent_ids.index("lead")
    t = int(sim.checker.term_step[0])
    # IDM with v0 = its logged top speed stays within a metre of the log over the episode
    assert np.abs(sim.checker.boxes[0, t, a, 0] - scene.agent_boxes[t, a, 0]) < 1.0


def test_idm_brakes_for_a_close_slow_leader_and_accelerates_on_a_free_road():
    p = IDMParams()
    free = idm_accel(np.array([5.0]), np.array([10.0]), np.array([np.inf]), np.array([0.0]), p)
    close = idm_accel(np.array([10.0]), np.array([10.0]), np.array([5.0]), np.array([10.0]), p)
    assert 0 < free[0] <= p.accel_max_mps2 and close[0] == -p.decel_max_mps2


def test_unknown_agent_mode_is_refused(rules):
    cfg = metric_config(rules)
    scene = G.golden_scene("x", G.profile_path(np.full(20, 5.0)), cfg, rules.rollout)
    with pytest.raises(ValueError, match="agent mode"):
        BatchRollout.from_scenes([scene], rules, agents="wild")


def test_the_agent_mode_is_recorded_and_never_mixed(world_ds, tmp_path):  # noqa: F811
    from mdnex.errors import MdnexError
    from mdnex.eval import EvalConfig, evaluate

    s = evaluate(world_ds, "pure-pursuit", tmp_path / "pp", EvalConfig(agents="reactive", quiet=True, limit=3))
    assert s["agents"] == "reactive" and s["episodes"] == 3
    with pytest.raises(MdnexError, match="agents"):
        evaluate(world_ds, "pure-pursuit", tmp_path / "pp", EvalConfig(agents="log", quiet=True, limit=3))
