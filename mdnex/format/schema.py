"""Arrow schemas of the MD-NEX episode format v1 (field-by-field docs: docs/format.md).

Frames: episode-local ENU (x east, y north, metres, origin at the first ego pose),
yaw counter-clockwise from +x [rad]. Ego pose reference point = rear-axle centre.
Ego frame: x forward, y left, origin at the rear axle.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pyarrow as pa

if TYPE_CHECKING:
    import pandas as pd

f32, f64, i32, i64 = pa.float32(), pa.float64(), pa.int32(), pa.int64()
string, boolean, binary = pa.string(), pa.bool_(), pa.binary()

EPISODES = pa.schema([
    ("episode_id", string),
    ("source", string),                 # nuscenes | waymo | scenarionet | bddx
    ("source_dataset", string),         # e.g. v1.0-mini, womd-scenario, waymo-perception-v2
    ("source_id", string),              # scene name / scenario id / segment name
    ("log_id", string),                 # grouping key: one log never spans two splits
    ("split", string),
    ("location", string),
    ("start_timestamp_us", i64),
    ("dt_s", f64),
    ("n_frames", i32),
    ("window_start_frame", i32),        # first frame of this window within the source log
    ("duration_s", f64),
    ("vehicle_length_m", f64),
    ("vehicle_width_m", f64),
    ("vehicle_height_m", f64),
    ("wheelbase_m", f64),
    ("rear_axle_to_center_m", f64),     # rear axle -> box centre, forward [m]
    ("route_length_m", f64),
    ("goal_x_m", f64), ("goal_y_m", f64), ("goal_yaw_rad", f64),
    ("mean_speed_mps", f64), ("max_speed_mps", f64),
    ("mean_abs_curvature_1pm", f64), ("max_abs_curvature_1pm", f64),
    ("heading_change_rad", f64),        # signed net yaw change (left positive)
    ("tags", pa.list_(string)),
    ("scenario", string),               # constants.SCENARIO_VALUES (format >= 1.1; older: unlabelled)
    ("has_camera", boolean), ("has_can", boolean), ("has_traffic_lights", boolean),
    ("has_explanations", boolean),
    ("origin_x_m", f64), ("origin_y_m", f64), ("origin_z_m", f64), ("origin_yaw_rad", f64),
    ("global_min_x_m", f64), ("global_min_y_m", f64),
    ("global_max_x_m", f64), ("global_max_y_m", f64),
    ("source_files", pa.list_(string)),
    ("camera_json", string),            # calibration: fx fy cx cy width height distortion ego_from_camera(4x4)
    ("lineage_json", string),           # label derivation, quirks fixed, converter version
    ("fingerprint", string),            # sha256 over canonical table bytes and blobs
])

EPISODES_ADDED = {"scenario": "unlabelled"}
"""Episodes columns added in format 1.1 and what a 1.0 dataset means by their absence."""

FRAMES = pa.schema([
    ("frame_index", i32),
    ("timestamp_us", i64),
    ("x_m", f64), ("y_m", f64), ("z_m", f64), ("yaw_rad", f64),            # episode-local
    ("global_x_m", f64), ("global_y_m", f64), ("global_z_m", f64), ("global_yaw_rad", f64),
    ("vx_mps", f64), ("vy_mps", f64),          # episode-local velocity
    ("speed_mps", f64),
    ("accel_mps2", f64),                       # longitudinal
    ("yaw_rate_radps", f64),
    ("steer_rad", f64),                        # expert front-wheel angle, left positive
    ("speed_cmd_mps", f64),                    # expert speed command
    ("speed_norm", f64),                       # speed_cmd_mps / rules v_max, clipped to [0, 1]
    ("can_steering_wheel_rad", f64),           # raw CAN, null where absent
    ("can_speed_mps", f64),
    ("can_brake", f64),
    ("can_throttle", f64),
    ("can_left_signal", boolean),
    ("can_right_signal", boolean),
    ("waypoint_index", i32),
    ("wp_x_ego_m", f64), ("wp_y_ego_m", f64),  # next waypoint in the ego frame
    ("wp_east_m", f64), ("wp_north_m", f64),   # next waypoint offset from ego, ENU
    ("wp_rel_yaw_rad", f64),                   # waypoint heading minus ego yaw, wrapped
    ("has_image", boolean),
    ("image_offset_us", i64),                  # image time minus frame time, null without image
    ("pose_interpolated", boolean),
    ("can_interpolated", boolean),
])

AGENTS = pa.schema([
    ("frame_index", i32),
    ("track_id", string),
    ("agent_class", string),                   # one of constants.AGENT_CLASSES
    ("source_class", string),
    ("x_m", f64), ("y_m", f64), ("z_m", f64), ("yaw_rad", f64),  # box centre, episode-local
    ("length_m", f64), ("width_m", f64), ("height_m", f64),
    ("vx_mps", f64), ("vy_mps", f64),
    ("valid", boolean),
    ("interpolated", boolean),
])

MAP = pa.schema([
    ("element_id", string),
    ("layer", string),                         # one of constants.MAP_LAYERS
    ("source_id", string),
    ("geometry_wkb", binary),                  # episode-local metres
    ("speed_limit_mps", f64),
    ("lane_type", string),
    ("line_type", string),
    ("entry_ids", pa.list_(string)),
    ("exit_ids", pa.list_(string)),
    ("left_neighbor_ids", pa.list_(string)),
    ("right_neighbor_ids", pa.list_(string)),
    ("attributes_json", string),
])

SIGNALS = pa.schema([
    ("frame_index", i32),
    ("lane_id", string),                       # element_id of the controlled lane
    ("state", string),                         # one of constants.SIGNAL_STATES
    ("stop_x_m", f64), ("stop_y_m", f64),
])

ROUTE = pa.schema([
    ("waypoint_index", i32),
    ("station_m", f64),                        # arc length along the logged path
    ("x_m", f64), ("y_m", f64), ("yaw_rad", f64),
    ("is_goal", boolean),
])

EXPLANATIONS = pa.schema([
    ("start_frame", i32), ("end_frame", i32),  # inclusive frame range within the episode
    ("maneuver", string),                      # stop | slow | accelerate | turn_left | turn_right | ...
    ("action", string),                        # e.g. "the car slows down"
    ("justification", string),                 # e.g. "because the light ahead turned red"
])

CAMERA = pa.schema([
    ("frame_index", i32),
    ("timestamp_us", i64),
    ("source_file", string),
    ("jpeg", binary),                          # bytes exactly as in the source
])

BEV = pa.schema([
    ("frame_index", i32),
    ("bev", binary),                           # packed crop, see mdnex.raster
])

EPISODE_SCHEMAS: dict[str, pa.Schema] = {
    "frames": FRAMES, "agents": AGENTS, "map": MAP, "signals": SIGNALS,
    "route": ROUTE, "explanations": EXPLANATIONS, "camera": CAMERA, "bev": BEV,
}


def conform(table: pa.Table | pd.DataFrame, schema: pa.Schema, name: str) -> pa.Table:
    """Cast a table or DataFrame to ``schema`` exactly (column order, types).

    Missing nullable columns are filled with nulls; unknown columns are an error.
    """
    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    extra = set(table.column_names) - set(schema.names)
    if extra:
        raise ValueError(f"{name}: unknown columns {sorted(extra)}")
    n = table.num_rows
    cols = []
    for field in schema:
        if field.name in table.column_names:
            col = table.column(field.name)
            if col.type != field.type:
                col = col.cast(field.type)
            cols.append(col)
        else:
            cols.append(pa.nulls(n, field.type))
    return pa.Table.from_arrays(cols, schema=schema)
