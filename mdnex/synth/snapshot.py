"""World state of a simulated scene at an arbitrary time (between the 10 Hz steps).

Used by both writers for ego poses, annotations/labels and camera frames, so every product of
one scene sees the same world at the same instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.synth.traffic import DT_S, SceneSim

PALETTE = np.array([(160, 60, 40), (40, 40, 170), (200, 200, 205), (30, 30, 30), (60, 120, 60), (150, 150, 150),
                    (20, 90, 180), (110, 40, 110), (210, 210, 210), (60, 60, 90)], float)
"""BGR body colours of vehicles, chosen per agent id."""


@dataclass(frozen=True)
class Snapshot:
    """Agents at one time: boxes (N, 7) = cx, cy, z0, yaw, length, width, height; speed (N,) [m/s];
    velocity (N, 2) [m/s, map frame]; ids (N,); kinds; parked (N,) bool."""

    t_s: float
    boxes: np.ndarray
    speed: np.ndarray
    velocity: np.ndarray
    ids: np.ndarray
    kinds: tuple
    parked: np.ndarray


def ego_pose(sim: SceneSim, t_s) -> tuple:
    """Rear-axle (x, y, yaw) [m, rad] and speed [m/s] at scene time(s) t_s."""
    hi = sim.ego.hi
    x = np.interp(t_s, hi["t"], hi["x"])
    y = np.interp(t_s, hi["t"], hi["y"])
    yaw = np.interp(t_s, hi["t"], np.unwrap(hi["yaw"]))
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    v = np.interp(t_s, hi["t"], hi["v"])
    return x, y, yaw, v


def snapshot(sim: SceneSim, t_s: float) -> Snapshot:
    """Valid agents at time t_s, linearly interpolated (yaw along the shortest arc)."""
    n = len(sim.tracks[0].x) if sim.tracks else 0
    f = t_s / DT_S
    i0 = int(np.clip(np.floor(f), 0, max(n - 2, 0)))
    w = float(np.clip(f - i0, 0.0, 1.0))
    i1 = min(i0 + 1, n - 1)
    rows, spd, vel, ids, kinds, parked = [], [], [], [], [], []
    for tr in sim.tracks:
        if not (tr.valid[i0] and tr.valid[i1]):
            continue
        dyaw = (tr.yaw[i1] - tr.yaw[i0] + np.pi) % (2 * np.pi) - np.pi
        yaw = tr.yaw[i0] + w * dyaw
        x = tr.x[i0] + w * (tr.x[i1] - tr.x[i0])
        y = tr.y[i0] + w * (tr.y[i1] - tr.y[i0])
        v = tr.speed[i0] + w * (tr.speed[i1] - tr.speed[i0])
        rows.append((x, y, 0.0, yaw, tr.length_m, tr.width_m, tr.height_m))
        spd.append(v)
        vel.append(((tr.x[i1] - tr.x[i0]) / DT_S, (tr.y[i1] - tr.y[i0]) / DT_S))
        ids.append(tr.id)
        kinds.append(tr.kind)
        parked.append(tr.parked)
    return Snapshot(t_s=float(t_s), boxes=np.array(rows).reshape(-1, 7), speed=np.array(spd),
                    velocity=np.array(vel).reshape(-1, 2), ids=np.array(ids, int), kinds=tuple(kinds),
                    parked=np.array(parked, bool))


def signals_at(sim: SceneSim, t_s: float) -> dict:
    """{(junction, approach): colour code 0 red / 1 yellow / 2 green} at the nearest 10 Hz step."""
    k = int(np.clip(round(t_s / DT_S), 0, len(sim.signal_state) - 1))
    st = sim.signal_state[k]
    return {(j, a): int(st[j, a]) for j in range(st.shape[0]) for a in range(st.shape[1]) if st[j, a] >= 0}


def render_frame(renderer, sim: SceneSim, t_s: float, snap: Snapshot | None = None) -> np.ndarray:
    """BGR camera image of the scene at t_s from the ego's camera."""
    snap = snap or snapshot(sim, t_s)
    x, y, yaw, _ = ego_pose(sim, t_s)
    colors = PALETTE[snap.ids % len(PALETTE)] if len(snap.ids) else None
    return renderer.render((float(x), float(y), float(yaw)), snap.boxes, list(snap.kinds), signals_at(sim, t_s),
                           colors)
