"""Explanation scores of a run: stated-vs-executed consistency and text overlap with references.

For every query step with an explanation, the manoeuvre it states (stop, slow, turn
left/right, accelerate, follow) is compared with what the vehicle then did over the next
2 s: the simulated trajectory in closed loop, the logged one in open loop. Where the
dataset has reference explanations (``explanations`` table: frame ranges with action and
justification), BLEU-4, ROUGE-L and CIDEr-lite against the references covering the step's
frame. The scoring functions are those of :mod:`mdnex.metrics.explain`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mdnex.eval.config import EvalMode
from mdnex.metrics.explain import consistency, executed_maneuvers, overlap_scores, stated_maneuver


def _references(ep) -> list[tuple[int, int, str]]:
    ex = ep.explanations()
    out = []
    for r in ex.itertuples(index=False):
        text = " ".join(t for t in (r.action, r.justification) if isinstance(t, str) and t)
        if text:
            out.append((int(r.start_frame), int(r.end_frame), text))
    return out


def explanation_scores(results: Sequence, ds, rules, mode: str) -> dict:
    """Consistency and overlap over all explained query steps of the run (``{}`` when none)."""
    stated, executed, hyps, refs = [], [], [], []
    dt = rules.rollout.dt_s
    for r in results:
        if not len(r.steps) or not r.steps["explanation"].notna().any():
            continue
        steps = r.steps[r.steps["explanation"].notna()]
        if mode == EvalMode.CLOSED_LOOP:
            traj = np.asarray(getattr(r.outcome, "trajectory", np.zeros((0, 4))), float)
            speed, yaw = traj[:, 3], traj[:, 2]
        else:
            fr = ds.episode(r.episode_id).frames(["speed_mps", "yaw_rad"])
            speed, yaw = fr["speed_mps"].to_numpy(float), fr["yaw_rad"].to_numpy(float)
        if len(speed) == 0:
            continue
        done = executed_maneuvers(speed, yaw, dt)
        fi = np.clip(steps["frame_index"].to_numpy(int), 0, len(done) - 1)
        texts = steps["explanation"].tolist()
        stated += [stated_maneuver(t) for t in texts]
        executed += list(done[fi])
        ref = _references(ds.episode(r.episode_id))
        hyps += texts
        refs += [[t for a, b, t in ref if a <= f <= b] for f in steps["frame_index"].to_numpy(int)]
    if not stated:
        return {}
    out = {"steps": len(stated), **{f"consistency_{k}" if k != "consistency" else k: v
                                    for k, v in consistency(stated, executed).items() if k != "n"}}
    out.update(overlap_scores(hyps, refs))
    return out
