"""WOMD ``Scenario`` proto -> :class:`WaymoLog`.

Tracks are box centres in the scenario's arbitrary source frame; the SDC track
(``sdc_track_index``, a position in ``tracks``) becomes the ego, shifted back to its rear
axle. Timestamps are relative seconds (``timestamps_seconds``), so episode times start at 0.
"""

from __future__ import annotations

import numpy as np

from mdnex.converters.waymo import mapping as M
from mdnex.converters.waymo.log import AGENT_VALUES, WaymoLog, agents_frame, ego_track, waymo_vehicle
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


def scenario_to_log(scenario, where: str, source_file: str = "") -> WaymoLog:
    """Decode a Scenario message into a :class:`WaymoLog` (10 Hz grid, source frame)."""
    sid = scenario.scenario_id or "unnamed"
    T = len(scenario.timestamps_seconds)
    if T < 2:
        raise MdnexError(where, f"scenario {sid}: {T} timestamps, need at least 2")
    try:
        ids, types, values, valid = track_arrays(scenario)
    except ValueError as e:
        raise MdnexError(where, f"scenario {sid}: {e}") from None
    sdc = scenario.sdc_track_index
    if not 0 <= sdc < len(ids):
        raise MdnexError(where, f"scenario {sid}: sdc_track_index {sdc} outside 0..{len(ids) - 1}")
    t_src = np.round(np.asarray(scenario.timestamps_seconds, np.float64) * 1e6).astype(np.int64)
    if np.any(np.diff(t_src) <= 0):
        raise MdnexError(where, f"scenario {sid}: timestamps are not increasing")
    ok = valid[sdc]
    vehicle = waymo_vehicle(np.nanmedian(values["length_m"][sdc][ok]), np.nanmedian(values["width_m"][sdc][ok]),
                            np.nanmedian(values["height_m"][sdc][ok]))
    grid, ex, ey, ez, eyaw, einterp = ego_track(
        t_src, values["x_m"][sdc], values["y_m"][sdc], values["z_m"][sdc], values["yaw_rad"][sdc], ok,
        vehicle.rear_axle_to_center_m, f"{where}: scenario {sid}")
    keep = np.arange(len(ids)) != sdc
    classes = [M.TRACK_CLASSES.get(int(t), ("other", f"TYPE_{int(t)}")) for t in types[keep]]
    agents = agents_frame([str(i) for i in ids[keep]], classes, t_src, grid,
                          {k: v[keep] for k, v in values.items()}, valid[keep])
    map_df, map_report = M.map_features_table(scenario.map_features)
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
