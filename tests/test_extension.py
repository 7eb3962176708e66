"""The extension end to end: operators headless, storage, bad input, save/reload."""
import numpy as np
import pytest

from blender_helpers import constant_world, delete_first_vertex, relit_colors, select_only, snapshot, uv_sphere


@pytest.fixture
def bpy_mod(ext):
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy


def test_register_twice_and_unregister(ext, bpy_mod):
    ext.register()
    ext.register()
    assert hasattr(bpy_mod.ops.prt, "bake")
    ext.unregister()
    assert not hasattr(bpy_mod.types.Scene, "prt_lighting")
    ext.register()
    assert hasattr(bpy_mod.types.Scene, "prt_lighting")


def test_unshadowed_constant_world_is_albedo_times_constant(bpy_mod):
    bpy = bpy_mod
    scene = bpy.context.scene
    constant_world(scene, (0.5, 1.0, 2.0), strength=1.5)
    obj = uv_sphere(color=(0.2, 0.4, 0.8))
    # No specular layer: the diffuse albedo is exactly the Base Color (Cycles agrees).
    bsdf = next(n for n in obj.active_material.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    select_only(bpy.context, [obj])
    bpy.ops.prt.bake(mode='UNSHADOWED', order=3)
    relit = relit_colors(obj.data)
    expected = np.array([0.2 * 0.5, 0.4 * 1.0, 0.8 * 2.0]) * 1.5
    np.testing.assert_allclose(relit, np.broadcast_to(expected, relit.shape), rtol=1e-5)


def test_bake_stores_transfer_and_metadata_and_keeps_user_colors_first(bpy_mod):
    bpy = bpy_mod
    constant_world(bpy.context.scene)
    obj = uv_sphere()
    own = obj.data.color_attributes.new("Paint", 'BYTE_COLOR', 'CORNER')
    obj.data.color_attributes.active_color = own
    select_only(bpy.context, [obj])
    bpy.ops.prt.bake(mode='UNSHADOWED', order=5)
    names = [a.name for a in obj.data.color_attributes]
    ours = ["prt_relit", "prt_irradiance"] + [f".prt_transfer_{i:02d}" for i in range(0, 25, 4)]
    assert [n for n in names if n != "Paint"] == ours
    # Blender 5.1+ lists in creation order (Paint first); up to 5.0 it groups by
    # domain, so the CORNER Paint follows the POINT attributes (compat doc).
    assert names.index("Paint") in (0, len(names) - 1)
    assert all(a.domain == 'POINT' and a.data_type == 'FLOAT_COLOR'
               for a in obj.data.color_attributes if a.name in ours)
    import json
    meta = json.loads(obj.data["_prt_lighting"])
    assert (meta["order"], meta["mode"], meta["format_version"]) == (5, "UNSHADOWED", 1)
    assert meta["fingerprint"] and meta["original_active"] == "Paint"


@pytest.mark.parametrize("case", ["no_world", "missing_image", "nothing_selected", "no_mesh", "no_faces",
                                  "order_too_high", "order_zero", "no_rays"])
def test_bad_input_errors_and_changes_nothing(bpy_mod, case, tmp_path):
    bpy = bpy_mod
    scene = bpy.context.scene
    constant_world(scene)
    obj = uv_sphere()
    select_only(bpy.context, [obj])
    kwargs = {"mode": 'SHADOWED', "order": 3, "rays": 16}
    if case == "no_world":
        scene.world = None
    elif case == "missing_image":
        world = scene.world
        nt = world.node_tree
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        img = bpy.data.images.new("gone", 8, 4, float_buffer=True)
        img.source = 'FILE'
        img.filepath = str(tmp_path / "does_not_exist.exr")
        env.image = img
        bg = next(n for n in nt.nodes if n.type == 'BACKGROUND')
        nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    elif case == "nothing_selected":
        select_only(bpy.context, [])
    elif case == "no_mesh":
        empty = bpy.data.objects.new("Empty", None)
        scene.collection.objects.link(empty)
        select_only(bpy.context, [empty])
    elif case == "no_faces":
        me = bpy.data.meshes.new("Loose")
        me.from_pydata([(0, 0, 0), (1, 0, 0)], [(0, 1)], [])
        loose = bpy.data.objects.new("Loose", me)
        scene.collection.objects.link(loose)
        obj = loose
        select_only(bpy.context, [loose])
    elif case == "order_too_high":
        kwargs["order"] = 65
    elif case == "order_zero":
        kwargs["order"] = 0
    elif case == "no_rays":
        kwargs["rays"] = 0
    before = snapshot(obj.data)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.prt.bake(**kwargs)
    message = str(info.value)
    expected = {"no_world": "no world", "missing_image": "does_not_exist.exr",
                "nothing_selected": "Nothing is selected", "no_mesh": "No mesh",
                "no_faces": "no faces", "order_too_high": "bytes", "order_zero": "at least 1",
                "no_rays": "Rays per vertex"}[case]
    assert expected.lower() in message.lower(), message
    assert snapshot(obj.data) == before


def test_save_reload_relight_without_bake(bpy_mod, tmp_path):
    bpy = bpy_mod
    scene = bpy.context.scene
    constant_world(scene, (1.0, 1.0, 1.0))
    obj = uv_sphere()
    select_only(bpy.context, [obj])
    bpy.ops.prt.bake(mode='UNSHADOWED', order=3)
    path = str(tmp_path / "baked.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    scene = bpy.context.scene
    bg = next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value = 3.0
    bpy.ops.prt.relight()
    np.testing.assert_allclose(relit_colors(bpy.data.objects["Sphere"].data), 3.0, rtol=1e-5)


def test_relight_refuses_stale_topology(bpy_mod):
    bpy = bpy_mod
    constant_world(bpy.context.scene)
    obj = uv_sphere()
    select_only(bpy.context, [obj])
    bpy.ops.prt.bake(mode='UNSHADOWED', order=2)
    delete_first_vertex(obj)
    with pytest.raises(RuntimeError, match="re-bake"):
        bpy.ops.prt.relight()


def test_toggle_and_clear_restore_exactly(bpy_mod):
    bpy = bpy_mod
    constant_world(bpy.context.scene)
    obj = uv_sphere()
    own = obj.data.color_attributes.new("Paint", 'FLOAT_COLOR', 'POINT')
    obj.data.color_attributes.active_color = own
    before = snapshot(obj.data)
    select_only(bpy.context, [obj])
    bpy.ops.prt.bake(mode='UNSHADOWED', order=3)
    ca = obj.data.color_attributes
    assert ca.active_color_name == "prt_relit"
    bpy.ops.prt.toggle()
    assert ca.active_color_name == "Paint" and ca[ca.render_color_index].name == "Paint"
    bpy.ops.prt.toggle()
    assert ca.active_color_name == "prt_relit" and ca[ca.render_color_index].name == "prt_relit"
    bpy.ops.prt.clear()
    assert snapshot(obj.data) == before


def test_linked_duplicates_are_refused_with_a_fix(bpy_mod):
    bpy = bpy_mod
    scene = bpy.context.scene
    constant_world(scene)
    obj = uv_sphere()
    twin = bpy.data.objects.new("Twin", obj.data)
    scene.collection.objects.link(twin)
    twin.location = (3, 0, 0)
    select_only(bpy.context, [obj])
    before = snapshot(obj.data)
    with pytest.raises(RuntimeError, match="Make Single User"):
        bpy.ops.prt.bake(mode='UNSHADOWED', order=2)
    assert snapshot(obj.data) == before


def test_undo_after_bake_restores_the_mesh(bpy_mod):
    bpy = bpy_mod
    constant_world(bpy.context.scene)
    obj = uv_sphere()
    select_only(bpy.context, [obj])
    bpy.ops.ed.undo_push(message="before bake")
    before = snapshot(obj.data)
    bpy.ops.prt.bake(mode='UNSHADOWED', order=3)
    # In background mode Blender does not push the operator's undo step (the UI
    # does, because of bl_options UNDO); push it here as the UI would.
    bpy.ops.ed.undo_push(message="Bake PRT")
    assert "prt_relit" in bpy.data.objects["Sphere"].data.color_attributes
    bpy.ops.ed.undo()
    assert snapshot(bpy.data.objects["Sphere"].data) == before


def test_cancelled_job_writes_nothing(ext, bpy_mod):
    """The modal operator's Esc closes the job's step generator before commit."""
    bpy = bpy_mod
    constant_world(bpy.context.scene)
    obj = uv_sphere()
    plane_me = bpy.data.meshes.new("P")
    plane_me.from_pydata([(-2, -2, -1), (2, -2, -1), (2, 2, -1), (-2, 2, -1)], [], [(0, 1, 2, 3)])
    plane = bpy.data.objects.new("P", plane_me)
    bpy.context.scene.collection.objects.link(plane)
    before = [snapshot(obj.data), snapshot(plane_me)]
    job = ext.bake.job.BakeJob(bpy.context, [obj, plane],
                               ext.bake.settings.BakeSettings(mode='SHADOWED', order=3, rays=16, chunk=32))
    steps = job.steps()
    fractions = [next(steps)[0] for _ in range(4)]
    assert 0.0 <= fractions[-1] < 1.0 and fractions == sorted(fractions)
    steps.close()
    assert [snapshot(obj.data), snapshot(plane_me)] == before


def test_failure_mid_bake_writes_nothing(ext, bpy_mod, monkeypatch):
    bpy = bpy_mod
    transfer = ext.core.transfer
    constant_world(bpy.context.scene)
    a = uv_sphere("A")
    b = uv_sphere("B", location=(3, 0, 0))
    select_only(bpy.context, [a, b])
    before = [snapshot(a.data), snapshot(b.data)]
    real = transfer.shadowed_transfer
    calls = {"n": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 1:          # the first object succeeds, the second fails
            raise MemoryError("simulated failure mid-bake")
        return real(*args, **kwargs)

    monkeypatch.setattr(transfer, "shadowed_transfer", failing)
    with pytest.raises(RuntimeError, match="simulated failure"):
        bpy.ops.prt.bake(mode='SHADOWED', order=2, rays=8)
    assert [snapshot(a.data), snapshot(b.data)] == before
