"""WOMD ``Scenario`` proto -> :class:`WaymoLog`.

Tracks are box centres in the scenario's arbitrary source frame; the SDC track
(``sdc_track_index``, a position in ``tracks``) becomes the ego, shifted back to its rear
axle. Timestamps are relative seconds (``timestamps_seconds``), so episode times start at 0.
"""

from __future__ import annotations

import numpy as np

from mdnex.converters.waymo import mapping as M
from mdnex.converters.waymo.log import AGENT_VALUES, WaymoLog, agents_frame, sdc_ego_track
from mdnex.converters.waymo.wire import _varint, top_level_fields
from mdnex.errors import MdnexError
from mdnex.io import waymo_protos as wp

_STATE_FIELDS = ("center_x", "center_y", "center_z", "heading", "length", "width", "height",
                 "velocity_x", "velocity_y")


def parse_scenario(payload: bytes, where: str):
    """Parse a serialised Scenario, turning protobuf errors into MdnexError."""
    try:
        return wp.Scenario.FromString(payload)
    except Exception as e:  # protobuf's DecodeError and friends
        raise MdnexError(where, f"not a valid Scenario proto ({type(e).__name__})") from None


# ObjectState field number -> (name, numpy dtype of the wire value); unset fields read as 0.
_STATE_WIRE = {2: ("center_x", "<f8"), 3: ("center_y", "<f8"), 4: ("center_z", "<f8"), 5: ("length", "<f4"),
               6: ("width", "<f4"), 7: ("height", "<f4"), 8: ("heading", "<f4"), 9: ("velocity_x", "<f4"),
               10: ("velocity_y", "<f4"), 11: ("valid", "u1")}
_WIRE_WIDTH = {1: 8, 5: 4}


def _split_track(buf: bytes, base: int):
    """(id, type, state starts, state lengths) of a serialised Track at ``base`` in the payload.

    None unless the track is id/type varints followed only by short (< 128 byte) states.
    """

    pos, n, tid, ttype = 0, len(buf), 0, 0
    starts, lens = [], []
    try:
        while pos < n:
            tag = buf[pos]
            if tag == 0x1A:
                ln = buf[pos + 1]
                if ln >= 0x80:
                    return None
                starts.append(base + pos + 2)
                lens.append(ln)
                pos += 2 + ln
            elif tag in (0x08, 0x10) and not starts:
                v, pos = _varint(buf, pos + 1)
                if tag == 0x08:
                    tid = v - (1 << 64) if v >= 1 << 63 else v
                else:
                    ttype = v
            else:
                return None
    except (ValueError, IndexError):
        return None
    if pos != n:
        return None
    return tid, ttype, starts, lens


def _decode_states(data: np.ndarray, starts: np.ndarray, length: int) -> dict[str, np.ndarray] | None:
    """Vectorised decode of equally long ObjectStates sharing one field layout, or None."""
    first = data[starts[0]:starts[0] + length].tobytes()
    try:
        layout = top_level_fields(first)
    except ValueError:
        return None
    rows = data[starts[:, None] + np.arange(length)[None, :]]
    out = {}
    for field, wt, vs, ve in layout:
        if field not in _STATE_WIRE:
            return None
        key_at = vs - 1
        # One-byte keys for fields 2..11; all messages must carry the same key at the same place.
        if key_at < 0 or not (rows[:, key_at] == first[key_at]).all():
            return None
        name, dt = _STATE_WIRE[field]
        if wt in _WIRE_WIDTH:
            if ve - vs != _WIRE_WIDTH[wt] or np.dtype(dt).itemsize != ve - vs:
                return None
            out[name] = np.ascontiguousarray(rows[:, vs:ve]).view(dt)[:, 0].astype(np.float64)
        elif wt == 0 and dt == "u1":
            if ve - vs != 1 or (rows[:, vs] >= 0x80).any():
                return None
            out[name] = rows[:, vs].astype(np.float64)
        else:
            return None
    for name, _ in _STATE_WIRE.values():
        out.setdefault(name, np.zeros(len(starts)))
    return out


def track_arrays_fast(payload: bytes, T: int):
    """Like :func:`track_arrays`, read straight from the serialised Scenario with numpy.

    Returns None (use the message path) when any track or state is not in the simple layout.
    """

    try:
        fields = top_level_fields(payload, limit=1 << 22)
    except ValueError:
        return None
    tracks = [(s, e) for f, wt, s, e in fields if f == 2 and wt == 2]
    K = len(tracks)
    ids = np.zeros(K, np.int64)
    types = np.zeros(K, np.int32)
    starts = np.zeros((K, T), np.int64)
    lens = np.zeros((K, T), np.int64)
    for k, (s, e) in enumerate(tracks):
        got = _split_track(payload[s:e], s)
        if got is None or len(got[2]) != T:
            return None
        ids[k], types[k] = got[0], got[1]
        starts[k], lens[k] = got[2], got[3]
    data = np.frombuffer(payload, np.uint8)
    flat_s, flat_l = starts.ravel(), lens.ravel()
    cols = {name: np.zeros(K * T) for name, _ in _STATE_WIRE.values()}
    for length in np.unique(flat_l):
        sel = np.nonzero(flat_l == length)[0]
        dec = _decode_states(data, flat_s[sel], int(length)) if length > 0 else \
            {name: np.zeros(len(sel)) for name, _ in _STATE_WIRE.values()}
        if dec is None:
            return None
        for name in cols:
            cols[name][sel] = dec[name]
    valid = cols.pop("valid").reshape(K, T) > 0
    values = {a: cols[f].reshape(K, T) for a, f in zip(AGENT_VALUES, _STATE_FIELDS)}
    return ids, types, values, valid


def track_arrays(scenario) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """(ids (K,), object types (K,), values {name: (K, T)}, valid (K, T)) of all tracks."""
    T = len(scenario.timestamps_seconds)
    K = len(scenario.tracks)
    raw = np.full((K, T, len(_STATE_FIELDS)), np.nan)
    valid = np.zeros((K, T), bool)
    ids = np.zeros(K, np.int64)
    types = np.zeros(K, np.int32)
    for k, tr in enumerate(scenario.tracks):
        ids[k], types[k] = tr.id, tr.object_type
        if len(tr.states) != T:
            raise ValueError(f"track {tr.id} has {len(tr.states)} states, expected {T}")
        for t, s in enumerate(tr.states):
            raw[k, t] = (s.center_x, s.center_y, s.center_z, s.heading, s.length, s.width, s.height,
                         s.velocity_x, s.velocity_y)
            valid[k, t] = s.valid
    values = dict(zip(AGENT_VALUES, np.moveaxis(raw, 2, 0)))
    return ids, types, values, valid


def scenario_to_log(scenario, where: str, source_file: str = "", payload: bytes | None = None) -> WaymoLog:
    """Decode a Scenario message into a :class:`WaymoLog` (10 Hz grid, source frame).

    With its serialised ``payload`` the tracks are read by the fixed-layout fast path when
    every state is fully set (as in WOMD releases), else through the message.
    """
    sid = scenario.scenario_id or "unnamed"
    T = len(scenario.timestamps_seconds)
    if T < 2:
        raise MdnexError(where, f"scenario {sid}: {T} timestamps, need at least 2")
    fast = track_arrays_fast(payload, T) if payload is not None else None
    try:
        ids, types, values, valid = fast if fast is not None else track_arrays(scenario)
    except ValueError as e:
        raise MdnexError(where, f"scenario {sid}: {e}") from None
    sdc = scenario.sdc_track_index
    if not 0 <= sdc < len(ids):
        raise MdnexError(where, f"scenario {sid}: sdc_track_index {sdc} outside 0..{len(ids) - 1}")
    t_src = np.round(np.asarray(scenario.timestamps_seconds, np.float64) * 1e6).astype(np.int64)
    if np.any(np.diff(t_src) <= 0):
        raise MdnexError(where, f"scenario {sid}: timestamps are not increasing")
    vehicle, (grid, ex, ey, ez, eyaw, einterp) = sdc_ego_track(t_src, values, valid, sdc,
                                                                f"{where}: scenario {sid}")
    keep = np.arange(len(ids)) != sdc
    classes = [M.TRACK_CLASSES.get(int(t), ("other", f"TYPE_{int(t)}")) for t in types[keep]]
    agents = agents_frame([str(i) for i in ids[keep]], classes, t_src, grid,
                          {k: v[keep] for k, v in values.items()}, valid[keep])
    map_df, map_report = M.map_features_table(scenario.map_features)
    map_df = M.add_lane_polygons(map_df)
    signals = M.signals_table(scenario.dynamic_map_states)
    # Signals are per source step; the grid step nearest in time takes them.
    if len(signals):
        step_t = t_src[np.clip(signals["step"].to_numpy(), 0, T - 1)]
        fi = np.clip(np.round((step_t - grid[0]) / 1e5).astype(int), 0, len(grid) - 1)
        near = np.abs(grid[fi] - step_t) <= 50_000
        signals = signals.assign(frame_index=fi.astype(np.int32))[near]
    else:
        signals = signals.assign(frame_index=np.zeros(0, np.int32))
    tags = ["waymo", "womd"]
    if len(signals):
        tags.append("traffic_lights")
    return WaymoLog(
        source_dataset="womd-scenario", source_id=sid, log_id=sid, location="unknown",
        timestamps_us=grid - grid[0], ego_x_m=ex, ego_y_m=ey, ego_z_m=ez, ego_yaw_rad=eyaw,
        ego_interpolated=einterp, vehicle=vehicle, agents=agents, map=map_df, signals=signals,
        tags=tuple(tags), source_files=(source_file,) if source_file else (),
        lineage={
            "labels": "inverse-rollout-model",
            "ego_reference": "SDC box centre shifted back 0.3 x box length to the rear axle",
            "sdc_track_index": int(sdc), "sdc_track_id": int(ids[sdc]),
            "current_time_index": int(scenario.current_time_index),
            "n_source_steps": T, "n_tracks": int(len(ids)),
            "objects_of_interest": [int(i) for i in scenario.objects_of_interest],
            "tracks_to_predict": [int(r.track_index) for r in scenario.tracks_to_predict],
            "map_features": map_report, "resampled_to_grid_s": 0.1,
            "source_time_offset_us": int(grid[0]),
        })
