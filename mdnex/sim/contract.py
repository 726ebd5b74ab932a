"""The observation contract: every field a plugin can read, in one place (docs/plugins.md).

A benchmark is only as good as what a model cannot get from it for free, so under rules v2
a non-privileged plugin reads nothing derived from the logged ego motion:

- **at reset** (:class:`~mdnex.api.EpisodeInfo`, :data:`RESET_FIELDS`): the episode id,
  the vehicle geometry, the rules, the time limit, the goal pose, the navigation route to
  the goal (map lanes, :mod:`mdnex.geometry.navroute`) and the scene descriptors
  :data:`SCENE_FIELDS`. Never the episodes row (logged speeds, durations, heading change,
  manoeuvre tags) nor the expert labels: those are :data:`PRIVILEGED_RESET_FIELDS`.
- **per query** (:class:`~mdnex.sim.observation.Observations`): :data:`ALWAYS_FIELDS`
  plus, per declared input, :data:`INPUT_FIELDS`: the exact simulated pose (``pose``, as a
  localisation stack would give it); the simulated ego state; CAN computed
  from the simulated state; the front camera rendered at the simulated state (synthetic
  episodes, :mod:`mdnex.synth.render`) or the latest logged image at or before the simulated
  time with its age and stale flag (real logs); the BEV crop at the simulated pose (its route layer drawn
  from the navigation route); the next navigation waypoint; the tracked road users around
  the simulated pose (``agents``: the log, or the reactive simulation under ``--agents
  reactive``) and the signal states of the stop points on the route ahead
  (``signals``), both at the simulated time; noisy GNSS, IMU and wheel speed at the simulated
  state (``sensors``, :mod:`mdnex.sim.sensors`, seeded from the episode id).

**Tracks** (:func:`track_of`). A plugin that reads only ``camera``, ``bev``, ``goal``, ``ego``,
``can`` and ``sensors`` is on the :attr:`Track.SENSOR` track; one that declares ``agents`` or ``signals``
is given a perfect perception stack and is on the :attr:`Track.PERCEPTION` track. A
privileged model (an oracle reading the expert labels) is on neither: its track is
:attr:`Track.PRIVILEGED`, and the leaderboard lists it, unranked, beside every track.
The evaluator records the track in ``summary.json["track"]``; the leaderboard ranks each
track in its own table.

Open-loop scoring keeps the logged observations (that is what open loop means; ``agents``
and ``signals`` are built in closed loop only and stay None there; ``sensors`` are the logged
state plus the same per-episode noise). Rules v1
keeps its old, leaky contract (the whole row, the logged route and the pose for every plugin) so
old results rerun.

**Localisation** (:func:`localisation_of`). ``pose``, ``goal`` and ``bev`` are computed at the
exact simulated pose, so a plugin declaring any of them is given its localisation; one that
declares none of them (``physnav-dg``) estimates its pose from ``sensors`` and the route at
reset. ``summary.json["localisation"]`` records which.
"""

from __future__ import annotations

import dataclasses
from enum import StrEnum

import numpy as np

from mdnex.api import EpisodeInfo, ExpertLabels
from mdnex.errors import MdnexError
from mdnex.sim.observation import INPUTS, Observations

RESET_FIELDS = ("episode_id", "vehicle", "route", "rules", "time_limit_s", "goal_pose", "scene")
"""EpisodeInfo fields every plugin gets."""
PRIVILEGED_RESET_FIELDS = ("row", "expert_labels")
"""EpisodeInfo fields only privileged models (oracles) get (rules v2)."""
SCENE_FIELDS = ("source", "source_dataset", "location", "time_of_day", "weather")
"""Scene descriptors in ``EpisodeInfo.scene``; ``unknown`` where the source does not say."""
ALWAYS_FIELDS = ("episode_ids", "frame_index")
"""Observations fields of every query: ids and the simulated time (frame index)."""
INPUT_FIELDS: dict[str, tuple[str, ...]] = {
    "pose": ("pose",),
    "camera": ("camera_jpeg", "camera_age_s", "camera_stale"),
    "bev": ("bev",),
    "goal": ("goal",),
    "ego": ("ego",),
    "can": ("can",),
    "agents": ("agents",),
    "signals": ("signals",),
    "sensors": ("sensors",),
}
"""Observations fields each declared input adds."""
assert set(INPUT_FIELDS) == set(INPUTS)

class Track(StrEnum):
    """Every value of ``summary.json["track"]``."""

    SENSOR = "sensor"
    """Models that read only camera, BEV, goal, ego state, CAN and the noisy sensors."""
    PERCEPTION = "perception-given"
    """Models that read the perception-given inputs :data:`PERCEPTION_INPUTS` (tracked agents, signal states)."""
    PRIVILEGED = "privileged"
    """Oracles that read the expert labels: shown beside every track, never ranked."""


TRACKS = tuple(t.value for t in Track)
"""The values of :class:`Track`, in order."""
RANKED_TRACKS = (Track.SENSOR, Track.PERCEPTION)
"""The tracks whose models are ranked (each in its own table)."""
PERCEPTION_INPUTS = frozenset({"agents", "signals"})
"""Declaring any of these inputs puts a plugin on the perception-given track."""
LOCALISED_INPUTS = frozenset({"pose", "goal", "bev"})
"""Inputs computed at the exact simulated pose: the pose itself, the next waypoint in the ego frame and
the heading-up map crop. Declaring any of them means localisation is given (a perfect localisation
stack); a plugin without them localises itself from ``sensors`` and the route at reset."""
LOCALISATION_GIVEN = "given"
LOCALISATION_ESTIMATED = "estimated"

_LABEL_COLS = ["frame_index", "steer_rad", "speed_norm"]


def track_of(inputs, privileged: bool = False) -> Track:
    """The benchmark track of a plugin declaring ``inputs``: :attr:`Track.PRIVILEGED` for a privileged
    model, else :attr:`Track.PERCEPTION` when it declares ``agents`` or ``signals``, else :attr:`Track.SENSOR`."""
    if privileged:
        return Track.PRIVILEGED
    return Track.PERCEPTION if PERCEPTION_INPUTS & set(inputs or ()) else Track.SENSOR


def localisation_of(inputs) -> str:
    """:data:`LOCALISATION_GIVEN` when ``inputs`` hold any of :data:`LOCALISED_INPUTS`, else
    :data:`LOCALISATION_ESTIMATED` (recorded in ``summary.json["localisation"]``)."""
    return LOCALISATION_GIVEN if LOCALISED_INPUTS & set(inputs or ()) else LOCALISATION_ESTIMATED


def visible_inputs(inputs, rules) -> frozenset[str]:
    """What a plugin declaring ``inputs`` is shown under ``rules``: rules v1 (no ``observations``
    section) keeps its old contract, in which every plugin gets the exact ``pose``."""
    inputs = frozenset(inputs)
    return inputs if rules.observations is not None else inputs | {"pose"}


def scene_descriptors(row: dict) -> dict:
    """The :data:`SCENE_FIELDS` of an episodes row (``time_of_day:`` / ``weather:`` tags where present)."""
    tags = row.get("tags")
    tags = [str(t) for t in (tags if tags is not None else ())]
    out = {k: str(row.get(k) or "unknown") for k in ("source", "source_dataset", "location")}
    for key in ("time_of_day", "weather"):
        out[key] = next((t.split(":", 1)[1] for t in tags if t.startswith(key + ":")), "unknown")
    return out


def expert_labels(ep) -> ExpertLabels:
    fr = ep.frames(_LABEL_COLS)
    return ExpertLabels(frame_index=fr["frame_index"].to_numpy(np.int32),
                        steer_rad=fr["steer_rad"].to_numpy(np.float64),
                        speed_norm=fr["speed_norm"].to_numpy(np.float64))


def episode_info(ep, rules, privileged: bool, nav_route=None, labels: ExpertLabels | None = None) -> EpisodeInfo:
    """The reset half of the contract for a stored episode.

    ``nav_route`` (rules v2 closed loop, a :class:`~mdnex.geometry.navroute.NavRoute`): the route
    given is the navigation route and the row is withheld from non-privileged plugins.
    Without it (rules v1, open loop): the stored logged route and the whole row. ``labels``: the
    episode's expert labels when the caller has read them already.
    """
    row = dict(ep.meta)
    navigation = nav_route is not None
    try:
        if navigation:
            route = nav_route.waypoints()
            goal = route.iloc[-1]
            goal_pose = (float(goal["x_m"]), float(goal["y_m"]), float(goal["yaw_rad"]))
        else:
            route = ep.route()
            goal_pose = tuple(float(v) for v in route[["x_m", "y_m", "yaw_rad"]].iloc[-1])
        return EpisodeInfo(
            episode_id=ep.episode_id, vehicle=ep.vehicle, route=route, rules=rules,
            time_limit_s=float((int(row["n_frames"]) - 1) * rules.rollout.dt_s), goal_pose=goal_pose,
            scene=scene_descriptors(row), row=row if (privileged or not navigation) else None,
            expert_labels=(labels if labels is not None else expert_labels(ep)) if privileged else None)
    except ValueError as e:
        raise MdnexError(f"episode {ep.episode_id}", str(e)) from None


def offered_reset_fields(info: EpisodeInfo) -> set[str]:
    """The EpisodeInfo fields that carry a value."""
    return {f.name for f in dataclasses.fields(info) if getattr(info, f.name) is not None}


def offered_observation_fields(obs: Observations) -> set[str]:
    """The Observations fields that carry a value."""
    return {f.name for f in dataclasses.fields(obs) if getattr(obs, f.name) is not None}


def allowed_observation_fields(inputs: frozenset[str]) -> set[str]:
    """The Observations fields a plugin declaring ``inputs`` may receive."""
    return set(ALWAYS_FIELDS).union(*(INPUT_FIELDS[i] for i in inputs))


def restrict(obs: Observations, inputs: frozenset[str]) -> Observations:
    """``obs`` with every field outside the contract of ``inputs`` set to None (enforced per query)."""
    extra = offered_observation_fields(obs) - allowed_observation_fields(inputs)
    return dataclasses.replace(obs, **{k: None for k in extra}) if extra else obs
