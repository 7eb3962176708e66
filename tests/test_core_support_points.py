"""core.support_points: the farthest points of a set along fixed directions, and
the certificate that a set reaches above a plane (which OccluderCells asks before
walking its tree). References: brute force over every point."""
import numpy as np
import pytest

from core import adaptive as A
from core import support_points as SP


def test_fibonacci_directions_are_unit_and_spread():
    d = SP.fibonacci_directions(64)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # Evenly spread: every direction has a neighbour within 0.5 rad and none closer than 0.2.
    cos = np.clip(d @ d.T, -1, 1) - 2 * np.eye(64)
    nearest = np.arccos(cos.max(axis=1))
    assert 0.2 < nearest.min() and nearest.max() < 0.5
    assert abs(d.mean(axis=0)).max() < 0.02


@pytest.mark.parametrize("seed", [0, 1])
def test_support_points_are_the_farthest_points(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(200_000, 3)) * [3.0, 1.0, 0.5] + [10.0, -2.0, 1.0]
    sup = SP.support_points(pts, 32)
    # Each is a point of the set ...
    assert all((pts == q).all(axis=1).any() for q in sup)
    # ... and the farthest along some direction: within float32 rounding of the true maximum.
    d = SP.fibonacci_directions(32)
    best = (pts @ d.T).max(axis=0)
    got = (sup @ d.T).max(axis=0)
    assert np.all(got >= best - 1e-5 * np.abs(pts).max())
    assert len(SP.support_points(np.zeros((0, 3)))) == 0


def test_certainly_above_only_when_a_point_is_above():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(5000, 3))
    sup = SP.support_points(pts)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    base = rng.uniform(-3, 3, 3000)
    got = SP.certainly_above(sup, n, base)
    brute = (pts @ n.T - base[None, :]).max(axis=0) > 0
    assert not (got & ~brute).any()           # never claims what is not so
    assert got.sum() > 0.5 * brute.sum()      # and settles most of what is
    # A point exactly on the plane, or above it by less than rounding, is not certified.
    q = np.array([[1.0, 2.0, 3.0]])
    up = np.array([[0.0, 0.0, 1.0]])
    assert not SP.certainly_above(q, up, np.array([3.0]))[0]
    assert not SP.certainly_above(q, up, np.array([np.nextafter(3.0, 0.0)]))[0]
    assert SP.certainly_above(q, up, np.array([3.0 - 1e-9]))[0]


def test_cells_certificate_settles_covered_vertices_and_agrees_with_the_walk():
    # A ball over a floor: the floor's vertices are all covered by the ball (its
    # top is a support point), the ball's top ones are open.
    rng = np.random.default_rng(4)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    ball = d + [0.0, 0.0, 1.5]
    floor = np.c_[rng.uniform(-4, 4, (3000, 2)), np.zeros(3000)]
    pts = np.concatenate([ball, floor])
    cells = A.OccluderCells(pts, leaf=8)
    up = np.tile([0.0, 0.0, 1.0], (3000, 1))
    lift = np.full(3000, 1e-5)
    base = np.einsum("ij,ij->i", up, floor) + 0.5 * lift - cells.margin
    assert SP.certainly_above(cells.support, up, base).all()
    assert not cells.open_hemisphere(floor, up, lift).any()
    got = cells.open_hemisphere(ball, d, lift)
    h = pts @ d.T - np.einsum("ij,ij->i", d, ball)[None, :]
    assert np.array_equal(got, h.max(axis=0) <= 0.5 * lift - cells.margin)
    assert 0 < got.sum() < len(d)
