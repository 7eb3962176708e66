"""Modifiers stay live (issue 15): topology-changing modifiers are baked on the
evaluated mesh and shown through the "PRT Lighting" Geometry Nodes modifier
(blender/evaluated.py, docs/meshes.md).

The references are closed forms: under the linear world a + b z every normal N
relights to a + (2/3) b N_z (test_geometry_extreme), so the evaluated mesh's
``prt_relit`` must equal that at the *evaluated* normals, item by item; any
mix-up of items (a wrong index, a wrong domain) shows.
"""
import numpy as np
import pytest

from blender_helpers import module, relit_colors, select_only
from test_geometry_extreme import A, B_, bm_mesh, linear_world, sort_elements_group, sphere_mesh

bpy = pytest.importorskip("bpy")
import bmesh  # noqa: E402


@pytest.fixture
def P(ext):
    bpy.ops.wm.read_homefile(use_empty=True)
    ns = type("P", (), {})()
    for name in ("job", "settings", "relight_job", "world", "storage", "geometry", "live", "targets",
                 "evaluated", "parts", "demo_scene"):
        setattr(ns, name, module(ext, name))
    ns.hdri = module(ext, "core.hdri")
    ns.ext = ext
    module(ext, "cache").clear_all()
    ns.scene = bpy.context.scene
    return ns


def link(P, name, mesh, location=(0, 0, 0)):
    obj = bpy.data.objects.new(name, mesh)
    P.scene.collection.objects.link(obj)
    obj.location = location
    return obj


def flat_cube(name, size=1.0):
    return bm_mesh(name, lambda bm: bmesh.ops.create_cube(bm, size=size), smooth=False)


def evaluated(obj):
    return obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data


def evaluated_relit(obj):
    """(values, domain) of prt_relit on the evaluated mesh: what Cycles and Eevee render."""
    mesh = evaluated(obj)
    attr = mesh.attributes["prt_relit"]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :3].astype(np.float64), attr.domain


def evaluated_normals_z(mesh, domain):
    if domain == 'CORNER':
        buf = np.empty(len(mesh.loops) * 3, dtype=np.float32)
        mesh.corner_normals.foreach_get("vector", buf)
    else:
        buf = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertex_normals.foreach_get("vector", buf)
    return buf.reshape(-1, 3)[:, 2].astype(np.float64)


def bake(objects, **kw):
    select_only(bpy.context, objects)
    kw.setdefault("suns", 'OFF')
    bpy.ops.prt.bake(**kw)


def modified(P, kind):
    """An object with one topology-changing modifier: (object, evaluated domain)."""
    if kind in ("ARRAY", "BEVEL", "SOLIDIFY"):
        obj = link(P, "Mod", flat_cube("Mod"))
        domain = 'CORNER'
    else:
        obj = link(P, "Mod", sphere_mesh("Mod", 12, 6))
        domain = 'POINT'
    if kind == "SORT":
        obj.modifiers.new("Sorted", 'NODES').node_group = sort_elements_group()
    elif kind == "MULTIRES":
        obj.modifiers.new("Multires", 'MULTIRES')
        bpy.context.view_layer.objects.active = obj
        bpy.ops.object.multires_subdivide(modifier="Multires", mode='CATMULL_CLARK')
    else:
        mod = obj.modifiers.new(kind.title(), kind)
        if kind == "ARRAY":
            mod.count = 3
        elif kind == "MIRROR":
            mod.use_bisect_axis[0] = True
        elif kind == "DECIMATE":
            mod.ratio = 0.5
        elif kind == "SOLIDIFY":
            mod.thickness = 0.2
        elif kind == "BEVEL":
            mod.width = 0.1
    return obj, domain


@pytest.mark.parametrize("kind", ["SUBSURF", "MULTIRES", "MIRROR", "DECIMATE", "SORT", "ARRAY", "BEVEL",
                                  "SOLIDIFY"])
def test_topology_changing_modifiers_bake_the_evaluated_mesh(P, tmp_path, kind):
    linear_world(P, tmp_path)
    obj, domain = modified(P, kind)
    before = len(obj.data.vertices)
    bake([obj], mode='UNSHADOWED', order=3, dering='NONE')
    meta = P.storage.read_meta(obj.data)
    assert meta["store"] == "evaluated" and meta["domain"] == domain and meta["format_version"] == 2
    assert [m.name for m in obj.modifiers][-1] == "PRT Lighting"
    values, got_domain = evaluated_relit(obj)
    mesh = evaluated(obj)
    assert got_domain == domain and len(values) == meta["items"]
    assert len(values) == (len(mesh.loops) if domain == 'CORNER' else len(mesh.vertices))
    np.testing.assert_allclose(values[:, 0], A + 2 * B_ / 3 * evaluated_normals_z(mesh, domain),
                               rtol=1e-5, atol=1e-6)
    # The mesh itself is untouched but for the base-level colours (one per vertex).
    assert len(obj.data.vertices) == before
    assert len(relit_colors(obj.data)) == before
    assert not any(a.name.startswith(".prt_transfer") for a in obj.data.attributes)


def subdivided_sphere(P, tmp_path, levels=1, render_levels=None):
    linear_world(P, tmp_path)
    obj = link(P, "Ball", sphere_mesh("Ball", 12, 6))
    mod = obj.modifiers.new("Subdivision", 'SUBSURF')
    mod.levels = levels
    mod.render_levels = levels if render_levels is None else render_levels
    return obj, mod


def turn_world(P, angle, axis=0):
    """The world's Mapping rotation: ``angle`` about X (axis 0) or Z (axis 2)."""
    mapping = P.live.add_rotation_mapping(P.scene.world)
    euler = [0.0, 0.0, 0.0]
    euler[axis] = angle
    mapping.inputs["Rotation"].default_value = euler


def relight_or_turn_live(P, step, name):
    """Step 0: prt.relight; later steps: Live on and a depsgraph update (the
    handler relights ``name``)."""
    if step == 0:
        bpy.ops.prt.relight()
        return
    P.scene.prt_lighting.live = True
    bpy.context.view_layer.update()         # runs depsgraph_update_post
    ev = P.live.last_event()
    assert ev and not ev.get("error") and name in ev["objects"], ev


def test_relight_and_a_live_turn_follow_on_the_evaluated_mesh(P, tmp_path):
    """Turn the linear world about X: the response becomes a + (2/3) b (N . R^T z)
    at the evaluated normals, after prt.relight and after a live turn alike."""
    obj, _ = subdivided_sphere(P, tmp_path)
    bake([obj], mode='UNSHADOWED', order=3, dering='NONE')
    P.scene.prt_lighting.dering = 'NONE'
    n = np.empty(len(evaluated(obj).vertices) * 3, dtype=np.float32)
    evaluated(obj).vertex_normals.foreach_get("vector", n)
    n = n.reshape(-1, 3).astype(np.float64)
    for step, angle in enumerate((0.7, -1.1)):
        turn_world(P, angle)
        relight_or_turn_live(P, step, obj.name)
        # Mapping (Point) looks the world direction w up at R w: L(w) = a + b (R w)_z
        c, s = np.cos(angle), np.sin(angle)
        axis = np.array([0.0, s, c])                  # R^T z for a rotation about X
        want = A + 2 * B_ / 3 * (n @ axis)
        got, _ = evaluated_relit(obj)
        np.testing.assert_allclose(got[:, 0], want, rtol=1e-5, atol=1e-6)
    P.scene.prt_lighting.live = False


def test_an_evaluated_bake_survives_save_and_reload(P, tmp_path):
    obj, _ = subdivided_sphere(P, tmp_path)
    bake([obj], mode='SHADOWED', order=3, rays=16)
    before, domain = evaluated_relit(obj)
    transfer = P.storage.read_transfer(obj.data)[0]
    path = str(tmp_path / "evaluated.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects["Ball"]
    after, domain_after = evaluated_relit(obj)
    np.testing.assert_array_equal(after, before)
    assert domain_after == domain
    np.testing.assert_array_equal(P.storage.read_transfer(obj.data)[0], transfer)
    select_only(bpy.context, [obj])
    bpy.ops.prt.relight()
    np.testing.assert_allclose(evaluated_relit(obj)[0], before, rtol=1e-6, atol=1e-7)


def test_editing_the_modifier_flags_the_bake_stale(P, tmp_path):
    """Another Subdivision level after the bake: relight refuses and writes nothing,
    the panel says re-bake, and the render shows the base-level colours (what the
    mesh's own prt_relit gives through the modifiers), never scrambled items.  A
    re-bake puts it right."""
    obj, mod = subdivided_sphere(P, tmp_path)
    bake([obj], mode='UNSHADOWED', order=3, dering='NONE')
    from test_ui import draw

    def panel_lines():
        select_only(bpy.context, [obj])
        return [e[1] for e in draw(P.ext.panels.object_data.PRT_PT_object_data, bpy.context)
                if e[0] == "label"]
    assert any(t.startswith("On the evaluated mesh") for t in panel_lines())
    mod.levels = 2
    with pytest.raises(RuntimeError, match="re-bake"):
        bpy.ops.prt.relight()
    assert any("re-bake" in t for t in panel_lines())
    values, domain = evaluated_relit(obj)
    assert domain == 'POINT' and len(values) == len(evaluated(obj).vertices)
    # the base-level colours, interpolated by the subdivision: within the baked range
    lo, hi = A - 2 * B_ / 3, A + 2 * B_ / 3
    assert values.min() > lo - 1e-6 and values.max() < hi + 1e-6
    bake([obj], mode='UNSHADOWED', order=3, dering='NONE')
    mesh = evaluated(obj)
    np.testing.assert_allclose(evaluated_relit(obj)[0][:, 0],
                               A + 2 * B_ / 3 * evaluated_normals_z(mesh, 'POINT'), rtol=1e-5, atol=1e-6)


def test_other_render_levels_are_warned_about(P, tmp_path):
    obj, _ = subdivided_sphere(P, tmp_path, levels=1, render_levels=2)
    select_only(bpy.context, [obj])
    job = P.job.BakeJob(bpy.context, [obj], P.settings.BakeSettings(mode='UNSHADOWED', order=3))
    rep = job.run()
    assert any("Subdivision" in w and "render" in w for w in rep["warnings"]), rep["warnings"]


def test_clear_removes_the_modifier_and_the_store(P, tmp_path):
    obj, _ = subdivided_sphere(P, tmp_path)
    names = (set(bpy.data.objects.keys()), set(bpy.data.meshes.keys()), set(bpy.data.node_groups.keys()))
    attrs = sorted(a.name for a in obj.data.attributes)
    bake([obj], mode='UNSHADOWED', order=3)
    assert obj.modifiers.get("PRT Lighting") is not None and obj.data.get("_prt_store") is not None
    bake([obj], mode='UNSHADOWED', order=4)        # a second bake (other settings): still one store
    assert len(bpy.data.objects) == len(names[0]) + 1 and len(bpy.data.meshes) == len(names[1]) + 1
    select_only(bpy.context, [obj])
    bpy.ops.prt.clear()
    assert [m.name for m in obj.modifiers] == ["Subdivision"]
    assert (set(bpy.data.objects.keys()), set(bpy.data.meshes.keys()),
            set(bpy.data.node_groups.keys())) == names
    assert sorted(a.name for a in obj.data.attributes) == attrs
    assert "_prt_lighting" not in obj.data and "_prt_store" not in obj.data


def test_applying_the_modifier_and_rebaking_moves_the_bake_onto_the_mesh(P, tmp_path):
    obj, mod = subdivided_sphere(P, tmp_path)
    bake([obj], mode='UNSHADOWED', order=3)
    bpy.context.view_layer.objects.active = obj
    obj.modifiers.remove(obj.modifiers["PRT Lighting"])
    bpy.ops.object.modifier_apply(modifier=mod.name)
    bake([obj], mode='UNSHADOWED', order=3)
    meta = P.storage.read_meta(obj.data)
    assert "store" not in meta and meta["format_version"] == 1
    assert "_prt_store" not in obj.data and not [o for o in bpy.data.objects if o.name.startswith(".PRT")]


def test_cycles_renders_the_evaluated_relit_colours(P, tmp_path):
    """A plane under a Simple subdivision (the topology changes, the surface does
    not) facing +X, filling an orthographic camera, with Use in Material: Cycles'
    pixels are the relit colour, before and after a turn of the world."""
    linear_world(P, tmp_path, axis=0)
    bpy.ops.mesh.primitive_plane_add(size=2.0, rotation=(0.0, np.pi / 2, 0.0))
    plane = bpy.context.object
    mod = plane.modifiers.new("Simple", 'SUBSURF')
    mod.subdivision_type = 'SIMPLE'
    mod.levels = mod.render_levels = 2
    bpy.ops.object.camera_add(location=(5.0, 0.0, 0.0), rotation=(np.pi / 2, 0.0, np.pi / 2))
    cam = bpy.context.object
    cam.data.type = 'ORTHO'
    cam.data.ortho_scale = 1.0
    P.scene.camera = cam
    bake([plane], mode='UNSHADOWED', order=3, dering='NONE')
    P.scene.prt_lighting.dering = 'NONE'
    select_only(bpy.context, [plane])
    bpy.ops.prt.use_in_material()
    r = P.scene.render
    r.engine = 'CYCLES'
    P.scene.cycles.samples = 1
    P.scene.cycles.use_denoising = False
    P.scene.cycles.device = 'CPU'
    r.resolution_x = r.resolution_y = 4
    r.image_settings.file_format = 'OPEN_EXR'
    r.image_settings.color_depth = '32'
    hdri = P.hdri
    seen = []
    for angle in (0.0, 1.0):
        turn_world(P, angle, axis=2)
        bpy.ops.prt.relight()
        want, _ = evaluated_relit(plane)
        assert np.ptp(want, axis=0).max() < 1e-5
        r.filepath = str(tmp_path / f"plane_{angle}.exr")
        bpy.ops.render.render(write_still=True)
        px = hdri.read_exr(r.filepath).reshape(-1, 3).astype(np.float64)
        np.testing.assert_allclose(px, np.broadcast_to(want[0], px.shape), rtol=1e-4)
        seen.append(want[0, 0])
    assert abs(seen[0] - seen[1]) > 0.05
