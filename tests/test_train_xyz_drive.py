"""XYZ-Drive training: loss terms, samples from the reader API, resume-exact runs, the CLI and the plugin."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from mdnex.errors import MdnexError
from mdnex.metrics.rules import load_rules
from mdnex.models.xyz_drive import tiny
from mdnex.train import TrainOptions, train
from mdnex.train import losses as L

FAST = dict(max_steps=4, batch_size=4, split=None, save_every=2, log_every=1, threads=1)


def test_torch_rollout_matches_the_benchmark_bicycle():
    from mdnex.models.xyz_drive.monitor import rollout_ego

    rules = load_rules().rollout
    v0, steer, u = np.array([3.0, 8.0]), np.array([0.2, -0.1]), np.array([0.3, 0.1])
    ref = rollout_ego(v0, steer, u, 2.588, rules)
    got = L.rollout_torch(torch.tensor(v0), torch.tensor(steer), torch.tensor(u), torch.tensor([2.588] * 2),
                          rules, 20).numpy()
    assert np.abs(got[..., :2] - ref[..., :2]).max() < 0.02
    assert np.abs(got[..., 2] - ref[..., 2]).max() < 1e-6


def test_collision_term_penalises_driving_into_an_agent():
    rules = load_rules().rollout
    obstacles = np.zeros((2, 20, 18, 3), np.float32)
    obstacles[..., :2] = 1e3
    obstacles[:, :, 0] = (8.0, 0.0, 1.2)                 # a parked car 8 m ahead
    veh = torch.tensor([[4.084, 1.73, 1.35, 2.588]] * 2)
    ego = torch.tensor([[6.0, 0, 0, 0]] * 2)
    speed = torch.tensor([0.3, 0.0], requires_grad=True)
    cost, hard = L.collision_loss(torch.zeros(2), speed, ego, veh, torch.from_numpy(obstacles), rules)
    assert hard.tolist() == [True, False]
    cost.backward()
    assert speed.grad[0] > 0 and speed.grad[1] == 0          # slowing down lowers the cost
    expert = torch.tensor([[0.0, 0.3], [0.0, 0.0]])          # the expert would collide too: no penalty
    cost2, hard2 = L.collision_loss(torch.zeros(2), speed, ego, veh, torch.from_numpy(obstacles), rules,
                                    expert=expert)
    assert hard2.tolist() == [False, False] and float(cost2.detach()) == 0.0


def test_samples_explanations_and_nan_labels(tmp_path):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from episode_factory import make_episode

    import mdnex
    from mdnex.io.writer import DatasetWriter
    from mdnex.train.data import SampleSpec, build_samples

    w = DatasetWriter(tmp_path / "ds", "test")
    ep = make_episode("ep-0000", n=60)
    ep.tables["explanations"] = pd.DataFrame({"start_frame": [0], "end_frame": [9], "maneuver": ["slow"],
                                              "action": ["the car slows down"],
                                              "justification": ["because a pedestrian crosses"]})
    w.write_item("a", [ep])
    bad = make_episode("ep-0001", n=60, seed=1)
    bad.tables["frames"].loc[5, "wp_x_ego_m"] = np.nan
    w.write_item("b", [bad])
    w.finalize()
    ds = mdnex.open_dataset(tmp_path / "ds")
    s = build_samples(ds, ["ep-0000"], SampleSpec(image_px=64))
    assert len(s) == 60 and s.has_reference[:10].all() and not s.has_reference[10:].any()
    assert s.texts[0] == "the car slows down because a pedestrian crosses"
    assert s.texts[30] == "the car keeps following the lane"
    assert (s.a["next"][:-1] == np.arange(1, 60)).all() and s.a["next"][-1] == -1
    lead = s.a["obstacles"][0, 0, :3]                      # the factory's lead car, 15 frames ahead
    assert lead[1, 0] > 5 and np.all(lead[:, 2] > 0)
    assert (s.a["obstacles"][-1, :, :, 2] == 0).all()       # nothing is known past the log end
    b = s.batch(np.array([0, 1]))
    assert b["camera"].shape == (2, 3, 64, 64) and b["bev"].shape == (2, 13, 256, 256)
    # speed recovery: factor and offset on the ego speed input only, the label kept
    v = s.a["ego"][[0, 1], 0]
    moved = s.batch(np.array([0, 1]), shift=np.array([[0.0, 0.0, 0.5, 2.0], [0.0, 0.0, 1.0, 0.0]]))
    assert np.allclose(moved["ego"][:, 0].numpy(), [0.5 * v[0] + 2.0, v[1]])
    assert torch.equal(moved["action"], b["action"])
    with pytest.raises(MdnexError, match="ep-0001.*frame 5"):
        build_samples(ds, ["ep-0001"], SampleSpec(image_px=64))


def test_training_is_resume_exact_and_writes_curve(tiny_dataset, tmp_path):
    from safetensors.torch import load_file

    opt = TrainOptions(**FAST)
    a = train(tiny_dataset, tiny(), tmp_path / "a.safetensors", opt, log=lambda m: None)
    assert a["steps"] == 4 and np.isfinite(a["final"]["total"]) and len(a["history"]) == 4
    assert (tmp_path / "a.loss.png").stat().st_size > 1000
    assert a["dataset_fingerprint"] and a["config"]["name"] == "tiny"

    class Crash(Exception):
        pass

    def crash(msg):
        if msg.startswith("step 3/"):
            raise Crash

    with pytest.raises(Crash):
        train(tiny_dataset, tiny(), tmp_path / "b", opt, log=crash)
    assert not (tmp_path / "b").exists() and (tmp_path / "b.partial").is_dir()
    logs = []
    train(tiny_dataset, tiny(), tmp_path / "b", opt, log=logs.append)
    assert any("resumed at step 2" in m for m in logs)
    wa, wb = load_file(str(tmp_path / "a.safetensors")), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_cli_errors_are_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mdnex.cli", "train", str(tmp_path / "nope"), "--out",
                        str(tmp_path / "x.safetensors")], capture_output=True, text=True)
    if "No module named mdnex.cli.__main__" in r.stderr:
        r = subprocess.run([sys.executable, "-c", "from mdnex.cli import main; main()", "train",
                            str(tmp_path / "nope"), "--out", str(tmp_path / "x.safetensors")],
                           capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "nope" in r.stderr


def test_plugin_acts_with_explanations(tiny_dataset, tmp_path):
    import mdnex
    from mdnex.models.xyz_drive.plugin import XYZDrivePlugin
    from mdnex.plugin import check_plugin_class
    from mdnex.sim.contract import episode_info
    from mdnex.sim.observation import EGO_FIELDS, GOAL_FIELDS, Observations

    check_plugin_class(XYZDrivePlugin, "xyz-drive")
    train(tiny_dataset, tiny(), tmp_path / "c", TrainOptions(**dict(FAST, max_steps=1)), log=lambda m: None)
    plugin = XYZDrivePlugin.from_checkpoint(tmp_path / "c")
    ds = mdnex.open_dataset(tiny_dataset)
    ep = ds.episode("ep-0000")
    plugin.reset([episode_info(ep, load_rules(), False)])
    fr = ep.frames()
    jp = ep.camera_jpeg([0, 1])
    obs = Observations(episode_ids=("ep-0000", "ep-0000"), frame_index=np.array([0, 1], np.int32),
                       pose=np.zeros((2, 3)), camera_jpeg=(jp[0], None), bev=ep.bev([0, 1]),
                       goal=fr[list(GOAL_FIELDS)].to_numpy(np.float32)[:2],
                       ego=fr[["speed_mps", "accel_mps2", "yaw_rate_radps", "steer_rad"]].to_numpy(np.float32)[:2])
    assert len(EGO_FIELDS) == 4
    act = plugin.act(obs)
    assert act.steer_rad.shape == (2,) and np.all(np.abs(act.steer_rad) <= 0.6)
    assert np.all((act.speed_norm >= 0) & (act.speed_norm <= 1)) and len(act.explanation) == 2
    assert all(isinstance(t, str) for t in act.explanation)
    with pytest.raises(MdnexError):
        XYZDrivePlugin(checkpoint=str(tmp_path / "missing.safetensors"))


def test_recovery_samples_shift_pose_and_correct_steering(tmp_path):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    import shapely
    from episode_factory import make_episode

    import mdnex
    from mdnex.io.writer import DatasetWriter
    from mdnex.raster.region import build_region
    from mdnex.train.augment import load_geometry, perturb

    ep = make_episode("ep-0000", n=80)
    fr = ep.tables["frames"]
    mp = ep.tables["map"].copy()
    mp["geometry"] = shapely.from_wkb(mp["geometry_wkb"].to_numpy())
    x, y = fr["x_m"].to_numpy(), fr["y_m"].to_numpy()
    region = build_region(mp, (x.min() - 30, y.min() - 30, x.max() + 30, y.max() + 30),
                          route_xy=np.c_[x, y])
    ep.region = region.to_arrays()
    w = DatasetWriter(tmp_path / "ds", "test")
    w.write_item("a", [ep])
    w.finalize()
    e = mdnex.open_dataset(tmp_path / "ds").episode("ep-0000")
    frames = e.frames()
    g = load_geometry(e, frames)
    f = 20
    v, expert = float(frames["speed_mps"][f]), float(frames["steer_rad"][f])
    words, goal, steer = perturb(g, f, 0.0, 0.0, v, expert, 0.6)
    assert steer == pytest.approx(expert)
    assert np.allclose(goal, frames.loc[f, ["wp_x_ego_m", "wp_y_ego_m", "wp_east_m", "wp_north_m",
                                            "wp_rel_yaw_rad"]].to_numpy(float), atol=1e-4)
    assert np.array_equal(words, region.crop_words(x[f], y[f], float(frames["yaw_rad"][f])))
    _, goal_l, steer_l = perturb(g, f, 1.0, 0.0, v, expert, 0.6)     # 1 m left of the path
    assert goal_l[1] == pytest.approx(goal[1] - 1.0, abs=1e-3) and steer_l < expert - 0.02
    _, _, steer_r = perturb(g, f, 0.0, -0.1, v, expert, 0.6)         # heading 0.1 rad to the right
    assert steer_r > expert + 0.02


def test_evaluate_refuses_a_checkpoint_on_its_training_episodes(tiny_dataset, tmp_path):
    from click.testing import CliRunner

    from mdnex.cli import main

    train(tiny_dataset, tiny(), tmp_path / "c", TrainOptions(**dict(FAST, max_steps=1)), log=lambda m: None)
    side = __import__("json").loads((tmp_path / "c" / "model.json").read_text())
    assert side["train_episode_ids"] == ["ep-0000", "ep-0001"] and side["train_log_ids"] == ["log-0", "log-1"]
    argv = ["evaluate", str(tiny_dataset), "--model", "xyz-drive", "--checkpoint", str(tmp_path / "c"),
            "--split", "all", "--limit", "1", "--mode", "open-loop", "-q"]
    r = CliRunner().invoke(main, argv + ["--out", str(tmp_path / "refused")])
    assert r.exit_code != 0 and "was trained on 1 of the 1 episodes" in r.output, r.output
    assert "--allow-train-overlap" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(main, argv + ["--allow-train-overlap", "--json", "--out", str(tmp_path / "allowed")])
    assert r.exit_code == 0, r.output
    assert __import__("json").loads(r.output)["train_overlap_episodes"] == 1


def test_explain_every_repeats_the_text_and_keeps_the_actions(tiny_dataset):
    import mdnex
    from mdnex.models.xyz_drive.plugin import XYZDrivePlugin
    from mdnex.sim.contract import episode_info
    from mdnex.sim.observation import GOAL_FIELDS, Observations

    ds = mdnex.open_dataset(tiny_dataset)
    ep = ds.episode("ep-0000")
    fr = ep.frames()

    def query(plugin, f):
        return plugin.act(Observations(
            episode_ids=("ep-0000",), frame_index=np.array([f], np.int32), pose=np.zeros((1, 3)),
            camera_jpeg=(ep.camera_jpeg([f])[f],), bev=ep.bev([f]),
            goal=fr[list(GOAL_FIELDS)].to_numpy(np.float32)[f:f + 1],
            ego=fr[["speed_mps", "accel_mps2", "yaw_rate_radps", "steer_rad"]].to_numpy(np.float32)[f:f + 1]))

    runs, calls = {}, []
    for k in (1, 3):
        plugin = XYZDrivePlugin(explain_every=k, monitor=False)
        plugin.reset([episode_info(ep, load_rules(), False)])
        if k == 3:  # number each generated text, so a repeated one is told apart from a new one
            real = plugin.model.generate

            def numbered(batch, real=real):
                _, texts = real(batch)
                calls.append(len(texts))
                return _, [f"text {len(calls)}"] * len(texts)

            plugin.model.generate = numbered
        runs[k] = [query(plugin, f) for f in (0, 10, 20, 30, 40)]
    every, third = runs[1], runs[3]
    assert [a.explanation[0] for a in third] == ["text 1"] * 3 + ["text 2"] * 2 and calls == [1, 1]
    for a, b in zip(every, third):
        assert np.allclose(a.steer_rad, b.steer_rad, atol=1e-6) and np.allclose(a.speed_norm, b.speed_norm, atol=1e-6)
    with pytest.raises(MdnexError, match="explain_every"):
        XYZDrivePlugin(explain_every=0)
