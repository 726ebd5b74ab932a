"""Export an episode to MCAP with the Foxglove protobuf schemas (opens in Foxglove Studio).

Topics (log time = frame timestamp):
  /camera/front  foxglove.CompressedImage  JPEG bytes as stored
  /bev           foxglove.CompressedImage  PNG rendering of the stored BEV crop
  /tf            foxglove.FrameTransform   "map" (episode-local ENU) -> "ego" (rear axle)
  /agents        foxglove.SceneUpdate      agent boxes in "map"
  /route         foxglove.SceneUpdate      route polyline + waypoints in "map" (first frame)
  /actions       JSON (jsonschema)         expert action stream: steer_rad, speed_norm, speed_cmd_mps
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from mdnex.io.atomic import write_bytes_atomic
from mdnex.io.reader import Episode

ACTION_SCHEMA = {
    "type": "object", "title": "mdnex.Action",
    "properties": {"frame_index": {"type": "integer"}, "steer_rad": {"type": "number"},
                   "speed_norm": {"type": "number"}, "speed_cmd_mps": {"type": "number"}},
}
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


def _quat(yaw: float):
    return {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}


class _Channels:
    def __init__(self, writer: Writer):
        self.w = writer
        self.ids: dict[str, int] = {}

    def proto(self, topic: str, msg, t_us: int) -> None:
        if topic not in self.ids:
            sid = register_schema(self.w, type(msg))
            self.ids[topic] = self.w.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        self._add(topic, msg.SerializeToString(), t_us)

    def json(self, topic: str, obj: dict, t_us: int) -> None:
        if topic not in self.ids:
            sid = self.w.register_schema(name=ACTION_SCHEMA["title"], encoding="jsonschema",
                                         data=json.dumps(ACTION_SCHEMA).encode())
            self.ids[topic] = self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._add(topic, json.dumps(obj).encode(), t_us)

    def _add(self, topic: str, data: bytes, t_us: int) -> None:
        self.w.add_message(self.ids[topic], log_time=int(t_us) * 1000, data=data, publish_time=int(t_us) * 1000)


def export_episode(ep: Episode, out: str | Path) -> dict[str, int]:
    """Write ``out`` (atomically). Returns message counts per topic."""
    import io

    buf = io.BytesIO()
    writer = Writer(buf, compression=CompressionType.ZSTD)
    writer.start(profile="", library="mdnex")
    ch = _Channels(writer)
    fr = ep.frames()
    ts = fr["timestamp_us"].to_numpy()
    counts = dict.fromkeys(("/camera/front", "/bev", "/tf", "/agents", "/route", "/actions"), 0)

    for _, r in fr.iterrows():
        t = int(r.timestamp_us)
        ch.proto("/tf", FrameTransform(timestamp=_stamp(t), parent_frame_id="map", child_frame_id="ego",
                                       translation={"x": r.x_m, "y": r.y_m, "z": r.z_m},
                                       rotation=_quat(r.yaw_rad)), t)
        ch.json("/actions", {"frame_index": int(r.frame_index), "steer_rad": float(r.steer_rad),
                             "speed_norm": float(r.speed_norm), "speed_cmd_mps": float(r.speed_cmd_mps)}, t)
        counts["/tf"] += 1
        counts["/actions"] += 1

    for fi, jpeg in sorted(ep.camera_jpeg().items()):
        t = int(ts[fi])
        ch.proto("/camera/front", CompressedImage(timestamp=_stamp(t), frame_id="camera_front",
                                                  data=jpeg, format="jpeg"), t)
        counts["/camera/front"] += 1

    idx, _ = ep.bev_blobs()
    if len(idx):
        bev = ep.bev()
        for fi, layers in zip(idx, bev):
            ok, png = cv2.imencode(".png", render_bev(layers))
            t = int(ts[fi])
            ch.proto("/bev", CompressedImage(timestamp=_stamp(t), frame_id="ego", data=png.tobytes(),
                                             format="png"), t)
            counts["/bev"] += 1

    agents = ep.agents()
    if len(agents):
        agents = agents[agents["valid"]]
        for fi, grp in agents.groupby("frame_index", sort=True):
            t = int(ts[fi])
            ents = [SceneEntity(timestamp=_stamp(t), frame_id="map", id=str(a.track_id),
                                lifetime=Duration(nanos=150_000_000),
                                cubes=[CubePrimitive(pose={"position": {"x": a.x_m, "y": a.y_m, "z": a.z_m},
                                                           "orientation": _quat(a.yaw_rad)},
                                                     size={"x": a.length_m, "y": a.width_m, "z": a.height_m},
                                                     color=Color(r=0.9, g=0.5, b=0.1, a=0.8))])
                    for a in grp.itertuples()]
            ch.proto("/agents", SceneUpdate(entities=ents), t)
            counts["/agents"] += 1

    route = ep.route()
    if len(route):
        pts = [Point3(x=float(x), y=float(y), z=0.0) for x, y in zip(fr["x_m"], fr["y_m"])]
        line = LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.3, points=pts,
                             color=Color(r=0.9, g=0.1, b=0.9, a=1.0))
        ent = SceneEntity(timestamp=_stamp(int(ts[0])), frame_id="map", id="route", lines=[line])
        ch.proto("/route", SceneUpdate(entities=[ent]), int(ts[0]))
        counts["/route"] += 1

    writer.finish()
    write_bytes_atomic(Path(out), buf.getvalue())
    return counts
