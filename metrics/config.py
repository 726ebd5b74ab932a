"""Flat view of the typed rules sections (``Rules.episode``, ``.actions``, ...) the metric core uses.

Values in SI units."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.errors import MdnexError
from mdnex.geometry.navroute import MatchConfig
from mdnex.metrics.rules import MAJOR, MINOR, Rules, load_rules  # noqa: F401 - MAJOR, MINOR re-exported

ROUTE_LOGGED, ROUTE_NAVIGATION = "logged", "navigation"
CAN_LOGGED, CAN_SIMULATED = "logged", "simulated"

INFRACTIONS = ("CONTACT", "AT_FAULT_COLLISION", "OFF_ROAD", "WRONG_WAY", "RED_LIGHT", "OVERSPEED",
               "NO_PROGRESS", "OFF_ROUTE", "TIMEOUT", "INVALID_OUTPUT")
"""Every infraction name (rules v1 and v2), in report order."""


@dataclass(frozen=True)
class MetricConfig:
    """Thresholds of a rules file (metrics/rules/v1.yaml, v2.yaml; reasons in docs/benchmark.md)."""

    dt_s: float
    window_s: float
    stride_s: float
    goal_lead_s: float
    goal_station_tol_m: float
    goal_lateral_tol_m: float
    goal_earliest_before_s: float | None
    """v1: the goal test opens this long before the expert's goal time; v2: None (any step)."""
    camera_frames_only_below: float
    """v1: image share below which only camera frames are queried; v2: 0 (every step)."""
    steer_valid_abs_rad: float
    speed_norm_min: float
    speed_norm_max: float
    range_tolerance: float
    latency_budget_s: float
    stale_lateral_m: float
    stale_longitudinal_m: float
    stale_speed0_mps: float
    stale_span_mps: float
    stale_scale_min: float
    stopped_speed_mps: float
    rear_bearing_rad: float
    lateral_fault_offset_m: float
    vehicle_classes: tuple[str, ...]
    vru_classes: tuple[str, ...]
    object_classes: tuple[str, ...]
    objects_major_count: int
    off_road_m: float
    raster_mpp: float
    lane_half_width_m: float
    wrong_way_window_steps: int
    wrong_way_minor_m: float
    wrong_way_major_m: float
    heading_sectors: int
    compatible_rad: float
    red_states: tuple[str, ...]
    stop_half_width_m: float
    overspeed_margin_mps: float
    progress_min_ratio: float
    progress_saturation_m: float
    progress_backward_m: float
    off_route_m: float
    spl_saturation_m: float
    collision_rate_counts: tuple[str, ...]
    bootstrap_resamples: int
    ci_level: float
    bootstrap_seed: int
    open_loop_horizons_s: tuple[float, ...]
    open_loop_period_s: float
    # rules v2 (defaults keep v1 behaviour)
    goal_stationary_below_m: float | None = None
    """v2: routes shorter than this are stop goals: reach the goal position and stay to the goal time."""
    route_source: str = ROUTE_LOGGED
    """``logged`` (v1: the logged ego path) or ``navigation`` (v2: map-matched lane centrelines)."""
    can_source: str = CAN_LOGGED
    """``logged`` (v1: logged CAN at the frame) or ``simulated`` (v2: from the simulated state)."""
    camera_latest: bool = False
    """v2: the latest image at or before the simulated time (v1: the frame's own image or None)."""
    can_steering_ratio: float = 15.0
    match: MatchConfig | None = None

    def __post_init__(self) -> None:
        for name, v in vars(self).items():
            if isinstance(v, float) and not np.isfinite(v):
                raise ValueError(f"MetricConfig.{name} must be finite")
        if not 0 < self.ci_level < 1:
            raise ValueError("MetricConfig.ci_level must lie in (0, 1)")
        if self.heading_sectors < 4 or self.heading_sectors > 16:
            raise ValueError("MetricConfig.heading_sectors must be in [4, 16] (a uint16 bit mask)")
        if self.route_source not in (ROUTE_LOGGED, ROUTE_NAVIGATION):
            raise ValueError(f"MetricConfig.route_source must be {ROUTE_LOGGED!r} or {ROUTE_NAVIGATION!r}")
        if self.can_source not in (CAN_LOGGED, CAN_SIMULATED):
            raise ValueError(f"MetricConfig.can_source must be {CAN_LOGGED!r} or {CAN_SIMULATED!r}")
        if self.route_source == ROUTE_NAVIGATION and self.match is None:
            raise ValueError("MetricConfig: a navigation route needs the navigation (matching) section")
        unknown = set(self.collision_rate_counts) - set(INFRACTIONS)
        if unknown:
            raise ValueError(f"collision_rate counts unknown infractions {sorted(unknown)}")


_CACHE: dict[str, MetricConfig] = {}


def _config(rules: Rules) -> MetricConfig:
    ep, q, a, st = rules.episode, rules.query, rules.actions, rules.stale
    inf = rules.infractions
    af, off, ww, rl = inf.at_fault_collision, inf.off_road, inf.wrong_way, inf.red_light
    dt = float(rules.rollout.dt_s)
    return MetricConfig(
        dt_s=dt, window_s=ep.window_s, stride_s=ep.stride_s,
        goal_lead_s=ep.goal_lead_s, goal_station_tol_m=ep.goal_station_tol_m,
        goal_lateral_tol_m=ep.goal_lateral_tol_m,
        goal_earliest_before_s=ep.goal_earliest_before_s,
        camera_frames_only_below=q.camera_frames_only_below,
        steer_valid_abs_rad=a.steer_valid_abs_rad, speed_norm_min=a.speed_norm_min,
        speed_norm_max=a.speed_norm_max, range_tolerance=a.range_tolerance,
        latency_budget_s=a.latency_budget_s,
        stale_lateral_m=st.lateral_m, stale_longitudinal_m=st.longitudinal_m,
        stale_speed0_mps=st.scale_speed0_mps, stale_span_mps=st.scale_span_mps,
        stale_scale_min=st.scale_min,
        stopped_speed_mps=af.stopped_speed_mps, rear_bearing_rad=float(np.deg2rad(af.rear_bearing_deg)),
        lateral_fault_offset_m=af.lateral_offset_m,
        vehicle_classes=af.vehicle_classes, vru_classes=af.vru_classes,
        object_classes=af.object_classes, objects_major_count=af.objects_major_count,
        off_road_m=off.distance_m, raster_mpp=off.raster_mpp,
        lane_half_width_m=ww.lane_half_width_m,
        wrong_way_window_steps=max(1, int(round(ww.window_s / dt))),
        wrong_way_minor_m=ww.minor_m, wrong_way_major_m=ww.major_m,
        heading_sectors=ww.heading_sectors, compatible_rad=float(np.deg2rad(ww.compatible_deg)),
        red_states=rl.red_states, stop_half_width_m=rl.stop_half_width_m,
        overspeed_margin_mps=inf.overspeed.margin_mps,
        progress_min_ratio=inf.no_progress.min_ratio,
        progress_saturation_m=inf.no_progress.saturation_m,
        progress_backward_m=inf.no_progress.backward_m,
        off_route_m=inf.off_route.lateral_m,
        spl_saturation_m=rules.spl.saturation_m,
        collision_rate_counts=rules.collision_rate.counts,
        bootstrap_resamples=rules.aggregation.bootstrap_resamples,
        ci_level=rules.aggregation.ci_level, bootstrap_seed=rules.aggregation.seed,
        open_loop_horizons_s=rules.open_loop.horizons_s,
        open_loop_period_s=rules.open_loop.sample_period_s,
        **_v2_fields(rules),
    )


def _v2_fields(rules: Rules) -> dict:
    """The rules v2 sections (``observations``, ``navigation``, the stationary goal); {} for v1."""
    obs, nav = rules.observations, rules.navigation
    if obs is None:
        return {}
    match = MatchConfig(sample_m=nav.sample_m, max_distance_m=nav.max_distance_m,
                        max_heading_rad=float(np.deg2rad(nav.max_heading_deg)), sigma_m=nav.sigma_m,
                        lane_change_cost=nav.lane_change_cost, lane_change_m=nav.lane_change_m,
                        max_route_offset_m=nav.max_route_offset_m,
                        fallback_spacing_m=nav.fallback_spacing_m)
    return dict(goal_stationary_below_m=rules.episode.goal_stationary_below_m,
                route_source=obs.route, can_source=obs.can,
                camera_latest=obs.camera == "latest", can_steering_ratio=obs.can_steering_ratio,
                match=match)


def metric_config(rules: Rules | None = None) -> MetricConfig:
    """The typed metric thresholds of a rules file (default: rules v2)."""
    rules = rules or load_rules()
    try:
        cfg = _CACHE.get(rules.hash)
        if cfg is None:
            cfg = _CACHE[rules.hash] = _config(rules)
        return cfg
    except (KeyError, TypeError, ValueError) as e:

        raise MdnexError(f"rules {rules.version}", f"malformed metric section ({e})") from None


def severity(rules: Rules, infraction: str) -> str:
    """Declared severity of an infraction that has a fixed one ('major' or 'minor'; 'major' when none is declared)."""
    return rules.infractions.severity(infraction)
