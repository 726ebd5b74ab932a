"""On-policy data aggregation (DAgger, Ross et al. 2011) for XYZ-Drive.

Behaviour cloning only shows the model the logged states, never the consequences of its own
actions. Each DAgger round rolls the current XYZ-Drive policy (the *student*) out in the
closed-loop simulator (:class:`~mdnex.metrics.rollout.BatchRollout`, rules as ``mdnex evaluate``,
log-replay agents) on training episodes, asks the *teacher* (default ``pdm-planner``, the
rule-based perception-given planner) for its action on the same simulated state, and keeps
the student's observations labelled with the teacher's action as new training samples.
Those are aggregated with the logged samples (and every earlier round's), and the policy is
fine-tuned on the union from its current weights.

Per query of a rollout:

- the simulator builds the observations of every input the student or the teacher declares;
  each plugin gets its own view, :func:`mdnex.sim.contract.restrict` with its ``inputs``;
- student action ``a_s`` = the XYZ-Drive plugin's (safety monitor on, as evaluated; explanations
  off: they do not change the action), teacher action ``a_t`` = the teacher plugin's;
- the simulator is stepped with ``a_t`` with probability ``beta`` and with ``a_s`` otherwise
  (:attr:`DaggerOptions.beta`; the draw is seeded by seed, round, episode id and frame, so it
  does not depend on how episodes are batched). ``beta = 0`` (default) is pure on-policy DAgger;
- every ``query_stride``-th query of an episode becomes a sample (except in the teacher's braking
  ramp to the goal, :attr:`DaggerOptions.goal_ramp_margin_m`): the student's observations
  (camera decoded like the plugin decodes it, uint8 (3, S, S); BEV (13, 256, 256) {0, 1} at the
  simulated pose; goal ``GOAL_FIELDS`` [m, m, m, m, rad]; ego ``EGO_FIELDS`` [m/s, m/s^2, rad/s,
  rad]), label ``(steer_rad [rad], speed_norm [0, 1])`` = the teacher's action, explanation target
  = the teacher's rationale, and for the collision term the logged agents' future discs in the
  *simulated* ego frame (:func:`mdnex.train.data._agent_discs`).

On-policy samples carry ``on_policy = True``: the training loop never shifts them (recovery
shifts and speed-input scaling would move the state away from the one the label was given for).
Same seed, checkpoint, dataset and options give the same samples (tested).
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

import mdnex
from mdnex.errors import MdnexError
from mdnex.format.bev import pack_layers
from mdnex.io.atomic import AtomicFile
from mdnex.io.fingerprint import file_sha256
from mdnex.io.torch_dataset import XYZ_MAX_REDUCTION, decode_camera
from mdnex.metrics.explain import AUTO_RATIONALE
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.rules import load_rules
from mdnex.plugin import load_model
from mdnex.sim.contract import episode_info, expert_labels, restrict
from mdnex.sim.observation import Actions
from mdnex.synth.render import EpisodeRenderer
from mdnex.train.data import PAIR_MAX_GAP, SampleSet, SampleSpec, _agent_discs, build_samples, select_episodes
from mdnex.train.loop import layout, sample_spec, train

TEACHER = "pdm-planner"
"""Default teacher: the rule-based planner reading the tracked agents and the signal states."""
GOAL_RAMP_DECEL_MPS2 = 2.5
"""The default teacher's braking to rest at the goal [m/s^2] (``pdm_planner.GOAL_DECEL_MPS2``)."""


@dataclass(frozen=True)
class DaggerOptions:
    """One DAgger run: ``rounds`` rounds, each rolling out ``episodes`` training episodes (None = all;
    a seeded choice per round), recording every ``query_stride``-th query, stepping with the teacher's
    action with probability ``beta``; ``batch_size`` episodes are simulated together."""

    rounds: int = 1
    episodes: int | None = None
    query_stride: int = 1
    beta: float = 0.0
    teacher: str = TEACHER
    batch_size: int = 16
    goal_ramp_margin_m: float | None = 5.0
    """States whose remaining route distance [m] is below v^2 / (2 GOAL_RAMP_DECEL_MPS2) + this are not
    recorded: there the teacher brakes to rest at the goal, which the rules do not ask for (an episode
    ends on entering the goal band) and the logged driver does not do, and on stop goals (routes of a
    few metres) it stands still with an arbitrary wheel angle; None records them too. Chosen on the
    val split (docs/training.md)."""

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.query_stride < 1 or self.batch_size < 1:
            raise ValueError("DaggerOptions: rounds, query_stride and batch_size must be >= 1")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError("DaggerOptions.episodes must be >= 1")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError("DaggerOptions.beta must be within [0, 1]")
        if self.goal_ramp_margin_m is not None and self.goal_ramp_margin_m < 0:
            raise ValueError("DaggerOptions.goal_ramp_margin_m must be >= 0 (or None)")


def pick_episodes(ids: list[str], k: int | None, seed: int, round_index: int) -> list[str]:
    """The training episodes rolled out in round ``round_index``: all (sorted) when ``k`` is None or
    covers them, else a seeded choice of ``k`` (another one per round)."""
    ids = sorted(ids)
    if k is None or k >= len(ids):
        return ids
    rng = np.random.default_rng([seed, round_index, 0xDA66])
    return sorted(rng.choice(ids, size=k, replace=False).tolist())


def _uniform(seed: int, round_index: int, episode_id: str, frame: int) -> float:
    return float(np.random.default_rng([seed, round_index, zlib.crc32(episode_id.encode()), frame]).random())


def concat_samples(sets: list[SampleSet]) -> SampleSet:
    """One SampleSet of several (same spec): next-frame links and episode indices are re-based; the
    arrays every set has are kept, plus an ``on_policy`` flag (False where a set has none) when any set
    has one."""
    sets = [s for s in sets if s is not None and len(s)]
    if not sets:
        raise MdnexError("training samples", "no samples to concatenate")
    flag = any("on_policy" in s.a for s in sets)
    common = set.intersection(*(set(s.a) for s in sets)) | ({"on_policy"} if flag else set())
    arrays: dict[str, list[np.ndarray]] = {}
    texts, has, eps, geoms = [], [], [], []
    base = 0
    for s in sets:
        a = {k: v for k, v in s.a.items() if k in common}
        if flag and "on_policy" not in a:
            a["on_policy"] = np.zeros(len(s), bool)
        a["next"] = np.where(a["next"] >= 0, a["next"] + base, -1)
        a["episode"] = a["episode"] + len(eps)
        for k, v in a.items():
            arrays.setdefault(k, []).append(v)
        texts += list(s.texts)
        has.append(s.has_reference)
        eps += list(s.episode_ids)
        geoms += list(s.geometry)
        base += len(s)
    merged = {k: np.concatenate(v) for k, v in arrays.items()}
    return SampleSet(merged, texts, np.concatenate(has), eps, sets[0].spec, geoms)


def _camera_uint8(jpeg: bytes | None, px: int) -> np.ndarray:
    """(3, px, px) uint8 as the plugin decodes the JPEG (black where none or undecodable)."""
    if jpeg is None:
        return np.zeros((3, px, px), np.uint8)
    try:
        return np.round(decode_camera(jpeg, px, XYZ_MAX_REDUCTION) * 255).astype(np.uint8)
    except cv2.error:
        return np.zeros((3, px, px), np.uint8)


class _EpisodeRecord:
    """The recorded queries of one rolled-out episode."""

    def __init__(self):
        self.frames: list[int] = []
        self.pose: list[np.ndarray] = []
        self.camera: list[np.ndarray] = []
        self.words: list[np.ndarray] = []
        self.goal: list[np.ndarray] = []
        self.ego: list[np.ndarray] = []
        self.action: list[np.ndarray] = []
        self.student: list[np.ndarray] = []
        self.texts: list[str] = []
        self.n_queries = 0


def _act(model, obs, who: str) -> Actions:
    try:
        return model.plugin.act(obs)
    except MdnexError:
        raise
    except Exception as e:
        raise MdnexError(f"{who} {model.name}", f"act() failed: {type(e).__name__}: {e}") from e


def rollout_samples(ds, episode_ids: list[str], student_checkpoint: str | Path, spec: SampleSpec,
                    options: DaggerOptions = DaggerOptions(), seed: int = 0, round_index: int = 1,
                    rules=None, threads: int | None = 1, log: Callable[[str], None] = print) -> SampleSet:
    """Roll the XYZ-Drive checkpoint ``student_checkpoint`` out on ``episode_ids`` of ``ds`` and return the
    visited states labelled by the teacher (see the module docstring). ``rules``: default the current
    rules (``load_rules()``). Returns a :class:`SampleSet` whose ``on_policy`` flag is True, with
    ``student_action`` (Q, 2) [rad, 0..1] the action the student chose there, ``executed`` (Q,) bool
    whether the student's (True) or the teacher's action was applied and ``pose`` (Q, 3) the simulated
    rear-axle x, y [m] and yaw [rad] in the episode frame."""
    rules = rules or load_rules()
    ro = rules.rollout
    student = load_model("xyz-drive", str(student_checkpoint), explain=False, monitor=True, threads=threads)
    teacher = load_model(options.teacher)
    inputs = student.inputs | teacher.inputs
    px = spec.image_px
    records: dict[str, _EpisodeRecord] = {}
    executed: dict[str, list[bool]] = {}
    t0 = time.time()
    for start in range(0, len(episode_ids), options.batch_size):
        chunk = episode_ids[start:start + options.batch_size]
        eps = [ds.episode(e) for e in chunk]
        sim = BatchRollout(eps, rules, inputs, camera_renderer=EpisodeRenderer)
        labels = {ep.episode_id: expert_labels(ep) for ep in eps}
        for m in (student, teacher):
            m.plugin.reset([episode_info(ep, rules, m.privileged, sc.nav_route, labels[ep.episode_id])
                            for ep, sc in zip(eps, sim.scenes)])
        for e in chunk:
            records[e] = _EpisodeRecord()
            executed[e] = []
        while not sim.done:
            rows = sim.query_rows()
            if len(rows) == 0:
                sim.step(None, rows)
                continue
            full = sim.observations(rows)
            so, to = restrict(full, student.inputs), restrict(full, teacher.inputs)
            a_s, a_t = _act(student, so, "student"), _act(teacher, to, "teacher")
            steer = np.asarray(a_s.steer_rad, np.float64).copy()
            speed = np.asarray(a_s.speed_norm, np.float64).copy()
            for r, i in enumerate(rows):
                eid = sim.episode_ids[i]
                rec = records[eid]
                frame = int(full.frame_index[r])
                use_teacher = options.beta > 0 and _uniform(seed, round_index, eid, frame) < options.beta
                if use_teacher:
                    steer[r], speed[r] = a_t.steer_rad[r], a_t.speed_norm[r]
                ck = sim.checker
                ramp = (options.goal_ramp_margin_m is not None
                        and ck.goal_station[i] - ck.station[i]
                        < sim.v[i] ** 2 / (2.0 * GOAL_RAMP_DECEL_MPS2) + options.goal_ramp_margin_m)
                if rec.n_queries % options.query_stride == 0 and not ramp:
                    rec.frames.append(frame)
                    rec.pose.append(np.array([sim.x[i], sim.y[i], sim.yaw[i]], np.float64))
                    cam = so.camera_jpeg[r] if so.camera_jpeg is not None else None
                    rec.camera.append(_camera_uint8(cam, px))
                    rec.words.append(pack_layers(np.asarray(so.bev[r], np.uint8)))
                    rec.goal.append(np.nan_to_num(np.asarray(so.goal[r], np.float32)))
                    rec.ego.append(np.nan_to_num(np.asarray(so.ego[r], np.float32)))
                    rec.action.append(np.array([np.clip(a_t.steer_rad[r], -ro.max_steer_rad, ro.max_steer_rad),
                                                np.clip(a_t.speed_norm[r], 0.0, 1.0)], np.float32))
                    rec.student.append(np.array([a_s.steer_rad[r], a_s.speed_norm[r]], np.float32))
                    why = a_t.explanation[r] if a_t.explanation else None
                    rec.texts.append(str(why).strip().rstrip(".").lower() if why else "")
                    executed[eid].append(not use_teacher)
                rec.n_queries += 1
            sim.step(Actions(steer_rad=steer, speed_norm=speed), rows)
        done = start + len(chunk)
        n = sum(len(records[e].frames) for e in episode_ids[:done])
        log(f"dagger round {round_index}: {done}/{len(episode_ids)} episodes rolled out, {n} samples "
            f"({time.time() - t0:.0f} s)")
    return _to_samples(ds, episode_ids, records, executed, spec, round_index)


def _to_samples(ds, episode_ids, records, executed, spec: SampleSpec, round_index: int) -> SampleSet:
    chunks, texts, eps = [], [], []
    base = 0
    for eid in episode_ids:
        rec = records[eid]
        q = len(rec.frames)
        if q == 0:
            continue
        ep = ds.episode(eid)
        fr = ep.frames(["frame_index", "x_m", "y_m", "yaw_rad"]).reset_index(drop=True)
        frame_idx = np.asarray(rec.frames, np.int64)
        inside = frame_idx < len(fr)
        frame_idx, keep = frame_idx[inside], np.nonzero(inside)[0]
        if not len(keep):
            continue
        q = len(keep)
        # the ego at each recorded frame is where the simulation had it: agent discs in that frame
        sim_fr = fr.copy()
        pose = np.stack(rec.pose)[keep]
        sim_fr.loc[frame_idx, ["x_m", "y_m", "yaw_rad"]] = pose
        v = ep.vehicle
        nxt = np.full(q, -1, np.int64)
        nxt[:-1] = np.where(np.diff(frame_idx) <= PAIR_MAX_GAP, np.arange(1, q) + base, -1)
        chunks.append({
            "action": np.stack(rec.action)[keep], "goal": np.stack(rec.goal)[keep], "ego": np.stack(rec.ego)[keep],
            "frame_index": frame_idx.astype(np.int32), "camera": np.stack(rec.camera)[keep],
            "bev_words": np.stack(rec.words)[keep],
            "obstacles": _agent_discs(ep.agents(), sim_fr, frame_idx, spec.horizon_steps),
            "vehicle": np.tile(np.array([[v.length_m, v.width_m, v.rear_axle_to_center_m, v.wheelbase_m]],
                                        np.float32), (q, 1)),
            "next": nxt, "episode": np.full(q, len(eps), np.int32), "on_policy": np.ones(q, bool),
            "student_action": np.stack(rec.student)[keep], "executed": np.asarray(executed[eid], bool)[keep],
            "pose": pose.astype(np.float64),
        })
        texts += [rec.texts[k] or AUTO_RATIONALE["follow"] for k in keep]
        eps.append(f"{eid}@dagger{round_index}")
        base += q
    if not chunks:
        raise MdnexError(getattr(ds, "root", "dataset"), f"DAgger round {round_index} recorded no samples")
    merged = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    return SampleSet(merged, texts, np.zeros(base, bool), eps, spec, [None] * len(eps))


# --- persistence: a round's samples are kept beside the checkpoint, so a rerun reuses them -------------

SAMPLE_KEYS = ("action", "goal", "ego", "frame_index", "camera", "bev_words", "obstacles", "vehicle", "next",
               "episode", "on_policy", "student_action", "executed", "pose")


def save_samples(path: Path, samples: SampleSet, meta: dict) -> None:
    """``path`` (.npz, compressed, written atomically) with every array, the texts, the episode
    tags and ``meta``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # the temp name keeps the .npz suffix, else numpy appends one
    with AtomicFile(path, path.with_name(path.name + ".tmp.npz")) as tmp:
        np.savez_compressed(tmp, **{k: samples.a[k] for k in SAMPLE_KEYS},
                            texts=np.array(samples.texts, dtype=object).astype(str),
                            episode_tags=np.array(samples.episode_ids, dtype=str), meta=np.array(json.dumps(meta)))


def load_samples(path: Path, spec: SampleSpec, meta: dict) -> SampleSet | None:
    """The samples saved at ``path`` when they were made with exactly ``meta``; None otherwise."""
    if not path.exists():
        return None
    try:
        z = np.load(path, allow_pickle=False)
        if json.loads(str(z["meta"])) != json.loads(json.dumps(meta)):
            return None
        arrays = {k: z[k] for k in SAMPLE_KEYS}
        tags = z["episode_tags"].tolist()
        return SampleSet(arrays, z["texts"].tolist(), np.zeros(len(arrays["action"]), bool), tags, spec,
                         [None] * len(tags))
    except (OSError, ValueError, KeyError):
        return None


def round_output(out: str | Path, round_index: int, rounds: int) -> Path:
    """Where round ``round_index`` (0 = the behaviour-cloning start) writes its checkpoint: ``out`` for the
    last round, else ``<stem>.round<r>.safetensors`` beside a file ``out`` / ``<out>.round<r>`` for a folder."""
    out = Path(out)
    if round_index == rounds:
        return out
    if out.suffix == ".safetensors":
        return out.with_name(f"{out.stem}.round{round_index}.safetensors")
    return out.with_name(f"{out.name}.round{round_index}")


def samples_path(out: str | Path, round_index: int) -> Path:
    out = Path(out)
    stem = out.stem if out.suffix == ".safetensors" else out.name
    return out.with_name(f"{stem}.dagger{round_index}.npz")


def train_dagger(dataset_path, config, out, options, dagger: DaggerOptions, init_checkpoint=None,
                 resume: bool = True, command: str = "", log: Callable[[str], None] = print) -> dict:
    """DAgger: (round 0, without ``init_checkpoint``) behaviour cloning as :func:`mdnex.train.train`,
    then ``dagger.rounds`` rounds of roll-out + aggregation + fine-tuning from the previous round's weights
    (``options`` sets each fine-tuning run: steps, learning rate, ...). Round checkpoints and samples
    sit beside ``out`` (:func:`round_output`, :func:`samples_path`); the last round writes ``out``.
    Returns the last sidecar, whose ``dagger`` key records the rounds."""
    if options.threads:
        torch.set_num_threads(options.threads)
    all_rules = load_rules()
    ds = mdnex.open_dataset(dataset_path)
    ids = select_episodes(ds, options.split, config.train_fraction, config.seed)
    spec = sample_spec(config, options, all_rules)
    t0 = time.time()
    logged = build_samples(ds, ids, spec)
    log(f"{len(logged)} samples from {len(ids)} episodes ({time.time() - t0:.1f} s)")
    record = {"rounds": dagger.rounds, "options": asdict(dagger), "init_checkpoint": None, "round_log": []}
    if init_checkpoint is None:
        r0 = round_output(out, 0, dagger.rounds)
        log(f"dagger round 0: behaviour cloning -> {r0}")
        train(dataset_path, config, r0, options, resume=resume, command=command, log=log, samples=logged)
        policy = layout(r0)[0]
    else:
        policy = Path(init_checkpoint)
        if policy.is_dir():
            policy = policy / "model.safetensors"
        if not policy.is_file():
            raise MdnexError(policy, "checkpoint not found")
        record["init_checkpoint"] = str(policy)
        record["init_checkpoint_sha256"] = file_sha256(policy)
    rounds: list[SampleSet] = []
    side: dict = {}
    for r in range(1, dagger.rounds + 1):
        chosen = pick_episodes(ids, dagger.episodes, config.seed, r)
        assert set(chosen) <= set(ids)   # only the episodes the run trains on (the lineage stays true)
        meta = {"dataset_fingerprint": ds.fingerprint, "policy_sha256": file_sha256(policy), "round": r,
                "seed": config.seed, "episodes": chosen, "options": asdict(dagger), "image_px": spec.image_px,
                "horizon_steps": spec.horizon_steps}
        sp = samples_path(out, r)
        t1 = time.time()
        got = load_samples(sp, spec, meta) if resume else None
        if got is None:
            got = rollout_samples(ds, chosen, policy, spec, dagger, seed=config.seed, round_index=r,
                                  rules=all_rules, threads=options.threads, log=log)
            save_samples(sp, got, meta)
            log(f"dagger round {r}: {len(got)} on-policy samples from {len(chosen)} episodes "
                f"({time.time() - t1:.0f} s) -> {sp}")
        else:
            log(f"dagger round {r}: reusing {len(got)} on-policy samples of {sp}")
        rollout_s = time.time() - t1
        rounds.append(got)
        agg = concat_samples(rounds)
        diff = np.abs(got.a["action"] - got.a["student_action"])
        record["round_log"].append({
            "round": r, "policy": str(policy), "policy_sha256": meta["policy_sha256"], "episodes": len(chosen),
            "episode_ids_sha256": hashlib.sha256("\n".join(chosen).encode()).hexdigest(),
            "samples": len(got), "samples_file": sp.name, "rollout_s": round(rollout_s, 1),
            "student_teacher_mean_abs_diff": {"steer_rad": float(diff[:, 0].mean()),
                                              "speed_norm": float(diff[:, 1].mean())},
            "teacher_stops_share": float((got.a["action"][:, 1] < 0.05).mean())})
        out_r = round_output(out, r, dagger.rounds)
        log(f"dagger round {r}: fine-tuning {policy} on {len(logged)} logged + {len(agg)} on-policy samples "
            f"-> {out_r}")
        side = train(dataset_path, config, out_r, options, resume=resume, command=command, log=log,
                     samples=logged, extra_samples=agg, init_checkpoint=policy, extra_meta={"dagger": record})
        policy = layout(out_r)[0]
    return side
