"""Closed-loop camera of synthetic episodes: the front camera re-rendered at the simulated state.

One small ``mdnex synth`` world (one 6 s nuScenes scene, one 6 s Waymo perception segment),
converted. A frame rendered at the logged pose with the logged agents matches the logged frame;
it is not bit-identical for nuScenes because (1) each 10 Hz frame takes the nearest 12 Hz image,
up to ~40 ms away from the frame time at which the pose is rendered, (2) the logged agents are
2 Hz annotations interpolated to 10 Hz (and only those within 55 m are annotated), (3) the pose
is the 50 Hz CAN pose resampled, and (4) the re-encoded JPEG of a slightly different image
differs again. Rendering at the image's own time (pose and agents interpolated) leaves only
(2)-(4). Waymo segments have a 10 Hz camera at the pose time (offset only by the converter's
50 ms frame stamp), so their rendered frames match exactly.
"""

from __future__ import annotations

import json
import shutil
import textwrap
import warnings

import cv2
import numpy as np
import pandas as pd
import pytest

import mdnex
from mdnex.io.reader import Episode
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.sim.render import RenderFallbackWarning, has_render_camera, render_reference
from mdnex.synth.render import EpisodeRenderer

PROBE = textwrap.dedent('''
    import numpy as np
    from mdnex.sim.observation import Actions

    class CameraProbe:
        name = "camera-probe"
        description = "Records the camera observations; drives straight at a low speed."
        inputs = frozenset({"camera", "ego"})
        seen = []

        def reset(self, episodes):
            pass

        def act(self, obs):
            for k, eid in enumerate(obs.episode_ids):
                j = obs.camera_jpeg[k]
                CameraProbe.seen.append((eid, int(obs.frame_index[k]), j, float(obs.camera_age_s[k]),
                                         bool(obs.camera_stale[k])))
            n = len(obs)
            return Actions(np.zeros(n), np.full(n, 0.15))
''')


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from mdnex.converters.nuscenes import convert_nuscenes
    from mdnex.converters.waymo.convert import convert_waymo
    from mdnex.synth.run import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("render")
    synthesize(root / "raw", SynthConfig(scenes=1, seed=3, segment_s=6.0, scenario_s=2.0))
    convert_nuscenes(root / "raw" / "nuscenes", "v1.0-synth", root / "nus")
    convert_waymo([str(root / "raw" / "waymo")], root / "waymo")
    return root


def _episode(root, source_dataset: str) -> Episode:
    return next(ep for ep in mdnex.open_dataset(root) if ep.meta["source_dataset"] == source_dataset)


def _dec(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(np.float64)


def _mad(a: bytes, b: bytes) -> float:
    return float(np.abs(_dec(a) - _dec(b)).mean())


def _at(values: np.ndarray, u: float) -> np.ndarray:
    """Per-frame values (N, ..., k) with a yaw at index 2, linear at fractional frame u (extrapolated
    past the ends); yaw along the shortest arc."""
    i = int(np.clip(np.floor(u), 0, len(values) - 2))
    a, b = values[i], values[i + 1]
    out = a + (u - i) * (b - a)
    out[..., 2] = a[..., 2] + (u - i) * ((b[..., 2] - a[..., 2] + np.pi) % (2 * np.pi) - np.pi)
    return out


def test_synth_json_render_block_reaches_the_lineage(world):
    refs = json.loads((world / "raw" / "synth.json").read_text())["render"]
    assert {r["product"] for r in refs.values()} == {"nuscenes", "waymo_segment", "womd"}
    nus, seg = _episode(world / "nus", "v1.0-synth"), _episode(world / "waymo", "waymo-perception")
    womd = _episode(world / "waymo", "womd-scenario")
    for ep in (nus, seg, womd):
        assert render_reference(ep.meta) == refs[ep.meta["source_id"]]
    assert has_render_camera(nus.meta) and has_render_camera(seg.meta) and not has_render_camera(womd.meta)
    assert render_reference(nus.meta)["map_offset_m"] == [0.0, 0.0]
    assert render_reference(seg.meta)["map_offset_m"] == [4000.0, 2500.0]


def test_signal_states_follow_the_simulation(world):
    from mdnex.synth.run import NUSCENES_WHEELBASE_M, T_BASE_US
    from mdnex.synth.scene import generate, scene_specs, town_for
    from mdnex.synth.snapshot import signals_at

    ep = _episode(world / "nus", "v1.0-synth")
    spec = scene_specs("nuscenes", 1, 3, 6.0, T_BASE_US["nuscenes"])[0]
    sim = generate(spec, town_for(spec.location, 3), NUSCENES_WHEELBASE_M).sim
    r = EpisodeRenderer(ep)
    assert render_reference(ep.meta)["scene"] == spec.name
    shown = 0
    for f in range(ep.meta["n_frames"]):
        want = signals_at(sim, r.scene_time_s(f))
        got = r.signals(f)
        assert got and got == {k: want[k] for k in got}, f
        shown += len(set(got.values())) > 1
    assert shown


def test_rendered_frame_at_the_logged_state_matches_the_logged_frame(world):
    ep = _episode(world / "nus", "v1.0-synth")
    r = EpisodeRenderer(ep)
    fr = ep.frames(["frame_index", "x_m", "y_m", "yaw_rad", "image_offset_us"])
    images = ep.camera_jpeg()
    assert len(images) >= 50
    pose = fr[["x_m", "y_m", "yaw_rad"]].to_numpy(np.float64)
    # at the frame's own logged pose and logged agents: close, the image time offset dominates
    frames = sorted(images)[::2]
    at_frame = [_mad(r.jpeg(f, pose[f]), images[f]) for f in frames]
    assert np.mean(at_frame) < 3.0, at_frame
    # at the image's own time (pose and agents interpolated): only interpolation and JPEG remain
    ag = ep.agents(["frame_index", "track_id", "x_m", "y_m", "yaw_rad", "length_m", "width_m"])
    ids = sorted(ag["track_id"].unique())
    cube = np.full((len(fr), len(ids), 5), np.nan)
    cube[ag["frame_index"].to_numpy(), np.searchsorted(ids, ag["track_id"].to_numpy())] = \
        ag[["x_m", "y_m", "yaw_rad", "length_m", "width_m"]].to_numpy(np.float64)
    at_image = []
    for f in frames:
        u = f + fr["image_offset_us"].iloc[f] / 1e5
        boxes = _at(cube, u)
        ok = np.isfinite(boxes).all(1)
        img = r.jpeg(f, _at(pose, u), boxes[ok], [ids[k] for k in np.nonzero(ok)[0]])
        at_image.append(_mad(img, images[f]))
    assert max(at_image) < 1.5 and np.mean(at_image) < 0.8, at_image
    assert np.mean(at_image) <= np.mean(at_frame) + 0.05
    # Waymo: images at the pose time, same chain through the map offset -> identical frames
    seg = _episode(world / "waymo", "waymo-perception")
    rs = EpisodeRenderer(seg)
    sp = seg.frames(["x_m", "y_m", "yaw_rad"]).to_numpy(np.float64)
    simgs = seg.camera_jpeg()
    exact = [_mad(rs.jpeg(f, sp[f]), simgs[f]) for f in sorted(simgs)[::6]]
    assert max(exact) < 0.5, exact
    print(f"mean abs difference [grey levels]: nuScenes at the frame pose {np.mean(at_frame):.2f} "
          f"(max {max(at_frame):.2f}), at the image time {np.mean(at_image):.2f} (max {max(at_image):.2f}); "
          f"Waymo {np.mean(exact):.2f}")


def test_displaced_pose_renders_a_different_view(world):
    for root, name in ((world / "nus", "v1.0-synth"), (world / "waymo", "waymo-perception")):
        ep = _episode(root, name)
        r = EpisodeRenderer(ep)
        fr = ep.frames(["x_m", "y_m", "yaw_rad"]).to_numpy(np.float64)
        images = ep.camera_jpeg()
        for f in sorted(images)[10::20]:
            x, y, yaw = fr[f]
            here = _mad(r.jpeg(f, fr[f]), images[f])
            left = _mad(r.jpeg(f, (x - 3.0 * np.sin(yaw), y + 3.0 * np.cos(yaw), yaw)), images[f])
            assert left > 6.0 and left > 4 * here, (name, f, here, left)


def test_closed_loop_records_the_camera_source(world, tmp_path):
    from episode_factory import write_dataset

    from mdnex.eval import EvalConfig, evaluate
    from mdnex.plugin import resolve_model_class

    plugin = tmp_path / "probe.py"
    plugin.write_text(PROBE)
    spec = f"{plugin}:CameraProbe"
    probe = resolve_model_class(spec)
    real = write_dataset(tmp_path / "real", n_episodes=1, n_frames=40)
    for ds, want in ((world / "nus", "rendered"), (real, "logged")):
        probe.seen.clear()
        with warnings.catch_warnings():
            warnings.simplefilter("error", RenderFallbackWarning)   # neither case falls back
            # in-process: the probe keeps what it saw on its class, which a sandbox child would not share
            s = evaluate(ds, spec, tmp_path / f"out-{want}", EvalConfig(split=None, quiet=True, sandbox=False))
        assert s["camera_source"] == {"logged": int(want == "logged"), "rendered": int(want == "rendered")}
        table = pd.read_parquet(tmp_path / f"out-{want}" / "episodes.parquet")
        assert table["camera_source"].tolist() == [want]
        eid = table["episode_id"].iloc[0]
        record = json.loads((tmp_path / f"out-{want}" / "episodes" / f"{eid}.json").read_text())
        assert record["summary"]["camera_source"] == want
        assert probe.seen
        if want == "rendered":
            assert all(age == 0.0 and not stale and _dec(j).shape == (900, 1600, 3)
                       for _, _, j, age, stale in probe.seen)
            # the ego leaves its logged path: late frames show what the logged images do not
            ep = mdnex.open_dataset(ds).episode(eid)
            last = probe.seen[-1]
            assert _mad(last[2], ep.camera_jpeg()[last[1]]) > 1.0
        else:
            assert all(j == probe.seen[0][2] for _, _, j, _, _ in probe.seen)


def test_reactive_agents_are_drawn_where_the_simulation_has_them(world, monkeypatch):
    ep = _episode(world / "nus", "v1.0-synth")
    sim = BatchRollout([ep], load_rules(), frozenset({"camera"}), agents="reactive",
                       camera_renderer=EpisodeRenderer)
    got = []
    orig = EpisodeRenderer.jpeg

    def spy(self, frame_index, pose, boxes=None, track_ids=None):
        got.append((frame_index, np.array(boxes), list(track_ids)))
        return orig(self, frame_index, pose, boxes, track_ids)

    monkeypatch.setattr(EpisodeRenderer, "jpeg", spy)
    for _ in range(12):
        rows = sim.query_rows()
        obs = sim.observations(rows)
        assert obs.camera_age_s[0] == 0.0 and not obs.camera_stale[0]
        sim.step(sim.expert_actions(rows), rows)
    assert sim.camera_source == ["rendered"] and len(got) == 12
    t, boxes, ids = got[-1]
    sc = sim.scenes[0]
    idx = [sc.agent_ids.index(i) for i in ids]
    np.testing.assert_allclose(boxes, sim.checker.boxes[0, t, idx])
    assert sim.reactive.reactive.any()


@pytest.mark.parametrize("broken", ["missing", "bad_location", "bad_fields"])
def test_broken_render_reference_falls_back_once(world, tmp_path, broken):
    src = _episode(world / "nus", "v1.0-synth")
    root = tmp_path / "ds"
    shutil.copytree(world / "nus", root)
    lineage = json.loads(src.meta["lineage_json"])
    if broken == "missing":
        lineage.pop("render")
    elif broken == "bad_location":
        lineage["render"]["location"] = "atlantis"
    else:
        lineage["render"] = {"product": "nuscenes"}
    ep = Episode(root, dict(src.meta, lineage_json=json.dumps(lineage)))
    sim = BatchRollout([ep], load_rules(), frozenset({"camera"}), camera_renderer=EpisodeRenderer)
    logged = ep.camera_jpeg()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(5):
            rows = sim.query_rows()
            obs = sim.observations(rows)
            assert obs.camera_jpeg[0] == logged[max(f for f in logged if f <= sim.t)]
            sim.step(sim.expert_actions(rows), rows)
    mine = [w for w in caught if issubclass(w.category, RenderFallbackWarning)]
    assert len(mine) == 1 and ep.episode_id in str(mine[0].message), [str(w.message) for w in caught]
    assert sim.camera_source == ["logged"]
