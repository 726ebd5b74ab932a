"""The perception-given track: the optional plugin inputs ``agents`` and ``signals``, and the track
recorded in summary.json and kept apart by the leaderboard."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import shapely
from test_leaderboard_fixtures import make_result

import mdnex
from mdnex import constants as C
from mdnex.converters.assemble import SourceLog, assemble_episodes
from mdnex.eval.loop import run_closed_loop
from mdnex.format.records import VehicleSpec
from mdnex.io.writer import DatasetWriter
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.plugin import LoadedModel, ModelPlugin
from mdnex.sim import contract
from mdnex.sim.observation import AGENT_OBS_FIELDS, SIGNAL_OBS_FIELDS, Actions, Observations

N = 150
SPEED = 8.0
X0, Y0 = 100.0, 50.0
STOP_R, STOP_L = 60.0, 80.0       # stop points ahead on the ego's lane and on the oncoming lane [m]
CROSS = 40.0                      # a crossing lane whose stop point lies on the ego's lane [m]
YELLOW_FROM = 40                  # the ego lane's signal turns yellow at this frame
GREEN, YELLOW = C.SIGNAL_STATES.index("green"), C.SIGNAL_STATES.index("yellow")
VEHICLE = VehicleSpec()


# --- a small world: a straight two-way road, a lead, a follower, a walker, a far car, the ego's own box ---

def _log(source_id: str, signals: bool) -> SourceLog:
    t = 1_600_000_000_000_000 + np.arange(N, dtype=np.int64) * 100_000
    i = np.arange(N, dtype=np.float64)
    ex = X0 + SPEED * C.DT_S * i
    ego = np.column_stack([ex, np.full(N, Y0), np.zeros(N), np.zeros(N)])
    vehicle = VehicleSpec()
    me = pd.DataFrame({"element_id": ["lane-r", "lane-l", "lane-x", "da"],
                       "layer": ["lane_centerline", "lane_centerline", "lane_centerline", "drivable_area"],
                       "source_id": ["lane-r", "lane-l", "lane-x", "da"],
                       "geometry": [shapely.LineString([(0.0, Y0), (500.0, Y0)]),
                                    shapely.LineString([(500.0, Y0 + 3.5), (0.0, Y0 + 3.5)]),
                                    shapely.LineString([(X0 + CROSS, Y0 - 30.0), (X0 + CROSS, Y0 + 30.0)]),
                                    shapely.LineString([(0, Y0 + 1.75), (500, Y0 + 1.75)]).buffer(4.5)]})

    def track(tid, cls, x, y, vx, length=4.5, width=2.0):
        n = len(x)
        return pd.DataFrame({"frame_index": np.arange(n, dtype=np.int32), "track_id": tid, "agent_class": cls,
                             "source_class": cls, "x_m": x, "y_m": y, "z_m": 0.5, "yaw_rad": 0.0,
                             "length_m": length, "width_m": width, "height_m": 1.5, "vx_mps": vx, "vy_mps": 0.0,
                             "valid": True, "interpolated": False})

    rac = vehicle.rear_axle_to_center_m
    ag = pd.concat([
        track("lead", "vehicle", ex + rac + 30.0, np.full(N, Y0), SPEED),
        track("follower", "vehicle", ex + rac - 12.0, np.full(N, Y0), SPEED),
        track("walker", "pedestrian", np.full(N, X0 + 20.0), np.full(N, Y0 + 7.0), 0.0, 0.6, 0.6),
        track("far", "vehicle", np.full(N, X0 + 250.0), np.full(N, Y0 + 3.5), 0.0),
        # the ego's own box, as a source might list it: the rules never count it, nor do the agents
        track("self", "vehicle", ex + rac, np.full(N, Y0), SPEED, vehicle.length_m, vehicle.width_m),
    ], ignore_index=True)
    sig = None
    if signals:
        fi = np.arange(N, dtype=np.int32)
        sig = pd.concat([
            pd.DataFrame({"frame_index": fi, "lane_id": "lane-r",
                          "state": np.where(fi < YELLOW_FROM, "green", "yellow"),
                          "stop_x_m": X0 + STOP_R, "stop_y_m": Y0}),
            pd.DataFrame({"frame_index": fi, "lane_id": "lane-l", "state": "red",
                          "stop_x_m": X0 + STOP_L, "stop_y_m": Y0 + 3.5}),
            pd.DataFrame({"frame_index": fi, "lane_id": "lane-x", "state": "red",
                          "stop_x_m": X0 + CROSS, "stop_y_m": Y0}),
        ], ignore_index=True)
    return SourceLog(source="waymo" if signals else "nuscenes", source_dataset="synth-perception",
                     source_id=source_id, log_id=source_id, location="testtown", timestamps_us=t,
                     ego_global=ego, vehicle=vehicle, map_elements=me, agents=ag, signals=sig, split="test",
                     tags=("synthetic",))


@pytest.fixture(scope="module")
def perception_ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("perception") / "ds"
    w = DatasetWriter(root, command="test-perception")
    for sid, sig in (("lit", True), ("unlit", False)):
        w.write_item(sid, assemble_episodes(_log(sid, sig)))
    w.finalize()
    return root


# --- plugins ----------------------------------------------------------------------------------------

class Tracked(ModelPlugin):
    """Perception-given: drives the logged speed straight ahead and keeps every observation."""

    name = "tracked"
    description = "Records agents and signals."
    inputs = frozenset({"pose", "agents", "signals", "ego"})

    def __init__(self, speed_mps: float = SPEED) -> None:
        super().__init__(speed_mps=speed_mps)
        self.speed_mps = speed_mps
        self.seen: list[Observations] = []

    def reset(self, episodes):
        self.v_max = {e.episode_id: e.rules.rollout.v_max_mps for e in episodes}

    def act(self, obs):
        self.seen.append(obs)
        speed = np.array([self.speed_mps / self.v_max[e] for e in obs.episode_ids])
        return Actions(steer_rad=np.zeros(len(obs)), speed_norm=speed)


class EgoOnly(Tracked):
    inputs = frozenset({"pose", "ego"})


def _run(ds_root: Path, cls, agents: str = "log", rules: str = "v2"):
    ds = mdnex.open_dataset(ds_root)
    plugin = cls()
    model = LoadedModel(plugin=plugin, cls=cls, spec=cls.name, checkpoint=None, kwargs={})
    run_closed_loop([ds.episode("lit"), ds.episode("unlit")], model, load_rules(rules), agents=agents)
    return ds, plugin.seen


def _rows(a: np.ndarray) -> np.ndarray:
    """The non-padding rows of one episode's (N, F) block; padding must come last and be all NaN."""
    finite = np.isfinite(a).all(axis=1)
    n = int(finite.sum())
    assert finite[:n].all() and np.isnan(a[n:]).all()
    return a[:n]


def _expected_agents(ep, frame: int, pose) -> np.ndarray:
    """The logged road users of ``frame`` within range of ``pose``, nearest first, without the ego's own box."""
    ag = ep.agents()
    ag = ag[(ag["frame_index"] == frame) & (ag["track_id"] != "self")]
    d = np.hypot(ag["x_m"] - pose[0], ag["y_m"] - pose[1]).to_numpy()
    ag = ag.assign(d=d, class_id=[C.AGENT_CLASSES.index(c) for c in ag["agent_class"]])
    ag = ag[ag["d"] <= C.PERCEPTION_RANGE_M].sort_values("d", kind="stable")
    return ag[list(AGENT_OBS_FIELDS)].to_numpy(np.float64)


# --- tests ------------------------------------------------------------------------------------------

def test_a_perception_plugin_gets_the_logged_agents_in_range(perception_ds):
    ds, seen = _run(perception_ds, Tracked)
    assert "self" in set(ds.episode("lit").agents()["track_id"])     # the world has the ego's own box
    steps = 0
    for obs in seen:
        assert obs.agents.dtype == np.float32 and obs.agents.ndim == 3 and obs.agents.shape[2] == 8
        assert obs.agents.shape[0] == len(obs) and obs.agents.shape[1] >= 1
        assert len(AGENT_OBS_FIELDS) == 8 and len(SIGNAL_OBS_FIELDS) == 4
        for k, eid in enumerate(obs.episode_ids):
            rows = _rows(obs.agents[k])
            d = np.hypot(rows[:, 0] - obs.pose[k, 0], rows[:, 1] - obs.pose[k, 1])
            assert (d <= C.PERCEPTION_RANGE_M + 1e-3).all() and (np.diff(d) >= -1e-3).all()
            # never the ego: nothing within a metre of the ego's box centre
            centre = obs.pose[k, 0] + VEHICLE.rear_axle_to_center_m
            assert not (np.hypot(rows[:, 0] - centre, rows[:, 1] - obs.pose[k, 1]) < 1.0).any()
            want = _expected_agents(ds.episode(eid), int(obs.frame_index[k]), obs.pose[k])
            np.testing.assert_allclose(rows, want, atol=1e-3)
            steps += 1
    assert steps > 2 * 100                  # both episodes, every step up to the goal
    # the lead, follower and walker are seen; the far car never comes within range
    first = _rows(seen[0].agents[0])
    assert sorted(first[:, 7].astype(int).tolist()) == [0, 0, 1]


@pytest.mark.parametrize("rules", ["v2", "v1"])   # v2: the navigation route's lanes; v1: the logged route
def test_signals_on_the_route_ahead_with_their_state_at_the_simulated_time(perception_ds, rules):
    _, seen = _run(perception_ds, Tracked, rules=rules)
    lit_rows, unlit_rows = 0, 0
    for obs in seen:
        assert obs.signals.dtype == np.float32 and obs.signals.shape[0] == len(obs) and obs.signals.shape[2] == 4
        for k, eid in enumerate(obs.episode_ids):
            rows = _rows(obs.signals[k])
            if eid == "unlit":
                unlit_rows += len(rows)
                continue
            frame, x = int(obs.frame_index[k]), float(obs.pose[k, 0])
            ahead = STOP_R - x                                   # the route runs along +x from the start
            if -5.0 + 0.1 <= ahead <= 100.0 - 0.1:
                assert len(rows) == 1, (frame, rows)            # the oncoming and crossing lanes never show
                dist, sx, sy, code = rows[0]
                assert dist == pytest.approx(ahead, abs=0.3)
                assert (sx, sy) == pytest.approx((STOP_R, 0.0), abs=1e-3)
                assert code == (GREEN if frame < YELLOW_FROM else YELLOW)
                lit_rows += 1
            elif not -5.0 - 0.1 <= ahead <= 100.0 + 0.1:
                assert len(rows) == 0, (frame, rows)
    assert lit_rows > 50 and unlit_rows == 0


def test_a_plugin_declaring_only_ego_gets_neither(perception_ds):
    _, seen = _run(perception_ds, EgoOnly)
    assert seen and all(o.agents is None and o.signals is None and o.ego is not None for o in seen)
    assert contract.track_of(EgoOnly.inputs) == contract.Track.SENSOR
    assert contract.track_of(Tracked.inputs) == contract.Track.PERCEPTION
    assert contract.track_of(frozenset({"signals"})) == contract.Track.PERCEPTION
    assert contract.track_of(Tracked.inputs, privileged=True) == contract.Track.PRIVILEGED


def _stopping_rollout(ds_root: Path, agents: str):
    """A stopping ego (speed command 0); returns (sim, {frame: agents row block of the episode})."""
    ep = mdnex.open_dataset(ds_root).episode("unlit")
    sim = BatchRollout([ep], load_rules("v2"), frozenset({"agents"}), agents=agents)
    seen = {}
    while not sim.done:
        rows = sim.query_rows()
        obs = sim.observations(rows)
        if len(rows):
            seen[sim.t] = (obs.agents[0].copy(), obs.pose[0].copy())
            a = sim.scenes[0].agent_ids.index("follower")
            t = min(sim.t, sim.n_frames[0] - 1)
            box = sim.checker.boxes[0, t, a]
            match = np.all(np.isclose(_rows(obs.agents[0])[:, :2], box[:2], atol=1e-4), axis=1)
            in_range = np.hypot(box[0] - obs.pose[0, 0], box[1] - obs.pose[0, 1]) <= C.PERCEPTION_RANGE_M
            assert match.sum() == int(in_range)        # the follower as the rules see it at this step
        sim.step(Actions(steer_rad=np.zeros(len(rows)), speed_norm=np.zeros(len(rows))) if len(rows) else None,
                 rows)
    return sim, ep, seen


def _follower_row(block: np.ndarray, pose) -> np.ndarray:
    rows = _rows(block)
    behind = rows[(np.abs(rows[:, 1] - pose[1]) < 0.5) & (rows[:, 0] < pose[0])]
    assert len(behind) == 1
    return behind[0]


def test_reactive_agents_follow_the_simulation_log_agents_the_log(perception_ds):
    sim, ep, seen = _stopping_rollout(perception_ds, "reactive")
    log = ep.agents()
    log = log[log["track_id"] == "follower"].set_index("frame_index")
    t = 60
    block, pose = seen[t]
    row = _follower_row(block, pose)
    assert row[0] < float(log.loc[t, "x_m"]) - 5.0          # it braked behind the stopped ego ...
    ego_rear = pose[0] + VEHICLE.rear_axle_to_center_m - 0.5 * VEHICLE.length_m
    assert row[0] + 0.5 * row[3] < ego_rear                 # ... and stays behind it
    a = sim.scenes[0].agent_ids.index("follower")
    speed = float(sim.checker.agent_speed[0, t, a])
    assert speed < SPEED - 1.0
    np.testing.assert_allclose(row[5:7], [speed * np.cos(row[2]), speed * np.sin(row[2])], atol=1e-4)
    # log mode: the same follower replays its log (through the stopped ego)
    _, _, seen_log = _stopping_rollout(perception_ds, "log")
    block, pose = seen_log[t]
    want = _expected_agents(ep, t, pose)
    np.testing.assert_allclose(_rows(block), want, atol=1e-3)


def test_the_track_is_recorded_and_the_leaderboard_separates_tracks(perception_ds, tmp_path):
    from mdnex.eval import EvalConfig, evaluate
    from mdnex.leaderboard.results import load_results
    from mdnex.leaderboard.tables import build_tables, render

    runs = {}
    for name, spec in (("tracked", f"{Path(__file__)}:Tracked"), ("cv", "constant-velocity"), ("expert", "expert")):
        s = evaluate(perception_ds, spec, tmp_path / name, EvalConfig(quiet=True))
        runs[name] = json.loads((tmp_path / name / "summary.json").read_text())
        assert runs[name]["track"] == s["track"]
    assert runs["tracked"]["track"] == "perception-given"
    assert runs["cv"]["track"] == "sensor" and runs["expert"]["track"] == "privileged"
    rs = load_results([tmp_path / n for n in ("tracked", "cv", "expert")])
    assert {r.label: r.track for r in rs} == {"tracked": "perception-given", "constant-velocity": "sensor",
                                               "expert": "privileged"}
    for kind in ("sota", "full"):
        tables = build_tables(rs, kind, refuse_mixed=True)  # tracks are separate tables, not a mix
        assert len(tables) == 2
        by_track = {t.meta["track"]: t for t in tables}
        assert set(by_track) == {"sensor", "perception-given"}
        for track, model in (("sensor", "constant-velocity"), ("perception-given", "tracked")):
            t = by_track[track]
            assert f"{track} track" in t.title
            measured = [r for r in t.records if r["kind"].startswith("measured")]
            assert [r["model"] for r in measured if not r["privileged"]] == [model]
            assert [r["model"] for r in measured if r["privileged"]] == ["expert"]    # the oracle beside each
            assert next(r for r in measured if not r["privileged"])["rank"] == 1
    assert "perception-given track" in render(build_tables(rs, "sota"), "md")


def test_results_without_a_recorded_track_take_it_from_the_model_inputs(tmp_path):
    from mdnex.errors import MdnexError
    from mdnex.leaderboard.results import load_result, load_results
    from mdnex.leaderboard.tables import build_tables

    old = load_result(make_result(tmp_path, "old", [1, 0]))
    assert old.track == "sensor"
    pdm = make_result(tmp_path, "pdm", [1, 1, 0, 1], extra={"model": {"name": "pdm", "inputs": ["agents", "ego"]}})
    assert load_result(pdm).track == "perception-given"
    pp = make_result(tmp_path, "pp", [1, 0, 0, 1], extra={"track": "sensor"})
    tables = build_tables(load_results([pdm, pp]), "sota")
    assert sorted(t.meta["track"] for t in tables) == ["perception-given", "sensor"]
    bad = make_result(tmp_path, "bad", [1, 0], extra={"track": "lidar"})
    with pytest.raises(MdnexError, match="track must be one of"):
        load_result(bad)
