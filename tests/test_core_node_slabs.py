"""core.node_slabs: the bound on n.q over a node's points that the open-hemisphere
walk (core.adaptive.OccluderCells) leaves nodes out by. References: brute force
over every point of every node, and the walk with boxes alone."""
import numpy as np
import pytest

from core import adaptive as A


def _uv_sphere(rings, center=(0.0, 0.0, 1.05)):
    th, ph = np.meshgrid(np.linspace(0.0, np.pi, rings), np.linspace(0.0, 2 * np.pi, 2 * rings, endpoint=False))
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1).reshape(-1, 3)
    return d + np.asarray(center), d


def _grid(side, size=8.0):
    t = np.linspace(-size / 2, size / 2, side)
    x, y = np.meshgrid(t, t)
    return np.stack([x.ravel(), y.ravel(), np.zeros(side * side)], axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_slab_bound_holds_for_every_node_and_normal(seed):
    rng = np.random.default_rng(seed)
    # Curved, flat and scattered points, far from the origin too.
    sphere, _ = _uv_sphere(60)
    pts = np.concatenate([sphere, _grid(40), rng.normal(size=(3000, 3)) * 2.0]) + rng.uniform(-50, 50, 3)
    cells = A.OccluderCells(pts)
    per = cells.leaf
    checked = 0
    for li in range(len(cells.levels) - 1, -1, -1):
        slab = cells.slabs[li]
        if slab is None:
            break
        center = cells.levels[li][0]
        nodes = len(center)
        node = rng.integers(0, nodes, 4000)
        n = rng.normal(size=(4000, 3))
        n /= np.linalg.norm(n, axis=1)[:, None]
        up = slab.upper(n, np.einsum("ij,ij->i", n, center[node]), node, 0.0)
        q = cells.points.reshape(nodes, per, 3)[node]
        best = np.einsum("rlj,rj->rl", q, n).max(axis=1)
        assert np.all(up >= best - 1e-9), li
        checked += 1
        per *= 2
    assert checked == 7          # leaves of 16 points up to nodes of 1024
    assert cells.slabs[0] is None


def test_slab_is_tight_on_a_flat_patch_and_beats_the_box():
    # A tilted flat grid: along its own normal the slab bound is the plane itself.
    g = _grid(64, 2.0)
    tilt = np.array([[1, 0, 0], [0, np.cos(0.6), -np.sin(0.6)], [0, np.sin(0.6), np.cos(0.6)]])
    pts = g @ tilt.T
    normal = tilt @ np.array([0.0, 0.0, 1.0])
    cells = A.OccluderCells(pts)
    li = len(cells.levels) - 1
    center, half = cells.levels[li]
    node = np.arange(len(center))
    n = np.repeat(normal[None], len(node), axis=0)
    up = cells.slabs[li].upper(n, center @ normal, node, 0.0)
    exact = np.einsum("rlj,j->rl", cells.points.reshape(len(center), cells.leaf, 3), normal).max(axis=1)
    box = center @ normal + np.abs(normal) @ half.T
    assert np.allclose(up, exact, atol=1e-12)
    assert np.all(box - exact > 1e-3)            # the box is loose by the patch's size


def _walk_without_slabs(cells):
    bare = A.OccluderCells.__new__(A.OccluderCells)
    bare.__dict__.update(cells.__dict__)
    bare.slabs = [None] * len(cells.levels)
    return bare


@pytest.mark.parametrize("rings,lift", [(40, 1e-4), (90, 2e-5), (90, 0.0)])
def test_open_hemisphere_answers_are_the_walks_without_slabs(rings, lift):
    # A smooth ball over a floor (the sphere's top vertices open, the rest covered)
    # and random normals: the same answers, bit for bit, with or without the slabs.
    ball, out = _uv_sphere(rings)
    pts = np.concatenate([ball, _grid(rings)])
    cells = A.OccluderCells(pts)
    bare = _walk_without_slabs(cells)
    rng = np.random.default_rng(rings)
    rand = rng.normal(size=(len(ball), 3))
    for p, n in ((ball, out), (ball, rand), (ball + 1e-3 * out, out)):
        got = cells.open_hemisphere(p, n, lift)
        want = bare.open_hemisphere(p, n, lift)
        assert np.array_equal(got, want)
    assert 0 < cells.open_hemisphere(ball, out, 1e-4).sum() < len(ball)


def test_slabs_of_a_tiny_or_empty_set():
    assert A.OccluderCells(np.zeros((0, 3))).slabs == []
    one = A.OccluderCells(np.array([[1.0, 2.0, 3.0]]))
    assert one.open_hemisphere(np.array([[1.0, 2.0, 3.5]]), np.array([[0.0, 0.0, 1.0]]), 1e-3)[0]
    assert not one.open_hemisphere(np.array([[1.0, 2.0, 2.5]]), np.array([[0.0, 0.0, 1.0]]), 1e-3)[0]
    # Its one slab bounds n.q by the point's own height along any normal.
    n = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    c = one.levels[-1][0][[0, 0]]
    up = one.slabs[-1].upper(n, np.einsum("ij,ij->i", n, c), np.array([0, 0]), 0.0)
    assert np.allclose(up, n @ np.array([1.0, 2.0, 3.0]), atol=1e-12)
    assert len(one.slabs) == len(one.levels)
