"""MCAP export as a Foxglove scene: camera at capture time, /map, /signals, /can, log-time order.

The episode is generated here (episode_factory plus a -35 ms camera offset, CAN columns, signal
states and more map layers) and every topic is read back through the ``mcap`` readers with the
protobuf decoder of ``mcap-protobuf-support`` and a JSON decoder checking the JSON schemas.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import shapely
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

import mdnex
from mdnex.io.mcap_export import export_episode
from mdnex.io.writer import DatasetWriter

N, OFFSET_US, N_NO_CAN, N_SIGNAL = 60, -35_000, 5, 40
STOP_XY = (30.0, -2.0)


class JsonSchemaDecoder(DecoderFactory):
    """Decodes ``json`` messages of ``jsonschema`` channels, checking keys and value types."""

    TYPES = {"integer": int, "number": (int, float), "boolean": bool, "string": str, "null": type(None)}

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json" or schema is None or schema.encoding != "jsonschema":
            return None
        props = json.loads(schema.data)["properties"]

        def decode(data: bytes) -> dict:
            obj = json.loads(data)
            assert set(obj) == set(props), (schema.name, set(obj) ^ set(props))
            for k, v in obj.items():
                types = props[k]["type"] if isinstance(props[k]["type"], list) else [props[k]["type"]]
                assert any(isinstance(v, self.TYPES[t]) and not (t != "boolean" and isinstance(v, bool))
                           for t in types), (schema.name, k, v)
            return obj

        return decode


def _scene_episode(tmp_path):
    from episode_factory import make_episode

    ep = make_episode("ep-scene", n=N, seed=0)
    fr, cam = ep.tables["frames"], ep.tables["camera"]
    fr["image_offset_us"] = OFFSET_US
    cam["timestamp_us"] = fr["timestamp_us"] + OFFSET_US
    can = np.arange(N) >= N_NO_CAN
    fr["can_speed_mps"] = np.where(can, fr["speed_mps"], np.nan)
    fr["can_steering_wheel_rad"] = np.where(can, 15.0 * fr["steer_rad"], np.nan)
    fr["can_brake"] = np.where(can, 0.0, np.nan)
    fr["can_throttle"] = np.where(can, 0.2, np.nan)
    fr["can_left_signal"] = pd.array(np.where(can, np.arange(N) % 2 == 0, None), dtype="boolean")
    fr["can_right_signal"] = pd.array(np.where(can, False, None), dtype="boolean")
    fr["can_interpolated"] = False
    ep.tables["signals"] = pd.DataFrame({
        "frame_index": np.arange(N_SIGNAL, dtype=np.int32), "lane_id": "lane-0",
        "state": ["red"] * 20 + ["green"] * (N_SIGNAL - 20), "stop_x_m": STOP_XY[0], "stop_y_m": STOP_XY[1]})
    extra = {"cw-0": ("crosswalk", shapely.Polygon([(20, -4), (24, -4), (24, 4), (20, 4)])),
             "edge-0": ("road_edge", shapely.LineString([(0, -6), (40, -6), (60, -5)])),
             "div-0": ("lane_divider", shapely.LineString([(0, 2), (40, 2)])),
             "stop-0": ("stop_sign", shapely.Point(STOP_XY))}
    m = ep.tables["map"]
    ep.tables["map"] = pd.concat([m, pd.DataFrame({
        "element_id": list(extra), "layer": [v[0] for v in extra.values()], "source_id": list(extra),
        "geometry_wkb": [shapely.to_wkb(v[1]) for v in extra.values()]})], ignore_index=True)
    w = DatasetWriter(tmp_path / "ds", command="test")
    w.write_item("item-0", [ep])
    w.finalize()
    return mdnex.open_dataset(tmp_path / "ds").episode("ep-scene")


@pytest.fixture
def exported(tmp_path):
    ep = _scene_episode(tmp_path)
    out = tmp_path / "scene.mcap"
    return ep, out, export_episode(ep, out)


def _read_all(path):
    """(topic, schema name, log_time ns, decoded) in file order, through the indexed reader."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), JsonSchemaDecoder()])
        summary = reader.get_summary()
        msgs = [(c.topic, s.name, m.log_time, d)
                for s, c, m, d in reader.iter_decoded_messages(log_time_order=False)]
    return summary, msgs


def test_every_topic_decodes_in_log_time_order(exported):
    ep, out, counts = exported
    summary, msgs = _read_all(out)
    expected = {"/tf": N, "/actions": N, "/camera/front": N, "/bev": N, "/agents": N, "/route": 1,
                "/map": 1, "/signals": N_SIGNAL, "/can": N - N_NO_CAN}
    seen = {}
    for topic, _, _, _ in msgs:
        seen[topic] = seen.get(topic, 0) + 1
    assert seen == expected and {k: v for k, v in counts.items() if v} == expected
    stats = summary.statistics.channel_message_counts
    assert {summary.channels[cid].topic: n for cid, n in stats.items()} == expected
    log_times = [t for _, _, t, _ in msgs]
    assert all(np.diff(log_times) >= 0), "messages are not in log-time order"
    with open(out, "rb") as f:  # the streaming (non-seeking) reader sees the same order
        stream = [r.log_time for r in StreamReader(f).records if type(r).__name__ == "Message"]
    assert stream == log_times
    schema_of = {}
    for topic, name, _, d in msgs:
        schema_of.setdefault(topic, name)
        if name.startswith("foxglove."):
            assert d.DESCRIPTOR.full_name == name
    assert schema_of == {"/tf": "foxglove.FrameTransform", "/actions": "mdnex.Action",
                         "/camera/front": "foxglove.CompressedImage", "/bev": "foxglove.CompressedImage",
                         "/agents": "foxglove.SceneUpdate", "/route": "foxglove.SceneUpdate",
                         "/map": "foxglove.SceneUpdate", "/signals": "foxglove.SceneUpdate", "/can": "mdnex.Can"}


def test_camera_at_capture_time(exported):
    ep, out, _ = exported
    _, msgs = _read_all(out)
    fr = ep.frames()
    jpeg = ep.camera_jpeg()
    cams = [(t, d) for topic, _, t, d in msgs if topic == "/camera/front"]
    for i, (t, img) in enumerate(cams):
        capture_us = int(fr["timestamp_us"].iloc[i]) + OFFSET_US
        assert t == capture_us * 1000
        assert img.timestamp.seconds * 1_000_000 + img.timestamp.nanos // 1000 == capture_us
        assert img.data == jpeg[i] and img.format == "jpeg"
    # The first message of the file is the first image (35 ms before frame 0); /map and /route
    # are published at that time so the scene is there from the start.
    assert msgs[0][2] == cams[0][0]
    assert {topic for topic, _, t, _ in msgs if t == cams[0][0]} >= {"/map", "/route", "/camera/front"}


def test_map_entities(exported):
    ep, out, _ = exported
    _, msgs = _read_all(out)
    (su,) = [d for topic, _, _, d in msgs if topic == "/map"]
    ents = {e.id: e for e in su.entities}
    geoms = ep.map_geometries()
    assert set(ents) == {f"{r.layer}/{r.element_id}" for r in geoms.itertuples()}
    for r in geoms.itertuples():
        e = ents[f"{r.layer}/{r.element_id}"]
        assert e.frame_id == "map" and {kv.key: kv.value for kv in e.metadata}["layer"] == r.layer
        if r.geometry.geom_type == "LineString":
            (line,) = e.lines
            assert [(p.x, p.y) for p in line.points] == [tuple(c) for c in np.asarray(r.geometry.coords)]
        elif r.geometry.geom_type == "Polygon":
            (tri,) = e.triangles
            p = np.array([(q.x, q.y) for q in tri.points]).reshape(-1, 3, 2)
            u, v = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
            area = 0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]).sum()
            assert area == pytest.approx(r.geometry.area, rel=1e-6)
            assert e.lines[0].type == e.lines[0].LINE_LOOP
        else:
            (sph,) = e.spheres
            assert (sph.pose.position.x, sph.pose.position.y) == STOP_XY


def test_signals_and_can(exported):
    ep, out, _ = exported
    _, msgs = _read_all(out)
    fr = ep.frames()
    sig = [(t, d) for topic, _, t, d in msgs if topic == "/signals"]
    for i, (t, su) in enumerate(sig):
        assert t == int(fr["timestamp_us"].iloc[i]) * 1000
        (e,) = su.entities
        meta = {kv.key: kv.value for kv in e.metadata}
        assert meta == {"lane_id": "lane-0", "state": "red" if i < 20 else "green"}
        (sph,) = e.spheres
        assert (sph.pose.position.x, sph.pose.position.y) == STOP_XY
        assert (sph.color.r > sph.color.g) == (i < 20)
    can = [(t, d) for topic, _, t, d in msgs if topic == "/can"]
    assert [d["frame_index"] for _, d in can] == list(range(N_NO_CAN, N))
    for t, d in can:
        row = fr.iloc[d["frame_index"]]
        assert t == int(row.timestamp_us) * 1000
        assert d["can_speed_mps"] == row.can_speed_mps and d["can_left_signal"] == bool(row.can_left_signal)
        assert d["can_throttle"] == pytest.approx(0.2) and d["can_interpolated"] is False
