"""The world render's bookkeeping (blender/world_tree.py, world_render.py; issue
14): the fingerprint and the map cache, the factored turn, Light Path worlds,
camera-dependent nodes, errors, clutter, live relighting and the bake report.

The worlds here are small (16 x 32 EXRs written by the test, procedural nodes)
so that each render is cheap; tests/test_world_render.py checks the families
against Cycles bakes.
"""
import json
import math
import os

import numpy as np
import pytest

from blender_helpers import diffuse_material, module, modules, relit_colors, select_only, snapshot, uv_sphere

bpy = pytest.importorskip("bpy")


@pytest.fixture(scope="module")
def M(ext):
    return modules(ext, "world", "world_render", "world_tree", "compat", "storage", "live", "properties",
                   "worlds", "job", "settings", "core.hdri", "core.projection", "core.rotation")


@pytest.fixture
def scene(ext, M):
    bpy.ops.wm.read_homefile(use_empty=True)
    module(ext, "cache").clear_all()
    return bpy.context.scene


def band_limited_exr(M, path, seed=0, H=16, W=32):
    """A smooth, positive map (order-3 SH sampled on the grid): rendering it and
    projecting the file agree closely."""
    rng = np.random.default_rng(seed)
    c = rng.normal(scale=0.1, size=(9, 3))
    c[0] = 2.0 * np.sqrt(4.0 * np.pi) * np.array([1.0, 0.8, 0.6])
    img = M.projection.reconstruct(c, M.projection.equirect_directions(H, W)).astype(np.float32)
    M.hdri.write_exr(str(path), img)
    return bpy.data.images.load(str(path), check_existing=False)


def graded_world(M, scene, image, turn=(0.0, 0.0, 0.0)):
    """Texture Coordinate > Mapping > Environment > Gamma (1) > Background: the
    image unchanged, but not the direct chain, so rendered."""
    world, tree, bg, _ = M.worlds.new_world(scene, "Graded")
    coord = tree.nodes.new("ShaderNodeTexCoord")
    mapping = tree.nodes.new("ShaderNodeMapping")
    mapping.inputs["Rotation"].default_value = turn
    env = tree.nodes.new("ShaderNodeTexEnvironment")
    env.image = image
    gamma = tree.nodes.new("ShaderNodeGamma")
    gamma.inputs["Gamma"].default_value = 1.0
    tree.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    tree.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    tree.links.new(env.outputs["Color"], gamma.inputs["Color"])
    tree.links.new(gamma.outputs["Color"], bg.inputs["Color"])
    return world, {"tree": tree, "mapping": mapping, "environment": env, "gamma": gamma,
                   "background": bg, "coord": coord}


def unfactor(tree, into):
    """Make a tree's turn impossible to factor out without changing its colours:
    a Noise Texture reading the direction itself, mixed in at factor 0."""
    noise = tree.nodes.new("ShaderNodeTexNoise")
    mix = tree.nodes.new("ShaderNodeMix")
    mix.data_type = 'RGBA'
    mix.inputs["Factor"].default_value = 0.0
    src = into.links[0].from_socket
    tree.links.new(src, mix.inputs[6])
    tree.links.new(noise.outputs["Color"], mix.inputs[7])
    tree.links.new(mix.outputs[2], into)


def node_group(name, output, socket_type):
    """A shader node group with one output socket: (group, its Group Output node)."""
    group = bpy.data.node_groups.new(name, "ShaderNodeTree")
    if hasattr(group, "interface"):                 # 4.0 and later
        group.interface.new_socket(output, in_out='OUTPUT', socket_type=socket_type)
    else:
        group.outputs.new(socket_type, output)
    return group, group.nodes.new("NodeGroupOutput")


def rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(b).max())


def test_unchanged_world_is_not_rendered_again(scene, M, tmp_path):
    image = band_limited_exr(M, tmp_path / "a.exr")
    world, n = graded_world(M, scene, image)
    count = M.world_render.render_count()
    c1, i1 = M.world.world_lighting(scene, 3, dering="NONE")
    assert i1["path"] == "render" and not i1["render"]["cache_hit"]
    assert M.world_render.render_count() == count + 1
    # Unchanged (projection cache off: only the map cache answers).
    c2, i2 = M.world.world_lighting(scene, 3, dering="NONE", cache=False)
    assert i2["render"]["cache_hit"] and M.world_render.render_count() == count + 1
    np.testing.assert_array_equal(c1, c2)
    # Layout, selection and labels do not count.
    n["gamma"].location.x += 120.0
    n["gamma"].select = not n["gamma"].select
    n["gamma"].label = "grade"
    M.world.world_lighting(scene, 3, dering="NONE", cache=False)
    assert M.world_render.render_count() == count + 1
    # A value, a link, the image file: rendered again, and it shows.
    n["gamma"].inputs["Gamma"].default_value = 2.0
    c3, _ = M.world.world_lighting(scene, 3, dering="NONE", cache=False)
    assert M.world_render.render_count() == count + 2 and rel(c3, c1) > 0.1
    n["tree"].links.new(n["environment"].outputs["Color"], n["background"].inputs["Color"])
    n["tree"].links.new(n["gamma"].outputs["Color"], n["background"].inputs["Strength"])
    M.world.world_lighting(scene, 3, dering="NONE", cache=False)
    assert M.world_render.render_count() == count + 3
    n["tree"].links.new(n["gamma"].outputs["Color"], n["background"].inputs["Color"])
    n["background"].inputs["Strength"].default_value = 1.0
    for link in list(n["background"].inputs["Strength"].links):
        n["tree"].links.remove(link)
    n["gamma"].inputs["Gamma"].default_value = 1.0
    c4, i4 = M.world.world_lighting(scene, 3, dering="NONE", cache=False)
    assert i4["render"]["cache_hit"] and M.world_render.render_count() == count + 3   # as at first
    np.testing.assert_array_equal(c4, c1)
    M.hdri.write_exr(image.filepath, 2.0 * M.hdri.read_exr(image.filepath))
    st = os.stat(image.filepath)
    os.utime(image.filepath, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    image.reload()
    c5, i5 = M.world.world_lighting(scene, 3, dering="NONE", cache=False)
    assert not i5["render"]["cache_hit"] and M.world_render.render_count() == count + 4
    np.testing.assert_allclose(c5[0], 2.0 * c1[0], rtol=1e-3)


def test_fingerprint_follows_every_setting_and_no_layout(scene, M):
    """world_tree's fingerprint (nothing rendered): ramp stops, curve points,
    enums, links and a node group's inside change it; layout does not."""
    world, n = M.worlds.procedural(scene)
    out = next(x for x in world.node_tree.nodes if x.bl_idname == "ShaderNodeOutputWorld")

    def fp():
        return M.world_tree.analyse(world, out).fingerprint
    first = fp()
    n["ramp"].location.x += 300.0
    n["ramp"].select = True
    n["noise"].hide = True
    assert fp() == first
    for change in (lambda: setattr(n["ramp"].color_ramp.elements[1], "position", 0.9),
                   lambda: setattr(n["ramp"].color_ramp, "interpolation", 'CONSTANT'),
                   lambda: setattr(n["gradient"], "gradient_type", 'QUADRATIC'),
                   lambda: n["noise"].inputs["Scale"].__setattr__("default_value", 4.0)):
        before = fp()
        change()
        assert fp() != before
    world, n = M.worlds.graded_hdri(scene)
    out = next(x for x in world.node_tree.nodes if x.bl_idname == "ShaderNodeOutputWorld")
    before = fp()
    n["curves"].mapping.curves[3].points[1].location = (0.5, 0.7)
    assert fp() != before
    # A node group: its inside counts.
    group, group_out = node_group("Tint", "Color", 'NodeSocketColor')
    rgb = group.nodes.new("ShaderNodeRGB")
    group.links.new(rgb.outputs[0], group_out.inputs[0])
    node = world.node_tree.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    world.node_tree.links.new(node.outputs[0], n["mix"].inputs[7])
    before = fp()
    rgb.outputs[0].default_value = (0.2, 0.4, 0.8, 1.0)
    assert fp() != before


def test_a_turn_relights_without_rendering(scene, M, tmp_path):
    """The Mapping's turn is taken out of the render and applied to the SH, as
    for an image: a turn is a rotate_coeffs; and it equals rendering the turn in."""
    image = band_limited_exr(M, tmp_path / "t.exr", seed=1)
    turn = (0.3, -0.2, 1.1)
    world, n = graded_world(M, scene, image, turn=(0.0, 0.0, 0.0))
    c0, i0 = M.world.world_lighting(scene, 3, dering="NONE")
    assert i0["render"]["rotation_factored"]["node"] == n["mapping"].name
    assert M.live.rotation_mapping(world) == n["mapping"]            # what "Rotate lighting" turns
    count = M.world_render.render_count()
    n["mapping"].inputs["Rotation"].default_value = turn
    c1, i1 = M.world.world_lighting(scene, 3, dering="NONE")
    assert M.world_render.render_count() == count and i1["cache_hit"]
    stored = np.array(n["mapping"].inputs["Rotation"].default_value, dtype=np.float64)   # float32
    R = M.rotation.euler_to_matrix(stored)
    np.testing.assert_allclose(c1, M.rotation.rotate_coeffs(c0, R.T), rtol=1e-12, atol=1e-12)
    assert i1["rotation_euler"] == pytest.approx(list(turn))
    # The same turn rendered in (a tree whose turn cannot be factored).
    unfactor(n["tree"], n["background"].inputs["Color"])
    c2, i2 = M.world.world_lighting(scene, 3, dering="NONE")
    assert i2["render"]["rotation_factored"] is None and M.live.rotation_mapping(world) is None
    assert rel(c2, c1) < 0.01, rel(c2, c1)


def test_sky_sun_rotation_is_a_turn_about_z(scene, M):
    """A sun-disc sky with sun rotation phi is the sky at 0 turned by Rz(phi)
    (compat.py: measured); the factored turn equals rendering it in."""
    kind = sorted(M.compat.sky_types_with_sun_disc())[0]
    world, n = M.worlds.sky(scene, sky_type=kind, elevation=math.radians(25.0), rotation=0.8,
                            sun_disc=False)
    c1, i1 = M.world.world_lighting(scene, 4, dering="NONE")
    assert i1["render"]["rotation_factored"]["what"] == "sun rotation"
    unfactor(world.node_tree, n["background"].inputs["Color"])
    c2, i2 = M.world.world_lighting(scene, 4, dering="NONE")
    assert i2["render"]["rotation_factored"] is None
    assert rel(c2, c1) < 0.01, rel(c2, c1)


def test_light_path_world_lights_as_diffuse_rays(scene, M, tmp_path):
    """Is Camera Ray picks a grey backdrop for the camera and the HDRI for
    everything else: the lighting is the HDRI's (as the direct path reads it),
    also when the Light Path node sits in a node group; nothing is left behind."""
    image = band_limited_exr(M, tmp_path / "lp.exr", seed=2)
    M.worlds.new_world(scene, "Direct")
    scene.world.node_tree.links.new(
        scene.world.node_tree.nodes.new("ShaderNodeTexEnvironment").outputs["Color"],
        next(n for n in scene.world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground").inputs["Color"])
    next(n for n in scene.world.node_tree.nodes if n.bl_idname == "ShaderNodeTexEnvironment").image = image
    direct, di = M.world.world_lighting(scene, 3, dering="NONE")
    assert di["path"] == "direct"

    world, n = M.worlds.light_path(scene)
    n["environment"].image = image
    c, info = M.world.world_lighting(scene, 3, dering="NONE")
    assert info["path"] == "render"
    assert info["render"]["light_path"] == [{"node": n["light_path"].name, "tree": None,
                                             "as_diffuse_ray": {"Is Camera Ray": 0.0}}]
    assert rel(c, direct) < 0.01, rel(c, direct)

    # The Light Path node inside a node group: the group is copied for the render.
    group, out = node_group("Camera switch", "Fac", 'NodeSocketFloat')
    lp = group.nodes.new("ShaderNodeLightPath")
    group.links.new(lp.outputs["Is Camera Ray"], out.inputs[0])
    node = world.node_tree.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    world.node_tree.links.new(node.outputs[0], n["mix"].inputs["Fac"])
    groups = len(bpy.data.node_groups)
    c2, info2 = M.world.world_lighting(scene, 3, dering="NONE")
    assert info2["render"]["light_path"][0]["tree"] == "Camera switch"
    assert rel(c2, direct) < 0.01, rel(c2, direct)
    assert len(bpy.data.node_groups) == groups and node.node_tree == group


def test_camera_dependent_nodes_warn_by_name(scene, M):
    world, tree, bg, _ = M.worlds.new_world(scene, "Camera view")
    coord = tree.nodes.new("ShaderNodeTexCoord")
    coord.name = "View Coords"
    sep = tree.nodes.new("ShaderNodeSeparateXYZ")
    tree.links.new(coord.outputs["Window"], sep.inputs[0])
    tree.links.new(sep.outputs[0], bg.inputs["Strength"])
    data = tree.nodes.new("ShaderNodeCameraData")
    data.name = "Cam"
    mix = tree.nodes.new("ShaderNodeMix")
    mix.data_type = 'RGBA'
    tree.links.new(data.outputs["View Z Depth"], mix.inputs["Factor"])
    tree.links.new(mix.outputs[2], bg.inputs["Color"])
    _, info = M.world.world_lighting(scene, 2)
    text = " | ".join(info["warnings"])
    assert "'View Coords' (ShaderNodeTexCoord)" in text and "Window" in text
    assert "'Cam' (ShaderNodeCameraData)" in text
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1)
    obj = bpy.context.object
    report = M.job.BakeJob(bpy.context, [obj], M.settings.BakeSettings(order=2, rays=8)).run()
    assert any("'Cam' (ShaderNodeCameraData)" in w for w in report["warnings"])


def _data_counts():
    return {k: len(getattr(bpy.data, k)) for k in ("scenes", "worlds", "objects", "cameras", "images",
                                                   "node_groups", "materials", "meshes", "texts")}


def _render_settings(scene):
    r, c = scene.render, scene.cycles
    return (r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage, r.filepath,
            r.use_border, r.image_settings.file_format, c.samples, c.device, c.use_denoising,
            c.pixel_filter_type, scene.frame_current, scene.camera)


def test_no_clutter_and_the_users_render_is_kept(scene, M, tmp_path):
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = 40, 20
    scene.render.image_settings.file_format = 'OPEN_EXR'
    world, n = M.worlds.sky(scene, sky_type="PREETHAM")
    settings, counts = _render_settings(scene), _data_counts()
    M.world.world_lighting(scene, 3)
    assert _data_counts() == counts and _render_settings(scene) == settings
    # The user's own render result is kept (Blender keeps one per scene).
    scene.render.engine = 'CYCLES'
    scene.cycles.samples = 1
    bpy.ops.render.render()
    result = bpy.data.images["Render Result"]
    result.save_render(str(tmp_path / "before.exr"))
    n["sky"].turbidity = 5.0
    settings, counts = _render_settings(scene), _data_counts()
    M.world.world_lighting(scene, 3)
    assert _data_counts() == counts and _render_settings(scene) == settings
    result.save_render(str(tmp_path / "after.exr"))
    np.testing.assert_array_equal(M.hdri.read_exr(str(tmp_path / "before.exr")),
                                  M.hdri.read_exr(str(tmp_path / "after.exr")))


def test_unrenderable_world_names_the_node_and_changes_nothing(scene, M, tmp_path):
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1)
    obj = bpy.context.object
    select_only(bpy.context, [obj])
    image = band_limited_exr(M, tmp_path / "gone.exr")
    world, n = graded_world(M, scene, image)
    n["environment"].name = "Sky Photo"
    bpy.ops.prt.bake(order=2, rays=8)
    before, counts = snapshot(obj.data), _data_counts()
    os.remove(image.filepath)
    with pytest.raises(M.world.WorldError, match=r"gone\.exr.*'Sky Photo' \(ShaderNodeTexEnvironment\)"):
        M.world.world_lighting(scene, 2)
    n["gamma"].inputs["Gamma"].default_value = 1.5              # not cached: must render
    with pytest.raises(RuntimeError, match="Sky Photo"):
        bpy.ops.prt.bake(order=2, rays=8)
    assert snapshot(obj.data) == before and _data_counts() == counts
    # An invalid link (a shader into a colour).
    other = n["tree"].nodes.new("ShaderNodeBackground")
    other.name = "Stray"
    n["tree"].links.new(other.outputs[0], n["gamma"].inputs["Color"])
    with pytest.raises(M.world.WorldError, match=r"invalid .*'Stray'"):
        M.world.world_lighting(scene, 2)
    assert snapshot(obj.data) == before and _data_counts() == counts


@pytest.fixture
def live_sky(scene, M):
    kind = sorted(M.compat.sky_types_with_sun_disc())[0]
    world, n = M.worlds.sky(scene, sky_type=kind, elevation=math.radians(20.0), rotation=0.3)
    sphere = uv_sphere(segments=12, rings=6, radius=0.5, location=(0, 0, 0.6))
    diffuse_material(sphere, (0.8, 0.8, 0.8))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=4, y_subdivisions=4, size=3.0)
    ground = bpy.context.object
    select_only(bpy.context, [sphere, ground])
    bpy.ops.prt.bake(order=4, rays=16)
    scene.prt_lighting.live = True
    yield n, [sphere, ground]
    scene.prt_lighting.live = False


def _fresh_relight(scene, objects):
    scene.prt_lighting.live = False
    live = {o.name: relit_colors(o.data) for o in objects}
    bpy.ops.prt.relight()
    fresh = {o.name: relit_colors(o.data) for o in objects}
    scene.prt_lighting.live = True
    return live, fresh


def test_live_relight_of_a_rendered_world(scene, M, live_sky, monkeypatch):
    n, objects = live_sky
    before = {o.name: relit_colors(o.data) for o in objects}
    # A Sky Texture edit (the sun's elevation): rendered again, synchronously here.
    n["sky"].sun_elevation = math.radians(35.0)
    bpy.context.view_layer.update()
    ev = M.live.last_event()
    assert ev["reason"] == "depsgraph" and not ev.get("error") and ev["path"] == "render", ev
    assert ev["render"]["quality"] == "FULL"
    live, fresh = _fresh_relight(scene, objects)
    for o in objects:
        assert not np.allclose(live[o.name], before[o.name], rtol=1e-3)
        np.testing.assert_allclose(live[o.name], fresh[o.name], rtol=1e-6, atol=1e-7)
    # The sun's rotation is a turn: no render, the projection is reused.
    count = M.world_render.render_count()
    n["sky"].sun_rotation = 1.4
    bpy.context.view_layer.update()
    ev = M.live.last_event()
    assert ev["path"] == "render" and M.world_render.render_count() == count, (ev, count)
    assert ev["cache_hit"], ev
    live, fresh = _fresh_relight(scene, objects)
    for o in objects:
        np.testing.assert_allclose(live[o.name], fresh[o.name], rtol=1e-6, atol=1e-7)

    # In the UI a change first relights from a PREVIEW render and the full one
    # follows on a timer (background mode has no timers: called by hand here).
    scheduled = []
    monkeypatch.setattr(M.live, "use_preview", lambda: True)
    monkeypatch.setattr(M.live, "schedule_full_render", lambda name: (
        scheduled.append(name), M.live._STATE.__setitem__("full_for", name)))
    n["sky"].sun_elevation = math.radians(50.0)
    bpy.context.view_layer.update()
    ev = M.live.last_event()
    assert ev["render"]["quality"] == "PREVIEW" and ev["render"]["resolution"][1] == 128, ev
    assert scheduled == [scene.name]
    preview = {o.name: relit_colors(o.data) for o in objects}
    M.live.finish_preview()
    ev = M.live.last_event()
    assert ev["reason"] == "full render" and ev["render"]["quality"] == "FULL", ev
    live, fresh = _fresh_relight(scene, objects)
    for o in objects:
        np.testing.assert_allclose(live[o.name], fresh[o.name], rtol=1e-6, atol=1e-7)
        assert M.live._STATE.get("full_for") is None
        # The preview is close to the full render (what the user sees while dragging).
        assert rel(preview[o.name], fresh[o.name]) < 0.1


def test_animated_rendered_world_relights_each_frame(scene, M, tmp_path):
    """A keyframed value of a rendered world (here the Gamma): the frame
    handler renders the evaluated world of each frame (the render copy gets the
    frame's values), and the colours equal a relight at that frame."""
    image = band_limited_exr(M, tmp_path / "anim.exr", seed=3)
    world, n = graded_world(M, scene, image)
    sock = n["gamma"].inputs["Gamma"]
    sock.default_value = 1.0
    sock.keyframe_insert("default_value", frame=1)
    sock.default_value = 2.0
    sock.keyframe_insert("default_value", frame=11)
    scene.frame_set(1)
    sphere = uv_sphere(segments=12, rings=6, radius=0.5, location=(0, 0, 0.6))
    diffuse_material(sphere, (0.8, 0.8, 0.8))
    select_only(bpy.context, [sphere])
    bpy.ops.prt.bake(order=3, rays=8)
    scene.prt_lighting.live = True
    try:
        first = relit_colors(sphere.data)
        scene.frame_set(6)
        ev = M.live.last_event()
        assert ev["reason"] == "frame" and ev["path"] == "render" and not ev.get("error"), ev
        live, fresh = _fresh_relight(scene, [sphere])
        assert rel(live[sphere.name], first) > 0.05
        np.testing.assert_allclose(live[sphere.name], fresh[sphere.name], rtol=1e-6, atol=1e-7)
    finally:
        scene.prt_lighting.live = False


def test_bake_report_and_panel_show_the_render(scene, M):
    M.worlds.procedural(scene)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1)
    obj = bpy.context.object
    settings = M.settings.BakeSettings(order=3, rays=8)
    rep = M.job.BakeJob(bpy.context, [obj], settings).run()
    w = rep["world"]
    assert w["path"] == "render" and w["render"]["resolution"] == [256, 128]
    assert w["render"]["seconds"] > 0 and not w["render"]["cache_hit"]
    assert rep["seconds"]["world_render"] == pytest.approx(w["render"]["seconds"], abs=1e-6)   # reports round to 6 places
    assert rep["seconds"]["world_render"] <= rep["seconds"]["world"]
    M.properties.remember_world(bpy.context, w)
    shown = json.loads(bpy.context.window_manager.prt_world_info)
    assert shown["path"] == "render" and shown["render"]["resolution"] == [256, 128]
    # Baked again: the map is cached, no render time.
    settings = M.settings.BakeSettings(order=3, rays=8, skip_unchanged=False)
    rep = M.job.BakeJob(bpy.context, [obj], settings).run()
    assert rep["world"]["render"]["cache_hit"] and "world_render" not in rep["seconds"]
