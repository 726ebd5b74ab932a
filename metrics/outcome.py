"""Per-episode results of a closed-loop rollout: infractions and the episode outcome."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mdnex.metrics.config import INFRACTIONS, MAJOR, MINOR
from mdnex.sim.observation import CAMERA_SOURCES

TERMINATIONS = ("goal", "timeout", "no_progress", "at_fault_collision", "off_road", "wrong_way", "red_light",
                "off_route", "invalid_output")
"""Why an episode ended: reaching the goal, the time limit, or its first major infraction."""


@dataclass(frozen=True)
class Infraction:
    """One event. ``step``: frame index of the event; ``time_s`` = step * dt; ``agent_id`` for collisions."""

    name: str
    step: int
    time_s: float
    severity: str
    agent_id: str | None = None
    agent_class: str | None = None
    value: float = float("nan")
    detail: str = ""

    def __post_init__(self) -> None:
        if self.name not in INFRACTIONS:
            raise ValueError(f"unknown infraction {self.name!r}")
        if self.severity not in (MAJOR, MINOR):
            raise ValueError(f"severity must be major or minor, got {self.severity!r}")

    def to_dict(self) -> dict:
        d = {"name": self.name, "step": self.step, "time_s": round(self.time_s, 3), "severity": self.severity}
        if self.agent_id is not None:
            d["agent_id"] = self.agent_id
            d["agent_class"] = self.agent_class
        if np.isfinite(self.value):
            d["value"] = round(float(self.value), 4)
        if self.detail:
            d["detail"] = self.detail
        return d


@dataclass(frozen=True, eq=False)
class EpisodeOutcome:
    """The result of one closed-loop episode.

    ``trajectory``: (K, 4) simulated rear-axle x_m, y_m, yaw_rad, speed_mps (episode-local)
    from frame 0 to the termination frame. Path lengths in metres; ``spl`` in [0, 1].
    """

    episode_id: str
    log_id: str
    source: str
    tags: tuple[str, ...]
    success: bool
    spl: float
    goal_reached: bool
    termination: str
    termination_step: int
    termination_time_s: float
    path_length_m: float
    optimal_length_m: float
    progress_ratio: float
    infractions: tuple[Infraction, ...]
    stale_share: float
    queries: int
    log_inconsistent: int
    trajectory: np.ndarray = field(repr=False)
    camera_source: str = "logged"
    """``rendered``: the camera frames were drawn at the simulated state (synthetic episodes); ``logged``:
    the logged images (also every result written before rendered cameras existed)."""
    replayed_agents: int = 0
    """``--agents reactive``: vehicles that replayed their logs because they have no path to follow
    (fewer than 2 logged poses or under 1 m of travel); 0 in ``log`` mode."""

    def __post_init__(self) -> None:
        if self.camera_source not in CAMERA_SOURCES:
            raise ValueError(f"episode {self.episode_id}: camera_source {self.camera_source!r} not in {CAMERA_SOURCES}")
        if self.termination not in TERMINATIONS:
            raise ValueError(f"unknown termination {self.termination!r}")
        if not (0.0 <= self.spl <= 1.0):
            raise ValueError(f"episode {self.episode_id}: spl {self.spl} outside [0, 1]")
        if self.success and not self.goal_reached:
            raise ValueError(f"episode {self.episode_id}: success without reaching the goal")

    def has(self, name: str, severity: str | None = None) -> bool:
        return any(i.name == name and (severity is None or i.severity == severity) for i in self.infractions)

    def count(self, name: str) -> int:
        return sum(i.name == name for i in self.infractions)

    @property
    def collided(self) -> bool:
        """Any contact (the CONTACT events; at-fault collisions are a subset)."""
        return self.has("CONTACT")

    def to_dict(self, trajectory: bool = False) -> dict:
        d = {
            "episode_id": self.episode_id, "log_id": self.log_id, "source": self.source, "tags": list(self.tags),
            "success": bool(self.success), "spl": round(float(self.spl), 6), "goal_reached": bool(self.goal_reached),
            "termination": self.termination, "termination_step": int(self.termination_step),
            "termination_time_s": round(float(self.termination_time_s), 3),
            "path_length_m": round(float(self.path_length_m), 4),
            "optimal_length_m": round(float(self.optimal_length_m), 4),
            "progress_ratio": round(float(self.progress_ratio), 6),
            "stale_share": round(float(self.stale_share), 6), "queries": int(self.queries),
            "log_inconsistent": int(self.log_inconsistent), "camera_source": self.camera_source,
            "replayed_agents": int(self.replayed_agents),
            "infractions": [i.to_dict() for i in self.infractions],
        }
        if trajectory:
            d["trajectory"] = np.round(self.trajectory, 4).tolist()
        return d
