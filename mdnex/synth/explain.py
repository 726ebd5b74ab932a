"""BDD-X-style explanations: what the ego does per manoeuvre segment, and why.

The simulator records, per 10 Hz step, what limited the ego's speed (``free``, ``curve``,
``lead``, ``red``, ``yellow``, ``crosswalk``, ``lane_change_wait``); the ego path knows its turn
connectors and lane-change intervals. Each step gets one manoeuvre label, consecutive equal
labels merge into segments, and segments shorter than ``MIN_SEGMENT_S`` join a neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.constants import DT_S
from mdnex.synth.traffic import EgoTrack
from mdnex.synth.world import Town

MANEUVERS = ("stop", "slow", "accelerate", "cruise", "turn_left", "turn_right",
             "lane_change_left", "lane_change_right", "yield", "wait")
MIN_SEGMENT_S = 1.0
STOPPED_MPS = 0.3
ACCEL_MPS2 = 0.4
DECEL_MPS2 = -0.5


@dataclass(frozen=True)
class Explanation:
    """One annotated segment; times are offsets from the scene start [s]."""

    start_s: float
    end_s: float
    maneuver: str
    action: str
    justification: str

    def __post_init__(self) -> None:
        if self.maneuver not in MANEUVERS:
            raise ValueError(f"unknown manoeuvre {self.maneuver!r}")
        if not self.end_s > self.start_s:
            raise ValueError("explanation segment must have positive length")


def _lead_word(kind: str) -> str:
    return {"pedestrian": "pedestrian", "bicycle": "cyclist", "truck": "truck", "bus": "bus"}.get(kind, "car")


def step_labels(town: Town, ego: EgoTrack) -> tuple[list[str], list[str]]:
    """(manoeuvre, cause) per 10 Hz step of the scene window."""
    n = len(ego.s)
    turn = np.array([""] * n, dtype=object)
    for lid, a, b in ego.path.lanes:
        t = town.lanes[lid].turn
        if t in ("left", "right"):
            turn[(ego.s >= a - 2.0) & (ego.s <= b + 2.0)] = t
    change = np.array([""] * n, dtype=object)
    for a, b, side in ego.path.changes:
        change[(ego.s >= a) & (ego.s <= b)] = side
    labels, causes = [], []
    for k in range(n):
        r = ego.reason[k] if k < len(ego.reason) else "free"
        kind = ego.reason_kind[k] if k < len(ego.reason_kind) else ""
        v, a = ego.v[k], ego.a[k]
        if change[k]:
            lab = "lane_change_" + change[k]
        elif turn[k] and v > STOPPED_MPS:
            lab = "turn_" + turn[k]
        elif v < STOPPED_MPS:
            lab = "wait"
        elif a < DECEL_MPS2:
            if r == "crosswalk" or (r == "lead" and kind == "pedestrian"):
                lab = "yield"
            elif r in ("red", "yellow", "stop_sign", "yield") or ego.v[min(k + 15, n - 1)] < STOPPED_MPS:
                lab = "stop"
            else:
                lab = "slow"
        elif a > ACCEL_MPS2:
            lab = "accelerate"
        else:
            lab = "cruise"
        labels.append(lab)
        causes.append(r if r != "lead" else "lead:" + kind)
    return labels, causes


def _segments(labels: list[str]) -> list[list]:
    segs = []
    for k, lab in enumerate(labels):
        if segs and segs[-1][0] == lab:
            segs[-1][2] = k + 1
        else:
            segs.append([lab, k, k + 1])
    min_steps = int(round(MIN_SEGMENT_S / DT_S))
    changed = True
    while changed and len(segs) > 1:
        changed = False
        for i, (lab, a, b) in enumerate(segs):
            if b - a < min_steps and not lab.startswith(("turn", "lane_change")):
                j = i - 1 if i > 0 else i + 1
                segs[j][1] = min(segs[j][1], a)
                segs[j][2] = max(segs[j][2], b)
                del segs[i]
                changed = True
                break
        merged = []
        for s in segs:
            if merged and merged[-1][0] == s[0]:
                merged[-1][2] = s[2]
            else:
                merged.append(s)
        segs = merged
    return segs


def _text(lab: str, causes: list[str], prev: str | None, next_turn: str | None,
          prev_main: str = "") -> tuple[str, str]:
    main = max(sorted(set(causes)), key=causes.count)
    what = main.split(":")[1] if main.startswith("lead:") else ""
    who = _lead_word(what)
    if lab == "stop":
        if "red" in causes:
            return "the car slows to a stop", "because the traffic light ahead is red"
        if "yellow" in causes:
            return "the car slows to a stop", "because the light ahead turned yellow"
        if "crosswalk" in causes:
            return "the car slows to a stop", "because pedestrians are crossing ahead"
        if "stop_sign" in causes:
            return "the car slows to a stop", "because there is a stop sign at the intersection ahead"
        if "yield" in causes:
            return "the car slows to a stop", "because it must let oncoming traffic pass before turning left"
        return "the car slows to a stop", f"because the {who} ahead is stopping"
    if lab == "wait":
        if main == "red":
            return "the car is stopped", "because the traffic light is red"
        if main == "crosswalk":
            return "the car is stopped", "because pedestrians are crossing in front of it"
        if main == "stop_sign":
            return "the car is stopped", "because it waits its turn at the stop sign"
        if main == "yield":
            return "the car waits", "because oncoming traffic has the right of way for its left turn"
        if main == "lane_change_wait":
            return "the car waits", "because the adjacent lane is occupied and it needs to change lanes"
        return "the car is stopped", f"because the {who} in front of it is stopped"
    if lab == "yield":
        return "the car slows down", "because a pedestrian is crossing the road ahead"
    if lab == "slow":
        if main == "curve":
            return "the car slows down", "because the road bends ahead"
        if main in ("red", "yellow"):
            return "the car slows down", "because the light ahead is not green"
        return "the car slows down", f"because the {who} ahead is slower"
    if lab == "accelerate":
        if prev == "wait" and prev_main == "stop_sign":
            return "the car pulls away", "because it is its turn to cross the intersection"
        if prev in ("wait", "stop") and "red" in causes or prev == "wait" and main == "free":
            return "the car accelerates", "because the light turned green and the way is clear"
        if prev in ("wait", "stop"):
            return "the car starts moving", "because the traffic ahead is moving again"
        if main == "lead:" + what and what:
            return "the car accelerates", f"because the {who} ahead is speeding up"
        return "the car accelerates", "because the road ahead is clear"
    if lab == "cruise":
        if main.startswith("lead"):
            return "the car drives at a steady speed", f"because it is following the {who} ahead"
        return "the car drives at a steady speed", "because the road ahead is clear"
    if lab in ("turn_left", "turn_right"):
        side = lab.split("_")[1]
        return f"the car turns {side}", f"because its route continues to the {side} at the intersection"
    side = lab.split("_")[-1]
    if next_turn == side:
        return f"the car changes to the {side} lane", f"because it has to turn {side} at the next intersection"
    return f"the car changes to the {side} lane", "because that lane leads where it is going"


def explain(town: Town, ego: EgoTrack) -> list[Explanation]:
    """Explanations of the ego over the scene window, covering it without gaps."""
    labels, causes = step_labels(town, ego)
    segs = _segments(labels)
    turns_after = []
    for lid, a, _ in ego.path.lanes:
        t = town.lanes[lid].turn
        if t in ("left", "right"):
            turns_after.append((a, t))
    n = len(labels)
    # a segment [a, b) of steps spans [a, b] * dt; the last ends at the last step (n - 1)
    while len(segs) > 1 and segs[-1][1] >= n - 1:
        segs[-2][2] = segs[-1][2]
        del segs[-1]
    out = []
    prev, prev_main = None, ""
    for lab, a, b in segs:
        nt = next((t for s0, t in turns_after if s0 >= ego.s[min(b, n - 1)]), None)
        action, why = _text(lab, causes[a:b], prev, nt, prev_main)
        prev_main = max(sorted(set(causes[a:b])), key=causes[a:b].count)
        end = min(b, n - 1)
        if end <= a:
            continue
        out.append(Explanation(start_s=round(a * DT_S, 3), end_s=round(end * DT_S, 3), maneuver=lab,
                               action=action, justification=why))
        prev = lab
    return out


def scene_tags(town: Town, ego: EgoTrack, explanations: list[Explanation]) -> list[str]:
    """Manoeuvre tags of a scene, e.g. ['turn left', 'stop at red light', 'lane change']."""
    tags = []
    mans = {e.maneuver for e in explanations}
    if "turn_left" in mans:
        tags.append("turn left")
    if "turn_right" in mans:
        tags.append("turn right")
    if mans & {"lane_change_left", "lane_change_right"}:
        tags.append("lane change")
    if "red" in ego.reason:
        tags.append("stop at red light")
    if "stop_sign" in ego.reason:
        tags.append("stop sign")
    if "crosswalk" in ego.reason:
        tags.append("yield to pedestrians")
    if "yield" in ego.reason:
        tags.append("unprotected left turn")
    if any(r == "lead" for r in ego.reason):
        tags.append("following traffic")
    if not tags:
        tags.append("cruise")
    return tags
