"""Contact rules on texels (blender/texel_contact.py) against the vertex path's
(blender/contact.py) on the same scenes: test_contact.py's cube on a 6 m ground,
whose geometry gives each answer in closed form (the ground is z = 0, its normal
+Z; the rules move origins by whole ray offsets)."""
import numpy as np
import pytest

from blender_helpers import constant_world, modules, select_only
from test_contact import ground_and_cube

bpy = pytest.importorskip("bpy")


@pytest.fixture
def M(ext):
    bpy.ops.wm.read_homefile(use_empty=True)
    ns = modules(ext, "geometry", "demo_scene", "cache", "blender.texel_target", "blender.lightmap_store",
                 "evaluation.lightmaps")
    ns.cache.clear_all()
    return ns


def geometry(M):
    return M.geometry.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())


def both(M, obj, size=32):
    """(vertex target, texel target on UVMap at ``size`` px) of ``obj``."""
    geo = geometry(M)
    return geo.target(obj), M.texel_target.texel_target(geo, obj, "UVMap", size), geo


def origins(tgt):
    ids = np.arange(tgt.vertex_count)
    return tgt.ray_origins(ids, shifted=False), tgt.ray_origins(ids)


def test_a_resting_cubes_bottom_face_is_pressed_as_its_corners_are(M):
    """Rule 3: the flat cube's bottom face lies on the ground.  Per vertex its 4
    bottom elements are pressed; per texel every texel of the bottom face is, and
    no other; each lies on a ground triangle."""
    ground, cube = ground_and_cube(M, 0.0)
    vt, tt, geo = both(M, cube)
    np.testing.assert_array_equal(vt.pressed, vt.normals[:, 2] < -0.5)
    bottom = tt.normals[:, 2] < -0.5
    assert bottom.sum() >= 32
    np.testing.assert_array_equal(tt.pressed, bottom)
    start, stop = geo.polygon_range(ground)
    assert ((tt.pressed_triangles[bottom] >= start) & (tt.pressed_triangles[bottom] < stop)).all()
    assert tt.contact_count == bottom.sum()
    # the other texels' origins are where they were
    before, after = origins(tt)
    np.testing.assert_array_equal(after[~bottom], before[~bottom])


def test_the_ground_under_the_cube_is_pressed_as_its_vertices_are(M):
    """Rule 3 from below: the ground's texels and vertices under the cube's bottom
    face (x in -0.2..0.8, y in -0.3..0.7) are pressed, the others not."""
    ground, cube = ground_and_cube(M, 0.0)
    vt, tt, _ = both(M, ground, size=64)

    def under(p, margin):
        return ((p[:, 0] > -0.2 + margin) & (p[:, 0] < 0.8 - margin)
                & (p[:, 1] > -0.3 + margin) & (p[:, 1] < 0.7 - margin))

    for tgt in (vt, tt):
        eps = 2.0 * float(tgt.offsets.max())
        assert tgt.pressed[under(tgt.positions, eps)].all()
        assert not tgt.pressed[~under(tgt.positions, -eps)].any()
    assert vt.pressed.sum() == 2                 # the grid's vertices at (0, 0) and (0.75, 0)
    assert tt.pressed.sum() > 100                # (1 m)^2 of 9.4 cm texels


def test_a_face_hovering_within_the_offset_starts_its_rays_above_the_ground(M):
    """Rule 4: the cube's bottom half an offset above the ground: not pressed (a
    quarter offset is contact), but the lift along -Z puts the origins under the
    ground, where every ray would miss it and see the sky below.  Per vertex and
    per texel alike the origins move to one offset above the ground."""
    _, cube = ground_and_cube(M, 0.0)
    _, tt, _ = both(M, cube)
    gap = 0.5 * float(tt.offsets[tt.normals[:, 2] < -0.5].mean())
    bpy.ops.wm.read_homefile(use_empty=True)
    _, cube = ground_and_cube(M, gap)
    vt, tt, _ = both(M, cube)
    for tgt in (vt, tt):
        bottom = tgt.normals[:, 2] < -0.5
        before, after = origins(tgt)
        assert not tgt.pressed.any()
        assert (before[bottom, 2] < 0).all()
        np.testing.assert_allclose(after[bottom, 2], tgt.offsets[bottom], rtol=1e-6)
        np.testing.assert_array_equal(after[bottom, :2], before[bottom, :2])
    before, after = origins(tt)
    np.testing.assert_array_equal(after[~(tt.normals[:, 2] < -0.5)], before[~(tt.normals[:, 2] < -0.5)])


def test_texels_that_touch_nothing_are_left_alone(M):
    """Ten offsets above the ground: no texel pressed, no origin moved."""
    _, cube = ground_and_cube(M, 0.0)
    gap = 10.0 * float(both(M, cube)[1].offsets.max())
    bpy.ops.wm.read_homefile(use_empty=True)
    _, cube = ground_and_cube(M, gap)
    _, tt, _ = both(M, cube)
    before, after = origins(tt)
    assert not tt.pressed.any()
    np.testing.assert_array_equal(after, before)


def _inner(tt, sel, size):
    """Of the texels ``sel``, those whose four neighbours in the image are texels of
    ``sel`` too (away from the island's rim, where Cycles bakes only the pixels
    whose centre a face covers and fills the rest from across the seam)."""
    grid = np.zeros(size * size, dtype=bool)
    grid[tt.pixels[sel]] = True
    grid = grid.reshape(size, size)
    inner = np.zeros_like(grid)
    inner[1:-1, 1:-1] = (grid[1:-1, 1:-1] & grid[:-2, 1:-1] & grid[2:, 1:-1]
                         & grid[1:-1, :-2] & grid[1:-1, 2:])
    return inner.ravel()[tt.pixels] & sel


def test_the_baked_bottom_face_is_dark_as_in_cycles(M):
    """The bake: the pressed texels store zero transfer, so the bottom face's
    lightmap is black, as Cycles' own image bake of it is (its rays start on the
    ground and meet it); the top face, which sees the whole sky, is lit alike.
    (Before texel contact the bottom face saw the sky below the ground: lit.)"""
    size = 32
    constant_world(bpy.context.scene, (1.0, 1.0, 1.0))
    ground, cube = ground_and_cube(M, 0.0)
    select_only(bpy.context, [cube])
    assert bpy.ops.prt.bake(target='IMAGE', image_size=size, order=3, rays=64, suns='OFF') == {'FINISHED'}
    values = M.lightmap_store.read_values(cube.data)
    tt = M.texel_target.texel_target(geometry(M), cube, "UVMap", size)
    bottom, top = tt.normals[:, 2] < -0.5, tt.normals[:, 2] > 0.5
    assert (values[bottom, :9] == 0.0).all() and (values[~bottom, 0] > 0).all()
    prt = M.lightmap_store.images(cube.data)[1]                   # irradiance, rows from v = 0
    px = np.empty(size * size * 4, dtype=np.float32)
    prt.pixels.foreach_get(px)
    prt = px.reshape(-1, 4)[:, :3].astype(np.float64)
    cycles = M.lightmaps.cycles_image_bake(cube, size, 64).reshape(-1, 3)
    found = {}
    for name, sel in (("bottom", _inner(tt, bottom, size)), ("top", _inner(tt, top, size))):
        assert sel.sum() >= 4
        found[name] = prt[tt.pixels[sel]].mean(), cycles[tt.pixels[sel]].mean()
        print(f"{name} ({sel.sum()} texels): PRT {found[name][0]:.4f}, Cycles {found[name][1]:.4f}")
    assert found["bottom"][0] == 0.0
    assert found["bottom"][1] < 0.02 * found["top"][1]
    np.testing.assert_allclose(found["top"][0], found["top"][1], rtol=0.05)
