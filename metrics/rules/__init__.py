"""Loader of the versioned benchmark rules files (``v1.yaml``, ``v2.yaml`` beside this module; v2 is the default).

:func:`load_rules` reads a file once into :class:`Rules`: one frozen, validated dataclass per
section (``rules.actions.latency_budget_s``, ``rules.episode.window_s``, ...). This module is
the only reader of the parsed YAML (``Rules.raw``, kept for the record); everything else reads
the typed sections. A malformed file is a one-line :class:`RulesError` naming the key.

Keys a rules file may omit, with their documented defaults (today's behaviour of v1 and v2):

* ``episode.goal_earliest_before_s`` (v1 only): None, the goal test is open at every step (v2);
* ``episode.goal_stationary_below_m`` (v2 only): None, no stop goals (v1);
* ``query.camera_frames_only_below`` (v1 only): 0.0, every step is queried (v2);
* ``observations`` and ``navigation`` (v2 only): None, the v1 contract (logged route and CAN);
* ``infractions.contact`` / ``timeout`` / ``invalid_output`` and every ``severity``: ``major``.

Every other key is required; unknown keys are ignored (they stay in ``raw`` and in the hash).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import typing
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import yaml

from mdnex.errors import MdnexError
from mdnex.sim.bicycle import RolloutModel

RULES_DIR = Path(__file__).resolve().parent
DEFAULT_RULES = "v2"

MAJOR, MINOR = "major", "minor"
SEVERITIES = (MAJOR, MINOR)


class RulesError(MdnexError, ValueError):
    """A malformed rules file: ``<file>: <section>.<key> <problem>`` on one line.

    A ``ValueError`` too, so callers that catch the loader's ``ValueError`` keep doing so."""


class _Invalid(ValueError):
    """A bad field value, raised by a section's ``__post_init__``; the loader adds the section path."""

    def __init__(self, section: object, key: str, problem: str):
        self.key, self.problem = key, problem
        super().__init__(f"{type(section).__name__}.{key} {problem}")


def _check_numbers(section: object, positive: tuple[str, ...] = ()) -> None:
    """Every int/float field finite and >= 0 (those in ``positive``: > 0)."""
    for f in dataclasses.fields(section):
        v = getattr(section, f.name)
        values = v if isinstance(v, tuple) else (v,)
        for x in values:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                continue
            if not math.isfinite(x) or x < 0 or (f.name in positive and x == 0):
                raise _Invalid(section, f.name, f"must be a finite number {'>' if f.name in positive else '>='} 0, "
                                                f"got {x!r}")


class _Section:
    """Base of the typed sections: numbers finite and >= 0 (``_POSITIVE``: > 0), severities known."""

    _POSITIVE: typing.ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        _check_numbers(self, self._POSITIVE)
        sev = getattr(self, "severity", MAJOR)
        if sev not in SEVERITIES:
            raise _Invalid(self, "severity", f"must be {MAJOR!r} or {MINOR!r}, got {sev!r}")


# --- sections ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EpisodeRules(_Section):
    """``episode``: the evaluation windows and the goal test [s, m]."""

    window_s: float
    stride_s: float
    goal_lead_s: float
    goal_station_tol_m: float
    goal_lateral_tol_m: float
    goal_earliest_before_s: float | None = None
    """v1: the goal test opens this long before the expert's goal time; None (v2): at every step."""
    goal_stationary_below_m: float | None = None
    """v2: routes shorter than this are stop goals; None (v1): none."""

    _POSITIVE = ("window_s", "stride_s")


@dataclass(frozen=True)
class QueryRules(_Section):
    """``query``: when the model is asked."""

    every_frame_hz: float
    camera_frames_only_below: float = 0.0
    """v1: image share below which only camera frames are queried; 0.0 (v2): every step."""

    _POSITIVE = ("every_frame_hz",)


@dataclass(frozen=True)
class ActionRules(_Section):
    """``actions``: what a valid answer is, and the per-query latency budget."""

    steer_valid_abs_rad: float
    """|steer| above this (or NaN/inf) is INVALID_OUTPUT; below it the rollout clips."""
    speed_norm_min: float
    speed_norm_max: float
    range_tolerance: float
    """Slack on the speed range and the steering bound."""
    latency_budget_s: float
    """Per query (call time / batch size); 0 = no budget."""

    _POSITIVE = ("steer_valid_abs_rad", "speed_norm_max")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.speed_norm_max < self.speed_norm_min:
            raise _Invalid(self, "speed_norm_max", f"must be >= speed_norm_min ({self.speed_norm_min!r}), "
                                                   f"got {self.speed_norm_max!r}")


@dataclass(frozen=True)
class StaleRules(_Section):
    """``stale``: the observation-drift trust region around the logged pose."""

    lateral_m: float
    longitudinal_m: float
    scale_speed0_mps: float
    scale_span_mps: float
    scale_min: float


@dataclass(frozen=True)
class SeverityRule(_Section):
    """An infraction with nothing but a severity (``contact``, ``timeout``, ``invalid_output``)."""

    severity: str = MAJOR


@dataclass(frozen=True)
class AtFaultCollisionRules(_Section):
    stopped_speed_mps: float
    rear_bearing_deg: float
    lateral_offset_m: float
    vehicle_classes: tuple[str, ...]
    vru_classes: tuple[str, ...]
    object_classes: tuple[str, ...]
    objects_major_count: int
    severity: str = MAJOR


@dataclass(frozen=True)
class OffRoadRules(_Section):
    distance_m: float
    raster_mpp: float
    lane_half_width_m: float
    severity: str = MAJOR

    _POSITIVE = ("raster_mpp",)


@dataclass(frozen=True)
class WrongWayRules(_Section):
    window_s: float
    minor_m: float
    major_m: float
    lane_half_width_m: float
    heading_sectors: int
    compatible_deg: float
    severity: str = MAJOR


@dataclass(frozen=True)
class RedLightRules(_Section):
    red_states: tuple[str, ...]
    stop_half_width_m: float
    severity: str = MAJOR


@dataclass(frozen=True)
class OverspeedRules(_Section):
    margin_mps: float
    severity: str = MAJOR


@dataclass(frozen=True)
class NoProgressRules(_Section):
    min_ratio: float
    saturation_m: float
    backward_m: float
    severity: str = MAJOR


@dataclass(frozen=True)
class OffRouteRules(_Section):
    lateral_m: float
    severity: str = MAJOR


@dataclass(frozen=True)
class InfractionRules:
    """``infractions``: one typed subsection per infraction (docs/benchmark.md, section 4)."""

    at_fault_collision: AtFaultCollisionRules
    off_road: OffRoadRules
    wrong_way: WrongWayRules
    red_light: RedLightRules
    overspeed: OverspeedRules
    no_progress: NoProgressRules
    off_route: OffRouteRules
    contact: SeverityRule = SeverityRule()
    timeout: SeverityRule = SeverityRule()
    invalid_output: SeverityRule = SeverityRule()

    def severity(self, infraction: str) -> str:
        """Declared severity of an infraction (``major`` when the rules name none)."""
        name = infraction.lower()
        sec = getattr(self, name) if name in {f.name for f in dataclasses.fields(self)} else None
        return str(getattr(sec, "severity", MAJOR))


@dataclass(frozen=True)
class SuccessRules(_Section):
    requires: str


@dataclass(frozen=True)
class SplRules(_Section):
    saturation_m: float


@dataclass(frozen=True)
class CollisionRateRules(_Section):
    counts: tuple[str, ...]
    """Infraction names (``INFRACTIONS`` of :mod:`mdnex.metrics.config`) that count as a collision."""


@dataclass(frozen=True)
class AggregationRules(_Section):
    bootstrap_resamples: int
    ci_level: float
    cluster: str
    seed: int
    macro_by: tuple[str, ...]

    _POSITIVE = ("bootstrap_resamples",)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 < self.ci_level < 1:
            raise _Invalid(self, "ci_level", f"must lie in (0, 1), got {self.ci_level!r}")


@dataclass(frozen=True)
class OpenLoopRules(_Section):
    horizons_s: tuple[float, ...]
    sample_period_s: float

    _POSITIVE = ("sample_period_s",)


@dataclass(frozen=True)
class ObservationRules(_Section):
    """``observations`` (rules v2): what a non-privileged plugin reads."""

    route: str
    can: str
    camera: str
    can_steering_ratio: float


@dataclass(frozen=True)
class NavigationRules(_Section):
    """``navigation`` (rules v2): map matching of the logged path to the lane graph."""

    sample_m: float
    max_distance_m: float
    max_heading_deg: float
    sigma_m: float
    lane_change_cost: float
    lane_change_m: float
    max_route_offset_m: float
    fallback_spacing_m: float


@dataclass(frozen=True)
class Rules:
    """A parsed rules file: its typed sections; ``raw`` keeps the parsed YAML (for the record only),
    ``hash`` the file's sha256."""

    version: str
    hash: str
    rollout: RolloutModel
    raw: dict
    episode: EpisodeRules
    query: QueryRules
    actions: ActionRules
    stale: StaleRules
    infractions: InfractionRules
    success: SuccessRules
    spl: SplRules
    collision_rate: CollisionRateRules
    aggregation: AggregationRules
    open_loop: OpenLoopRules
    observations: ObservationRules | None = None
    """Rules v2; None under v1 (logged route and CAN, the frame's own image)."""
    navigation: NavigationRules | None = None
    """Rules v2 (needed with ``observations``); None under v1."""


# --- building ------------------------------------------------------------------------------------

_MISSING = object()
_NOT_SECTIONS = ("version", "hash", "raw", "rollout")
"""Fields of :class:`Rules` that :func:`_load` fills itself."""


class _Located(Exception):
    """A problem at a dotted key of the file."""

    def __init__(self, key: str, problem: str):
        self.key, self.problem = key, problem
        super().__init__(f"{key} {problem}")


def _scalar(value, kind):
    """``value`` as ``kind`` (float, int or str); ValueError with the problem otherwise."""
    if kind is str:
        if isinstance(value, (dict, list)) or value is None:
            raise ValueError(f"must be a string, got {value!r}")
        return str(value)
    if isinstance(value, bool) or value is None or isinstance(value, (dict, list)):
        raise ValueError(f"must be a number, got {value!r}")
    try:
        # a numeric string counts: YAML 1.1 (PyYAML) reads ``1e-6`` as the string '1e-6'
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"must be a number, got {value!r}") from None
    if kind is int:
        if not (math.isfinite(x) and x == int(x)):
            raise ValueError(f"must be an integer, got {value!r}")
        return int(x)
    return x


def _value(value, hint, key: str):
    """``value`` as the annotated type ``hint`` (a section, ``tuple[X, ...]``, ``X | None``, float, int, str)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, key)
    if origin is tuple:  # tuple[X, ...]
        if not isinstance(value, list):
            raise ValueError(f"must be a list, got {value!r}")
        return tuple(_scalar(v, args[0]) for v in value)
    if type(None) in args:  # X | None: an explicit null is the default
        return None if value is None else _value(value, next(a for a in args if a is not type(None)), key)
    return _scalar(value, hint)


def _build(cls, node, where: str = ""):
    """A ``cls`` dataclass from the mapping ``node`` at ``where`` (dotted path); unknown keys are ignored.

    A field with a default may be omitted. For :class:`Rules` itself, the keyword arguments of its
    sections (``_NOT_SECTIONS`` are left to :func:`_load`)."""
    if not isinstance(node, dict):
        raise _Located(where, f"must be a mapping, got {node!r}")
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        if cls is Rules and f.name in _NOT_SECTIONS:
            continue
        key = f"{where}.{f.name}" if where else f.name
        value = node.get(f.name, _MISSING)
        if value is _MISSING:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise _Located(key, "is missing")
            continue
        try:
            kw[f.name] = _value(value, hints[f.name], key)
        except ValueError as e:
            raise _Located(key, str(e)) from None
    if cls is Rules:
        return kw
    try:
        return cls(**kw)
    except _Invalid as e:
        raise _Located(f"{where}.{e.key}" if where else e.key, e.problem) from None


def _sections(raw: dict) -> dict:
    """The typed sections of :class:`Rules` (all fields but version, hash, raw, rollout) from the parsed YAML."""
    out = _build(Rules, raw)
    if out.get("observations") is not None:
        if out.get("navigation") is None:
            raise _Located("navigation", "is missing (rules with observations need it)")
        if out["episode"].goal_stationary_below_m is None:
            raise _Located("episode.goal_stationary_below_m", "is missing (rules with observations need it)")
    return out


def _load(path: Path, data: bytes) -> Rules:
    try:
        raw = yaml.safe_load(data)
    except yaml.YAMLError as e:
        raise RulesError(path, f"not YAML ({' '.join(str(e).split())})") from None
    try:
        if not isinstance(raw, dict):
            raise _Located("the file", "must be a mapping of sections")
        if "version" not in raw:
            raise _Located("version", "is missing")
        if not isinstance(raw.get("rollout"), dict):
            raise _Located("rollout", "is missing" if "rollout" not in raw else "must be a mapping")
        try:
            rollout = RolloutModel(**raw["rollout"])
        except (TypeError, ValueError) as e:
            raise _Located("rollout", f"is malformed ({e})") from None
        sections = _sections(raw)
    except _Located as e:
        raise RulesError(path, f"{e.key} {e.problem}") from None
    return Rules(version=str(raw["version"]), hash=hashlib.sha256(data).hexdigest(), rollout=rollout, raw=raw,
                 **sections)


@lru_cache(maxsize=8)
def load_rules(name_or_path: str = DEFAULT_RULES) -> Rules:
    """The rules file ``v1``/``v2`` (beside this module) or at a path, parsed and validated once."""
    path = Path(name_or_path)
    if not path.suffix:
        path = RULES_DIR / f"{name_or_path}.yaml"
    return _load(path, path.read_bytes())
