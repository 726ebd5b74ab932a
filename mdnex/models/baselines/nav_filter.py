"""PhysNav-DG's classical branch: an innovation-adaptive EKF localising the ego from its sensors.

State ``s = [x_m, y_m, yaw_rad, v_mps, yaw_rate_radps]`` (episode-local ENU), a CTRV motion
model. Measurements per query, from the ``sensors`` input (``observation.SENSOR_FIELDS``):

* GNSS position ``gnss_x_m, gnss_y_m`` (absent on dropout);
* wheel speed ``wheel_speed_mps`` and IMU yaw rate ``imu_yaw_rate_radps``;
* a map-matching pseudo-measurement: the lateral offset from the route centreline is 0 with
  std :data:`MAP_LATERAL_SD_M` (road-constrained navigation filtering: the car keeps its lane).

Noise adaptation (Mehra 1970; Mohamed & Schwarz 1999): over a window of N innovations,
``R_hat = C_nu - H P- H^T`` per sensor channel (clipped), and ``Q`` grows to ``K C_nu K^T`` when the
innovations say the motion model is too confident. The *environmental context* scales the GNSS
noise before adaptation: the scene descriptors (night, rain, fog, snow; :data:`CONTEXT_R_SCALE`)
and the ``gnss_degraded`` flag of an urban-canyon stretch (:data:`CANYON_R_SCALE`); the adapted
quantity is the context-free base noise.

:class:`RawLocaliser` is the same interface without fusion (the ablation ``filter=False``): the
latest GNSS fix as position, the integrated gyro as heading, the wheel speed as speed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mdnex.geometry.se2 import wrap_angle
from mdnex.sim.observation import SENSOR_FIELDS

_S = {n: i for i, n in enumerate(SENSOR_FIELDS)}
CHANNELS = ("gnss_x", "gnss_y", "wheel_v", "imu_yaw_rate")
"""Adapted measurement channels, in the order of :data:`R0`."""
_H = np.array([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]], dtype=np.float64)
R0 = np.array([1.5, 1.5, 0.1, 0.01]) ** 2
"""Initial measurement variances [m^2, m^2, (m/s)^2, (rad/s)^2]."""
R_MIN = np.array([0.3, 0.3, 0.02, 0.003]) ** 2
R_MAX = np.array([10.0, 10.0, 1.0, 0.1]) ** 2
MAP_LATERAL_SD_M = 0.5
"""Std of the map-matching pseudo-measurement (lateral offset from the route centreline) [m]."""
CONTEXT_R_SCALE = {"night": 2.0, "rain": 1.5, "fog": 2.0, "snow": 2.0}
"""GNSS-noise factor per scene tag (environmental context); an inferred mapping."""
CANYON_R_SCALE = 39.0
"""GNSS-noise factor in an urban-canyon stretch: (5.0 m / 0.8 m)^2, the documented sensor model's ratio."""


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


def _lane_row(route_pt: tuple[float, float, float] | None):
    """(H row (5,), z) of the map pseudo-measurement at a route point (x, y, yaw), or None."""
    if route_pt is None:
        return None
    rx, ry, ryaw = route_pt
    h = np.array([-np.sin(ryaw), np.cos(ryaw), 0.0, 0.0, 0.0])
    return h, float(h[0] * rx + h[1] * ry)


@dataclass
class AdaptiveKF:
    """Innovation-adaptive EKF of one vehicle (see the module docstring). ``context_scale`` multiplies the
    GNSS variances for the whole episode (scene tags)."""

    dt_s: float
    window: int = 10
    context_scale: float = 1.0
    s: np.ndarray | None = None
    P: np.ndarray = field(default_factory=lambda: np.diag([0.05, 0.05, 0.01, 0.5, 0.05]))
    R: np.ndarray = field(default_factory=lambda: R0.copy())
    q_scale: float = 1.0
    innovations: list = field(default_factory=list)   # (4,) squared innovations / context, NaN where absent
    nis: float = 0.0

    def start(self, x_m: float, y_m: float, yaw_rad: float, v_mps: float) -> None:
        """Initialise at a known pose (the episode origin) and speed."""
        self.s = np.array([x_m, y_m, yaw_rad, max(v_mps, 0.0), 0.0])

    def copy(self) -> AdaptiveKF:
        return AdaptiveKF(dt_s=self.dt_s, window=self.window, context_scale=self.context_scale,
                          s=None if self.s is None else self.s.copy(), P=self.P.copy(), R=self.R.copy(),
                          q_scale=self.q_scale, innovations=[a.copy() for a in self.innovations], nis=self.nis)

    def step(self, sensors: np.ndarray, route_pt: tuple[float, float, float] | None = None,
             dt_s: float | None = None) -> np.ndarray:
        """Predict ``dt_s`` (default: one period) and update with one ``SENSOR_FIELDS`` row (6,) and, when
        given, the map pseudo-measurement at route point (x, y, yaw). Returns the state (5,)."""
        dt = self.dt_s if dt_s is None else float(dt_s)
        z = np.array([sensors[_S["gnss_x_m"]], sensors[_S["gnss_y_m"]], sensors[_S["wheel_speed_mps"]],
                      sensors[_S["imu_yaw_rate_radps"]]], dtype=np.float64)
        ctx = np.array([1.0, 1.0, 1.0, 1.0])
        ctx[:2] = self.context_scale * (CANYON_R_SCALE if sensors[_S["gnss_degraded"]] > 0.5 else 1.0)
        if self.s is None:
            self.start(0.0 if not np.isfinite(z[0]) else z[0], 0.0 if not np.isfinite(z[1]) else z[1], 0.0,
                       float(np.nan_to_num(z[2])))
            return self.s.copy()
        Q = self.q_scale * process_noise(self.s[2], dt)
        s_pred, P_pred = ctrv_predict(self.s, self.P, Q, dt)
        have = np.isfinite(z)
        H, nu, r = _H[have], z[have] - _H[have] @ s_pred, (self.R * ctx)[have]
        lane = _lane_row(route_pt)
        if lane is not None:
            H = np.vstack([H, lane[0]])
            nu = np.append(nu, lane[1] - lane[0] @ s_pred)
            r = np.append(r, MAP_LATERAL_SD_M**2)
        HPH = H @ P_pred @ H.T
        S = HPH + np.diag(r)
        K = P_pred @ H.T @ np.linalg.inv(S)
        self.s = s_pred + K @ nu
        self.s[2] = wrap_angle(self.s[2])
        self.s[3] = max(self.s[3], 0.0)
        self.P = (np.eye(5) - K @ H) @ P_pred
        self.P = 0.5 * (self.P + self.P.T)
        self.nis = float(nu @ np.linalg.solve(S, nu)) / max(len(nu), 1)
        k = int(have.sum())
        self._adapt(have, nu[:k], np.diag(HPH)[:k], ctx[have], K[:, :k])
        return self.s.copy()

    def _adapt(self, have: np.ndarray, nu: np.ndarray, hph_diag: np.ndarray, ctx: np.ndarray, K: np.ndarray) -> None:
        sq = np.full(len(CHANNELS), np.nan)
        sq[have] = nu * nu / ctx
        hph = np.zeros(len(CHANNELS))
        hph[have] = hph_diag / ctx
        self.innovations.append(np.stack([sq, hph]))
        if len(self.innovations) > self.window:
            self.innovations.pop(0)
        if len(self.innovations) < self.window // 2:
            return
        arr = np.array(self.innovations)                       # (N, 2, channels)
        seen = np.isfinite(arr[:, 0]).any(axis=0)
        est = np.full(len(CHANNELS), np.nan)
        est[seen] = np.nanmean(arr[:, 0, seen] - arr[:, 1, seen], axis=0)
        ok = np.isfinite(est)
        self.R[ok] = np.clip(est[ok], R_MIN[ok], R_MAX[ok])
        # Q: compare the innovation-implied state correction with the model's process noise
        q_hat = K @ np.diag(nu * nu) @ K.T
        q_model = process_noise(self.s[2], self.dt_s)
        ratio = float(np.trace(q_hat) / max(np.trace(q_model), 1e-12))
        self.q_scale = float(np.clip(0.9 * self.q_scale + 0.1 * ratio, 0.5, 20.0))


@dataclass
class RawLocaliser:
    """No fusion (ablation): the latest GNSS fix, the gyro integrated from the start heading, the wheel speed."""

    dt_s: float
    s: np.ndarray | None = None
    nis: float = 0.0

    def start(self, x_m: float, y_m: float, yaw_rad: float, v_mps: float) -> None:
        self.s = np.array([x_m, y_m, yaw_rad, max(v_mps, 0.0), 0.0])

    def copy(self) -> RawLocaliser:
        return RawLocaliser(dt_s=self.dt_s, s=None if self.s is None else self.s.copy())

    def step(self, sensors: np.ndarray, route_pt=None, dt_s: float | None = None) -> np.ndarray:
        dt = self.dt_s if dt_s is None else float(dt_s)
        if self.s is None:
            self.start(0.0, 0.0, 0.0, 0.0)
        x, y = sensors[_S["gnss_x_m"]], sensors[_S["gnss_y_m"]]
        w = float(sensors[_S["imu_yaw_rate_radps"]])
        keep_x, keep_y = self.s[0], self.s[1]
        self.s = np.array([x if np.isfinite(x) else keep_x, y if np.isfinite(y) else keep_y,
                           wrap_angle(self.s[2] + w * dt), max(float(sensors[_S["wheel_speed_mps"]]), 0.0), w])
        return self.s.copy()
