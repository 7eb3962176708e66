"""Live relighting (live.py): the world turns, brightens or
changes image and the baked objects follow, through the depsgraph and
frame-change handlers; "Use in material" makes renders show it.

The reference for a rotation is independent of the SH rotation code: the world
is a band-limited map (an order-5 SH expansion sampled on a 64 x 128 grid, so
the exact equirect quadrature projects it back exactly), and the rotated world
is a *second image* sampled from the rotated function, f(R w), projected with
no rotation at all.  Float32 pixels and relit values leave about 1e-7.
"""
import importlib

import numpy as np
import pytest

from blender_helpers import relit_colors, select_only, uv_sphere

bpy = pytest.importorskip("bpy")

ORDER = 5
H, W = 64, 128


@pytest.fixture(scope="module")
def mods(ext):
    def m(name):
        return importlib.import_module(f"{ext.__name__}.{name}")
    return {k: m(v) for k, v in {
        "live": "live", "world": "blender.world",
        "storage": "blender.storage", "relight_job": "bake.relight_job",
        "materials": "blender.materials", "projection": "core.projection",
        "rotation": "core.rotation", "hdri": "core.hdri", "relight": "core.relight",
        "uim": "operators.use_in_material", "demo_scene": "evaluation.demo_scene",
        "cache": "blender.cache"}.items()}


def _coeffs(seed):
    """Order-5 RGB radiance, strictly positive (a large constant term)."""
    rng = np.random.default_rng(seed)
    c = rng.normal(scale=0.12, size=(ORDER * ORDER, 3))
    c[0] = 2.0 * np.sqrt(4.0 * np.pi) * np.array([1.0, 0.8, 0.6])
    return c


def _image(mods, c, R=np.eye(3)):
    """Pixels of w -> f(R w), f the SH expansion c, on the (H, W) grid: no SH rotation."""
    dirs = mods["projection"].equirect_directions(H, W)
    img = mods["projection"].reconstruct(c, dirs @ np.asarray(R).T)
    assert img.min() > 0.1
    return img.astype(np.float32)


def _exr(mods, tmp_path, name, img):
    path = str(tmp_path / f"{name}.exr")
    mods["hdri"].write_exr(path, img)
    return bpy.data.images.load(path, check_existing=False)


def _world(mods, scene, image):
    """The demo's world (Texture Coordinate > Mapping > Environment > Background) on
    this image: (mapping, environment, background) nodes."""
    world = mods["demo_scene"].make_world(scene, image.filepath, name="Live")
    nodes = world.node_tree.nodes
    return tuple(next(n for n in nodes if n.type == t) for t in ("MAPPING", "TEX_ENVIRONMENT", "BACKGROUND"))


def _euler(mods, e):
    return mods["rotation"].euler_to_matrix(np.asarray(e, dtype=np.float64))


@pytest.fixture
def live_scene(ext, mods, tmp_path):
    """A shadowed bake of a sphere over a plane under the band-limited world, Live on."""
    bpy.ops.wm.read_homefile(use_empty=True)
    mods["cache"].clear_all()
    scene = bpy.context.scene
    c = _coeffs(1)
    img = _exr(mods, tmp_path, "a", _image(mods, c))
    mapping, env, bg = _world(mods, scene, img)
    sphere = uv_sphere(segments=16, rings=8, radius=0.5, location=(0, 0, 0.6), color=(0.9, 0.6, 0.3))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=6, y_subdivisions=6, size=3.0)
    ground = bpy.context.object
    select_only(bpy.context, [sphere, ground])
    scene.prt_lighting.dering = 'NONE'
    bpy.ops.prt.bake(mode='SHADOWED', order=ORDER, rays=32, dering='NONE')
    scene.prt_lighting.live = True
    return {"scene": scene, "c": c, "mapping": mapping, "env": env, "bg": bg,
            "objects": [sphere, ground], "tmp": tmp_path}


def _expected(mods, objs, lighting):
    out = {}
    for o in objs:
        t, meta = mods["storage"].read_transfer(o.data)
        alb, _ = mods["materials"].vertex_albedo(o, o.data)
        relit = mods["relight_job"].relight_stored(t, meta, lighting, alb)
        out[o.name] = mods["relight"].clamp_negative(relit)[0].astype(np.float64)
    return out


def _close(a, b, tol=1e-6):
    scale = max(np.abs(b).max(), 1e-12)
    return float(np.abs(a - b).max() / scale) <= tol, float(np.abs(a - b).max() / scale)


def test_rotation_relight_equals_reprojecting_the_rotated_world(ext, mods, live_scene):
    s = live_scene
    scene, objs = s["scene"], s["objects"]
    before = {o.name: relit_colors(o.data) for o in objs}
    euler = (0.3, -0.2, 1.1)
    s["mapping"].inputs["Rotation"].default_value = euler
    bpy.context.view_layer.update()                 # runs depsgraph_update_post
    ev = mods["live"].last_event()
    assert ev is not None and ev["reason"] == "depsgraph" and not ev.get("error"), ev
    assert ev["cache_hit"], "a rotation must reuse the cached projection"
    live = {o.name: relit_colors(o.data) for o in objs}
    assert all(not np.allclose(live[n], before[n], rtol=1e-3) for n in live)

    # Reference: a second image sampled from the rotated function, no Mapping rotation.
    R = _euler(mods, euler)
    rotated = _exr(mods, s["tmp"], "rotated", _image(mods, s["c"], R))
    scene.prt_lighting.live = False
    s["env"].image = rotated
    s["mapping"].inputs["Rotation"].default_value = (0.0, 0.0, 0.0)
    bpy.ops.prt.relight()
    for o in objs:
        ok, err = _close(live[o.name], relit_colors(o.data))
        assert ok, (o.name, err)


def test_new_image_projects_once_and_strength_relights(ext, mods, live_scene):
    s = live_scene
    objs, live = s["objects"], mods["live"]
    s["mapping"].inputs["Rotation"].default_value = (0.0, 0.0, 0.7)
    bpy.context.view_layer.update()
    assert live.last_event()["cache_hit"]
    other = _exr(mods, s["tmp"], "b", _image(mods, _coeffs(2)))
    first = s["env"].image
    s["env"].image = other
    bpy.context.view_layer.update()
    assert live.last_event()["cache_hit"] is False          # the new image is projected ...
    s["mapping"].inputs["Rotation"].default_value = (0.0, 0.0, 1.4)
    bpy.context.view_layer.update()
    assert live.last_event()["cache_hit"] is True           # ... once
    s["env"].image = first
    bpy.context.view_layer.update()
    assert live.last_event()["cache_hit"] is True           # and the first is still cached

    base = {o.name: relit_colors(o.data) for o in objs}
    count = live.relight_count()
    s["bg"].inputs["Strength"].default_value = 2.5
    bpy.context.view_layer.update()
    assert live.relight_count() == count + 1
    for o in objs:
        np.testing.assert_allclose(relit_colors(o.data), 2.5 * base[o.name], rtol=2e-6, atol=1e-7)
    # Nothing changed in the world: no relight (our own writes do not loop).
    bpy.context.view_layer.update()
    bpy.context.view_layer.update()
    assert live.relight_count() == count + 1


def test_live_off_does_nothing(ext, mods, live_scene):
    s = live_scene
    s["scene"].prt_lighting.live = False
    before = {o.name: relit_colors(o.data) for o in s["objects"]}
    count = mods["live"].relight_count()
    s["mapping"].inputs["Rotation"].default_value = (0.0, 0.0, 2.0)
    bpy.context.view_layer.update()
    s["scene"].frame_set(5)
    assert mods["live"].relight_count() == count
    for o in s["objects"]:
        np.testing.assert_array_equal(relit_colors(o.data), before[o.name])
    # Switching it on relights at once.
    s["scene"].prt_lighting.live = True
    assert mods["live"].relight_count() == count + 1


def _keyframe_rotation(mapping, frames):
    sock = mapping.inputs["Rotation"]
    for frame, z in frames:
        sock.default_value = (0.0, 0.0, z)
        sock.keyframe_insert("default_value", index=2, frame=frame)


def test_animated_rotation_three_frames(ext, mods, live_scene):
    s = live_scene
    scene, objs = s["scene"], s["objects"]
    frames = [(1, 0.0), (2, 0.9), (3, 2.1)]
    _keyframe_rotation(s["mapping"], frames)
    results = []
    for frame, z in frames:
        scene.frame_set(frame)
        got = {o.name: relit_colors(o.data) for o in objs}
        # Reference: the rotated function sampled into an image and projected, no rotation.
        img = _image(mods, s["c"], _euler(mods, (0.0, 0.0, z)))
        lighting = mods["projection"].project_equirect(img.astype(np.float64), ORDER, downsample=False)
        want = _expected(mods, objs, lighting)
        for o in objs:
            ok, err = _close(got[o.name], want[o.name], tol=2e-6)
            assert ok, (frame, o.name, err)
        results.append(got)
    for i in range(3):
        for j in range(i + 1, 3):
            name = objs[0].name
            assert np.abs(results[i][name] - results[j][name]).max() > 1e-3


def test_handlers_register_and_unregister_cleanly(ext, mods):
    live = mods["live"]
    assert live.handlers_installed() == {"depsgraph_update_post": 1, "frame_change_post": 1, "load_post": 1,
                                         "save_pre": 1}
    ext.register()                           # again: still one of each
    assert set(live.handlers_installed().values()) == {1}
    ext.unregister()
    assert set(live.handlers_installed().values()) == {0}
    for name in ("depsgraph_update_post", "frame_change_post", "load_post", "save_pre"):
        assert not [f for f in getattr(bpy.app.handlers, name)
                    if getattr(f, "__module__", "").startswith(ext.__name__)]
    ext.register()
    assert set(live.handlers_installed().values()) == {1}


def test_add_rotation_control(ext, mods, tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    img = _exr(mods, tmp_path, "plain", _image(mods, _coeffs(3)))
    mapping, env, bg = _world(mods, scene, img)
    tree = scene.world.node_tree
    tree.nodes.remove(mapping)
    tree.nodes.remove(next(n for n in tree.nodes if n.type == 'TEX_COORD'))
    assert mods["live"].rotation_mapping(scene.world) is None
    before, _ = mods["world"].world_lighting(scene, 3, cache=False)
    bpy.ops.prt.add_world_rotation()
    m = mods["live"].rotation_mapping(scene.world)
    assert m is not None
    after, _ = mods["world"].world_lighting(scene, 3, cache=False)
    np.testing.assert_allclose(after, before, rtol=1e-12, atol=1e-12)   # identity rotation
    m.inputs["Rotation"].default_value[2] = 0.5
    turned, info = mods["world"].world_lighting(scene, 3, cache=False)
    assert info["rotation_euler"] == pytest.approx([0.0, 0.0, 0.5])
    assert not np.allclose(turned, before)


# --------------------------------------------------------------------------
# Use in material

def _principled_material(name, color):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    return mat, bsdf


def _surface_node(mat):
    out = next(n for n in mat.node_tree.nodes if n.type == 'OUTPUT_MATERIAL')
    return out.inputs["Surface"].links[0].from_node


def test_use_in_material_wires_without_breaking_the_tree(ext, mods, live_scene):
    s = live_scene
    sphere, ground = s["objects"]
    mat = sphere.data.materials[0]
    bsdf = _surface_node(mat)
    assert bsdf.type == 'BSDF_PRINCIPLED'
    albedo_before, _ = mods["materials"].vertex_albedo(sphere, sphere.data)
    n_nodes = len(mat.node_tree.nodes)
    select_only(bpy.context, [sphere, ground])
    assert 'UNDO' in bpy.types.PRT_OT_use_in_material.bl_options
    bpy.ops.prt.use_in_material()
    mix = _surface_node(mat)
    assert mix.type == 'MIX_SHADER' and mix.inputs["Fac"].default_value == 1.0
    assert mix.inputs[1].links[0].from_node == bsdf                  # the user's shader, still linked
    emit = mix.inputs[2].links[0].from_node
    assert emit.type == 'EMISSION' and emit.inputs["Strength"].default_value == 1.0
    attr = emit.inputs["Color"].links[0].from_node
    assert attr.type == 'VERTEX_COLOR' and attr.layer_name == "prt_relit"
    # The albedo PRT reads looks through the mix to the user's shader.
    albedo_after, _ = mods["materials"].vertex_albedo(sphere, sphere.data)
    np.testing.assert_array_equal(albedo_after, albedo_before)
    # The ground had no material: it gets an emission-only one.
    assert ground.data.materials[0] is not None and _surface_node(ground.data.materials[0]).type == 'EMISSION'
    # Again: nothing changes.
    count = len(mat.node_tree.nodes)
    bpy.ops.prt.use_in_material()
    assert len(mat.node_tree.nodes) == count == n_nodes + 3
    # Remove: the old tree is back exactly.
    bpy.ops.prt.use_in_material(remove=True)
    assert len(mat.node_tree.nodes) == n_nodes and _surface_node(mat) == bsdf


def test_use_in_material_leaves_shared_materials_alone(ext, mods, live_scene):
    s = live_scene
    sphere = s["objects"][0]
    mat = sphere.data.materials[0]
    other = uv_sphere(name="Unbaked", location=(3, 0, 0))
    other.data.materials.append(mat)
    select_only(bpy.context, [sphere])
    bpy.ops.prt.use_in_material()
    assert _surface_node(mat).type == 'BSDF_PRINCIPLED'


def test_render_animation_shows_the_relit_colours(ext, mods, tmp_path):
    """Cycles renders three frames of a keyframed world rotation; each frame's
    pixels are the relit colour of that frame (Use in material + frame handler
    with the render depsgraph, whose original data keep the unanimated values)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    mods["cache"].clear_all()
    scene = bpy.context.scene
    c = _coeffs(4)
    mapping, env, bg = _world(mods, scene, _exr(mods, tmp_path, "anim", _image(mods, c)))
    # A plane facing +X (so a turn about Z changes its light), filling an orthographic camera.
    bpy.ops.mesh.primitive_plane_add(size=2.0, rotation=(0.0, np.pi / 2, 0.0))
    plane = bpy.context.object
    bpy.ops.object.camera_add(location=(5.0, 0.0, 0.0), rotation=(np.pi / 2, 0.0, np.pi / 2))
    cam = bpy.context.object
    cam.data.type = 'ORTHO'
    cam.data.ortho_scale = 1.0
    scene.camera = cam
    normal = np.array(plane.matrix_world.to_3x3() @ plane.data.polygons[0].normal)
    assert normal[0] > 0.99
    select_only(bpy.context, [plane])
    bpy.ops.prt.bake(mode='UNSHADOWED', order=ORDER, dering='NONE')
    scene.prt_lighting.dering = 'NONE'
    bpy.ops.prt.use_in_material()
    frames = [(1, 0.0), (2, 1.2), (3, 2.6)]
    _keyframe_rotation(mapping, frames)
    scene.frame_set(1)
    scene.prt_lighting.live = True
    r = scene.render
    r.engine = 'CYCLES'
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.cycles.device = 'CPU'
    r.resolution_x = r.resolution_y = 4
    r.image_settings.file_format = 'OPEN_EXR'
    r.image_settings.color_depth = '32'
    scene.frame_start, scene.frame_end = 1, 3
    r.filepath = str(tmp_path / "frame_")
    scene.frame_set(2)                   # the viewport sits on another frame during the render
    bpy.ops.render.render(animation=True)
    seen = []
    for frame, z in frames:
        img = mods["hdri"].read_exr(str(tmp_path / f"frame_{frame:04d}.exr"))
        lighting = mods["projection"].project_equirect(
            _image(mods, c, _euler(mods, (0.0, 0.0, z))).astype(np.float64), ORDER, downsample=False)
        want = _expected(mods, [plane], lighting)[plane.name]
        assert np.ptp(want, axis=0).max() < 1e-5 * want.max()          # uniform over the plane
        px = img.reshape(-1, 3).astype(np.float64)
        np.testing.assert_allclose(px, np.broadcast_to(want[0], px.shape), rtol=1e-4)
        seen.append(want[0])
    assert min(np.abs(seen[i] - seen[j]).max() for i in range(3) for j in range(i + 1, 3)) > 1e-2


def test_panels_show_live_and_rotate_lighting(ext, mods, live_scene):
    from test_ui import draw
    ctx = bpy.context
    for panel in (ext.panels.world.PRT_PT_world, ext.panels.view3d.PRT_PT_view3d):
        log = draw(panel, ctx)
        props = [e[1] for e in log if e[0] == "prop"]
        assert "live" in props and "default_value" in props, (panel, props)
    log = draw(ext.panels.object_data.PRT_PT_object_data, ctx)
    assert "prt.use_in_material" in [e[1] for e in log if e[0] == "operator"]
    # Without a Mapping node the World panel offers to add one.
    tree = live_scene["scene"].world.node_tree
    tree.nodes.remove(live_scene["mapping"])
    log = draw(ext.panels.world.PRT_PT_world, ctx)
    assert "prt.add_world_rotation" in [e[1] for e in log if e[0] == "operator"]
    assert "prt.add_world_rotation" not in [e[1] for e in draw(ext.panels.view3d.PRT_PT_view3d, ctx)
                                            if e[0] == "operator"]


def _grey(value):
    """8 x 8 RGBA pixels of one grey ``value``, opaque."""
    px = np.full((64, 4), value, dtype=np.float32)
    px[:, 3] = 1.0
    return px.ravel()


def _textured_ground(live_scene, tmp_path, value):
    """The ground's material: an 8 x 8 image texture of one grey ``value`` (saved to a
    PNG and loaded) into a Principled Base Color.  Returns the image."""
    img = bpy.data.images.new("Paint", 8, 8)
    img.pixels.foreach_set(_grey(value))
    img.filepath_raw = str(tmp_path / "paint.png")
    img.file_format = 'PNG'
    img.save()
    loaded = bpy.data.images.load(img.filepath_raw)
    bpy.data.images.remove(img)
    mat, bsdf = _principled_material("Painted", (1.0, 1.0, 1.0))
    tree = mat.node_tree
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = loaded
    tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    ground = live_scene["objects"][1]
    ground.data.materials.clear()
    ground.data.materials.append(mat)
    return loaded


def _ground_mean(live_scene):
    return relit_colors(live_scene["objects"][1].data).mean()


@pytest.mark.parametrize("how", ["paint", "reload"])
def test_a_texture_painted_or_reloaded_relights_live(ext, mods, live_scene, tmp_path, how):
    """A texture edited on its own (painted in Blender: its pixels change and the
    image is tagged, as a paint stroke does; or its file rewritten and the image
    reloaded) relights the baked mesh that reads it, with Live on, to what Relight
    gives: the ground's relit colour follows its albedo (a grey of 0.8 to 0.2: a
    quarter in linear light, within the 8-bit sRGB steps)."""
    image = _textured_ground(live_scene, tmp_path, 0.8)
    bpy.context.view_layer.update()
    bright = _ground_mean(live_scene)
    if how == "paint":
        image.pixels.foreach_set(_grey(0.2))
        image.update()
        image.update_tag()
    else:
        other = bpy.data.images.new("Other", 8, 8)
        other.pixels.foreach_set(_grey(0.2))
        other.filepath_raw = image.filepath_raw
        other.file_format = 'PNG'
        other.save()
        bpy.data.images.remove(other)
        image.reload()
    bpy.context.view_layer.update()
    live_value = _ground_mean(live_scene)
    select_only(bpy.context, [live_scene["objects"][1]])
    bpy.ops.prt.relight()
    relit = _ground_mean(live_scene)
    print(f"\n{how}: before {bright:.4f}, live {live_value:.4f}, Relight {relit:.4f}")
    assert live_value == pytest.approx(relit, rel=1e-6)
    srgb = lambda c: ((c + 0.055) / 1.055) ** 2.4          # noqa: E731 (decode)
    assert live_value / bright == pytest.approx(srgb(0.2) / srgb(0.8), rel=0.05)


class _ImageOnlyUpdate:
    """A depsgraph whose only update is ``image`` (as a paint stroke or a reload may
    send, without tagging the materials that sample it)."""

    def __init__(self, image):
        self.updates = [type("Update", (), {"id": image})()]

    def id_type_updated(self, kind):
        return kind == 'IMAGE'


def test_an_image_only_update_relights_what_samples_it(ext, mods, live_scene, tmp_path):
    """The Live handler given an update of the image alone (no Material in it): the
    mesh whose material samples the image relights with the new pixels, to what
    Relight gives; an update of an image no baked material reads relights nothing."""
    live = mods["live"]
    image = _textured_ground(live_scene, tmp_path, 0.8)
    bpy.context.view_layer.update()
    bright = _ground_mean(live_scene)
    image.pixels.foreach_set(_grey(0.2))
    image.update()                                   # pixels changed; no depsgraph update of its own
    unrelated = bpy.data.images.new("Unrelated", 4, 4)
    count = live.relight_count()
    live.on_depsgraph_update(live_scene["scene"], _ImageOnlyUpdate(unrelated))
    assert live.relight_count() == count and _ground_mean(live_scene) == bright
    live.on_depsgraph_update(live_scene["scene"], _ImageOnlyUpdate(image))
    assert live.relight_count() == count + 1
    live_value = _ground_mean(live_scene)
    select_only(bpy.context, [live_scene["objects"][1]])
    bpy.ops.prt.relight()
    assert live_value == pytest.approx(_ground_mean(live_scene), rel=1e-6)
    assert live_value < 0.1 * bright
