"""blender/contact.py's rules (geometry.py's contact rules 3-5) one by one, on a
cube and a ground whose geometry gives each answer in closed form, and the
split-vertex cube of issue 26 against Cycles per vertex.

The rules move ray origins by whole ray offsets along a surface's normal, so the
expected origins are exact: the ground is the plane z = 0 and its normal +Z.
"""
import numpy as np
import pytest

from blender_helpers import modules, select_only

bpy = pytest.importorskip("bpy")
import bmesh  # noqa: E402


@pytest.fixture
def M(ext):
    bpy.ops.wm.read_homefile(use_empty=True)
    ns = modules(ext, "geometry", "demo_scene", "references", "storage", "cache", "core.error")
    ns.cache.clear_all()
    ns.scene = bpy.context.scene
    return ns


def ground_and_cube(M, height, split=False, shading="FLAT", size=(1.0, 1.0, 1.0)):
    """A 6 m ground (8 x 8 quads) at z = 0 and a box of ``size`` (the default cube),
    its bottom ``height`` above the ground (negative: sunk into it).  ``split``:
    every face its own vertices (an applied Edge Split; as OBJ, FBX and glTF
    imports give), which bakes per vertex (POINT) even when flat.  ``shading``
    FLAT or SMOOTH."""
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=8, y_subdivisions=8, size=6.0)
    ground = bpy.context.object
    ground.name = "Ground"
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.3, 0.2, 0.5 * size[2] + height),
                                    scale=size)
    cube = bpy.context.object
    cube.name = "Cube"
    bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
    if split:
        bm = bmesh.new()
        bm.from_mesh(cube.data)
        bmesh.ops.split_edges(bm, edges=bm.edges[:])
        bm.to_mesh(cube.data)
        bm.free()
    if shading == "SMOOTH":
        cube.data.shade_smooth()
    else:
        cube.data.shade_flat()
    for o in (ground, cube):
        o.data.materials.append(M.demo_scene.principled(o.name, (0.8, 0.8, 0.8)))
    return ground, cube


def target(M, obj):
    return M.geometry.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get()).target(obj)


def origins(tgt):
    ids = np.arange(tgt.vertex_count)
    return tgt.ray_origins(ids, shifted=False), tgt.ray_origins(ids)


def side_bottom(tgt):
    """Elements at the bottom of a side face: horizontal normal, on z = min."""
    z = tgt.positions[:, 2]
    return (np.abs(tgt.normals[:, 2]) < 1e-6) & (z < z.min() + 1e-9)


def test_edge_on_split_vertices_lifted_one_offset(M):
    """Rule 5: a split cube resting on the ground bakes per vertex; its side faces'
    bottom vertices lie on the ground, so their lifted origins (along a horizontal
    normal) lie on it too.  Each is moved one offset up, in its face's plane; the
    bottom face is pressed (rule 3), nothing else moves."""
    _, cube = ground_and_cube(M, 0.0, split=True)
    tgt = target(M, cube)
    assert tgt.layout.per_vertex and tgt.vertex_count == 24
    before, after = origins(tgt)
    low = side_bottom(tgt)
    assert low.sum() == 8
    np.testing.assert_allclose(before[low, 2], 0.0, atol=1e-12)        # on the ground: the defect
    np.testing.assert_allclose(after[low, 2], tgt.offsets[low], rtol=1e-6)
    np.testing.assert_array_equal(after[low, :2], before[low, :2])
    bottom = tgt.normals[:, 2] < -0.5
    np.testing.assert_array_equal(tgt.pressed, bottom)
    ground_range = M.geometry.SceneGeometry.from_depsgraph(
        bpy.context.evaluated_depsgraph_get()).polygon_range(bpy.data.objects["Ground"])
    assert all(ground_range[0] <= t < ground_range[1] for t in tgt.pressed_triangles[bottom])
    np.testing.assert_array_equal(after[~low], before[~low])
    assert tgt.contact_count == 4


def test_no_contact_a_few_offsets_above(M):
    """A split cube 10 ray offsets above the ground touches nothing: no element
    pressed, no origin moved (the rules are about contact, not nearness)."""
    ground_and_cube(M, 0.0, split=True)
    tgt = target(M, bpy.data.objects["Cube"])
    gap = 10.0 * float(tgt.offsets.max())
    bpy.ops.wm.read_homefile(use_empty=True)
    _, cube = ground_and_cube(M, gap, split=True)
    tgt = target(M, cube)
    before, after = origins(tgt)
    assert not tgt.pressed.any()
    np.testing.assert_array_equal(after, before)


def test_behind_smooth_rim_moved_in_front(M):
    """Rule 4: a smooth cube resting on the ground; its bottom vertices' averaged
    normals point out and down, so the lift puts their origins under the ground.
    Each origin is moved to one offset above the ground, along +Z; none is
    pressed (its side faces do not lie on the ground)."""
    _, cube = ground_and_cube(M, 0.0, shading="SMOOTH")
    tgt = target(M, cube)
    assert tgt.layout.per_vertex and tgt.vertex_count == 8
    before, after = origins(tgt)
    low = tgt.positions[:, 2] < 0.5
    assert (before[low, 2] < 0).all()
    np.testing.assert_allclose(after[low, 2], tgt.offsets[low], rtol=1e-6)
    np.testing.assert_array_equal(after[low, :2], before[low, :2])
    np.testing.assert_array_equal(after[~low], before[~low])
    assert not tgt.pressed.any()


def test_point_behind_a_surface_left_alone(M):
    """A smooth cube sunk 1 cm into the ground: its bottom vertices lie behind the
    ground and see what is behind it, as in Cycles (no rule moves them)."""
    _, cube = ground_and_cube(M, -0.01, shading="SMOOTH")
    tgt = target(M, cube)
    before, after = origins(tgt)
    np.testing.assert_array_equal(after, before)
    assert not tgt.pressed.any()


def test_pressed_flat_cube_per_corner(M):
    """Rule 3 in the CORNER layout (a flat cube with shared vertices): the bottom
    face's 4 elements are pressed on ground triangles; the side faces' bottom
    elements are already moved into their faces by rule 1 (half their offset up
    at least), so rule 5 leaves them."""
    _, cube = ground_and_cube(M, 0.0)
    tgt = target(M, cube)
    assert not tgt.layout.per_vertex and tgt.vertex_count == 24
    before, after = origins(tgt)
    bottom = tgt.normals[:, 2] < -0.5
    np.testing.assert_array_equal(tgt.pressed, bottom)
    low = side_bottom(tgt)
    assert low.sum() == 8 and (before[low, 2] > 0.5 * tgt.offsets[low]).all()
    np.testing.assert_array_equal(after[~bottom], before[~bottom])


def test_edge_on_per_corner_on_a_long_low_box(M):
    """Rule 5 in the CORNER layout: a long low box (4 m x 0.2 m, 5 cm tall) on the
    ground.  Rule 1 moves a long side face's bottom corners towards the face's
    centroid, nearly along the ground (an eighth of an offset up): rule 5 lifts
    those origins to one offset above it."""
    _, box = ground_and_cube(M, 0.0, size=(4.0, 0.2, 0.05))
    tgt = target(M, box)
    assert not tgt.layout.per_vertex
    before, after = origins(tgt)
    low = side_bottom(tgt)
    lifted = low & (before[:, 2] < 0.25 * tgt.offsets)
    assert lifted.sum() >= 2                           # the long faces' bottom corners
    np.testing.assert_allclose(after[lifted, 2], tgt.offsets[lifted], rtol=1e-6)
    np.testing.assert_array_equal(after[lifted, :2], before[lifted, :2])


# --- against Cycles ----------------------------------------------------------------------

def relit(mesh):
    attr = mesh.attributes["prt_relit"]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return attr.domain, buf.reshape(-1, 4)[:, :3].astype(np.float64)


@pytest.mark.parametrize("split,size,tol,tol_low", [
    (True, (1.0, 1.0, 1.0), 0.08, 0.10),       # issue 26: 53% off, the bottom row black
    (False, (4.0, 0.2, 0.05), 0.10, 0.12),     # CORNER: rule 1 lifts them an eighth of an offset
])
def test_resting_box_against_cycles(M, split, size, tol, tol_low):
    """A box resting on the ground, baked as the layout has it (the split cube per
    vertex, the long low box per corner) against a Cycles bake of the same domain
    (64 spp): within ``tol`` overall, and the side faces' bottom row (the
    elements that lie on the ground) within ``tol_low`` and never black."""
    M.demo_scene.make_world(M.scene, M.demo_scene.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))
    ground, cube = ground_and_cube(M, 0.0, split=split, size=size)
    select_only(bpy.context, [ground, cube])
    bpy.ops.prt.bake(mode='SHADOWED', order=8, rays=128, suns='OFF')
    domain, got = relit(cube.data)
    assert domain == ('POINT' if split else 'CORNER')
    ref = M.references.cycles_bake(M.scene, [cube], samples=64, with_color=True, domain=domain)["Cube"]
    me = cube.data
    if domain == 'POINT':
        vertex = np.arange(len(me.vertices))
        normal = np.array([me.vertices[v].normal.z for v in vertex])
    else:
        vertex = np.array([loop.vertex_index for loop in me.loops])
        normal = np.repeat([p.normal.z for p in me.polygons], [p.loop_total for p in me.polygons])
    z = np.array([me.vertices[v].co.z for v in vertex])
    low = (np.abs(normal) < 0.5) & (z < z.min() + 1e-6)
    err = M.error.rel_rmse(got, ref)
    err_low = M.error.rel_rmse(got[low], ref[low])
    print(f"\nresting box {size} ({domain}): {err:.2%}, side faces' bottom row {err_low:.2%}")
    assert low.sum() >= 8 and (got[low].min(axis=1) > 0.3 * ref[low].min(axis=1)).all()
    assert err < tol and err_low < tol_low


@pytest.mark.parametrize("split", [False, True])
def test_exact_reference_at_contact_against_cycles(M, split):
    """evaluation/references.exact_reference takes the bake's own ray origins,
    self-hit and contact rules, so a test that takes it as truth cannot see a bug
    there: here it is checked against Cycles itself where those rules decide (a
    cube resting on the ground, per corner, and split, per vertex), under a
    constant world (the visible share of each element's cosine lobe), 128 spp."""
    from blender_helpers import constant_world
    constant_world(M.scene)
    ground, cube = ground_and_cube(M, 0.0, split=split)
    domain = 'POINT' if split else 'CORNER'
    exact = M.references.exact_reference(M.scene, [cube], resolution=(32, 64))["Cube"]
    ref = M.references.cycles_bake(M.scene, [cube], samples=128, domain=domain)["Cube"]
    assert exact.shape == ref.shape
    err = M.error.rel_rmse(exact, ref)
    print(f"\nexact reference, resting cube ({domain}), against Cycles: {err:.2%}")
    assert err < 0.04


# --- the elements in reach, found at once (core.near_boxes) ----------------------------

def contact_of(M, obj):
    tgt = target(M, obj)
    after = tgt.ray_origins(np.arange(tgt.vertex_count))
    return tgt.pressed.copy(), tgt.pressed_triangles.copy(), after


@pytest.mark.parametrize("height,split,shading,size", [
    (0.0, True, "FLAT", (1.0, 1.0, 1.0)),        # rules 3 and 5 per vertex
    (0.0, False, "FLAT", (1.0, 1.0, 1.0)),       # rule 3 per corner
    (0.0, False, "SMOOTH", (1.0, 1.0, 1.0)),     # rule 4
    (-0.01, False, "SMOOTH", (1.0, 1.0, 1.0)),   # behind: left alone
    (0.0, False, "FLAT", (4.0, 0.2, 0.05)),      # rule 5 per corner
    (0.0, False, "FLAT", (0.02, 0.02, 0.02)),    # a tiny box: its own faces within reach
])
def test_elements_in_reach_found_at_once_bake_as_tested_one_by_one(M, monkeypatch, height, split, shading,
                                                                    size):
    """contact_state asks the tree element by element only for the elements a
    triangle (other than the ones ``facing`` skips) may lie within reach of, found
    for all at once from the triangles' boxes.  Its answer is bit for bit the one
    where every element is asked, as before, on every rule's scene; and the
    elements far from any other surface (the cube's top) are not asked."""
    import importlib
    contact = importlib.import_module(M.geometry.__name__.rsplit(".", 1)[0] + ".contact")
    _, cube = ground_and_cube(M, height, split=split, shading=shading, size=size)
    asked = []
    real = contact._near_other

    def spy(tgt, scene, ids, points):
        near = real(tgt, scene, ids, points)
        asked.append((len(ids), int(near.sum())))
        return near
    monkeypatch.setattr(contact, "_near_other", spy)
    got = contact_of(M, cube)
    monkeypatch.setattr(contact, "_near_other", lambda tgt, scene, ids, points: np.ones(len(ids), dtype=bool))
    want = contact_of(M, cube)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    if height < 0:                                       # nothing inside the ground's box: nothing asked
        assert asked == [] and not got[0].any()
        return
    tested, near = asked[0]
    assert 0 < near <= tested                            # resting: the bottom is in reach
    tgt = target(M, cube)
    if not tgt.layout.per_vertex:                        # CORNER: every element is a candidate
        top = tgt.positions[:, 2] > height + 0.9 * size[2]
        assert top.sum() == 12 and near <= tested - 12   # the top is out of reach
