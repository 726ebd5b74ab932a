"""The plugin contract in one place: what a driving model implements and what it is given.

:class:`DrivingModel` is the contract as a :class:`typing.Protocol` (any class with these
members loads; mdnex checks them at load time). :class:`ModelPlugin` is the optional base
class: an ABC whose abstract ``reset``/``act`` a subclass must implement, with defaults for
the rest (``config``, ``config_hash``, ``info``, ``from_checkpoint``, ``training_lineage``).
:class:`EpisodeInfo` is what a model gets at reset, :class:`~mdnex.sim.observation.Observations`
what it gets per query, :class:`~mdnex.sim.observation.Actions` what it answers. Finding and
building models by name is :mod:`mdnex.plugin`'s job (the registry and loader).
"""

from __future__ import annotations

import hashlib
import json
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import pandas as pd

from mdnex.errors import MdnexError
from mdnex.format.records import VehicleSpec
from mdnex.io.fingerprint import file_sha256
from mdnex.sim.observation import Actions, Observations

if TYPE_CHECKING:
    from mdnex.metrics.rules import Rules


@runtime_checkable
class DrivingModel(Protocol):
    """The whole plugin contract (docs/plugins.md): class attributes ``name``, ``description`` (one
    line), ``inputs`` (a subset of :data:`mdnex.sim.observation.INPUTS`) and ``privileged``, a
    batched ``reset`` at episode start and a batched ``act`` per query."""

    name: ClassVar[str]
    description: ClassVar[str]
    inputs: ClassVar[frozenset[str]]

    def reset(self, episodes: Sequence[EpisodeInfo]) -> None: ...

    def act(self, observations: Observations) -> Actions: ...


@dataclass(frozen=True)
class ExpertLabels:
    """The expert labels of one episode, indexed by frame (only for ``privileged`` models).

    Attributes: frame_index (N,) int32; steer_rad (N,) front-wheel angle [rad], left
    positive; speed_norm (N,) normalised speed command in [0, 1].
    """

    frame_index: np.ndarray
    steer_rad: np.ndarray
    speed_norm: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.frame_index)
        if len(self.steer_rad) != n or len(self.speed_norm) != n:
            raise ValueError("ExpertLabels arrays differ in length")

    def at(self, frame_index: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        """Labels at frames (clamped to the last frame): (steer_rad, speed_norm)."""
        fi = np.asarray(self.frame_index)
        pos = np.searchsorted(fi, np.asarray(frame_index), side="left")
        pos = np.clip(pos, 0, len(fi) - 1)
        return np.asarray(self.steer_rad)[pos], np.asarray(self.speed_norm)[pos]


@dataclass(frozen=True)
class EpisodeInfo:
    """What a model learns about an episode before its first query (the reset half of the
    observation contract, :mod:`mdnex.sim.contract`; field by field in docs/plugins.md).

    Attributes:
      episode_id: the episode id (``Observations.episode_ids`` uses the same ids).
      vehicle: ego geometry [m].
      route: ROUTE table (waypoints every 10 m plus the goal, episode-local ENU metres). Rules
        v2: the navigation route built from the map's lanes; v1: the logged path.
      rules: the benchmark rules in force (``rules.rollout``: dt, steering clip, v_max).
      time_limit_s: the episode ends this long after its start [s].
      goal_pose: (x_m, y_m, yaw_rad) of the goal, episode-local (the route's last waypoint).
      scene: scene descriptors that do not come from the ego's motion
        (``contract.SCENE_FIELDS``: source, source_dataset, location, time_of_day, weather).
      row: the whole ``episodes.parquet`` row; only for privileged models (and under rules v1).
      expert_labels: the expert's actions; only for models declaring ``privileged = True``.
    """

    episode_id: str
    vehicle: VehicleSpec
    route: pd.DataFrame
    rules: Rules
    time_limit_s: float
    goal_pose: tuple[float, float, float]
    scene: dict = field(default_factory=dict)
    row: dict | None = None
    expert_labels: ExpertLabels | None = None

    def __post_init__(self) -> None:
        if not self.episode_id:
            raise ValueError("EpisodeInfo.episode_id is empty")
        if not isinstance(self.route, pd.DataFrame) or len(self.route) == 0:
            raise ValueError(f"episode {self.episode_id}: EpisodeInfo.route must be a non-empty DataFrame")
        if not (np.isfinite(self.time_limit_s) and self.time_limit_s >= 0):
            raise ValueError(f"episode {self.episode_id}: EpisodeInfo.time_limit_s must be >= 0")
        if len(self.goal_pose) != 3 or not np.all(np.isfinite(self.goal_pose)):
            raise ValueError(f"episode {self.episode_id}: EpisodeInfo.goal_pose must be 3 finite numbers")


class ModelPlugin(ABC):
    """Optional base class of a model plugin (defaults for everything but ``reset``/``act``).

    Subclasses set ``name``, ``description``, ``inputs``; they accept their configuration as
    constructor keyword arguments (recorded by :meth:`config` and :meth:`config_hash`).
    ``act`` receives the active episodes only, in any order: keep per-episode state keyed by
    ``Observations.episode_ids``, never by position.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    inputs: ClassVar[frozenset[str]] = frozenset()
    privileged: ClassVar[bool] = False
    """True for oracles that read ``EpisodeInfo.expert_labels``; results are flagged."""

    def __init__(self, **config: Any) -> None:
        self._config = dict(config)
        self._checkpoint: str | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, **config: Any) -> ModelPlugin:
        raise MdnexError(cls.name or cls.__name__, "this model takes no checkpoint")

    def config(self) -> dict:
        """The configuration that determines the model's behaviour (JSON-serialisable)."""
        return dict(getattr(self, "_config", {}))

    def config_hash(self) -> str:
        return default_config_hash(type(self), self.config(), getattr(self, "_checkpoint", None))

    def training_lineage(self) -> dict | None:
        """What a learned model was trained on (:func:`mdnex.io.training_lineage.training_lineage`
        keys), or None. ``mdnex evaluate`` refuses episodes that share a log with it."""
        return None

    @classmethod
    def info(cls, config: str | None = None) -> dict:
        """A description for ``mdnex models --info`` (models may add parameter counts)."""
        return {"name": cls.name, "description": cls.description, "inputs": sorted(cls.inputs),
                "privileged": bool(cls.privileged)}

    @abstractmethod
    def reset(self, episodes: Sequence[EpisodeInfo]) -> None:
        """Start the given episodes (any order; keep state keyed by ``EpisodeInfo.episode_id``)."""

    @abstractmethod
    def act(self, observations: Observations) -> Actions:
        """One batched query: an action (and optionally an explanation) per episode of ``observations``."""


# --- identity -----------------------------------------------------------------------------


def default_config_hash(cls: type, config: dict, checkpoint: str | Path | None) -> str:
    """sha256 over the class path, its canonical JSON config and the checkpoint's bytes."""
    ident = {"class": f"{cls.__module__}:{cls.__qualname__}", "config": config}
    if checkpoint is not None:
        p = Path(checkpoint)
        ident["checkpoint_sha256"] = file_sha256(p) if p.is_file() else str(p)
    text = json.dumps(ident, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


__all__ = ["Actions", "DrivingModel", "EpisodeInfo", "ExpertLabels", "ModelPlugin", "Observations",
           "default_config_hash"]
