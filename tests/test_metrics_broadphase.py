"""The rollout's shortcuts give the exact results of the full computations they replace.

The IDM leader sweep vs the dense (agent, candidate) search, bit for bit on random worlds, and the
contact broad phase vs the separating-axis test of every pair (no timing here; ``python -m bench
metrics`` times them and checks whole rollouts against the code they replace).
"""

from __future__ import annotations

import numpy as np
import pytest

from mdnex.geometry.boxes import obb_overlap
from mdnex.metrics.checker import CULL_MARGIN_M
from mdnex.sim.reactive import ReactiveAgents


def _dense_leaders(ra: ReactiveAgents, rows, t, ego_box, ego_v):
    """The dense (k, A, A + 1) leader search the sweep replaces."""
    prev = ra.boxes[rows, t - 1]
    cand = np.concatenate([prev, ego_box[rows, None].astype(np.float32)], axis=1)
    cand_ok = np.concatenate([ra.valid[rows, t - 1], np.ones((len(rows), 1), bool)], axis=1)
    cand_v = np.concatenate([ra.speed[rows, t - 1], ego_v[rows, None].astype(np.float32)], axis=1)
    c, s = np.cos(prev[..., 2]), np.sin(prev[..., 2])
    dx = cand[:, None, :, 0] - prev[:, :, None, 0]
    dy = cand[:, None, :, 1] - prev[:, :, None, 1]
    lon = c[..., None] * dx + s[..., None] * dy
    lat = -s[..., None] * dx + c[..., None] * dy
    half = 0.5 * (prev[:, :, None, 3] + cand[:, None, :, 3])
    ahead = (lon > 0.0) & (lon < 50.0) & (np.abs(lat) < 1.5 + 0.5 * cand[:, None, :, 4]) & cand_ok[:, None]
    a = np.arange(prev.shape[1])
    ahead[:, a, a] = False
    gap = np.where(ahead, lon - half, np.inf)
    lead = np.argmin(gap, axis=2)
    g = np.take_along_axis(gap, lead[..., None], axis=2)[..., 0]
    return g, np.take_along_axis(cand_v[:, None, :], lead[..., None], axis=2)[..., 0]


@pytest.mark.parametrize("seed", range(3))
def test_leader_sweep_equals_the_dense_search(seed):
    rng = np.random.default_rng(seed)
    b, t, a = 6, 5, 40
    yaw = rng.choice([0.0, np.pi / 2, np.pi, 0.7, -2.2], (b, a)) + rng.normal(0, 0.05, (b, a))
    x0, y0 = rng.uniform(-60, 60, (b, a)), rng.uniform(-20, 20, (b, a))
    x0[:, :5] = x0[:, 5:10] + 7.0 * np.cos(yaw[:, 5:10])                # platoons: exact followers
    y0[:, :5] = y0[:, 5:10] + 7.0 * np.sin(yaw[:, 5:10])
    yaw[:, :5] = yaw[:, 5:10]
    boxes = np.zeros((b, t, a, 5), np.float32)
    for k in range(t):
        boxes[:, k, :, 0] = x0 + k * np.cos(yaw)
        boxes[:, k, :, 1] = y0 + k * np.sin(yaw)
    boxes[..., 2] = yaw[:, None]
    boxes[..., 3] = rng.uniform(3.5, 12.0, (b, 1, a))
    boxes[..., 4] = rng.uniform(1.6, 2.6, (b, 1, a))
    valid = rng.uniform(size=(b, t, a)) > 0.1
    valid[:, 0] = True
    speed = np.full((b, t, a), 10.0, np.float32)
    ra = ReactiveAgents(boxes, speed, valid, rng.uniform(size=(b, a)) > 0.3, 0.1)
    ego_box = np.column_stack([rng.uniform(-60, 60, b), rng.uniform(-20, 20, b), rng.uniform(-3, 3, b),
                               np.full(b, 4.084), np.full(b, 1.73)])
    ego_v = rng.uniform(0, 15, b)
    rows = np.flatnonzero(ra.reactive.any(axis=1))
    for step in range(1, t):
        g, lv = ra._leaders(rows, step, ego_box, ego_v)
        gd, lvd = _dense_leaders(ra, rows, step, ego_box, ego_v)
        r = ra.reactive[rows]
        assert np.isfinite(gd[r]).any()                                 # some agents do have leaders
        assert g[r].tobytes() == gd[r].tobytes() and lv[r].tobytes() == lvd[r].tobytes()


def test_contact_broad_phase_never_culls_an_overlap():
    rng = np.random.default_rng(7)
    n = 200_000
    a = [rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.0, 8, n),
         rng.uniform(0.0, 3, n)]
    b = [rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.1, 8, n),
         rng.uniform(0.1, 3, n)]
    ov = obb_overlap(*a, *b)
    reach = 0.5 * np.hypot(a[3], a[4]) + 0.5 * np.hypot(b[3], b[4]) + CULL_MARGIN_M
    kept = np.hypot(b[0] - a[0], b[1] - a[1]) <= reach
    assert ov.any() and (~kept).any()
    assert not (ov & ~kept).any()
