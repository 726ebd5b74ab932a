"""The front camera of synthetic episodes re-rendered at any pose: the closed-loop camera.

An episode converted from ``mdnex synth`` output carries, in ``lineage_json["render"]``, what
the renderer that made its logged images needs (``synth.json["render"]`` of the scene): the
location and synth seed (the town and its static render scene are deterministic in them), the
weather and time of day, the scene clock (``t0_us``), the signal clock shift, the product and
``map_offset_m``. :class:`EpisodeRenderer` rebuilds the town (cached per process) and draws a
frame with :class:`mdnex.synth.camera.Renderer` through the episode's own calibration
(``camera_json``), so closed-loop images come from the same renderer as the logged ones.

Frame chain of a pose or box (x, y, yaw), episode-local -> town::

    source = R(origin_yaw) @ (x, y) + (origin_x, origin_y),  yaw_source = yaw + origin_yaw
    town   = source - map_offset_m     (nuScenes: (0, 0); Waymo segment / WOMD: (4000, 2500))

Scene time of episode frame f (10 Hz grid) = scene time of frame 0 + 0.1 f, where frame 0 is at
``(timestamp_us - t0_us) / 1e6`` for nuScenes, ``(timestamp_us - 50 ms - t0_us) / 1e6`` for Waymo
perception segments (the converter stamps a frame at its pose time, ``timestamp_micros`` + 50 ms)
and ``timestamp_us / 1e6`` for WOMD scenarios (source clock starts at scene time 0). Signal
states: each signalised junction's ``SignalPlan.state(approach, t + signal_clock_s)`` at the
nearest 10 Hz step t, as the simulation that wrote the log computed them.
"""


from __future__ import annotations

import math

import cv2
import numpy as np

from mdnex.constants import DT_S
from mdnex.converters.waymo.perception import POSE_TIME_OFFSET_US
from mdnex.errors import MdnexError
from mdnex.format.records import CameraCalibration
from mdnex.sim.render import render_reference
from mdnex.synth.camera import COLORS, Camera, Renderer, static_scene
from mdnex.synth.nuscenes_map import token
from mdnex.synth.scene import town_for
from mdnex.synth.snapshot import PALETTE
from mdnex.synth.waymo_writer import _hex_id
from mdnex.synth.world import LOCATIONS

PRODUCTS = ("nuscenes", "waymo_segment", "womd")
REQUIRED = ("product", "location", "seed", "weather", "time_of_day", "t0_us", "signal_clock_s", "map_offset_m")
VEHICLE_CAR_MAX_M = 5.8
VEHICLE_TRUCK_MAX_M = 9.5
"""A ``vehicle`` box shorter than this is drawn as a car, then as a truck, else as a bus [m]
(synthetic cars are 4.2-4.9 m, trucks 6.5-8 m, buses 10.5-12 m; Waymo labels do not split them)."""
DEFAULT_HEIGHT_M = {"car": 1.55, "truck": 3.0, "bus": 3.2, "bicycle": 1.7, "pedestrian": 1.75}


def check_reference(ref, where: str) -> dict:
    """The reference, validated (MdnexError naming ``where`` when it cannot drive a renderer)."""
    if not isinstance(ref, dict):
        raise MdnexError(where, "has no render reference (lineage_json.render)")
    missing = [k for k in REQUIRED if k not in ref]
    if missing:
        raise MdnexError(where, f"render reference lacks {', '.join(missing)}")
    if ref["product"] not in PRODUCTS:
        raise MdnexError(where, f"render reference names unknown product {ref['product']!r}")
    if ref["location"] not in LOCATIONS:
        raise MdnexError(where, f"render reference names unknown location {ref['location']!r}")
    off = ref["map_offset_m"]
    try:
        ok = len(off) == 2 and all(math.isfinite(float(v)) for v in off)
        ok = ok and math.isfinite(float(ref["signal_clock_s"])) and int(ref["t0_us"]) >= 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise MdnexError(where, "render reference has a malformed map_offset_m, signal_clock_s or t0_us")
    return ref


_STATIC: dict = {}
_RENDERERS: dict = {}


def _renderer(location: str, seed: int, calib: CameraCalibration, time_of_day: str, weather: str):
    """One renderer per (town, calibration, conditions) and process; the static scene is shared."""
    skey = (location, seed)
    if skey not in _STATIC:
        if len(_STATIC) >= 8:
            _STATIC.clear()
            _RENDERERS.clear()
        # the writers build the town and its render primitives from the synth seed alike
        _STATIC[skey] = static_scene(town_for(location, seed), seed)
    key = (location, seed, calib.to_json(), time_of_day, weather)
    if key not in _RENDERERS:
        E = np.asarray(calib.ego_from_camera, float).reshape(4, 4)
        K = np.array([[calib.fx, 0.0, calib.cx], [0.0, calib.fy, calib.cy], [0.0, 0.0, 1.0]])
        cam = Camera(K=K, R=E[:3, :3].copy(), t=E[:3, 3].copy(), width=int(calib.width_px),
                     height=int(calib.height_px))
        _RENDERERS[key] = Renderer(_STATIC[skey], cam, time_of_day, weather)
    return _RENDERERS[key]


def _kind(agent_class: str, length_m: float) -> str:
    if agent_class == "pedestrian":
        return "pedestrian"
    if agent_class in ("cyclist", "motorcyclist"):
        return "bicycle"
    if agent_class in ("bus", "truck"):
        return agent_class
    if agent_class == "vehicle":
        return "car" if length_m < VEHICLE_CAR_MAX_M else "truck" if length_m < VEHICLE_TRUCK_MAX_M else "bus"
    return "other"


def _synth_ids(ref: dict, source_id: str) -> dict[str, int]:
    """{track_id: synth agent id} of the scene, by the writers' own id schemes (vehicle colours follow the id)."""
    n = int(ref.get("n_tracks") or 0)
    product, seed = ref["product"], int(ref["seed"])
    if product == "nuscenes":
        return {token("nuscenes", seed, "instance", source_id, a): a for a in range(1, n + 1)}
    if product == "waymo_segment":
        return {_hex_id("obj", ref.get("scene", ""), a): a for a in range(1, n + 1)}
    return {str(a): a for a in range(1, n + 1)}


class EpisodeRenderer:
    """Front-camera frames of one synthetic episode at any pose, time and agent state.

    Raises MdnexError (naming the episode) when the episode carries no usable render reference
    or camera calibration, or its town cannot be rebuilt.
    """

    def __init__(self, episode):
        meta = episode.meta
        where = f"episode {episode.episode_id}"
        ref = check_reference(render_reference(meta), where)
        self.ref, self.episode_id = ref, episode.episode_id
        text = meta.get("camera_json")
        try:
            calib = CameraCalibration.from_json(text if isinstance(text, str) else None)
        except (ValueError, TypeError, KeyError) as e:
            raise MdnexError(where, f"unreadable camera_json ({e})") from None
        if calib is None:
            raise MdnexError(where, "has no camera calibration to render with")
        self.calibration = calib
        cam = ref.get("camera") or {}
        self.jpeg_quality = int(cam.get("jpeg_quality", 80))
        o = episode.origin
        self._o = (float(o.x_m), float(o.y_m), float(o.yaw_rad))
        self._off = (float(ref["map_offset_m"][0]), float(ref["map_offset_m"][1]))
        frames = episode.frames(["frame_index", "timestamp_us"])
        if not len(frames):
            raise MdnexError(where, "has no frames")
        self._t0_s = self._scene_time0(ref, int(frames["timestamp_us"].iloc[0]))
        self._clock = float(ref["signal_clock_s"])
        try:
            self.renderer = _renderer(str(ref["location"]), int(ref["seed"]), calib, str(ref["time_of_day"]),
                                      str(ref["weather"]))
        except (ValueError, KeyError, TypeError, IndexError) as e:
            raise MdnexError(where, f"cannot rebuild the synthetic town ({type(e).__name__}: {e})") from None
        town = town_for(str(ref["location"]), int(ref["seed"]))
        self._junctions = [(j.id, j.signal, len(j.approaches)) for j in town.junctions if j.control == "signal"]
        self._agents_table = episode.agents(["frame_index", "track_id", "agent_class", "x_m", "y_m", "yaw_rad",
                                             "length_m", "width_m", "height_m", "valid"])
        self._style = self._styles(self._agents_table, _synth_ids(ref, str(meta.get("source_id", ""))))

    # --- clocks and frames -------------------------------------------------------------------
    @staticmethod
    def _scene_time0(ref: dict, ts0_us: int) -> float:
        product, t0 = ref["product"], int(ref["t0_us"])
        if product == "nuscenes":
            return (ts0_us - t0) / 1e6
        if product == "waymo_segment":
            return (ts0_us - POSE_TIME_OFFSET_US - t0) / 1e6
        return ts0_us / 1e6

    def scene_time_s(self, frame_index: int) -> float:
        """Scene time [s] of an episode frame (simulated frames keep the 10 Hz grid)."""
        return self._t0_s + DT_S * float(frame_index)

    def signals(self, frame_index: int) -> dict:
        """{(junction, approach): 0 red / 1 yellow / 2 green} at the frame's nearest 10 Hz scene step."""
        t = round(self.scene_time_s(frame_index) / DT_S) * DT_S + self._clock
        out = {}
        for jid, plan, na in self._junctions:
            st = plan.state(np.arange(na), t)
            out.update({(jid, a): int(st[a]) for a in range(na)})
        return out

    def to_town(self, x, y, yaw):
        """Episode-local (x, y, yaw) -> town frame (arrays broadcast)."""
        ox, oy, oyaw = self._o
        c, s = math.cos(oyaw), math.sin(oyaw)
        x, y = np.asarray(x, float), np.asarray(y, float)
        return (ox + c * x - s * y - self._off[0], oy + s * x + c * y - self._off[1],
                np.asarray(yaw, float) + oyaw)

    def from_town(self, x, y, yaw):
        """Town frame (x, y, yaw) -> episode-local, the inverse of :meth:`to_town` (arrays broadcast)."""
        ox, oy, oyaw = self._o
        c, s = math.cos(oyaw), math.sin(oyaw)
        dx, dy = np.asarray(x, float) + self._off[0] - ox, np.asarray(y, float) + self._off[1] - oy
        return c * dx + s * dy, -s * dx + c * dy, np.asarray(yaw, float) - oyaw

    # --- agents ------------------------------------------------------------------------------
    @staticmethod
    def _styles(agents, ids: dict[str, int]) -> dict:
        out = {}
        if agents is None or not len(agents):
            return out
        stats = agents.assign(track_id=agents["track_id"].astype(str)).groupby("track_id", sort=False).agg(
            height=("height_m", "median"), cls=("agent_class", "first"), length=("length_m", "median"))
        for tid, row in stats.iterrows():
            length, h = float(row["length"]), float(row["height"])
            kind = _kind(str(row["cls"]), length if np.isfinite(length) else 4.5)
            height = h if np.isfinite(h) and h > 0 else DEFAULT_HEIGHT_M.get(kind, 1.5)
            aid = ids.get(tid)
            out[tid] = (kind, height, None if aid is None else PALETTE[aid % len(PALETTE)])
        return out

    def logged_agents(self, frame_index: int) -> tuple[np.ndarray, list[str]]:
        """The logged agent boxes (N, 5) episode-local x, y, yaw, length, width at a frame, and their track ids."""
        a = self._agents_table
        if a is None or not len(a):
            return np.zeros((0, 5)), []
        rows = a[(a["frame_index"] == int(frame_index)) & a["valid"].fillna(True).astype(bool)]
        boxes = rows[["x_m", "y_m", "yaw_rad", "length_m", "width_m"]].to_numpy(np.float64)
        ok = np.isfinite(boxes).all(1)
        return boxes[ok], [str(t) for t, k in zip(rows["track_id"], ok) if k]

    # --- frames ------------------------------------------------------------------------------
    def render(self, frame_index: int, pose, boxes=None, track_ids=None) -> np.ndarray:
        """BGR frame (H, W, 3) uint8 at ``pose`` = episode-local rear-axle (x, y, yaw) and simulated frame
        ``frame_index``; ``boxes`` (N, 5) episode-local centre x, y, yaw, length, width of the agents
        (``track_ids`` name them: their class, height and colour come from the agents table); None
        draws the logged agents of the frame. The array is the renderer's buffer, valid until the
        next call."""
        if boxes is None:
            boxes, track_ids = self.logged_agents(frame_index)
        boxes = np.asarray(boxes, float).reshape(-1, 5)
        track_ids = list(track_ids) if track_ids is not None else [""] * len(boxes)
        ex, ey, eyaw = self.to_town(pose[0], pose[1], pose[2])
        n = len(boxes)
        agents = np.zeros((n, 7))
        kinds, colors = [], np.zeros((n, 3))
        if n:
            ax, ay, ayaw = self.to_town(boxes[:, 0], boxes[:, 1], boxes[:, 2])
            agents[:, 0], agents[:, 1], agents[:, 3] = ax, ay, ayaw
            agents[:, 4], agents[:, 5] = boxes[:, 3], boxes[:, 4]
            for k, tid in enumerate(track_ids):
                kind, height, col = self._style.get(str(tid), ("other", 1.5, None))
                kinds.append(kind)
                agents[k, 6] = height
                if col is not None:
                    colors[k] = col
                else:
                    colors[k] = COLORS.get(kind, (128, 128, 128))
        r = self.renderer
        return r.render((float(ex), float(ey), float(eyaw)), agents, kinds, self.signals(frame_index),
                        colors if n else None, out=r.frame_buffer())

    def encode(self, image: np.ndarray) -> bytes:
        """JPEG bytes encoded as the writers encode the logged frames."""
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise MdnexError(f"episode {self.episode_id}", "JPEG encoding of a rendered frame failed")
        return buf.tobytes()

    def jpeg(self, frame_index: int, pose, boxes=None, track_ids=None) -> bytes:
        """:meth:`render` as JPEG bytes."""
        return self.encode(self.render(frame_index, pose, boxes, track_ids))


__all__ = ["EpisodeRenderer", "check_reference"]
