"""The ``pdm-planner`` baseline: reaches the goal on a free road, stops behind a parked car that the
blind ``pure-pursuit`` runs into, keeps to one side of its lane past a car that juts into it, and
waits at a red stop point that a blind policy runs; single queries for signals and road users."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import shapely
from test_eval_world import world_ds  # noqa: F401  (fixture)

import mdnex
from mdnex import constants as C
from mdnex.converters.assemble import SourceLog, assemble_episodes
from mdnex.eval.loop import run_closed_loop
from mdnex.format.records import VehicleSpec
from mdnex.io.writer import DatasetWriter
from mdnex.metrics.rules import load_rules
from mdnex.models.baselines.tracking import lookahead_array, lookahead_m, pure_pursuit_steer, pure_pursuit_steer_array
from mdnex.plugin import EpisodeInfo, load_model
from mdnex.sim.observation import AGENT_OBS_FIELDS, SIGNAL_OBS_FIELDS, Observations

X0, Y0 = 100.0, 50.0          # the ego starts here (source frame), heading east along the lane y = Y0
FRONT_M = C.DEFAULT_REAR_AXLE_TO_CENTER_M + 0.5 * C.DEFAULT_VEHICLE_LENGTH_M
PARKED_X = 40.0               # a parked car's centre, metres ahead of the start in the ego's lane
STOP_X = 16.0 + FRONT_M + 1.0  # a signalised stop point, metres ahead of the start
GREEN_FRAME = 80              # red up to this frame, green from it


def _road() -> pd.DataFrame:
    """One eastbound lane on y = Y0 with drivable room for a second one on its left."""
    lane = shapely.LineString([(0.0, Y0), (400.0, Y0)])
    da = shapely.LineString([(0.0, Y0 + 1.75), (400.0, Y0 + 1.75)]).buffer(4.5, cap_style="flat")
    return pd.DataFrame({"element_id": ["lane-r", "da"], "layer": ["lane_centerline", "drivable_area"],
                         "source_id": ["lane-r", "da"], "geometry": [lane, da]})


def _source_log(sid: str, s: np.ndarray, y: np.ndarray, agents=None, signals=None) -> SourceLog:
    n = len(s)
    t = 1_650_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000
    yaw = np.arctan2(np.gradient(y), np.maximum(np.gradient(s), 1e-3))
    ego = np.column_stack([X0 + s, Y0 + y, np.zeros(n), yaw])
    return SourceLog(source="nuscenes", source_dataset="v1.0-synth", source_id=sid, log_id=sid,
                     location="testtown", timestamps_us=t, ego_global=ego, vehicle=VehicleSpec(),
                     map_elements=_road(), agents=agents, signals=signals, split="test", tags=("synthetic",))


def _agent(track_id: str, x: np.ndarray, y: np.ndarray, cls: str = "vehicle") -> pd.DataFrame:
    n = len(x)
    return pd.DataFrame({"frame_index": np.arange(n, dtype=np.int32), "track_id": track_id, "agent_class": cls,
                         "source_class": cls, "x_m": x, "y_m": y, "z_m": 0.5, "yaw_rad": 0.0, "length_m": 4.5,
                         "width_m": 2.0, "height_m": 1.5, "vx_mps": np.gradient(x) / C.DT_S,
                         "vy_mps": np.gradient(y) / C.DT_S, "valid": True, "interpolated": False})


def parked_log() -> SourceLog:
    """8 m/s for 10 s; a car parked in the lane 40 m ahead. The logged driver swerves 2.3 m to the left
    around it (no lane there: the navigation route stays in the lane, through the parked car)."""
    n = 100
    s = 0.8 * np.arange(n, dtype=np.float64)
    u = np.clip((s - 20.0) / 12.0, 0.0, 1.0) - np.clip((s - 50.0) / 12.0, 0.0, 1.0)
    y = 2.3 * 0.5 * (1.0 - np.cos(np.pi * u))
    car = _agent("parked", np.full(n, X0 + PARKED_X), np.full(n, Y0))
    return _source_log("parked", s, y, agents=car)


def side_log() -> SourceLog:
    """8 m/s for 10 s; a car parked 1.8 m right of the lane centre 40 m ahead juts 6 cm into the ego's
    path. The logged driver keeps to the left half of the lane past it."""
    n = 100
    s = 0.8 * np.arange(n, dtype=np.float64)
    u = np.clip((s - 20.0) / 10.0, 0.0, 1.0) - np.clip((s - 50.0) / 10.0, 0.0, 1.0)
    car = _agent("jutting", np.full(n, X0 + PARKED_X), np.full(n, Y0 - 1.8))
    return _source_log("side", s, 0.6 * 0.5 * (1.0 - np.cos(np.pi * u)), agents=car)


def red_log() -> SourceLog:
    """From 8 m/s the logged driver brakes at 2 m/s^2 to rest 1 m before a red stop point, waits for
    the green at frame GREEN_FRAME, then pulls away at 1.5 m/s^2."""
    n = 140
    t = np.arange(n) * C.DT_S
    tg = GREEN_FRAME * C.DT_S
    v = np.where(t < 4.0, 8.0 - 2.0 * t, np.where(t < tg, 0.0, np.minimum(1.5 * (t - tg), 8.0)))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * C.DT_S)])
    fi = np.arange(n, dtype=np.int32)
    signals = pd.DataFrame({"frame_index": fi, "lane_id": "lane-r",
                            "state": np.where(fi < GREEN_FRAME, "red", "green"),
                            "stop_x_m": X0 + STOP_X, "stop_y_m": Y0})
    return _source_log("red", s, np.zeros(n), signals=signals)


def _write(root: Path, *logs: SourceLog) -> Path:
    w = DatasetWriter(root, command="test-pdm-planner")
    for log in logs:
        w.write_item(log.source_id, assemble_episodes(log))
    w.finalize()
    return root


@pytest.fixture(scope="module")
def scenario_ds(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("pdm") / "ds", parked_log(), side_log(), red_log())


def _run(ds_root: Path, episode_id: str, model: str):
    ds = mdnex.open_dataset(ds_root)
    return run_closed_loop([ds.episode(episode_id)], load_model(model), load_rules("v2"))[0]


def _names(result) -> list[str]:
    return [i.name for i in result.outcome.infractions]


# --- behaviour --------------------------------------------------------------------------------------

def test_reaches_the_goal_on_a_free_road(world_ds):  # noqa: F811
    ds = mdnex.open_dataset(world_ds)
    eps = [ds.episode(e) for e in ds.episode_ids("test")]
    res = run_closed_loop(eps, load_model("pdm-planner"), load_rules("v2"))
    bad = [(r.episode_id, r.outcome.termination, _names(r)) for r in res if not r.outcome.success]
    assert not bad
    assert all(r.status == "ok" for r in res)
    assert all(not any(i.name == "CONTACT" for i in r.outcome.infractions) for r in res)


def test_stops_behind_a_parked_car_that_blind_pure_pursuit_hits(scenario_ds):
    blind = _run(scenario_ds, "parked", "pure-pursuit")
    assert "AT_FAULT_COLLISION" in _names(blind), blind.outcome.infractions
    res = _run(scenario_ds, "parked", "pdm-planner")
    assert "CONTACT" not in _names(res) and "AT_FAULT_COLLISION" not in _names(res), res.outcome.infractions
    steps = res.steps
    front = steps["x_m"].to_numpy() + FRONT_M
    car_rear = PARKED_X - 2.25
    assert front.max() < car_rear                                      # never reaches the car ...
    assert car_rear - front[-1] < 5.0 and abs(steps["speed_mps"].iloc[-1]) < 0.2   # ... waits close behind
    assert np.all(np.abs(steps["y_m"].to_numpy()) < 0.8)              # in its lane


def test_keeps_to_one_side_of_its_lane_past_a_jutting_car(scenario_ds):
    blind = _run(scenario_ds, "side", "pure-pursuit")
    assert "AT_FAULT_COLLISION" in _names(blind), blind.outcome.infractions
    res = _run(scenario_ds, "side", "pdm-planner")
    assert res.outcome.success and not res.outcome.infractions, (res.outcome.termination, res.outcome.infractions)
    steps = res.steps.set_index("frame_index")
    beside = (steps["x_m"] + FRONT_M > PARKED_X - 2.25) & (steps["x_m"] - 1.0 < PARKED_X + 2.25)
    assert beside.any() and (steps.loc[beside, "y_m"] > 0.3).all()    # the left half of its lane
    assert (steps["y_m"].abs() < 0.8).all()


def test_waits_at_a_red_stop_point_and_goes_on_green(scenario_ds):
    blind = _run(scenario_ds, "red", "constant-velocity")              # holds 8 m/s: runs the red
    assert "RED_LIGHT" in _names(blind), blind.outcome.infractions
    res = _run(scenario_ds, "red", "pdm-planner")
    assert "RED_LIGHT" not in _names(res), res.outcome.infractions
    steps = res.steps.set_index("frame_index")
    front = steps["x_m"] + FRONT_M
    red = steps.index < GREEN_FRAME
    assert front[red].max() < STOP_X                                   # stopped before the stop point ...
    assert steps.loc[GREEN_FRAME - 5:GREEN_FRAME - 1, "speed_mps"].max() < 0.1
    assert STOP_X - front[red].max() < 4.0                             # ... close to it
    assert res.outcome.success, (res.outcome.termination, res.outcome.infractions)   # then drives to the goal


# --- one query on hand-made observations ----------------------------------------------------------------

def _straight_info(eid: str, length_m: float = 80.0) -> EpisodeInfo:
    s = np.append(np.arange(10.0, length_m, 10.0), length_m)
    route = pd.DataFrame({"waypoint_index": np.arange(len(s), dtype=np.int32), "station_m": s, "x_m": s,
                          "y_m": 0.0, "yaw_rad": 0.0, "is_goal": np.arange(len(s)) == len(s) - 1})
    return EpisodeInfo(episode_id=eid, vehicle=VehicleSpec(), route=route, rules=load_rules("v2"),
                       time_limit_s=10.0, goal_pose=(length_m, 0.0, 0.0))


def _query(speed_mps: float, agents=None, signals=None) -> float:
    """The speed command [m/s] of one query at the start of a straight 80 m route."""
    m = load_model("pdm-planner").plugin
    m.reset([_straight_info("q")])
    rows = lambda a, n: None if a is None else np.asarray(a, np.float32).reshape(1, -1, n)  # noqa: E731
    obs = Observations(episode_ids=("q",), frame_index=np.zeros(1, np.int32), pose=np.zeros((1, 3)),
                       ego=np.array([[speed_mps, 0.0, 0.0, 0.0]], np.float32),
                       agents=rows(agents, len(AGENT_OBS_FIELDS)), signals=rows(signals, len(SIGNAL_OBS_FIELDS)))
    act = m.act(obs)
    assert np.isfinite(act.steer_rad).all() and 0.0 <= act.speed_norm[0] <= 1.0 and act.explanation[0]
    return float(act.speed_norm[0]) * load_rules("v2").rollout.v_max_mps


def _signal(distance_m: float, state: str) -> list[float]:
    return [distance_m, distance_m, 0.0, float(C.SIGNAL_STATES.index(state))]


def test_signals_red_stops_yellow_only_when_comfortable():
    free = _query(8.0)
    assert free >= 8.0 - 1e-6
    assert _query(8.0, signals=[_signal(30.0, "green")]) == pytest.approx(free)
    assert _query(8.0, signals=[_signal(30.0, "red")]) < free - 0.1
    assert _query(8.0, signals=[_signal(30.0, "yellow")]) < free - 0.1      # 8 m/s, 26 m: about 1.2 m/s^2
    assert _query(12.0, signals=[_signal(8.0, "yellow")]) >= 12.0 - 1e-6    # too late to stop comfortably
    assert _query(8.0, signals=[_signal(-3.0, "red")]) == pytest.approx(free)   # already past it


def test_agents_in_the_corridor_slow_it_others_do_not():
    def box(x, y, vx=0.0, vy=0.0, yaw=0.0, cls="vehicle", length=4.5, width=1.9):
        return [x, y, yaw, length, width, vx, vy, float(C.AGENT_CLASSES.index(cls))]

    free = _query(8.0)
    assert _query(8.0, agents=[box(25.0, 0.0)]) < free - 0.1                # stopped car ahead in the lane
    assert _query(8.0, agents=[box(25.0, 3.5)]) == pytest.approx(free)       # ... in the next lane
    assert _query(8.0, agents=[box(-12.0, 0.0, vx=8.0)]) == pytest.approx(free)   # a follower behind
    walker = box(20.0, -2.5, vy=1.5, yaw=np.pi / 2, cls="pedestrian", length=0.6, width=0.6)
    assert _query(8.0, agents=[walker]) < free - 0.1                         # crossing into the path
    assert _query(8.0, agents=[walker[:6] + [-1.5] + walker[7:]]) == pytest.approx(free)   # walking away
    nan = [np.nan] * len(AGENT_OBS_FIELDS)
    assert _query(8.0, agents=[nan, box(25.0, 3.5)]) == pytest.approx(free)  # padding rows are ignored


# --- pieces ------------------------------------------------------------------------------------------

def test_batched_pursuit_matches_the_tracker():
    """The forecast's batched pure pursuit is the tracker's law (tracking.pure_pursuit_steer)."""

    rng = np.random.default_rng(0)
    v = rng.uniform(0, 30, 50)
    np.testing.assert_allclose(lookahead_array(v), [lookahead_m(float(a)) for a in v])
    pose = rng.normal(size=(50, 3))
    tgt = pose[:, :2] + rng.normal(scale=5.0, size=(50, 2))
    got = pure_pursuit_steer_array(pose[:, 0], pose[:, 1], pose[:, 2], tgt[:, 0], tgt[:, 1], 2.7)
    want = [pure_pursuit_steer(*p, *t, 2.7) for p, t in zip(pose, tgt)]
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_is_a_registered_bundled_model():
    from mdnex.plugin import BUILTIN_MODELS, installed_models

    assert "pdm-planner" in BUILTIN_MODELS and "pdm-planner" in installed_models()
    m = load_model("pdm-planner")
    assert m.inputs == frozenset({"pose", "goal", "ego", "agents", "signals"}) and not m.privileged
    with pytest.raises(Exception, match="lateral_offsets_m"):
        load_model("pdm-planner", lateral_offsets_m=[3.0])

