"""DAgger (mdnex.train.dagger): on-policy samples are the states the student visits, labelled by the
teacher at those states; same seed, same samples; the ``mdnex train --dagger-rounds`` CLI runs end to end.

The scenario is the ``pdm-planner`` tests' parked car: the logged driver swerves around a car parked
in the lane, while the navigation route (what the closed loop gives) runs straight into it, so a
policy in closed loop leaves the logged path and the teacher's labels there are not the log's."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from test_pdm_planner import _write, parked_log, red_log

import mdnex
from mdnex.eval.loop import run_closed_loop
from mdnex.metrics.rules import load_rules
from mdnex.models.xyz_drive import DEFAULT_CHECKPOINT
from mdnex.plugin import load_model
from mdnex.sim.contract import episode_info, restrict
from mdnex.sim.observation import Actions
from mdnex.train.dagger import DaggerOptions, concat_samples, rollout_samples
from mdnex.train.data import SampleSpec, build_samples

SPEC = SampleSpec(image_px=28)   # the tiny config's camera size


@pytest.fixture(scope="module")
def dagger_ds(tmp_path_factory):
    """``parked`` in the train split, ``red`` in val (DAgger must never roll it out)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("dagger") / "ds"
    _write(root, dataclasses.replace(parked_log(), split="train"), dataclasses.replace(red_log(), split="val"))
    return root


@pytest.fixture(scope="module")
def student_run(dagger_ds):
    ds = mdnex.open_dataset(dagger_ds)
    opt = DaggerOptions(goal_ramp_margin_m=None)                       # every query recorded
    return ds, rollout_samples(ds, ["parked"], DEFAULT_CHECKPOINT, SPEC, opt, log=lambda m: None)


def _teacher_replay(ep, student_actions: dict[int, tuple[float, float]], rules):
    """A fresh teacher queried along a trajectory driven by ``student_actions`` (frame -> action)."""
    from mdnex.metrics.rollout import BatchRollout
    from mdnex.synth.render import EpisodeRenderer

    teacher = load_model("pdm-planner")
    sim = BatchRollout([ep], rules, teacher.inputs, camera_renderer=EpisodeRenderer)
    teacher.plugin.reset([episode_info(ep, rules, False, sim.scenes[0].nav_route)])
    out = {}
    while not sim.done:
        rows = sim.query_rows()
        if not len(rows):
            sim.step(None, rows)
            continue
        obs = restrict(sim.observations(rows), teacher.inputs)
        a = teacher.plugin.act(obs)
        out[sim.t] = (float(a.steer_rad[0]), float(a.speed_norm[0]))
        s, u = student_actions[sim.t]
        sim.step(Actions(np.array([s]), np.array([u])), rows)
    return out


def test_samples_are_student_states_labelled_by_the_teacher(student_run):
    ds, s = student_run
    rules = load_rules()
    ep = ds.episode("parked")
    a = s.a
    q = len(s)
    assert q > 10 and a["on_policy"].all() and a["executed"].all()       # beta 0: the student drove
    assert a["camera"].shape == (q, 3, 28, 28) and a["camera"].dtype == np.uint8
    assert a["bev_words"].shape == (q, 256, 256) and a["bev_words"].dtype == np.uint16
    assert a["goal"].shape == (q, 5) and a["ego"].shape == (q, 4) and a["action"].shape == (q, 2)
    assert a["obstacles"].shape == (q, 20, 18, 3)
    # the visited states are those of the student's own closed loop (explanations off, monitor on)
    ref = run_closed_loop([ep], load_model("xyz-drive", explain=False), rules)[0].steps.set_index("frame_index")
    f = a["frame_index"]
    assert len(ref) == q and (np.sort(f) == f).all()
    assert np.abs(ref.loc[f, ["x_m", "y_m", "yaw_rad"]].to_numpy() - a["pose"]).max() < 1e-9
    assert np.abs(ref.loc[f, ["steer_rad", "speed_norm"]].to_numpy() - a["student_action"]).max() < 1e-6
    assert np.abs(ref.loc[f, "speed_mps"].to_numpy() - a["ego"][:, 0]).max() < 1e-4
    # the labels are what a teacher says at exactly those states
    student = {int(k): (float(r.steer_rad), float(r.speed_norm)) for k, r in ref.iterrows()}
    teacher = _teacher_replay(ep, student, rules)
    want = np.array([teacher[int(k)] for k in f])
    assert np.abs(want - a["action"]).max() < 1e-6
    assert np.abs(a["action"] - a["student_action"]).max() > 0.01     # not the student's own actions
    # off the logged path the teacher's label is not the logged expert's
    fr = ep.frames()
    off = np.hypot(*(a["pose"][:, :2] - fr.loc[f, ["x_m", "y_m"]].to_numpy()).T) > 1.0
    logged = fr.loc[f, ["steer_rad", "speed_norm"]].to_numpy()
    assert off.sum() >= 3
    assert (np.abs(a["action"] - logged)[off].max(axis=1) > 0.02).all()
    # the collision term sees the parked car in the simulated ego frame
    x, y, yaw = a["pose"].T
    dx, dy = 40.0 - x, 0.0 - y                                          # the car, parked 40 m ahead of the start
    car = np.stack([np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy], axis=1)
    middle = a["obstacles"][:, 0, 1, :2]                                # its middle disc, 0.1 s ahead
    assert np.abs(middle - car).max() < 1e-3


def test_same_seed_same_samples_and_no_goal_ramp(student_run):
    ds, every = student_run
    s = rollout_samples(ds, ["parked"], DEFAULT_CHECKPOINT, SPEC, DaggerOptions(), log=lambda m: None)
    again = rollout_samples(ds, ["parked"], DEFAULT_CHECKPOINT, SPEC, DaggerOptions(), log=lambda m: None)
    assert s.texts == again.texts
    for k, v in s.a.items():
        assert np.array_equal(v, again.a[k]), k
    # the default leaves out the states within the teacher's braking distance of the goal (+ 5 m)
    rules = load_rules()
    from mdnex.metrics.rollout import BatchRollout

    ck = BatchRollout([ds.episode("parked")], rules).checker
    goal_x = float(ck.goal_station[0])                                  # straight route from x = 0
    v = every.a["ego"][:, 0].astype(np.float64)
    ramp = goal_x - every.a["pose"][:, 0] < v ** 2 / (2 * 2.5) + 5.0
    assert 0 < ramp.sum() < len(every)
    assert np.array_equal(s.a["frame_index"], every.a["frame_index"][~ramp])
    assert np.array_equal(s.a["action"], every.a["action"][~ramp])


def test_beta_one_drives_with_the_teacher_and_stops_where_the_log_swerved(dagger_ds):
    ds = mdnex.open_dataset(dagger_ds)
    rules = load_rules()
    s = rollout_samples(ds, ["parked"], DEFAULT_CHECKPOINT, SPEC, DaggerOptions(beta=1.0, query_stride=2),
                        log=lambda m: None)
    a = s.a
    assert not a["executed"].any()
    ref = run_closed_loop([ds.episode("parked")], load_model("pdm-planner"), rules)[0].steps.set_index("frame_index")
    f = a["frame_index"]
    assert (np.diff(f) == 2).all()                                       # every 2nd query of a 10 Hz episode
    assert np.abs(ref.loc[f, ["x_m", "y_m", "yaw_rad"]].to_numpy() - a["pose"]).max() < 1e-9
    assert np.abs(ref.loc[f, ["steer_rad", "speed_norm"]].to_numpy() - a["action"]).max() < 1e-6
    fr = ds.episode("parked").frames()
    late = f >= 60                                                       # the log has passed the car at 8 m/s
    assert late.any()
    assert (a["action"][late, 1] * rules.rollout.v_max_mps < 1.5).all()
    assert (fr.loc[f[late], "speed_norm"].to_numpy() * rules.rollout.v_max_mps > 7.5).all()
    assert (np.abs(a["pose"][late, 1]) < 0.1).all() and (fr.loc[f[late], "y_m"].to_numpy() > 1.0).any()


def test_aggregation_and_no_recovery_shift_on_policy(student_run, dagger_ds):
    from mdnex.models.xyz_drive import build_model, tiny
    from mdnex.train.loop import TrainOptions, compute_losses

    ds, s = student_run
    logged = build_samples(ds, ["parked"], SPEC)
    agg = concat_samples([logged, s])
    n = len(logged)
    assert len(agg) == n + len(s) and not agg.a["on_policy"][:n].any() and agg.a["on_policy"][n:].all()
    nxt = agg.a["next"][n:]
    assert np.array_equal(nxt[nxt >= 0], s.a["next"][s.a["next"] >= 0] + n)
    assert agg.episode_ids == ["parked", "parked@dagger1"] and agg.geometry[1] is None
    assert np.array_equal(agg.a["action"][n:], s.a["action"])
    seen = []
    real = agg.batch
    agg.batch = lambda idx, shift=None, **kw: (seen.append((idx, shift)), real(idx, shift=shift, **kw))[1]
    model = build_model(tiny())
    opt = TrainOptions(recovery_share=1.0, speed_recovery_share=1.0)
    idx = np.array([0, 1, n, n + 1])
    compute_losses(model, agg, idx, 4, np.zeros(4, bool), load_rules().rollout, np.random.default_rng(0), opt)
    shift = seen[0][1]
    assert np.any(shift[:2, :2] != 0) and np.all(shift[:2, 2] != 1)     # logged: shifted
    assert np.array_equal(shift[2:], np.tile([0.0, 0.0, 1.0, 0.0], (2, 1)))  # on-policy: as visited


def test_cli_dagger_round_end_to_end(dagger_ds, tmp_path):
    from mdnex.cli import main

    out = tmp_path / "dg.safetensors"
    args = ["train", str(dagger_ds), "--config", "tiny", "--max-steps", "3", "--batch-size", "4",
            "--save-every", "2", "--dagger-rounds", "1", "--dagger-query-stride", "2", "--out", str(out)]
    r = CliRunner().invoke(main, args + ["--init-checkpoint", str(DEFAULT_CHECKPOINT)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["steps"] == 3 and side["init_checkpoint"] == str(DEFAULT_CHECKPOINT)
    assert side["train_episode_ids"] == ["parked"]                       # val's "red" never used
    dg = side["dagger"]
    assert dg["rounds"] == 1 and dg["options"]["query_stride"] == 2 and dg["options"]["teacher"] == "pdm-planner"
    (rnd,) = dg["round_log"]
    assert rnd["episodes"] == 1 and rnd["samples"] > 5 and (tmp_path / rnd["samples_file"]).exists()
    assert side["samples"] == side["logged_samples"] + rnd["samples"]
    # without --init-checkpoint, round 0 trains by behaviour cloning first
    out2 = tmp_path / "bc" / "dg.safetensors"
    args2 = [a if a != str(out) else str(out2) for a in args]
    r = CliRunner().invoke(main, args2, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "bc" / "dg.round0.safetensors").exists()
    side2 = json.loads(out2.with_suffix(".json").read_text())
    assert side2["dagger"]["round_log"][0]["policy"].endswith("dg.round0.safetensors")
    assert side2["init_checkpoint"].endswith("dg.round0.safetensors")
