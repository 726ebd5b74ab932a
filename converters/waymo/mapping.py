"""Waymo enums and map features -> mdnex classes, signal states and map layers.

Map geometry stays in the source frame (metres, Waymo's arbitrary per-scenario origin);
the episode assembler transforms it. Only x, y are kept in the geometry; z is reported
as an attribute (mean height) because mdnex maps are planar.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import shapely

MPH_TO_MPS = 0.44704

# Track.ObjectType (scenario.proto) -> (agent_class, source_class)
TRACK_CLASSES = {0: ("other", "TYPE_UNSET"), 1: ("vehicle", "TYPE_VEHICLE"), 2: ("pedestrian", "TYPE_PEDESTRIAN"),
                 3: ("cyclist", "TYPE_CYCLIST"), 4: ("other", "TYPE_OTHER")}
# Label.Type (label.proto): note CYCLIST = 4 here, SIGN = 3.
LABEL_CLASSES = {0: ("other", "TYPE_UNKNOWN"), 1: ("vehicle", "TYPE_VEHICLE"), 2: ("pedestrian", "TYPE_PEDESTRIAN"),
                 3: ("other", "TYPE_SIGN"), 4: ("cyclist", "TYPE_CYCLIST")}
# TrafficSignalLaneState.State -> constants.SIGNAL_STATES; arrows map like round lights.
SIGNAL_STATES = {0: "unknown", 1: "red", 2: "yellow", 3: "green", 4: "red", 5: "yellow", 6: "green",
                 7: "flashing_red", 8: "flashing_yellow"}
SIGNAL_SOURCE_NAMES = {0: "LANE_STATE_UNKNOWN", 1: "LANE_STATE_ARROW_STOP", 2: "LANE_STATE_ARROW_CAUTION",
                       3: "LANE_STATE_ARROW_GO", 4: "LANE_STATE_STOP", 5: "LANE_STATE_CAUTION", 6: "LANE_STATE_GO",
                       7: "LANE_STATE_FLASHING_STOP", 8: "LANE_STATE_FLASHING_CAUTION"}
LANE_TYPES = {0: "undefined", 1: "freeway", 2: "surface_street", 3: "bike_lane"}
ROAD_LINE_TYPES = {0: "unknown", 1: "broken_single_white", 2: "solid_single_white", 3: "solid_double_white",
                   4: "broken_single_yellow", 5: "broken_double_yellow", 6: "solid_single_yellow",
                   7: "solid_double_yellow", 8: "passing_double_yellow"}
ROAD_EDGE_TYPES = {0: "unknown", 1: "boundary", 2: "median"}


def road_line_layer(line_type: str) -> str:
    """Yellow lines separate opposing traffic (road_divider); white and unknown ones lanes (lane_divider)."""
    return "road_divider" if "yellow" in line_type else "lane_divider"


def _points(repeated) -> np.ndarray:
    """(N, 3) float64 from a repeated MapPoint."""
    if not len(repeated):
        return np.zeros((0, 3))
    return np.array([(p.x, p.y, p.z) for p in repeated], dtype=np.float64)


def _row(fid: int, layer: str, geom, z: np.ndarray, **kw) -> dict:
    attrs = kw.pop("attributes", {})
    if len(z):
        attrs["z_mean_m"] = round(float(np.mean(z)), 3)
    return {"element_id": str(fid), "layer": layer, "source_id": str(fid), "geometry": geom,
            "speed_limit_mps": kw.get("speed_limit_mps", np.nan), "lane_type": kw.get("lane_type"),
            "line_type": kw.get("line_type"), "entry_ids": kw.get("entry_ids", []),
            "exit_ids": kw.get("exit_ids", []), "left_neighbor_ids": kw.get("left_neighbor_ids", []),
            "right_neighbor_ids": kw.get("right_neighbor_ids", []),
            "attributes_json": json.dumps(attrs, sort_keys=True)}


def _boundaries(segs) -> list[dict]:
    return [{"feature_id": str(b.boundary_feature_id), "start": b.lane_start_index, "end": b.lane_end_index,
             "type": ROAD_LINE_TYPES.get(b.boundary_type, "unknown")} for b in segs]


def map_features_table(features) -> tuple[pd.DataFrame, dict]:
    """Map elements (source frame) from repeated ``MapFeature`` and counts of what was kept/skipped.

    Returns (DataFrame with the map-table columns plus a shapely ``geometry`` column, report).
    """
    rows: list[dict] = []
    report = {"by_type": {}, "skipped_degenerate": 0}
    for f in features:
        kind = f.WhichOneof("feature_data")
        report["by_type"][kind or "none"] = report["by_type"].get(kind or "none", 0) + 1
        if kind == "lane":
            lane = f.lane
            pts = _points(lane.polyline)
            if len(pts) < 2:
                report["skipped_degenerate"] += 1
                continue
            mph = lane.speed_limit_mph if lane.HasField("speed_limit_mph") else np.nan
            rows.append(_row(
                f.id, "lane_centerline", shapely.linestrings(pts[:, :2]), pts[:, 2],
                speed_limit_mps=mph * MPH_TO_MPS if mph and mph > 0 else np.nan,
                lane_type=LANE_TYPES.get(lane.type, "undefined"),
                entry_ids=[str(i) for i in lane.entry_lanes], exit_ids=[str(i) for i in lane.exit_lanes],
                left_neighbor_ids=[str(n.feature_id) for n in lane.left_neighbors],
                right_neighbor_ids=[str(n.feature_id) for n in lane.right_neighbors],
                attributes={"interpolating": bool(lane.interpolating),
                            "speed_limit_mph": None if np.isnan(mph) else float(mph),
                            "left_boundaries": _boundaries(lane.left_boundaries),
                            "right_boundaries": _boundaries(lane.right_boundaries)}))
        elif kind in ("road_line", "road_edge"):
            msg = getattr(f, kind)
            pts = _points(msg.polyline)
            if len(pts) < 2:
                report["skipped_degenerate"] += 1
                continue
            if kind == "road_line":
                lt = ROAD_LINE_TYPES.get(msg.type, "unknown")
                layer = road_line_layer(lt)
            else:
                lt, layer = ROAD_EDGE_TYPES.get(msg.type, "unknown"), "road_edge"
            rows.append(_row(f.id, layer, shapely.linestrings(pts[:, :2]), pts[:, 2], line_type=lt))
        elif kind == "stop_sign":
            p = f.stop_sign.position
            rows.append(_row(f.id, "stop_sign", shapely.points(p.x, p.y), np.array([p.z]),
                             attributes={"controlled_lane_ids": [str(i) for i in f.stop_sign.lane]}))
        elif kind in ("crosswalk", "speed_bump", "driveway"):
            pts = _points(getattr(f, kind).polygon)
            if len(pts) < 3:
                report["skipped_degenerate"] += 1
                continue
            rows.append(_row(f.id, kind, shapely.polygons(pts[:, :2]), pts[:, 2]))
        else:
            report["skipped_degenerate"] += 1
    return pd.DataFrame(rows, columns=MAP_COLUMNS), report


MAP_COLUMNS = ["element_id", "layer", "source_id", "geometry", "speed_limit_mps", "lane_type", "line_type",
               "entry_ids", "exit_ids", "left_neighbor_ids", "right_neighbor_ids", "attributes_json"]


def signals_table(dynamic_states, step_of_entry: np.ndarray | None = None) -> pd.DataFrame:
    """Signal rows (source step, lane id, mdnex state, source state, stop point in the source frame).

    ``dynamic_states`` is a repeated ``DynamicMapState``; entry k is step k unless ``step_of_entry`` says.
    """
    steps, lanes, states, src, sx, sy = [], [], [], [], [], []
    for k, dms in enumerate(dynamic_states):
        step = int(step_of_entry[k]) if step_of_entry is not None else k
        for ls in dms.lane_states:
            steps.append(step)
            lanes.append(str(ls.lane))
            states.append(SIGNAL_STATES.get(ls.state, "unknown"))
            src.append(SIGNAL_SOURCE_NAMES.get(ls.state, str(ls.state)))
            sp = ls.stop_point if ls.HasField("stop_point") else None
            sx.append(sp.x if sp is not None else np.nan)
            sy.append(sp.y if sp is not None else np.nan)
    return pd.DataFrame({"step": np.asarray(steps, np.int32), "lane_id": lanes, "state": states,
                         "source_state": src, "stop_x_m": np.asarray(sx, float), "stop_y_m": np.asarray(sy, float)})
