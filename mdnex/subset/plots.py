"""Small, deterministic bar charts and histograms drawn with OpenCV (PNG bytes)."""

from __future__ import annotations

import cv2
import numpy as np

W_PX, H_PX = 720, 420
_M_LEFT, _M_RIGHT, _M_TOP, _M_BOTTOM = 70, 20, 40, 70
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_PALETTE = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140))
"""BGR colours, one per series."""


def _canvas(title: str) -> np.ndarray:
    img = np.full((H_PX, W_PX, 3), 255, np.uint8)
    cv2.putText(img, title[:70], (_M_LEFT, 26), _FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _count_max(v: float) -> float:
    """Axis top for counts: 4 whole-number grid steps of 1, 2, 2.5 or 5 x 10^k."""
    need = max(v, 1.0) / 4
    e = 10 ** np.floor(np.log10(need))
    step = next(m * e for m in (1, 2, 2.5, 5, 10) if m * e >= need)
    return float(4 * max(1.0, np.ceil(step)))


def _nice_max(v: float) -> float:
    if v <= 0:
        return 1.0
    e = 10 ** np.floor(np.log10(v))
    for m in (1, 2, 2.5, 5, 10):
        if m * e >= v:
            return float(m * e)
    return float(10 * e)


def _axes(img: np.ndarray, y_max: float, y_label: str) -> None:
    x0, y0, x1, y1 = _M_LEFT, H_PX - _M_BOTTOM, W_PX - _M_RIGHT, _M_TOP
    cv2.line(img, (x0, y0), (x1, y0), (0, 0, 0), 1)
    cv2.line(img, (x0, y0), (x0, y1), (0, 0, 0), 1)
    for k in range(5):
        v = y_max * k / 4
        y = int(round(y0 - (y0 - y1) * k / 4))
        cv2.line(img, (x0 - 4, y), (x0, y), (0, 0, 0), 1)
        if k:
            cv2.line(img, (x0 + 1, y), (x1, y), (225, 225, 225), 1)
        text = f"{v:g}" if v < 1e4 else f"{v:.2g}"
        cv2.putText(img, text, (4, y + 4), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, y_label[:20], (4, _M_TOP - 8), _FONT, 0.4, (60, 60, 60), 1, cv2.LINE_AA)


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def bar_chart(title: str, labels: list[str], series: dict[str, list[float]], y_label: str = "episodes") -> bytes:
    """Grouped bars: one group per label, one bar per series. Returns PNG bytes."""
    img = _canvas(title)
    vals = np.array([series[k] for k in series], dtype=float).reshape(len(series), len(labels))
    # headroom above the tallest bar keeps the legend clear of it
    y_max = _count_max(1.25 * float(vals.max()) if vals.size else 1.0)
    _axes(img, y_max, y_label)
    x0, y0, x1, y1 = _M_LEFT, H_PX - _M_BOTTOM, W_PX - _M_RIGHT, _M_TOP
    n_g, n_s = max(len(labels), 1), max(len(series), 1)
    gw = (x1 - x0) / n_g
    bw = max(2.0, 0.8 * gw / n_s)
    for g, lab in enumerate(labels):
        for s in range(len(series)):
            v = vals[s, g]
            bx = x0 + g * gw + 0.1 * gw + s * bw
            by = y0 - (y0 - y1) * v / y_max
            cv2.rectangle(img, (int(bx), int(by)), (int(bx + bw - 1), y0 - 1), _PALETTE[s % len(_PALETTE)], -1)
            cv2.putText(img, f"{v:g}", (int(bx), int(by) - 3), _FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, lab[:14], (int(x0 + g * gw + 0.1 * gw), y0 + 16), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    _legend(img, list(series))
    return _png(img)


def histogram(title: str, values: dict[str, np.ndarray], x_label: str, bins: int = 20) -> bytes:
    """Overlaid step histograms, one per series, on shared bins. Returns PNG bytes."""
    img = _canvas(title)
    finite = {k: np.asarray(v, float)[np.isfinite(np.asarray(v, float))] for k, v in values.items()}
    allv = np.concatenate([v for v in finite.values()] or [np.zeros(0)])
    lo, hi = (float(allv.min()), float(allv.max())) if allv.size else (0.0, 1.0)
    if hi <= lo:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, bins + 1)
    counts = {k: np.histogram(v, edges)[0] for k, v in finite.items()}
    y_max = _count_max(1.25 * float(max((c.max() for c in counts.values()), default=1)))
    _axes(img, y_max, "episodes")
    x0, y0, x1, y1 = _M_LEFT, H_PX - _M_BOTTOM, W_PX - _M_RIGHT, _M_TOP
    bw = (x1 - x0) / bins
    for s, (_name, c) in enumerate(counts.items()):
        col = _PALETTE[s % len(_PALETTE)]
        pts = []
        for b, v in enumerate(c):
            y = int(round(y0 - (y0 - y1) * v / y_max))
            pts += [(int(x0 + b * bw), y), (int(x0 + (b + 1) * bw), y)]
        poly = np.array([(x0, y0)] + pts + [(x1, y0)], np.int32)
        cv2.polylines(img, [poly], False, col, 2, cv2.LINE_AA)
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        x = int(x0 + (x1 - x0) * k / 4)
        cv2.line(img, (x, y0), (x, y0 + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{v:.3g}", (x - 12, y0 + 18), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, x_label[:40], (x0 + (x1 - x0) // 2 - 60, H_PX - 30), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    _legend(img, [f"{k} (n={len(v)})" for k, v in finite.items()])
    return _png(img)


def _legend(img: np.ndarray, names: list[str]) -> None:
    x, y = W_PX - _M_RIGHT - 200, _M_TOP + 10
    for s, name in enumerate(names):
        col = _PALETTE[s % len(_PALETTE)]
        cv2.rectangle(img, (x, y + 18 * s - 9), (x + 12, y + 18 * s + 1), col, -1)
        cv2.putText(img, name[:26], (x + 18, y + 18 * s), _FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
