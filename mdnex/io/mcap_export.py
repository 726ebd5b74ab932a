"""Export an episode to MCAP with the Foxglove protobuf schemas (opens in Foxglove Studio as a scene).

All messages are written in global log-time order. Log time [ns] = frame timestamp, except
camera images (capture time ``camera.timestamp_us`` = frame time + ``frames.image_offset_us``)
and the static /map and /route (the first log time of the file).

Topics:
  /camera/front  foxglove.CompressedImage  JPEG bytes as stored, at capture time
  /bev           foxglove.CompressedImage  PNG rendering of the stored BEV crop
  /tf            foxglove.FrameTransform   "map" (episode-local ENU) -> "ego" (rear axle)
  /agents        foxglove.SceneUpdate      agent boxes in "map"
  /route         foxglove.SceneUpdate      route polyline in "map" (once)
  /map           foxglove.SceneUpdate      one entity per map element in "map" (once): lines as
                                           LINE_STRIP, polygons as triangle fill + LINE_LOOP,
                                           points as 1 m spheres; id "<layer>/<element_id>"
  /signals       foxglove.SceneUpdate      per frame with signals: a 1 m sphere at each stop
                                           point, coloured by state; metadata lane_id, state
  /can           JSON (jsonschema mdnex.Can)     frame_index + the ``can_*`` frame columns
                                                 (null where absent), frames with any CAN value
  /actions       JSON (jsonschema mdnex.Action)  expert action stream: steer_rad, speed_norm, speed_cmd_mps
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import shapely
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from google.protobuf.duration_pb2 import Duration
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from mdnex.format import schema as S
from mdnex.io.atomic import write_bytes_atomic
from mdnex.io.reader import Episode

ACTION_SCHEMA = {
    "type": "object", "title": "mdnex.Action",
    "properties": {"frame_index": {"type": "integer"}, "steer_rad": {"type": "number"},
                   "speed_norm": {"type": "number"}, "speed_cmd_mps": {"type": "number"}},
}
CAN_FIELDS = tuple(f for f in S.FRAMES if f.name.startswith("can_"))
CAN_SCHEMA = {
    "type": "object", "title": "mdnex.Can",
    "description": "Raw CAN values of one frame (units as in the frames table: rad, m/s); null where absent",
    "properties": {"frame_index": {"type": "integer"},
                   **{f.name: {"type": ["boolean" if pa.types.is_boolean(f.type) else "number", "null"]}
                      for f in CAN_FIELDS}},
}
JSON_SCHEMAS = {"/actions": ACTION_SCHEMA, "/can": CAN_SCHEMA}
TOPICS = ("/camera/front", "/bev", "/tf", "/agents", "/route", "/map", "/signals", "/can", "/actions")
# RGBA of map layers and signal states in Foxglove
_LAYER_RGBA = {"lane_centerline": (0.3, 0.6, 1.0, 1.0), "lane_polygon": (0.35, 0.35, 0.4, 0.25),
               "lane_connector": (0.3, 0.6, 1.0, 0.6), "drivable_area": (0.25, 0.25, 0.25, 0.35),
               "road_edge": (0.9, 0.9, 0.9, 1.0), "road_divider": (1.0, 0.85, 0.0, 1.0),
               "lane_divider": (1.0, 1.0, 1.0, 0.8), "crosswalk": (1.0, 1.0, 1.0, 0.5),
               "walkway": (0.6, 0.5, 0.4, 0.4), "stop_line": (1.0, 0.0, 0.0, 0.6), "stop_sign": (1.0, 0.0, 0.0, 1.0),
               "traffic_light": (1.0, 0.6, 0.0, 1.0), "speed_bump": (1.0, 0.5, 0.0, 0.6),
               "driveway": (0.5, 0.5, 0.4, 0.4), "carpark_area": (0.4, 0.4, 0.5, 0.3)}
_SIGNAL_RGBA = {"red": (1.0, 0.0, 0.0, 1.0), "yellow": (1.0, 0.8, 0.0, 1.0), "green": (0.0, 0.9, 0.2, 1.0),
                "flashing_red": (1.0, 0.0, 0.0, 0.5), "flashing_yellow": (1.0, 0.8, 0.0, 0.5)}
_GREY = (0.6, 0.6, 0.6, 0.8)
_FRAME_LIFETIME = Duration(nanos=150_000_000)
"""Per-frame entities (agents, signals) expire after 1.5 frames unless updated."""
# BGR colours of the BEV layers when rendered for viewing (later layers drawn on top)
_BEV_COLOURS = np.array([[60, 60, 60], [90, 90, 90], [0, 200, 255], [255, 255, 255], [0, 0, 255],
                         [255, 255, 0], [128, 0, 128], [0, 255, 255], [0, 0, 255], [0, 255, 255],
                         [0, 255, 0], [0, 0, 200], [255, 0, 255], [200, 200, 0], [0, 128, 255],
                         [255, 128, 0]], np.uint8)


def render_bev(bev: np.ndarray) -> np.ndarray:
    """(C, H, W) {0,1} layers -> (H, W, 3) BGR image for viewing."""
    img = np.zeros(bev.shape[1:] + (3,), np.uint8)
    for k in range(bev.shape[0]):
        img[bev[k].astype(bool)] = _BEV_COLOURS[k % len(_BEV_COLOURS)]
    return img


def _stamp(t_us: int) -> Timestamp:
    return Timestamp(seconds=int(t_us // 1_000_000), nanos=int(t_us % 1_000_000) * 1000)


def _quat(yaw: float) -> dict[str, float]:
    """Quaternion of a yaw [rad] about +z."""
    return {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _points(xy: np.ndarray, z_m: float = 0.0) -> list[Point3]:
    """(N, 2+) episode-local coordinates [m] -> Point3 list at height ``z_m`` [m]."""
    return [Point3(x=float(x), y=float(y), z=z_m) for x, y in np.asarray(xy)[:, :2]]


def _triangles(poly: shapely.Geometry) -> np.ndarray:
    """(3K, 2) vertices [m] of a triangulation of a polygon (holes respected)."""
    if hasattr(shapely, "constrained_delaunay_triangles"):  # shapely >= 2.1
        tris = shapely.get_parts(shapely.constrained_delaunay_triangles(poly))
    else:
        tris = shapely.get_parts(shapely.delaunay_triangles(poly))
        tris = tris[shapely.within(shapely.centroid(tris), poly)]
    if not len(tris):
        return np.zeros((0, 2))
    return shapely.get_coordinates(tris).reshape(len(tris), 4, 2)[:, :3].reshape(-1, 2)


def _map_entity(eid: str, layer: str, geom: shapely.Geometry | None, t_us: int) -> SceneEntity:
    """One map element as a SceneEntity in "map" (z = 0): lines, filled polygons, points."""
    col = _color(_LAYER_RGBA.get(layer, _GREY))
    ent = SceneEntity(timestamp=_stamp(t_us), frame_id="map", id=f"{layer}/{eid}",
                      metadata=[KeyValuePair(key="layer", value=layer), KeyValuePair(key="element_id", value=eid)])
    for part in shapely.get_parts(geom):
        if part.is_empty:
            continue
        if part.geom_type == "LineString":
            ent.lines.append(LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.15,
                                           points=_points(part.coords), color=col))
        elif part.geom_type == "Polygon":
            tri = _triangles(part if part.is_valid else shapely.make_valid(part))
            if len(tri):
                ent.triangles.append(TriangleListPrimitive(points=_points(tri), color=col))
            ent.lines.append(LinePrimitive(type=LinePrimitive.LINE_LOOP, thickness=0.1,
                                           points=_points(part.exterior.coords[:-1]), color=col))
        elif part.geom_type == "Point":
            ent.spheres.append(SpherePrimitive(pose={"position": {"x": part.x, "y": part.y, "z": 0.0}},
                                               size={"x": 1.0, "y": 1.0, "z": 1.0}, color=col))
    return ent


def _json_value(v: object) -> bool | float | None:
    """A frames cell as JSON: None for null/NaN, else bool or float."""
    if v is None or pd.isna(v):
        return None
    return bool(v) if isinstance(v, (bool, np.bool_)) else float(v)


class _Channels:
    """Registers a schema + channel per topic on first use and writes messages."""

    def __init__(self, writer: Writer):
        self.w = writer
        self.ids: dict[str, int] = {}

    def write(self, topic: str, msg: Message | dict, t_us: int) -> None:
        """Write a protobuf message, or a dict as JSON under the topic's JSON schema; ``t_us`` [us]."""
        if topic not in self.ids:
            if isinstance(msg, dict):
                sch = JSON_SCHEMAS[topic]
                sid = self.w.register_schema(name=sch["title"], encoding="jsonschema", data=json.dumps(sch).encode())
                self.ids[topic] = self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            else:
                sid = register_schema(self.w, type(msg))
                self.ids[topic] = self.w.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        data = json.dumps(msg).encode() if isinstance(msg, dict) else msg.SerializeToString()
        self.w.add_message(self.ids[topic], log_time=int(t_us) * 1000, data=data, publish_time=int(t_us) * 1000)


def _frame_messages(ep: Episode, fr: pd.DataFrame) -> list[tuple[int, str, Message | dict]]:
    """(log time [us], topic, message) of every time-varying topic, not yet sorted."""
    ts = fr["timestamp_us"].to_numpy()
    out: list[tuple[int, str, Message | dict]] = []
    can = fr[[f.name for f in CAN_FIELDS]]
    has_can = can.drop(columns="can_interpolated", errors="ignore").notna().any(axis=1).to_numpy()
    for i, r in enumerate(fr.itertuples()):
        t = int(r.timestamp_us)
        out.append((t, "/tf", FrameTransform(timestamp=_stamp(t), parent_frame_id="map", child_frame_id="ego",
                                             translation={"x": r.x_m, "y": r.y_m, "z": r.z_m},
                                             rotation=_quat(r.yaw_rad))))
        out.append((t, "/actions", {"frame_index": int(r.frame_index), "steer_rad": float(r.steer_rad),
                                    "speed_norm": float(r.speed_norm), "speed_cmd_mps": float(r.speed_cmd_mps)}))
        if has_can[i]:
            out.append((t, "/can", {"frame_index": int(r.frame_index),
                                    **{k: _json_value(v) for k, v in can.iloc[i].items()}}))

    cam = ep.table("camera", ["timestamp_us", "jpeg"])
    for t, jpeg in zip(cam.column("timestamp_us").to_pylist(), cam.column("jpeg").to_pylist()):
        out.append((int(t), "/camera/front", CompressedImage(timestamp=_stamp(int(t)), frame_id="camera_front",
                                                             data=jpeg, format="jpeg")))

    idx, _ = ep.bev_blobs()
    if len(idx):
        for fi, layers in zip(idx, ep.bev()):
            ok, png = cv2.imencode(".png", render_bev(layers))
            t = int(ts[fi])
            out.append((t, "/bev", CompressedImage(timestamp=_stamp(t), frame_id="ego", data=png.tobytes(),
                                                   format="png")))

    agents = ep.agents()
    agents = agents[agents["valid"]]
    for fi, grp in agents.groupby("frame_index", sort=True):
        t = int(ts[fi])
        ents = [SceneEntity(timestamp=_stamp(t), frame_id="map", id=str(a.track_id), lifetime=_FRAME_LIFETIME,
                            cubes=[CubePrimitive(pose={"position": {"x": a.x_m, "y": a.y_m, "z": a.z_m},
                                                       "orientation": _quat(a.yaw_rad)},
                                                 size={"x": a.length_m, "y": a.width_m, "z": a.height_m},
                                                 color=Color(r=0.9, g=0.5, b=0.1, a=0.8))])
                for a in grp.itertuples()]
        out.append((t, "/agents", SceneUpdate(entities=ents)))

    sig = ep.signals()
    sig = sig[np.isfinite(sig["stop_x_m"]) & np.isfinite(sig["stop_y_m"])]
    for fi, grp in sig.groupby("frame_index", sort=True):
        t = int(ts[fi])
        ents = [SceneEntity(timestamp=_stamp(t), frame_id="map", id=f"signal/{s.lane_id}", lifetime=_FRAME_LIFETIME,
                            metadata=[KeyValuePair(key="lane_id", value=str(s.lane_id)),
                                      KeyValuePair(key="state", value=str(s.state))],
                            spheres=[SpherePrimitive(pose={"position": {"x": s.stop_x_m, "y": s.stop_y_m, "z": 1.0}},
                                                     size={"x": 1.0, "y": 1.0, "z": 1.0},
                                                     color=_color(_SIGNAL_RGBA.get(s.state, _GREY)))])
                for s in grp.itertuples()]
        out.append((t, "/signals", SceneUpdate(entities=ents)))
    return out


def export_episode(ep: Episode, out: str | Path) -> dict[str, int]:
    """Write ``out`` (atomically), messages in log-time order. Returns message counts per topic."""
    fr = ep.frames()
    msgs = _frame_messages(ep, fr)
    t0 = min([t for t, _, _ in msgs], default=int(fr["timestamp_us"].iloc[0]) if len(fr) else 0)
    static: list[tuple[int, str, Message | dict]] = []
    geoms = ep.map_geometries()
    if len(geoms):
        ents = [_map_entity(str(r.element_id), str(r.layer), r.geometry, t0) for r in geoms.itertuples()]
        static.append((t0, "/map", SceneUpdate(entities=ents)))
    if len(ep.route()):
        line = LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.3, points=_points(fr[["x_m", "y_m"]]),
                             color=Color(r=0.9, g=0.1, b=0.9, a=1.0))
        static.append((t0, "/route", SceneUpdate(entities=[SceneEntity(timestamp=_stamp(t0), frame_id="map",
                                                                        id="route", lines=[line])])))
    buf = io.BytesIO()
    writer = Writer(buf, compression=CompressionType.ZSTD)
    writer.start(profile="", library="mdnex")
    ch = _Channels(writer)
    counts = dict.fromkeys(TOPICS, 0)
    for t, topic, msg in sorted(static + msgs, key=lambda m: m[0]):  # stable: static first at t0
        ch.write(topic, msg, t)
        counts[topic] += 1
    writer.finish()
    write_bytes_atomic(Path(out), buf.getvalue())
    return counts
