"""Per-step rule tests for a batch of episodes stepping together (rules v1 and v2).

:class:`RuleChecker` pads the episodes' :class:`~mdnex.metrics.scene.Scene` arrays to
common shapes once; each :meth:`RuleChecker.check` call then tests every active
episode at one frame with array operations only (box overlaps, raster lookups, route
projection, stop-line crossings). Events become :class:`Infraction` records; the first
major one terminates its episode.
"""

from __future__ import annotations

import numpy as np

from mdnex.geometry.boxes import box_corners, front_edge_box, obb_overlap
from mdnex.geometry.se2 import to_local, wrap_angle
from mdnex.metrics.config import MAJOR, MINOR, MetricConfig
from mdnex.metrics.maps import OFFROAD, MapBatch, sector_of
from mdnex.metrics.outcome import EpisodeOutcome, Infraction
from mdnex.metrics.scene import Scene, front_point, segments_cross

CAT_VEHICLE, CAT_VRU, CAT_OBJECT = 0, 1, 2
ROUTE_EXTENSION_M = 100.0
"""The route polyline continues straight this far beyond the logged start and end [m]."""
CULL_MARGIN_M = 0.5
"""Slack of the contact broad phase [m]: pairs whose centres are further apart than the two boxes'
half-diagonals plus this are not passed to the overlap test (they cannot overlap)."""
_CORNER_FX = np.array([1.0, 1.0, -1.0, -1.0])
_CORNER_FY = np.array([1.0, -1.0, -1.0, 1.0])


def extended_route(scene: Scene, extension_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Route vertices (R + 2, 2) with straight extensions along ``scene.route_end_yaw``, and stations."""
    xy, st = scene.route_xy, scene.route_station
    y0, y1 = scene.route_end_yaw
    head = xy[0] - extension_m * np.array([np.cos(y0), np.sin(y0)])
    tail = xy[-1] + extension_m * np.array([np.cos(y1), np.sin(y1)])
    return np.vstack([head, xy, tail]), np.concatenate([[-extension_m], st, [st[-1] + extension_m]])


def _pad(arrays: list[np.ndarray], shape: tuple, fill, dtype) -> np.ndarray:
    out = np.full((len(arrays),) + shape, fill, dtype=dtype)
    for i, a in enumerate(arrays):
        out[(i,) + tuple(slice(0, d) for d in a.shape)] = a
    return out


class RouteBatch:
    """Padded route polylines (B, R) with their segment data, for repeated projection."""

    def __init__(self, rx: np.ndarray, ry: np.ndarray, rst: np.ndarray):
        self.ax, self.ay, self.rst = rx[:, :-1], ry[:, :-1], rst[:, :-1]
        self.dx, self.dy = np.diff(rx, axis=1), np.diff(ry, axis=1)
        seg2 = self.dx * self.dx + self.dy * self.dy
        self.inv_seg2 = 1.0 / np.maximum(seg2, 1e-12)
        self.seg_len = np.sqrt(seg2)

    def project(self, rows: np.ndarray | None, px: np.ndarray, py: np.ndarray):
        """Project points (k,) of episodes ``rows`` (None: all B, in order) onto their routes.

        Returns (station [m], lateral [m], left +), each (k,). With ``rows=None`` the (B, R) arrays
        are used as they are (no per-step gather of them)."""
        if rows is None:
            dx, dy, ax, ay, inv = self.dx, self.dy, self.ax, self.ay, self.inv_seg2
            rst, seg_len = self.rst, self.seg_len
        else:
            dx, dy, ax, ay, inv = self.dx[rows], self.dy[rows], self.ax[rows], self.ay[rows], self.inv_seg2[rows]
            rst, seg_len = self.rst[rows], self.seg_len[rows]
        qx, qy = px[:, None] - ax, py[:, None] - ay
        u = np.clip((qx * dx + qy * dy) * inv, 0.0, 1.0)
        ex, ey = qx - u * dx, qy - u * dy
        j = np.argmin(ex * ex + ey * ey, axis=1)
        r = np.arange(len(j))
        station = rst[r, j] + u[r, j] * seg_len[r, j]
        cross = dx[r, j] * qy[r, j] - dy[r, j] * qx[r, j]
        return station, np.where(cross < 0, -1.0, 1.0) * np.hypot(ex[r, j], ey[r, j])


class RuleChecker:
    """Batched rule state of B episodes (see the module docstring)."""

    def __init__(self, scenes: list[Scene], cfg: MetricConfig, overlap_fn=obb_overlap):
        self.overlap_fn = overlap_fn  # (ego box..., agent box...) -> bool, broadcast like obb_overlap
        self.scenes = scenes
        self.cfg = cfg
        b = self.b = len(scenes)
        self.n_frames = np.array([s.n_frames for s in scenes], np.int64)
        tmax = int(self.n_frames.max())
        self.n_min = int(self.n_frames.min())
        amax = max([len(s.agent_ids) for s in scenes] + [1])
        smax = max([len(s.stop_ids) for s in scenes] + [1])
        self.length = np.array([s.length_m for s in scenes])
        self.width = np.array([s.width_m for s in scenes])
        self.rac = np.array([s.rear_axle_to_center_m for s in scenes])
        self.boxes = _pad([s.agent_boxes for s in scenes], (tmax, amax, 5), 0.0, np.float32)
        self.agent_speed = _pad([s.agent_speed for s in scenes], (tmax, amax), 0.0, np.float32)
        self.agent_valid = _pad([s.agent_valid for s in scenes], (tmax, amax), False, bool)
        self.log_contact = _pad([s.log_contact for s in scenes], (tmax, amax), False, bool)
        self.excluded = self.log_contact[:, 0, :].copy()     # overlapping at t0: never counted
        cat = {**{c: CAT_VEHICLE for c in cfg.vehicle_classes}, **{c: CAT_VRU for c in cfg.vru_classes},
               **{c: CAT_OBJECT for c in cfg.object_classes}}
        self.agent_cat = _pad([np.array([cat.get(c, CAT_OBJECT) for c in s.agent_class], np.int8)
                               for s in scenes], (amax,), CAT_OBJECT, np.int8)
        # routes extended straight beyond both ends (so overshooting the logged end is measured
        # along the road, not as a distance to the end point), padded by repeating the last vertex
        ext = [extended_route(s, ROUTE_EXTENSION_M) for s in scenes]
        rmax = max(len(e[0]) for e in ext)
        self.rx = np.stack([np.pad(e[0][:, 0], (0, rmax - len(e[0])), mode="edge") for e in ext])
        self.ry = np.stack([np.pad(e[0][:, 1], (0, rmax - len(e[0])), mode="edge") for e in ext])
        self.rst = np.stack([np.pad(e[1], (0, rmax - len(e[0])), mode="edge") for e in ext])
        self.routes = RouteBatch(self.rx, self.ry, self.rst)
        self.stop_lines = _pad([s.stop_lines for s in scenes], (smax, 2, 2), 0.0, np.float64)
        self.stop_heading = _pad([s.stop_heading for s in scenes], (smax,), 0.0, np.float64)
        self.stop_red = _pad([s.stop_red for s in scenes], (tmax, smax), False, bool)
        self.stop_on = _pad([~s.stop_log_red for s in scenes], (smax,), False, bool)
        self.log_offroad = _pad([s.log_offroad for s in scenes], (tmax,), False, bool)
        self.log_wrong = _pad([s.log_wrong_way for s in scenes], (tmax,), False, bool)
        self.log_over = _pad([s.log_overspeed for s in scenes], (tmax,), False, bool)
        self.ego_log = _pad([s.ego_log for s in scenes], (tmax, 4), 0.0, np.float64)
        self.maps = MapBatch([s.maps for s in scenes])
        self.any_stop = bool(self.stop_on.any())
        self.any_limit = any(s.maps.has_limits for s in scenes)
        self.goal_frame = np.array([s.goal_frame for s in scenes], np.int64)
        self.goal_station = np.array([s.goal_station_m for s in scenes])
        self.goal_gate = (self.goal_frame - int(round(cfg.goal_earliest_before_s / cfg.dt_s))
                          if cfg.goal_earliest_before_s is not None else np.zeros(b, np.int64))
        # stop goals (v2): reach the goal position and stay there up to the goal time
        self.stop_goal = (self.goal_station < cfg.goal_stationary_below_m if cfg.goal_stationary_below_m is not None
                           else np.zeros(b, bool))
        self.band_entered = np.zeros(b, bool)
        self.band_left = np.zeros(b, bool)
        self.goal_xy = np.stack([s.route_xy[-1] if s.nav_route is not None else s.ego_log[s.goal_frame, :2]
                                 for s in scenes])
        # rollout state of the rules
        self.hit = np.zeros((b, amax), bool)
        self.objects_at_fault = np.zeros(b, np.int64)
        self.ww_buf = np.zeros((b, cfg.wrong_way_window_steps))
        self.ww_open = np.zeros(b, bool)
        self.over_open = np.zeros(b, bool)
        self.events: list[list[Infraction]] = [[] for _ in range(b)]
        self.termination = np.array([None] * b, dtype=object)
        self.term_step = np.zeros(b, np.int64)
        self.goal_reached = np.zeros(b, bool)
        self.inconsistent = np.zeros(b, np.int64)
        self.stale = np.zeros(b, np.int64)
        self.steps = np.zeros(b, np.int64)
        self.path = np.zeros(b)
        self.station = np.zeros(b)
        self.lateral = np.zeros(b)
        self.ended = np.zeros(b, bool)
        """(B,) whether ``termination`` is set (read once per step by the rollout instead of the object array)."""
        self.stale_now = np.zeros(b, bool)
        """(B,) the stale flag of the last :meth:`check` at frame ``stale_t`` (the rollout's observations reuse it)."""
        self.stale_t = -1
        # broad phase of the contact test. Every point of a box lies within its half-diagonal of its
        # centre, so two boxes whose centres are further apart than the sum of their half-diagonals
        # plus CULL_MARGIN_M are at least the margin apart; one of the four box axes then separates
        # their projections by at least margin / sqrt(2) (the exterior angles of the two boxes'
        # Minkowski difference are at most 90 degrees), far beyond the float32 rounding of
        # obb_overlap. Culling those pairs before the separating-axis test leaves its result unchanged.
        # The agent radius is the largest over the episode's frames (reactive agents keep their
        # frame-0 size), so it holds at every step in both agent modes.
        diag = 0.5 * np.hypot(self.boxes[..., 3].astype(np.float64), self.boxes[..., 4].astype(np.float64))
        ego_reach = 0.5 * np.hypot(self.length, self.width)
        self.reach2 = (diag.max(axis=1) + ego_reach[:, None] + CULL_MARGIN_M) ** 2   # (B, A) [m^2]
        self.live = ~self.excluded
        """(B, A) agents a contact may still be recorded with: not overlapping at frame 0, not hit yet."""
        # corner offsets along / across the ego heading, in the arithmetic of box_corners (same bits)
        self.corner_lx = (0.5 * self.length)[:, None] * _CORNER_FX                         # (B, 4) [m]
        self.corner_ly = (0.5 * self.width)[:, None] * _CORNER_FY

    # --- events ------------------------------------------------------------------------------
    def _event(self, i: int, name: str, t: int, severity: str, **kw) -> None:
        self.events[i].append(Infraction(name, int(t), round(t * self.cfg.dt_s, 6), severity, **kw))

    def terminate(self, i: int, reason: str, t: int) -> None:
        if self.termination[i] is None:
            self.termination[i] = reason
            self.term_step[i] = t
            self.ended[i] = True

    def fail(self, i: int, t: int, detail: str) -> None:
        """INVALID_OUTPUT for episode i at frame t (bad action, plugin error, latency overrun)."""
        if self.termination[i] is None:
            self._event(i, "INVALID_OUTPUT", t, MAJOR, detail=" ".join(str(detail).split())[:200])
            self.terminate(i, "invalid_output", t)

    # --- one step ----------------------------------------------------------------------------
    def check(self, t: int, x, y, yaw, v, px, py, active: np.ndarray, pyaw=None) -> None:
        """Test frame t for the active episodes; (x, y, yaw, v) now, (px, py, pyaw) the previous pose.

        All state arrays are (B,) [m, rad, m/s]; only rows with ``active`` are read. Terminated
        episodes get ``termination`` set (and ``ended``); the caller deactivates them. Array
        operations only, over the k active rows; Python runs per event, never per agent or row.
        """
        cfg = self.cfg
        idx = np.flatnonzero(active)
        if not len(idx):
            return
        pyaw = yaw if pyaw is None else pyaw
        # every episode active at a frame all of them have: basic slices (views) instead of gathers
        full = len(idx) == self.b and t < self.n_min
        if full:
            def rows(a):
                return a

            def at(a):   # (B, T, ...) at frame t
                return a[:, t]
            tt = np.full(self.b, t)
            x, y, yaw, v, px, py, pyaw = (np.asarray(a) for a in (x, y, yaw, v, px, py, pyaw))
        else:
            def rows(a):
                return a[idx]

            def at(a):
                return a[idx, tt]
            tt = np.minimum(t, self.n_frames[idx] - 1)
            x, y, yaw, v, px, py, pyaw = (np.asarray(a)[idx] for a in (x, y, yaw, v, px, py, pyaw))
        self.steps[idx] += 1
        step_len = np.hypot(x - px, y - py)
        self.path[idx] += step_len
        station, lateral = self.routes.project(None if full else idx, x, y)
        self.station[idx], self.lateral[idx] = station, lateral
        major = np.zeros(len(idx), bool)

        # stale observation (trust region around the logged pose of this frame)
        lg = at(self.ego_log)
        dl, dt_ = to_local(x, y, lg[:, 0], lg[:, 1], lg[:, 2])
        scale = np.clip(0.5 + 0.5 * (lg[:, 3] - cfg.stale_speed0_mps) / cfg.stale_span_mps, cfg.stale_scale_min, 1.0)
        stale = (np.abs(dt_) > cfg.stale_lateral_m * scale) | (np.abs(dl) > cfg.stale_longitudinal_m * scale)
        self.stale[idx] += stale
        self.stale_now[idx], self.stale_t = stale, t

        # contacts with the agents: a centre-distance cull (k, A), then the overlap test on the few
        # pairs left (in row-major order, as a full (k, A) test would list them)
        c, s = np.cos(yaw), np.sin(yaw)
        rac = rows(self.rac)
        cx, cy = x + c * rac, y + s * rac                              # rear_axle_to_box, same arithmetic
        box = at(self.boxes)                                           # (k, A, 5) float32
        ddx, ddy = box[..., 0] - cx[:, None], box[..., 1] - cy[:, None]
        near = (ddx * ddx + ddy * ddy <= rows(self.reach2)) & at(self.agent_valid) & rows(self.live)
        if near.any():
            r, a = np.nonzero(near)
            ii = idx[r]
            bx = self.boxes[ii, tt[r], a]                              # (n, 5)
            ov = np.asarray(self.overlap_fn(cx[r], cy[r], yaw[r], self.length[ii], self.width[ii],
                                            bx[:, 0], bx[:, 1], bx[:, 2], bx[:, 3], bx[:, 4]), bool)
            if ov.any():
                r, a, bx = r[ov], a[ov], bx[ov]
                logged = self.log_contact[idx[r], tt[r], a]
                if logged.any():
                    np.add.at(self.inconsistent, idx[r[logged]], 1)
                    r, a, bx = r[~logged], a[~logged], bx[~logged]
                for rr, aa, box in zip(r.tolist(), a.tolist(), bx):
                    major[rr] |= self._contact(int(idx[rr]), aa, t, x[rr], y[rr], yaw[rr], v[rr], cx[rr], cy[rr],
                                               lateral[rr], box)

        # map cells of the four box corners (box_corners' arithmetic) and of the box centre, in one lookup
        lx, ly = rows(self.corner_lx), rows(self.corner_ly)
        qx = np.concatenate([cx[:, None] + c[:, None] * lx - s[:, None] * ly, cx[:, None]], axis=1)  # (k, 5)
        qy = np.concatenate([cy[:, None] + s[:, None] * lx + c[:, None] * ly, cy[:, None]], axis=1)
        cell = self.maps.index_rows(idx, qx, qy)

        # off-road: any corner beyond the tolerance from the drivable union
        off = ((self.maps.flags[cell[:, :4]] & OFFROAD) != 0).any(axis=1)
        excused = off & at(self.log_offroad)
        self.inconsistent[idx] += excused
        for r in np.flatnonzero(off & ~excused):
            self._event(int(idx[r]), "OFF_ROAD", t, MAJOR)
            major[r] = True
            self.terminate(int(idx[r]), "off_road", t)

        # wrong way: displacement while in lanes of incompatible direction, over a sliding window
        bits = self.maps.lane_bits[cell[:, 4]]
        sec = sector_of(yaw, cfg.heading_sectors).astype(np.uint16)
        wrong = ((bits >> sec) & 1) == 0
        excused = wrong & at(self.log_wrong)
        self.inconsistent[idx] += excused
        wrong &= ~excused
        self.ww_buf[idx, t % cfg.wrong_way_window_steps] = np.where(wrong, step_len, 0.0)
        ww = self.ww_buf[idx].sum(axis=1)
        for r in np.flatnonzero(ww >= cfg.wrong_way_minor_m):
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
            self._overspeed(idx, t, tt, v, self.maps.speed_limit[cell[:, 4]] * 0.01)

        # off route: too far from the logged path
        for r in np.flatnonzero(np.abs(lateral) > cfg.off_route_m):
            self._event(int(idx[r]), "OFF_ROUTE", t, MAJOR, value=float(abs(lateral[r])))
            major[r] = True
            self.terminate(int(idx[r]), "off_route", t)

        # goal, once its test is open and no major infraction happened now. A stop goal (v2: route
        # shorter than goal_stationary_below_m) is reached by coming within goal_station_tol_m of
        # the goal position and staying there up to the goal time (time limit - goal_lead_s)
        in_band = ((np.abs(rows(self.goal_station) - station) <= cfg.goal_station_tol_m)
                   & (np.abs(lateral) <= cfg.goal_lateral_tol_m))
        stop = rows(self.stop_goal)
        if stop.any():
            near = np.hypot(x - self.goal_xy[idx, 0], y - self.goal_xy[idx, 1]) <= cfg.goal_station_tol_m
            self.band_left[idx] |= stop & self.band_entered[idx] & ~near
            self.band_entered[idx] |= stop & near
            stayed = near & ~self.band_left[idx] & (tt >= self.goal_frame[idx])
            in_band = np.where(stop, stayed, in_band)
        goal = (tt >= rows(self.goal_gate)) & in_band & ~major
        for r in np.flatnonzero(goal):
            i = int(idx[r])
            if self.termination[i] is None:
                self.goal_reached[i] = True
                self.terminate(i, "goal", t)

        # time limit: the last logged frame
        for r in np.flatnonzero(tt >= rows(self.n_frames) - 1):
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

    def _overspeed(self, idx, t, tt, v, lim) -> None:
        """OVERSPEED events; ``lim`` (k,) the lane limit [m/s] at the box centres, 0 where none."""
        cfg = self.cfg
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
        self.live[i, a] = False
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

    # --- results -------------------------------------------------------------------------------
    def progress_ratio(self, i: int) -> float:
        """min(1, max(ds_ego, sat) / max(ds_expert, sat)) at the current step; 0 when ds_ego < -backward."""
        cfg = self.cfg
        t = int(min(self.steps[i], self.n_frames[i] - 1))
        ds_ego = float(self.station[i])
        ds_exp = float(self.scenes[i].expert_station[t])
        if ds_ego < -cfg.progress_backward_m:
            return 0.0
        return float(min(1.0, max(ds_ego, cfg.progress_saturation_m) / max(ds_exp, cfg.progress_saturation_m)))

    def outcome(self, i: int, trajectory: np.ndarray, queries: int) -> EpisodeOutcome:
        """The outcome of a terminated episode i; ``trajectory`` (K, 4) up to its termination frame."""
        cfg = self.cfg
        sc = self.scenes[i]
        reason = self.termination[i]
        if reason is None:
            raise RuntimeError(f"episode {sc.episode_id} has not terminated")
        success = bool(self.goal_reached[i]) and not any(e.severity == MAJOR for e in self.events[i])
        l_opt = max(float(self.goal_station[i]), 0.0)
        p = float(self.path[i])
        sat = cfg.spl_saturation_m
        spl = max(l_opt, sat) / max(p, l_opt, sat) if success else 0.0
        steps = max(int(self.steps[i]), 1)
        return EpisodeOutcome(
            episode_id=sc.episode_id, log_id=sc.log_id, source=sc.source, tags=sc.tags, success=success,
            spl=float(min(max(spl, 0.0), 1.0)), goal_reached=bool(self.goal_reached[i]), termination=str(reason),
            termination_step=int(self.term_step[i]), termination_time_s=float(self.term_step[i] * cfg.dt_s),
            path_length_m=p, optimal_length_m=l_opt, progress_ratio=self.progress_ratio(i),
            infractions=tuple(self.events[i]), stale_share=float(self.stale[i] / steps), queries=int(queries),
            log_inconsistent=int(self.inconsistent[i]), trajectory=trajectory)
