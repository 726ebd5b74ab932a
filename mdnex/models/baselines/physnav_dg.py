"""A PhysNav-DG-style classical branch: adaptive Kalman fusion, waypoint tracking, templated rationale.

What follows the paper (arXiv 2505.01881, abstract and summaries only): a dual output
(an action and a natural-language explanation), and a *modified adaptive Kalman filter
whose noise parameters adapt to the environmental context*, fusing several sensors.

What fills the gaps the paper leaves (standard techniques, chosen here):

* the filter is an EKF over the CTRV state ``[x, y, yaw, v, yaw_rate]`` (episode-local
  ENU, m, rad, m/s, rad/s), fed by the observed pose (localisation), odometry speed, the
  IMU yaw rate and, where logged, the CAN speed as a second speed sensor;
* noise adaptation is innovation-based (Mehra 1970; Mohamed & Schwarz 1999): over a window
  of N innovations, ``R_hat = C_nu - H P- H^T`` per channel (clipped to stay positive) and
  ``Q`` grows to ``K C_nu K^T`` when the innovations say the motion model is too confident;
* the "environmental context" is the episode's scene descriptors (time of day, weather) scaling the localisation noise
  (night, rain, fog): an inferred mapping, not the paper's;
* the action comes from the filter's one-step-ahead prediction (the rollout applies a
  command one step later): pure pursuit (Coulter 1992) to a point on a cubic Hermite curve
  into the next waypoint (observed ``goal``); speed from time keeping along the route, the
  route's curvature ahead and a ramp to rest at the destination; a stop for red signal stop
  lines seen in the BEV corridor ahead, for yellow ones only where comfortable braking can
  still stop (standing in for the paper's VLM semantic cues);
* the explanation is a template filled from the chosen manoeuvre and its cause.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from mdnex import constants as C
from mdnex.geometry.se2 import to_local, wrap_angle
from mdnex.models.baselines.tracking import DenseRoute, curvature_speed_limit, timed_speed_mps
from mdnex.plugin import EpisodeInfo, ModelPlugin
from mdnex.sim.observation import CAN_FIELDS, EGO_FIELDS, GOAL_FIELDS, Actions, Observations

_G = {n: i for i, n in enumerate(GOAL_FIELDS)}
_E = {n: i for i, n in enumerate(EGO_FIELDS)}
_CAN_SPEED = CAN_FIELDS.index("can_speed_mps")
_RED = C.BEV_LAYERS.index("signal_red")
_YELLOW = C.BEV_LAYERS.index("signal_yellow")

# channel order of the measurement vector: x, y, yaw (pose), v (odometry), yaw_rate (IMU), v (CAN)
_CHANNELS = ("x", "y", "yaw", "v_odo", "yaw_rate", "v_can")
_H_ROWS = np.array([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0],
                    [0, 0, 0, 1, 0], [0, 0, 0, 0, 1], [0, 0, 0, 1, 0]], dtype=np.float64)
_R0 = np.array([0.05, 0.05, 0.01, 0.1, 0.02, 0.2]) ** 2
_R_MIN = np.array([0.01, 0.01, 0.002, 0.02, 0.005, 0.05]) ** 2
_R_MAX = np.array([0.5, 0.5, 0.05, 3.0, 1.0, 5.0]) ** 2
CONTEXT_R_SCALE = {"night": 2.0, "rain": 1.5, "fog": 2.0, "snow": 2.0}
"""Localisation-noise factor per scene tag (environmental context); an inferred mapping."""


def ctrv_predict(s: np.ndarray, P: np.ndarray, Q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One CTRV step (midpoint heading) of state (5,) and covariance (5, 5)."""
    x, y, yaw, v, w = s
    ym = yaw + 0.5 * w * dt
    c, sn = np.cos(ym), np.sin(ym)
    s_new = np.array([x + v * c * dt, y + v * sn * dt, wrap_angle(yaw + w * dt), max(v, 0.0), w])
    F = np.eye(5)
    F[0, 2], F[0, 3], F[0, 4] = -v * sn * dt, c * dt, -0.5 * v * sn * dt * dt
    F[1, 2], F[1, 3], F[1, 4] = v * c * dt, sn * dt, 0.5 * v * c * dt * dt
    F[2, 4] = dt
    return s_new, F @ P @ F.T + Q


def process_noise(yaw: float, dt: float, accel_sd: float = 2.0, yaw_accel_sd: float = 0.5) -> np.ndarray:
    """White longitudinal-acceleration and yaw-acceleration noise mapped onto the CTRV state."""
    G = np.array([[0.5 * dt * dt * np.cos(yaw), 0.0], [0.5 * dt * dt * np.sin(yaw), 0.0],
                  [0.0, 0.5 * dt * dt], [dt, 0.0], [0.0, dt]])
    return G @ np.diag([accel_sd**2, yaw_accel_sd**2]) @ G.T


@dataclass
class AdaptiveKF:
    """Innovation-adaptive EKF of one vehicle (see the module docstring)."""

    dt_s: float
    window: int = 10
    context_scale: float = 1.0
    s: np.ndarray | None = None
    P: np.ndarray = field(default_factory=lambda: np.diag([0.1, 0.1, 0.01, 0.5, 0.05]))
    R: np.ndarray = field(default_factory=lambda: _R0.copy())
    q_scale: float = 1.0
    innovations: list = field(default_factory=list)   # (6,) squared innovations, NaN where absent
    nis: float = 0.0

    def step(self, z: np.ndarray) -> np.ndarray:
        """Predict one period and update with measurements z (6,) (NaN = channel absent). Returns the state."""
        if self.s is None:
            self.s = np.array([z[0], z[1], z[2], np.nan_to_num(z[3]), np.nan_to_num(z[4])])
            return self.s.copy()
        Q = self.q_scale * process_noise(self.s[2], self.dt_s)
        s_pred, P_pred = ctrv_predict(self.s, self.P, Q, self.dt_s)
        have = np.isfinite(z)
        H = _H_ROWS[have]
        nu = z[have] - H @ s_pred
        if have[2]:
            k = int(np.sum(have[:2]))  # yaw's position among the available rows
            nu[k] = wrap_angle(nu[k])
        R_ctx = self.R.copy()
        R_ctx[:3] *= self.context_scale
        HPH = H @ P_pred @ H.T
        S = HPH + np.diag(R_ctx[have])
        K = P_pred @ H.T @ np.linalg.inv(S)
        self.s = s_pred + K @ nu
        self.s[2] = wrap_angle(self.s[2])
        self.s[3] = max(self.s[3], 0.0)
        self.P = (np.eye(5) - K @ H) @ P_pred
        self.P = 0.5 * (self.P + self.P.T)
        self.nis = float(nu @ np.linalg.solve(S, nu)) / max(len(nu), 1)
        self._adapt(have, nu, np.diag(HPH), K)
        return self.s.copy()

    def _adapt(self, have: np.ndarray, nu: np.ndarray, hph_diag: np.ndarray, K: np.ndarray) -> None:
        sq = np.full(len(_CHANNELS), np.nan)
        sq[have] = nu * nu
        self.innovations.append(sq)
        if len(self.innovations) > self.window:
            self.innovations.pop(0)
        if len(self.innovations) < self.window // 2:
            return
        arr = np.array(self.innovations)
        seen = np.isfinite(arr).any(axis=0)
        c_nu = np.full(arr.shape[1], np.nan)
        c_nu[seen] = np.nanmean(arr[:, seen], axis=0)
        hph = np.full(len(_CHANNELS), 0.0)
        hph[have] = hph_diag
        est = c_nu - hph
        ok = np.isfinite(est)
        self.R[ok] = np.clip(est[ok], _R_MIN[ok], _R_MAX[ok])
        # Q: compare the innovation-implied state correction with the model's process noise
        q_hat = K @ np.diag(c_nu[have]) @ K.T
        q_model = process_noise(self.s[2], self.dt_s)
        ratio = float(np.trace(q_hat) / max(np.trace(q_model), 1e-12))
        self.q_scale = float(np.clip(0.8 * self.q_scale + 0.2 * ratio, 0.5, 20.0))


@dataclass
class _Episode:
    kf: AdaptiveKF
    kf_before: AdaptiveKF | None
    last_frame: int
    wheelbase_m: float
    v_max_mps: float
    front_m: float
    route: DenseRoute
    duration_s: float
    station_m: float | None = None


def _copy_kf(kf: AdaptiveKF) -> AdaptiveKF:
    return AdaptiveKF(dt_s=kf.dt_s, window=kf.window, context_scale=kf.context_scale,
                      s=None if kf.s is None else kf.s.copy(), P=kf.P.copy(), R=kf.R.copy(),
                      q_scale=kf.q_scale, innovations=[a.copy() for a in kf.innovations], nis=kf.nis)


def hermite_point(wx: float, wy: float, wyaw: float, dist_m: float) -> tuple[float, float, float]:
    """Point ``dist_m`` of arc along the Hermite curve from the ego (origin, heading +x) to a waypoint.

    Returns (x, y, curvature_max [1/m]) in the ego frame.
    """
    d = float(np.hypot(wx, wy))
    t = np.linspace(0.0, 1.0, 41)
    h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
    h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
    px = h10 * d + h01 * wx + h11 * d * np.cos(wyaw)
    py = h01 * wy + h11 * d * np.sin(wyaw)
    del h00  # starts at the origin
    seg = np.hypot(np.diff(px), np.diff(py))
    st = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.unwrap(np.arctan2(np.gradient(py), np.gradient(px)))
    kappa = np.abs(np.gradient(heading) / np.maximum(np.gradient(st), 1e-6))
    s = min(dist_m, st[-1])
    return float(np.interp(s, st, px)), float(np.interp(s, st, py)), float(np.max(kappa))


def red_stop_distance_m(bev: np.ndarray, half_width_m: float = 1.2, resolution_mpp: float = C.BEV_RESOLUTION_MPP,
                        layer: int = _RED) -> float:
    """Distance ahead of the rear axle [m] to the nearest stop line of ``layer`` (red by default)
    in the ego corridor, or inf.

    ``bev`` is one (C, 256, 256) heading-up crop: row 0 far ahead, column 0 on the ego's left,
    rear axle at pixel (127, 127).
    """
    centre = bev.shape[-1] // 2 - 1  # the rear axle is the centre of pixel (127, 127)
    half = int(round(half_width_m / resolution_mpp))
    c0, c1 = centre - half, centre + half + 1
    ahead = bev[layer, :centre, c0:c1].any(axis=1)  # rows ahead of the ego
    rows = np.nonzero(ahead)[0]
    if len(rows) == 0:
        return float("inf")
    return float((centre - rows.max()) * resolution_mpp)


class PhysNavDGModel(ModelPlugin):
    name = "physnav-dg"
    description = "PhysNav-DG-style branch: adaptive Kalman fusion + waypoint tracking + templated rationale."
    inputs = frozenset({"goal", "ego", "can", "bev"})

    def __init__(self, lat_accel_mps2: float = 2.5, window: int = 10, stop_decel_mps2: float = 3.0) -> None:
        super().__init__(lat_accel_mps2=float(lat_accel_mps2), window=int(window),
                         stop_decel_mps2=float(stop_decel_mps2))
        self.lat_accel_mps2 = float(lat_accel_mps2)
        self.window = int(window)
        self.stop_decel_mps2 = float(stop_decel_mps2)
        self._eps: dict[str, _Episode] = {}

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for info in episodes:
            tags = {str(info.scene.get(k, "")).lower() for k in ("time_of_day", "weather")}
            scale = float(np.prod([CONTEXT_R_SCALE[t] for t in tags if t in CONTEXT_R_SCALE])) if tags else 1.0
            ro = info.rules.rollout
            self._eps[info.episode_id] = _Episode(
                kf=AdaptiveKF(dt_s=float(ro.dt_s), window=self.window, context_scale=scale),
                kf_before=None, last_frame=-1, wheelbase_m=info.vehicle.wheelbase_m,
                v_max_mps=float(ro.v_max_mps),
                front_m=info.vehicle.rear_axle_to_center_m + 0.5 * info.vehicle.length_m,
                route=DenseRoute.from_route(info.route), duration_s=float(info.time_limit_s))

    def act(self, observations: Observations) -> Actions:
        n = len(observations)
        steer, speed, conf = np.empty(n), np.empty(n), np.empty(n)
        texts: list[str] = []
        for i, eid in enumerate(observations.episode_ids):
            ep = self._eps[eid]
            fi = int(observations.frame_index[i])
            if fi == ep.last_frame and ep.kf_before is not None:  # a repeated query: redo, don't advance
                ep.kf = _copy_kf(ep.kf_before)
            else:
                ep.kf_before = _copy_kf(ep.kf)
            ep.last_frame = fi
            bev = observations.bev[i] if observations.bev is not None else None
            can_v = observations.can[i, _CAN_SPEED] if observations.can is not None else np.nan
            steer[i], speed[i], conf[i], text = self._one(ep, observations.pose[i], observations.ego[i],
                                                         observations.goal[i], float(can_v), bev,
                                                         fi * ep.kf.dt_s)
            texts.append(text)
        return Actions(steer_rad=steer, speed_norm=speed, explanation=tuple(texts), confidence=conf)

    def _one(self, ep: _Episode, pose, ego, goal, can_v: float, bev, t_s: float) -> tuple[float, float, float, str]:
        z = np.array([pose[0], pose[1], pose[2], ego[_E["speed_mps"]], ego[_E["yaw_rate_radps"]], can_v],
                     dtype=np.float64)
        s = ep.kf.step(z)
        # the command takes effect one step later: act from the predicted pose
        s1, _ = ctrv_predict(s, ep.kf.P, np.zeros((5, 5)), ep.kf.dt_s)
        wx_w = float(pose[0]) + float(goal[_G["wp_east_m"]])
        wy_w = float(pose[1]) + float(goal[_G["wp_north_m"]])
        wyaw_w = float(pose[2]) + float(goal[_G["wp_rel_yaw_rad"]])
        wx, wy = to_local(wx_w, wy_w, s1[0], s1[1], s1[2])
        wyaw = float(wrap_angle(wyaw_w - s1[2]))
        v = float(s1[3])
        ld = float(np.clip(3.0 + 0.6 * v, 3.0, 15.0))
        tx, ty, _ = hermite_point(float(wx), float(wy), wyaw, ld)
        ld2 = tx * tx + ty * ty
        steer = float(np.arctan(2.0 * ep.wheelbase_m * ty / ld2)) if ld2 > 1e-6 else 0.0
        # speed: curvature of the road ahead and rest at the destination, from the filtered pose
        ep.station_m = ep.route.project(float(s1[0]), float(s1[1]), ep.station_m)
        cruise = timed_speed_mps(ep.route, ep.station_m, t_s + ep.kf.dt_s, ep.duration_s, ep.v_max_mps)
        v_curve = curvature_speed_limit(ep.route, ep.station_m, cruise, self.lat_accel_mps2, stop_at_goal=False)
        v_cmd = curvature_speed_limit(ep.route, ep.station_m, cruise, self.lat_accel_mps2)
        reason = "curve" if v_curve < cruise - 0.5 else "goal" if v_cmd < v_curve - 0.5 else "clear"
        if bev is not None:
            # red: stop wherever braking (up to 8 m/s^2) still can; yellow: only with comfortable braking
            d_red = red_stop_distance_m(bev, layer=_RED) - ep.front_m - 1.0
            d_yellow = red_stop_distance_m(bev, layer=_YELLOW) - ep.front_m - 1.0
            stops = [d for d, decel in ((d_red, 8.0), (d_yellow, self.stop_decel_mps2))
                     if np.isfinite(d) and v * v / (2.0 * decel) < d + 0.5]
            if stops:
                v_cmd = min(v_cmd, float(np.sqrt(2.0 * self.stop_decel_mps2 * max(min(stops), 0.0))))
                reason = "red"
        text = _explain(steer, v_cmd, v, reason, float(np.hypot(wx, wy)))
        conf = float(np.clip(1.0 / (1.0 + ep.kf.nis), 0.0, 1.0))
        return steer, float(np.clip(v_cmd / ep.v_max_mps, 0.0, 1.0)), conf, text


def _explain(steer_rad: float, v_cmd: float, v: float, reason: str, wp_dist_m: float) -> str:
    if reason == "red" and v_cmd < 0.5:
        return "The car stops because the light ahead is red."
    if reason == "red":
        return "The car slows down because the light ahead is turning red."
    if reason == "goal":
        return ("The car stops because it has reached its destination." if v_cmd < 0.5
                else "The car slows down because it is close to its destination.")
    turn = "left" if steer_rad > 0.05 else "right" if steer_rad < -0.05 else None
    if turn:
        why = "the road curves ahead" if reason == "curve" else f"the next waypoint is {wp_dist_m:.0f} m ahead"
        return f"The car turns {turn} because {why}."
    if v_cmd > v + 0.5:
        return "The car accelerates because the road ahead is clear."
    if v_cmd < v - 0.5:
        return "The car slows down because the road curves ahead." if reason == "curve" else \
            "The car slows down to keep its pace along the route."
    return "The car keeps its lane because the route continues straight."
