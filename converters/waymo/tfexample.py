"""WOMD tf.Example ("tf_example" fixed-size format) <-> :class:`WaymoLog` / Scenario.

Read: 128 agent slots x (10 past + 1 current + 80 future) states, 20,000 roadgraph samples
grouped into polylines by ``roadgraph_samples/id``, 16 traffic-light slots per step.
Padding (``valid`` = 0, id -1) is dropped. The fixed-size format has no lane topology or
speed limits, and complex maps may be truncated by the source converter.

Write: :func:`scenario_to_example` builds the same format from a Scenario (SDC and
tracks_to_predict first, polylines resampled every 1 m in the source priority order), used
to produce test inputs from real Scenarios.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import shapely

from mdnex.converters.waymo import mapping as M
from mdnex.converters.waymo.log import AGENT_VALUES, SNAP_US, WaymoLog, agents_frame, sdc_ego_track
from mdnex.errors import MdnexError
from mdnex.io import waymo_protos as wp

STEPS = (("past", 10), ("current", 1), ("future", 80))
N_AGENTS, N_ROADGRAPH, N_TL = 128, 20_000, 16
_STATE_KEYS = {"x_m": "x", "y_m": "y", "z_m": "z", "yaw_rad": "bbox_yaw", "length_m": "length",
               "width_m": "width", "height_m": "height", "vx_mps": "velocity_x", "vy_mps": "velocity_y"}
# Roadgraph type id -> (kind, subtype index into the mapping tables)
LANE_IDS, LINE_IDS, EDGE_IDS = range(0, 4), range(5, 14), range(14, 17)
STOP_SIGN, CROSSWALK, SPEED_BUMP, DRIVEWAY = 17, 18, 19, 20


def parse_example(payload: bytes, where: str):
    try:
        return wp.Example.FromString(payload)
    except Exception as e:  # protobuf DecodeError and friends
        raise MdnexError(where, f"not a valid tf.Example proto ({type(e).__name__})") from None


class _Features:
    """Typed access to an Example's feature map, with one-line errors for missing keys."""

    def __init__(self, example, where: str):
        self.f = example.features.feature
        self.where = where

    def has(self, key: str) -> bool:
        return key in self.f

    def get(self, key: str, dtype=np.float64, shape: tuple | None = None) -> np.ndarray:
        if key not in self.f:
            raise MdnexError(self.where, f"tf.Example lacks the feature {key!r}")
        feat = self.f[key]
        kind = feat.WhichOneof("kind")
        if kind == "float_list":
            arr = np.asarray(feat.float_list.value, np.float32).astype(dtype)
        elif kind == "int64_list":
            arr = np.asarray(feat.int64_list.value, np.int64).astype(dtype)
        elif kind == "bytes_list":
            return np.asarray(list(feat.bytes_list.value), dtype=object)
        else:
            arr = np.zeros(0, dtype)
        if shape is not None:
            n = int(np.prod([s for s in shape if s != -1]))
            if n == 0 or arr.size % n:
                raise MdnexError(self.where, f"feature {key!r} has {arr.size} values, not a multiple of {n}")
            arr = arr.reshape(shape)
        return arr


def _states(F: _Features, name: str, n_agents: int, dtype=np.float64) -> np.ndarray:
    """(A, T) over past, current, future."""
    parts = [F.get(f"state/{seg}/{name}", dtype, (n_agents, -1)) for seg, _ in STEPS if F.has(f"state/{seg}/{name}")]
    if not parts:
        raise MdnexError(F.where, f"tf.Example lacks state/*/{name}")
    return np.concatenate(parts, axis=1)


def roadgraph_table(xyz: np.ndarray, types: np.ndarray, ids: np.ndarray,
                    valid: np.ndarray) -> tuple[pd.DataFrame, dict]:
    """Map elements from roadgraph samples (source frame), one element per sample id."""
    keep = valid.astype(bool) & (ids >= 0)
    xyz, types, ids = xyz[keep], types[keep], ids[keep]
    rows, report = [], {"by_type": {}, "skipped_degenerate": 0, "samples": int(keep.sum())}
    if not len(ids):
        return pd.DataFrame(rows, columns=M.MAP_COLUMNS), report
    # Samples of one polyline are contiguous and in order; group by id keeping first appearance.
    order = np.argsort(ids, kind="stable")
    uid, start = np.unique(ids[order], return_index=True)
    bounds = list(start) + [len(order)]
    first = [order[s] for s in start]
    for j in np.argsort(first):
        sel = order[bounds[j]:bounds[j + 1]]
        pts, t, fid = xyz[sel], int(types[sel[0]]), int(uid[j])
        base = {"element_id": str(fid), "source_id": str(fid), "speed_limit_mps": np.nan, "lane_type": None,
                "line_type": None, "entry_ids": [], "exit_ids": [], "left_neighbor_ids": [],
                "right_neighbor_ids": [], "attributes_json": json.dumps({"z_mean_m": round(float(pts[:, 2].mean()), 3),
                                                                         "roadgraph_type": t})}
        if t in LANE_IDS or t in LINE_IDS or t in EDGE_IDS:
            kind = "lane" if t in LANE_IDS else "road_line" if t in LINE_IDS else "road_edge"
            if len(pts) < 2:
                report["skipped_degenerate"] += 1
                continue
            geom = shapely.linestrings(pts[:, :2])
            if kind == "lane":
                row = dict(base, layer="lane_centerline", lane_type=M.LANE_TYPES.get(t, "undefined"))
            elif kind == "road_line":
                lt = M.ROAD_LINE_TYPES.get(t - 5, "unknown")
                row = dict(base, layer=M.road_line_layer(lt), line_type=lt)
            else:
                row = dict(base, layer="road_edge", line_type=M.ROAD_EDGE_TYPES.get(t - 14, "unknown"))
        elif t == STOP_SIGN:
            kind, geom = "stop_sign", shapely.points(pts[0, 0], pts[0, 1])
            row = dict(base, layer="stop_sign")
        elif t in (CROSSWALK, SPEED_BUMP, DRIVEWAY):
            kind = {CROSSWALK: "crosswalk", SPEED_BUMP: "speed_bump", DRIVEWAY: "driveway"}[t]
            ring = pts[:, :2]
            if len(ring) > 3 and np.allclose(ring[0], ring[-1]):
                ring = ring[:-1]
            if len(ring) < 3:
                report["skipped_degenerate"] += 1
                continue
            geom = shapely.polygons(ring)
            row = dict(base, layer=kind)
        else:
            report["skipped_degenerate"] += 1
            continue
        report["by_type"][kind] = report["by_type"].get(kind, 0) + 1
        row["geometry"] = geom
        rows.append(row)
    return pd.DataFrame(rows, columns=M.MAP_COLUMNS), report


def _traffic_lights(F: _Features, n_steps: int) -> pd.DataFrame:
    """Signal rows (step, lane id, state, stop point) from the traffic_light_state slots."""
    parts = {k: [] for k in ("state", "valid", "id", "x", "y")}
    for seg, _ in STEPS:
        if not F.has(f"traffic_light_state/{seg}/state"):
            return M.signals_table([])
        for k in parts:
            dtype = np.float64 if k in ("x", "y") else np.int64
            parts[k].append(F.get(f"traffic_light_state/{seg}/{k}", dtype, (-1, N_TL)))
    arr = {k: np.concatenate(v, axis=0)[:n_steps] for k, v in parts.items()}
    step, slot = np.nonzero((arr["valid"] > 0) & (arr["id"] >= 0))
    st = arr["state"][step, slot]
    return pd.DataFrame({"step": step.astype(np.int32), "lane_id": arr["id"][step, slot].astype(str),
                         "state": [M.SIGNAL_STATES.get(int(s), "unknown") for s in st],
                         "source_state": [M.SIGNAL_SOURCE_NAMES.get(int(s), str(int(s))) for s in st],
                         "stop_x_m": arr["x"][step, slot], "stop_y_m": arr["y"][step, slot]})


def _frames_within_snap(grid_us: np.ndarray, ego_t_us: np.ndarray) -> int:
    """Frames to keep: the grid ends at most SNAP_US [us] after the last valid SDC step.

    The shared grid rule runs up to 30 ms past the last step, where agents (snapped within
    SNAP_US) vanish while the ego is extrapolated and signals still match (50 ms); dropping
    that frame gives ego, agents and signals the same end.
    """
    return int(np.searchsorted(grid_us, int(ego_t_us.max()) + SNAP_US, side="right"))


def example_to_log(example, where: str, source_file: str = "") -> WaymoLog:
    """Decode a WOMD tf.Example into a :class:`WaymoLog` (10 Hz grid, source frame)."""
    F = _Features(example, where)
    sid = F.get("scenario/id")[0].decode() if F.has("scenario/id") else "unnamed"
    ids = F.get("state/id")
    A = len(ids)
    if A == 0:
        raise MdnexError(where, f"scenario {sid}: no agent slots")
    types = F.get("state/type")
    is_sdc = F.get("state/is_sdc", np.int64)
    if (is_sdc == 1).sum() != 1:
        raise MdnexError(where, f"scenario {sid}: {(is_sdc == 1).sum()} slots marked is_sdc, expected 1")
    sdc = int(np.argmax(is_sdc == 1))
    valid = _states(F, "valid", A, np.int64) > 0
    values = {k: _states(F, v, A) for k, v in _STATE_KEYS.items()}
    ts = _states(F, "timestamp_micros", A, np.int64)
    T = valid.shape[1]
    # One time base for all slots: per step, the median over valid slots.
    masked = np.where(valid, ts.astype(np.float64), np.nan)
    with np.errstate(all="ignore"):
        t_src = np.nanmedian(masked, axis=0) if valid.any() else np.full(T, np.nan)
    if np.isnan(t_src).any():
        good = ~np.isnan(t_src)
        if good.sum() < 2:
            raise MdnexError(where, f"scenario {sid}: fewer than 2 steps with a valid timestamp")
        t_src = np.interp(np.arange(T), np.nonzero(good)[0], t_src[good])
    t_src = np.round(t_src).astype(np.int64)
    if np.any(np.diff(t_src) <= 0):
        raise MdnexError(where, f"scenario {sid}: timestamps are not increasing")
    vehicle, (grid, ex, ey, ez, eyaw, einterp) = sdc_ego_track(t_src, values, valid, sdc,
                                                                f"{where}: scenario {sid}")
    n = _frames_within_snap(grid, t_src[valid[sdc]])
    grid, ex, ey, ez, eyaw, einterp = grid[:n], ex[:n], ey[:n], ez[:n], eyaw[:n], einterp[:n]
    keep = (np.arange(A) != sdc) & (ids >= 0) & valid.any(axis=1)
    classes = [M.TRACK_CLASSES.get(int(t), ("other", f"TYPE_{int(t)}")) for t in types[keep]]
    agents = agents_frame([str(int(i)) for i in ids[keep]], classes, t_src, grid,
                          {k: v[keep] for k, v in values.items()}, valid[keep])
    xyz = F.get("roadgraph_samples/xyz", np.float64, (-1, 3))
    map_df, report = roadgraph_table(xyz, F.get("roadgraph_samples/type", np.int64),
                                     F.get("roadgraph_samples/id", np.int64),
                                     F.get("roadgraph_samples/valid", np.int64))
    map_df = M.add_lane_polygons(map_df)
    signals = _traffic_lights(F, T)
    if len(signals):
        step_t = t_src[signals["step"].to_numpy()]
        fi = np.clip(np.round((step_t - grid[0]) / 1e5).astype(int), 0, len(grid) - 1)
        signals = signals.assign(frame_index=fi.astype(np.int32))[np.abs(grid[fi] - step_t) <= 50_000]
    else:
        signals = signals.assign(frame_index=np.zeros(0, np.int32))
    tags = ["waymo", "womd"] + (["traffic_lights"] if len(signals) else [])
    return WaymoLog(
        source_dataset="womd-tf-example", source_id=sid, log_id=sid, location="unknown",
        timestamps_us=grid - grid[0], ego_x_m=ex, ego_y_m=ey, ego_z_m=ez, ego_yaw_rad=eyaw,
        ego_interpolated=einterp, vehicle=vehicle, agents=agents, map=map_df, signals=signals,
        tags=tuple(tags), source_files=(source_file,) if source_file else (),
        lineage={"labels": "inverse-rollout-model",
                 "ego_reference": "SDC box centre shifted back 0.3 x box length to the rear axle",
                 "sdc_slot": sdc, "n_slots": A, "n_source_steps": T, "map_features": report,
                 "map_gaps": "no lane topology or speed limits in the fixed-size format; "
                             "lane polygons use the default half width",
                 "source_time_offset_us": int(grid[0])})


# --- writing ------------------------------------------------------------------------------
def _put(ex, key: str, values, kind: str) -> None:
    feat = ex.features.feature[key]
    if kind == "f":
        feat.float_list.value.extend(np.asarray(values, np.float32).ravel().tolist())
    elif kind == "i":
        feat.int64_list.value.extend(np.asarray(values, np.int64).ravel().tolist())
    else:
        feat.bytes_list.value.extend(values)


def _resample_polyline(pts: np.ndarray, spacing_m: float) -> np.ndarray:
    if len(pts) < 2:
        return pts
    seg = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return pts[:1]
    q = np.append(np.arange(0.0, s[-1], spacing_m), s[-1])
    return np.column_stack([np.interp(q, s, pts[:, i]) for i in range(3)])


def _feature_samples(f, spacing_m: float) -> tuple[np.ndarray, int] | None:
    """(points (N, 3), roadgraph type id) of one MapFeature."""
    kind = f.WhichOneof("feature_data")
    pts = lambda rep: np.array([(p.x, p.y, p.z) for p in rep], float).reshape(-1, 3)  # noqa: E731
    if kind == "lane":
        return _resample_polyline(pts(f.lane.polyline), spacing_m), int(f.lane.type)
    if kind == "road_line":
        return _resample_polyline(pts(f.road_line.polyline), spacing_m), 5 + int(f.road_line.type)
    if kind == "road_edge":
        return _resample_polyline(pts(f.road_edge.polyline), spacing_m), 14 + int(f.road_edge.type)
    if kind == "stop_sign":
        p = f.stop_sign.position
        return np.array([[p.x, p.y, p.z]]), STOP_SIGN
    if kind in ("crosswalk", "speed_bump", "driveway"):
        ring = pts(getattr(f, kind).polygon)
        if len(ring):
            ring = np.vstack([ring, ring[:1]])
        tid = {"crosswalk": CROSSWALK, "speed_bump": SPEED_BUMP, "driveway": DRIVEWAY}[kind]
        return _resample_polyline(ring, spacing_m), tid
    return None


_PRIORITY = ("lane", "road_line", "stop_sign", "crosswalk", "speed_bump", "road_edge", "driveway")


def scenario_to_example(scenario, n_agents: int = N_AGENTS, n_roadgraph: int = N_ROADGRAPH,
                        spacing_m: float = 1.0):
    """A WOMD tf.Example of a 91-step Scenario (current step = ``current_time_index``)."""
    T = len(scenario.timestamps_seconds)
    cur = scenario.current_time_index
    past, future = STEPS[0][1], STEPS[2][1]
    if T < cur + 1 + future or cur + 1 < past + 1:
        raise ValueError(f"scenario needs {past} past and {future} future steps around step {cur}, has {T}")
    steps = np.arange(cur - past, cur + 1 + future)
    order = [scenario.sdc_track_index] + [r.track_index for r in scenario.tracks_to_predict]
    order += [i for i in range(len(scenario.tracks)) if i not in order]
    order = order[:n_agents]
    A = n_agents
    vals = {k: np.full((A, len(steps)), -1.0) for k in ("x", "y", "z", "bbox_yaw", "vel_yaw", "velocity_x",
                                                         "velocity_y", "speed", "length", "width", "height")}
    valid = np.zeros((A, len(steps)), np.int64)
    ts = np.full((A, len(steps)), -1, np.int64)
    sid = np.full(A, -1.0)
    stype = np.full(A, -1.0)
    is_sdc = np.zeros(A, np.int64)
    ttp = np.zeros(A, np.int64)
    t_us = np.round(np.asarray(scenario.timestamps_seconds) * 1e6).astype(np.int64)
    for a, ti in enumerate(order):
        tr = scenario.tracks[ti]
        sid[a], stype[a] = tr.id, tr.object_type
        is_sdc[a] = int(ti == scenario.sdc_track_index)
        ttp[a] = int(ti in [r.track_index for r in scenario.tracks_to_predict])
        for j, t in enumerate(steps):
            s = tr.states[t]
            if not s.valid:
                continue
            valid[a, j] = 1
            ts[a, j] = t_us[t]
            for k, v in (("x", s.center_x), ("y", s.center_y), ("z", s.center_z), ("bbox_yaw", s.heading),
                         ("velocity_x", s.velocity_x), ("velocity_y", s.velocity_y), ("length", s.length),
                         ("width", s.width), ("height", s.height)):
                vals[k][a, j] = v
            vals["speed"][a, j] = np.hypot(s.velocity_x, s.velocity_y)
            vals["vel_yaw"][a, j] = np.arctan2(s.velocity_y, s.velocity_x)
    ex = wp.Example()
    _put(ex, "scenario/id", [scenario.scenario_id.encode()], "b")
    _put(ex, "state/id", sid, "f")
    _put(ex, "state/type", stype, "f")
    _put(ex, "state/is_sdc", is_sdc, "i")
    _put(ex, "state/tracks_to_predict", ttp, "i")
    interest = set(scenario.objects_of_interest)
    _put(ex, "state/objects_of_interest", [int(v in interest) for v in sid], "i")
    diff = {r.track_index: r.difficulty for r in scenario.tracks_to_predict}
    _put(ex, "state/difficulty_level", [int(diff.get(ti, 0)) if a < len(order) else 0
                                        for a, ti in enumerate(order + [-1] * (A - len(order)))], "i")
    bounds = {"past": (0, past), "current": (past, past + 1), "future": (past + 1, past + 1 + future)}
    for seg, (a0, a1) in bounds.items():
        for k, arr in vals.items():
            _put(ex, f"state/{seg}/{k}", arr[:, a0:a1], "f")
        _put(ex, f"state/{seg}/valid", valid[:, a0:a1], "i")
        _put(ex, f"state/{seg}/timestamp_micros", ts[:, a0:a1], "i")
    # Roadgraph in the source's priority order, truncated to the fixed size.
    by_kind = {k: [] for k in _PRIORITY}
    for f in scenario.map_features:
        kind = f.WhichOneof("feature_data")
        if kind in by_kind:
            by_kind[kind].append(f)
    xyz, rtype, rid = [], [], []
    for kind in _PRIORITY:
        for f in by_kind[kind]:
            got = _feature_samples(f, spacing_m)
            if got is None or not len(got[0]):
                continue
            xyz.append(got[0])
            rtype.append(np.full(len(got[0]), got[1]))
            rid.append(np.full(len(got[0]), f.id))
    xyz = np.concatenate(xyz)[:n_roadgraph] if xyz else np.zeros((0, 3))
    rtype = np.concatenate(rtype)[:n_roadgraph] if rtype else np.zeros(0, np.int64)
    rid = np.concatenate(rid)[:n_roadgraph] if rid else np.zeros(0, np.int64)
    n = len(xyz)
    pad = n_roadgraph - n
    d = np.zeros_like(xyz)
    if n > 1:
        step = np.diff(xyz, axis=0)
        same = rid[1:] == rid[:-1]
        norm = np.linalg.norm(step, axis=1, keepdims=True)
        d[:-1] = np.where(same[:, None] & (norm > 0), step / np.where(norm > 0, norm, 1), 0)
    _put(ex, "roadgraph_samples/xyz", np.vstack([xyz, np.full((pad, 3), -1.0)]), "f")
    _put(ex, "roadgraph_samples/dir", np.vstack([d, np.full((pad, 3), -1.0)]), "f")
    _put(ex, "roadgraph_samples/type", np.concatenate([rtype, np.full(pad, -1)]), "i")
    _put(ex, "roadgraph_samples/id", np.concatenate([rid, np.full(pad, -1)]), "i")
    _put(ex, "roadgraph_samples/valid", np.concatenate([np.ones(n), np.zeros(pad)]), "i")
    # Traffic lights: up to 16 controlled lanes per step.
    for seg, (a0, a1) in bounds.items():
        st = np.full((a1 - a0, N_TL), -1, np.int64)
        lid = np.full((a1 - a0, N_TL), -1, np.int64)
        okm = np.zeros((a1 - a0, N_TL), np.int64)
        xs = np.full((a1 - a0, N_TL), -1.0)
        ys, zs = xs.copy(), xs.copy()
        for j, t in enumerate(steps[a0:a1]):
            if t >= len(scenario.dynamic_map_states):
                continue
            for s, ls in enumerate(list(scenario.dynamic_map_states[t].lane_states)[:N_TL]):
                st[j, s], lid[j, s], okm[j, s] = ls.state, ls.lane, 1
                xs[j, s], ys[j, s], zs[j, s] = ls.stop_point.x, ls.stop_point.y, ls.stop_point.z
        for k, arr, kind in (("state", st, "i"), ("id", lid, "i"), ("valid", okm, "i"), ("x", xs, "f"),
                             ("y", ys, "f"), ("z", zs, "f")):
            _put(ex, f"traffic_light_state/{seg}/{k}", arr, kind)
        _put(ex, f"traffic_light_state/{seg}/timestamp_micros", t_us[steps[a0:a1]], "i")
    return ex


__all__ = ["parse_example", "example_to_log", "scenario_to_example", "roadgraph_table", "AGENT_VALUES"]
