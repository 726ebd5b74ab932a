"""Every fixed value of the MD-NEX episode format v1, in one place.

Benchmark thresholds (infractions, goal radii, rollout limits) live in the versioned
rules file ``metrics/rules/v1.yaml``; this module holds what the *format* fixes.
"""

from __future__ import annotations

from enum import StrEnum

FORMAT_VERSION = "1.1.0"
"""Semantic version of the on-disk episode format. A newer *major* version is refused."""

DT_S = 0.1
"""Episode frame period [s] (10 Hz)."""

# --- BEV raster ---------------------------------------------------------------
BEV_SIZE_PX = 256
"""Side of a per-frame BEV crop [px]."""
BEV_RESOLUTION_MPP = 0.1
"""Resolution of the stored per-frame crops [m/px]; 256 px x 0.1 = 25.6 m square."""
BEV_RESOLUTIONS_MPP = (0.05, 0.1, 0.4)
"""Region-raster resolutions the raster module must support [m/px] (paper ablations)."""
REGION_MARGIN_M = 50.0
"""Map elements are kept within the episode footprint plus this margin [m]."""

BEV_LAYERS = (
    "drivable_area",
    "lane_surface",
    "lane_centerline",
    "lane_divider",
    "road_edge",
    "crosswalk",
    "walkway",
    "stop_line",
    "signal_red",
    "signal_yellow",
    "signal_green",
    "stop_sign",
    "route",
)
"""Binary BEV layer order: bit k of a packed pixel / channel k of a decoded crop.
``road_edge`` also carries road dividers; ``signal_*`` are stop lines of signalised lanes
filled per frame from the ``signals`` table; ``route`` is the episode's route polyline."""

# --- vector map -----------------------------------------------------------------
MAP_LAYERS = (
    "lane_centerline",   # LineString, vertex order = travel direction
    "lane_polygon",      # Polygon of a lane's surface
    "lane_connector",    # LineString through a junction, travel direction
    "drivable_area",     # Polygon
    "road_edge",         # LineString
    "road_divider",      # LineString
    "lane_divider",      # LineString
    "crosswalk",         # Polygon
    "walkway",           # Polygon
    "stop_line",         # Polygon or LineString
    "stop_sign",         # Point
    "traffic_light",     # Point
    "speed_bump",        # Polygon
    "driveway",          # Polygon
    "carpark_area",      # Polygon
)

# --- agents -------------------------------------------------------------------------
AGENT_CLASSES = ("vehicle", "pedestrian", "cyclist", "motorcyclist", "bus", "truck",
                 "barrier", "traffic_cone", "animal", "other")
"""Unified agent classes; source classes that map to none of these become ``other``."""

PERCEPTION_RANGE_M = 50.0
"""Perception-given track: ``Observations.agents`` lists the road users whose box centre lies within
this distance of the simulated ego rear axle [m]."""

SIGNAL_STATES = ("unknown", "red", "yellow", "green", "flashing_red", "flashing_yellow")

SOURCES = ("nuscenes", "waymo", "scenarionet", "bddx")

# --- scenario types -------------------------------------------------------------------------
SCENARIO_TYPES = ("lead_brake", "cut_in", "ped_crosswalk", "ped_midblock", "red_light",
                  "unprotected_left", "stopped_vehicle", "stop_sign")
"""Interactive scenario types: the expert's behaviour in the episode depends on another road user
or a signal (docs/format.md, ``scenario``). Read from a source's ``scenario_tags.jsonl``."""
SCENARIO_NOMINAL = "nominal"
"""A labelled episode with no interaction of the types above."""
SCENARIO_UNLABELLED = "unlabelled"
"""A source without scenario tags (real nuScenes / Waymo logs)."""
SCENARIO_VALUES = SCENARIO_TYPES + (SCENARIO_NOMINAL, SCENARIO_UNLABELLED)
SCENARIO_MIN_OVERLAP_S = 1.0
"""A window has a tagged scenario when the tag's span overlaps its judged part by this much [s] ..."""
SCENARIO_TAIL_S = 2.0
"""... the judged part being the window without its last 2 s (the goal lies 2 s before the end)."""
IMPLAUSIBLE_MOTION_TAG = "implausible_motion"
"""Episode tag of a log with at least one physically implausible step (``converters/plausibility.py``);
the benchmark presets leave such episodes out."""


class Split(StrEnum):
    """The ``split`` of an episode (a column of the episodes table)."""

    TRAIN = "train"
    VAL = "val"
    TEST = "test"
    UNASSIGNED = "unassigned"


SPLITS = tuple(s.value for s in Split)
"""The values of :class:`Split`, in order."""

# --- route ------------------------------------------------------------------------------
WAYPOINT_SPACING_M = 10.0
"""Route waypoints are placed every 10 m of arc length along the logged path, plus the goal."""
WAYPOINT_MIN_AHEAD_M = 2.0
"""Next-waypoint rule: the first waypoint whose station exceeds the ego's station by this [m]."""
WAYPOINT_TIE_TOLERANCE_M = 1e-6
"""A waypoint exactly WAYPOINT_MIN_AHEAD_M ahead, up to this [m], counts as passed: stations computed
in two places (converter, simulator) differ by float noise, and must decide the tie alike."""

# --- camera ----------------------------------------------------------------------------
CAMERA_MATCH_TOLERANCE_US = 50_000
"""A frame gets the nearest camera image within this time offset [us], else none."""

# --- default vehicle (nuScenes Renault Zoe), used when a source gives no size ----------
DEFAULT_VEHICLE_LENGTH_M = 4.084
DEFAULT_VEHICLE_WIDTH_M = 1.730
DEFAULT_WHEELBASE_M = 2.588
DEFAULT_REAR_AXLE_TO_CENTER_M = 1.35
"""Distance from the rear axle (pose reference point) forward to the box centre [m]."""
