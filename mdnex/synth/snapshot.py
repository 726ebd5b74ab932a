"""World state of a simulated scene at an arbitrary time (between the 10 Hz steps).

Used by both writers for ego poses, annotations/labels and camera frames, so every product of
one scene sees the same world at the same instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.constants import DT_S
from mdnex.geometry.se2 import wrap_angle
from mdnex.synth.traffic import SceneSim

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
    yaw = np.interp(t_s, hi["t"], hi["yaw_u"])
    yaw = wrap_angle(yaw)
    v = np.interp(t_s, hi["t"], hi["v"])
    return x, y, yaw, v


_ARRAYS: dict = {}


def _arrays(sim: SceneSim) -> dict:
    """Tracks stacked as (N, T) arrays, cached per simulation."""
    key = id(sim)
    hit = _ARRAYS.get(key)
    if hit is not None and hit["sim"] is sim:
        return hit
    tr = sim.tracks
    a = {"sim": sim,
         "x": np.array([t.x for t in tr]).reshape(len(tr), -1), "y": np.array([t.y for t in tr]).reshape(len(tr), -1),
         "yaw": np.array([t.yaw for t in tr]).reshape(len(tr), -1),
         "v": np.array([t.speed for t in tr]).reshape(len(tr), -1),
         "valid": np.array([t.valid for t in tr]).reshape(len(tr), -1),
         "size": np.array([(t.length_m, t.width_m, t.height_m) for t in tr]).reshape(-1, 3),
         "ids": np.array([t.id for t in tr], int), "kinds": np.array([t.kind for t in tr], dtype=object),
         "parked": np.array([t.parked for t in tr], bool)}
    if len(_ARRAYS) > 8:
        _ARRAYS.clear()
    _ARRAYS[key] = a
    return a


def snapshot(sim: SceneSim, t_s: float) -> Snapshot:
    """Valid agents at time t_s, linearly interpolated (yaw along the shortest arc)."""
    a = _arrays(sim)
    n = a["x"].shape[1] if len(a["ids"]) else 0
    if n == 0:
        return Snapshot(t_s=float(t_s), boxes=np.zeros((0, 7)), speed=np.zeros(0), velocity=np.zeros((0, 2)),
                        ids=np.zeros(0, int), kinds=(), parked=np.zeros(0, bool))
    f = t_s / DT_S
    i0 = int(np.clip(np.floor(f), 0, max(n - 2, 0)))
    w = float(np.clip(f - i0, 0.0, 1.0))
    i1 = min(i0 + 1, n - 1)
    ok = a["valid"][:, i0] & a["valid"][:, i1]
    x0, x1 = a["x"][ok, i0], a["x"][ok, i1]
    y0, y1 = a["y"][ok, i0], a["y"][ok, i1]
    dyaw = wrap_angle(a["yaw"][ok, i1] - a["yaw"][ok, i0])
    boxes = np.column_stack([x0 + w * (x1 - x0), y0 + w * (y1 - y0), np.zeros(ok.sum()),
                             a["yaw"][ok, i0] + w * dyaw, a["size"][ok]])
    v = a["v"][ok, i0] + w * (a["v"][ok, i1] - a["v"][ok, i0])
    vel = np.column_stack([(x1 - x0) / DT_S, (y1 - y0) / DT_S])
    return Snapshot(t_s=float(t_s), boxes=boxes, speed=v, velocity=vel, ids=a["ids"][ok],
                    kinds=tuple(a["kinds"][ok]), parked=a["parked"][ok])


def signals_at(sim: SceneSim, t_s: float) -> dict:
    """{(junction, approach): colour code 0 red / 1 yellow / 2 green} at the nearest 10 Hz step."""
    k = int(np.clip(round(t_s / DT_S), 0, len(sim.signal_state) - 1))
    st = sim.signal_state[k]
    return {(j, a): int(st[j, a]) for j in range(st.shape[0]) for a in range(st.shape[1]) if st[j, a] >= 0}


def render_frame(renderer, sim: SceneSim, t_s: float, snap: Snapshot | None = None) -> np.ndarray:
    """BGR camera image of the scene at t_s from the ego's camera (the renderer's buffer, reused next call)."""
    snap = snap or snapshot(sim, t_s)
    x, y, yaw, _ = ego_pose(sim, t_s)
    colors = PALETTE[snap.ids % len(PALETTE)] if len(snap.ids) else None
    # the renderer's own buffer: the frame is valid until the next call (callers encode it at once)
    return renderer.render((float(x), float(y), float(yaw)), snap.boxes, list(snap.kinds), signals_at(sim, t_s),
                           colors, out=renderer.frame_buffer())
