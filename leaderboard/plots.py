"""Static charts for the report, drawn with OpenCV (BGR uint8 images, written as PNG).

Bar charts with 95% CI whiskers, grouped bars, and BEV/trajectory overlays for the
failure browser. Values are plotted on a fixed [0, ymax] axis so charts compare.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mdnex.constants import BEV_LAYERS
from mdnex.errors import MdnexError
from mdnex.io.atomic import write_bytes_atomic

FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE = (255, 255, 255)
INK = (40, 40, 40)
GRID = (220, 220, 220)
PALETTE = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
           (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23))
"""Tab10 colours in BGR."""
REPORTED_COLOR = (150, 150, 150)


def write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise MdnexError(path, "PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes(), fsync=False)


def _text(img, s, org, scale=0.45, color=INK, thick=1) -> None:
    cv2.putText(img, s, (int(org[0]), int(org[1])), FONT, scale, color, thick, cv2.LINE_AA)


def _text_w(s, scale=0.45, thick=1) -> int:
    return cv2.getTextSize(s, FONT, scale, thick)[0][0]


def _vertical_label(img, s, x_center, y_top, scale=0.42) -> None:
    """Text rotated 90 degrees (reading bottom-up) with its top end at y_top."""
    w = _text_w(s, scale) + 4
    patch = np.full((18, w, 3), 255, np.uint8)
    _text(patch, s, (2, 13), scale)
    rot = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    h, pw = rot.shape[:2]
    x0 = int(x_center - pw / 2)
    y1 = min(img.shape[0], y_top + h)
    x0c, x1c = max(0, x0), min(img.shape[1], x0 + pw)
    if x1c > x0c and y1 > y_top:
        img[y_top:y1, x0c:x1c] = np.minimum(img[y_top:y1, x0c:x1c], rot[: y1 - y_top, x0c - x0: x1c - x0])


def _axes(h, w, title, ymax, ylabel, margin):
    img = np.full((h, w, 3), 255, np.uint8)
    l, t, r, b = margin
    _text(img, title, (l, 22), 0.6, INK, 1)
    for k in range(6):
        v = ymax * k / 5
        y = int(b - (b - t) * k / 5)
        cv2.line(img, (l, y), (r, y), GRID, 1)
        _text(img, f"{v:.2f}" if ymax <= 1.0 else f"{v:.0f}", (4, y + 4), 0.38)
    cv2.line(img, (l, t), (l, b), INK, 1)
    cv2.line(img, (l, b), (r, b), INK, 1)
    _text(img, ylabel, (4, t - 8), 0.38)
    return img


def bar_chart(labels: list[str], values: list[float | None], ci95: list[tuple[float, float] | None],
              title: str, ylabel: str = "", ymax: float = 1.0, reported: dict[str, float] | None = None,
              size: tuple[int, int] = (420, 640)) -> np.ndarray:
    """Bars with CI whiskers per model; ``reported`` values are grey hatched bars labelled (rep.)."""
    rep = list((reported or {}).items())
    names = list(labels) + [f"{k} (rep.)" for k, _ in rep]
    vals = list(values) + [v for _, v in rep]
    cis = list(ci95) + [None] * len(rep)
    h, w = size
    margin = (48, 40, w - 12, h - 150)
    img = _axes(h, w, title, ymax, ylabel, margin)
    l, t, r, b = margin
    n = max(1, len(names))
    slot = (r - l) / n
    bw = max(4, int(slot * 0.6))
    for i, (name, v, ci) in enumerate(zip(names, vals, cis)):
        xc = l + slot * (i + 0.5)
        is_rep = i >= len(labels)
        color = REPORTED_COLOR if is_rep else PALETTE[i % len(PALETTE)]
        if v is not None and np.isfinite(v):
            y = int(b - (b - t) * min(max(v, 0.0), ymax) / ymax)
            x0, x1 = int(xc - bw / 2), int(xc + bw / 2)
            cv2.rectangle(img, (x0, y), (x1, b), color, -1)
            if is_rep and b - y > 1:  # hatching marks published, not measured, numbers
                roi = img[y:b, x0:x1].copy()
                hh = b - y
                for k in range(-hh, x1 - x0, 6):
                    cv2.line(roi, (k, hh), (k + hh, 0), WHITE, 1)
                img[y:b, x0:x1] = roi
            y_top = y
            if ci is not None:
                y_top = min(y, int(b - (b - t) * min(max(ci[1], 0), ymax) / ymax))
            _text(img, f"{v:.3f}", (xc - bw / 2, max(t + 8, y_top - 6)), 0.38)
            if ci is not None:
                y_lo = int(b - (b - t) * min(max(ci[0], 0), ymax) / ymax)
                y_hi = int(b - (b - t) * min(max(ci[1], 0), ymax) / ymax)
                cv2.line(img, (int(xc), y_lo), (int(xc), y_hi), INK, 2)
                cv2.line(img, (int(xc - 6), y_lo), (int(xc + 6), y_lo), INK, 2)
                cv2.line(img, (int(xc - 6), y_hi), (int(xc + 6), y_hi), INK, 2)
        _vertical_label(img, name[:28], xc, b + 6)
    return img


def grouped_bars(categories: list[str], series: dict[str, list[float | None]], title: str,
                 ymax: float | None = None, size: tuple[int, int] = (420, 760)) -> np.ndarray:
    """One group per category, one bar per series (model), with a legend."""
    allv = [v for vs in series.values() for v in vs if v is not None and np.isfinite(v)]
    if ymax is None:
        ymax = max(0.05, float(np.max(allv)) * 1.15) if allv else 1.0
    h, w = size
    margin = (48, 40, w - 170, h - 130)
    img = _axes(h, w, title, ymax, "", margin)
    l, t, r, b = margin
    nc, ns = max(1, len(categories)), max(1, len(series))
    slot = (r - l) / nc
    bw = max(2, int(slot * 0.8 / ns))
    for ci_, cat in enumerate(categories):
        x_start = l + slot * ci_ + slot * 0.1
        for si, vals in enumerate(series.values()):
            v = vals[ci_]
            if v is None or not np.isfinite(v):
                continue
            y = int(b - (b - t) * min(max(v, 0.0), ymax) / ymax)
            x0 = int(x_start + si * bw)
            cv2.rectangle(img, (x0, y), (x0 + bw - 1, b), PALETTE[si % len(PALETTE)], -1)
        _vertical_label(img, cat[:24], l + slot * (ci_ + 0.5), b + 6)
    for si, name in enumerate(series):  # legend
        y = t + 16 * si
        cv2.rectangle(img, (r + 12, y), (r + 24, y + 10), PALETTE[si % len(PALETTE)], -1)
        _text(img, name[:20], (r + 30, y + 10), 0.4)
    return img


# --- failure browser drawings --------------------------------------------------------------

LAYER_COLORS = {  # BGR, painted in this order (later on top)
    "drivable_area": (205, 205, 205), "lane_surface": (190, 190, 190), "walkway": (170, 200, 170),
    "crosswalk": (235, 235, 235), "lane_divider": (255, 255, 255), "lane_centerline": (160, 160, 210),
    "road_edge": (60, 60, 60), "stop_line": (0, 0, 200), "stop_sign": (0, 0, 255),
    "signal_red": (0, 0, 255), "signal_yellow": (0, 220, 255), "signal_green": (0, 200, 0),
    "route": (230, 160, 40),
}


def colorize_bev(bev: np.ndarray, ego_marker: bool = True) -> np.ndarray:
    """(C, H, W) {0,1} heading-up crop in ``BEV_LAYERS`` order -> (H, W, 3) BGR picture,
    with the ego (rear axle at the centre, heading up) as a red triangle."""
    c, h, w = bev.shape
    img = np.full((h, w, 3), 250, np.uint8)
    for name in LAYER_COLORS:
        if name in BEV_LAYERS and BEV_LAYERS.index(name) < c:
            img[bev[BEV_LAYERS.index(name)] > 0] = LAYER_COLORS[name]
    if ego_marker:
        cx, cy, r = w / 2, h / 2, max(4, h // 32)
        tri = np.array([[cx, cy - 2 * r], [cx - r, cy + r], [cx + r, cy + r]], np.int32)
        cv2.fillPoly(img, [tri], (0, 0, 230), cv2.LINE_AA)
    return img


_MAP_STYLE = {  # layer -> (BGR, filled polygon?, line thickness)
    "drivable_area": ((215, 215, 215), True, 1), "lane_polygon": ((200, 200, 200), True, 1),
    "carpark_area": ((225, 225, 225), True, 1), "walkway": ((185, 215, 185), True, 1),
    "crosswalk": ((240, 240, 240), True, 1), "lane_divider": ((255, 255, 255), False, 1),
    "road_divider": ((0, 200, 230), False, 1), "road_edge": ((70, 70, 70), False, 2),
    "lane_centerline": ((175, 175, 215), False, 1), "lane_connector": ((175, 175, 215), False, 1),
    "stop_line": ((0, 0, 200), False, 2),
}


class _View:
    """Episode-local metres -> pixel, north up, fixed scale fitting ``bounds``."""

    def __init__(self, bounds, size_px: int, pad_m: float = 8.0):
        x0, y0, x1, y1 = bounds
        self.x0, self.y1 = x0 - pad_m, y1 + pad_m
        span = max(x1 - x0, y1 - y0) + 2 * pad_m
        self.s = (size_px - 1) / max(span, 1.0)
        self.size = size_px

    def px(self, x, y) -> np.ndarray:
        x, y = np.asarray(x, float), np.asarray(y, float)
        return np.stack([(x - self.x0) * self.s, (self.y1 - y) * self.s], axis=-1)


def _draw_geom(img, view, geom, color, filled, thick) -> None:
    import shapely

    if geom is None or geom.is_empty:
        return
    gt = geom.geom_type
    if gt.startswith("Multi") or gt == "GeometryCollection":
        for g in shapely.get_parts(geom):
            _draw_geom(img, view, g, color, filled, thick)
        return
    if gt == "Polygon":
        pts = np.round(view.px(*np.asarray(geom.exterior.coords)[:, :2].T) * 8).astype(np.int32)
        if filled:
            cv2.fillPoly(img, [pts], color, cv2.LINE_AA, shift=3)
        else:
            cv2.polylines(img, [pts], True, color, thick, cv2.LINE_AA, shift=3)
    elif gt in ("LineString", "LinearRing"):
        pts = np.round(view.px(*np.asarray(geom.coords)[:, :2].T) * 8).astype(np.int32)
        cv2.polylines(img, [pts], False, color, thick, cv2.LINE_AA, shift=3)
    elif gt == "Point":
        p = view.px(geom.x, geom.y)
        cv2.circle(img, (int(p[0]), int(p[1])), 3, color, -1, cv2.LINE_AA)


def trajectory_figure(map_df, expert_xy: np.ndarray, model_xy: np.ndarray,
                      marks: list[tuple[float, float, str]], size_px: int = 560,
                      title: str = "", ego_box: np.ndarray | None = None,
                      agent_boxes: list[tuple[np.ndarray, bool]] = ()) -> np.ndarray:
    """Model (red) vs expert (green) paths over the vector map; infractions as labelled crosses.

    map_df: map table with a shapely ``geometry`` column (episode-local metres) or None.
    expert_xy, model_xy: (N, 2) episode-local [m]; ego_box: (4, 2) box at the infraction;
    agent_boxes: logged agents at that moment as ((4, 2) corners, is_involved) pairs.
    """
    pts = [a for a in (expert_xy, model_xy) if a is not None and len(a)]
    allp = np.concatenate(pts) if pts else np.zeros((1, 2))
    allp = allp[np.isfinite(allp).all(axis=1)]
    if not len(allp):
        allp = np.zeros((1, 2))
    bounds = (allp[:, 0].min(), allp[:, 1].min(), allp[:, 0].max(), allp[:, 1].max())
    view = _View(bounds, size_px)
    img = np.full((size_px, size_px, 3), 245, np.uint8)
    if map_df is not None and len(map_df):
        for layer, (color, filled, thick) in _MAP_STYLE.items():
            for g in map_df.loc[map_df["layer"] == layer, "geometry"]:
                _draw_geom(img, view, g, color, filled, thick)
    for arr, color in ((expert_xy, (60, 170, 60)), (model_xy, (40, 40, 220))):
        if arr is not None and len(arr) > 1:
            p = np.round(view.px(arr[:, 0], arr[:, 1]) * 8).astype(np.int32)
            cv2.polylines(img, [p], False, color, 2, cv2.LINE_AA, shift=3)
            cv2.circle(img, tuple(int(v) for v in p[0] // 8), 4, color, -1)
    for corners, involved in agent_boxes:
        p = np.round(view.px(corners[:, 0], corners[:, 1]) * 8).astype(np.int32)
        cv2.fillPoly(img, [p], (0, 140, 255) if involved else (200, 170, 120), cv2.LINE_AA, shift=3)
        cv2.polylines(img, [p], True, (60, 60, 60), 1, cv2.LINE_AA, shift=3)
    if ego_box is not None and np.isfinite(ego_box).all():
        p = np.round(view.px(ego_box[:, 0], ego_box[:, 1]) * 8).astype(np.int32)
        cv2.polylines(img, [p], True, (0, 0, 160), 2, cv2.LINE_AA, shift=3)
    for x, y, label in marks:
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        p = view.px(x, y).astype(int)
        cv2.drawMarker(img, (int(p[0]), int(p[1])), (0, 0, 255), cv2.MARKER_TILTED_CROSS, 18, 3)
        w = _text_w(label, 0.45)
        tx = p[0] + 10 if p[0] + 10 + w < size_px - 4 else p[0] - 10 - w  # keep the label inside
        ty = p[1] - 8 if p[1] > 40 else p[1] + 20
        _text(img, label, (tx, ty), 0.45, (0, 0, 200), 1)
    # scale bar (10 m) and legend
    bar = int(10 * view.s)
    cv2.line(img, (12, size_px - 14), (12 + bar, size_px - 14), INK, 2)
    _text(img, "10 m", (14, size_px - 20), 0.4)
    _text(img, "expert", (size_px - 120, 40), 0.45, (60, 170, 60))
    _text(img, "model", (size_px - 60, 40), 0.45, (40, 40, 220))
    if title:
        _text(img, title[:60], (10, 20), 0.45)
    return img


def thumbnail(img: np.ndarray, width: int = 320) -> np.ndarray:
    h, w = img.shape[:2]
    return cv2.resize(img, (width, max(1, int(round(h * width / w)))), interpolation=cv2.INTER_AREA)
