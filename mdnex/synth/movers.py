"""Road users of the traffic simulation (:mod:`mdnex.synth.traffic`): kinds, box sizes, IDM
parameters and initial states. Positions are map-frame metres, yaw radians, speeds m/s."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdnex.constants import DT_S
from mdnex.synth import geom
from mdnex.synth.paths import DrivePath, LaneChange
from mdnex.synth.scenarios import MidblockCrossing, Script
from mdnex.synth.world import Crosswalk

KIND_EGO = "ego"
KIND_CAR = "car"
KIND_TRUCK = "truck"
KIND_BUS = "bus"
KIND_BICYCLE = "bicycle"
KIND_PEDESTRIAN = "pedestrian"
VEHICLE_KINDS = (KIND_CAR, KIND_TRUCK, KIND_BUS, KIND_BICYCLE)
"""Kinds that drive a :class:`~mdnex.synth.paths.DrivePath` (``Track.kind``; the ego is ``ego``)."""


@dataclass(frozen=True)
class BoxSize:
    """Bounding-box dimensions of a road user [m]."""

    length_m: float
    width_m: float
    height_m: float

    def __post_init__(self) -> None:
        if not (self.length_m > 0 and self.width_m > 0 and self.height_m > 0):
            raise ValueError("BoxSize: dimensions must be positive")


@dataclass(frozen=True)
class KindSpec:
    """Box size ranges (low, high) [m] of a kind and its speed cap [m/s] (None: the lanes' limits)."""

    length_m: tuple[float, float]
    width_m: tuple[float, float]
    height_m: tuple[float, float]
    vcap_mps: float | None = None

    def __post_init__(self) -> None:
        for lo, hi in (self.length_m, self.width_m, self.height_m):
            if not 0 < lo <= hi:
                raise ValueError("KindSpec: size ranges must be positive (low, high) pairs")
        if self.vcap_mps is not None and not self.vcap_mps > 0:
            raise ValueError("KindSpec: the speed cap must be positive")

    def draw_size(self, rng: np.random.Generator) -> BoxSize:
        """A size drawn uniformly within the ranges, length first, then width, then height."""
        return BoxSize(float(rng.uniform(*self.length_m)), float(rng.uniform(*self.width_m)),
                       float(rng.uniform(*self.height_m)))


KINDS: dict[str, KindSpec] = {
    KIND_CAR: KindSpec((4.2, 4.9), (1.75, 1.95), (1.45, 1.7)),
    KIND_TRUCK: KindSpec((6.5, 8.0), (2.2, 2.5), (2.8, 3.3), 11.0),
    KIND_BUS: KindSpec((10.5, 12.0), (2.5, 2.6), (3.1, 3.3), 11.0),
    KIND_BICYCLE: KindSpec((1.7, 1.9), (0.55, 0.7), (1.6, 1.8), 5.5),
    KIND_PEDESTRIAN: KindSpec((0.5, 0.7), (0.5, 0.7), (1.55, 1.9)),
}


@dataclass(frozen=True)
class IdmParams:
    """Intelligent-driver-model parameters: desired speed = ``speed_factor`` x the path's speed limit."""

    a_max_mps2: float
    decel_comf_mps2: float
    headway_s: float
    gap_min_m: float
    speed_factor: float = 1.0

    def __post_init__(self) -> None:
        if not (self.a_max_mps2 > 0 and self.decel_comf_mps2 > 0 and self.headway_s > 0
                and self.gap_min_m >= 0 and self.speed_factor > 0):
            raise ValueError("IdmParams: accelerations, headway and speed factor must be positive, gap >= 0")


EGO_IDM = IdmParams(a_max_mps2=1.6, decel_comf_mps2=2.2, headway_s=1.5, gap_min_m=3.0)
"""The ego's careful driver."""


@dataclass(frozen=True)
class EgoStart:
    """The ego's plan: lane sequence with lane changes (position in ``lanes`` -> change), the
    smoothed path of its rear axle, start station [m] and speed [m/s], and its box, whose centre
    is ``rear_to_centre_m`` ahead of the rear axle."""

    lanes: tuple[int, ...]
    changes: dict[int, LaneChange]
    path: DrivePath
    s_m: float
    speed_mps: float
    length_m: float
    width_m: float
    rear_to_centre_m: float

    def __post_init__(self) -> None:
        if not (self.length_m > 0 and self.width_m > 0 and self.s_m >= 0 and self.speed_mps >= 0):
            raise ValueError("EgoStart: box must be positive, station and speed >= 0")


@dataclass(frozen=True)
class Vehicle:
    """A vehicle or bicycle driving ``path`` from station ``s_m`` [m] at ``speed_mps``.

    A staged one has a ``script``; a staged cut-in rebuilds its path over ``cut_in_lanes`` (the
    lane it leaves first) capped at ``vcap_mps``.
    """

    kind: str
    path: DrivePath
    s_m: float
    speed_mps: float
    size: BoxSize
    idm: IdmParams
    script: Script | None = None
    cut_in_lanes: tuple[int, ...] = ()
    vcap_mps: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in VEHICLE_KINDS:
            raise ValueError(f"Vehicle: unknown kind {self.kind!r}")
        if self.speed_mps < 0:
            raise ValueError("Vehicle: speed must be >= 0")
        if self.script is not None and self.script.kind == "cut_in" and not self.cut_in_lanes:
            raise ValueError("Vehicle: a cut-in needs its lanes")


@dataclass(frozen=True)
class ParkedCar:
    """A static car: box centre (x_m, y_m) and yaw_rad in the map frame."""

    x_m: float
    y_m: float
    yaw_rad: float
    size: BoxSize


@dataclass(frozen=True)
class Walker:
    """A pedestrian shuttling along a sidewalk polyline ``xy_m`` (N, 2) with arc length ``s_m`` (N,),
    starting at phase ``u0`` (0..1 of a round trip)."""

    xy_m: np.ndarray
    s_m: np.ndarray
    u0: float
    speed_mps: float
    size: BoxSize

    def __post_init__(self) -> None:
        if self.xy_m.ndim != 2 or self.xy_m.shape[1] != 2 or self.s_m.shape != self.xy_m.shape[:1]:
            raise ValueError("Walker: xy_m must be (N, 2) and s_m (N,)")
        if not (0.0 <= self.u0 <= 1.0 and self.speed_mps > 0):
            raise ValueError("Walker: phase must be in [0, 1], speed positive")

    def poses(self, n_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw) arrays (n_steps,) at 10 Hz from step 0; yaw faces the walking direction."""
        total = self.s_m[-1]
        d = (self.u0 * 2 * total + self.speed_mps * (np.arange(n_steps) * DT_S)) % (2 * total)
        fwd = d < total
        dd = np.where(fwd, d, 2 * total - d)
        hh = np.interp(dd, self.s_m, np.unwrap(geom.headings(self.xy_m)))
        return (np.interp(dd, self.s_m, self.xy_m[:, 0]), np.interp(dd, self.s_m, self.xy_m[:, 1]),
                np.where(fwd, hh, hh + np.pi))


@dataclass
class Crosser:
    """A pedestrian shuttling over one crosswalk (state changes as the simulation runs).

    A staged one (``trigger_m`` set) waits until the ego is within its comfortable stopping
    distance plus ``trigger_m`` of the crossing, crosses once and stays; a ``careless`` one
    (mid-block) does not check whether approaching vehicles can stop. ``u`` is the progress
    (0..1) from the side it starts on (``at_a``: side ``a``); it may start at ``t_ready_s``.
    """

    crosswalk: Crosswalk | MidblockCrossing
    speed_mps: float
    t_ready_s: float
    at_a: bool
    size: BoxSize
    trigger_m: float | None = None
    careless: bool = False
    u: float = 0.0
    crossing: bool = False
    events: list | None = None     # cached (vehicle, c0, c1) crossing intervals of the other vehicles' paths

    def __post_init__(self) -> None:
        if not self.speed_mps > 0:
            raise ValueError("Crosser: speed must be positive")

    def advance(self, t: float) -> None:
        """One step across; on the far side it rests (a staged one stays there)."""
        width = np.linalg.norm(self.crosswalk.b - self.crosswalk.a)
        self.u += self.speed_mps * DT_S / width
        if self.u >= 1.0:
            self.u, self.crossing, self.at_a = 0.0, False, not self.at_a
            if self.trigger_m is not None:
                self.t_ready_s, self.trigger_m = np.inf, None
            else:
                # a pseudo-random rest (15..35 s) that depends only on the crosswalk and the time
                self.t_ready_s = t + 15.0 + (self.crosswalk.id * 7919 + int(round(t * 10))) % 200 / 10.0

    def pose(self) -> tuple[np.ndarray, float]:
        """(xy (2,), yaw) on the crosswalk, facing the far side."""
        a_end, b_end = (self.crosswalk.a, self.crosswalk.b) if self.at_a else (self.crosswalk.b, self.crosswalk.a)
        return a_end + (b_end - a_end) * self.u, np.arctan2(*(b_end - a_end)[::-1])

    def events_on(self, paths: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vehicle index, c0, c1) arrays of this crosswalk's intervals on all paths; cached except
        for the ego's (index 0), whose path may be rebuilt."""
        cid = self.crosswalk.id
        if self.events is None:
            self.events = [(i, a, b) for i, p in enumerate(paths) if i > 0 for a, b, cw in p.crosswalks if cw == cid]
        rows = self.events + [(0, a, b) for a, b, cw in paths[0].crosswalks if cw == cid]
        if not rows:
            return np.zeros(0, int), np.zeros(0), np.zeros(0)
        arr = np.array(rows, float)
        return arr[:, 0].astype(int), arr[:, 1], arr[:, 2]
