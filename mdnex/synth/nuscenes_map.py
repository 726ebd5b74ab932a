"""The town as a nuScenes map-expansion v1.3 JSON (``maps/expansion/<location>.json``) plus raster maps.

Geometry primitives (node, line, polygon) are shared by the semantic layers; lane and
lane-connector centre lines are also given as ``arcline_path_3`` (constant-curvature pieces
fitted to the polylines) and linked by ``connectivity``. Coordinates are the town frame, which
is the map frame of ``ego_pose`` (origin at the canvas' south-west corner).
"""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import shapely

from mdnex.geometry.se2 import wrap_angle
from mdnex.synth import geom
from mdnex.synth.world import LANE_WIDTH_M, Town

MAP_VERSION = "1.3"
SEMANTIC_PRIOR_HASH = {
    "singapore-onenorth": "53992ee3023e5494b90c316c183be829",
    "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
    "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
    "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3",
}
"""File names (``maps/<hash>.png``) the devkit's BitMap expects for the semantic prior."""
PRIOR_PX_PER_M = 10
BASEMAP_PX_PER_M = 2


def token(*parts) -> str:
    """Deterministic 32-hex token of its parts."""
    return hashlib.md5("|".join(str(p) for p in parts).encode()).hexdigest()


class MapExpansionBuilder:
    """Accumulates map-expansion v1.3 records (nodes, lines, polygons, layers) with deterministic tokens."""

    def __init__(self, location: str, seed: int):
        self.loc, self.seed = location, seed
        self.layers: dict = {k: [] for k in (
            "node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
            "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
            "lane_connector")}
        self.n = 0

    def tok(self, *parts) -> str:
        return token("map", self.seed, self.loc, *parts)

    def nodes(self, pts: np.ndarray) -> list[str]:
        out = []
        for x, y in np.asarray(pts, float)[:, :2]:
            t = self.tok("node", self.n)
            self.n += 1
            self.layers["node"].append({"token": t, "x": round(float(x), 3), "y": round(float(y), 3)})
            out.append(t)
        return out

    def line(self, pts, key) -> str:
        t = self.tok("line", key)
        self.layers["line"].append({"token": t, "node_tokens": self.nodes(pts)})
        return t

    def polygon(self, ring, key, holes=()) -> str:
        ring = np.asarray(ring, float)[:, :2]
        if len(ring) > 3 and np.allclose(ring[0], ring[-1]):
            ring = ring[:-1]
        t = self.tok("polygon", key)
        self.layers["polygon"].append({
            "token": t, "exterior_node_tokens": self.nodes(ring),
            "holes": [{"node_tokens": self.nodes(np.asarray(h)[:-1] if np.allclose(h[0], h[-1]) else h)}
                      for h in holes]})
        return t


def _thin(pts: np.ndarray, step: int) -> np.ndarray:
    idx = np.arange(0, len(pts), step)
    if idx[-1] != len(pts) - 1:
        idx = np.append(idx, len(pts) - 1)
    return pts[idx]


def arcline_paths(xy: np.ndarray, chunk_m: float) -> list[dict]:
    """Constant-curvature pieces ("LSL"/"RSR" arcs or straight) approximating a polyline."""
    s = geom.arc_length(xy)
    n = max(1, int(np.ceil(s[-1] / chunk_m)))
    st = np.linspace(0, s[-1], n + 1)
    pts = geom.interp_xy(st, s, xy)
    h = float(geom.headings(xy)[0])
    out = []
    for i in range(n):
        p0, p1 = pts[i], pts[i + 1]
        c = p1 - p0
        d = float(np.hypot(*c))
        alpha = float(wrap_angle(np.arctan2(c[1], c[0]) - h))
        if abs(alpha) < 1e-4:
            shape, radius, seg = "LSL", 999.0, [0.0, d, 0.0]
            h1 = h
        else:
            radius = d / (2 * abs(np.sin(alpha)))
            arc = 2 * abs(alpha) * radius
            shape = "LSL" if alpha > 0 else "RSR"
            seg = [arc, 0.0, 0.0]
            h1 = h + 2 * alpha
        h1w = float(wrap_angle(h1))
        out.append({"start_pose": [round(float(p0[0]), 4), round(float(p0[1]), 4), round(h, 6)],
                    "end_pose": [round(float(p1[0]), 4), round(float(p1[1]), 4), round(h1w, 6)],
                    "shape": shape, "radius": round(float(radius), 4),
                    "segment_length": [round(float(v), 4) for v in seg]})
        h = h1w
    return out


def map_expansion(town: Town) -> dict:
    """The map-expansion JSON object of a town."""
    m = MapExpansionBuilder(town.location, town.seed)
    L = m.layers
    da_parts = list(getattr(town.drivable, "geoms", [town.drivable]))
    da_tok = m.tok("drivable_area", 0)
    L["drivable_area"].append({"token": da_tok, "polygon_tokens": [
        m.polygon(np.asarray(p.exterior.coords), ("da", i), [np.asarray(r.coords) for r in p.interiors])
        for i, p in enumerate(da_parts)]})
    lane_tok = {l.id: m.tok("lane", l.id) for l in town.lanes}
    seg_tok, block_tok = {}, {}
    for r in town.roads:
        seg_tok[r.id] = m.tok("road_segment", r.id)
        L["road_segment"].append({"token": seg_tok[r.id], "polygon_token": m.polygon(
            geom.band_polygon(_thin(r.center, 4), r.half_width_m, -r.half_width_m), ("rs", r.id)),
            "is_intersection": False, "drivable_area_token": da_tok})
        for fwd, _lanes in ((True, r.fwd_lanes), (False, r.bwd_lanes)):
            c = r.center if fwd else r.center[::-1]
            band = geom.band_polygon(_thin(c, 4), 0.0, -r.half_width_m)
            bt = m.tok("road_block", r.id, fwd)
            block_tok[(r.id, fwd)] = bt
            L["road_block"].append({
                "token": bt, "polygon_token": m.polygon(band, ("rb", r.id, fwd)),
                "from_edge_line_token": m.line(np.array([band[0], band[-1]]), ("rbf", r.id, fwd)),
                "to_edge_line_token": m.line(np.array([band[len(band) // 2 - 1], band[len(band) // 2]]),
                                             ("rbt", r.id, fwd)),
                "road_segment_token": seg_tok[r.id]})
        if r.kind != "bend" or True:
            L["road_divider"].append({"token": m.tok("road_divider", r.id),
                                      "line_token": m.line(_thin(r.center, 10), ("rd", r.id)),
                                      "road_segment_token": seg_tok[r.id]})
        for k in range(1, r.n_lanes):
            for side in (-1.0, 1.0):
                pts = _thin(geom.offset(r.center, side * k * LANE_WIDTH_M), 10)
                if side > 0:
                    pts = pts[::-1]
                lt = m.line(pts, ("ld", r.id, k, side))
                nodes = next(x for x in L["line"] if x["token"] == lt)["node_tokens"]
                L["lane_divider"].append({"token": m.tok("lane_divider", r.id, k, side), "line_token": lt,
                                          "lane_divider_segments": [
                                              {"node_token": n, "segment_type": "SINGLE_DASHED_WHITE"} for n in nodes],
                                          "road_segment_token": seg_tok[r.id]})
    for j in town.junctions:
        h = j.half_m
        ring = np.array([j.center + [-h, -h], j.center + [h, -h], j.center + [h, h], j.center + [-h, h]])
        seg_tok[("j", j.id)] = m.tok("road_segment", "j", j.id)
        L["road_segment"].append({"token": seg_tok[("j", j.id)], "polygon_token": m.polygon(ring, ("rsj", j.id)),
                                  "is_intersection": True, "drivable_area_token": da_tok})
    for l in town.lanes:
        xy = _thin(l.xy, 8)
        left, right = geom.offset(xy, l.width_m / 2), geom.offset(xy, -l.width_m / 2)
        ring = np.concatenate([right, left[::-1]])
        rec = {"token": lane_tok[l.id], "polygon_token": m.polygon(ring, ("lane", l.id))}
        if l.junction < 0:
            inner = l.left < 0
            rec.update({
                "lane_type": "CAR",
                "from_edge_line_token": m.line(np.array([right[0], left[0]]), ("lf", l.id)),
                "to_edge_line_token": m.line(np.array([right[-1], left[-1]]), ("lt", l.id)),
                "left_lane_divider_segments": [{"node_token": n, "segment_type": (
                    "DOUBLE_SOLID_YELLOW" if inner else "SINGLE_DASHED_WHITE")} for n in m.nodes(_thin(left, 3))],
                "right_lane_divider_segments": [{"node_token": n, "segment_type": (
                    "NIL" if l.right < 0 else "SINGLE_DASHED_WHITE")} for n in m.nodes(_thin(right, 3))],
            })
            L["lane"].append(rec)
        else:
            L["lane_connector"].append(rec)
    cw_tok = {c.id: m.tok("ped_crossing", c.id) for c in town.crosswalks}
    for c in town.crosswalks:
        seg = seg_tok[c.road]
        L["ped_crossing"].append({"token": cw_tok[c.id], "polygon_token": m.polygon(c.polygon, ("pc", c.id)),
                                  "road_segment_token": seg})
    for i, w in enumerate(town.walkways):
        L["walkway"].append({"token": m.tok("walkway", i), "polygon_token": m.polygon(_thin(w, 4), ("ww", i))})
    for j in town.junctions:
        for ap in j.approaches:
            road = town.roads[ap.road]
            inbound_fwd = any(lid in road.fwd_lanes for lid in ap.in_lanes)
            tl_tokens = []
            if j.control == "signal":
                tl = m.tok("traffic_light", j.id, ap.index)
                tl_tokens = [tl]
                x, y, z = ap.light_xyz
                yaw = float(np.arctan2(ap.out_dir[1], ap.out_dir[0]))
                nrm = np.array([-np.sin(yaw), np.cos(yaw)]) * 0.175
                L["traffic_light"].append({
                    "token": tl, "line_token": m.line(np.array([[x, y] - nrm, [x, y] + nrm]), ("tl", j.id, ap.index)),
                    "traffic_light_type": "VERTICAL",
                    "from_road_block_token": block_tok[(ap.road, inbound_fwd)],
                    "items": [{"color": col, "shape": "CIRCLE",
                               "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": round(0.35 - 0.3 * k, 2), "rx": 0.0,
                                           "ry": 0.0, "rz": 0.0}, "to_road_block_tokens": []}
                              for k, col in enumerate(("RED", "YELLOW", "GREEN"))],
                    "pose": {"tx": round(float(x), 3), "ty": round(float(y), 3), "tz": round(float(z), 3),
                             "rx": 0.0, "ry": 0.0, "rz": round(yaw, 6)}})
            p0, p1 = ap.stop_line
            u = (p1 - p0) / np.linalg.norm(p1 - p0)
            n = np.array([-u[1], u[0]]) * 0.25
            L["stop_line"].append({
                "token": m.tok("stop_line", j.id, ap.index),
                "polygon_token": m.polygon(np.array([p0 - n, p1 - n, p1 + n, p0 + n]), ("sl", j.id, ap.index)),
                "stop_line_type": "TRAFFIC_LIGHT" if j.control == "signal" else "STOP_SIGN",
                "ped_crossing_tokens": [], "traffic_light_tokens": tl_tokens,
                "road_block_token": block_tok[(ap.road, inbound_fwd)]})
    for i, (cw, lid, segm) in enumerate(town.midblock_stops):
        p0, p1 = segm
        u = (p1 - p0) / np.linalg.norm(p1 - p0)
        n = np.array([-u[1], u[0]]) * 0.2
        lane = town.lanes[lid]
        L["stop_line"].append({
            "token": m.tok("stop_line", "mid", i),
            "polygon_token": m.polygon(np.array([p0 - n, p1 - n, p1 + n, p0 + n]), ("slm", i)),
            "stop_line_type": "PED_CROSSING", "ped_crossing_tokens": [cw_tok[cw]], "traffic_light_tokens": [],
            "road_block_token": block_tok[(lane.road, lane.forward)]})
    for i, cp in enumerate(town.carparks):
        e = cp[1] - cp[0]
        L["carpark_area"].append({"token": m.tok("carpark", i), "polygon_token": m.polygon(cp, ("cp", i)),
                                  "orientation": round(float(np.arctan2(e[1], e[0])), 6), "road_block_token": ""})
    arclines = {lane_tok[l.id]: arcline_paths(l.xy, 5.0 if l.junction >= 0 else 10.0) for l in town.lanes}
    connectivity = {lane_tok[l.id]: {"incoming": [lane_tok[p] for p in l.pred],
                                     "outgoing": [lane_tok[s] for s in l.succ]} for l in town.lanes}
    out = {"version": MAP_VERSION, "canvas_edge": [float(town.canvas_m[0]), float(town.canvas_m[1])]}
    out.update(L)
    out["arcline_path_3"] = arclines
    out["connectivity"] = connectivity
    return out


def map_expansion_bytes(town: Town) -> bytes:
    return json.dumps(map_expansion(town), separators=(",", ":")).encode()


def _raster(town: Town, px_per_m: int, layers: str) -> np.ndarray:
    w = int(round(town.canvas_m[0] * px_per_m))
    h = int(round(town.canvas_m[1] * px_per_m))
    img = np.zeros((h, w), np.uint8)

    def pix(ring):
        ring = np.asarray(ring, float)
        return np.round(np.stack([ring[:, 0] * px_per_m, h - 1 - ring[:, 1] * px_per_m], 1) * 4).astype(np.int32)

    parts = list(getattr(town.drivable, "geoms", [town.drivable]))
    if layers == "basemap":
        img[:] = 40
        cv2.fillPoly(img, [pix(w_) for w_ in town.walkways], 120, cv2.LINE_8, 2)
    for p in parts:
        cv2.fillPoly(img, [pix(p.exterior.coords)], 255 if layers == "prior" else 80, cv2.LINE_8, 2)
        holes = [pix(r.coords) for r in p.interiors]
        if holes:
            cv2.fillPoly(img, holes, 0 if layers == "prior" else 40, cv2.LINE_8, 2)
    if layers == "basemap":
        for ld in town.lane_dividers:
            cv2.polylines(img, [pix(ld)], False, 200, 1, cv2.LINE_8, 2)
    return img


def semantic_prior_png(town: Town) -> bytes:
    """Drivable surface mask at 10 px/m, row 0 = north edge (the devkit's MapMask convention)."""
    ok, buf = cv2.imencode(".png", _raster(town, PRIOR_PX_PER_M, "prior"), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    return buf.tobytes()


def basemap_png(town: Town) -> bytes:
    """Grey basemap (roads, walkways, lane dividers) at 2 px/m, stretched over the canvas by the devkit."""
    ok, buf = cv2.imencode(".png", _raster(town, BASEMAP_PX_PER_M, "basemap"), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    return buf.tobytes()


def drivable_contains(town: Town, x, y) -> np.ndarray:
    return shapely.contains_xy(town.drivable, x, y)


__all__ = ["map_expansion", "map_expansion_bytes", "semantic_prior_png", "basemap_png", "token", "arcline_paths",
           "SEMANTIC_PRIOR_HASH", "drivable_contains"]
