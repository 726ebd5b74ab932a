"""The nuScenes map expansion v1.3 (``maps/expansion/{location}.json``) as MD-NEX map elements.

Layer mapping (source frame, metres): ``drivable_area`` -> drivable_area (one MultiPolygon
per record) and its boundary rings -> road_edge; ``lane`` -> lane_polygon + lane_centerline
(from ``arcline_path_3``, 0.5 m steps, travel direction); ``lane_connector`` ->
lane_connector (centreline); ``ped_crossing`` -> crosswalk; ``walkway``, ``stop_line``,
``carpark_area`` as named; ``road_divider`` / ``lane_divider`` lines; ``traffic_light`` ->
a point at its line's midpoint. ``road_segment`` / ``road_block`` are covered by drivable_area.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from mdnex.errors import MdnexError

MIN_VERSION = "1.3"
CENTERLINE_STEP_M = 0.5
_POLY_LAYERS = {"ped_crossing": "crosswalk", "walkway": "walkway", "stop_line": "stop_line",
                "carpark_area": "carpark_area"}
_LINE_LAYERS = {"road_divider": "road_divider", "lane_divider": "lane_divider"}


def _segment_signs(shape: str) -> tuple[int, int, int]:
    """Turn sign of the three parts of an arcline path (+1 left, -1 right, 0 straight), as the devkit."""
    first = 1 if shape in ("LRL", "LSL", "LSR") else -1
    mid = 1 if shape == "RLR" else (-1 if shape == "LRL" else 0)
    last = 1 if shape in ("LRL", "LSL", "RSL") else -1
    return first, mid, last


def discretize_arcline(path: dict, step_m: float = CENTERLINE_STEP_M) -> np.ndarray:
    """(K, 2) points along one arcline path (three constant-curvature parts), start to end."""
    x, y, yaw = (float(v) for v in path["start_pose"][:3])
    lengths = [float(v) for v in path["segment_length"]]
    radius = float(path["radius"])
    total = sum(lengths)
    n = max(int(math.ceil(total / step_m)) + 1, 2)
    s_all = np.linspace(0.0, total, n)
    out = np.empty((n, 2))
    start = 0.0
    done = np.zeros(n, bool)
    for sign, length in zip(_segment_signs(str(path["shape"])), lengths):
        k = sign / radius if radius > 0 else 0.0
        sel = (~done) & (s_all <= start + length + 1e-9)
        ds = s_all[sel] - start
        if abs(k) < 1e-9:
            fx, fy = ds, np.zeros_like(ds)
        else:
            fx, fy = np.sin(k * ds) / k, (1.0 - np.cos(k * ds)) / k
        c, s = math.cos(yaw), math.sin(yaw)
        out[sel, 0] = x + c * fx - s * fy
        out[sel, 1] = y + s * fx + c * fy
        done |= sel
        # pose at the end of this part
        if abs(k) < 1e-9:
            ex, ey = length, 0.0
        else:
            ex, ey = math.sin(k * length) / k, (1.0 - math.cos(k * length)) / k
        x, y, yaw = x + c * ex - s * ey, y + s * ex + c * ey, yaw + k * length
        start += length
    if not done.all():
        out[~done] = (x, y)
    return out


class ExpansionMap:
    """A location's vector map as a DataFrame of MAP rows with shapely ``geometry``, plus an STRtree."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            with open(self.path, "rb") as f:
                js = json.load(f)
        except FileNotFoundError:
            raise MdnexError(self.path, "missing map expansion file") from None
        except (OSError, ValueError) as e:
            raise MdnexError(self.path, f"unreadable map expansion JSON ({str(e).splitlines()[0]})") from None
        if not isinstance(js, dict):
            raise MdnexError(self.path, "map expansion is not a JSON object")
        version = str(js.get("version", "1.0"))
        if version < MIN_VERSION:
            raise MdnexError(self.path, f"map expansion version {version} is older than {MIN_VERSION}")
        try:
            self.elements = self._elements(js)
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise MdnexError(self.path, f"malformed map expansion ({type(e).__name__}: {e})") from None
        self.version = version
        geoms = self.elements["geometry"].to_numpy()
        self.tree = shapely.STRtree(geoms)

    def query(self, bbox: tuple[float, float, float, float]) -> pd.DataFrame:
        """Elements meeting a source-frame bbox (minx, miny, maxx, maxy) [m]."""
        idx = np.sort(self.tree.query(shapely.box(*bbox), predicate="intersects"))
        return self.elements.iloc[idx].reset_index(drop=True)

    @staticmethod
    def _elements(js: dict) -> pd.DataFrame:
        nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in js.get("node", [])}
        lines = {r["token"]: r["node_tokens"] for r in js.get("line", [])}
        polys = {r["token"]: r for r in js.get("polygon", [])}

        def ring(tokens):
            return [nodes[t] for t in tokens]

        def polygon(token):
            p = polys[token]
            holes = [ring(h["node_tokens"]) for h in p.get("holes", []) if len(h.get("node_tokens", [])) >= 3]
            g = shapely.Polygon(ring(p["exterior_node_tokens"]), holes)
            return g if g.is_valid else shapely.make_valid(g)

        def line(token):
            pts = ring(lines[token])
            return shapely.LineString(pts) if len(pts) >= 2 else None

        arcs = js.get("arcline_path_3", {}) or {}
        conn = js.get("connectivity", {}) or {}
        rows = []

        def add(eid, layer, geom, source_id, **kw):
            if geom is None or geom.is_empty:
                return
            attrs = kw.pop("attributes", None)
            rows.append({"element_id": eid, "layer": layer, "source_id": source_id, "geometry": geom,
                         "attributes_json": json.dumps(attrs, sort_keys=True) if attrs else None, **kw})

        for r in js.get("drivable_area", []):
            parts = [polygon(t) for t in r.get("polygon_tokens", [])]
            parts = [g for g in shapely.get_parts(np.asarray(parts, dtype=object)) if g.geom_type == "Polygon"]
            if not parts:
                continue
            geom = shapely.MultiPolygon(parts)
            add(r["token"], "drivable_area", geom, r["token"])
            edge = shapely.line_merge(shapely.boundary(geom)) if not geom.is_empty else None
            add(f"{r['token']}:edge", "road_edge", edge, r["token"])
        for layer, lane_type in (("lane", "lane"), ("lane_connector", "connector")):
            for r in js.get(layer, []):
                tok = r["token"]
                topo = conn.get(tok, {})
                kw = dict(lane_type=r.get("lane_type") or lane_type,
                          entry_ids=list(topo.get("incoming", [])), exit_ids=list(topo.get("outgoing", [])))
                path = arcs.get(tok)
                if path:
                    pts = np.concatenate([discretize_arcline(p) for p in path])
                    keep = np.ones(len(pts), bool)
                    keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-6
                    pts = pts[keep]
                    if len(pts) >= 2:
                        add(tok, "lane_centerline" if layer == "lane" else "lane_connector",
                            shapely.LineString(pts), tok, **kw)
                if layer == "lane" and r.get("polygon_token") in polys:
                    add(f"{tok}:surface", "lane_polygon", polygon(r["polygon_token"]), tok,
                        lane_type=kw["lane_type"])
        for src, layer in _POLY_LAYERS.items():
            for r in js.get(src, []):
                attrs = None
                if src == "stop_line":
                    attrs = {"stop_line_type": r.get("stop_line_type"),
                             "traffic_light_tokens": r.get("traffic_light_tokens", []),
                             "ped_crossing_tokens": r.get("ped_crossing_tokens", [])}
                add(r["token"], layer, polygon(r["polygon_token"]), r["token"], attributes=attrs)
        for src, layer in _LINE_LAYERS.items():
            for r in js.get(src, []):
                add(r["token"], layer, line(r["line_token"]), r["token"])
        for r in js.get("traffic_light", []):
            ln = line(r["line_token"])
            if ln is not None:
                add(r["token"], "traffic_light", ln.interpolate(0.5, normalized=True), r["token"],
                    attributes={"traffic_light_type": r.get("traffic_light_type")})
        df = pd.DataFrame(rows, columns=["element_id", "layer", "source_id", "geometry", "attributes_json",
                                         "lane_type", "entry_ids", "exit_ids"])
        for col in ("entry_ids", "exit_ids"):
            df[col] = [v if isinstance(v, list) else [] for v in df[col]]
        return df
