"""The procedural town: a jittered grid of roads with lanes, junctions, crosswalks and signals.

All coordinates are in the town's map frame [m], origin at the south-west corner of the canvas,
x east, y north. Traffic drives on the right. Lanes are polylines sampled every ~0.5 m whose
vertex order is the travel direction; lanes of one road share their vertex index (offsets of
the same centre samples), which lets a lane change blend two lanes point by point.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from mdnex.synth import geom

LANE_WIDTH_M = 3.5
SHOULDER_M = 2.5          # parking strip between the kerb-side lane and the kerb
WALKWAY_M = 3.0
CROSSWALK_DEPTH_M = 4.0
STOP_GAP_M = 1.0          # stop line sits this far before the crosswalk
CORNER_M = 5.0            # junction box margin beyond the widest crossing road
BEND_RADIUS_M = 25.0
SAMPLE_M = 0.5
STREET_SPEED_MPS = 40 / 3.6
AVENUE_SPEED_MPS = 50 / 3.6
PERMISSIVE_SHARE = 0.5    # share of signalised junctions whose opposite approaches share a green
LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-hollandvillage", "singapore-queenstown")


@dataclass(frozen=True)
class Lane:
    """A lane or junction connector; ``xy`` (N, 2) in travel order, ``s`` (N,) stations [m]."""

    id: int
    xy: np.ndarray
    s: np.ndarray
    width_m: float
    speed_limit_mps: float
    road: int                  # -1 for connectors
    junction: int              # -1 for road lanes
    approach: int              # signal group (approach index) of a connector, else -1
    turn: str                  # "straight" | "left" | "right" for connectors, "" for lanes
    index: int                 # 0 = kerb-side lane of its direction
    forward: bool              # along the road's centre-line direction
    succ: tuple[int, ...]
    pred: tuple[int, ...]
    left: int                  # same-direction neighbour on the left, -1 if none
    right: int

    def __post_init__(self) -> None:
        if self.xy.ndim != 2 or self.xy.shape[1] != 2 or len(self.xy) < 2:
            raise ValueError(f"lane {self.id}: xy must be (N>=2, 2)")

    @property
    def length_m(self) -> float:
        return float(self.s[-1])


@dataclass(frozen=True)
class Road:
    """A road between two nodes: centre line (N, 2), lanes per direction, half width to the kerb [m]."""

    id: int
    center: np.ndarray
    n_lanes: int
    fwd_lanes: tuple[int, ...]   # kerb side first
    bwd_lanes: tuple[int, ...]
    half_width_m: float
    speed_limit_mps: float
    kind: str                    # "street" | "avenue" | "bend"


@dataclass(frozen=True)
class Approach:
    """One arm of a junction. ``out_dir`` points from the junction centre along the arm."""

    index: int
    out_dir: np.ndarray
    road: int
    in_lanes: tuple[int, ...]
    out_lanes: tuple[int, ...]
    stop_line: np.ndarray        # (2, 2) segment across the incoming lanes
    crosswalk: int
    light_xyz: np.ndarray        # (3,) signal head position facing this approach
    sign_xy: np.ndarray          # (2,) stop-sign post at the kerb beside the stop line


@dataclass(frozen=True)
class SignalPlan:
    """Fixed-time phases, then an optional exclusive pedestrian phase [s].

    ``phases[a]`` is the green slot of approach a; by default every approach has its own
    (protected) slot. A *permissive* plan gives opposite approaches one shared slot: their
    left turns then yield to oncoming traffic (unprotected lefts). With ``ped_s`` = 0
    pedestrians cross whenever approaching traffic can still stop for them (vehicles yield at
    occupied crosswalks), which keeps the cycle short.
    """

    n_approaches: int
    green_s: float = 7.0
    yellow_s: float = 3.0
    clear_s: float = 1.5
    ped_s: float = 0.0
    offset_s: float = 0.0
    phases: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.n_approaches < 1 or min(self.green_s, self.yellow_s, self.clear_s) <= 0 or self.ped_s < 0:
            raise ValueError("SignalPlan needs positive phase durations and approaches")
        if self.phases and (len(self.phases) != self.n_approaches or min(self.phases) < 0):
            raise ValueError("SignalPlan.phases needs one slot index >= 0 per approach")

    @property
    def slots(self) -> np.ndarray:
        """(A,) green slot per approach."""
        return np.asarray(self.phases if self.phases else range(self.n_approaches), int)

    @property
    def permissive(self) -> bool:
        """Some approaches share a green slot (their left turns are unprotected)."""
        return len(set(self.slots.tolist())) < self.n_approaches

    @property
    def cycle_s(self) -> float:
        ped = self.ped_s + self.clear_s if self.ped_s > 0 else 0.0
        return (int(self.slots.max()) + 1) * (self.green_s + self.yellow_s + self.clear_s) + ped

    def state(self, approach, t_s) -> np.ndarray:
        """Signal colour code per (approach, t): 0 red, 1 yellow, 2 green (broadcast)."""
        slot = self.green_s + self.yellow_s + self.clear_s
        tc = np.mod(np.asarray(t_s, float) + self.offset_s, self.cycle_s)
        tr = tc - self.slots[np.asarray(approach)] * slot
        return np.where((tr >= 0) & (tr < self.green_s), 2,
                        np.where((tr >= self.green_s) & (tr < self.green_s + self.yellow_s), 1, 0))

    def green_start(self, approach: int) -> float:
        """Plan time [s] (before the offset) in the cycle at which ``approach`` turns green."""
        return float(self.slots[approach] * (self.green_s + self.yellow_s + self.clear_s))

    def ped_time_left(self, t_s) -> np.ndarray:
        """Seconds left in the pedestrian phase at t (<= 0 outside it)."""
        tc = np.mod(np.asarray(t_s, float) + self.offset_s, self.cycle_s)
        start = (int(self.slots.max()) + 1) * (self.green_s + self.yellow_s + self.clear_s)
        return np.where((tc >= start) & (tc < start + self.ped_s), start + self.ped_s - tc, 0.0)


@dataclass(frozen=True)
class Junction:
    id: int
    center: np.ndarray
    half_m: float
    approaches: tuple[Approach, ...]
    signal: SignalPlan
    control: str = "signal"      # "signal" (traffic lights) | "stop" (all-way stop signs)

    def __post_init__(self) -> None:
        if self.control not in ("signal", "stop"):
            raise ValueError(f"junction {self.id}: unknown control {self.control!r}")


@dataclass(frozen=True)
class Crosswalk:
    """Zebra crossing: ``polygon`` (4, 2); pedestrians walk from ``a`` to ``b`` (kerb to kerb)."""

    id: int
    polygon: np.ndarray
    a: np.ndarray
    b: np.ndarray
    junction: int                # -1 for a mid-block crossing
    road: int


@dataclass(frozen=True)
class Town:
    """Everything static about one location's map."""

    location: str
    seed: int
    canvas_m: tuple[float, float]
    lanes: tuple[Lane, ...]
    roads: tuple[Road, ...]
    junctions: tuple[Junction, ...]
    crosswalks: tuple[Crosswalk, ...]
    walkways: tuple[np.ndarray, ...]        # polygons (M, 2)
    sidewalk_paths: tuple[np.ndarray, ...]  # pedestrian polylines on the walkways
    kerbs: tuple[np.ndarray, ...]           # road-edge polylines (boundary of the drivable area)
    road_dividers: tuple[np.ndarray, ...]   # centre lines of two-way roads
    lane_dividers: tuple[np.ndarray, ...]   # between same-direction lanes
    midblock_stops: tuple[tuple[int, int, np.ndarray], ...]  # (crosswalk, lane, (2, 2) stop segment)
    parking_spots: np.ndarray               # (P, 3) x, y, yaw of kerb-side parking places
    carparks: tuple[np.ndarray, ...]        # polygons
    drivable: Polygon = field(repr=False)
    lane_crosswalks: dict = field(repr=False, default_factory=dict)  # lane id -> ((s0, s1, cw), ...)

    def __post_init__(self) -> None:
        if self.location not in LOCATIONS:
            raise ValueError(f"unknown location {self.location!r}")
        if any(l.id != i for i, l in enumerate(self.lanes)):
            raise ValueError("lane ids must equal their index")


def _opposite_pairs(out_dirs: list) -> tuple[int, ...]:
    """Green slot per approach with opposite arms (outward directions within ~45 deg of
    antiparallel) sharing one slot."""
    slots = [-1] * len(out_dirs)
    nxt = 0
    for a, u in enumerate(out_dirs):
        if slots[a] >= 0:
            continue
        slots[a] = nxt
        for b in range(a + 1, len(out_dirs)):
            if slots[b] < 0 and float(np.dot(u, out_dirs[b])) < -0.7:
                slots[b] = nxt
                break
        nxt += 1
    return tuple(slots)


def _turn_of(u_in: np.ndarray, u_out: np.ndarray) -> str:
    """Movement from an arm with outward direction u_in into an arm with outward direction u_out."""
    travel = -u_in
    cross = travel[0] * u_out[1] - travel[1] * u_out[0]
    if np.dot(travel, u_out) > 0.7:
        return "straight"
    return "left" if cross > 0 else "right"


def build_town(location: str, seed: int, nx: int = 4, ny: int = 4) -> Town:
    """Generate the town of ``location`` deterministically from ``seed``."""
    rng = np.random.default_rng([seed, LOCATIONS.index(location), 7])
    spacing = rng.uniform(125.0, 150.0)
    margin = 60.0
    pos = np.zeros((nx, ny, 2))
    for i in range(nx):
        for j in range(ny):
            pos[i, j] = (margin + i * spacing + rng.uniform(-7, 7), margin + j * spacing + rng.uniform(-7, 7))
    edges = [((i, j), (i + 1, j)) for j in range(ny) for i in range(nx - 1)]
    edges += [((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)]
    deg = {(i, j): 0 for i in range(nx) for j in range(ny)}
    for a, b in edges:
        deg[a] += 1
        deg[b] += 1
    # turn a few 4-way junctions into T junctions
    for k in rng.permutation(len(edges)):
        a, b = edges[k]
        if deg[a] == 4 and deg[b] == 4 and rng.random() < 0.5:
            edges[k] = None
            deg[a] -= 1
            deg[b] -= 1
            break
    edges = [e for e in edges if e is not None]

    def n_lanes_of(a, b) -> int:
        if a[1] == b[1]:  # horizontal edge in row a[1]
            return 2 if 0 < a[1] < ny - 1 else 1
        return 2 if 0 < a[0] < nx - 1 else 1

    node_edges: dict = {n: [] for n in deg}
    for e in edges:
        node_edges[e[0]].append(e)
        node_edges[e[1]].append(e)
    half = {}
    for n, es in node_edges.items():
        if len(es) >= 3:
            half[n] = max(n_lanes_of(*e) * LANE_WIDTH_M + SHOULDER_M for e in es) + CORNER_M
    b = _Builder(rng, pairing_seed=(seed, LOCATIONS.index(location)))
    # --- roads between nodes
    edge_road = {}
    for (na, nb) in edges:
        d = pos[nb] - pos[na]
        axis = np.array([1.0, 0.0]) if na[1] == nb[1] else np.array([0.0, 1.0])
        ta = half.get(na, BEND_RADIUS_M)
        tb = half.get(nb, BEND_RADIUS_M)
        pa, pb = pos[na] + axis * ta, pos[nb] - axis * tb
        length = float(np.dot(pb - pa, axis))
        pts = geom.bezier(pa, pa + axis * length / 3, pb - axis * length / 3, pb, 200)
        if rng.random() < 0.35 and length > 70:
            u = np.linspace(0, 1, len(pts))[:, None]
            normal = np.array([-axis[1], axis[0]])
            pts = pts + normal * rng.uniform(-10, 10) * np.sin(np.pi * u) ** 2
        center = geom.resample(pts, SAMPLE_M)
        n = n_lanes_of(na, nb)
        kind = "avenue" if n == 2 else "street"
        edge_road[(na, nb)] = b.add_road(center, n, AVENUE_SPEED_MPS if n == 2 else STREET_SPEED_MPS, kind)
        del d
    # --- bends at degree-2 corners
    for n, es in node_edges.items():
        if len(es) != 2:
            continue
        ends = []
        for e in es:
            r = edge_road[e]
            if e[0] == n:
                ends.append((r, "start"))
            else:
                ends.append((r, "end"))
        (r1, w1), (r2, w2) = ends
        q1 = b.roads[r1]["center"][0 if w1 == "start" else -1]
        q2 = b.roads[r2]["center"][0 if w2 == "start" else -1]
        u1 = (q1 - pos[n]) / np.linalg.norm(q1 - pos[n])
        u2 = (q2 - pos[n]) / np.linalg.norm(q2 - pos[n])
        k = 0.5523 * BEND_RADIUS_M
        pts = geom.bezier(q1, q1 - u1 * k, q2 - u2 * k, q2, 120)
        nl = b.roads[r1]["n"]
        rb = b.add_road(geom.resample(pts, SAMPLE_M), nl, STREET_SPEED_MPS, "bend")
        b.join(r1, w1, rb, "start")
        b.join(rb, "end", r2, w2)
    # --- junctions
    for n, es in node_edges.items():
        if len(es) < 3:
            continue
        arms = []
        for e in es:
            r = edge_road[e]
            arms.append((r, "start" if e[0] == n else "end"))
        b.add_junction(pos[n], half[n], arms)
    # --- mid-block crossings on long roads
    for r in list(range(len(b.roads))):
        rd = b.roads[r]
        if rd["kind"] != "bend" and geom.arc_length(rd["center"])[-1] > 85 and rng.random() < 0.45:
            b.add_midblock_crossing(r)
    return b.finish(location, seed)


class _Builder:
    """Mutable accumulator used only inside :func:`build_town`."""

    def __init__(self, rng: np.random.Generator, pairing_seed: tuple = (0, 0)):
        self.rng = rng
        self.pairing_seed = pairing_seed
        self.lanes: list[dict] = []
        self.roads: list[dict] = []
        self.junctions: list[Junction] = []
        self.crosswalks: list[Crosswalk] = []
        self.midblock_stops: list = []

    def add_lane(self, xy, width, speed, road=-1, junction=-1, approach=-1, turn="", index=0, forward=True) -> int:
        self.lanes.append(dict(xy=xy, width_m=width, speed_limit_mps=speed, road=road, junction=junction,
                               approach=approach, turn=turn, index=index, forward=forward,
                               succ=[], pred=[], left=-1, right=-1))
        return len(self.lanes) - 1

    def add_road(self, center, n, speed, kind) -> int:
        rid = len(self.roads)
        fwd, bwd = [], []
        for k in range(n):
            off = (n - k - 0.5) * LANE_WIDTH_M
            fwd.append(self.add_lane(geom.offset(center, -off), LANE_WIDTH_M, speed, road=rid, index=k))
            bwd.append(self.add_lane(geom.offset(center, off)[::-1].copy(), LANE_WIDTH_M, speed, road=rid,
                                     index=k, forward=False))
        for group in (fwd, bwd):
            for k, lid in enumerate(group):
                self.lanes[lid]["right"] = group[k - 1] if k > 0 else -1
                self.lanes[lid]["left"] = group[k + 1] if k + 1 < len(group) else -1
        self.roads.append(dict(center=center, n=n, fwd=fwd, bwd=bwd, speed=speed, kind=kind,
                               half=n * LANE_WIDTH_M + SHOULDER_M))
        return rid

    def arriving(self, r, where) -> list[int]:
        """Lanes of road r that travel towards its ``where`` end ("start"/"end"), kerb side first."""
        rd = self.roads[r]
        return rd["fwd"] if where == "end" else rd["bwd"]

    def departing(self, r, where) -> list[int]:
        rd = self.roads[r]
        return rd["bwd"] if where == "end" else rd["fwd"]

    def link(self, a: int, b: int) -> None:
        self.lanes[a]["succ"].append(b)
        self.lanes[b]["pred"].append(a)

    def join(self, r1, w1, r2, w2) -> None:
        for a, c in zip(self.arriving(r1, w1), self.departing(r2, w2)):
            self.link(a, c)
        for a, c in zip(self.arriving(r2, w2), self.departing(r1, w1)):
            self.link(a, c)

    def add_junction(self, center, half_m, arms) -> None:
        jid = len(self.junctions)
        approaches = []
        order = []
        for r, w in arms:
            p = self.roads[r]["center"][0 if w == "start" else -1]
            u = (p - center) / np.linalg.norm(p - center)
            order.append(np.arctan2(u[1], u[0]))
        arms = [arms[i] for i in np.argsort(order)]
        for ai, (r, w) in enumerate(arms):
            rd = self.roads[r]
            c = rd["center"] if w == "start" else rd["center"][::-1]
            u = c[1] - c[0]
            u = u / np.linalg.norm(u)
            normal = np.array([-u[1], u[0]])
            s = geom.arc_length(c)
            mid = geom.interp_xy(CROSSWALK_DEPTH_M / 2, s, c)
            cw = self.add_crosswalk(mid, u, rd["half"], jid, r)
            stop_c = geom.interp_xy(CROSSWALK_DEPTH_M + STOP_GAP_M, s, c)
            # incoming lanes are on the right of the inbound travel direction (-u), i.e. +normal side
            stop_line = np.array([stop_c, stop_c + normal * rd["n"] * LANE_WIDTH_M])
            light = center - u * (half_m - 1.0) + normal * (rd["n"] * LANE_WIDTH_M * 0.5)
            approaches.append(dict(index=ai, u=u, road=r, inl=self.arriving(r, w), outl=self.departing(r, w),
                                   stop_line=stop_line, cw=cw, sign=stop_c + normal * (rd["half"] + 0.6),
                                   light=np.array([light[0], light[1], 5.2])))
        for a in approaches:
            for bb in approaches:
                if a is bb:
                    continue
                turn = _turn_of(a["u"], bb["u"])
                nin, nout = len(a["inl"]), len(bb["outl"])
                if turn == "straight":
                    pairs = [(k, k) for k in range(min(nin, nout))]
                elif turn == "right":
                    pairs = [(0, 0)]
                else:
                    pairs = [(nin - 1, nout - 1)]
                for ki, ko in pairs:
                    la, lb = a["inl"][ki], bb["outl"][ko]
                    p0, p3 = self.lanes[la]["xy"][-1], self.lanes[lb]["xy"][0]
                    t0, t3 = -a["u"], bb["u"]
                    if turn == "straight":
                        pts = np.array([p0, p3])
                    else:
                        # corner where the two lane lines meet: P0 + t0*r0 = P3 - t3*r3
                        m = np.array([t0, t3]).T
                        r0, r3 = np.linalg.solve(m, p3 - p0)
                        k = 0.5523
                        pts = geom.bezier(p0, p0 + t0 * r0 * k, p3 - t3 * r3 * k, p3, 80)
                    speed = min(self.lanes[la]["speed_limit_mps"], self.lanes[lb]["speed_limit_mps"])
                    cid = self.add_lane(geom.resample(pts, SAMPLE_M), LANE_WIDTH_M, speed, junction=jid,
                                        approach=a["index"], turn=turn, index=ki)
                    self.link(la, cid)
                    self.link(cid, lb)
        plan = SignalPlan(len(approaches), offset_s=float(self.rng.uniform(0, 60)))
        control = "stop" if len(approaches) == 3 and self.rng.random() < 0.25 else "signal"
        # a separate stream, so the geometry stays what it was: half the signalised junctions pair
        # opposite approaches into one green (permissive lefts); a T pairs its two through arms
        if control == "signal" and np.random.default_rng([*self.pairing_seed, jid, 13]).random() < PERMISSIVE_SHARE:
            plan = dataclasses.replace(plan, phases=_opposite_pairs([a["u"] for a in approaches]))
        self.junctions.append(Junction(
            id=jid, center=np.asarray(center, float), half_m=float(half_m), signal=plan, control=control,
            approaches=tuple(Approach(index=a["index"], out_dir=a["u"], road=a["road"], in_lanes=tuple(a["inl"]),
                                      out_lanes=tuple(a["outl"]), stop_line=a["stop_line"], crosswalk=a["cw"],
                                      light_xyz=a["light"], sign_xy=a["sign"]) for a in approaches)))

    def add_crosswalk(self, mid, u, half_width, junction, road) -> int:
        normal = np.array([-u[1], u[0]])
        d = CROSSWALK_DEPTH_M / 2
        poly = np.array([mid - u * d - normal * half_width, mid + u * d - normal * half_width,
                         mid + u * d + normal * half_width, mid - u * d + normal * half_width])
        cid = len(self.crosswalks)
        self.crosswalks.append(Crosswalk(id=cid, polygon=poly, a=mid - normal * (half_width + 1.0),
                                         b=mid + normal * (half_width + 1.0), junction=junction, road=road))
        return cid

    def add_midblock_crossing(self, r: int) -> None:
        rd = self.roads[r]
        c = rd["center"]
        s = geom.arc_length(c)
        sm = s[-1] * self.rng.uniform(0.4, 0.6)
        mid = geom.interp_xy(sm, s, c)
        i = int(np.searchsorted(s, sm))
        u = geom.tangents(c)[min(i, len(c) - 1)]
        cw = self.add_crosswalk(mid, u, rd["half"], -1, r)
        for lid in rd["fwd"] + rd["bwd"]:
            lane = self.lanes[lid]
            ls = geom.arc_length(lane["xy"])
            j = int(np.argmin(np.linalg.norm(lane["xy"] - mid, axis=1)))
            st = max(0.0, ls[j] - CROSSWALK_DEPTH_M / 2 - STOP_GAP_M)
            p = geom.interp_xy(st, ls, lane["xy"])
            t = geom.tangents(lane["xy"])[j]
            nrm = np.array([-t[1], t[0]]) * LANE_WIDTH_M / 2
            self.midblock_stops.append((cw, lid, np.array([p - nrm, p + nrm])))

    def finish(self, location: str, seed: int) -> Town:
        lanes = tuple(Lane(id=i, xy=d["xy"], s=geom.arc_length(d["xy"]), width_m=d["width_m"],
                           speed_limit_mps=d["speed_limit_mps"], road=d["road"], junction=d["junction"],
                           approach=d["approach"], turn=d["turn"], index=d["index"], forward=d["forward"],
                           succ=tuple(d["succ"]), pred=tuple(d["pred"]), left=d["left"], right=d["right"])
                      for i, d in enumerate(self.lanes))
        roads = tuple(Road(id=i, center=d["center"], n_lanes=d["n"], fwd_lanes=tuple(d["fwd"]),
                           bwd_lanes=tuple(d["bwd"]), half_width_m=d["half"], speed_limit_mps=d["speed"],
                           kind=d["kind"]) for i, d in enumerate(self.roads))
        bands = [Polygon(geom.band_polygon(r.center, r.half_width_m, -r.half_width_m)) for r in roads]
        boxes = [box(*(j.center - j.half_m), *(j.center + j.half_m)) for j in self.junctions]
        drivable = shapely.union_all(bands + boxes).buffer(0.05).simplify(0.05)
        kerbs = []
        for geom_part in getattr(drivable, "geoms", [drivable]):
            for ring in [geom_part.exterior, *geom_part.interiors]:
                kerbs.append(np.asarray(ring.coords)[:, :2])
        walkways, paths, dividers, ldividers, spots = [], [], [], [], []
        for r in roads:
            for side in (-1.0, 1.0):
                walkways.append(geom.band_polygon(r.center, side * r.half_width_m + (side > 0) * WALKWAY_M,
                                                  side * r.half_width_m - (side < 0) * WALKWAY_M))
                paths.append(geom.offset(r.center, side * (r.half_width_m + WALKWAY_M / 2)))
            dividers.append(r.center)
            for k in range(1, r.n_lanes):
                off = k * LANE_WIDTH_M
                ldividers += [geom.offset(r.center, -off), geom.offset(r.center, off)[::-1].copy()]
            if r.kind != "bend":
                s = geom.arc_length(r.center)
                hd = geom.headings(r.center)
                for st in np.arange(22.0, s[-1] - 22.0, 6.5):
                    i = int(np.searchsorted(s, st))
                    for side in (-1.0, 1.0):
                        p = geom.offset(r.center[max(i - 1, 0):i + 2], side * (r.half_width_m - SHOULDER_M / 2))
                        yaw = hd[i] if side < 0 else hd[i] + np.pi
                        spots.append((p[min(1, len(p) - 1)][0], p[min(1, len(p) - 1)][1], yaw))
        spots_arr = np.array(spots) if spots else np.zeros((0, 3))
        cws = tuple(self.crosswalks)
        if len(spots_arr):
            # no parking on crossings
            keep = np.ones(len(spots_arr), bool)
            for cw in cws:
                keep &= ~shapely.contains_xy(Polygon(cw.polygon).buffer(6.0), spots_arr[:, 0], spots_arr[:, 1])
            spots_arr = spots_arr[keep]
        carparks = []
        allxy = np.concatenate([r.center for r in roads])
        w_canvas = float(allxy[:, 0].max() + 60.0)
        h_canvas = float(allxy[:, 1].max() + 60.0)
        lane_cw = {}
        cw_polys = [Polygon(c.polygon) for c in cws]
        for lane in lanes:
            ev = []
            ls = LineString(lane.xy)
            for cw, poly in zip(cws, cw_polys):
                if not ls.intersects(poly):
                    continue
                inside = shapely.contains_xy(poly, lane.xy[:, 0], lane.xy[:, 1])
                if inside.any():
                    idx = np.nonzero(inside)[0]
                    ev.append((float(lane.s[idx[0]]), float(lane.s[idx[-1]]), cw.id))
            lane_cw[lane.id] = tuple(sorted(ev))
        # one car park per town, in the south-west block
        if len(self.junctions):
            j0 = min(self.junctions, key=lambda j: j.center[0] + j.center[1])
            c0 = j0.center + np.array([j0.half_m + 14.0, j0.half_m + 14.0])
            cp = np.array([c0, c0 + [30.0, 0.0], c0 + [30.0, 18.0], c0 + [0.0, 18.0]])
            if not Polygon(cp).buffer(WALKWAY_M + 1.0).intersects(drivable):
                carparks.append(cp)
        return Town(location=location, seed=seed, canvas_m=(round(w_canvas, 1), round(h_canvas, 1)), lanes=lanes,
                    roads=roads, junctions=tuple(self.junctions), crosswalks=cws, walkways=tuple(walkways),
                    sidewalk_paths=tuple(paths), kerbs=tuple(kerbs), road_dividers=tuple(dividers),
                    lane_dividers=tuple(ldividers), midblock_stops=tuple(self.midblock_stops),
                    parking_spots=spots_arr, carparks=tuple(carparks), drivable=drivable, lane_crosswalks=lane_cw)
