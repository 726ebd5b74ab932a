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


LANE_HALF_WIDTH_DEFAULT_M = 1.8
LANE_HALF_WIDTH_RANGE_M = (0.9, 3.0)
"""Half lane width [m] where a lane has no boundary (junctions, tf.Example maps), and the range
boundary distances are clipped to (a boundary beyond a shoulder or parking strip is not the lane edge)."""


def _left_normals(xy: np.ndarray) -> np.ndarray | None:
    """(N, 2) unit left normals of a polyline (tangents interpolated over repeated vertices)."""
    tangent = np.gradient(xy, axis=0)
    norm = np.linalg.norm(tangent, axis=1)
    good = norm > 0
    if not good.any():
        return None
    idx = np.arange(len(xy))
    t = np.column_stack([np.interp(idx, idx[good], tangent[good, k] / norm[good]) for k in (0, 1)])
    t /= np.maximum(np.linalg.norm(t, axis=1), 1e-9)[:, None]
    return np.column_stack([-t[:, 1], t[:, 0]])


def _polygonal(geom):
    """The area of a possibly folded offset polygon (tight curves fold the ring)."""
    if shapely.is_valid(geom):
        return geom
    parts = [g for g in shapely.get_parts(shapely.make_valid(geom)) if g.geom_type in ("Polygon", "MultiPolygon")]
    return shapely.union_all(parts) if parts else None


def lane_polygon(xy: np.ndarray, half_left_m: np.ndarray, half_right_m: np.ndarray):
    """Lane surface polygon: the centreline (N, 2) offset left/right per vertex [m]; None if degenerate."""
    n = _left_normals(xy) if len(xy) >= 2 else None
    if n is None:
        return None
    ring = np.vstack([xy + n * half_left_m[:, None], (xy - n * half_right_m[:, None])[::-1]])
    poly = _polygonal(shapely.polygons(ring))
    return None if poly is None or poly.is_empty else poly


def _fill_half_widths(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    idx = np.arange(len(left))

    def fill(w):
        ok = np.isfinite(w)
        return np.interp(idx, idx[ok], w[ok]) if ok.any() else None

    fl, fr = fill(left), fill(right)
    source = "boundaries" if fl is not None and fr is not None else "mixed" if (fl is not None or fr is not None) \
        else "default"
    if fl is None and fr is None:
        fl = fr = np.full(len(left), LANE_HALF_WIDTH_DEFAULT_M)
    fl = fr if fl is None else fl
    fr = fl if fr is None else fr
    lo, hi = LANE_HALF_WIDTH_RANGE_M
    return np.clip(fl, lo, hi), np.clip(fr, lo, hi), source


def add_lane_polygons(map_df: pd.DataFrame) -> pd.DataFrame:
    """Append a derived ``lane_polygon`` (id ``<lane>#polygon``) for every lane centreline.

    Half widths are the distances to the lane's left/right boundary features (road lines or
    edges, from the lane's boundary segments in ``attributes_json``), interpolated along the
    lane where a stretch has none, else LANE_HALF_WIDTH_DEFAULT_M. Waymo maps carry no lane or
    drivable-area polygons; the rasteriser drives on these surfaces.
    """
    lanes = map_df[map_df["layer"] == "lane_centerline"] if len(map_df) else map_df
    if not len(lanes):
        return map_df
    lines = map_df[map_df["layer"].isin(["lane_divider", "road_divider", "road_edge"])]
    boundaries = dict(zip(lines["element_id"], lines["geometry"]))
    xy_all, owner = shapely.get_coordinates(lanes["geometry"].to_numpy(), return_index=True)
    first = np.searchsorted(owner, np.arange(len(lanes)))
    count = np.bincount(owner, minlength=len(lanes))
    # One vectorised distance query for every (vertex, covering boundary) pair of every lane.
    pts, geoms, side = [], [], []
    attrs = [json.loads(a or "{}") for a in lanes["attributes_json"]]
    for k, a in enumerate(attrs):
        for s_i, key in enumerate(("left_boundaries", "right_boundaries")):
            for seg in a.get(key, []):
                geom = boundaries.get(seg["feature_id"])
                i0, i1 = max(0, int(seg["start"])), min(int(count[k]) - 1, int(seg["end"]))
                if geom is None or i1 < i0:
                    continue
                pts.append(first[k] + np.arange(i0, i1 + 1))
                geoms.append(np.full(i1 - i0 + 1, geom, dtype=object))
                side.append(np.full(i1 - i0 + 1, s_i))
    half = np.full((2, len(xy_all)), np.nan)
    if pts:
        p, g, sd = np.concatenate(pts), np.concatenate(geoms), np.concatenate(side)
        half[sd, p] = shapely.distance(shapely.points(xy_all[p]), g)
    rows = []
    for k, lane in enumerate(lanes[["element_id", "source_id", "speed_limit_mps", "lane_type"]].to_dict("records")):
        sl = slice(first[k], first[k] + count[k])
        hl, hr, source = _fill_half_widths(half[0, sl], half[1, sl])
        poly = lane_polygon(xy_all[sl], hl, hr)
        if poly is None:
            continue
        rows.append({"element_id": f"{lane['element_id']}#polygon", "layer": "lane_polygon",
                     "source_id": lane["source_id"], "geometry": poly, "speed_limit_mps": lane["speed_limit_mps"],
                     "lane_type": lane["lane_type"], "line_type": None, "entry_ids": [], "exit_ids": [],
                     "left_neighbor_ids": [], "right_neighbor_ids": [],
                     "attributes_json": json.dumps({"derived": "centreline offset by half widths",
                                                    "width_source": source,
                                                    "mean_width_m": round(float(np.mean(hl + hr)), 3)},
                                                   sort_keys=True)})
    if not rows:
        return map_df
    return pd.concat([map_df, pd.DataFrame(rows, columns=MAP_COLUMNS)], ignore_index=True)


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
