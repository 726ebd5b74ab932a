"""Pure pursuit on the episode route with a curvature speed profile.

Steering: Coulter's pure pursuit at the rear axle towards the point one speed-scheduled
look-ahead ahead on the densified route. Speed: a time-keeping cruise target (the mean
speed that reaches the end of the route when the episode ends, recomputed at every
query), capped by
``v^2 |kappa| <= a_lat`` over the road ahead with a braking look-ahead, and ramped down
to rest at the end of the route (``v <= sqrt(2 a d_end)``). It sees the
simulated pose and ego speed only: no agents, no signals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mdnex.models.baselines.tracking import (
    DenseRoute,
    curvature_speed_limit,
    lookahead_m,
    pure_pursuit_steer,
    timed_speed_mps,
)
from mdnex.plugin import EpisodeInfo, ModelPlugin
from mdnex.sim.observation import EGO_FIELDS, Actions, Observations

_SPEED = EGO_FIELDS.index("speed_mps")


@dataclass
class _Track:
    route: DenseRoute
    wheelbase_m: float
    v_max_mps: float
    duration_s: float
    dt_s: float
    station_m: float | None = None


class PurePursuitModel(ModelPlugin):
    name = "pure-pursuit"
    description = "Pure-pursuit tracking of the route waypoints with a curvature speed profile."
    inputs = frozenset({"pose", "ego"})

    def __init__(self, lat_accel_mps2: float = 2.5, lookahead_gain_s: float = 0.6) -> None:
        super().__init__(lat_accel_mps2=float(lat_accel_mps2), lookahead_gain_s=float(lookahead_gain_s))
        self.lat_accel_mps2 = float(lat_accel_mps2)
        self.lookahead_gain_s = float(lookahead_gain_s)
        self._tracks: dict[str, _Track] = {}

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for info in episodes:
            self._tracks[info.episode_id] = _Track(
                route=DenseRoute.from_route(info.route), wheelbase_m=info.vehicle.wheelbase_m,
                v_max_mps=float(info.rules.rollout.v_max_mps),
                duration_s=float(info.time_limit_s), dt_s=float(info.rules.rollout.dt_s))

    def act(self, observations: Observations) -> Actions:
        n = len(observations)
        steer, speed = np.empty(n), np.empty(n)
        for i, eid in enumerate(observations.episode_ids):
            x, y, yaw = (float(v) for v in observations.pose[i])
            v = float(observations.ego[i, _SPEED])
            tr = self._tracks[eid]
            steer[i], speed[i] = self._control(tr, x, y, yaw, v, float(observations.frame_index[i]) * tr.dt_s)
        return Actions(steer_rad=steer, speed_norm=speed)

    def _control(self, tr: _Track, x: float, y: float, yaw: float, v: float, t_s: float) -> tuple[float, float]:
        tr.station_m = tr.route.project(x, y, tr.station_m)
        tx, ty = tr.route.point_at(tr.station_m + lookahead_m(v, gain_s=self.lookahead_gain_s))
        steer = pure_pursuit_steer(x, y, yaw, tx, ty, tr.wheelbase_m)
        cruise = timed_speed_mps(tr.route, tr.station_m, t_s, tr.duration_s, tr.v_max_mps)
        v_cmd = curvature_speed_limit(tr.route, tr.station_m, cruise, self.lat_accel_mps2)
        return steer, float(np.clip(v_cmd / tr.v_max_mps, 0.0, 1.0))
