"""A documented noisy-sensor model any plugin may declare: the ``sensors`` input (rules v2).

Localisation-stack models (filters fusing GNSS, IMU and odometry) need realistic sensors,
not the exact simulated pose. The ``sensors`` input gives, per query, the columns
:data:`mdnex.sim.observation.SENSOR_FIELDS`:

- **GNSS** position of the rear axle (the pose point) in episode-local ENU metres, a fix
  every 1 / ``gnss_rate_hz`` s (held between fixes when the step is shorter), with white
  noise, a slow bias (first-order Gauss-Markov per axis, time constant ``gnss_bias_tau_s``,
  stationary std ``gnss_bias_m``) and dropouts (NaN rows). In **urban-canyon** stretches the
  white noise is ``gnss_canyon_white_m`` and dropouts are more frequent; ``gnss_degraded`` says
  whether a fix lies in one. The stretches are a two-state Markov chain in time drawn from the
  episode seed (mean lengths ``canyon_mean_open_s`` / ``canyon_mean_s``); an episode tagged
  :data:`URBAN_CANYON_TAG` is degraded throughout.
- **IMU** yaw rate [rad/s] and longitudinal acceleration [m/s^2]: the simulated values plus
  white noise and a constant per-episode bias.
- **Wheel speed** [m/s]: the simulated speed times (1 + a per-episode scale error) plus white
  noise, never below 0.

Everything is seeded from the episode id alone (:func:`episode_seed`, SHA-256 based), one
independent stream per component, so an episode gets the same noise in any batch, with any
batch mates, under any worker count, and a longer episode keeps the shorter one's prefix.

Noise levels (:class:`SensorModel`): the IMU, accelerometer and wheel-speed figures are
measured on nuScenes scene-0061 CAN bus data (``python -m bench sensors``,
:data:`MEASURED_SCENE_0061`); the GNSS figures are **assumed** typical values (nuScenes' pose
is a fused localisation, not GNSS): consumer GNSS about 1.5-3 m CEP in the open, 5-10 m in
urban canyons.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

URBAN_CANYON_TAG = "gnss:urban_canyon"
"""An episode tag that makes every GNSS fix of the episode degraded (urban canyon)."""

MEASURED_SCENE_0061 = {
    "imu_yaw_rate_white_radps": 0.0060,   # vehicle_monitor yaw_rate - pose-derived yaw rate, std (2 Hz)
    "imu_yaw_rate_bias_radps": -0.0058,   # the mean of that residual
    "imu_yaw_rate_highpass_radps": 0.0080,  # vehicle_monitor yaw_rate minus its 3-sample moving average, as white std
    "imu_accel_white_mps2": 0.0636,       # ZOE_VEH_INFO longitudinal_accel std of 100 Hz differences / sqrt(2)
    "imu_accel_bias_mps2": -0.115,        # ZOE longitudinal_accel mean - pose-derived mean acceleration (incl. grade)
    "wheel_speed_scale_error": -0.0071,   # vehicle_monitor vehicle_speed vs pose-derived speed, LSQ ratio - 1
    "wheel_speed_residual_mps": 0.19,     # residual std after the scale (2 Hz, includes timing alignment)
    "pose_jitter_m": 0.013,               # 10 Hz CAN pose, second-difference std / sqrt(6), mean of x and y
}
"""The figures ``python -m bench sensors`` measures on scene-0061 (rounded; the realdata test
checks the bench reproduces them)."""


@dataclass(frozen=True)
class SensorModel:
    """Noise levels of the ``sensors`` input. Measured values (scene-0061) beside each chosen one."""

    gnss_rate_hz: float = 10.0
    gnss_white_m: float = 0.8
    """Open-sky white noise per axis [m]. Assumed: with the bias, per-axis std 1.44 m, CEP ~ 1.7 m."""
    gnss_bias_m: float = 1.2
    """Stationary std of the Gauss-Markov bias per axis [m]. Assumed."""
    gnss_bias_tau_s: float = 60.0
    """Correlation time of the bias [s]. Assumed (slow atmospheric / multipath drift)."""
    gnss_dropout: float = 0.02
    """Share of open-sky fixes lost (NaN). Assumed."""
    gnss_canyon_white_m: float = 5.0
    """Urban-canyon white noise per axis [m]. Assumed: CEP ~ 6 m (typical 5-10 m)."""
    gnss_canyon_dropout: float = 0.30
    """Share of urban-canyon fixes lost. Assumed."""
    canyon_mean_open_s: float = 30.0
    """Mean length of an open-sky stretch [s]."""
    canyon_mean_s: float = 8.0
    """Mean length of an urban-canyon stretch [s] (stationary canyon share 8 / 38 = 21 %)."""
    imu_yaw_rate_white_radps: float = 0.006
    """Measured 0.0060 (residual std against the pose-derived yaw rate), 0.0080 high-pass."""
    imu_yaw_rate_bias_radps: float = 0.006
    """Std of the per-episode yaw-rate bias. Measured bias of scene-0061: -0.0058."""
    imu_accel_white_mps2: float = 0.065
    """Measured 0.0636 (ZOE longitudinal_accel at 100 Hz)."""
    imu_accel_bias_mps2: float = 0.10
    """Std of the per-episode accelerometer bias. Measured offset of scene-0061: -0.115 (it includes
    the road grade, which a longitudinal accelerometer also senses)."""
    wheel_scale_error: float = 0.01
    """Std of the per-episode wheel-speed scale error. Measured scene-0061: -0.0071."""
    wheel_white_mps: float = 0.05
    """Wheel-speed white noise [m/s]. Assumed (the measured 0.19 m/s residual is dominated by the
    2 Hz vehicle_monitor timing against the pose)."""

    @property
    def canyon_share(self) -> float:
        """Stationary share of time in urban-canyon stretches."""
        return self.canyon_mean_s / (self.canyon_mean_s + self.canyon_mean_open_s)


SENSOR_MODEL = SensorModel()
"""The model the simulator and the open-loop evaluator use."""

_STREAMS = {"gnss_white": 1, "gnss_bias": 2, "gnss_drop": 3, "canyon": 4, "imu": 5, "wheel": 6, "episode": 7}


def episode_seed(episode_id: str) -> int:
    """A 64-bit seed from the episode id alone (stable across processes and Python versions)."""
    return int.from_bytes(hashlib.sha256(f"mdnex-sensors:{episode_id}".encode()).digest()[:8], "little")


def _rng(seed: int, stream: str) -> np.random.Generator:
    return np.random.default_rng([seed, _STREAMS[stream]])


@dataclass(frozen=True)
class EpisodeNoise:
    """One episode's noise, per frame (T rows).

    Attributes:
      gnss_offset: (T, 2) bias + white noise added to the true position [m]; NaN rows: dropout.
      gnss_bias: (T, 2) the Gauss-Markov bias alone [m].
      degraded: (T,) bool, the fix lies in an urban-canyon stretch.
      yaw_rate: (T,) white noise + constant bias [rad/s].
      accel: (T,) white noise + constant bias [m/s^2].
      wheel_scale: the wheel-speed scale error (measured = true * (1 + wheel_scale) + wheel_white).
      wheel_white: (T,) [m/s].
      yaw_rate_bias, accel_bias: the constant biases.
    """

    gnss_offset: np.ndarray
    gnss_bias: np.ndarray
    degraded: np.ndarray
    yaw_rate: np.ndarray
    accel: np.ndarray
    wheel_scale: float
    wheel_white: np.ndarray
    yaw_rate_bias: float
    accel_bias: float


def _canyon(rng: np.random.Generator, n_fix: int, fix_dt: float, m: SensorModel) -> np.ndarray:
    """(n_fix,) bool urban-canyon flags: alternating stretches with geometric lengths."""
    p_stay = (max(1.0 - fix_dt / m.canyon_mean_open_s, 0.0), max(1.0 - fix_dt / m.canyon_mean_s, 0.0))
    state = bool(rng.random() < m.canyon_share)
    # draw run lengths in chunks (enough for the whole episode almost always); geometric >= 1
    out = np.zeros(n_fix, bool)
    k = 0
    while k < n_fix:
        stay = p_stay[int(state)]
        run = int(rng.geometric(1.0 - stay)) if stay < 1.0 else n_fix
        out[k:k + run] = state
        k += run
        state = not state
    return out


def episode_noise(episode_id: str, n_frames: int, dt_s: float, model: SensorModel = SENSOR_MODEL,
                  urban_canyon: bool = False) -> EpisodeNoise:
    """The noise of ``episode_id`` for frames 0 .. n_frames-1 at step ``dt_s`` (deterministic)."""
    m = model
    seed = episode_seed(episode_id)
    n = max(int(n_frames), 1)
    fix_dt = 1.0 / m.gnss_rate_hz
    # the fix in force at each frame (held between fixes; one per frame at 10 Hz)
    fix_of = np.floor(np.arange(n) * dt_s / fix_dt + 1e-9).astype(np.int64)
    n_fix = int(fix_of[-1]) + 1
    degraded = np.ones(n_fix, bool) if urban_canyon else _canyon(_rng(seed, "canyon"), n_fix, fix_dt, m)
    white = _rng(seed, "gnss_white").standard_normal((n_fix, 2))
    white *= np.where(degraded, m.gnss_canyon_white_m, m.gnss_white_m)[:, None]
    # first-order Gauss-Markov bias, started in its stationary distribution
    a = float(np.exp(-fix_dt / m.gnss_bias_tau_s))
    w = _rng(seed, "gnss_bias").standard_normal((n_fix, 2))
    w[0] *= m.gnss_bias_m
    w[1:] *= m.gnss_bias_m * np.sqrt(1.0 - a * a)
    bias = np.empty_like(w)
    acc = np.zeros(2)
    for k in range(n_fix):  # a few hundred fixes per episode
        acc = a * acc + w[k]
        bias[k] = acc
    drop = _rng(seed, "gnss_drop").random(n_fix) < np.where(degraded, m.gnss_canyon_dropout, m.gnss_dropout)
    offset = bias + white
    offset[drop] = np.nan
    ep = _rng(seed, "episode").standard_normal(3)
    yaw_bias, accel_bias, scale = (float(ep[0] * m.imu_yaw_rate_bias_radps), float(ep[1] * m.imu_accel_bias_mps2),
                                   float(ep[2] * m.wheel_scale_error))
    imu = _rng(seed, "imu").standard_normal((n, 2))
    wheel = _rng(seed, "wheel").standard_normal(n) * m.wheel_white_mps
    return EpisodeNoise(gnss_offset=offset[fix_of], gnss_bias=bias[fix_of], degraded=degraded[fix_of],
                        yaw_rate=imu[:, 0] * m.imu_yaw_rate_white_radps + yaw_bias,
                        accel=imu[:, 1] * m.imu_accel_white_mps2 + accel_bias,
                        wheel_scale=scale, wheel_white=wheel, yaw_rate_bias=yaw_bias, accel_bias=accel_bias)


def has_canyon_tag(tags) -> bool:
    """Whether an episode's tags mark it urban canyon (:data:`URBAN_CANYON_TAG`)."""
    return tags is not None and URBAN_CANYON_TAG in {str(t) for t in tags}


class BatchNoise:
    """The noise of B episodes stacked to (B, T) arrays, for vectorised lookup by (row, frame)."""

    def __init__(self, noises: list[EpisodeNoise]):
        t = max(len(e.yaw_rate) for e in noises)
        b = len(noises)
        self.n = np.array([len(e.yaw_rate) for e in noises], np.int64)
        self.gnss = np.full((b, t, 2), np.nan)
        self.degraded = np.zeros((b, t), bool)
        self.yaw_rate = np.zeros((b, t))
        self.accel = np.zeros((b, t))
        self.wheel_white = np.zeros((b, t))
        self.wheel_scale = np.array([e.wheel_scale for e in noises])
        for i, e in enumerate(noises):
            k = len(e.yaw_rate)
            self.gnss[i, :k], self.degraded[i, :k] = e.gnss_offset, e.degraded
            self.yaw_rate[i, :k], self.accel[i, :k], self.wheel_white[i, :k] = e.yaw_rate, e.accel, e.wheel_white

    def measure(self, rows: np.ndarray, frames: np.ndarray, x, y, yaw_rate, accel, speed) -> np.ndarray:
        """(k, 6) ``SENSOR_FIELDS`` for batch ``rows`` at ``frames`` from the true values (k,) each."""
        rows = np.asarray(rows, np.int64)
        f = np.minimum(np.asarray(frames, np.int64), self.n[rows] - 1)
        g = self.gnss[rows, f]
        return np.stack([np.asarray(x, np.float64) + g[:, 0], np.asarray(y, np.float64) + g[:, 1],
                         np.asarray(yaw_rate, np.float64) + self.yaw_rate[rows, f],
                         np.asarray(accel, np.float64) + self.accel[rows, f],
                         np.maximum(np.asarray(speed, np.float64) * (1.0 + self.wheel_scale[rows])
                                    + self.wheel_white[rows, f], 0.0),
                         self.degraded[rows, f].astype(np.float64)], axis=1) if len(rows) else np.zeros((0, 6))


def batch_noise(episode_ids, n_frames, dt_s: float, canyon_tags=None, model: SensorModel = SENSOR_MODEL) -> BatchNoise:
    """:class:`BatchNoise` of several episodes (``canyon_tags``: per episode, degraded throughout)."""
    tags = canyon_tags if canyon_tags is not None else [False] * len(episode_ids)
    return BatchNoise([episode_noise(e, int(n), dt_s, model, bool(c)) for e, n, c in zip(episode_ids, n_frames, tags)])
