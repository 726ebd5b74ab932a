"""The rollout's per-step rule path before the broad-phase rewrite, kept verbatim as the benchmark's anchor.

``python -m bench metrics`` runs these classes and the current ones on the same worlds in one
process, so the before/after ratio is measured under the same load, and checks that both give
identical outcomes. The methods are copies of ``RouteBatch.project``, ``RuleChecker.check`` (with ``_red_light``,
``_overspeed``, ``_contact``), ``ReactiveAgents.step`` / ``_pose`` and ``BatchRollout.step`` /
``observations`` as they were: every step tests every ego against every agent box (separating
axes, or the shapely predicate the caller passes), projects onto every route segment, and
(reactive mode) searches IDM leaders among all (agent, candidate) pairs. Not used by mdnex itself.
"""

from __future__ import annotations

import numpy as np

from mdnex.geometry.boxes import box_corners, front_edge_box, obb_overlap, rear_axle_to_box
from mdnex.geometry.route import next_waypoints, waypoint_observation
from mdnex.geometry.se2 import to_local, wrap_angle
from mdnex.metrics.checker import CAT_OBJECT, CAT_VEHICLE, RouteBatch, RuleChecker
from mdnex.metrics.config import MAJOR, MINOR
from mdnex.metrics.maps import sector_of
from mdnex.metrics.rollout import BatchRollout
from mdnex.metrics.scene import front_point, segments_cross
from mdnex.sim import bicycle
from mdnex.sim.observation import GOAL_FIELDS, Actions, Observations
from mdnex.sim.reactive import LATERAL_M, LOOKAHEAD_M, AgentMode, ReactiveAgents, idm_accel


class AnchorRouteBatch(RouteBatch):
    """:class:`RouteBatch` with the projection onto every segment, as it was."""

    def project(self, rows: np.ndarray, px: np.ndarray, py: np.ndarray):
        """Project points (k,) of episodes ``rows`` onto their routes. Returns (station [m], lateral [m], left +)."""
        dx, dy = self.dx[rows], self.dy[rows]
        qx, qy = px[:, None] - self.ax[rows], py[:, None] - self.ay[rows]
        u = np.clip((qx * dx + qy * dy) * self.inv_seg2[rows], 0.0, 1.0)
        ex, ey = qx - u * dx, qy - u * dy
        j = np.argmin(ex * ex + ey * ey, axis=1)
        r = np.arange(len(j))
        station = self.rst[rows, j] + u[r, j] * self.seg_len[rows, j]
        cross = dx[r, j] * qy[r, j] - dy[r, j] * qx[r, j]
        return station, np.where(cross < 0, -1.0, 1.0) * np.hypot(ex[r, j], ey[r, j])


class AnchorChecker(RuleChecker):
    """:class:`RuleChecker` with the per-step tests as they were (all pairs, all route segments)."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.routes = AnchorRouteBatch(self.rx, self.ry, self.rst)

    def check(self, t: int, x, y, yaw, v, px, py, active: np.ndarray, pyaw=None) -> None:
        """Test frame t for the active episodes; (x, y, yaw, v) now, (px, py, pyaw) the previous pose.

        All state arrays are (B,); only rows with ``active`` are read. Terminated episodes get
        ``termination`` set; the caller deactivates them.
        """
        cfg = self.cfg
        idx = np.nonzero(active)[0]
        if not len(idx):
            return
        pyaw = yaw if pyaw is None else pyaw
        x, y, yaw, v, px, py, pyaw = (np.asarray(a)[idx] for a in (x, y, yaw, v, px, py, pyaw))
        tt = np.minimum(t, self.n_frames[idx] - 1)
        self.steps[idx] += 1
        step_len = np.hypot(x - px, y - py)
        self.path[idx] += step_len
        station, lateral = self.routes.project(idx, x, y)
        self.station[idx], self.lateral[idx] = station, lateral
        major = np.zeros(len(idx), bool)

        # stale observation (trust region around the logged pose of this frame)
        lg = self.ego_log[idx, tt]
        dl, dt_ = to_local(x, y, lg[:, 0], lg[:, 1], lg[:, 2])
        scale = np.clip(0.5 + 0.5 * (lg[:, 3] - cfg.stale_speed0_mps) / cfg.stale_span_mps, cfg.stale_scale_min, 1.0)
        self.stale[idx] += (np.abs(dt_) > cfg.stale_lateral_m * scale) | (np.abs(dl) > cfg.stale_longitudinal_m * scale)

        # contacts with the logged agents
        cx, cy = rear_axle_to_box(x, y, yaw, self.rac[idx])
        bx = self.boxes[idx, tt]                                   # (k, A, 5)
        ov = self.overlap_fn(cx[:, None], cy[:, None], yaw[:, None], self.length[idx, None], self.width[idx, None],
                             bx[..., 0], bx[..., 1], bx[..., 2], bx[..., 3], bx[..., 4])
        ov &= self.agent_valid[idx, tt] & ~self.excluded[idx] & ~self.hit[idx]
        if ov.any():
            logged = ov & self.log_contact[idx, tt]
            if logged.any():
                self.inconsistent[idx] += logged.sum(axis=1)
                ov &= ~logged
            for r, a in zip(*np.nonzero(ov)):
                major[r] |= self._contact(int(idx[r]), int(a), t, x[r], y[r], yaw[r], v[r], cx[r], cy[r],
                                          lateral[r], bx[r, a])

        # off-road: any corner beyond the tolerance from the drivable union
        corners = box_corners(cx, cy, yaw, self.length[idx], self.width[idx])
        off = self.maps.offroad_at(np.repeat(idx, 4).reshape(-1, 4), corners[..., 0], corners[..., 1]).any(axis=1)
        excused = off & self.log_offroad[idx, tt]
        self.inconsistent[idx] += excused
        for r in np.nonzero(off & ~excused)[0]:
            self._event(int(idx[r]), "OFF_ROAD", t, MAJOR)
            major[r] = True
            self.terminate(int(idx[r]), "off_road", t)

        # wrong way: displacement while in lanes of incompatible direction, over a sliding window
        bits = self.maps.lane_bits_at(idx, cx, cy)
        sec = sector_of(yaw, cfg.heading_sectors).astype(np.uint16)
        wrong = ((bits >> sec) & 1) == 0
        excused = wrong & self.log_wrong[idx, tt]
        self.inconsistent[idx] += excused
        wrong &= ~excused
        self.ww_buf[idx, t % cfg.wrong_way_window_steps] = np.where(wrong, step_len, 0.0)
        ww = self.ww_buf[idx].sum(axis=1)
        for r in np.nonzero(ww >= cfg.wrong_way_minor_m)[0]:
            i = int(idx[r])
            if ww[r] >= cfg.wrong_way_major_m:
                self._event(i, "WRONG_WAY", t, MAJOR, value=float(ww[r]))
                major[r] = True
                self.terminate(i, "wrong_way", t)
            elif not self.ww_open[i]:
                self._event(i, "WRONG_WAY", t, MINOR, value=float(ww[r]))
                self.ww_open[i] = True
        self.ww_open[idx[ww <= 0]] = False

        # red light: the front bumper crosses a red stop line along its lane
        if self.any_stop:
            major |= self._red_light(idx, t, tt, x, y, yaw, px, py, pyaw)

        # overspeed against the lane limit; one event per stretch
        if self.any_limit:
            self._overspeed(idx, t, tt, v, cx, cy)

        # off route: too far from the logged path
        for r in np.nonzero(np.abs(lateral) > cfg.off_route_m)[0]:
            self._event(int(idx[r]), "OFF_ROUTE", t, MAJOR, value=float(abs(lateral[r])))
            major[r] = True
            self.terminate(int(idx[r]), "off_route", t)

        # goal, once its test is open and no major infraction happened now. A stop goal (v2: route
        # shorter than goal_stationary_below_m) is reached by coming within goal_station_tol_m of
        # the goal position and staying there up to the goal time (time limit - goal_lead_s)
        in_band = ((np.abs(self.goal_station[idx] - station) <= cfg.goal_station_tol_m)
                   & (np.abs(lateral) <= cfg.goal_lateral_tol_m))
        stop = self.stop_goal[idx]
        if stop.any():
            near = np.hypot(x - self.goal_xy[idx, 0], y - self.goal_xy[idx, 1]) <= cfg.goal_station_tol_m
            self.band_left[idx] |= stop & self.band_entered[idx] & ~near
            self.band_entered[idx] |= stop & near
            stayed = near & ~self.band_left[idx] & (tt >= self.goal_frame[idx])
            in_band = np.where(stop, stayed, in_band)
        goal = (tt >= self.goal_gate[idx]) & in_band & ~major
        for r in np.nonzero(goal)[0]:
            i = int(idx[r])
            if self.termination[i] is None:
                self.goal_reached[i] = True
                self.terminate(i, "goal", t)

        # time limit: the last logged frame
        for r in np.nonzero(tt >= self.n_frames[idx] - 1)[0]:
            i = int(idx[r])
            if self.termination[i] is None:
                ratio = self.progress_ratio(i)
                if ratio < cfg.progress_min_ratio:
                    self._event(i, "NO_PROGRESS", t, MAJOR, value=ratio)
                    self.terminate(i, "no_progress", t)
                else:
                    self._event(i, "TIMEOUT", t, MAJOR, value=ratio)
                    self.terminate(i, "timeout", t)

    def _red_light(self, idx, t, tt, x, y, yaw, px, py, pyaw) -> np.ndarray:
        """Front-bumper crossings of red stop lines along their lane; returns the major mask (k,)."""
        major = np.zeros(len(idx), bool)
        fp0 = front_point(px, py, pyaw, self.rac[idx], self.length[idx])
        fp1 = front_point(x, y, yaw, self.rac[idx], self.length[idx])
        sl = self.stop_lines[idx]
        cross = segments_cross(fp0[:, None], fp1[:, None], sl[:, :, 0], sl[:, :, 1])
        mv = fp1 - fp0
        h = self.stop_heading[idx]
        along = mv[:, None, 0] * np.cos(h) + mv[:, None, 1] * np.sin(h) > 0
        red = self.stop_red[idx, tt] & self.stop_red[idx, np.maximum(tt - 1, 0)]
        ran = cross & along & red & self.stop_on[idx]
        for r, s in zip(*np.nonzero(ran)):
            i = int(idx[r])
            self._event(i, "RED_LIGHT", t, MAJOR, detail=self.scenes[i].stop_ids[s])
            major[r] = True
            self.terminate(i, "red_light", t)
        return major

    def _overspeed(self, idx, t, tt, v, cx, cy) -> None:
        cfg = self.cfg
        lim = self.maps.speed_limit_at(idx, cx, cy)
        over = (lim > 0) & (v - lim > cfg.overspeed_margin_mps)
        excused = over & self.log_over[idx, tt]
        self.inconsistent[idx] += excused
        over &= ~excused
        for r in np.nonzero(over & ~self.over_open[idx])[0]:
            self._event(int(idx[r]), "OVERSPEED", t, MINOR, value=float(v[r] - lim[r]))
        self.over_open[idx] = over

    def _contact(self, i, a, t, x, y, yaw, v, cx, cy, lateral, box) -> bool:
        """Record a first contact with agent a; classify it; return whether it is a major event."""
        cfg = self.cfg
        self.hit[i, a] = True
        sc = self.scenes[i]
        aid, acls = sc.agent_ids[a], sc.agent_class[a]
        cat = int(self.agent_cat[i, a])
        a_speed = float(self.agent_speed[i, min(t, sc.n_frames - 1), a])
        if v <= cfg.stopped_speed_mps:
            kind, fault = "STOPPED_EGO", False
        elif a_speed <= cfg.stopped_speed_mps or cat == CAT_OBJECT:
            kind, fault = "STOPPED_TRACK", True
        else:
            bearing = wrap_angle(np.arctan2(box[1] - y, box[0] - x) - yaw)
            fx, fy, fyaw, fl, fw = front_edge_box(cx, cy, yaw, self.length[i], self.width[i])
            if abs(bearing) > cfg.rear_bearing_rad:
                kind, fault = "ACTIVE_REAR", False
            elif obb_overlap(fx, fy, fyaw, fl, fw, *box):
                kind, fault = "ACTIVE_FRONT", True
            else:
                corners = box_corners(cx, cy, yaw, self.length[i], self.width[i])
                out = self.maps.outside_at(np.full(4, i), corners[:, 0], corners[:, 1]).any()
                kind, fault = "ACTIVE_LATERAL", bool(abs(lateral) > cfg.lateral_fault_offset_m or out)
        self._event(i, "CONTACT", t, MINOR, agent_id=aid, agent_class=acls, detail=kind)
        if not fault:
            return False
        if cat == CAT_OBJECT:
            self.objects_at_fault[i] += 1
            sev = MAJOR if self.objects_at_fault[i] >= cfg.objects_major_count else MINOR
        else:
            sev = MAJOR
        self._event(i, "AT_FAULT_COLLISION", t, sev, agent_id=aid, agent_class=acls, detail=kind)
        if sev == MAJOR:
            self.terminate(i, "at_fault_collision", t)
        return sev == MAJOR


class AnchorReactive(ReactiveAgents):
    """:class:`ReactiveAgents` with the leader search over all (agent, candidate) pairs, as it was."""

    def step(self, t: int, ego_box: np.ndarray, ego_v: np.ndarray, active: np.ndarray) -> None:
        """Advance the reactive agents to frame t (rows ``active``) and write boxes/speeds/validity of frame t.

        ``ego_box`` (B, 5) the ego's centre x, y, yaw, length, width at frame t - 1; ``ego_v`` (B,) [m/s].
        """
        if not self.reactive.any() or t >= self.valid.shape[1]:
            return
        rows = np.nonzero(active & self.reactive.any(axis=1))[0]
        if not len(rows):
            return
        prev = self.boxes[rows, t - 1]                                    # (k, A, 5) float32
        cand = np.concatenate([prev, ego_box[rows, None].astype(np.float32)], axis=1)   # (k, A+1, 5)
        cand_ok = np.concatenate([self.valid[rows, t - 1], np.ones((len(rows), 1), bool)], axis=1)
        cand_v = np.concatenate([self.speed[rows, t - 1], ego_v[rows, None].astype(np.float32)], axis=1)
        c, s = np.cos(prev[..., 2]), np.sin(prev[..., 2])                 # (k, A)
        dx = cand[:, None, :, 0] - prev[:, :, None, 0]                    # (k, A, A+1)
        dy = cand[:, None, :, 1] - prev[:, :, None, 1]
        lon = c[..., None] * dx + s[..., None] * dy
        lat = -s[..., None] * dx + c[..., None] * dy
        half = 0.5 * (prev[:, :, None, 3] + cand[:, None, :, 3])
        ahead = ((lon > 0.0) & (lon < LOOKAHEAD_M) & (np.abs(lat) < LATERAL_M + 0.5 * cand[:, None, :, 4])
                 & cand_ok[:, None])
        a_idx = np.arange(prev.shape[1])
        ahead[:, a_idx, a_idx] = False                                    # not its own leader
        gap = np.where(ahead, lon - half, np.inf)
        lead = np.argmin(gap, axis=2)                                     # (k, A)
        g = np.take_along_axis(gap, lead[..., None], axis=2)[..., 0]
        lead_v = np.take_along_axis(cand_v[:, None, :], lead[..., None], axis=2)[..., 0]
        v = self.v[rows]
        acc = idm_accel(v, self.v0[rows], g, v - lead_v, self.p)
        v_new = np.maximum(v + acc * self.dt, 0.0)
        s_new = np.minimum(self.s[rows] + v_new * self.dt, self.end[rows])
        r = self.reactive[rows]
        self.v[rows] = np.where(r, np.where(s_new >= self.end[rows], 0.0, v_new), self.v[rows])
        self.s[rows] = np.where(r, s_new, self.s[rows])
        x, y, yaw = self._pose(rows)
        box = self.boxes[rows, t]
        box[..., 0] = np.where(r, x, box[..., 0])
        box[..., 1] = np.where(r, y, box[..., 1])
        box[..., 2] = np.where(r, yaw, box[..., 2])
        box[..., 3:] = np.where(r[..., None], self.boxes[rows, 0, :, 3:], box[..., 3:])
        self.boxes[rows, t] = box
        self.speed[rows, t] = np.where(r, self.v[rows], self.speed[rows, t])
        self.valid[rows, t] = self.valid[rows, t] | r

    def _pose(self, rows: np.ndarray):
        """(x, y, yaw) of the reactive agents of ``rows`` at their stations along their paths."""
        st, xy, s = self.stations[rows], self.paths[rows], self.s[rows]
        last = np.maximum(self.n_points[rows] - 2, 0)
        j = self.seg[rows]
        while True:  # a step moves an agent past at most a few logged poses
            nxt = np.take_along_axis(st, np.minimum(j + 1, st.shape[2] - 1)[..., None], axis=2)[..., 0]
            move = (j < last) & (nxt <= s)
            if not move.any():
                break
            j = j + move
        self.seg[rows] = j
        p0 = np.take_along_axis(xy, j[..., None, None].repeat(2, -1), axis=2)[..., 0, :]
        p1 = np.take_along_axis(xy, (j + 1)[..., None, None].repeat(2, -1), axis=2)[..., 0, :]
        s0 = np.take_along_axis(st, j[..., None], axis=2)[..., 0]
        s1 = np.take_along_axis(st, (j + 1)[..., None], axis=2)[..., 0]
        seg = np.subtract(s1, s0, out=np.zeros_like(s1), where=np.isfinite(s1) & np.isfinite(s0))
        u = np.clip(np.where(seg > 1e-9, (s - s0) / np.maximum(seg, 1e-9), 0.0), 0.0, 1.0)
        pos = p0 + u[..., None] * (p1 - p0)
        d = p1 - p0
        yaw = np.arctan2(d[..., 1], d[..., 0])
        return pos[..., 0], pos[..., 1], yaw


class AnchorRollout(BatchRollout):
    """:class:`BatchRollout` on :class:`AnchorChecker` and :class:`AnchorReactive`, with the step and
    observation code as it was."""

    def __init__(self, scenes, rules, overlap_fn=None, agents: str = AgentMode.LOG):
        super().__init__([], rules, frozenset({"goal", "ego"}), scenes=scenes, agents=AgentMode.LOG)
        self.checker = (AnchorChecker(self.scenes, self.cfg) if overlap_fn is None
                        else AnchorChecker(self.scenes, self.cfg, overlap_fn))
        ck = self.checker
        self.reactive = (AnchorReactive(ck.boxes, ck.agent_speed, ck.agent_valid, ck.agent_cat == CAT_VEHICLE,
                                        self.cfg.dt_s) if agents == AgentMode.REACTIVE else None)

    def observations(self, rows: np.ndarray | None = None) -> Observations:
        """What the model sees at the current frame for ``rows`` (default: ``query_rows()``)."""
        rows = self.query_rows() if rows is None else np.asarray(rows, dtype=np.int64)
        t = self.t
        pose = np.stack([self.x[rows], self.y[rows], self.yaw[rows]], axis=1)
        obs = dict(episode_ids=tuple(self.episode_ids[i] for i in rows), frame_index=np.full(len(rows), t, np.int32),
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

    def _stale(self, rows: np.ndarray) -> np.ndarray:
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
        wp = self._waypoints()[rows]
        # the rule check of this frame projected the same poses (frame 0: the route start)
        station = self.checker.station[rows]
        j = next_waypoints(station, wp[:, :, 0], self._wp_n[rows])  # the rule of the converter
        w = wp[np.arange(len(rows)), j]
        cols = waypoint_observation(self.x[rows], self.y[rows], self.yaw[rows], w[:, 1], w[:, 2], w[:, 3])
        return np.stack([cols[c] for c in GOAL_FIELDS], axis=1).astype(np.float32)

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
        self.prev_v[act], self.prev_yaw[act] = self.v[act], self.yaw[act]
        nx, ny, nyaw, nv = bicycle.step(self.x[act], self.y[act], self.yaw[act], self.v[act], self.steer[act],
                                        self.speed_cmd[act], self.wheelbase[act], self.model)
        self.x[act], self.y[act], self.yaw[act], self.v[act] = nx, ny, nyaw, nv
        self.t += 1
        t = min(self.t, self.trajectory.shape[1] - 1)
        self.trajectory[act, t] = np.stack([nx, ny, nyaw, nv], axis=1)
        if self.reactive is not None:  # agents answer the ego's previous state
            cx, cy = rear_axle_to_box(px, py, pyaw, self.checker.rac)
            ego_box = np.stack([cx, cy, pyaw, self.checker.length, self.checker.width], axis=1)
            self.reactive.step(self.t, ego_box, self.prev_v, act)
        self.checker.check(self.t, self.x, self.y, self.yaw, self.v, px, py, act, pyaw)
        ended = np.array([r is not None for r in self.checker.termination])
        self.active &= ~ended
