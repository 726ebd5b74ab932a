"""The expert oracle: replays the episode's expert labels (the sanity ceiling of every metric).

Privileged: it reads ``EpisodeInfo.expert_labels`` (``frames.steer_rad`` and
``frames.speed_norm``), which the evaluator gives only to models declaring
``privileged = True``; results of such models are flagged as an oracle.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mdnex.errors import MdnexError
from mdnex.plugin import EpisodeInfo, ExpertLabels, ModelPlugin
from mdnex.sim.observation import Actions, Observations


class ExpertModel(ModelPlugin):
    name = "expert"
    description = "Oracle that replays the logged expert labels (steer_rad, speed_norm); the ceiling."
    inputs = frozenset()
    privileged = True

    def __init__(self) -> None:
        super().__init__()
        self._labels: dict[str, ExpertLabels] = {}

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        for info in episodes:
            if info.expert_labels is None:
                raise MdnexError(f"episode {info.episode_id}", "the expert needs the expert labels")
            self._labels[info.episode_id] = info.expert_labels

    def act(self, observations: Observations) -> Actions:
        n = len(observations)
        steer, speed = np.empty(n), np.empty(n)
        for i, (eid, fi) in enumerate(zip(observations.episode_ids, observations.frame_index)):
            steer[i], speed[i] = self._labels[eid].at(int(fi))
        return Actions(steer_rad=steer, speed_norm=speed, confidence=np.ones(n))
