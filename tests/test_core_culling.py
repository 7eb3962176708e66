"""core.culling: rays that meet no box are never blocked (conservative), and many are culled."""
import numpy as np
import pytest

from core import culling as C
from core import sampling as S


def _triangles_in_boxes(rng, boxes, per_box):
    """Random triangles (T, 3, 3) with corners inside each (lo, hi) box."""
    tris = []
    for lo, hi in boxes:
        tris.append(lo + (hi - lo) * rng.random((per_box, 3, 3)))
    return np.concatenate(tris)


def _ray_hits_triangles(o, d, tris):
    """(R,) bool: ray o + t d, t > 0, meets one of the triangles (Moller-Trumbore, float64)."""
    v0, v1, v2 = tris[:, 0], tris[:, 1], tris[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(d[:, None, :], e2[None])                       # (R, T, 3)
    det = (e1[None] * p).sum(axis=2)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o[None, None, :] - v0[None]
    u = (s * p).sum(axis=2) * inv
    q = np.cross(s, e1[None])
    v = (d[:, None, :] * q).sum(axis=2) * inv
    t = (e2[None] * q).sum(axis=2) * inv
    return (ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)).any(axis=1)


def test_culled_rays_miss_every_triangle_and_most_are_culled():
    rng = np.random.default_rng(3)
    # A ground at z = 0 and three objects above it.
    boxes = [(np.array([-5.0, -5.0, 0.0]), np.array([5.0, 5.0, 0.0])),
             (np.array([-1.0, -1.0, 1.0]), np.array([1.0, 1.0, 2.5])),
             (np.array([2.0, 0.5, 0.5]), np.array([3.0, 1.5, 1.0])),
             (np.array([-3.5, 2.0, 0.2]), np.array([-3.0, 4.0, 3.0]))]
    tris = _triangles_in_boxes(rng, boxes[1:], 40)
    cull = C.BoxCull([b[0] for b in boxes], [b[1] for b in boxes], pad=1e-6)
    # Vertices on the ground, lifted by 1e-4, looking up.
    k = 60
    origins = np.column_stack([rng.uniform(-5, 5, k), rng.uniform(-5, 5, k), np.full(k, 1e-4)])
    normals = np.tile([0.0, 0.0, 1.0], (k, 1))
    cand, cullable = cull.plan(origins, normals)
    assert not cand[:, 0].any()                 # the ground's own box is below the origins
    assert cand[:, 1:].all() and cullable.all()
    dirs = S.cosine_hemisphere(256, normals, S.vertex_seeds(1, np.arange(k)))
    may = cull.may_hit(origins, normals, dirs, cand)
    hit = np.array([_ray_hits_triangles(origins[i], dirs[i], tris) for i in range(k)])
    assert hit.any()
    assert not (hit & ~may).any()               # conservative: no hit is ever culled
    assert (~may).mean() > 0.5                  # and most rays of an open ground are culled
    # An exact slab reference: the ray meets the box iff some t > 0 is inside it.
    t = np.linspace(0.0, 40.0, 40001)[1:]
    lo, hi = cull.lows[1], cull.highs[1]
    for i in range(3):
        for r in range(0, 256, 17):
            pts = origins[i] + t[:, None] * dirs[i, r]
            inside = ((pts >= lo) & (pts <= hi)).all(axis=1).any()
            if inside:
                assert may[i, r]


def test_vertices_inside_a_box_and_downward_rays_are_not_culled():
    cull = C.BoxCull([[-1.0, -1.0, -1.0]], [[1.0, 1.0, 1.0]], pad=0.0)
    origins = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 3.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    cand, cullable = cull.plan(origins, normals)
    # the first is inside its candidate box; the second sees the box below its plane
    assert cand.tolist() == [[True], [False]]
    assert cullable.tolist() == [False, True]
    dirs = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    may = cull.may_hit(origins, normals, dirs, cand)
    # upwards from above: culled; downwards (not above the plane) is always cast
    assert may[1].tolist() == [False, True]
    nan = np.full((2, 1, 3), np.nan)
    assert not cull.may_hit(origins, normals, nan, cand).any()


def test_many_boxes_merge_into_groups_that_contain_them():
    rng = np.random.default_rng(0)
    lo = rng.uniform(-10, 10, (50, 3))
    hi = lo + rng.uniform(0, 1, (50, 3))
    cull = C.BoxCull(lo, hi, pad=0.01, max_boxes=6)
    assert len(cull) == 6
    for a, b in zip(lo, hi):
        assert ((cull.lows <= a) & (cull.highs >= b)).all(axis=1).any()
    with pytest.raises(ValueError):
        C.BoxCull(lo, hi[:3], pad=0.0)
    # A ground under 30 small boxes keeps its own flat box, so its origins just
    # above it lie in no box and its rays can be culled.
    small_lo = np.c_[rng.uniform(-4, 4, (30, 2)), rng.uniform(0.5, 2.0, 30)]
    cull = C.BoxCull(np.r_[[[-5.0, -5.0, 0.0]], small_lo], np.r_[[[5.0, 5.0, 0.0]], small_lo + 0.2],
                     pad=1e-6, max_boxes=8)
    assert len(cull) == 8 and ((cull.highs[:, 2] < 1e-5) & (cull.lows[:, 0] < -4.9)).sum() == 1
    o = np.c_[rng.uniform(-4.5, 4.5, (50, 2)), np.full(50, 1e-4)]
    cand, cullable = cull.plan(o, np.tile([0.0, 0.0, 1.0], (50, 1)))
    assert cullable.all()
