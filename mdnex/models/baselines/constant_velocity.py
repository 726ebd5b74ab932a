"""Constant velocity: holds the speed observed at the first query and drives straight.

The kinematic prior of motion forecasting (constant speed and heading); it needs only
the ego state and succeeds only where the route is straight and clear.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mdnex.plugin import EpisodeInfo, ModelPlugin
from mdnex.sim.observation import EGO_FIELDS, Actions, Observations

_SPEED = EGO_FIELDS.index("speed_mps")


class ConstantVelocityModel(ModelPlugin):
    name = "constant-velocity"
    description = "Holds the initial speed with the wheel straight (constant speed and heading)."
    inputs = frozenset({"ego"})

    def __init__(self) -> None:
        super().__init__()
        self._speed_norm: dict[str, float] = {}
        self._v_max: dict[str, float] = {}

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for info in episodes:
            self._speed_norm.pop(info.episode_id, None)
            self._v_max[info.episode_id] = float(info.rules.rollout.v_max_mps)

    def act(self, observations: Observations) -> Actions:
        n = len(observations)
        speed = np.empty(n)
        for i, eid in enumerate(observations.episode_ids):
            if eid not in self._speed_norm:  # first query: latch the observed speed
                v = float(observations.ego[i, _SPEED])
                self._speed_norm[eid] = float(np.clip(v / self._v_max[eid], 0.0, 1.0))
            speed[i] = self._speed_norm[eid]
        return Actions(steer_rad=np.zeros(n), speed_norm=speed)
