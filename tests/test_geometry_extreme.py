"""Extreme and degenerate geometry (issue 6, "Geometry"), baked end to end.

References are closed forms: under a constant world every valid normal relights to
albedo x constant, and under the "linear" world L(w) = a + b (w . e) the diffuse
response of a normal N is exactly a + (2/3) b (N . e) (band-limited, so SH order 2
and up reproduce it; the map's quadrature is exact for it).  Where there is no
closed form, the unit-scale bake of the same scene is the reference.

Each degenerate case's documented behaviour (README "Stiff and extreme cases") is
asserted here.
"""
import importlib
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from blender_helpers import (bm_mesh, constant_world, diffuse_material, equirect_directions, fast_uv_sphere,
                             image_world, link_object, module, snapshot)
from core import hdri

bpy = pytest.importorskip("bpy")
import bmesh  # noqa: E402

A, B_ = 1.0, 0.8            # the linear world a + b (w . e)


@pytest.fixture
def P(ext):
    """Fresh empty scene and the extension's adapters (caches cleared)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    ns = type("P", (), {})()
    for name in ("job", "settings", "errors", "relight_job", "world", "storage", "geometry", "cache"):
        setattr(ns, name, module(ext, name))
    ns.PRTError = module(ext, "core.errors").PRTError
    ns.cache.clear_all()
    ns.scene = bpy.context.scene
    return ns


# --- worlds, objects, bakes ------------------------------------------------------

def linear_world(P, tmp_path, axis=2, a=A, b=B_, name="linear"):
    """Equirect map of a + b w[axis] (rows/columns at pixel centres)."""
    d = equirect_directions(32, 64)
    img = np.repeat((a + b * d[..., axis])[..., None], 3, axis=2).astype(np.float32)
    path = tmp_path / f"{name}_{axis}.exr"
    hdri.write_exr(path, img)
    image_world(P.scene, bpy.data.images.load(str(path), check_existing=False))


def sky_world(P, tmp_path):
    """A smooth sky, bright above and towards +X, dark below: shadows matter."""
    d = equirect_directions(32, 64)
    x, z = d[..., 0], d[..., 2]
    val = 0.05 + np.maximum(z, 0) ** 3 * 4.0 + 0.5 * np.maximum(x, 0) ** 4
    img = np.stack([val, 0.9 * val, 0.8 * val], axis=-1).astype(np.float32)
    path = tmp_path / "sky.exr"
    hdri.write_exr(path, img)
    image_world(P.scene, bpy.data.images.load(str(path), check_existing=False))


def link(P, name, mesh, location=(0, 0, 0), scale=(1, 1, 1)):
    return link_object(name, mesh, location, scale, P.scene.collection)


def sphere_mesh(name="Sphere", segments=24, rings=12, radius=1.0):
    return bm_mesh(name, lambda bm: bmesh.ops.create_uvsphere(
        bm, u_segments=segments, v_segments=rings, radius=radius))


def bevelled_cube_mesh(name="Cube"):
    def build(bm):
        bmesh.ops.create_cube(bm, size=2.0)
        bmesh.ops.bevel(bm, geom=bm.verts[:] + bm.edges[:], offset=0.2, segments=2,
                        affect='EDGES', profile=0.5)
    return bm_mesh(name, build)


def icosphere_mesh(name="Ico"):
    return bm_mesh(name, lambda bm: bmesh.ops.create_icosphere(bm, subdivisions=2, radius=1.0),
                   smooth=False)


def grid_mesh(name, half, n, z=0.0, flip=False):
    xs = np.linspace(-half, half, n)
    verts = [(x, y, z) for y in xs for x in xs]
    faces = [(j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i)
             for j in range(n - 1) for i in range(n - 1)]
    if flip:
        faces = [tuple(reversed(f)) for f in faces]
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    return me


def pydata_mesh(name, verts, edges, faces):
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, edges, faces)
    me.update()
    return me


def bake(P, objects, **kw):
    kw.setdefault("noise_target", 0.0)       # every vertex casts all its rays: deterministic
    job = P.job.BakeJob(bpy.context, objects, P.settings.BakeSettings(**kw))
    return job.run()


def relit(obj):
    attr = obj.data.color_attributes["prt_relit"]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :3].astype(np.float64)


def stored_transfer(P, obj):
    return P.storage.read_transfer(obj.data)[0]


def world_positions(obj):
    co = np.array([v.co[:] for v in obj.data.vertices])
    m = np.array(obj.matrix_world)
    return co @ m[:3, :3].T + m[:3, 3]


def entry(report, name):
    return next(o for o in report["objects"] if o["name"] == name)


def rel_rmse(x, ref):
    return float(np.sqrt(np.mean((x - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))


def select(objects):
    for o in bpy.context.scene.objects:
        o.select_set(o in objects)
    bpy.context.view_layer.objects.active = objects[0] if objects else None


# --- scene scale and placement ----------------------------------------------------

PLACEMENTS = [(1e-3, 0.0), (1e3, 1e4), (1.0, 1e4), (1.0, 1e5)]


def small_scene(P, scale, offset):
    """A sphere floating over a ground grid, scaled by `scale` about the origin and
    moved by offset (0.6, -0.3, 1) (the far coordinate along the normals)."""
    shift = np.array([0.6, -0.3, 1.0]) * offset
    s = (scale,) * 3
    ball = link(P, "Ball", sphere_mesh("Ball", 16, 8), tuple(shift + scale * np.array([0, 0, 0.6])), s)
    ground = link(P, "Ground", grid_mesh("Ground", 2.5, 9), tuple(shift), s)
    return [ball, ground]


@pytest.fixture
def unit_scene_result(P, tmp_path):
    sky_world(P, tmp_path)
    objs = small_scene(P, 1.0, 0.0)
    bake(P, objs, mode='SHADOWED', order=3, rays=64, seed=3)
    return {o.name: relit(o) for o in objs}


@pytest.mark.parametrize("scale, offset", PLACEMENTS)
def test_scale_and_placement_give_the_unit_scale_result(P, tmp_path, unit_scene_result, scale, offset):
    """1e-3 scale, 1e3 scale 1e4 away, unit scale 1e4 and 1e5 away: the same relit
    colours (per object, rel RMSE) as at unit scale within 1%."""
    bpy.ops.wm.read_homefile(use_empty=True)
    P.cache.clear_all()
    P.scene = bpy.context.scene
    sky_world(P, tmp_path)
    objs = small_scene(P, scale, offset)
    bake(P, objs, mode='SHADOWED', order=3, rays=64, seed=3)
    for o in objs:
        ref = unit_scene_result[o.name]
        got = relit(o)
        assert np.all(np.isfinite(got)) and got.min() >= 0.0
        err = rel_rmse(got, ref)
        print(f"\n{o.name} at scale {scale:g}, offset {offset:g}: rel RMSE {err:.2e} against unit scale")
        assert err < 0.01, (o.name, err)
    # the shadow is there: the ground under the ball is darker than its edge
    g = relit(objs[1])[:, 0]
    assert g.min() < 0.8 * g.max()


def test_a_far_off_stray_face_elsewhere_keeps_the_shadows(P, tmp_path, unit_scene_result):
    """One sliver triangle of another, unbaked mesh reaching to x = 1e7 (a stray
    vertex) makes the scene's diagonal 1e7; the ray lift is capped by each object's
    own size (geometry.LOCAL_REACH), so the ball and the ground bake as without it
    (within 1%; measured 0.03% and 0.15%), shadow included. Uncapped, every origin
    rose by 100 units and the ball came out 5.1% off."""
    bpy.ops.wm.read_homefile(use_empty=True)
    P.cache.clear_all()
    P.scene = bpy.context.scene
    sky_world(P, tmp_path)
    objs = small_scene(P, 1.0, 0.0)
    me = bpy.data.meshes.new("Stray")
    me.from_pydata([(0.0, 3.0, -5.0), (0.1, 3.0, -5.0), (1e7, 3.0, -5.0)], [], [(0, 1, 2)])
    link(P, "Stray", me)
    rep = bake(P, objs, mode='SHADOWED', order=3, rays=64, seed=3)
    assert not rep.get("warnings") or all("Stray" not in w for w in rep["warnings"])
    for o in objs:
        err = rel_rmse(relit(o), unit_scene_result[o.name])
        print(f"\n{o.name} with a stray face to 1e7: rel RMSE {err:.2e} against the scene without it")
        assert err < 0.01, (o.name, err)
    g = relit(objs[1])[:, 0]
    assert g.min() < 0.8 * g.max()


def test_a_stray_vertex_in_the_baked_mesh_keeps_its_shadows(P, tmp_path, unit_scene_result):
    """A sliver triangle of the baked ball's own mesh reaching to x = 1e7 (a stray
    vertex, below the ground) makes the ball's own box 1e7 long; its ray lift is
    capped by its body's size (core.extent: the stray left out), so its vertices
    keep their lift (a few thousandths, against 100 units from the box alone) and
    ball and ground bake as without the stray (within 1%), the ground's shadow
    included."""
    bpy.ops.wm.read_homefile(use_empty=True)
    P.cache.clear_all()
    P.scene = bpy.context.scene
    sky_world(P, tmp_path)
    ball, ground = objs = small_scene(P, 1.0, 0.0)
    count = len(ball.data.vertices)
    bm = bmesh.new()
    bm.from_mesh(ball.data)
    stray = [bm.verts.new(co) for co in ((0.0, 3.0, -5.0), (0.1, 3.0, -5.0), (1e7, 3.0, -5.0))]
    bm.faces.new(stray).smooth = True                 # the ball stays POINT
    bm.to_mesh(ball.data)
    bm.free()
    geo = P.geometry.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
    lows, highs = geo.boxes()
    assert (highs - lows).max() > 1e6
    lift = geo.target(ball).offsets[:count]
    assert lift.max() < 1e-5 * P.geometry.LOCAL_REACH * 10.0, lift.max()      # the body: 7.6 m across
    bake(P, objs, mode='SHADOWED', order=3, rays=64, seed=3)
    for o, n in ((ball, count), (ground, None)):
        err = rel_rmse(relit(o)[:n], unit_scene_result[o.name])
        print(f"\n{o.name} with a stray vertex to 1e7 in the ball's mesh: rel RMSE {err:.2e} against the scene "
              f"without it")
        assert err < 0.01, (o.name, err)
    g = relit(ground)[:, 0]
    assert g.min() < 0.8 * g.max()


@pytest.mark.parametrize("shape", ["sphere", "bevelled cube", "flat icosphere"])
@pytest.mark.parametrize("scale, offset", [(1.0, 0.0)] + PLACEMENTS)
def test_no_self_shadow_acne_on_a_lone_convex_object(P, tmp_path, shape, scale, offset):
    """A lone convex object casts no shadow on itself: its shadowed transfer is its
    unshadowed transfer (stored float32) to 1e-6 of the largest coefficient, with
    every ray really cast (no leave-out, no early stop)."""
    linear_world(P, tmp_path)
    make = {"sphere": sphere_mesh, "bevelled cube": bevelled_cube_mesh, "flat icosphere": icosphere_mesh}[shape]
    shift = np.array([0.6, -0.3, 1.0]) * offset
    obj = link(P, "Convex", make("Convex"), tuple(shift), (scale,) * 3)
    rep = bake(P, [obj], mode='SHADOWED', order=4, rays=64, leave_out=False, suns='OFF')
    assert entry(rep, "Convex")["rays_cast"] >= 64 * len(obj.data.vertices)
    shadowed = stored_transfer(P, obj)
    bake(P, [obj], mode='UNSHADOWED', order=4, suns='OFF')
    unshadowed = stored_transfer(P, obj)
    diff = np.abs(shadowed - unshadowed).max() / np.abs(unshadowed).max()
    assert diff <= 1e-6, diff


# --- degenerate meshes ------------------------------------------------------------

def test_zero_area_faces(P):
    """Zero-area faces (a collinear triangle, a triangle of three coincident
    vertices) next to a good quad: no crash, finite.  Their vertices get Blender's
    own normal: a vertex whose every face has zero area gets either no normal (then
    zero transfer: black, counted in the report and warned about) or Blender's
    fallback +Z (then lit as an upward surface).  Under a constant world every lit
    vertex is exactly albedo x constant."""
    verts = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0),            # a good quad
             (2, 0, 0), (3, 0, 0), (4, 0, 0),                       # collinear
             (5, 5, 5), (5, 5, 5), (5, 5, 5)]                       # coincident
    obj = link(P, "ZeroArea", pydata_mesh("ZeroArea", verts, [], [(0, 1, 2, 3), (4, 5, 6), (7, 8, 9)]))
    constant_world(P.scene, (0.7, 0.7, 0.7))
    for mode in ('UNSHADOWED', 'SHADOWED'):
        rep = bake(P, [obj], mode=mode, order=3, rays=16)
        values = relit(obj)[:, 0]
        assert np.all(np.isfinite(values))
        np.testing.assert_allclose(values[:4], 0.7, rtol=1e-6)
        black = np.isclose(values, 0.0, atol=1e-12)
        assert np.all(black | np.isclose(values, 0.7, rtol=1e-6)), values
        invalid = entry(rep, "ZeroArea")["leave_out"]["vertices_invalid"]
        assert invalid == int(black.sum())
        assert (invalid > 0) == any("without a normal" in w for w in rep["warnings"])


def test_loose_vertices_and_edges_are_black_and_counted(P):
    verts = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (3, 0, 0), (4, 0, 0), (5, 0, 0)]
    obj = link(P, "Loose", pydata_mesh("Loose", verts, [(5, 6)], [(0, 1, 2, 3)]))
    constant_world(P.scene)
    for mode in ('UNSHADOWED', 'SHADOWED'):
        rep = bake(P, [obj], mode=mode, order=3, rays=16)
        values = relit(obj)
        np.testing.assert_allclose(values[:4], 1.0, rtol=1e-6)
        np.testing.assert_array_equal(values[4:], 0.0)              # no faces: no normal: black
        assert entry(rep, "Loose")["leave_out"]["vertices_invalid"] == 3
        assert any("3 vertex(es) without a normal" in w for w in rep["warnings"]), rep["warnings"]


def test_zero_length_normals_of_a_double_sided_quad(P):
    """Two coincident faces of opposite winding: every vertex normal sums to zero.
    Smooth: no crash; zero transfer, black, every vertex counted and warned about.
    Flat (as built): each face corner has its own face's normal (the CORNER layout,
    core.corners), so each side is lit from the side it faces, as Cycles shades
    both: 1 under a constant world of 1, shadowed too (the other face shares the
    vertices, so it neither blocks nor counts as a surface lying on it)."""
    verts = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    obj = link(P, "TwoSided", pydata_mesh("TwoSided", verts, [], [(0, 1, 2, 3), (3, 2, 1, 0)]))
    n = np.array([v.vector[:] for v in obj.data.vertex_normals]) if hasattr(obj.data, "vertex_normals") \
        else np.array([v.normal[:] for v in obj.data.vertices])
    assert np.abs(n).max() < 1e-6                                   # the case itself
    constant_world(P.scene)
    for mode in ('UNSHADOWED', 'SHADOWED'):
        rep = bake(P, [obj], mode=mode, order=3, rays=16)
        assert entry(rep, "TwoSided")["domain"] == 'CORNER'
        np.testing.assert_allclose(relit(obj), 1.0, atol=2e-6)
        assert entry(rep, "TwoSided")["leave_out"]["vertices_invalid"] == 0
    obj.data.shade_smooth()
    for mode in ('UNSHADOWED', 'SHADOWED'):
        rep = bake(P, [obj], mode=mode, order=3, rays=16)
        np.testing.assert_array_equal(relit(obj), 0.0)
        assert np.all(np.isfinite(stored_transfer(P, obj)))
        assert entry(rep, "TwoSided")["leave_out"]["vertices_invalid"] == 4


def test_ngons_convex_and_concave(P, tmp_path):
    """An octagon and a concave 12-gon (a star) are triangulated by Blender: under the
    linear world a + b z an upward planar n-gon relights to a + 2b/3 exactly, and
    its coplanar triangles never shadow each other."""
    linear_world(P, tmp_path)
    ang = np.arange(8) * 2 * np.pi / 8
    octagon = [(math.cos(a), math.sin(a), 0.0) for a in ang]
    ang = np.arange(12) * 2 * np.pi / 12
    star = [((1.0 if k % 2 == 0 else 0.35) * math.cos(a), (1.0 if k % 2 == 0 else 0.35) * math.sin(a), 0.0)
            for k, a in enumerate(ang)]
    objs = [link(P, "Octagon", pydata_mesh("Octagon", octagon, [], [tuple(range(8))])),
            link(P, "Star", pydata_mesh("Star", star, [], [tuple(range(12))]), location=(3, 0, 0))]
    assert [len(o.data.polygons[0].vertices) for o in objs] == [8, 12]
    for mode in ('UNSHADOWED', 'SHADOWED'):
        bake(P, objs, mode=mode, order=3, rays=32, leave_out=False, suns='OFF')
        for o in objs:
            np.testing.assert_allclose(relit(o), A + 2 * B_ / 3, rtol=1e-5)


def test_non_manifold_edges(P, ext):
    """Three flat fins sharing one edge (a non-manifold edge), at 120 degrees about
    it: bakes per corner; under a constant world of 1 each corner's relit value is
    its visible fraction, in [0, 1], within 5% of a Cycles CORNER bake (128 spp),
    and the corners on the shared edge, each facing the next fin (120 degrees of
    open wedge: 0.75 of the sky were the fins infinite), see less than the free fin
    tips, by at least 0.05 in both."""
    verts = [(0, 0, 0), (0, 0, 1),                     # the shared edge
             (1, 0, 0.5), (-0.5, 0.866, 0.5), (-0.5, -0.866, 0.5)]
    obj = link(P, "Fins", pydata_mesh("Fins", verts, [], [(0, 1, 2), (1, 0, 3), (0, 1, 4)]))
    constant_world(P.scene)
    rep = bake(P, [obj], mode='SHADOWED', order=3, rays=256, suns='OFF')
    values = relit(obj)[:, 0]
    assert np.all(np.isfinite(values))
    assert values.min() >= 0.0 and values.max() <= 1.0 + 1e-5
    assert entry(rep, "Fins")["rays_cast"] > 0
    assert obj.data.color_attributes["prt_relit"].domain == 'CORNER' and len(values) == 9
    ref = module(ext, "references").cycles_bake(P.scene, [obj], samples=128, domain='CORNER')["Fins"][:, 0]
    on_edge = np.array([loop.vertex_index < 2 for loop in obj.data.loops])
    print(f"\nfins: shared edge {values[on_edge].mean():.3f} (Cycles {ref[on_edge].mean():.3f}), "
          f"tips {values[~on_edge].mean():.3f} (Cycles {ref[~on_edge].mean():.3f}), "
          f"{rel_rmse(values, ref):.2%}")
    assert rel_rmse(values, ref) < 0.05
    for v in (values, ref):
        assert v[on_edge].max() < v[~on_edge].min() - 0.05


def test_flipped_normals_are_lit_from_the_side_they_face(P, tmp_path):
    """A ground grid wound clockwise has its normals down: it relights to a - 2b/3
    (light from below), the same grid wound counter-clockwise to a + 2b/3."""
    linear_world(P, tmp_path)
    up = link(P, "Up", grid_mesh("Up", 1.0, 4))
    down = link(P, "Down", grid_mesh("Down", 1.0, 4, flip=True), location=(5, 0, 0))
    bake(P, [up, down], mode='SHADOWED', order=3, rays=32, suns='OFF')
    np.testing.assert_allclose(relit(up), A + 2 * B_ / 3, rtol=1e-5)
    np.testing.assert_allclose(relit(down), A - 2 * B_ / 3, rtol=1e-5)


@pytest.mark.parametrize("scale", [(-1, 1, 1), (1, -2, 1), (-1, -1, -1)])
def test_negative_scale_keeps_normals_outward(P, tmp_path, scale):
    """A mirrored (negative-scale) sphere: world normals stay outward, so under the
    linear world a + b x each vertex relights to a + (2/3) b n_x with n the outward
    direction from the centre (within the vertex normals' own deviation from radial),
    and the lone mirrored sphere shows no self-shadow."""
    linear_world(P, tmp_path, axis=0)
    obj = link(P, "Mirrored", sphere_mesh("Mirrored", 32, 16), (1, 2, 3), scale)
    bake(P, [obj], mode='SHADOWED', order=3, rays=32, leave_out=False, suns='OFF')
    p = world_positions(obj) - np.array([1.0, 2.0, 3.0])
    n = p / np.linalg.norm(p, axis=1)[:, None]
    if scale[1] != 1:           # an ellipsoid: the normal is the gradient of the implicit form
        g = p / np.array(scale, dtype=float) ** 2
        n = g / np.linalg.norm(g, axis=1)[:, None]
    exact = A + 2 * B_ / 3 * n[:, 0]
    got = relit(obj)[:, 0]
    assert rel_rmse(got, exact) < 0.01, rel_rmse(got, exact)
    # facing +X (towards the bright side) is brighter than facing -X: not inverted
    assert got[np.argmax(n[:, 0])] > got[np.argmin(n[:, 0])] + B_


def test_zero_scale_is_refused(P):
    constant_world(P.scene)
    obj = link(P, "Flat", sphere_mesh("Flat"), scale=(1, 1, 0))
    before = snapshot(obj.data)
    with pytest.raises(P.PRTError, match="zero scale"):
        bake(P, [obj], mode='UNSHADOWED', order=2)
    assert snapshot(obj.data) == before


# --- linked duplicates ------------------------------------------------------------

def test_linked_duplicates_bake_apart_after_make_single_user(P, tmp_path):
    """Two objects of one mesh are refused (test_extension); after the fix the
    message names (Make Single User, Object & Data) both bake, and their transfer
    differs where their surroundings do: the twin next to a wall is darker on that
    side, the free one not."""
    sky_world(P, tmp_path)
    mesh = sphere_mesh("Shared", 16, 8)
    a = link(P, "A", mesh, (0, 0, 0))
    b = link(P, "B", mesh, (6, 0, 0))
    wall = link(P, "Wall", grid_mesh("Wall", 2.0, 3), (7.2, 0, 0))
    wall.rotation_euler = (0, math.pi / 2, 0)
    with pytest.raises(P.errors.BakeInputError, match="Make Single User"):
        bake(P, [a, b], mode='SHADOWED', order=3, rays=32)
    select([a, b])
    bpy.ops.object.make_single_user(type='SELECTED_OBJECTS', object=True, obdata=True)
    assert a.data is not b.data
    bake(P, [a, b], mode='SHADOWED', order=3, rays=32)
    ta, tb = stored_transfer(P, a), stored_transfer(P, b)
    assert np.abs(ta - tb).max() > 0.1 * np.abs(ta).max()
    side = np.argmax([v.co.x for v in a.data.vertices])          # the vertex facing +X (the wall)
    assert relit(b)[side, 0] < 0.9 * relit(a)[side, 0]
    # and each is what it would be baked alone with its own mesh: B's own bake again
    before = relit(b)
    bake(P, [b], mode='SHADOWED', order=3, rays=32, skip_unchanged=False)
    np.testing.assert_array_equal(relit(b), before)


# --- modifiers --------------------------------------------------------------------

def sort_elements_group():
    """Geometry Nodes: Sort Elements (points by x): same vertex count, other order."""
    ng = bpy.data.node_groups.new("Sort", 'GeometryNodeTree')
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    gi, go = ng.nodes.new('NodeGroupInput'), ng.nodes.new('NodeGroupOutput')
    srt = ng.nodes.new('GeometryNodeSortElements')
    srt.domain = 'POINT'
    pos, sep = ng.nodes.new('GeometryNodeInputPosition'), ng.nodes.new('ShaderNodeSeparateXYZ')
    ng.links.new(pos.outputs[0], sep.inputs[0])
    key = next(s for s in srt.inputs if s.name in ("Sort Weight", "Sort Key"))
    ng.links.new(sep.outputs['X'], key)
    ng.links.new(gi.outputs[0], srt.inputs['Geometry'])
    ng.links.new(srt.outputs['Geometry'], go.inputs[0])
    return ng


# Topology-changing modifiers are baked on the evaluated mesh: tests/test_modifiers.py.


def test_vertex_preserving_modifiers_bake_the_evaluated_mesh(P, tmp_path):
    """Triangulate (new edges, same vertices) and a Displace that moves the sphere
    up by 2: both bake, with the transfer of the evaluated surface (under the
    linear world a + b z: a + (2/3) b n_z at the evaluated normals)."""
    linear_world(P, tmp_path)
    obj = link(P, "Tri", sphere_mesh("Tri", 24, 12))
    obj.modifiers.new("Triangulate", 'TRIANGULATE')
    disp = obj.modifiers.new("Up", 'DISPLACE')
    disp.direction = 'Z'
    disp.strength = 2.0           # no texture: every vertex moves by strength * (1 - 0.5) = 1
    bake(P, [obj], mode='UNSHADOWED', order=3, suns='OFF')
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg).data
    n = np.array([v.normal[:] for v in ev.vertices])
    np.testing.assert_allclose(relit(obj)[:, 0], A + 2 * B_ / 3 * n[:, 2], rtol=1e-5, atol=1e-6)
    z = np.array([v.co.z for v in ev.vertices]) - np.array([v.co.z for v in obj.data.vertices])
    assert np.allclose(z, z[0]) and abs(z[0]) > 0.5            # the displaced mesh was used


# --- large meshes -----------------------------------------------------------------

def test_100k_vertex_unshadowed_bake_and_relight_are_exact(P):
    """About 100k vertices, UNSHADOWED, constant world: bake and relight give albedo
    x constant to float32 precision (benchmarks/bench_large_mesh.py does 1M and
    measures time and memory)."""
    rgb, albedo = np.array([0.5, 1.0, 2.0]), np.array([0.2, 0.4, 0.8])
    constant_world(P.scene, tuple(rgb))
    me = fast_uv_sphere("Big", 400, 250)
    assert me.validate() is False             # nothing to fix: a valid mesh
    obj = link(P, "Big", me)
    diffuse_material(obj, albedo, "Diffuse")
    nv = len(obj.data.vertices)
    assert nv > 99_000
    rep = bake(P, [obj], mode='UNSHADOWED', order=5)
    np.testing.assert_allclose(relit(obj), np.broadcast_to(albedo * rgb, (nv, 3)), rtol=2e-6)
    constant_world(P.scene, tuple(2 * rgb))
    P.relight_job.relight_objects(P.scene, [obj])
    np.testing.assert_allclose(relit(obj), np.broadcast_to(2 * albedo * rgb, (nv, 3)), rtol=2e-6)
    assert entry(rep, "Big")["vertices"] == nv


# --- property: random small meshes --------------------------------------------------

_mag = st.floats(-30, 30).map(lambda e: 10.0 ** e)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), nverts=st.integers(3, 24), nfaces=st.integers(1, 12),
       order=st.integers(1, 6), mode=st.sampled_from(['UNSHADOWED', 'SHADOWED']),
       colour=st.tuples(_mag, _mag, _mag), coords=st.sampled_from([1e-3, 1.0, 1e3]),
       far=st.sampled_from([0.0, 1e4]))
def test_property_random_small_meshes(P, tmp_path, seed, nverts, nfaces, order, mode, colour, coords, far):
    """Random vertex soups (coincident points, slivers, duplicate and opposite faces)
    under worlds of magnitude 1e-30 .. 1e30: either a finite, non-negative bake, or
    a clear BakeInputError and an unchanged mesh."""
    bpy.ops.wm.read_homefile(use_empty=True)
    P.scene = bpy.context.scene
    rng = np.random.default_rng(seed)
    verts = rng.normal(size=(nverts, 3)) * coords
    verts[rng.random(nverts) < 0.2] = verts[0]                       # coincident vertices
    faces = [tuple(int(i) for i in rng.choice(nverts, size=int(rng.integers(3, min(nverts, 6) + 1)),
                                              replace=False)) for _ in range(nfaces)]
    me = bpy.data.meshes.new("Soup")
    me.from_pydata(verts.tolist(), [], faces)
    me.validate()
    me.update()
    obj = link(P, "Soup", me, location=(far, 0, 0))
    img = np.empty((8, 16, 3), np.float32)
    img[:] = np.asarray(colour, dtype=np.float32)
    img *= (10.0 ** rng.uniform(-2, 2, size=(8, 16, 1))).astype(np.float32)
    path = tmp_path / f"soup_{seed}.exr"
    hdri.write_exr(path, img)
    image_world(P.scene, bpy.data.images.load(str(path), check_existing=False))
    before = snapshot(obj.data)
    try:
        rep = bake(P, [obj], mode=mode, order=order, rays=8)
    except P.PRTError as exc:
        assert str(exc)
        assert snapshot(obj.data) == before
        return
    finally:
        P.cache.clear_all()
    values = relit(obj)
    assert np.all(np.isfinite(values)) and values.min() >= 0.0
    assert np.all(np.isfinite(stored_transfer(P, obj)))
    assert entry(rep, "Soup")["vertices"] == len(me.vertices)
