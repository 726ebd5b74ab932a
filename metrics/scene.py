"""The metric core's view of one episode: plain arrays, built once from the episode tables.

Everything is episode-local ENU at the episode's 10 Hz frames. The simulator adapts a
stored episode through :func:`scene_from_tables`; tests and benchmarks may build the
tables in memory. The log-side checks (where the *logged* ego already breaks a rule) are
precomputed here so the rollout can tag those steps ``log_inconsistent`` instead of
blaming the model for map or log errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import shapely

from mdnex.geometry.boxes import box_corners, obb_overlap, rear_axle_to_box
from mdnex.geometry.navroute import ROUTE_FALLBACK_TAG, NavRoute, navigation_route
from mdnex.geometry.route import path_stations, project_stations
from mdnex.metrics.config import ROUTE_NAVIGATION, MetricConfig
from mdnex.metrics.maps import MapBatch, MapRasters, build_map_rasters, sector_of

OFF_ROAD_NOT_JUDGED_TAG = "off_road_not_judged"
"""Outcome tag of an episode without any drivable geometry: OFF_ROAD cannot be judged there."""


@dataclass(frozen=True, eq=False)
class Scene:
    """One episode as arrays. T frames, A agent tracks, S signalised stop lines.

    ego_log (T, 4): logged rear-axle x_m, y_m, yaw_rad, speed_mps; labels (T, 2): expert
    steer_rad, speed_norm; agent_boxes (T, A, 5) float32 centre x, y, yaw, length, width;
    agent_speed (T, A) float32 [m/s]; agent_valid (T, A); route_xy (R, 2) the scoring route
    (rules v1: the logged path, R = T; v2: the navigation route to the goal), route_station
    (R,) [m]; goal_station_m: the goal's station on it (L_opt); expert_station (T,): the
    logged ego's station on it; route_end_yaw (2,): directions [rad] in which the route is
    extended before its start and past its end; stop_lines (S, 2, 2) endpoints [m], stop_heading (S,) lane
    heading [rad], stop_red (T, S); query (T,) frames at which the model is queried.
    """

    episode_id: str
    log_id: str
    source: str
    tags: tuple[str, ...]
    ego_log: np.ndarray
    labels: np.ndarray
    length_m: float
    width_m: float
    wheelbase_m: float
    rear_axle_to_center_m: float
    agent_ids: tuple[str, ...]
    agent_class: tuple[str, ...]
    agent_boxes: np.ndarray
    agent_speed: np.ndarray
    agent_valid: np.ndarray
    route_xy: np.ndarray
    route_station: np.ndarray
    stop_ids: tuple[str, ...]
    stop_lines: np.ndarray
    stop_heading: np.ndarray
    stop_red: np.ndarray
    maps: MapRasters
    query: np.ndarray
    goal_frame: int
    goal_station_m: float
    expert_station: np.ndarray
    route_end_yaw: np.ndarray
    # log-side checks
    log_contact: np.ndarray        # (T, A) logged ego box overlaps the agent
    log_offroad: np.ndarray        # (T,) a logged ego corner is off-road
    log_wrong_way: np.ndarray      # (T,) the logged ego centre is in a lane of incompatible direction
    log_overspeed: np.ndarray      # (T,) the logged speed exceeds limit + margin
    stop_log_red: np.ndarray       # (S,) the logged ego crosses this stop line on red
    nav_route: NavRoute | None = None  # rules v2: the navigation route the model is given

    def __post_init__(self) -> None:
        t = len(self.ego_log)
        if t < 2:
            raise ValueError(f"episode {self.episode_id}: needs at least 2 frames")
        a = len(self.agent_ids)
        checks = {"labels": (t, 2), "agent_boxes": (t, a, 5), "agent_speed": (t, a), "agent_valid": (t, a),
                  "stop_red": (t, len(self.stop_ids)), "query": (t,), "log_contact": (t, a)}
        for name, shape in checks.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"episode {self.episode_id}: Scene.{name} has shape "
                                 f"{getattr(self, name).shape}, expected {shape}")
        if not np.all(np.isfinite(self.ego_log)):
            raise ValueError(f"episode {self.episode_id}: logged ego track is not finite")
        if not 0 <= self.goal_frame < t:
            raise ValueError(f"episode {self.episode_id}: goal frame {self.goal_frame} outside [0, {t})")

    @property
    def n_frames(self) -> int:
        return len(self.ego_log)

    @property
    def route_fallback(self) -> bool:
        """The navigation route is the smoothed logged path (map matching failed)."""
        return self.nav_route is not None and self.nav_route.fallback


def goal_frame_of(n_frames: int, cfg: MetricConfig) -> int:
    """Frame of the goal pose: ``goal_lead_s`` before the last frame (frame 0 for very short episodes)."""
    return max(0, n_frames - 1 - int(round(cfg.goal_lead_s / cfg.dt_s)))


def query_frames(has_image: np.ndarray | None, cfg: MetricConfig) -> np.ndarray:
    """Frames at which a model is queried: every frame, or only camera frames when the camera is slower."""
    if has_image is None or len(has_image) == 0:
        return np.ones(0 if has_image is None else len(has_image), bool)
    has_image = np.asarray(has_image, bool)
    q = np.ones(len(has_image), bool)
    if has_image.any() and has_image.mean() < cfg.camera_frames_only_below:
        q = has_image.copy()
    q[0] = True
    return q


def _agent_arrays(agents: pd.DataFrame | None, n: int, dt: float):
    if agents is None or not len(agents):
        return (), (), np.zeros((n, 0, 5), np.float32), np.zeros((n, 0), np.float32), np.zeros((n, 0), bool)
    df = agents[(agents["frame_index"] >= 0) & (agents["frame_index"] < n)]
    valid_col = df["valid"] if "valid" in df.columns else pd.Series(True, index=df.index)
    df = df[valid_col.fillna(True).astype(bool).to_numpy()]
    codes, ids = pd.factorize(df["track_id"].astype(str))
    a = len(ids)
    fi = df["frame_index"].to_numpy(np.int64)
    vals = df[["x_m", "y_m", "yaw_rad", "length_m", "width_m"]].to_numpy(np.float64)
    ok = np.all(np.isfinite(vals), axis=1) & (vals[:, 3] > 0) & (vals[:, 4] > 0)
    boxes = np.zeros((n, a, 5), np.float32)
    valid = np.zeros((n, a), bool)
    boxes[fi[ok], codes[ok]] = vals[ok]
    valid[fi[ok], codes[ok]] = True
    speed = np.full((n, a), np.nan, np.float32)
    if "vx_mps" in df.columns:
        v = np.hypot(df["vx_mps"].to_numpy(np.float64, na_value=np.nan),
                     df["vy_mps"].to_numpy(np.float64, na_value=np.nan))
        speed[fi[ok], codes[ok]] = v[ok]
    # finite-difference speed where the log gives no velocity
    d = np.hypot(np.diff(boxes[..., 0], axis=0), np.diff(boxes[..., 1], axis=0)) / dt
    both = valid[1:] & valid[:-1]
    fd = np.zeros((n, a), np.float32)
    fd[1:][both] = d[both]
    fd[0] = fd[1] if n > 1 else 0
    speed = np.where(np.isfinite(speed), speed, fd).astype(np.float32)
    classes = df.groupby(codes)["agent_class"].first() if "agent_class" in df.columns else None
    cls = tuple(str(classes.get(i, "other")) if classes is not None else "other" for i in range(a))
    return tuple(str(i) for i in ids), cls, boxes, speed, valid


def _stop_lines(signals: pd.DataFrame | None, map_df: pd.DataFrame | None, n: int, cfg: MetricConfig):
    empty = ((), np.zeros((0, 2, 2)), np.zeros(0), np.zeros((n, 0), bool))
    if signals is None or not len(signals) or map_df is None or not len(map_df):
        return empty
    sig = signals.dropna(subset=["stop_x_m", "stop_y_m"])
    lanes = map_df[map_df["layer"].isin(["lane_centerline", "lane_connector"])]
    lines = dict(zip(lanes["element_id"].astype(str), lanes["geometry"]))
    ids, segs, heads = [], [], []
    for lane, g in sig.groupby(sig["lane_id"].astype(str), sort=True):
        line = lines.get(lane)
        if line is None or line.is_empty or line.length <= 0:
            continue  # a stop point without its lane cannot be oriented: not judged
        sx, sy = float(g["stop_x_m"].iloc[0]), float(g["stop_y_m"].iloc[0])
        s = line.project(shapely.Point(sx, sy))
        p0, p1 = line.interpolate(max(s - 0.5, 0.0)), line.interpolate(min(s + 0.5, line.length))
        h = float(np.arctan2(p1.y - p0.y, p1.x - p0.x))
        nx, ny = -np.sin(h) * cfg.stop_half_width_m, np.cos(h) * cfg.stop_half_width_m
        ids.append(lane)
        segs.append([[sx - nx, sy - ny], [sx + nx, sy + ny]])
        heads.append(h)
    if not ids:
        return empty
    red = np.zeros((n, len(ids)), bool)
    col = {lane: i for i, lane in enumerate(ids)}
    s2 = sig[sig["lane_id"].astype(str).isin(col) & sig["state"].isin(cfg.red_states)]
    fi = s2["frame_index"].to_numpy(np.int64)
    keep = (fi >= 0) & (fi < n)
    cols = s2["lane_id"].astype(str).map(col).to_numpy(dtype=np.int64)
    red[fi[keep], cols[keep]] = True
    return tuple(ids), np.asarray(segs, np.float64), np.asarray(heads), red


def segments_cross(p0, p1, q0, q1) -> np.ndarray:
    """Whether segments p0->p1 and q0->q1 ((..., 2) arrays, broadcast) intersect (closed)."""
    def cross(o, a, b):
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])
    d1, d2 = cross(q0, q1, p0), cross(q0, q1, p1)
    d3, d4 = cross(p0, p1, q0), cross(p0, p1, q1)
    return (d1 * d2 <= 0) & (d3 * d4 <= 0) & ~((d1 == 0) & (d2 == 0))


def front_point(x, y, yaw, rear_axle_to_center_m, length_m):
    """Front-bumper centre of rear-axle poses [m]."""
    f = rear_axle_to_center_m + 0.5 * length_m
    return np.stack([x + np.cos(yaw) * f, y + np.sin(yaw) * f], axis=-1)


def scene_from_tables(meta: dict, frames: pd.DataFrame, agents: pd.DataFrame | None, map_df: pd.DataFrame | None,
                      signals: pd.DataFrame | None, cfg: MetricConfig) -> Scene:
    """Build a :class:`Scene` from episode tables.

    ``meta``: the episodes row (episode_id, log_id, source, tags, vehicle_* , wheelbase_m,
    rear_axle_to_center_m); ``map_df`` carries a shapely ``geometry`` column.
    """
    eid = str(meta["episode_id"])
    n = len(frames)
    ego = frames[["x_m", "y_m", "yaw_rad", "speed_mps"]].to_numpy(np.float64)
    labels = frames[["steer_rad", "speed_norm"]].to_numpy(np.float64, na_value=np.nan)
    length, width = float(meta["vehicle_length_m"]), float(meta["vehicle_width_m"])
    rac = float(meta["rear_axle_to_center_m"])
    ids, cls, boxes, speed, valid = _agent_arrays(agents, n, cfg.dt_s)
    goal_frame = goal_frame_of(n, cfg)
    nav = None
    if cfg.route_source == ROUTE_NAVIGATION:
        nav = navigation_route(map_df, ego[: goal_frame + 1, :2], ego[: goal_frame + 1, 2], cfg.match)
        route_xy, station = nav.xy, nav.station
        goal_station = nav.length_m
        expert_station = project_stations(ego[:, 0], ego[:, 1], route_xy[:, 0], route_xy[:, 1], station)[0]
        d = route_xy[1] - route_xy[0]
        end_yaw = np.array([np.arctan2(d[1], d[0]), nav.goal_yaw_rad])
    else:
        route_xy = ego[:, :2].copy()
        station = expert_station = path_stations(route_xy[:, 0], route_xy[:, 1])
        goal_station = float(station[goal_frame])
        end_yaw = np.array([ego[0, 2], ego[-1, 2]])
    margin = cfg.off_route_m + length + 6.0  # the off-route corridor plus the box reach
    reach = np.vstack([ego[:, :2], route_xy])
    bounds = (reach[:, 0].min() - margin, reach[:, 1].min() - margin,
              reach[:, 0].max() + margin, reach[:, 1].max() + margin)
    maps = build_map_rasters(map_df, bounds, cfg)
    stop_ids, stop_lines, stop_heading, stop_red = _stop_lines(signals, map_df, n, cfg)
    has_image = frames["has_image"].to_numpy(bool, na_value=False) if "has_image" in frames.columns else None
    query = query_frames(has_image, cfg) if has_image is not None else np.ones(n, bool)

    # log-side checks with the same tests the rollout uses
    cx, cy = rear_axle_to_box(ego[:, 0], ego[:, 1], ego[:, 2], rac)
    log_contact = obb_overlap(cx[:, None], cy[:, None], ego[:, 2:3], length, width,
                              boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3], boxes[..., 4]) & valid
    mb = MapBatch([maps])
    corners = box_corners(cx, cy, ego[:, 2], length, width)
    b0 = np.zeros(corners.shape[:-1], np.int64)
    log_offroad = mb.offroad_at(b0, corners[..., 0], corners[..., 1]).any(axis=1)
    bz = np.zeros(n, np.int64)
    bits = mb.lane_bits_at(bz, cx, cy)
    sec = sector_of(ego[:, 2], cfg.heading_sectors)
    log_wrong = ((bits >> sec.astype(np.uint16)) & 1) == 0
    lim = mb.speed_limit_at(bz, cx, cy)
    log_over = (lim > 0) & (ego[:, 3] - lim > cfg.overspeed_margin_mps)
    stop_log_red = np.zeros(len(stop_ids), bool)
    if len(stop_ids):
        fp = front_point(ego[:, 0], ego[:, 1], ego[:, 2], rac, length)
        cr = segments_cross(fp[:-1, None], fp[1:, None], stop_lines[None, :, 0], stop_lines[None, :, 1])
        mv = fp[1:] - fp[:-1]
        along = mv[:, None, 0] * np.cos(stop_heading)[None] + mv[:, None, 1] * np.sin(stop_heading)[None] > 0
        stop_log_red = (cr & along & stop_red[1:]).any(axis=0)
    tags = [str(t) for t in (meta.get("tags") if meta.get("tags") is not None else ())]
    if nav is not None and nav.fallback:
        tags.append(ROUTE_FALLBACK_TAG)
    if not maps.has_drivable:
        tags.append(OFF_ROAD_NOT_JUDGED_TAG)
    return Scene(
        episode_id=eid, log_id=str(meta.get("log_id") or eid), source=str(meta.get("source") or ""),
        tags=tuple(tags), ego_log=ego, labels=labels,
        length_m=length, width_m=width, wheelbase_m=float(meta["wheelbase_m"]), rear_axle_to_center_m=rac,
        agent_ids=ids, agent_class=cls, agent_boxes=boxes, agent_speed=speed, agent_valid=valid,
        route_xy=route_xy, route_station=station, stop_ids=stop_ids, stop_lines=stop_lines,
        stop_heading=stop_heading, stop_red=stop_red, maps=maps, query=query,
        goal_frame=goal_frame, goal_station_m=float(goal_station), expert_station=np.asarray(expert_station),
        route_end_yaw=end_yaw, log_contact=log_contact, log_offroad=log_offroad,
        log_wrong_way=log_wrong, log_overspeed=log_over, stop_log_red=stop_log_red, nav_route=nav)
