"""Separating-axis overlap and raster lookups against shapely."""

from __future__ import annotations

import numpy as np
import shapely

from mdnex.geometry.boxes import box_corners, front_edge_box, obb_overlap
from mdnex.metrics.maps import compatible_mask, sector_of


def _shapely_overlap(a, b):
    pa = shapely.polygons(box_corners(*a.T))
    pb = shapely.polygons(box_corners(*b.T))
    return shapely.intersects(pa, pb), shapely.distance(pa, pb), shapely.intersection(pa, pb)


def test_random_pairs_agree_with_shapely():
    rng = np.random.default_rng(1)
    n = 20000
    a = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(0.5, 6, n), rng.uniform(0.3, 2.5, n)])
    b = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(0.5, 6, n), rng.uniform(0.3, 2.5, n)])
    ours = obb_overlap(*a.T, *b.T)
    ref, dist, inter = _shapely_overlap(a, b)
    # float32 may only disagree where the boxes nearly touch
    unclear = (dist < 1e-4) & (shapely.area(inter) < 1e-4)
    assert np.array_equal(ours[~unclear], ref[~unclear])
    assert 0.15 < ours.mean() < 0.85  # both outcomes are well represented


def test_touching_boxes_overlap_and_a_gap_separates():
    # closed intervals: a shared edge counts as contact
    assert obb_overlap(0, 0, 0, 4, 2, 4, 0, 0, 4, 2)
    assert not obb_overlap(0, 0, 0, 4, 2, 4.01, 0, 0, 4, 2)
    # rotated: a diamond whose corner is 0.05 m short of the box face
    half_diag = np.sqrt(2) / 2
    assert not obb_overlap(0, 0, 0, 2, 2, 1 + half_diag + 0.05, 0, np.pi / 4, 1, 1)
    assert obb_overlap(0, 0, 0, 2, 2, 1 + half_diag - 0.05, 0, np.pi / 4, 1, 1)


def test_broadcasts_over_episodes_and_agents():
    ego = np.zeros((3, 1))
    agents_x = np.array([[1.0, 10.0], [2.4, 2.6], [-4.0, 0.0]])
    ov = obb_overlap(ego, ego, ego, 4.0, 2.0, agents_x, 0.0, 0.0, 1.0, 1.0)
    assert ov.tolist() == [[True, False], [True, False], [False, True]]


def test_front_edge_box_is_the_front_face():
    fx, fy, fyaw, fl, fw = front_edge_box(0.0, 0.0, np.pi / 2, 4.0, 2.0)
    assert np.allclose([fx, fy, fl, fw], [0.0, 2.0, 0.0, 2.0], atol=1e-12)
    assert obb_overlap(fx, fy, fyaw, fl, fw, 0.0, 2.4, 0.0, 1.0, 1.0)    # box touching the front face
    assert not obb_overlap(fx, fy, fyaw, fl, fw, 0.0, -1.5, 0.0, 1.0, 1.0)  # box at the rear


def test_heading_sectors_and_compatibility():
    assert sector_of(np.array([-np.pi, -1e-9, 0.0, np.pi - 1e-9]), 16).tolist() == [0, 7, 8, 15]
    east = int(compatible_mask(np.array([0.0]), 16, np.pi / 2)[0])
    ok = [(east >> k) & 1 for k in range(16)]
    # sectors whose headings lie within 90 deg of east are allowed; the opposite ones are not
    assert ok[8] and ok[7] and ok[4] and ok[11]
    assert not ok[0] and not ok[15] and not ok[2] and not ok[13]
