"""MCAP export reads back with ``mcap`` and matches the Parquet rows."""

from __future__ import annotations

import json

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

import mdnex
from mdnex.io.mcap_export import export_episode


def test_mcap_round_trip(tiny_dataset, tmp_path):
    ep = mdnex.open_dataset(tiny_dataset).episode("ep-0000")
    out = tmp_path / "ep.mcap"
    counts = export_episode(ep, out)
    fr = ep.frames()
    jpegs = ep.camera_jpeg()
    agents = ep.agents()
    seen = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        assert {"foxglove.CompressedImage", "foxglove.FrameTransform", "foxglove.SceneUpdate"} <= schemas
        for _schema, channel, msg in reader.iter_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == "/tf":
                tf = FrameTransform.FromString(msg.data)
                i = int(np.searchsorted(fr["timestamp_us"].to_numpy(), msg.log_time // 1000))
                assert tf.translation.x == fr["x_m"].iloc[i] and tf.translation.y == fr["y_m"].iloc[i]
                assert abs(2 * np.arctan2(tf.rotation.z, tf.rotation.w) - fr["yaw_rad"].iloc[i]) < 1e-9
            elif channel.topic == "/camera/front":
                img = CompressedImage.FromString(msg.data)
                i = int(np.searchsorted(fr["timestamp_us"].to_numpy(), msg.log_time // 1000))
                assert img.format == "jpeg" and img.data == jpegs[i]
            elif channel.topic == "/agents":
                i = int(np.searchsorted(fr["timestamp_us"].to_numpy(), msg.log_time // 1000))
                su = SceneUpdate.FromString(msg.data)
                row = agents[(agents.frame_index == i) & agents.valid].iloc[0]
                assert su.entities[0].cubes[0].pose.position.x == row.x_m
            elif channel.topic == "/actions":
                a = json.loads(msg.data)
                assert a["steer_rad"] == fr["steer_rad"].iloc[a["frame_index"]]
    assert seen == {k: v for k, v in counts.items() if v}
    assert seen["/tf"] == len(fr) and seen["/camera/front"] == len(jpegs)
