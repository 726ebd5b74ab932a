"""Loss-curve PNG drawn with OpenCV (no plotting library needed)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

SERIES = (("total", (40, 40, 40)), ("act", (200, 80, 20)), ("smooth", (40, 160, 40)),
          ("coll", (30, 30, 210)), ("explain", (160, 40, 160)), ("monitor", (20, 160, 200)))
"""History key -> BGR colour."""


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    if len(y) < k or k <= 1:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    out = (c[k:] - c[:-k]) / k
    return np.concatenate([y[:k - 1], out])


def draw_loss_curve(history: list[dict], path: str | Path, width: int = 900, height: int = 520) -> Path:
    """Log-scale loss curves per term vs step, moving average over ~2 % of the run."""
    path = Path(path)
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 150, 30, 50
    pw, ph = width - left - right, height - top - bottom
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (180, 180, 180), 1)
    steps = np.array([h["step"] for h in history], float)
    if len(steps) >= 1:
        k = max(1, len(steps) // 50)
        vals = {name: _smooth(np.array([max(h.get(name, np.nan), 1e-6) for h in history], float), k)
                for name, _ in SERIES}
        allv = np.concatenate([v[np.isfinite(v)] for v in vals.values()])
        lo, hi = np.log10(max(allv.min(), 1e-6)), np.log10(max(allv.max(), 1e-5))
        hi = hi if hi > lo else lo + 1
        s0, s1 = steps.min(), max(steps.max(), steps.min() + 1)

        def to_px(s, v):
            x = left + (s - s0) / (s1 - s0) * pw
            y = top + (hi - np.log10(v)) / (hi - lo) * ph
            return np.stack([x, y], -1).round().astype(np.int32)

        for e in range(int(np.floor(lo)), int(np.ceil(hi)) + 1):
            if lo <= e <= hi:
                y = int(round(top + (hi - e) / (hi - lo) * ph))
                cv2.line(img, (left, y), (left + pw, y), (230, 230, 230), 1)
                cv2.putText(img, f"1e{e}", (10, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (90, 90, 90), 1)
        for i, (name, colour) in enumerate(SERIES):
            v = vals[name]
            ok = np.isfinite(v)
            if ok.sum() >= 2:
                cv2.polylines(img, [to_px(steps[ok], v[ok])], False, colour, 2 if name == "total" else 1, cv2.LINE_AA)
            cv2.putText(img, name, (left + pw + 12, top + 20 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
        cv2.putText(img, f"step {int(s0)}", (left, top + ph + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1)
        cv2.putText(img, f"{int(s1)}", (left + pw - 40, top + ph + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (60, 60, 60), 1)
    cv2.putText(img, "XYZ-Drive training loss (log scale)", (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")
    return path
