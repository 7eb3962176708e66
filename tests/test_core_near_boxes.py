"""core.near_boxes: every (point, triangle) pair within the radius of the triangle's
box is found, once, and no other, against brute force over all pairs."""
import numpy as np
import pytest

from core import near_boxes
from core.near_boxes import box_pairs


def brute(points, radii, lows, highs):
    gap = np.maximum(np.maximum(lows[None] - points[:, None], points[:, None] - highs[None]), 0.0)
    return set(zip(*np.nonzero((gap ** 2).sum(axis=2) <= radii[:, None] ** 2)))


@pytest.mark.parametrize("seed,grid", [(0, True), (1, True), (2, True), (0, False)])
def test_pairs_are_exactly_the_brute_force_ones(seed, grid, monkeypatch):
    """Small triangles over a ground of two huge ones (which go to coarser grids),
    points near and on them with radii of several sizes; through the grid, and
    with every pair tested (few pairs)."""
    monkeypatch.setattr(near_boxes, "ALL_PAIRS", 0 if grid else 1 << 30)
    rng = np.random.default_rng(seed)
    small = rng.uniform(-3, 3, (400, 1, 3)) + rng.normal(scale=0.05, size=(400, 3, 3))
    ground = np.array([[[-50, -50, 0], [50, -50, 0], [50, 50, 0]], [[-50, -50, 0], [50, 50, 0], [-50, 50, 0]]])
    tris = np.concatenate([small, ground])
    lows, highs = tris.min(axis=1), tris.max(axis=1)
    points = np.concatenate([rng.uniform(-3.2, 3.2, (300, 3)), tris[rng.integers(0, 400, 200), 0]])
    points[:50, 2] = rng.uniform(-0.01, 0.01, 50)            # near the ground
    radii = rng.choice([0.0, 1e-3, 0.02, 0.2], size=len(points))
    rows, t = box_pairs(points, radii, lows, highs)
    got = list(zip(rows.tolist(), t.tolist()))
    assert len(got) == len(set(got))                          # each pair once
    want = brute(points, radii, lows, highs)
    assert set(got) == want
    assert len(want) > len(points) // 2                       # the test has pairs to find
    assert (rows < len(points)).all() and (t < len(tris)).all()


def test_blocks_and_empty_inputs():
    """More points than a block; no points or no triangles give no pairs."""
    rng = np.random.default_rng(5)
    tris = rng.uniform(0, 1, (50, 3, 3))
    lows, highs = tris.min(axis=1), tris.max(axis=1)
    points = rng.uniform(0, 1, (70000, 3))
    radii = np.full(len(points), 0.01)
    rows, t = box_pairs(points, radii, lows, highs)
    gap = np.maximum(np.maximum(lows[t] - points[rows], points[rows] - highs[t]), 0.0)
    assert (np.sqrt((gap ** 2).sum(axis=1)) <= 0.01).all()
    sub = rng.integers(0, len(points), 300)
    want = brute(points[sub], radii[sub], lows, highs)
    mine = {(i, k) for i, k in zip(rows.tolist(), t.tolist())}
    assert {(j, k) for j, i in enumerate(sub.tolist()) for k in range(50) if (i, k) in mine} == want
    for args in ((points[:0], radii[:0], lows, highs), (points, radii, lows[:0], highs[:0])):
        r, k = box_pairs(*args)
        assert r.size == 0 and k.size == 0


def test_triangle_distance_against_a_fine_sampling():
    """Against the nearest of 20,000 points sampled over each triangle (an upper
    bound within the sampling's spacing) and never above it; degenerate triangles
    (a segment, a point) included."""
    from core.near_boxes import triangle_distance
    rng = np.random.default_rng(7)
    tris = rng.normal(size=(40, 3, 3))
    tris[0, 2] = tris[0, 0] + 0.5 * (tris[0, 1] - tris[0, 0])      # a segment
    tris[1, 1] = tris[1, 2] = tris[1, 0]                             # a point
    points = rng.normal(size=(40, 3)) * 1.5
    points[5] = tris[5].mean(axis=0)                                 # on the triangle
    got = triangle_distance(points, tris)
    u, v = rng.random((2, 20000))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    for k in range(40):
        a, b, c = tris[k]
        s = a + u[:, None] * (b - a) + v[:, None] * (c - a)
        sampled = np.sqrt(((s - points[k]) ** 2).sum(axis=1)).min()
        spacing = 0.05 * max(np.linalg.norm(b - a), np.linalg.norm(c - a), 1e-9)
        assert got[k] <= sampled + 1e-12 and got[k] >= sampled - spacing
    assert got[5] < 1e-12
