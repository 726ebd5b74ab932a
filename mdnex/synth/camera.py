"""Flat-shaded pinhole renderer of the town for the front cameras.

The static town is turned once into 3-D quads (road surface, walkways, kerbs, lane markings,
crosswalk stripes, stop lines) and boxes (buildings, signal poles and heads). A frame projects
them through the same intrinsics and extrinsics written to the dataset tables: world -> ego
(rear axle, z up) -> camera optical frame (x right, y down, z forward) -> pixels. Quads that
cross the near plane are clipped (Sutherland-Hodgman against z = near); ground layers are
painted in layer order, boxes far to near (painter's algorithm) with per-face shading.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from shapely.geometry import Point

from mdnex.geometry.boxes import box_corners
from mdnex.synth import geom
from mdnex.synth.world import CROSSWALK_DEPTH_M, LANE_WIDTH_M, WALKWAY_M, Town

NEAR_M = 0.3
FAR_M = 160.0
LAYER_FAR_M = {"road": 160.0, "carpark": 120.0, "walkway": 110.0, "kerb": 90.0, "white": 80.0, "yellow": 100.0}
"""Ground layers are drawn up to these distances [m]; beyond them their quads are a pixel or less."""

# BGR colours (day, clear); weather and time of day scale them
COLORS = {
    "ground": (78, 112, 98), "road": (92, 92, 96), "walkway": (150, 158, 162), "kerb": (190, 192, 195),
    "white": (232, 236, 236), "yellow": (40, 190, 230), "carpark": (110, 110, 112),
    "building": (150, 165, 185), "pole": (60, 60, 60), "head": (30, 30, 30),
    "car": (160, 60, 40), "truck": (200, 200, 205), "bus": (40, 140, 220), "bicycle": (40, 40, 160),
    "pedestrian": (60, 80, 150), "ego": (0, 0, 0), "glass": (70, 55, 45), "tyre": (25, 25, 25),
    "skin": (140, 170, 210), "stop_sign": (30, 30, 200),
}
LAMP = {0: (40, 40, 255), 1: (40, 200, 255), 2: (90, 230, 60)}
SKY = {"day": (235, 200, 150), "dusk": (120, 150, 220), "night": (50, 25, 20)}


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: intrinsic K (3, 3) [px]; R (3, 3) rotates optical-frame axes into the ego frame;
    t (3,) is the camera position in the ego frame [m]."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.K.shape != (3, 3) or self.R.shape != (3, 3) or self.t.shape != (3,):
            raise ValueError("Camera needs K (3,3), R (3,3), t (3,)")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("Camera size must be positive")


def optical_to_body() -> np.ndarray:
    """Rotation taking optical axes (x right, y down, z forward) to body axes (x forward, y left, z up)."""
    return np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _quads_along(center: np.ndarray, left: float, right: float, step_pts: int, z: float = 0.0) -> np.ndarray:
    """Quads (K, 4, 3) tiling the strip between lateral offsets ``right`` < ``left`` of a polyline."""
    lo, hi = geom.offset(center, right), geom.offset(center, left)
    idx = np.arange(0, len(center) - 1, step_pts)
    idx = np.append(idx, len(center) - 1) if idx[-1] != len(center) - 1 else idx
    a, b = idx[:-1], idx[1:]
    q = np.stack([lo[a], lo[b], hi[b], hi[a]], axis=1)
    return np.concatenate([q, np.full(q.shape[:2] + (1,), z)], axis=2)


def _dashes(center: np.ndarray, width: float, dash_m: float, gap_m: float, z: float) -> np.ndarray:
    s = geom.arc_length(center)
    starts = np.arange(2.0, s[-1] - dash_m, dash_m + gap_m)
    out = []
    for s0 in starts:
        pts = geom.interp_xy(np.linspace(s0, s0 + dash_m, 3), s, center)
        out.append(_quads_along(pts, width / 2, -width / 2, 2, z)[0])
    return np.array(out) if out else np.zeros((0, 4, 3))


def _rect(cx, cy, ux, uy, half_l, half_w, z=0.0) -> np.ndarray:
    u = np.array([ux, uy])
    n = np.array([-uy, ux])
    c = np.array([cx, cy])
    pts = [c - u * half_l - n * half_w, c + u * half_l - n * half_w, c + u * half_l + n * half_w,
           c - u * half_l + n * half_w]
    return np.array([[p[0], p[1], z] for p in pts])


@dataclass(frozen=True)
class StaticScene:
    """The town as render primitives: ground layers [(colour key, quads (K, 4, 3))] and boxes (B, 8) + colour keys."""

    layers: tuple
    boxes: np.ndarray        # (B, 7): cx, cy, z0, yaw, length, width, height
    box_colors: tuple
    lights: tuple            # ((junction, approach, head box index), ...)


def static_scene(town: Town, seed: int) -> StaticScene:
    """Build the render primitives of a town (deterministic)."""
    rng = np.random.default_rng([seed, 3])
    road, walk, kerb, white, yellow = [], [], [], [], []
    for r in town.roads:
        road.append(_quads_along(r.center, r.half_width_m, -r.half_width_m, 10))
        for side in (-1.0, 1.0):
            e = side * r.half_width_m
            walk.append(_quads_along(r.center, max(e, e + side * WALKWAY_M), min(e, e + side * WALKWAY_M), 10, 0.12))
            kerb.append(_quads_along(r.center, e + 0.15, e - 0.15, 10, 0.13))
        if r.kind != "bend" or True:
            yellow.append(_quads_along(r.center, 0.22, 0.08, 10, 0.01))
            yellow.append(_quads_along(r.center, -0.08, -0.22, 10, 0.01))
        for k in range(1, r.n_lanes):
            for side in (-1.0, 1.0):
                white.append(_dashes(geom.offset(r.center, side * k * LANE_WIDTH_M), 0.15, 3.0, 6.0, 0.01))
        # kerb-side lane edge (solid) separates the parking strip
        for side in (-1.0, 1.0):
            e = side * r.n_lanes * LANE_WIDTH_M
            white.append(_quads_along(r.center, e + 0.07, e - 0.07, 10, 0.01))
    for j in town.junctions:
        h = j.half_m
        xs = np.linspace(-h, h, 5)
        cx, cy = j.center
        q = [[[cx + xs[a], cy + xs[b], 0.0], [cx + xs[a + 1], cy + xs[b], 0.0],
              [cx + xs[a + 1], cy + xs[b + 1], 0.0], [cx + xs[a], cy + xs[b + 1], 0.0]]
             for a in range(4) for b in range(4)]
        road.append(np.array(q))
        for ap in j.approaches:
            p0, p1 = ap.stop_line
            u = (p1 - p0) / np.linalg.norm(p1 - p0)
            white.append(_rect(*(0.5 * (p0 + p1)), u[0], u[1], np.linalg.norm(p1 - p0) / 2, 0.25, 0.015)[None])
    for _cw, _lane, seg in town.midblock_stops:
        p0, p1 = seg
        u = (p1 - p0) / np.linalg.norm(p1 - p0)
        white.append(_rect(*(0.5 * (p0 + p1)), u[0], u[1], np.linalg.norm(p1 - p0) / 2, 0.2, 0.015)[None])
    stripes = []
    for c in town.crosswalks:
        a, b = c.a, c.b
        length = np.linalg.norm(b - a)
        u = (b - a) / length
        for t in np.arange(1.5, length - 1.0, 1.0):
            p = a + u * t
            stripes.append(_rect(p[0], p[1], u[0], u[1], 0.25, CROSSWALK_DEPTH_M / 2 - 0.3, 0.02))
    white.append(np.array(stripes) if stripes else np.zeros((0, 4, 3)))
    carpark = [np.concatenate([cp, np.full((4, 1), 0.005)], axis=1)[None] for cp in town.carparks]
    layers = (("road", np.concatenate(road)), ("carpark", np.concatenate(carpark) if carpark else np.zeros((0, 4, 3))),
              ("walkway", np.concatenate(walk)), ("kerb", np.concatenate(kerb)),
              ("white", np.concatenate([w for w in white if len(w)])), ("yellow", np.concatenate(yellow)))
    boxes, cols, lights = [], [], []
    # buildings set back behind the walkways of every non-bend road
    near_road = town.drivable.buffer(1.0)
    for r in town.roads:
        if r.kind == "bend":
            continue
        s = geom.arc_length(r.center)
        hd = geom.headings(r.center)
        for side in (-1.0, 1.0):
            st = 18.0 + rng.uniform(0, 6)
            while st < s[-1] - 22.0:
                length = rng.uniform(12, 26)
                depth = rng.uniform(10, 18)
                i = int(np.searchsorted(s, st + length / 2))
                if i >= len(s):
                    break
                c = geom.offset(r.center[max(i - 1, 0):i + 2], side * (r.half_width_m + WALKWAY_M + 2.0 + depth / 2))
                p = c[min(1, len(c) - 1)]
                if not near_road.contains(_pt(p)) and rng.random() < 0.8:
                    boxes.append((p[0], p[1], 0.0, hd[i], length, depth, rng.uniform(6, 22)))
                    cols.append("building")
                st += length + rng.uniform(3, 10)
    for j in town.junctions:
        for ap in j.approaches:
            if j.control == "stop":
                sx, sy = ap.sign_xy
                yaw = float(np.arctan2(ap.out_dir[1], ap.out_dir[0]))
                boxes.append((sx, sy, 0.0, yaw, 0.08, 0.08, 2.0))
                cols.append("pole")
                boxes.append((sx, sy, 2.0, yaw, 0.05, 0.75, 0.75))
                cols.append("stop_sign")
                continue
            x, y, z = ap.light_xyz
            yaw = float(np.arctan2(ap.out_dir[1], ap.out_dir[0]))
            boxes.append((x, y, 0.0, yaw, 0.18, 0.18, z - 0.6))
            cols.append("pole")
            boxes.append((x, y, z - 0.6, yaw, 0.35, 0.35, 1.1))
            cols.append("head")
            lights.append((j.id, ap.index, len(boxes) - 1))
    return StaticScene(layers=layers, boxes=np.array(boxes), box_colors=tuple(cols), lights=tuple(lights))


def _pt(p):
    return Point(float(p[0]), float(p[1]))


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Clip a camera-frame polygon (M, 3) to z >= near (Sutherland-Hodgman, one plane)."""
    out = []
    m = len(poly)
    for i in range(m):
        a, b = poly[i], poly[(i + 1) % m]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


def clip_near(quads: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_clip_near` of many quads (Q, 4, 3) at once: vertices (Q, 8, 3) and which of them are
    kept (Q, 8); slot 2i holds corner i, slot 2i + 1 the crossing on edge i -> i + 1, so the kept
    slots of a row are the clipped polygon in :func:`_clip_near`'s order, with the same arithmetic."""
    a = quads
    b = np.roll(quads, -1, axis=1)
    ina, inb = a[..., 2] >= near, b[..., 2] >= near
    cross = ina != inb
    den = np.where(cross, b[..., 2] - a[..., 2], 1.0)
    t = (near - a[..., 2]) / den
    hit = a + t[..., None] * (b - a)
    pts = np.stack([a, hit], axis=2).reshape(len(quads), 8, 3)
    keep = np.stack([ina, cross], axis=2).reshape(len(quads), 8)
    return pts, keep


def box_faces(boxes: np.ndarray) -> np.ndarray:
    """Faces (B, 5, 4, 3) of boxes (B, 7) = (cx, cy, z0, yaw, l, w, h): top, front, back, left, right."""
    c = box_corners(boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 5])  # (B, 4, 2)
    z0 = np.broadcast_to(boxes[:, None, 2:3], (len(boxes), 4, 1))
    lo = np.concatenate([c, z0], -1)
    hi = np.concatenate([c, z0 + boxes[:, None, 6:7]], -1)
    fl, fr, rr, rl = range(4)
    return np.stack([hi[:, [0, 1, 2, 3]],
                     np.stack([lo[:, fl], lo[:, fr], hi[:, fr], hi[:, fl]], 1),
                     np.stack([lo[:, rr], lo[:, rl], hi[:, rl], hi[:, rr]], 1),
                     np.stack([lo[:, rl], lo[:, fl], hi[:, fl], hi[:, rl]], 1),
                     np.stack([lo[:, fr], lo[:, rr], hi[:, rr], hi[:, fr]], 1)], 1)


SHADE = np.array([1.15, 0.95, 0.75, 0.85, 0.65])
UV_LIMIT = 4e6
"""Projected coordinates beyond this [px] are dropped (cv2 fixed-point range)."""
CULL_MARGIN_PX = 2.0
"""Ground quads wholly beyond an image side by more than this [px] are not filled (they change no pixel)."""


class Renderer:
    """Renders frames of one town for one camera."""

    def __init__(self, scene: StaticScene, camera: Camera, time_of_day: str = "day", weather: str = "sunny"):
        self.scene, self.cam = scene, camera
        f = {"day": 1.0, "dusk": 0.75, "night": 0.35}[time_of_day]
        if weather == "rain":
            f *= 0.8
        sky = np.array(SKY[time_of_day], float)
        if weather in ("rain", "cloudy"):
            sky = 0.5 * sky + 0.5 * np.array([150.0, 150.0, 150.0]) * f
        self.sky = tuple(int(v) for v in sky)
        self.colors = {k: tuple(int(min(255, c * f)) for c in v) for k, v in COLORS.items()}
        self.light = f
        self.wet = weather == "rain"
        self._cent = [q.mean(1)[:, :2] for _, q in scene.layers]
        # all ground layers in one array, so that a frame culls, transforms and projects them at once
        self._gq = np.concatenate([q for _, q in scene.layers]).reshape(-1, 4, 3)
        self._gcent = np.concatenate(self._cent).reshape(-1, 2)
        self._glayer = np.concatenate([np.full(len(q), k) for k, (_, q) in enumerate(scene.layers)]).astype(int)
        far = [LAYER_FAR_M.get(key, FAR_M) for key, _ in scene.layers]
        self._gfar2 = np.array([far[k] * far[k] for k in self._glayer], float)
        self._gcolor = []
        for key, _ in scene.layers:
            color = self.colors[key]
            if key == "road" and self.wet:
                color = tuple(int(c * 0.8) for c in color)
            self._gcolor.append(color)
        self._buf = None
        self._bg = None
        sb = scene.boxes if len(scene.boxes) else np.zeros((0, 7))
        self._sfaces = box_faces(sb) if len(sb) else np.zeros((0, 5, 4, 3))
        self._scol = np.array([self.colors[k] for k in scene.box_colors], float).reshape(-1, 3)
        self._slight = -np.ones(len(sb), int)
        self._light_keys = []
        for n, (j, a, b) in enumerate(scene.lights):
            self._slight[b] = n
            self._light_keys.append((j, a))

    def _to_cam(self, pts: np.ndarray, ego: tuple) -> np.ndarray:
        x, y, yaw = ego
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = pts[..., 0] - x, pts[..., 1] - y
        body = np.stack([c * dx + s * dy, -s * dx + c * dy, pts[..., 2]], -1)
        # camera optical frame: p_cam = R^T (p_body - t)
        return (body - self.cam.t) @ self.cam.R

    def _project(self, pc: np.ndarray) -> np.ndarray:
        K = self.cam.K
        z = np.maximum(pc[..., 2], 1e-6)
        return np.stack([K[0, 0] * pc[..., 0] / z + K[0, 2], K[1, 1] * pc[..., 1] / z + K[1, 2]], -1)

    def _polys(self, quads_cam: np.ndarray):
        """Pixel polygons (int32, 2 fractional bits) of camera-frame quads (K, 4, 3), near-clipped.

        The quads wholly in front come first, then the clipped ones, each group in input order.
        """
        z = quads_cam[..., 2]
        front = z >= NEAR_M
        full = front.all(1)
        part = front.any(1) & ~full
        out = []
        if full.any():
            uv = self._project(quads_cam[full])
            ok = (np.abs(uv) < UV_LIMIT).all((1, 2)) & self._overlaps_image(uv)
            out.extend(list(np.round(uv[ok] * 4).astype(np.int32)))
        if part.any():
            out.extend(self._clipped_polys(*clip_near(quads_cam[part], NEAR_M)))
        return out

    def _overlaps_image(self, uv: np.ndarray) -> np.ndarray:
        """(K,) False for the polygons (K, M, 2) [px] wholly beyond one image side by more than
        :data:`CULL_MARGIN_PX`: they change no pixel, so they are dropped before filling.

        cv2.fillPoly fills between pairs of edge crossings along each row (all polygons of a call
        together, even-odd); a closed polygon crosses a row an even number of times, so one whose
        crossings all lie left of the image leaves the parity of every pixel unchanged, and one
        above, below or right of the image crosses no pixel's row or lies right of every pixel.
        """
        m = CULL_MARGIN_PX
        u, v = uv[..., 0], uv[..., 1]
        out = (u < -m).all(1) | (u > self.cam.width + m).all(1) | (v < -m).all(1) | (v > self.cam.height + m).all(1)
        return ~out

    def _clipped_use(self, pts: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which clipped quads give a polygon (3+ vertices, all within the cv2 range), and the projections."""
        uv = self._project(pts)
        inside = np.where(keep, (np.abs(uv) < UV_LIMIT).all(-1), True).all(1)
        return (keep.sum(1) >= 3) & inside, uv

    def _clipped_index(self, pts: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """Indices of the clipped quads that :meth:`_clipped_polys` returns a polygon for."""
        return np.flatnonzero(self._clipped_use(pts, keep)[0])

    def _clipped_polys(self, pts: np.ndarray, keep: np.ndarray) -> list:
        """Pixel polygons of near-clipped quads (:func:`clip_near`'s vertices and kept slots), projected,
        those of 3+ vertices that stay in the cv2 range, in input order."""
        use, uv = self._clipped_use(pts, keep)
        if not use.any():
            return []
        pix = np.round(uv[use][keep[use]] * 4).astype(np.int32)
        return np.split(pix, np.cumsum(keep[use].sum(1))[:-1])

    def frame_buffer(self) -> np.ndarray:
        """A (H, W, 3) buffer owned by the renderer; pass it as ``out`` to skip a fresh allocation per frame."""
        if self._buf is None:
            self._buf = np.empty((self.cam.height, self.cam.width, 3), np.uint8)
        return self._buf

    def background(self) -> np.ndarray:
        """Sky and ground of every frame (H, W, 3), drawn once: a level camera over flat ground sees
        the ground plane below the principal row."""
        if self._bg is None:
            W, H = self.cam.width, self.cam.height
            bg = np.empty((H, W, 3), np.uint8)
            horizon = int(np.ceil(self.cam.K[1, 2]))
            cv2.rectangle(bg, (0, 0), (W - 1, horizon - 1), self.sky, -1)
            cv2.rectangle(bg, (0, horizon), (W - 1, H - 1), self.colors["ground"], -1)
            self._bg = bg
        return self._bg

    def render(self, ego: tuple, agents: np.ndarray, agent_kinds: list, signals: dict,
               agent_colors: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """BGR image (H, W, 3) uint8.

        ego: (x, y, yaw) of the rear axle in the map frame; agents: (N, 7) boxes
        (cx, cy, z0, yaw, length, width, height); signals: {(junction, approach): colour code};
        agent_colors: optional (N, 3) BGR body colours; out: buffer to draw into (overwritten).
        """
        W, H = self.cam.width, self.cam.height
        img = np.empty((H, W, 3), np.uint8) if out is None else out
        np.copyto(img, self.background())
        x, y, yaw = ego
        exy = np.array([x, y])
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        self._ground(img, ego, exy, fwd)
        # boxes: static (buildings, signals) and agents together, far to near
        faces, cols, lights = [self._sfaces], [self._scol], [self._slight]
        if len(agents):
            rel = agents[:, :2] - exy
            keep = (rel @ fwd > -10.0) & (np.einsum("ij,ij->i", rel, rel) < FAR_M ** 2)
            kinds = np.array(agent_kinds, dtype=object)[keep]
            base = np.array([COLORS.get(k, (128, 128, 128)) for k in kinds], float).reshape(-1, 3)
            if agent_colors is not None:
                veh = np.isin(kinds, ("car", "truck", "bus"))
                base[veh] = np.asarray(agent_colors, float)[keep][veh]
            pb, pc = _agent_parts(agents[keep], kinds, base)
            if len(pb):
                faces.append(box_faces(pb))
                cols.append(pc * self.light)
                lights.append(-np.ones(len(pb), int))
        F = np.concatenate(faces)
        C = np.concatenate(cols)
        LI = np.concatenate(lights)
        if not len(F):
            return img
        rel = F[:, 0, 0, :2] - exy
        near = (rel @ fwd > -15.0) & (np.einsum("ij,ij->i", rel, rel) < FAR_M ** 2)
        F, C, LI = F[near], C[near], LI[near]
        fc = self._to_cam(F, ego)
        fcent = fc.mean(2)
        centre = fcent.mean(1)
        visible = np.einsum("bfk,bfk->bf", fcent - centre[:, None], fcent) < 0
        front = (fc[..., 2] >= NEAR_M)
        visible &= front.any(-1)
        full = front.all(-1)
        uvf = self._project(fc)
        # cull boxes entirely outside the image (only meaningful when all vertices are in front)
        allfront = full.all(-1)
        umin, umax = uvf[..., 0].min((1, 2)), uvf[..., 0].max((1, 2))
        vmin, vmax = uvf[..., 1].min((1, 2)), uvf[..., 1].max((1, 2))
        onscreen = ~allfront | ((umax > 0) & (umin < W) & (vmax > 0) & (vmin < H))
        visible &= onscreen[:, None]
        uv = np.round(uvf * 4)
        ok = (np.abs(uv) < UV_LIMIT * 4).all((-1, -2))
        uv = uv.astype(np.int64).astype(np.int32)
        shaded = np.minimum(C[:, None, :] * SHADE[None, :, None], 255).astype(int).tolist()
        order = np.argsort(-np.einsum("bk,bk->b", centre, centre))
        order = order[visible[order].any(1)]
        # faces that cross the near plane, clipped all at once (same polygons as one by one)
        cut = visible & ~full
        clipped = {}
        if cut.any():
            bi, fi = np.nonzero(cut)
            pts, kept = clip_near(fc[bi, fi], NEAR_M)
            for k, poly in zip(self._clipped_index(pts, kept), self._clipped_polys(pts, kept)):
                clipped[(int(bi[k]), int(fi[k]))] = poly
        draw = visible & (~full | ok)
        lamp = (LI >= 0) & visible[:, 1]
        lamps = self._lamp_polys(F[lamp], ego) if lamp.any() else []
        lamp_of = dict(zip(np.flatnonzero(lamp).tolist(), lamps))
        fill = cv2.fillPoly
        for b in order.tolist():
            row = shaded[b]
            for f in np.flatnonzero(draw[b]).tolist():
                if full[b, f]:
                    fill(img, [uv[b, f]], row[f], cv2.LINE_8, 2)
                else:
                    poly = clipped.get((b, f))
                    if poly is not None:
                        fill(img, [poly], row[f], cv2.LINE_8, 2)
            if lamp[b] and centre[b] @ centre[b] < 90.0 ** 2:
                state = signals.get(self._light_keys[LI[b]], -1)
                for code, poly in zip((0, 1, 2), lamp_of[b]):
                    if poly is not None:
                        col = LAMP[code] if state == code else tuple(int(c * 0.22) for c in LAMP[code])
                        fill(img, [poly], col, cv2.LINE_8, 2)
        return img

    def _ground(self, img: np.ndarray, ego: tuple, exy: np.ndarray, fwd: np.ndarray) -> None:
        """Paint the ground layers in layer order, each with one fill of its quads near and ahead
        of the ego (those wholly in front, then the near-clipped ones, each in input order)."""
        rel = self._gcent - exy
        keep = (rel @ fwd > -8.0) & (np.einsum("ij,ij->i", rel, rel) < self._gfar2)
        if not keep.any():
            return
        layer = self._glayer[keep]
        qc = self._to_cam(self._gq[keep], ego)
        front = qc[..., 2] >= NEAR_M
        full = front.all(1)
        part = front.any(1) & ~full
        n = len(self._gcolor)
        whole = [[] for _ in range(n)]
        if full.any():
            uv = self._project(qc[full])
            ok = (np.abs(uv) < UV_LIMIT).all((1, 2)) & self._overlaps_image(uv)
            pix = np.round(uv[ok] * 4).astype(np.int32)
            bounds = np.searchsorted(layer[full][ok], np.arange(n + 1))
            whole = [list(pix[bounds[k]:bounds[k + 1]]) for k in range(n)]
        cut = [[] for _ in range(n)]
        if part.any():
            pts, kept = clip_near(qc[part], NEAR_M)
            use = self._clipped_use(pts, kept)[0]
            for k, poly in zip(layer[part][use].tolist(), self._clipped_polys(pts, kept)):
                cut[k].append(poly)
        for k in range(n):
            polys = whole[k] + cut[k]
            if polys:
                cv2.fillPoly(img, polys, self._gcolor[k], cv2.LINE_8, 2)

    def _lamp_polys(self, heads: np.ndarray, ego: tuple) -> list:
        """Pixel polygons (or None) of the three lamps of each signal head (L, 5, 4, 3), as
        :meth:`_draw_lamps` places them, for all heads of a frame at once."""
        front = heads[:, 1]
        mid = front.mean(1)
        half_ax = (front[:, 1] - front[:, 0]) / 2 * 0.6
        out = front.mean(1) - heads[:, 2].mean(1)
        out[:, 2] = 0.0
        out = out / np.array([max(np.linalg.norm(o), 1e-9) for o in out])[:, None] * 0.02
        z0, z1 = front[..., 2].min(1), front[..., 2].max(1)
        quads = np.empty((len(heads), 3, 4, 3))
        for k in range(3):
            zc = z1 - (z1 - z0) * (0.2 + 0.3 * k)
            quads[:, k] = np.stack([mid - half_ax, mid + half_ax, mid + half_ax, mid - half_ax], 1) + out[:, None]
            quads[:, k, :, 2] = np.stack([zc - 0.12, zc - 0.12, zc + 0.12, zc + 0.12], 1)
        polys = self._poly_each(self._to_cam(quads, ego).reshape(-1, 4, 3))
        return [polys[3 * h:3 * h + 3] for h in range(len(heads))]

    def _poly_each(self, quads_cam: np.ndarray) -> list:
        """:meth:`_polys` of each camera-frame quad (K, 4, 3) on its own: a pixel polygon, or None."""
        front = quads_cam[..., 2] >= NEAR_M
        full = front.all(1)
        part = front.any(1) & ~full
        out = [None] * len(quads_cam)
        if full.any():
            uv = self._project(quads_cam[full])
            ok = (np.abs(uv) < UV_LIMIT).all((1, 2)) & self._overlaps_image(uv)
            pix = np.round(uv * 4)
            for k, good, q in zip(np.flatnonzero(full).tolist(), ok.tolist(), pix):
                if good:
                    out[k] = q.astype(np.int32)
        if part.any():
            pts, kept = clip_near(quads_cam[part], NEAR_M)
            idx = np.flatnonzero(part)[self._clipped_use(pts, kept)[0]]
            for k, poly in zip(idx.tolist(), self._clipped_polys(pts, kept)):
                out[k] = poly
        return out

    def _draw_lamps(self, img, faces, state, ego) -> None:
        """Three lamps on the head's front face (index 1), the active one lit."""
        front = faces[1]
        mid = front.mean(0)
        half_ax = (front[1] - front[0]) / 2 * 0.6
        out = (front.mean(0) - faces[2].mean(0))
        out[2] = 0.0
        out = out / max(np.linalg.norm(out), 1e-9) * 0.02
        z0, z1 = front[:, 2].min(), front[:, 2].max()
        quads = []
        for k in range(3):
            zc = z1 - (z1 - z0) * (0.2 + 0.3 * k)
            q = np.array([mid - half_ax, mid + half_ax, mid + half_ax, mid - half_ax]) + out
            q[:, 2] = [zc - 0.12, zc - 0.12, zc + 0.12, zc + 0.12]
            quads.append(q)
        qc = self._to_cam(np.array(quads), ego)
        for k, code in enumerate((0, 1, 2)):
            polys = self._polys(qc[k:k + 1])
            if polys:
                col = LAMP[code] if state == code else tuple(int(c * 0.22) for c in LAMP[code])
                cv2.fillPoly(img, polys, col, cv2.LINE_8, 2)


def _agent_parts(b: np.ndarray, kinds: np.ndarray, base: np.ndarray):
    """Render boxes (M, 7) and colours (M, 3) of agents: cars get body, cabin and wheels, pedestrians a head."""
    if not len(b):
        return np.zeros((0, 7)), np.zeros((0, 3))
    cx, cy, z0, yaw, l, w, h = b.T
    car = np.asarray(kinds == "car")
    ped = np.asarray(kinds == "pedestrian")
    other = ~car & ~ped
    parts, cols = [], []
    if car.any():
        c = b[car]
        cl, cw, ch, cyaw = c[:, 4], c[:, 5], c[:, 6], c[:, 3]
        body = np.stack([c[:, 0], c[:, 1], c[:, 2] + 0.25, cyaw, cl, cw, ch * 0.45], 1)
        cabin = np.stack([c[:, 0] - 0.1 * cl * np.cos(cyaw), c[:, 1] - 0.1 * cl * np.sin(cyaw),
                          c[:, 2] + 0.25 + ch * 0.45, cyaw, cl * 0.5, cw * 0.9, ch * 0.55 - 0.25], 1)
        wheels = np.stack([c[:, 0], c[:, 1], c[:, 2], cyaw, cl * 0.8, cw * 0.85, np.full(len(c), 0.3)], 1)
        parts += [body, cabin, wheels]
        cols += [base[car], np.tile(COLORS["glass"], (len(c), 1)), np.tile(COLORS["tyre"], (len(c), 1))]
    if ped.any():
        p = b[ped]
        parts += [np.stack([p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4] * 0.6, p[:, 5], p[:, 6] * 0.85], 1),
                  np.stack([p[:, 0], p[:, 1], p[:, 2] + p[:, 6] * 0.85, p[:, 3], np.full(len(p), 0.22),
                            np.full(len(p), 0.22), p[:, 6] * 0.15], 1)]
        cols += [base[ped], np.tile(COLORS["skin"], (len(p), 1))]
    if other.any():
        parts.append(b[other])
        cols.append(base[other])
    return np.concatenate(parts), np.concatenate(cols).astype(float)
