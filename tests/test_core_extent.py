"""core/extent.py: an object's size without its stray vertices, against the plain
box diagonal computed here."""
import numpy as np

from core.extent import body_diagonal


def diagonal(p):
    return float(np.sqrt(((p.max(axis=0) - p.min(axis=0)) ** 2).sum()))


def sphere(n, radius=1.0, seed=0):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * d / np.linalg.norm(d, axis=1)[:, None]


def test_ordinary_meshes_keep_their_box_exactly():
    rng = np.random.default_rng(1)
    for p in (sphere(500), rng.uniform(-3, 7, size=(200, 3)), sphere(50) * [1e-3, 1.0, 20.0],
              np.concatenate([sphere(300, 0.01), sphere(300, 2.0)]),      # a dense detail on a body
              sphere(40) + 1e5):
        assert body_diagonal(p, 100.0) == diagonal(p)


def test_a_stray_vertex_is_left_out():
    ball = sphere(200)
    for stray in ([[1e7, 3.0, -5.0]], [[0.0, 3.0, -5.0], [0.1, 3.0, -5.0], [1e7, 3.0, -5.0]],
                  [[-4e4, 0, 0], [0, 0, 9e5]]):
        p = np.concatenate([ball, stray])
        near = np.array([s for s in stray if np.linalg.norm(s) < 100.0]).reshape(-1, 3)
        assert body_diagonal(p, 100.0) == diagonal(np.concatenate([ball, near]))
        assert diagonal(p) > 1e4


def test_jumps_below_the_gap_and_tiny_meshes_stay():
    ball = sphere(100)
    p = np.concatenate([ball, [[50.0, 0.0, 0.0]]])              # 50x the body: below a gap of 100
    assert body_diagonal(p, 100.0) == diagonal(p)
    tri = np.array([[0.0, 0, 0], [0.1, 0, 0], [1e7, 0, 0]])
    assert body_diagonal(tri, 100.0) == diagonal(tri)             # under 4 points: the box
    assert body_diagonal(np.zeros((0, 3)), 100.0) == 0.0
    same = np.zeros((10, 3))
    same[-1] = 1e6
    assert body_diagonal(same, 100.0) == diagonal(same)           # no spread to measure a jump by
