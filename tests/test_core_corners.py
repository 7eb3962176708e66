"""core.corners: bake elements per distinct (vertex, corner normal) pair."""
import numpy as np
import pytest

from core import corners


def cube():
    """A unit cube as faces (4 corners each) with flat corner normals."""
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    normals = [(0, 0, -1), (0, 0, 1), (0, -1, 0), (0, 1, 0), (-1, 0, 0), (1, 0, 0)]
    co = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    co = co[:, [2, 1, 0]]       # vertex i = (x, y, z) from bits of i
    corner_vert = np.array([v for f in faces for v in f])
    corner_normals = np.repeat(np.array(normals, dtype=np.float32), 4, axis=0)
    tri_corners = np.array([(4 * f + a, 4 * f + b, 4 * f + c) for f in range(6)
                            for a, b, c in ((0, 1, 2), (0, 2, 3))])
    vn = np.zeros((8, 3))
    np.add.at(vn, corner_vert, corner_normals)
    vn /= np.linalg.norm(vn, axis=1)[:, None]
    return co, corner_vert, corner_normals, vn, tri_corners


def test_a_flat_cube_has_three_elements_per_vertex():
    co, cv, cn, vn, tc = cube()
    layout = corners.element_layout(cv, cn, vn, tc, cv[tc])
    assert layout.domain == 'CORNER' and layout.items == 24 and layout.elements == 24
    assert np.bincount(layout.vertex).tolist() == [3] * 8
    # every corner's element has that corner's vertex and normal
    np.testing.assert_array_equal(layout.vertex[layout.of_item], cv)
    np.testing.assert_array_equal(layout.normals[layout.of_item], cn)
    # the triangles, as element ids, are each face's own: one normal per triangle
    tri_n = layout.normals[layout.triangles]
    assert np.all(tri_n == tri_n[:, :1])


def test_corners_sharing_vertex_and_normal_share_an_element():
    """Two coplanar quads (a flat strip, one normal) give one element per vertex:
    the POINT layout, bit for bit the per-vertex bake; bend it along its middle
    edge and only the middle vertices split."""
    cv = np.array([0, 1, 4, 3, 1, 2, 5, 4])
    up = np.tile(np.float32([0, 0, 1]), (8, 1))
    vn = np.tile([0.0, 0.0, 1.0], (6, 1))
    tc = np.array([(0, 1, 2), (0, 2, 3), (4, 5, 6), (4, 6, 7)])
    flat = corners.element_layout(cv, up, vn, tc, cv[tc])
    assert flat.domain == 'POINT' and flat.elements == 6
    np.testing.assert_array_equal(flat.triangles, cv[tc])
    bent = up.copy()
    bent[4:] = (0.0, 0.6, 0.8)
    layout = corners.element_layout(cv, bent, vn, tc, cv[tc])
    assert layout.domain == 'CORNER' and layout.elements == 8       # 1 and 4 split, the rest not
    assert sorted(np.bincount(layout.vertex).tolist()) == [1, 1, 1, 1, 2, 2]
    assert layout.of_item[0] != layout.of_item[4]                    # vertex 1, two normals
    first = layout.first_item
    assert np.all(layout.of_item[first] == np.arange(layout.elements))


def test_nearly_equal_normals_stay_point():
    cv = np.array([0, 1, 2])
    vn = np.tile([0.0, 0.0, 1.0], (3, 1))
    noisy = np.float32([[1e-4, 0, 1], [0, 0, 1], [0, 0, 1]])
    noisy /= np.linalg.norm(noisy, axis=1)[:, None]
    assert not corners.needs_corners(cv, noisy, vn)
    assert corners.needs_corners(cv, np.float32([[0.01, 0, 1], [0, 0, 1], [0, 0, 1]]), vn)


def test_spread_and_gather():
    co, cv, cn, vn, tc = cube()
    layout = corners.element_layout(cv, cn, vn, tc, cv[tc])
    values = np.arange(layout.elements * 2, dtype=np.float64).reshape(-1, 2)
    items = layout.to_items(values)
    assert items.shape == (24, 2)
    np.testing.assert_array_equal(layout.to_elements(items), values)
    np.testing.assert_array_equal(layout.mean_over_items(items), values)
    # items of one element that disagree are averaged; those that agree are kept exactly
    cv2 = np.array([0, 0, 1])
    lay = corners.corner_layout(cv2, np.float32([[0, 0, 1], [0, 0, 1], [0, 0, 1]]), [(0, 1, 2)])
    assert lay.elements == 2
    out = lay.mean_over_items(np.array([[0.1], [0.4], [1 / 3]]))
    assert out[0, 0] == pytest.approx(0.25) and out[1, 0] == 1 / 3


def test_contact_nudges_move_into_the_own_faces():
    """The nudge of a face corner points into its face, in its plane, never longer
    than NUDGE_OFFSETS offsets nor than half the way to the faces' centre."""
    co, cv, cn, vn, tc = cube()
    layout = corners.element_layout(cv, cn, vn, tc, cv[tc])
    pos = co[layout.vertex]
    n = layout.normals
    offsets = np.full(layout.elements, 1e-4)
    nudge = corners.contact_nudges(pos, n, layout.triangles, offsets)
    assert np.abs((nudge * n).sum(axis=1)).max() < 1e-15              # in the tangent plane
    length = np.linalg.norm(nudge, axis=1)
    np.testing.assert_allclose(length, corners.NUDGE_OFFSETS * 1e-4)
    # into the face: towards its centre
    centre = np.zeros_like(pos)
    for e in range(layout.elements):
        mine = np.flatnonzero((layout.triangles == e).any(axis=1))
        centre[e] = pos[layout.triangles[mine]].mean(axis=(0, 1))
    assert ((centre - pos) * nudge).sum(axis=1).min() > 0
    small = corners.contact_nudges(pos * 1e-4, n, layout.triangles, offsets)
    assert np.linalg.norm(small, axis=1).max() < 0.5 * 1e-4 * np.sqrt(2) / 2 + 1e-12
