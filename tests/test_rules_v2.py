"""Rules v2: the observation contract, the navigation route, success as a place, and leak tests.

The leak tests check what a plugin can learn about the logged ego motion. Each of them
also runs under rules v1 and asserts that v1 leaks, so they document why v2 exists.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import shapely
from test_eval_world import make_log

import mdnex
from mdnex import constants as C
from mdnex.converters.assemble import SourceLog, assemble_episodes
from mdnex.eval.loop import run_closed_loop
from mdnex.format.records import VehicleSpec
from mdnex.geometry.navroute import MatchConfig, navigation_route
from mdnex.io.writer import DatasetWriter
from mdnex.metrics.rules import load_rules
from mdnex.plugin import ModelPlugin, load_model
from mdnex.sim import contract
from mdnex.sim.observation import INPUTS, Actions

REPO = Path(__file__).resolve().parents[1]
N = 130
T_CUT = 40
GOAL = N - 1 - 20          # the goal frame: goal_lead_s = 2 s before the end


# --- a recording plugin that declares every input -----------------------------------------------

class Recorder(ModelPlugin):
    """Declares every input; drives at a constant command; keeps what it was given."""

    name = "recorder"
    description = "Records its reset info and every observation."
    inputs = INPUTS

    def __init__(self) -> None:
        super().__init__()
        self.infos: dict = {}
        self.steps: dict = {}

    def reset(self, episodes):
        for info in episodes:
            self.infos[info.episode_id] = info
            self.steps[info.episode_id] = []

    def act(self, obs):
        for k, eid in enumerate(obs.episode_ids):
            self.steps[eid].append({f: _cell(getattr(obs, f), k) for f in contract.offered_observation_fields(obs)
                                    if f != "episode_ids"})
        n = len(obs)
        return Actions(steer_rad=np.zeros(n), speed_norm=np.full(n, 6.0 / 30.0))


def _cell(v, k):
    item = v[k]
    return item if isinstance(item, (bytes, type(None))) else np.asarray(item).tobytes()


# --- two logs that share everything up to T_CUT -------------------------------------------------

def _log(source_id: str, diverge: bool) -> SourceLog:
    """A straight two-lane road along +x. Both logs drive 8 m/s in the right lane up to T_CUT and
    reach the same goal pose at frame GOAL; the second one changes speed profile and weaves
    inside its lane in between, and drives on faster after the goal."""
    t = 1_600_000_000_000_000 + np.arange(N, dtype=np.int64) * 100_000
    i = np.arange(N, dtype=np.float64)
    s = 0.8 * i
    y = np.zeros(N)
    if diverge:
        u = np.clip((i - T_CUT) / (GOAL - T_CUT), 0.0, 1.0)
        s = np.where(i <= T_CUT, s, s[T_CUT] + (s[GOAL] - s[T_CUT]) * (0.4 * u + 0.6 * u * u))
        s = np.where(i > GOAL, s[GOAL] + 1.2 * (i - GOAL), s)
        y = 0.6 * np.sin(np.pi * u) ** 2
    yaw = np.arctan2(np.gradient(y), np.gradient(s))
    yaw[: T_CUT + 1] = 0.0
    ego = np.column_stack([100.0 + s, 50.0 + y, np.zeros(N), yaw])
    road = shapely.LineString([(0.0, 50.0), (400.0, 50.0)])
    left = shapely.LineString([(0.0, 53.5), (400.0, 53.5)])
    me = pd.DataFrame({"element_id": ["lane-r", "lane-l", "da"],
                       "layer": ["lane_centerline", "lane_centerline", "drivable_area"],
                       "source_id": ["lane-r", "lane-l", "da"],
                       "geometry": [road, left, shapely.LineString([(0, 51.75), (400, 51.75)]).buffer(4.5)]})
    ag = pd.DataFrame({"frame_index": np.arange(N, dtype=np.int32), "track_id": "car1", "agent_class": "vehicle",
                       "source_class": "vehicle.car", "x_m": 300.0 + 0.5 * i, "y_m": 53.5, "z_m": 0.5,
                       "yaw_rad": 0.0, "length_m": 4.5, "width_m": 2.0, "height_m": 1.5,
                       "vx_mps": 5.0, "vy_mps": 0.0, "valid": True, "interpolated": False})
    cam_fi = np.arange(0, N, 5, dtype=np.int32)   # a 2 Hz camera
    tag = b"B" if diverge else b"A"
    cam = pd.DataFrame({"frame_index": cam_fi, "timestamp_us": t[cam_fi],
                        "source_file": [f"samples/CAM_FRONT/x__{v}.jpg" for v in t[cam_fi]],
                        "jpeg": [b"\xff\xd8img%d" % f + (tag if f > T_CUT else b"") for f in cam_fi]})
    can = pd.DataFrame({"frame_index": np.arange(N, dtype=np.int32),
                        "can_speed_mps": np.gradient(s) / C.DT_S, "can_steering_wheel_rad": 0.0})
    return SourceLog(source="nuscenes", source_dataset="v1.0-synth", source_id=source_id, log_id=source_id,
                     location="testtown", timestamps_us=t, ego_global=ego, vehicle=VehicleSpec(),
                     map_elements=me, agents=ag, camera=cam, can=can, split="test", tags=("synthetic",))


@pytest.fixture(scope="module")
def twin_ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("twin") / "ds"
    w = DatasetWriter(root, command="test-twin")
    for sid, div in (("twin-a", False), ("twin-b", True)):
        w.write_item(sid, assemble_episodes(_log(sid, div)))
    w.finalize()
    return root


def _recorded(ds_root: Path, rules: str):
    ds = mdnex.open_dataset(ds_root)
    eps = [ds.episode(e) for e in ("twin-a", "twin-b")]
    model = load_model(f"{Path(__file__)}:Recorder")
    results = run_closed_loop(eps, model, load_rules(rules))
    return model.plugin, results


def _differences(rec) -> list[str]:
    """Every plugin-visible difference between the two twins up to T_CUT."""
    out = []
    ia, ib = rec.infos["twin-a"], rec.infos["twin-b"]
    for f in contract.offered_reset_fields(ia) | contract.offered_reset_fields(ib):
        if f == "episode_id":
            continue
        va, vb = getattr(ia, f), getattr(ib, f)
        if isinstance(va, pd.DataFrame):
            same = isinstance(vb, pd.DataFrame) and va.equals(vb)
        elif f == "row":
            same = {k: v for k, v in va.items() if k not in ("episode_id", "source_id", "log_id", "fingerprint")} \
                == {k: v for k, v in (vb or {}).items()
                    if k not in ("episode_id", "source_id", "log_id", "fingerprint")}
        else:
            same = repr(va) == repr(vb)
        if not same:
            out.append(f"reset:{f}")
    def by_frame(steps):
        return {int(np.frombuffer(s["frame_index"], np.int32)[0]): s for s in steps}

    sa, sb = by_frame(rec.steps["twin-a"]), by_frame(rec.steps["twin-b"])
    for k in range(T_CUT + 1):
        a, b = sa.get(k, {}), sb.get(k, {})
        for f in set(a) | set(b):
            if f == "sensors" and f in a and f in b:
                # the noise is seeded per episode id, so twins differ by design: compare the true values
                ta, tb = _sensor_truth("twin-a", k, a[f]), _sensor_truth("twin-b", k, b[f])
                ok = np.isfinite(ta) & np.isfinite(tb)         # GNSS: where neither twin dropped the fix
                if not (ok[2:].all() and np.allclose(ta[ok], tb[ok], atol=1e-9)):
                    out.append(f"frame {k}: {f}")
            elif a.get(f) != b.get(f):
                out.append(f"frame {k}: {f}")
    return out


def _sensor_truth(eid: str, k: int, cell: bytes) -> np.ndarray:
    """The recorded sensors row of ``eid`` at frame ``k`` less the episode's seeded noise (GNSS NaN on
    dropout, the degraded flag left out)."""
    from mdnex.sim.sensors import episode_noise

    s = np.frombuffer(cell, np.float64)
    e = episode_noise(eid, T_CUT + 1, C.DT_S)
    return np.array([s[0] - e.gnss_offset[k, 0], s[1] - e.gnss_offset[k, 1], s[2] - e.yaw_rate[k],
                     s[3] - e.accel[k], (s[4] - e.wheel_white[k]) / (1.0 + e.wheel_scale)])


def test_counterfactual_twins_see_identical_observations_up_to_t(twin_ds):
    rec, _ = _recorded(twin_ds, "v2")
    assert len(rec.steps["twin-a"]) > T_CUT
    assert _differences(rec) == []
    # the twins differ after T_CUT, and v1 shows it
    rec1, _ = _recorded(twin_ds, "v1")
    diff = _differences(rec1)
    assert "reset:route" in diff and "reset:row" in diff


def test_camera_is_the_latest_image_with_its_age_and_every_step_is_queried(twin_ds):
    rec, _ = _recorded(twin_ds, "v2")
    steps = rec.steps["twin-a"]
    assert [int(np.frombuffer(s["frame_index"], np.int32)[0]) for s in steps[:12]] == list(range(12))
    ages = [float(np.frombuffer(s["camera_age_s"])[0]) for s in steps[:10]]
    np.testing.assert_allclose(ages, [0.0, 0.1, 0.2, 0.3, 0.4] * 2, atol=1e-9)
    assert steps[3]["camera_jpeg"] == b"\xff\xd8img0"
    rec1, _ = _recorded(twin_ds, "v1")   # v1 queries camera frames only on a 2 Hz log
    assert len(rec1.steps["twin-a"]) < len(steps) / 3


def test_can_is_computed_from_the_simulated_state(twin_ds):
    rec, _ = _recorded(twin_ds, "v2")
    for s in rec.steps["twin-a"][1:20]:
        steer_wheel, speed, brake, throttle = np.frombuffer(s["can"], np.float32)
        ego = np.frombuffer(s["ego"], np.float32)
        assert speed == pytest.approx(float(ego[0]), abs=1e-4) and steer_wheel == 0.0   # the recorder steers 0
        assert 0.0 <= brake <= 1.0 and 0.0 <= throttle <= 1.0
    # it drives 6 m/s from a logged 8 m/s: the first steps brake
    first = np.frombuffer(rec.steps["twin-a"][1]["can"], np.float32)
    assert first[2] > 0.0 and first[3] == 0.0


def test_reset_fields_equal_the_documented_contract(twin_ds):
    rec, _ = _recorded(twin_ds, "v2")
    info = rec.infos["twin-a"]
    assert contract.offered_reset_fields(info) == set(contract.RESET_FIELDS)
    assert set(info.scene) == set(contract.SCENE_FIELDS)
    step_fields = set().union(*(s.keys() for s in rec.steps["twin-a"])) | {"episode_ids"}
    assert step_fields == contract.allowed_observation_fields(INPUTS)
    # the documented table in docs/plugins.md lists exactly these fields
    text = (REPO / "docs" / "plugins.md").read_text()
    block = text.split("<!-- contract:start -->")[1].split("<!-- contract:end -->")[0]
    documented = set(re.findall(r"^\| `([a-z_]+)` \|", block, flags=re.M))
    expected = (set(contract.RESET_FIELDS) | set(contract.PRIVILEGED_RESET_FIELDS)
                | set(contract.SCENE_FIELDS) | contract.allowed_observation_fields(INPUTS))
    assert documented == expected


def test_a_plugin_declaring_few_inputs_gets_only_those(twin_ds):
    class Few(Recorder):
        inputs = frozenset({"ego"})

    ds = mdnex.open_dataset(twin_ds)
    from mdnex.plugin import LoadedModel

    plugin = Few()
    m = LoadedModel(plugin=plugin, cls=Few, spec="few", checkpoint=None, kwargs={})
    run_closed_loop([ds.episode("twin-a")], m, load_rules("v2"))
    fields = set().union(*(s.keys() for s in plugin.steps["twin-a"]))
    assert fields == {"frame_index", "ego"}  # not even the pose: it is an input too (rules v2)


def test_navigation_route_follows_lanes_not_the_logged_path(twin_ds):
    ds = mdnex.open_dataset(twin_ds)
    from mdnex.metrics.rollout import BatchRollout

    sim = BatchRollout([ds.episode("twin-a"), ds.episode("twin-b")], load_rules("v2"))
    ra, rb = (s.nav_route for s in sim.scenes)
    assert not ra.fallback and ra.lane_ids == ("lane-r",)
    np.testing.assert_array_equal(ra.xy, rb.xy)
    assert np.all(np.abs(ra.xy[:, 1]) < 1e-9)    # the lane centreline (local y = 0), not the weave
    assert ra.length_m == pytest.approx(0.8 * GOAL, abs=0.05)


def test_unmatchable_route_is_a_tagged_fallback():
    path = np.column_stack([np.linspace(0, 50, 60), np.zeros(60)])
    far = pd.DataFrame({"element_id": ["x"], "layer": ["lane_centerline"], "exit_ids": [[]],
                        "geometry": [shapely.LineString([(0, 40), (50, 40)])]})
    for map_df in (None, far):
        r = navigation_route(map_df, path, np.zeros(60), MatchConfig())
        assert r.fallback and r.reason and r.length_m == pytest.approx(50.0, abs=0.5)


def test_lane_change_is_a_transition_between_adjacent_lanes():
    x = np.linspace(0, 120, 121)
    y = np.where(x < 50, 0.0, np.where(x > 70, 3.5, 3.5 * (x - 50) / 20))
    lanes = pd.DataFrame({"element_id": ["r", "l"], "layer": ["lane_centerline"] * 2, "exit_ids": [[], []],
                          "geometry": [shapely.LineString([(-10, 0), (200, 0)]),
                                       shapely.LineString([(-10, 3.5), (200, 3.5)])]})
    r = navigation_route(lanes, np.column_stack([x, y]), np.arctan2(np.gradient(y), np.gradient(x)), MatchConfig())
    assert not r.fallback and r.lane_ids == ("r", "l")
    assert abs(r.xy[0, 1]) < 1e-9 and abs(r.xy[-1, 1] - 3.5) < 1e-9


# --- success is a place ---------------------------------------------------------------------------

def test_arriving_early_is_success_and_spl_sees_the_longer_path(twin_ds):
    ds = mdnex.open_dataset(twin_ds)
    from mdnex.metrics.rollout import BatchRollout

    for rules, ok in (("v2", True), ("v1", False)):
        sim = BatchRollout([ds.episode("twin-a")], load_rules(rules))
        # 12 m/s straight down the lane: at the goal ~3 s before the expert
        out = sim.run(lambda s, o: Actions(steer_rad=np.zeros(len(o)), speed_norm=np.full(len(o), 0.4)))[0]
        assert out.success is ok, (rules, out.termination)
    # a weaving drive reaches the goal on a longer path than the route: SPL < SR
    weave = BatchRollout([ds.episode("twin-a")], load_rules("v2"))
    out = weave.run(_weave)[0]
    assert out.success and out.path_length_m > out.optimal_length_m + 0.5
    assert out.spl == pytest.approx(out.optimal_length_m / out.path_length_m) and out.spl < 1.0


def _weave(sim, obs):
    """Pure pursuit on y = 2 sin(2 pi x / 25) (episode-local metres) at 8 m/s: a longer path."""
    x, y, yaw = obs.pose.T
    tx = x + 5.0
    ty = 2.0 * np.sin(2 * np.pi * tx / 25.0)
    lx = np.cos(yaw) * (tx - x) + np.sin(yaw) * (ty - y)
    ly = -np.sin(yaw) * (tx - x) + np.cos(yaw) * (ty - y)
    return Actions(steer_rad=np.arctan(2 * 2.7 * ly / (lx * lx + ly * ly)), speed_norm=np.full(len(obs), 8 / 30))


# --- probes that try to rebuild the expert ----------------------------------------------------------

class CanProbe(ModelPlugin):
    """Replays the CAN channels as controls: steering wheel / ratio, CAN speed / v_max."""

    name = "probe-can"
    description = "Drives from the CAN channels alone."
    inputs = frozenset({"can"})

    def reset(self, episodes):
        self.v_max = {e.episode_id: e.rules.rollout.v_max_mps for e in episodes}

    def act(self, obs):
        can = np.nan_to_num(obs.can.astype(np.float64))
        v_max = np.array([self.v_max[e] for e in obs.episode_ids])
        return Actions(steer_rad=np.clip(can[:, 0] / 15.0, -0.6, 0.6), speed_norm=np.clip(can[:, 1] / v_max, 0, 1))


class InfoProbe(ModelPlugin):
    """Rebuilds the drive from the episodes row: a curve to the row's goal pose at route length / duration
    (pure pursuit). Without a row it can only hold its speed with the wheel straight."""

    name = "probe-info"
    description = "Drives from the episode row alone."
    inputs = frozenset({"pose", "ego"})

    def reset(self, episodes):
        from mdnex.models.baselines.tracking import DenseRoute

        self.plan = {}
        for e in episodes:
            row = e.row
            if row is None:
                self.plan[e.episode_id] = None
                continue
            goal = pd.DataFrame({"waypoint_index": [0], "station_m": [row["route_length_m"]],
                                 "x_m": [row["goal_x_m"]], "y_m": [row["goal_y_m"]],
                                 "yaw_rad": [row["goal_yaw_rad"]], "is_goal": [True]})
            self.plan[e.episode_id] = (DenseRoute.from_route(goal),
                                       row["route_length_m"] / row["duration_s"] / e.rules.rollout.v_max_mps,
                                       e.vehicle.wheelbase_m)

    def act(self, obs):
        from mdnex.models.baselines.tracking import lookahead_m, pure_pursuit_steer

        steer, speed = np.zeros(len(obs)), obs.ego[:, 0].astype(np.float64) / 30.0
        for k, e in enumerate(obs.episode_ids):
            plan = self.plan[e]
            if plan is None:
                continue
            route, v, wb = plan
            x, y, yaw = obs.pose[k]
            tx, ty = route.point_at(route.project(x, y) + lookahead_m(float(obs.ego[k, 0])))
            steer[k], speed[k] = pure_pursuit_steer(x, y, yaw, tx, ty, wb), v
        return Actions(steer_rad=steer, speed_norm=np.clip(speed, 0, 1))


class CameraMetaProbe(ModelPlugin):
    """Steers back towards the logged pose whenever the camera says the view went stale."""

    name = "probe-camera-meta"
    description = "Drives from camera metadata alone (age, stale flag)."
    inputs = frozenset({"camera", "ego"})

    def reset(self, episodes):
        self.sign = {e.episode_id: 1.0 for e in episodes}

    def act(self, obs):
        steer = np.zeros(len(obs))
        for k, e in enumerate(obs.episode_ids):
            if obs.camera_stale[k]:
                self.sign[e] = -self.sign[e]
            steer[k] = 0.05 * self.sign[e]
        return Actions(steer_rad=steer, speed_norm=np.clip(obs.ego[:, 0] / 30.0, 0.1, 1.0))


@pytest.fixture(scope="module")
def can_world(tmp_path_factory) -> Path:
    """The evaluator's test world (straight, left and right roads) with a logged CAN bus."""
    root = tmp_path_factory.mktemp("canworld") / "ds"
    w = DatasetWriter(root, command="test-can-world")
    for k, kind in enumerate(("straight", "left", "right")):
        log = make_log(kind, k)
        x, y, _, yaw = log.ego_global.T
        ds = np.hypot(np.gradient(x), np.gradient(y))
        steer = np.arctan(np.gradient(np.unwrap(yaw)) / np.maximum(ds, 1e-6) * log.vehicle.wheelbase_m)
        log.can = pd.DataFrame({"frame_index": np.arange(len(x), dtype=np.int32),
                                "can_steering_wheel_rad": steer * 15.0, "can_speed_mps": ds / C.DT_S})
        w.write_item(f"{kind}-{k}", assemble_episodes(log, window_s=8.0, stride_s=4.0))
    w.finalize()
    return root


def _sr(ds_root: Path, spec: str, rules: str) -> float:
    ds = mdnex.open_dataset(ds_root)
    eps = [ds.episode(e) for e in ds.episode_ids("test")]
    res = run_closed_loop(eps, load_model(spec), load_rules(rules))
    return float(np.mean([r.outcome.success for r in res]))


@pytest.mark.parametrize("probe", ["CanProbe", "InfoProbe", "CameraMetaProbe"])
def test_probes_cannot_rebuild_the_expert(can_world, probe):
    spec = f"{Path(__file__)}:{probe}"
    expert = _sr(can_world, "expert", "v2")
    blind = _sr(can_world, "constant-velocity", "v2")   # holds its first speed, wheel straight
    v2 = _sr(can_world, spec, "v2")
    assert expert == 1.0 and blind <= 0.6
    assert v2 <= blind + 1e-9, (probe, v2, blind)      # the field carries nothing a blind policy lacks
    if probe == "CanProbe":   # v1 handed over the logged CAN, i.e. the expert's own controls
        assert _sr(can_world, spec, "v1") >= 0.85


# --- the expert is a ceiling on every source ---------------------------------------------------------

def _keyframes_only(root: Path) -> None:
    """Drop the sweeps of a nuScenes dataroot: sample_data rows and files (2 Hz camera, as a blob without sweeps)."""
    import json
    import shutil

    for table in (root).glob("v1.0-*/sample_data.json"):
        rows = [r for r in json.loads(table.read_text()) if r.get("is_key_frame", True)]
        chains: dict = {}
        for r in rows:
            chains.setdefault(r["calibrated_sensor_token"], []).append(r)
        for chain in chains.values():
            chain.sort(key=lambda r: r["timestamp"])
            for i, r in enumerate(chain):
                r["prev"] = chain[i - 1]["token"] if i else ""
                r["next"] = chain[i + 1]["token"] if i + 1 < len(chain) else ""
        table.write_text(json.dumps(rows))
    shutil.rmtree(root / "sweeps", ignore_errors=True)


def test_expert_is_the_ceiling_on_a_2hz_camera_dataroot(tmp_path):
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.converters.nuscenes.minimal import write_dataroot

    data = write_dataroot(tmp_path / "nus", n_scenes=4, duration_s=14.0)
    _keyframes_only(data)
    convert_nuscenes(data, "v1.0-mini", tmp_path / "ds", window_s=8.0, stride_s=2.0)
    ds = mdnex.open_dataset(tmp_path / "ds")
    eps = list(ds)
    has_image = np.concatenate([e.frames(["has_image"])["has_image"].to_numpy(bool) for e in eps])
    assert 0.1 < has_image.mean() < 0.3            # keyframes only: a 2 Hz camera on a 10 Hz grid
    res = run_closed_loop(eps, load_model("expert"), load_rules("v2"))
    outs = [r.outcome for r in res]
    assert all(o.success for o in outs), [(o.episode_id, o.termination) for o in outs if not o.success]
    assert all(o.queries >= o.termination_step for o in outs)        # queried at every step
    v1 = [r.outcome for r in run_closed_loop(eps, load_model("expert"), load_rules("v1"))]
    assert not all(o.success for o in v1)   # v1 held the 10 Hz labels for 0.5 s between images


def test_expert_is_the_ceiling_on_real_logs(realdata, tmp_path):
    from mdnex.converters.scenarionet.importer import convert_scenarionet
    from mdnex.converters.waymo.convert import convert_waymo
    from mdnex.metrics.aggregate import summarize
    from mdnex.metrics.rollout import BatchRollout

    convert_waymo([str(realdata / "waymo" / "womd_scenario_input.tfrecord")], tmp_path / "womd")
    convert_scenarionet(str(realdata / "scenarionet"), tmp_path / "sn")
    eps = list(mdnex.open_dataset(tmp_path / "womd")) + list(mdnex.open_dataset(tmp_path / "sn"))
    rules = load_rules("v2")
    sim = BatchRollout(eps, rules, frozenset({"goal", "ego"}))
    outs = sim.run(lambda s, o: s.expert_actions())
    s = summarize(outs, rules, "real", "expert")
    assert s["sr"] == 1.0 and s["collision_rate"] == 0.0, [(o.episode_id, o.termination) for o in outs]
    assert all(not sc.route_fallback for sc in sim.scenes), [sc.nav_route.reason for sc in sim.scenes]


def test_a_stop_goal_is_reached_by_stopping_there_not_by_driving_through(tmp_path):
    log = _log("creep", False)
    i = np.arange(N, dtype=np.float64)
    log.ego_global[:, 0] = 100.0 + np.minimum(i, GOAL) * 0.04    # creeps 4.3 m to the goal, then waits
    w = DatasetWriter(tmp_path / "ds", command="test-creep")
    w.write_item("creep", assemble_episodes(log))
    w.finalize()
    ep = mdnex.open_dataset(tmp_path / "ds").episode("creep")
    from mdnex.metrics.rollout import BatchRollout

    def drive(speed_mps):
        sim = BatchRollout([ep], load_rules("v2"))
        return sim.run(lambda s, o: Actions(steer_rad=np.zeros(len(o)),
                                            speed_norm=np.full(len(o), speed_mps(s) / 30.0)))[0]

    assert drive(lambda s: 3.0).success is False                          # through the goal at 3 m/s
    assert drive(lambda s: 0.0).success is False                          # never gets there
    creep = drive(lambda s: 2.0 if s.x[0] < 4.0 else 0.0)                # there in 2 s, then waits
    assert creep.success and creep.termination_step == GOAL
    sim = BatchRollout([ep], load_rules("v2"))
    assert sim.run(lambda s, o: s.expert_actions())[0].success
