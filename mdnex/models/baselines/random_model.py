"""The random floor: uniform steering and speed, seeded per episode and frame.

Each action is drawn from a generator seeded by (seed, episode id, frame index), so
results do not depend on batching, worker count or executor.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from mdnex.plugin import EpisodeInfo, ModelPlugin
from mdnex.sim.observation import Actions, Observations


class RandomModel(ModelPlugin):
    name = "random"
    description = "Uniformly random steering and speed, seeded per episode and frame; the floor."
    inputs = frozenset()

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed=int(seed))
        self.seed = int(seed)
        self._max_steer: dict[str, float] = {}

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for info in episodes:
            self._max_steer[info.episode_id] = float(info.rules.rollout.max_steer_rad)

    def act(self, observations: Observations) -> Actions:
        n = len(observations)
        out = np.empty((n, 2))
        for i, (eid, fi) in enumerate(zip(observations.episode_ids, observations.frame_index)):
            rng = np.random.default_rng([self.seed, zlib.crc32(eid.encode()), int(fi)])
            out[i] = rng.uniform(-1.0, 1.0) * self._max_steer[eid], rng.uniform(0.0, 1.0)
        return Actions(steer_rad=out[:, 0], speed_norm=out[:, 1])
