"""The town as Waymo ``MapFeature`` protos (lanes with topology, road lines, road edges, crosswalks).

Feature ids: lanes ``LANE_ID0 + lane.id``, road lines from ``LINE_ID0``, road edges from
``EDGE_ID0``, crosswalks from ``CROSSWALK_ID0``. Coordinates are the town frame shifted by
``offset`` (Waymo maps use an arbitrary origin); polylines are sampled every 0.5 m.
"""

from __future__ import annotations

import numpy as np

from mdnex.io import waymo_protos as wp
from mdnex.synth import geom
from mdnex.synth.world import CROSSWALK_DEPTH_M, LANE_WIDTH_M, STOP_GAP_M, Town

LANE_ID0, LINE_ID0, EDGE_ID0, CROSSWALK_ID0, STOP_SIGN_ID0 = 100, 100000, 200000, 300000, 400000
MPS_TO_MPH = 2.2369362920544


def _points(msg_list, xy: np.ndarray, offset: np.ndarray, z: float = 0.0) -> None:
    for x, y in np.asarray(xy, float) + offset:
        p = msg_list.add()
        p.x, p.y, p.z = float(x), float(y), z


def _near(xy: np.ndarray, center: np.ndarray, radius: float) -> bool:
    return radius <= 0 or bool((np.hypot(xy[:, 0] - center[0], xy[:, 1] - center[1]) < radius).any())


def map_features(town: Town, offset: np.ndarray, center: np.ndarray | None = None,
                 radius_m: float = 0.0) -> list:
    """MapFeature messages of the town (only features within ``radius_m`` of ``center`` when given)."""
    center = np.zeros(2) if center is None else np.asarray(center, float)
    feats = []
    line_ids = {}
    # road lines: centre (double yellow), lane dividers (broken white), kerb-lane edges (solid white)
    n_line = 0
    for r in town.roads:
        broken, solid = wp.RoadLine.TYPE_BROKEN_SINGLE_WHITE, wp.RoadLine.TYPE_SOLID_SINGLE_WHITE
        specs = [("center", r.center, wp.RoadLine.TYPE_SOLID_DOUBLE_YELLOW)]
        for k in range(1, r.n_lanes):
            specs.append((("div", k, -1), geom.offset(r.center, -k * LANE_WIDTH_M), broken))
            specs.append((("div", k, 1), geom.offset(r.center, k * LANE_WIDTH_M)[::-1], broken))
        specs.append((("edge", -1), geom.offset(r.center, -r.n_lanes * LANE_WIDTH_M), solid))
        specs.append((("edge", 1), geom.offset(r.center, r.n_lanes * LANE_WIDTH_M)[::-1], solid))
        # a road's lines go with it whole: the lanes near the centre refer to them as boundaries
        road_near = any(_near(xy, center, radius_m) for _, xy, _ in specs) or any(
            _near(town.lanes[lid].xy, center, radius_m) for lid in r.fwd_lanes + r.bwd_lanes)
        for key, xy, typ in specs:
            fid = LINE_ID0 + n_line
            n_line += 1
            line_ids[(r.id, key)] = (fid, typ)
            if not road_near:
                continue
            f = wp.MapFeature(id=fid)
            f.road_line.type = typ
            _points(f.road_line.polyline, xy, offset)
            feats.append(f)
    for lane in town.lanes:
        if not _near(lane.xy, center, radius_m):
            continue
        f = wp.MapFeature(id=LANE_ID0 + lane.id)
        lc = f.lane
        lc.speed_limit_mph = round(lane.speed_limit_mps * MPS_TO_MPH, 3)
        lc.type = wp.LaneCenter.TYPE_SURFACE_STREET
        lc.interpolating = lane.junction >= 0
        _points(lc.polyline, lane.xy, offset)
        lc.entry_lanes.extend(LANE_ID0 + p for p in lane.pred)
        lc.exit_lanes.extend(LANE_ID0 + s for s in lane.succ)
        n = len(lane.xy)
        if lane.junction < 0:
            for side, nb in (("left", lane.left), ("right", lane.right)):
                if nb < 0:
                    continue
                other = town.lanes[nb]
                m = min(n, len(other.xy))
                ln = (lc.left_neighbors if side == "left" else lc.right_neighbors).add()
                ln.feature_id = LANE_ID0 + nb
                ln.self_start_index, ln.self_end_index = 0, m - 1
                ln.neighbor_start_index, ln.neighbor_end_index = 0, m - 1
            r = town.roads[lane.road]
            sgn = -1 if lane.forward else 1
            # the lane's left boundary is towards the road centre
            k_left = r.n_lanes - lane.index - 1    # dividers between this lane and the centre
            left_key = "center" if k_left == 0 else ("div", k_left, sgn)
            right_key = ("edge", sgn) if lane.index == 0 else ("div", k_left + 1, sgn)
            for key, dest in ((left_key, lc.left_boundaries), (right_key, lc.right_boundaries)):
                fid, typ = line_ids[(r.id, key)]
                b = dest.add()
                b.lane_start_index, b.lane_end_index = 0, n - 1
                b.boundary_feature_id, b.boundary_type = fid, typ
        feats.append(f)
    for i, kerb in enumerate(town.kerbs):
        for j0 in range(0, len(kerb) - 1, 400):
            part = geom.resample(kerb[j0:j0 + 401], 0.5)
            if not _near(part, center, radius_m):
                continue
            f = wp.MapFeature(id=EDGE_ID0 + i * 1000 + j0 // 400)
            f.road_edge.type = wp.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY
            _points(f.road_edge.polyline, part, offset)
            feats.append(f)
    for j in town.junctions:
        if j.control != "stop":
            continue
        for ap in j.approaches:
            if not _near(ap.sign_xy[None], center, radius_m):
                continue
            f = wp.MapFeature(id=STOP_SIGN_ID0 + j.id * 10 + ap.index)
            f.stop_sign.lane.extend(LANE_ID0 + lid for lid in ap.in_lanes)
            x, y = ap.sign_xy + offset
            f.stop_sign.position.x, f.stop_sign.position.y, f.stop_sign.position.z = float(x), float(y), 0.0
            feats.append(f)
    for c in town.crosswalks:
        if not _near(c.polygon, center, radius_m):
            continue
        f = wp.MapFeature(id=CROSSWALK_ID0 + c.id)
        _points(f.crosswalk.polygon, c.polygon, offset)
        feats.append(f)
    return feats


def signal_lanes(town: Town):
    """(lane feature id, junction, approach, is_left_turn, stop point (2,)) of every signal-controlled connector."""
    out = []
    for lane in town.lanes:
        if lane.junction < 0 or lane.approach < 0 or town.junctions[lane.junction].control != "signal":
            continue
        inl = town.lanes[lane.pred[0]]
        stop = geom.interp_xy(max(inl.length_m - CROSSWALK_DEPTH_M - STOP_GAP_M, 0.0), inl.s, inl.xy)
        out.append((LANE_ID0 + lane.id, lane.junction, lane.approach, lane.turn == "left", stop))
    return out


def lane_state(code: int, left_turn: bool) -> int:
    """Waymo TrafficSignalLaneState.State of a colour code (0 red, 1 yellow, 2 green)."""
    S = wp.TrafficSignalLaneState
    if left_turn:
        return (S.LANE_STATE_ARROW_STOP, S.LANE_STATE_ARROW_CAUTION, S.LANE_STATE_ARROW_GO)[code]
    return (S.LANE_STATE_STOP, S.LANE_STATE_CAUTION, S.LANE_STATE_GO)[code]
