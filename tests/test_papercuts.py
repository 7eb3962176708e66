"""Papercuts (issue 19) outside the command line: meshes with NaN or infinite
vertices, data linked from a library, and every operator given odd arguments or
an odd scene. Each gives one clear message (an operator: an ERROR report, which
headless is a RuntimeError) and changes nothing; a NaN vertex is left out of the
bake as if deleted, with a warning."""
import numpy as np
import pytest

from blender_helpers import constant_world, diffuse_material, module, relit_colors, select_only, snapshot, \
    uv_sphere
from core import nonfinite as nf


# --- core.nonfinite (numpy only) ------------------------------------------------------

def _cube():
    """The unit cube's 8 corners and its 12 triangles, outward."""
    p = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return p, np.array(tris)


def test_finite_meshes_are_left_as_they_are():
    p, t = _cube()
    assert nf.leave_out(p, t) is None


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_bad_vertex_takes_its_triangles_with_it(bad):
    p, t = _cube()
    p[7, 1] = bad
    out = nf.leave_out(p, t)
    assert out.vertices == 1 and out.bad.tolist() == [False] * 7 + [True]
    assert out.dropped == int((t == 7).any(axis=1).sum()) == 6       # the corner is in 6 triangles
    assert not (out.triangles == 7).any() and np.array_equal(out.triangles, t[out.kept])
    assert np.isfinite(out.points).all() and np.array_equal(out.points[:7], p[:7])
    assert out.points[7].tolist() in p[:7].tolist()                   # a real vertex stands in
    assert sorted(out.around) == sorted(set(t[(t == 7).any(axis=1)].ravel()) - {7})
    assert out.used.tolist() == [True] * 7 + [False]


def test_vertex_normals_are_blenders_angle_weighted_ones():
    p, t = _cube()
    n = nf.vertex_normals(p, t, np.arange(8))
    # By symmetry each corner's normal points away from the centre, whatever the split of
    # its quads into triangles (each face adds pi/2 of angle: its triangles' corners sum to it).
    np.testing.assert_allclose(n, (p - 0.5) / np.linalg.norm(p - 0.5, axis=1)[:, None], atol=1e-12)
    flat = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], dtype=float)
    ft = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    np.testing.assert_allclose(nf.vertex_normals(flat, ft, [1, 2, 3]), [[0, 0, 1]] * 3, atol=1e-12)
    # a vertex without triangles, and one whose only triangle has no area, get zero
    p2 = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 5, 5]], dtype=float)
    np.testing.assert_array_equal(nf.vertex_normals(p2, [[0, 1, 2]], [0, 3]), np.zeros((2, 3)))


# --- NaN and infinite vertices in a bake ---------------------------------------------

bpy = pytest.importorskip("bpy")


def sphere(name, location, pole=None):
    """A UV sphere (8 segments, 5 rings) whose last vertex is its south pole: ``pole``
    None keeps it, "delete" deletes it (with its 8 triangles), a number puts it at x."""
    from blender_helpers import fast_uv_sphere
    me = fast_uv_sphere(name + "Src", 8, 5)
    co = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    faces = [tuple(p.vertices) for p in me.polygons]
    bpy.data.meshes.remove(me)
    if isinstance(pole, str):
        co, faces = co[:-1], [f for f in faces if len(co) - 1 not in f]
    elif pole is not None:
        co[-1, 0] = pole
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(co.tolist(), [], faces)
    for p in mesh.polygons:
        p.use_smooth = True
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    bpy.context.scene.collection.objects.link(obj)
    return obj


def nan_scene(pole):
    """Ground (a grid) with sphere A on it (baked) and sphere C beside it (not baked,
    casts a shadow), both with the same south pole."""
    bpy.ops.wm.read_homefile(use_empty=True)
    constant_world(bpy.context.scene)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=6, y_subdivisions=6, size=4)
    ground = bpy.context.object
    ground.name = "Ground"
    a, c = sphere("A", (0, 0, 1.1), pole), sphere("C", (1.5, 0, 1.1), pole)
    return ground, a, c


def bake(ext, objects, **kw):
    s = module(ext, "settings").BakeSettings(rays=64, order=3, suns='OFF', **kw)
    return module(ext, "job").BakeJob(bpy.context, objects, s).run()


@pytest.fixture(scope="module")
def deleted(ext):
    """The reference: the same scene with the pole vertices deleted."""
    ground, a, _ = nan_scene("delete")
    report = bake(ext, [ground, a])
    return relit_colors(ground.data), relit_colors(a.data), report


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_nan_vertex_is_left_out_as_if_deleted(ext, deleted, bad):
    """Before, one such vertex anywhere took every shadow out of the bake (measured:
    the ground's mean relit value went from 0.845 to 1.0, no shadow at all)."""
    ground_ref, a_ref, report_ref = deleted
    ground, a, _ = nan_scene(bad)
    report = bake(ext, [ground, a])
    np.testing.assert_array_equal(relit_colors(ground.data), ground_ref)   # the shadows are all there
    assert relit_colors(ground.data).mean() < 0.9 * relit_colors(ground.data).max()
    relit = relit_colors(a.data)
    np.testing.assert_array_equal(relit[:-1], a_ref)           # its neighbours' normals as Blender's
    np.testing.assert_array_equal(relit[-1], [0, 0, 0])        # the vertex itself: black, not NaN
    assert report["nonfinite_vertices"] == {"A": {"vertices": 1, "triangles": 8},
                                            "C": {"vertices": 1, "triangles": 8}}
    assert [w for w in report["warnings"] if "NaN" in w] == [
        "'A': 1 vertex(es) with a NaN or infinite coordinate left out (zero transfer: black), with the 8 "
        "triangle(s) that use them (no shadow from those); fix the mesh to have them back",
        "'C': 1 vertex(es) with a NaN or infinite coordinate left out, with the 8 triangle(s) that use "
        "them (no shadow from those); fix the mesh to have them back"]
    assert not [w for w in report["warnings"] if "without a normal" in w]
    assert "nonfinite_vertices" not in report_ref
    stored = [x for x in a.data.color_attributes if "prt" in x.name]
    assert len(stored) > 2
    for attr in stored:                                        # nothing non-finite stored
        buf = np.empty(len(attr.data) * 4, dtype=np.float32)
        attr.data.foreach_get("color", buf)
        assert np.isfinite(buf).all(), attr.name


def test_a_nan_vertex_in_an_interreflected_bake(ext):
    """With bounce light the result equals the deleted-vertex bake within its noise,
    not bit for bit: the bounce's sample streams are numbered by tree vertex, and
    the left-out vertex keeps its row (measured: 0.0067 at most, against 0.027
    between two seeds of the same bake)."""
    results = {}
    for key, pole, seed in (("ref", "delete", 0), ("other seed", "delete", 1), ("nan", np.nan, 0)):
        ground, a, _ = nan_scene(pole)
        report = bake(ext, [ground, a], mode='INTERREFLECTED', seed=seed)
        results[key] = relit_colors(ground.data), relit_colors(a.data)[:33]
    assert report["nonfinite_vertices"]["A"] == {"vertices": 1, "triangles": 8}
    for k in (0, 1):
        noise = np.abs(results["other seed"][k] - results["ref"][k]).max()
        assert np.isfinite(results["nan"][k]).all()
        assert np.abs(results["nan"][k] - results["ref"][k]).max() <= noise, k


def test_an_object_moved_to_nan_is_left_out_or_refused(ext):
    """An occluder whose transform is NaN casts no shadow (warned); a baked object
    with one is refused, nothing written."""
    ground, a, c = nan_scene(None)
    c.location.x = float("nan")
    report = bake(ext, [ground, a])
    assert report["nonfinite_vertices"] == {"C": {"vertices": len(c.data.vertices),
                                                  "triangles": len(c.data.loop_triangles)}}
    a.location.z = float("nan")
    before = snapshot(a.data), snapshot(ground.data)
    select_only(bpy.context, [ground, a])
    n = len(a.data.vertices)
    with pytest.raises(RuntimeError, match=rf"'A': every face has a vertex with a NaN or infinite coordinate "
                                           rf"\({n} of {n} vertices\): fix its mesh or its transform"):
        bpy.ops.prt.bake(rays=8, order=2)
    assert (snapshot(a.data), snapshot(ground.data)) == before


# --- data linked from a library -------------------------------------------------------

@pytest.fixture(scope="module")
def library(ext, tmp_path_factory):
    """lib.blend: a baked sphere "Baked" with material "LibMat", and an unbaked "Plain"."""
    path = tmp_path_factory.mktemp("library") / "lib.blend"
    bpy.ops.wm.read_homefile(use_empty=True)
    constant_world(bpy.context.scene)
    baked = uv_sphere("Baked", segments=8, rings=4)
    diffuse_material(baked, (0.5, 0.5, 0.5), name="LibMat")
    uv_sphere("Plain", segments=8, rings=4, location=(3, 0, 0))
    select_only(bpy.context, [baked])
    bpy.ops.prt.bake(rays=8, order=2)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    return path


def link(path, objects=(), materials=()):
    bpy.ops.wm.read_homefile(use_empty=True)
    constant_world(bpy.context.scene)
    with bpy.data.libraries.load(str(path), link=True) as (_, dst):
        dst.objects, dst.materials = list(objects), list(materials)
    for obj in dst.objects:
        bpy.context.scene.collection.objects.link(obj)
    return dst.objects


def test_a_linked_mesh_is_not_baked(ext, library):
    """Blender keeps a script's changes to linked data in memory but never saves them:
    the bake would be gone after save and reopen, so it is refused."""
    (plain,) = link(library, objects=["Plain"])
    select_only(bpy.context, [plain])
    before = snapshot(plain.data)
    with pytest.raises(RuntimeError, match=r"Mesh 'Sphere.001' of 'Plain': it is linked from the library "
                                           r"'.*lib\.blend', so a bake written there would not be saved"):
        bpy.ops.prt.bake(rays=8, order=2)
    assert snapshot(plain.data) == before


def test_clear_leaves_a_linked_bake(ext, library):
    (baked,) = link(library, objects=["Baked"])
    select_only(bpy.context, [baked])
    before = snapshot(baked.data)
    with pytest.raises(RuntimeError, match="Not cleared, the change would not be saved in this file: 'Baked'"):
        bpy.ops.prt.clear()
    assert snapshot(baked.data) == before


def test_use_in_material_leaves_linked_materials(ext, library):
    link(library, materials=["LibMat"])
    mat = bpy.data.materials["LibMat"]
    obj = uv_sphere("Local", segments=8, rings=4)
    obj.data.materials.append(mat)
    select_only(bpy.context, [obj])
    bpy.ops.prt.bake(rays=8, order=2)
    nodes = sorted(n.name for n in mat.node_tree.nodes)
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}        # a WARNING names it
    assert sorted(n.name for n in mat.node_tree.nodes) == nodes


# --- every operator, odd arguments and odd scenes -------------------------------------

def _scene(world=True, baked=False):
    bpy.ops.wm.read_homefile(use_empty=True)
    if world:
        constant_world(bpy.context.scene)
    obj = uv_sphere("A", segments=8, rings=4)
    select_only(bpy.context, [obj])
    if baked:
        bpy.ops.prt.bake(rays=8, order=2)
    return obj


def _shared():
    obj = _scene()
    twin = bpy.data.objects.new("Twin", obj.data)
    bpy.context.scene.collection.objects.link(twin)
    select_only(bpy.context, [obj, twin])
    return obj


def _edit_mode():
    obj = _scene()
    bpy.ops.object.mode_set(mode='EDIT')
    return obj


def _no_world_after_bake():
    obj = _scene(baked=True)
    bpy.context.scene.world = None
    return obj


def _nothing_selected_after_bake():
    obj = _scene(baked=True)
    select_only(bpy.context, [])
    return obj


OPERATOR_CASES = [
    ("bake", _scene, {"rays": 10 ** 9}, "Rays per vertex must be between 1 and"),
    ("bake", _scene, {"mode": 'INTERREFLECTED', "bounces": 10 ** 6}, "Bounces must be between 0 and"),
    ("bake", _scene, {"auto_order": True, "tolerance": 0.0}, "tolerance must be between 0 and 1"),
    ("bake", _scene, {"noise_target": 1.0}, "noise target must be between 0 and 1"),
    ("bake", _scene, {"sun_rays": 0}, "Sun rays per vertex must be between 1 and"),
    ("bake", _shared, {}, "Make Single User"),
    ("bake", _edit_mode, {}, "'A' is in Edit Mode; leave Edit Mode before baking"),
    ("relight", _scene, {}, "No baked mesh among the objects: bake first"),
    ("relight", _no_world_after_bake, {}, "has no world"),
    ("toggle", _scene, {}, "No baked mesh in the scene: bake first"),
    ("clear", _scene, {}, "No baked mesh selected"),
    ("clear", _nothing_selected_after_bake, {}, "No baked mesh selected"),
    ("use_in_material", _scene, {}, "No baked mesh is selected: bake first"),
    ("use_in_material", _scene, {"remove": True}, "No baked mesh is selected: bake first"),
    ("add_world_rotation", _scene, {}, "The world has no Environment Texture"),
    ("add_world_rotation", lambda: _scene(world=False), {}, "The scene has no world: add one"),
]


@pytest.mark.parametrize("op, setup, kwargs, message", OPERATOR_CASES,
                         ids=[f"{c[0]}-{c[1].__name__}-{'-'.join(c[2]) or 'defaults'}" for c in OPERATOR_CASES])
def test_operators_refuse_clearly_and_change_nothing(ext, op, setup, kwargs, message):
    obj = setup()
    world = bpy.context.scene.world
    nodes = sorted(n.name for n in world.node_tree.nodes) if world and world.node_tree else None
    before = snapshot(obj.data)
    try:
        with pytest.raises(RuntimeError, match=message.replace("(", r"\(")):
            getattr(bpy.ops.prt, op)(**kwargs)
        assert snapshot(obj.data) == before         # (in Edit Mode too, before it is left)
    finally:
        if bpy.context.object is not None and bpy.context.object.mode == 'EDIT':
            bpy.ops.object.mode_set(mode='OBJECT')
    if nodes is not None:
        assert sorted(n.name for n in world.node_tree.nodes) == nodes


@pytest.fixture(autouse=True)
def _fresh_file_after(ext):
    yield
    bpy.ops.wm.read_homefile(use_empty=True)
