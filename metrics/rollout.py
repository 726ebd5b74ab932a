"""Log-replay closed-loop simulator: B episodes stepping together as arrays.

The ego follows the rollout model (``mdnex/sim/bicycle.py``) under the model's actions;
every other road user replays its log (``agents="log"``) or, for vehicles, reacts with IDM
(``"reactive"``, :mod:`mdnex.sim.reactive`). Synthetic episodes get their front camera
rendered at the simulated state by the ``camera_renderer`` the caller hands in
(:class:`mdnex.synth.render.EpisodeRenderer`, :mod:`mdnex.sim.render`); real logs get a logged image
(rules v2: the latest at or before the simulated time, with its age), flagged *stale*
once the ego leaves a trust region around the logged pose. The BEV crop, next waypoint,
ego state, (v2) CAN and the noisy ``sensors`` (:mod:`mdnex.sim.sensors`) are computed at the
simulated state. Under rules v2 the route,
the BEV route layer and the waypoints come from the navigation route (map lanes), never
from the logged path. Each step runs the rule tests of :mod:`mdnex.metrics.checker`.

Loop::

    sim = BatchRollout(episodes, rules, plugin_inputs)
    while not sim.done:
        rows = sim.query_rows()               # episodes due for a new action
        obs = sim.observations(rows)
        sim.step(model(obs), rows)            # the others hold their last controls
    outcomes = sim.outcomes()
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd

from mdnex import constants as C
from mdnex.errors import MdnexError
from mdnex.geometry.boxes import rear_axle_to_box
from mdnex.geometry.route import next_waypoints, waypoint_observation
from mdnex.geometry.se2 import wrap_angle
from mdnex.metrics.adapter import scene_from_episode
from mdnex.metrics.checker import CAT_VEHICLE, RuleChecker
from mdnex.metrics.config import CAN_LOGGED, metric_config
from mdnex.metrics.outcome import EpisodeOutcome
from mdnex.metrics.rules import Rules
from mdnex.metrics.scene import Scene
from mdnex.raster.region import RegionRaster, crops_at, draw_route_layer
from mdnex.sim import bicycle
from mdnex.sim.observation import (
    CAN_FIELDS,
    GOAL_FIELDS,
    INPUTS,
    SIGNAL_ROUTE_HEADING_RAD,
    SIGNAL_ROUTE_LATERAL_M,
    SIGNAL_WINDOW_M,
    Actions,
    Observations,
)
from mdnex.sim.reactive import AGENT_MODES, AgentMode, ReactiveAgents
from mdnex.sim.render import CAMERA_RENDERED, has_render_camera, warn_fallback
from mdnex.sim.sensors import batch_noise, has_canyon_tag


class BatchRollout:
    """Closed-loop rollout of several episodes at once.

    Args:
      episodes: ``mdnex.io.reader.Episode`` objects (all start at their frame 0).
      rules: the benchmark rules (``load_rules()``).
      inputs: what the model reads, a subset of ``observation.INPUTS``; only those are built.
      scenes: prebuilt scenes (one per episode) to skip reading the rule tables again.
      overlap_fn: the box-overlap predicate (default: float32 separating-axis test); the
        benchmark swaps in a shapely one to check that both give identical outcomes.
      agents: ``log`` (every road user replays its log) or ``reactive`` (vehicles keep their
        logged paths with IDM speeds, the ego among their leaders; :mod:`mdnex.sim.reactive`).
      camera_renderer: ``episode -> renderer`` with a ``jpeg(frame, pose, boxes, track_ids)`` method
        (:class:`mdnex.synth.render.EpisodeRenderer`) that draws the camera of synthetic episodes at
        the simulated state; None: every episode gets its logged images.
    """

    def __init__(self, episodes: Sequence, rules: Rules, inputs: frozenset[str] = frozenset(),
                 scenes: Sequence[Scene] | None = None, overlap_fn=None, agents: str = AgentMode.LOG,
                 camera_renderer: Callable | None = None):
        unknown = set(inputs) - INPUTS
        if unknown:
            raise ValueError(f"unknown inputs {sorted(unknown)}; choose from {sorted(INPUTS)}")
        self.rules = rules
        self.cfg = metric_config(rules)
        self.model = rules.rollout
        self.inputs = frozenset(inputs)
        self.camera_renderer = camera_renderer
        self.episodes = list(episodes) if episodes is not None else []
        if scenes is None:
            scenes = [scene_from_episode(ep, self.cfg) for ep in self.episodes]
        self.scenes = list(scenes)
        if not self.scenes:
            raise ValueError("BatchRollout needs at least one episode")
        if self.episodes and len(self.episodes) != len(self.scenes):
            raise ValueError("one scene per episode is required")
        if not self.episodes and self.inputs - {"goal", "ego", "sensors"}:
            raise ValueError("camera, bev and can observations need stored episodes")
        self.checker = (RuleChecker(self.scenes, self.cfg) if overlap_fn is None
                        else RuleChecker(self.scenes, self.cfg, overlap_fn))
        if agents not in AGENT_MODES:
            raise ValueError(f"unknown agent mode {agents!r}; choose from {', '.join(AGENT_MODES)}")
        ck = self.checker
        self.reactive = (ReactiveAgents(ck.boxes, ck.agent_speed, ck.agent_valid, ck.agent_cat == CAT_VEHICLE,
                                        self.cfg.dt_s) if agents == AgentMode.REACTIVE else None)
        b = self.b = len(self.scenes)
        self.episode_ids = tuple(s.episode_id for s in self.scenes)
        self.n_frames = np.array([s.n_frames for s in self.scenes], np.int64)
        self.wheelbase = np.array([s.wheelbase_m for s in self.scenes])
        start = np.stack([s.ego_log[0] for s in self.scenes])
        self.x, self.y, self.yaw, self.v = (start[:, k].copy() for k in range(4))
        self.prev_v, self.prev_yaw = self.v.copy(), self.yaw.copy()
        # controls start at the logged state: wheel straight, hold the logged speed
        self.steer = np.zeros(b)
        self.speed_cmd = self.v.copy()
        self.queries = np.zeros(b, np.int64)
        self.t = 0
        self.active = np.ones(b, bool)
        self.trajectory = np.full((b, int(self.n_frames.max()), 4), np.nan)
        self.trajectory[:, 0] = start
        self._query = np.zeros((b, self.trajectory.shape[1]), bool)
        for i, s in enumerate(self.scenes):
            self._query[i, : s.n_frames] = s.query
        self._obs_cache: list[dict] = [{} for _ in range(b)]
        self._wp = self._wp_n = None
        self._sensor_noise = None
        self.camera_source = ["logged"] * b
        """Per episode: ``rendered`` while its camera is drawn at the simulated state (synthetic episodes,
        :mod:`mdnex.sim.render`), else ``logged``."""

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene], rules: Rules, inputs: frozenset[str] = frozenset({"goal", "ego"}),
                    overlap_fn=None, agents: str = AgentMode.LOG):
        """A rollout over in-memory scenes (no stored episode: goal and ego observations only)."""
        return cls([], rules, inputs, scenes=scenes, overlap_fn=overlap_fn, agents=agents)

    # --- state --------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return not self.active.any()

    def query_rows(self) -> np.ndarray:
        """Indices of active episodes due for a new action at the current frame."""
        t = min(self.t, self._query.shape[1] - 1)
        return np.nonzero(self.active & self._query[:, t])[0]

    def fail_episode(self, i: int, reason: str) -> None:
        """End episode i as INVALID_OUTPUT (plugin exception, latency over budget, ...)."""
        if self.active[i]:
            self.checker.fail(int(i), self.t, reason)
            self.active[i] = False

    # --- observations -------------------------------------------------------------------------
    def observations(self, rows: np.ndarray | None = None) -> Observations:
        """What the model sees at the current frame for ``rows`` (default: ``query_rows()``)."""
        rows = self.query_rows() if rows is None else np.asarray(rows, dtype=np.int64)
        t = self.t
        pose = np.stack([self.x[rows], self.y[rows], self.yaw[rows]], axis=1)
        obs = dict(episode_ids=self._ids_of(rows), frame_index=np.full(len(rows), t, np.int32),
                   pose=pose, camera_stale=self._stale(rows))
        if "goal" in self.inputs:
            obs["goal"] = self._goal(rows)
        if "ego" in self.inputs:
            dt = self.cfg.dt_s
            accel = (self.v[rows] - self.prev_v[rows]) / dt
            yaw_rate = np.angle(np.exp(1j * (self.yaw[rows] - self.prev_yaw[rows]))) / dt
            obs["ego"] = np.stack([self.v[rows], accel, yaw_rate, self.steer[rows]], axis=1).astype(np.float32)
        if "camera" in self.inputs:
            obs.update(self._camera(rows))
        if "can" in self.inputs:
            obs["can"] = self._can(rows)
        if "bev" in self.inputs:
            obs["bev"] = self._bev(rows)
        if "agents" in self.inputs:
            obs["agents"] = self._agents(rows)
        if "signals" in self.inputs:
            obs["signals"] = self._signals(rows)
        if "sensors" in self.inputs:
            obs["sensors"] = self._sensors(rows)
        return Observations(**obs)

    def _ids_of(self, rows: np.ndarray) -> tuple[str, ...]:
        """Episode ids of ``rows``; the tuple is reused while the rows stay the same (most steps)."""
        key = rows.tobytes()
        if self._ids_key != key:
            self._ids_key, self._ids = key, tuple(self.episode_ids[i] for i in rows)
        return self._ids

    _wp_st: np.ndarray | None = None
    _ids_key: bytes | None = None
    _ids: tuple[str, ...] = ()

    def _sensors(self, rows: np.ndarray) -> np.ndarray:
        """(k, 6) ``SENSOR_FIELDS``: the simulated rear-axle position, yaw rate, acceleration (both over
        the last step, as ``ego``) and speed plus the episodes' seeded noise at this frame."""
        if self._sensor_noise is None:
            tags = [has_canyon_tag(ep.meta.get("tags")) for ep in self.episodes] if self.episodes else None
            self._sensor_noise = batch_noise(self.episode_ids, self.n_frames, self.cfg.dt_s, tags)
        dt = self.cfg.dt_s
        accel = (self.v[rows] - self.prev_v[rows]) / dt
        yaw_rate = np.angle(np.exp(1j * (self.yaw[rows] - self.prev_yaw[rows]))) / dt
        return self._sensor_noise.measure(rows, np.full(len(rows), self.t), self.x[rows], self.y[rows], yaw_rate,
                                          accel, self.v[rows])

    def _camera(self, rows: np.ndarray) -> dict:
        """camera_jpeg, camera_age_s and camera_stale. A synthetic episode with a render reference gets
        its front camera rendered at the simulated pose and frame, with the agents where the simulation
        has them (the rule checker's boxes: logged, or reactive) and the signal states of that time (age
        0, never stale). Otherwise: v1 the frame's own image (None without one), v2 the latest logged
        image at or before the simulated time, however old (age in seconds of log time)."""
        t = self.t
        jpegs, ages = [], np.full(len(rows), np.nan)
        stale = self._stale(rows)
        for k, i in enumerate(rows):
            renderer = self._cached(i, "renderer")
            if renderer is not None:
                ck, sc = self.checker, self.scenes[i]
                ft = min(t, int(self.n_frames[i]) - 1)
                idx = np.nonzero(ck.agent_valid[i, ft, : len(sc.agent_ids)])[0]
                try:
                    jpegs.append(renderer.jpeg(t, (self.x[i], self.y[i], self.yaw[i]),
                                               ck.boxes[i, ft, idx].astype(np.float64),
                                               [sc.agent_ids[a] for a in idx]))
                    ages[k], stale[k] = 0.0, False
                    continue
                except Exception as e:  # a frame that cannot be drawn: logged images from here on
                    warn_fallback(self.episode_ids[i], e, (str(self.episodes[i].root), self.episode_ids[i]))
                    self._obs_cache[i]["renderer"] = None
                    self.camera_source[i] = "logged"
            images = self._cached(i, "camera")
            if not self.cfg.camera_latest:
                jpegs.append(images.get(t))
                ages[k] = 0.0 if jpegs[-1] is not None else np.nan
                continue
            frames = self._cached(i, "camera_frames")
            j = int(np.searchsorted(frames, t, side="right")) - 1
            jpegs.append(images[int(frames[j])] if j >= 0 else None)
            ages[k] = (t - frames[j]) * self.cfg.dt_s if j >= 0 else np.nan
        return {"camera_jpeg": tuple(jpegs), "camera_age_s": ages, "camera_stale": stale}

    def _can(self, rows: np.ndarray) -> np.ndarray:
        """(k, 4) CAN_FIELDS: v1 the logged values at the frame; v2 computed from the simulated state
        (steering wheel = applied wheel angle x steering ratio, speed, brake/throttle in [0, 1] from
        the acceleration of the last step over the rollout limits)."""
        if not len(rows):
            return np.zeros((0, 4), np.float32)
        if self.cfg.can_source == CAN_LOGGED:
            rows_can = [self._cached(i, "can")[min(self.t, self.n_frames[i] - 1)] for i in rows]
            return np.stack(rows_can).astype(np.float32)
        m = self.model
        accel = (self.v[rows] - self.prev_v[rows]) / self.cfg.dt_s
        throttle = np.clip(accel / m.max_accel_mps2, 0.0, 1.0)
        brake = np.clip(-accel / m.max_decel_mps2, 0.0, 1.0)
        return np.stack([self.steer[rows] * self.cfg.can_steering_ratio, self.v[rows], brake, throttle],
                        axis=1).astype(np.float32)

    def _stale(self, rows: np.ndarray) -> np.ndarray:
        """(k,) whether the simulated pose left the trust region around the logged pose of this frame."""
        ck = self.checker
        if ck.stale_t == self.t and self.t > 0:  # the rule check of this frame tested the same poses
            return ck.stale_now[rows]
        cfg = self.cfg
        lg = self.checker.ego_log[rows, np.minimum(self.t, self.n_frames[rows] - 1)]
        c, s = np.cos(lg[:, 2]), np.sin(lg[:, 2])
        dx, dy = self.x[rows] - lg[:, 0], self.y[rows] - lg[:, 1]
        lon, lat = c * dx + s * dy, -s * dx + c * dy
        scale = np.clip(0.5 + 0.5 * (lg[:, 3] - cfg.stale_speed0_mps) / cfg.stale_span_mps, cfg.stale_scale_min, 1.0)
        return (np.abs(lat) > cfg.stale_lateral_m * scale) | (np.abs(lon) > cfg.stale_longitudinal_m * scale)

    def _waypoints(self) -> np.ndarray:
        """(B, W, 4) route waypoints station_m, x_m, y_m, yaw_rad, padded with +inf stations."""
        if self._wp is None:
            wps = [self._cached(i, "waypoints") for i in range(self.b)]
            wmax = max(len(w) for w in wps)
            out = np.full((self.b, wmax, 4), np.inf)
            for i, w in enumerate(wps):
                out[i, : len(w)] = w
                out[i, len(w):, 1:] = w[-1, 1:]
            self._wp, self._wp_n = out, np.array([len(w) for w in wps], np.int64)
        return self._wp

    def _goal(self, rows: np.ndarray) -> np.ndarray:
        """Next-waypoint columns (GOAL_FIELDS) at the simulated poses (the route's next-waypoint rule)."""
        if not len(rows):
            return np.zeros((0, 5), np.float32)
        wp = self._waypoints()
        if self._wp_st is None:
            self._wp_st = np.ascontiguousarray(wp[:, :, 0])                 # (B, W) stations, gathered per step
        # the rule check of this frame projected the same poses (frame 0: the route start)
        station = self.checker.station[rows]
        j = next_waypoints(station, self._wp_st[rows], self._wp_n[rows])  # the rule of the converter
        w = wp[rows, j]                                                   # (k, 4): only the chosen waypoints
        cols = waypoint_observation(self.x[rows], self.y[rows], self.yaw[rows], w[:, 1], w[:, 2], w[:, 3])
        return np.stack([cols[c] for c in GOAL_FIELDS], axis=1).astype(np.float32)

    def _bev(self, rows: np.ndarray) -> np.ndarray:
        out = np.zeros((len(rows), len(C.BEV_LAYERS), C.BEV_SIZE_PX, C.BEV_SIZE_PX), np.uint8)
        regions = [self._cached(i, "region") for i in rows]
        for i, region in zip(rows, regions):
            if region is None:
                raise MdnexError(f"episode {self.episode_ids[i]}", "has no region raster for BEV observations")
        states = [self._cached(i, "signal_states").get(min(self.t, self.n_frames[i] - 1)) for i in rows]
        crops_at(regions, self.x[rows], self.y[rows], self.yaw[rows], states, out=out)  # one call per step
        for k, i in enumerate(rows):
            region = regions[k]
            nav = self.scenes[i].nav_route
            if nav is not None and "route" in region.layers:  # v2: the navigation route, never the logged path
                layer = out[k, region.layers.index("route")]
                layer[:] = 0
                draw_route_layer(layer, nav.xy, self.x[i], self.y[i], self.yaw[i], region.resolution_mpp)
        return out

    # --- perception-given track (agents, signals) ----------------------------------------------------
    _agent_track = None
    """Built by :meth:`_agent_arrays` on first use: class ids (B, A) and logged ENU velocities (B, T, A, 2)."""
    _signal_track = None
    """Built by :meth:`_signal_arrays` on first use: stop stations (B, S), stop points (B, S, 2), state codes
    (B, T, S)."""

    def _agents(self, rows: np.ndarray) -> np.ndarray:
        """(k, A, 8) ``AGENT_OBS_FIELDS``: the road users valid at the simulated time whose box centre lies
        within ``PERCEPTION_RANGE_M`` of the simulated rear axle, nearest first, NaN-padded to
        A = max(1, largest count). Boxes, speeds and validity are the rule checker's at this frame: the
        log, or under ``--agents reactive`` the boxes ``ReactiveAgents.step`` wrote in place before the
        frame's rule check. Tracks the checker never counts (a box overlapping the logged ego at frame
        0) are left out, so the ego never appears."""
        ck = self.checker
        cls, vel = self._agent_arrays()
        tt = np.minimum(self.t, self.n_frames[rows] - 1)
        box = ck.boxes[rows, tt]                                          # (k, A, 5) float32
        d = np.hypot(box[..., 0] - self.x[rows, None], box[..., 1] - self.y[rows, None])
        ok = ck.agent_valid[rows, tt] & ~ck.excluded[rows] & (d <= C.PERCEPTION_RANGE_M)
        n = ok.sum(axis=1)
        a = max(1, int(n.max()) if len(rows) else 1)
        order = np.argsort(np.where(ok, d, np.inf), axis=1, kind="stable")[:, :a]
        box = np.take_along_axis(box, order[..., None], axis=1)
        v = np.take_along_axis(vel[rows, tt], order[..., None], axis=1)
        speed = np.take_along_axis(ck.agent_speed[rows, tt], order, axis=1)
        # velocity: the logged (vx, vy); along the box heading where the log has none, and for the
        # reactive vehicles once the simulation moves them (their speed runs along their heading)
        heading = ~np.isfinite(v).all(axis=-1)
        if self.reactive is not None and self.t > 0:
            heading |= np.take_along_axis(self.reactive.reactive[rows], order, axis=1)
        along = np.stack([speed * np.cos(box[..., 2]), speed * np.sin(box[..., 2])], axis=-1)
        v = np.where(heading[..., None], along, v)
        out = np.concatenate([box, v, np.take_along_axis(cls[rows], order, axis=1)[..., None]], axis=-1)
        out = out.astype(np.float32)
        out[np.arange(out.shape[1])[None, :] >= n[:, None]] = np.nan
        return out

    def _agent_arrays(self):
        """Per batch, once: class ids (B, A) into ``AGENT_CLASSES`` and the logged (vx, vy) (B, T, A, 2), NaN
        where the log has none (in-memory scenes: everywhere)."""
        if self._agent_track is None:
            ck = self.checker
            b, tmax, amax = ck.agent_valid.shape
            index = {c: k for k, c in enumerate(C.AGENT_CLASSES)}
            other = index["other"]
            cls = np.full((b, amax), other, np.float32)
            vel = np.full((b, tmax, amax, 2), np.nan, np.float32)
            for i, s in enumerate(self.scenes):
                if not s.agent_ids:
                    continue
                cls[i, : len(s.agent_class)] = [index.get(c, other) for c in s.agent_class]
                if not self.episodes:
                    continue  # in-memory scene: velocities along the box heading
                df = self.episodes[i].agents(["frame_index", "track_id", "vx_mps", "vy_mps"])
                col = pd.Index(s.agent_ids).get_indexer(df["track_id"].astype(str))
                fi = df["frame_index"].to_numpy(np.int64)
                keep = (col >= 0) & (fi >= 0) & (fi < s.n_frames)
                vxy = df[["vx_mps", "vy_mps"]].to_numpy(np.float64, na_value=np.nan)
                vel[i, fi[keep], col[keep]] = vxy[keep]
            self._agent_track = (cls, vel)
        return self._agent_track

    def _signals(self, rows: np.ndarray) -> np.ndarray:
        """(k, S, 4) ``SIGNAL_OBS_FIELDS``: the signalised lanes on the route whose stop point lies within
        ``SIGNAL_WINDOW_M`` of the ego along the route (``distance_m`` = the stop point's route station
        minus the ego's, ``checker.station``), in increasing distance, with the logged state at the simulated time,
        NaN-padded to S = max(1, largest count). Lanes without a logged state at that frame, and logs
        without signal states, give no rows."""
        station, stop_xy, code = self._signal_arrays()
        lo, hi = SIGNAL_WINDOW_M
        tt = np.minimum(self.t, self.n_frames[rows] - 1)
        c = code[rows, tt]                                                # (k, S) int8, -1: no state
        d = station[rows] - self.checker.station[rows, None]             # NaN: not on the route
        ok = (c >= 0) & (d >= lo) & (d <= hi)
        n = ok.sum(axis=1)
        s_out = max(1, int(n.max()) if len(rows) else 1)
        order = np.argsort(np.where(ok, d, np.inf), axis=1, kind="stable")[:, :s_out]
        out = np.concatenate([d[..., None], stop_xy[rows], c[..., None].astype(np.float64)], axis=-1)
        out = np.take_along_axis(out, order[..., None], axis=1).astype(np.float32)
        out[np.arange(s_out)[None, :] >= n[:, None]] = np.nan
        return out

    def _signal_arrays(self):
        """Per episode, once: each signalised lane's stop point (first finite logged one), its station on
        the route the rule checker projects the ego onto (the navigation route; rules v1 the logged path,
        both extended straight past their ends), NaN unless the lane is on the route, and the state code
        per frame. On the route: the stop point lies within ``SIGNAL_ROUTE_LATERAL_M`` of the route and,
        for a map-matched navigation route, the lane is one of ``NavRoute.lane_ids``; without matched
        lanes (rules v1, fallback routes) the lane's heading at its stop point (where the map has the
        lane) must agree with the route's within ``SIGNAL_ROUTE_HEADING_RAD``."""
        if self._signal_track is not None:
            return self._signal_track
        ck = self.checker
        tmax = ck.agent_valid.shape[1]
        codes = {s: k for k, s in enumerate(C.SIGNAL_STATES)}
        per = []
        for i, s in enumerate(self.scenes):
            sig = self.episodes[i].signals() if self.episodes else None
            if sig is None or not len(sig):
                per.append(None)
                continue
            lane = sig["lane_id"].astype(str)
            pts = sig[["stop_x_m", "stop_y_m"]].astype(np.float64).groupby(lane, sort=True).first().dropna()
            if not len(pts):
                per.append(None)
                continue
            ids = pts.index.to_numpy(str)
            p = pts.to_numpy(np.float64)                                  # (S_i, 2)
            # project onto the checker's route polyline (zero-length segments skipped)
            rx, ry, rst = ck.rx[i], ck.ry[i], ck.rst[i]
            dx, dy = np.diff(rx), np.diff(ry)
            seg2 = dx * dx + dy * dy
            qx, qy = p[:, :1] - rx[:-1], p[:, 1:] - ry[:-1]
            u = np.clip((qx * dx + qy * dy) / np.maximum(seg2, 1e-12), 0.0, 1.0)
            dist2 = np.where(seg2 > 1e-12, (qx - u * dx) ** 2 + (qy - u * dy) ** 2, np.inf)
            j = np.argmin(dist2, axis=1)
            r = np.arange(len(p))
            st = rst[j] + u[r, j] * np.sqrt(seg2[j])
            on = np.sqrt(dist2[r, j]) <= SIGNAL_ROUTE_LATERAL_M
            nav = s.nav_route
            if nav is not None and not nav.fallback and nav.lane_ids:
                on &= np.isin(ids, np.asarray(nav.lane_ids, str))
            else:
                lane_heading = dict(zip(s.stop_ids, s.stop_heading))
                h = np.array([lane_heading.get(str(e), np.nan) for e in ids], np.float64)
                agree = np.abs(wrap_angle(h - np.arctan2(dy[j], dx[j]))) <= SIGNAL_ROUTE_HEADING_RAD
                on &= np.isnan(h) | agree
            code = np.full((s.n_frames, len(ids)), -1, np.int8)
            col = pd.Index(ids).get_indexer(lane)
            fi = sig["frame_index"].to_numpy(np.int64)
            keep = (col >= 0) & (fi >= 0) & (fi < s.n_frames)
            state = sig["state"].astype(str).map(codes).fillna(0).to_numpy(np.int8)
            code[fi[keep], col[keep]] = state[keep]
            per.append((np.where(on, st, np.nan), p, code))
        smax = max([1] + [len(x[1]) for x in per if x is not None])
        station = np.full((self.b, smax), np.nan)
        stop_xy = np.full((self.b, smax, 2), np.nan)
        code = np.full((self.b, tmax, smax), -1, np.int8)
        for i, x in enumerate(per):
            if x is not None:
                k = len(x[1])
                station[i, :k], stop_xy[i, :k], code[i, : x[2].shape[0], :k] = x
        self._signal_track = (station, stop_xy, code)
        return self._signal_track

    def _cached(self, i: int, what: str):
        cache = self._obs_cache[i]
        if what in cache:
            return cache[what]
        ep = self.episodes[i] if self.episodes else None
        if what == "waypoints":
            nav = self.scenes[i].nav_route
            if nav is not None:
                val = nav.waypoint_array()
            elif ep is not None:
                r = ep.route()
                val = r[["station_m", "x_m", "y_m", "yaw_rad"]].to_numpy(np.float64)
            else:  # in-memory scene: the goal (route end) is the only waypoint
                s = self.scenes[i]
                val = np.array([[s.route_station[-1], *s.route_xy[-1], s.ego_log[-1, 2]]])
        elif what == "camera":
            val = ep.camera_jpeg()
        elif what == "renderer":  # synthetic episodes: the camera drawn at the simulated state
            val = None
            if "camera" in self.inputs and self.camera_renderer is not None and has_render_camera(ep.meta):
                try:
                    val = self.camera_renderer(ep)
                    self.camera_source[i] = CAMERA_RENDERED
                except Exception as e:  # broken or missing reference, town not rebuildable: logged images
                    warn_fallback(ep.episode_id, e, (str(ep.root), ep.episode_id))
        elif what == "camera_frames":
            val = np.array(sorted(self._cached(i, "camera")), np.int64)
        elif what == "can":
            f = ep.frames(list(CAN_FIELDS))
            val = f[list(CAN_FIELDS)].to_numpy(np.float64, na_value=np.nan)
        elif what == "region":
            arrays = ep.region()
            try:
                val = None if arrays is None else RegionRaster.from_arrays(arrays)
            except ValueError as e:
                raise MdnexError(f"episode {ep.episode_id}", f"bad region raster ({e})") from None
        elif what == "signal_states":
            sig = ep.signals()
            val = {int(f): dict(zip(g["lane_id"].astype(str), g["state"].astype(str)))
                   for f, g in sig.groupby("frame_index")} if len(sig) else {}
        else:
            raise KeyError(what)
        cache[what] = val
        return val

    # --- stepping ---------------------------------------------------------------------------
    def valid_actions(self, actions: Actions) -> np.ndarray:
        """(k,) whether each action is finite and within the rules' ranges."""
        cfg = self.cfg
        tol = cfg.range_tolerance
        st, sp = actions.steer_rad, actions.speed_norm
        return (np.isfinite(st) & np.isfinite(sp) & (np.abs(st) <= cfg.steer_valid_abs_rad)
                & (sp >= cfg.speed_norm_min - tol) & (sp <= cfg.speed_norm_max + tol))

    def step(self, actions: Actions | None, rows: np.ndarray | None = None) -> None:
        """Apply ``actions`` to ``rows`` (default: ``query_rows()``), then advance every active episode by dt."""
        if self.done:
            raise RuntimeError("all episodes have ended")
        rows = self.query_rows() if rows is None else np.asarray(rows, dtype=np.int64)
        if actions is not None and len(rows):
            if len(actions.steer_rad) != len(rows):
                raise ValueError(f"{len(actions.steer_rad)} actions for {len(rows)} episodes")
            ok = self.valid_actions(actions)
            for k in np.nonzero(~ok)[0]:
                self.fail_episode(int(rows[k]), f"invalid action steer={actions.steer_rad[k]!r} "
                                                f"speed_norm={actions.speed_norm[k]!r}")
            good = rows[ok]
            self.steer[good] = np.clip(actions.steer_rad[ok], -self.model.max_steer_rad, self.model.max_steer_rad)
            self.speed_cmd[good] = np.clip(actions.speed_norm[ok], 0.0, 1.0) * self.model.v_max_mps
            self.queries[rows] += 1
        act = self.active
        if not act.any():
            return
        px, py, pyaw = self.x.copy(), self.y.copy(), self.yaw.copy()
        ai = np.flatnonzero(act)  # integer rows once: each boolean-mask index would search the mask again
        self.prev_v[ai], self.prev_yaw[ai] = self.v[ai], self.yaw[ai]
        nx, ny, nyaw, nv = bicycle.step(self.x[ai], self.y[ai], self.yaw[ai], self.v[ai], self.steer[ai],
                                        self.speed_cmd[ai], self.wheelbase[ai], self.model)
        self.x[ai], self.y[ai], self.yaw[ai], self.v[ai] = nx, ny, nyaw, nv
        self.t += 1
        t = min(self.t, self.trajectory.shape[1] - 1)
        self.trajectory[ai, t] = np.stack([nx, ny, nyaw, nv], axis=1)
        if self.reactive is not None:  # agents answer the ego's previous state
            cx, cy = rear_axle_to_box(px, py, pyaw, self.checker.rac)
            ego_box = np.stack([cx, cy, pyaw, self.checker.length, self.checker.width], axis=1)
            self.reactive.step(self.t, ego_box, self.prev_v, act)
        self.checker.check(self.t, self.x, self.y, self.yaw, self.v, px, py, act, pyaw)
        self.active &= ~self.checker.ended

    def expert_actions(self, rows: np.ndarray | None = None) -> Actions:
        """The logged expert labels at the current frame for ``rows`` (consistency checks, baselines)."""
        rows = self.query_rows() if rows is None else np.asarray(rows, dtype=np.int64)
        lab = np.stack([self.scenes[i].labels[min(self.t, self.n_frames[i] - 1)] for i in rows]) if len(rows) \
            else np.zeros((0, 2))
        return Actions(steer_rad=lab[:, 0], speed_norm=lab[:, 1])

    def run(self, policy) -> list[EpisodeOutcome]:
        """Roll out to the end with ``policy(sim, obs) -> Actions`` (or None to hold); returns outcomes."""
        while not self.done:
            rows = self.query_rows()
            acts = policy(self, self.observations(rows)) if len(rows) else None
            self.step(acts, rows)
        return self.outcomes()

    # --- results ------------------------------------------------------------------------------
    def outcomes(self) -> list[EpisodeOutcome]:
        """One outcome per episode, in input order (every episode must have ended)."""
        if not self.done:
            raise RuntimeError("outcomes() before every episode ended")
        out = []
        for i in range(self.b):
            k = int(self.checker.term_step[i])
            traj = self.trajectory[i, : k + 1]
            out.append(self.checker.outcome(i, traj[np.isfinite(traj[:, 0])], int(self.queries[i])))
        return out
