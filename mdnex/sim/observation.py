"""What a model sees at one query step, and what it answers, for a batch of B episodes.

Shared by the closed-loop simulator, the open-loop evaluator and every model plugin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.geometry.route import WAYPOINT_FIELDS

GOAL_FIELDS = WAYPOINT_FIELDS
"""Columns of ``Observations.goal``: the next waypoint in the ego frame and as ENU offset + relative yaw."""
EGO_FIELDS = ("speed_mps", "accel_mps2", "yaw_rate_radps", "steer_rad")
"""Columns of ``Observations.ego``; ``steer_rad`` is the front-wheel angle last applied."""
CAN_FIELDS = ("can_steering_wheel_rad", "can_speed_mps", "can_brake", "can_throttle")
"""Columns of ``Observations.can``. Rules v2 closed loop: computed from the simulated state
(steering-wheel angle [rad] = applied front-wheel angle x steering ratio, speed [m/s], brake
and throttle in [0, 1]); v1 and open loop: the logged values at the frame (NaN where absent)."""
SENSOR_FIELDS = ("gnss_x_m", "gnss_y_m", "imu_yaw_rate_radps", "imu_accel_mps2", "wheel_speed_mps",
                 "gnss_degraded")
"""Columns of ``Observations.sensors`` (:mod:`mdnex.sim.sensors`): a GNSS fix of the rear axle in
episode-local ENU [m] (NaN on dropout), IMU yaw rate [rad/s] and longitudinal acceleration
[m/s^2], wheel speed [m/s], and ``gnss_degraded`` = 1.0 in urban-canyon stretches, else 0.0.
The simulated (closed loop) or logged (open loop) values plus seeded noise (``SensorModel``)."""
AGENT_OBS_FIELDS = ("x_m", "y_m", "yaw_rad", "length_m", "width_m", "vx_mps", "vy_mps", "class_id")
"""Columns of ``Observations.agents``: box centre x, y [m] and yaw [rad] (episode-local ENU), box
length and width [m], velocity in ENU [m/s], and ``class_id`` = index into ``constants.AGENT_CLASSES``."""
SIGNAL_OBS_FIELDS = ("distance_m", "stop_x_m", "stop_y_m", "state_code")
"""Columns of ``Observations.signals``: route station of the stop point minus the ego's route
station [m], the stop point (episode-local ENU) [m], and ``state_code`` = index into
``constants.SIGNAL_STATES`` at the simulated time."""
SIGNAL_WINDOW_M = (-5.0, 100.0)
"""``Observations.signals`` keeps the stop points with ``distance_m`` in this closed range [m]."""
SIGNAL_ROUTE_LATERAL_M = 2.0
"""A stop point is on the route when it lies within this distance of the route polyline [m]."""
SIGNAL_ROUTE_HEADING_RAD = 0.7853981633974483
"""Without matched route lanes (rules v1, fallback routes): the signalised lane's heading at its
stop point must agree with the route's direction within this angle [rad] (45 degrees)."""
CAMERA_SOURCES = ("logged", "rendered")
"""Where a closed-loop episode's camera frames came from: the logged images, or frames drawn at the
simulated state (synthetic episodes, :mod:`mdnex.synth.render`); ``EpisodeOutcome.camera_source``."""
INPUTS = frozenset({"pose", "camera", "bev", "goal", "ego", "can", "agents", "signals", "sensors"})
"""Input names a plugin may declare; the loader reads only those. ``agents`` and ``signals``
put a plugin on the perception-given track (:func:`mdnex.sim.contract.track_of`); ``pose`` is
the exact simulated pose, as a localisation stack would give it (rules v1 gives it to every plugin)."""


@dataclass(frozen=True)
class Observations:
    """One query step for B episodes. Arrays are None when not requested.

    Attributes:
      episode_ids: (B,) episode ids.
      frame_index: (B,) int32 logged frame the camera/CAN come from (the simulated time).
      pose: (B, 3) float64 simulated rear-axle pose x_m, y_m, yaw_rad (episode-local ENU); the
        ``pose`` input (rules v1: always).
      camera_jpeg: (B,) JPEG bytes exactly as logged: rules v2 the latest image at or before the
        simulated time (None before the first one); v1 the frame's own image or None.
      camera_age_s: (B,) float64 simulated time minus the image's frame time [s] (NaN without image).
      camera_stale: (B,) bool, the simulated pose left the trust region around the logged pose.
      bev: (B, C, 256, 256) uint8 {0, 1}, heading-up crop at the simulated pose, layers in
        ``constants.BEV_LAYERS`` order.
      goal: (B, 5) float32, ``GOAL_FIELDS``.
      ego: (B, 4) float32, ``EGO_FIELDS``.
      can: (B, 4) float32, ``CAN_FIELDS``.
      agents: (B, A, 8) float32, ``AGENT_OBS_FIELDS``: the road users (never the ego) valid at the
        simulated time whose box centre lies within ``constants.PERCEPTION_RANGE_M`` of the simulated
        rear axle, nearest first, positions in episode-local ENU [m]; under ``--agents reactive`` the
        reactive simulation's boxes and speeds, else the log. A = max(1, largest count over the
        batch); rows past an episode's count are NaN.
      sensors: (B, 6) float64, ``SENSOR_FIELDS``: noisy GNSS, IMU and wheel speed at the simulated
        state (:mod:`mdnex.sim.sensors`), deterministic per episode id.
      signals: (B, S, 4) float32, ``SIGNAL_OBS_FIELDS``: the signalised lanes on the route whose
        stop point lies within ``SIGNAL_WINDOW_M`` of the ego along the route, nearest (smallest
        ``distance_m``) first, with their state at the simulated time. S = max(1, largest count
        over the batch); NaN-padded; no rows for logs without signal states.
    """

    episode_ids: tuple[str, ...]
    frame_index: np.ndarray
    pose: np.ndarray | None = None
    camera_jpeg: tuple[bytes | None, ...] | None = None
    camera_age_s: np.ndarray | None = None
    camera_stale: np.ndarray | None = None
    bev: np.ndarray | None = None
    goal: np.ndarray | None = None
    ego: np.ndarray | None = None
    can: np.ndarray | None = None
    agents: np.ndarray | None = None
    signals: np.ndarray | None = None
    sensors: np.ndarray | None = None

    def __post_init__(self) -> None:
        b = len(self.episode_ids)
        for name in ("frame_index", "pose", "camera_age_s", "camera_stale", "bev", "goal", "ego", "can", "agents",
                     "signals", "sensors"):
            v = getattr(self, name)
            if v is not None and len(v) != b:
                raise ValueError(f"Observations.{name} has {len(v)} rows for {b} episodes")
        for name, cols in (("agents", AGENT_OBS_FIELDS), ("signals", SIGNAL_OBS_FIELDS)):
            v = getattr(self, name)
            if v is not None and (np.ndim(v) != 3 or np.shape(v)[2] != len(cols)):
                raise ValueError(f"Observations.{name} must be (B, N, {len(cols)}), got {np.shape(v)}")
        if self.sensors is not None and (np.ndim(self.sensors) != 2 or np.shape(self.sensors)[1] != len(SENSOR_FIELDS)):
            raise ValueError(f"Observations.sensors must be (B, {len(SENSOR_FIELDS)}), got {np.shape(self.sensors)}")

    def __len__(self) -> int:
        return len(self.episode_ids)


@dataclass(frozen=True)
class Actions:
    """A model's answer for B episodes.

    Attributes:
      steer_rad: (B,) front-wheel angle [rad], left positive (clipped by the rules).
      speed_norm: (B,) normalised speed command in [0, 1] (times the rules' v_max).
      explanation: optional (B,) short rationale per episode.
      confidence: optional (B,) in [0, 1].
    """

    steer_rad: np.ndarray
    speed_norm: np.ndarray
    explanation: tuple[str | None, ...] | None = None
    confidence: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "steer_rad", np.asarray(self.steer_rad, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "speed_norm", np.asarray(self.speed_norm, dtype=np.float64).reshape(-1))
        if self.steer_rad.shape != self.speed_norm.shape:
            raise ValueError("Actions.steer_rad and speed_norm differ in length")
