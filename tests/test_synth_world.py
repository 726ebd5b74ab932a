"""The procedural world and its traffic: geometry, signals, expert kinematics, safety, explanations."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from mdnex.geometry.boxes import box_corners
from mdnex.sim.bicycle import RolloutModel, labels_from_path, replay
from mdnex.synth import geom
from mdnex.synth.explain import MANEUVERS
from mdnex.synth.scene import generate, scene_specs, town_for
from mdnex.synth.world import SignalPlan, build_town

WHEELBASE = 2.588


@pytest.fixture(scope="module")
def scenes():
    specs = scene_specs("nuscenes", 4, 3, 20.0, 1_533_100_000_000_000)
    return [generate(s, town_for(s.location, 3), WHEELBASE) for s in specs]


def test_town_lane_graph_is_closed_and_drivable():
    town = build_town("boston-seaport", 5)
    assert len(town.junctions) >= 8
    kinds = {len(j.approaches) for j in town.junctions}
    assert kinds == {3, 4}, "grid must have both T and 4-way junctions"
    for lane in town.lanes:
        assert lane.succ, f"lane {lane.id} is a dead end"
        for s in lane.succ:
            assert np.hypot(*(town.lanes[s].xy[0] - lane.xy[-1])) < 0.05, "successor must start where lane ends"
        # every lane centre lies on the drivable surface
        assert shapely.contains_xy(town.drivable.buffer(0.1), lane.xy[:, 0], lane.xy[:, 1]).all()
    assert {l.turn for l in town.lanes if l.junction >= 0} == {"straight", "left", "right"}
    kappa = max(np.abs(geom.curvature(l.xy)).max() for l in town.lanes)
    assert kappa < np.tan(0.6) / WHEELBASE, "a lane is sharper than the ego can steer"
    assert any(r.n_lanes == 2 for r in town.roads) and any(r.kind == "bend" for r in town.roads)


def test_signal_phases_are_protected():
    plan = SignalPlan(4, ped_s=6.0, offset_s=13.0)
    t = np.arange(0, plan.cycle_s * 2, 0.1)
    states = np.stack([plan.state(a, t) for a in range(4)])
    assert ((states > 0).sum(0) <= 1).all(), "two approaches must never have green/yellow together"
    assert (states == 2).any(1).all() and (states == 1).any(1).all()
    walk = plan.ped_time_left(t) > 0
    assert not (walk & (states > 0).any(0)).any(), "pedestrian phase overlaps a vehicle phase"


def test_expert_is_a_kinematic_bicycle(scenes):
    model = RolloutModel()
    for g in scenes:
        e = g.sim.ego
        assert len(e.x) == 201
        lab = labels_from_path(e.x - e.x[0], e.y - e.y[0], e.yaw[0], WHEELBASE, model)
        r = replay(0.0, 0.0, e.yaw[0], e.v[0], lab["steer_rad"][:-1], lab["speed_cmd_mps"][:-1], WHEELBASE, model)
        err = np.hypot(r[:, 0] - (e.x - e.x[0]), r[:, 1] - (e.y - e.y[0])).max()
        assert err < 0.5, f"{g.spec.name}: rollout of the inverse labels drifts {err:.2f} m"
        assert np.abs(e.hi["steer"]).max() <= 0.6
        assert e.hi["a"].min() >= -8.0 and e.hi["a"].max() <= 4.0
        # smooth steering: the 100 Hz front-wheel angle changes by less than 1 rad/s
        assert np.abs(np.diff(e.hi["steer"]) / 0.01).max() < 1.0
        # yaw follows the path tangent: heading from finite differences matches the recorded yaw
        moving = np.hypot(np.diff(e.x), np.diff(e.y)) > 0.05
        fd = np.arctan2(np.diff(e.y), np.diff(e.x))
        half = ((e.yaw[1:] - e.yaw[:-1] + np.pi) % (2 * np.pi) - np.pi) / 2
        dyaw = (fd - (e.yaw[:-1] + half) + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(dyaw[moving]).max() < 0.05


def test_expert_is_safe_legal_and_on_road(scenes):
    for g in scenes:
        e, town = g.sim.ego, g.sim.town
        cx, cy = e.x + np.cos(e.yaw) * 1.35, e.y + np.sin(e.yaw) * 1.35
        ego = box_corners(cx, cy, e.yaw, 4.084, 1.73)
        for tr in g.sim.tracks:
            near = np.nonzero(tr.valid & (np.hypot(tr.x - cx, tr.y - cy) < 9.0))[0]
            for k in near:
                other = Polygon(box_corners(tr.x[k], tr.y[k], tr.yaw[k], tr.length_m, tr.width_m))
                assert not Polygon(ego[k]).intersects(other), f"{g.spec.name}: ego hits agent {tr.id} at step {k}"
        c = ego.reshape(-1, 2)
        assert shapely.contains_xy(town.drivable.buffer(0.2), c[:, 0], c[:, 1]).all(), "ego leaves the road"
        front = e.s + 1.35 + 4.084 / 2
        for s_stop, j, a in e.path.stops:
            for k in np.nonzero((front[:-1] < s_stop) & (front[1:] >= s_stop))[0]:
                assert g.sim.signal_state[k + 1, j, a] != 0, f"{g.spec.name}: ego runs a red light"


def test_scenes_move_and_vary(scenes):
    travel = [g.sim.ego.s[-1] - g.sim.ego.s[0] for g in scenes]
    assert np.mean(travel) > 40.0
    kinds = {tr.kind for g in scenes for tr in g.sim.tracks}
    assert {"car", "pedestrian", "bicycle"} <= kinds
    assert any(tr.parked for g in scenes for tr in g.sim.tracks)


def test_explanations_cover_the_scene(scenes):
    for g in scenes:
        ex = g.explanations
        assert ex[0].start_s == 0.0 and abs(ex[-1].end_s - 20.0) < 1e-6
        for a, b in zip(ex[:-1], ex[1:]):
            assert abs(a.end_s - b.start_s) < 1e-6
        for e in ex:
            assert e.maneuver in MANEUVERS and e.action.startswith("the car") and e.justification
        # a segment labelled as waiting really has the ego stopped
        for e in ex:
            if e.maneuver == "wait":
                k0, k1 = int(round(e.start_s * 10)), int(round(e.end_s * 10))
                assert np.median(g.sim.ego.v[k0:k1 + 1]) < 0.5


def test_simulation_is_deterministic():
    spec = scene_specs("womd", 1, 9, 9.0, 1_560_000_000_000_000)[0]
    town = town_for(spec.location, 9)
    a, b = generate(spec, town, 2.99), generate(spec, town, 2.99)
    assert np.array_equal(a.sim.ego.hi["x"], b.sim.ego.hi["x"])
    assert all(np.array_equal(p.x, q.x) for p, q in zip(a.sim.tracks, b.sim.tracks))
    assert a.explanations == b.explanations
