"""Bake to Image (lightmaps, issue 23): texels as bake elements, the UV map
choice, storage, relight, Use in Material, Toggle/Clear, seams and bad input.
The Cycles comparisons are small versions of the acceptance scene
(benchmarks/bench_lightmap.py measures the full one)."""
import os

import numpy as np
import pytest

from blender_helpers import constant_world, diffuse_material, module, select_only


@pytest.fixture(scope="module")
def M(ext):
    import types
    names = ("blender.lightmap_store", "blender.lightmap_uv", "blender.texel_target", "bake.lightmap_job",
             "bake.lightmap_relight", "evaluation.lightmaps", "bake.job", "bake.settings", "core.raster")
    return types.SimpleNamespace(**{n.rsplit(".", 1)[-1]: module(ext, n) for n in names})


def bake_image(objects, **kw):
    import bpy
    select_only(bpy.context, list(objects))
    kw.setdefault("order", 5)
    return bpy.ops.prt.bake(target='IMAGE', **kw)


def image_pixels(image):
    w, h = image.size
    px = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[..., :3]


def bilinear(img, uv):
    """Bilinear samples (N, 3) of an (H, W, 3) image at UVs (N, 2), EXTEND."""
    h, w = img.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1] * h - 0.5, 0, h - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), w - 2), np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


# --- against Cycles ----------------------------------------------------------------

@pytest.mark.slow
def test_a_one_quad_floor_holds_suzannes_shadow(ext, M):
    """Suzanne (subdivided once) over the one-quad floor, sunset, order 5, a 128 px
    lightmap: the floor rendered through Use in Material against Cycles' Diffuse
    Direct at 64 spp (measured 1.7% over the floor, 3.6% in the shadow; the vertex
    colours of the same quad are 14% and 26% off)."""
    import bpy
    lm = M.lightmaps
    scene, occ, floor = lm.floor_scene(subdivisions=1)
    ref = lm.render_passes(scene, 128, 64, [occ], passes=("Diffuse Direct",))["Diffuse Direct"]
    assert bake_image([floor], image_size=128) == {'FINISHED'}
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    prt = lm.render_passes(scene, 128, 1, [occ], passes=("Emit",))["Emit"]
    floor_err, shadow_err, shadow_px = lm.compare(prt, ref)
    assert shadow_px > 200
    assert floor_err < 0.03 and shadow_err < 0.06, (floor_err, shadow_err)


@pytest.mark.slow
def test_the_cube_on_the_floor_shows_no_seam(ext, M):
    """The default cube (its own UV map, cut along seams) resting on the floor:
    across every UV seam both sides' bilinear lightmap samples of the same world
    point agree within the noise, and its faces match Cycles' Diffuse Direct."""
    import bpy
    lm = M.lightmaps
    scene, cube, floor = lm.floor_scene(occluder='CUBE')
    assert bake_image([cube], image_size=128, rays=256) == {'FINISHED'}
    mesh = cube.data
    img = image_pixels(M.lightmap_store.images(mesh)[0])
    uv = M.lightmap_uv.loop_uvs(mesh, "UVMap")
    # both sides of each edge: (corner a, corner b, the face's UV centre)
    sides = {}
    for poly in mesh.polygons:
        loops = list(poly.loop_indices)
        centre = uv[loops].mean(axis=0)
        for a, b in zip(loops, loops[1:] + loops[:1]):
            va, vb = mesh.loops[a].vertex_index, mesh.loops[b].vertex_index
            sides.setdefault((min(va, vb), max(va, vb)), []).append(
                ((a, b) if va < vb else (b, a)) + (centre,))
    seams = 0
    level = float(np.sqrt((img ** 2).mean()))
    t = np.linspace(0.1, 0.9, 9)[:, None]
    inward = 3.0 / 128                       # three texels into the face
    for pair in sides.values():
        (a1, b1, c1), (a2, b2, c2) = pair
        if np.allclose(uv[a1], uv[a2]) and np.allclose(uv[b1], uv[b2]):
            continue
        seams += 1
        for a, b, c in pair:
            on = uv[a] + t * (uv[b] - uv[a])
            step = (c - on) / np.linalg.norm(c - on, axis=1)[:, None] * inward
            edge, inside = bilinear(img, on), bilinear(img, on + step)
            # what a render reads at the seam is its own face's light, not another
            # island's or an unbaked texel: within the noise of the face inside
            assert np.abs(edge - inside).max() < 0.04 * level, (edge, inside)
    assert seams >= 7
    lm.angle_camera(scene)
    ref = lm.render_passes(scene, 96, 128, [floor], passes=("Diffuse Direct",))["Diffuse Direct"]
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    # 16 samples: the same antialiased silhouette as the reference's
    prt = lm.render_passes(scene, 96, 16, [floor], passes=("Emit",))["Emit"]
    from scipy.ndimage import binary_erosion
    # not the silhouette (the pixel filter's 1.5 px)
    on_cube = binary_erosion((ref.mean(axis=2) > 0) & (prt.mean(axis=2) > 0), iterations=2)
    from core.error import rel_rmse
    err = rel_rmse(prt[on_cube], ref[on_cube])
    # measured 3.2% against 256 spp (the lower side faces 4-5% darker: order 5's
    # band limit of the floor's sharp horizon under the sunset's bright horizon)
    assert on_cube.sum() > 1000 and err < 0.05, err
    # the cube's edges in view (where its UV seams are) are no worse than its faces
    lum = (prt - ref).mean(axis=2)[:-1, :-1]
    r = ref.mean(axis=2)
    grad = np.abs(np.diff(r, axis=0))[:, :-1] + np.abs(np.diff(r, axis=1))[:-1]
    edge = on_cube[:-1, :-1] & (grad > 0.1 * r[r > 0].mean())
    inner = on_cube[:-1, :-1] & ~edge
    assert edge.sum() > 20
    assert np.sqrt((lum[edge] ** 2).mean()) < 2.0 * np.sqrt((lum[inner] ** 2).mean())


@pytest.mark.slow
def test_texels_match_a_cycles_image_bake_of_a_sphere(ext, M):
    """A smooth UV sphere under the forest HDRI, order 5, 64 px: the irradiance
    image against Cycles' own DIFFUSE/DIRECT image bake of the same UV map, texel
    for texel inside the islands (texel placement, interpolated positions and
    normals).  Measured: 1.9% against 1024 spp (order 5's truncation and the
    bake's noise), 3.2% against 128 spp, whose own noise is 3.2%."""
    import bpy
    from blender_helpers import uv_sphere
    from core.error import rel_rmse
    from scipy.ndimage import binary_erosion
    lm = M.lightmaps
    bpy.ops.wm.read_homefile(use_empty=True)
    demo = module(ext, "evaluation.demo_scene")
    demo.make_world(bpy.context.scene, demo.bundled_hdri("forest"))
    sphere = uv_sphere(segments=24, rings=12, color=(1.0, 1.0, 1.0))
    assert bake_image([sphere], image_size=64, rays=128, suns='OFF') == {'FINISHED'}
    ours = image_pixels(M.lightmap_store.images(sphere.data)[1]).astype(np.float64)
    cycles = lm.cycles_image_bake(sphere, 64, 512)
    meta = M.lightmap_store.read_meta(sphere.data)
    texels = M.texel_target.read_texels(sphere.data, meta["uv_map"], 64)
    inside = binary_erosion(M.raster.image_mask(texels.raster), iterations=2)
    assert inside.sum() > 1000
    err = rel_rmse(ours[inside], cycles[inside])
    assert err < 0.035, err


# --- storage, relight, Use in Material, Toggle, Clear ------------------------------

def plane_under_box(scene):
    import bpy
    constant_world(scene, (0.8, 0.9, 1.0))
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    plane = bpy.context.object
    bpy.ops.mesh.primitive_cube_add(size=0.5, location=(0.0, 0.0, 0.5))
    return plane, bpy.context.object


def test_storage_survives_save_and_reload_and_relight_agrees(clean_scene, M, tmp_path):
    import bpy
    plane, box = plane_under_box(clean_scene)
    assert bake_image([plane], image_size=64, rays=64, suns='OFF') == {'FINISHED'}
    store = M.lightmap_store
    meta = store.read_meta(plane.data)
    assert meta["elements"] == 64 * 64 + 0 and meta["uv_map"] == "UVMap"
    before = image_pixels(store.images(plane.data)[0]).copy()
    assert np.isfinite(before).all() and before.min() > 0
    # the shadow of the box: darker under it than at the rim
    assert before[32, 32].mean() < 0.8 * before[2, 2].mean()
    values = store.read_values(plane.data)
    assert values.shape == (64 * 64, 25)
    path = str(tmp_path / "lm.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    plane = bpy.data.objects["Plane"]
    np.testing.assert_array_equal(image_pixels(store.images(plane.data)[0]), before)
    np.testing.assert_array_equal(store.read_values(plane.data), values)
    # relight after reload: the same image to float32 rounding of the stored halves
    assert bpy.ops.prt.relight() == {'FINISHED'}
    after = image_pixels(store.images(plane.data)[0])
    assert np.abs(after - before).max() < 2e-3 * before.max()
    # brighter world -> twice the light, linearly
    bg = next(n for n in bpy.context.scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value = 2.0
    assert bpy.ops.prt.relight() == {'FINISHED'}
    np.testing.assert_allclose(image_pixels(store.images(plane.data)[0]), 2.0 * after, rtol=1e-4, atol=1e-6)


def test_live_relighting_updates_the_lightmap(clean_scene, ext, M, tmp_path):
    import bpy
    plane, box = plane_under_box(clean_scene)
    assert bake_image([plane], image_size=32, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    first = image_pixels(M.lightmap_store.images(plane.data)[0]).copy()
    live = module(ext, "live")
    clean_scene.prt_lighting.live = True
    try:
        bg = next(n for n in clean_scene.world.node_tree.nodes if n.type == 'BACKGROUND')
        bg.inputs["Strength"].default_value = 3.0
        event = live.relight_scene(clean_scene, force=True)
        assert "Plane" in event["objects"]
    finally:
        clean_scene.prt_lighting.live = False
    np.testing.assert_allclose(image_pixels(M.lightmap_store.images(plane.data)[0]), 3.0 * first,
                               rtol=1e-4, atol=1e-6)
    # live relights write without packing; saving packs them (live.py's save_pre)
    path = os.path.join(str(tmp_path), "live.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    mesh = bpy.data.objects["Plane"].data
    np.testing.assert_allclose(image_pixels(M.lightmap_store.images(mesh)[0]), 3.0 * first, rtol=1e-4, atol=1e-6)


def test_relight_after_the_sun_moved_equals_a_new_bake(ext, M):
    """Sunset (a sun taken out of the SH): the world turned after the bake, Relight
    casts the texels' sun rays again; the image equals a new bake under the turned
    world (same seed) to the half floats' rounding."""
    import bpy
    from core.error import rel_rmse
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo = module(ext, "evaluation.demo_scene")
    world = demo.make_world(scene, demo.bundled_hdri("sunset"))
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    plane = bpy.context.object
    bpy.ops.mesh.primitive_cube_add(size=0.5, location=(0.0, 0.0, 0.5))
    assert bake_image([plane], image_size=32, rays=32) == {'FINISHED'}
    assert M.lightmap_store.read_meta(plane.data)["stored_suns"] == 1
    mapping = next(n for n in world.node_tree.nodes if n.type == 'MAPPING')
    mapping.inputs["Rotation"].default_value[2] = 1.2
    report = M.lightmap_relight.relight([plane], None, module(ext, "bake.relight_job").SunRelight(scene, 5, 'AUTO'))
    assert report[0]["suns"]["visibility"] == "re-cast"
    relit = image_pixels(M.lightmap_store.images(plane.data)[0]).copy()
    assert bake_image([plane], image_size=32, rays=32) == {'FINISHED'}
    fresh = image_pixels(M.lightmap_store.images(plane.data)[0])
    assert rel_rmse(relit, fresh) < 1e-3


def test_half_floats_cost_under_a_thousandth(M):
    rng = np.random.default_rng(0)
    t = rng.normal(0, 0.3, (5000, 25))
    t[:, 0] = rng.uniform(0.2, 0.9, 5000)
    lighting = rng.normal(0, 1, (25, 3))
    lighting[0] = 3.0
    back = M.lightmap_store.unpack(*M.lightmap_store.pack(t), 25)
    exact, stored = t @ lighting, back.astype(np.float64) @ lighting
    assert np.sqrt(((stored - exact) ** 2).mean()) / np.sqrt((exact ** 2).mean()) < 1e-3
    assert M.lightmap_store.bytes_per_texel(26) == 12 + 4 * 12


def test_use_in_material_toggle_and_clear(clean_scene, M):
    import bpy
    plane, box = plane_under_box(clean_scene)
    diffuse_material(plane, (0.5, 0.5, 0.5))
    assert bake_image([plane], image_size=32, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    mat = plane.material_slots[0].material
    tex = mat.node_tree.nodes["PRT Relit Attribute"]
    relit_image = M.lightmap_store.images(plane.data)[0]
    assert tex.bl_idname == "ShaderNodeTexImage" and tex.image == relit_image
    assert tex.extension == 'EXTEND' and mat.node_tree.nodes["PRT Relit UV"].uv_map == "UVMap"
    # a new bake keeps the wiring: the material shows the new image
    assert bake_image([plane], image_size=32, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    assert tex.image == M.lightmap_store.images(plane.data)[0] and tex.image is not None
    mix = mat.node_tree.nodes["PRT Relit Mix"]
    assert bpy.ops.prt.toggle() == {'FINISHED'} and mix.inputs["Fac"].default_value == 0.0
    assert bpy.ops.prt.toggle() == {'FINISHED'} and mix.inputs["Fac"].default_value == 1.0
    select_only(bpy.context, [plane])
    store_name = M.lightmap_store.read_meta(plane.data)["store"]
    assert bpy.ops.prt.clear() == {'FINISHED'}
    assert not M.lightmap_store.is_baked(plane.data)
    assert store_name not in bpy.data.meshes and not [i for i in bpy.data.images if i.name.startswith("PRT")]


# --- the UV map choice and bad input ------------------------------------------------

def test_no_uv_map_or_overlaps_get_a_prt_lightmap_uv_map(clean_scene, M):
    import bpy
    plane, box = plane_under_box(clean_scene)
    box.data.uv_layers.remove(box.data.uv_layers[0])
    # stacked UVs: every face of the plane's copy on the same square
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=2, y_subdivisions=1, size=1.0, location=(3, 0, 0))
    grid = bpy.context.object
    uv = grid.data.uv_layers[0]
    user_uv = np.zeros(len(grid.data.loops) * 2, dtype=np.float32)
    for poly in grid.data.polygons:
        for k, li in enumerate(poly.loop_indices):
            uv.data[li].uv = [(0.1, 0.1), (0.9, 0.1), (0.9, 0.9), (0.1, 0.9)][k]
    uv.data.foreach_get("uv", user_uv)
    job = M.job.BakeJob(bpy.context, [box, grid], M.settings.BakeSettings(
        target='IMAGE', image_size=32, mode='UNSHADOWED', suns='OFF'))
    report = job.run()
    assert sum("Lightmap Pack" in w for w in report["warnings"]) == 2
    for obj in (box, grid):
        meta = M.lightmap_store.read_meta(obj.data)
        assert meta["uv_map"] == "PRT Lightmap"
        assert M.lightmap_uv.overlap(obj.data, "PRT Lightmap", 32) == 0
        warnings = meta["last_bake"]["lightmap"]["lightmap_warnings"]
        assert "Lightmap Pack" in warnings[0]
    after = np.zeros_like(user_uv)
    grid.data.uv_layers["UVMap"].data.foreach_get("uv", after)
    np.testing.assert_array_equal(after, user_uv)          # the user's UV map is unchanged
    assert grid.data.uv_layers.active.name == "UVMap" and grid.data.uv_layers["UVMap"].active_render


@pytest.mark.parametrize("kw, message", [
    ({"image_size": 8}, "between 16 and"),
    ({"image_size": 10 ** 5}, "between 16 and"),
    ({"uv_map": "Nope"}, "no UV map 'Nope'"),
    ({"mode": 'INTERREFLECTED'}, "SHADOWED and UNSHADOWED"),
    ({"image_size": 16384, "order": 12}, "of memory"),
])
def test_bad_input_is_one_clear_error_and_changes_nothing(clean_scene, M, kw, message):
    import bpy
    from blender_helpers import snapshot
    plane, box = plane_under_box(clean_scene)
    before = snapshot(plane.data), len(bpy.data.images), len(bpy.data.meshes), len(plane.data.uv_layers)
    with pytest.raises(RuntimeError, match=message):
        bake_image([plane], **{"mode": 'UNSHADOWED', **kw})
    assert (snapshot(plane.data), len(bpy.data.images), len(bpy.data.meshes),
            len(plane.data.uv_layers)) == before


def test_lightmap_pack_that_cannot_add_a_uv_map_is_a_clear_error(clean_scene, M):
    """Eight collapsed UV maps (Blender's limit): no UV map can hold a lightmap and
    PRT Lightmap cannot be added: one clear error, the mesh unchanged."""
    import bpy
    from blender_helpers import snapshot
    plane, _ = plane_under_box(clean_scene)
    mesh = plane.data
    while len(mesh.uv_layers) < 8:
        mesh.uv_layers.new()
    for layer in mesh.uv_layers:
        layer.data.foreach_set("uv", np.zeros(len(mesh.loops) * 2, dtype=np.float32))
    before = snapshot(mesh), [u.name for u in mesh.uv_layers]
    with pytest.raises(RuntimeError, match="Blender allows 8"):
        bake_image([plane], image_size=32, mode='UNSHADOWED')
    assert (snapshot(mesh), [u.name for u in mesh.uv_layers]) == before


def test_texel_density_sizes_each_image_by_its_surface(clean_scene, M):
    """16 texels per metre: a 2 m plane gets 32 px, a 6 m one would get 128 (96
    rounded up to a power of two) but Image Size 64 caps it, a tiny one gets the
    16 px floor."""
    import bpy
    objs = []
    for size, x in ((2.0, 0.0), (6.0, 10.0), (0.1, -5.0)):
        bpy.ops.mesh.primitive_plane_add(size=size, location=(x, 0, 0))
        objs.append(bpy.context.object)
    constant_world(clean_scene)
    assert bake_image(objs, image_size=64, texel_density=16.0, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    sizes = [M.lightmap_store.read_meta(o.data)["size"] for o in objs]
    assert sizes == [32, 64, 16]
    assert [M.lightmap_store.images(o.data)[0].size[0] for o in objs] == sizes


def test_chunks_merge_byte_identical_to_one_process(clean_scene, ext, M, tmp_path):
    """A lightmap baked in two shares (texel ranges, bake --chunk) and merged is
    the very same store and image as one process's."""
    import bpy
    plane, box = plane_under_box(clean_scene)
    s = M.settings.BakeSettings(target='IMAGE', image_size=32, rays=16, suns='OFF', skip_unchanged=False)
    parts = module(ext, "bake.parts")
    paths = []
    for i in range(2):
        path = str(tmp_path / f"part{i}.npz")
        job = M.job.BakeJob(bpy.context, [plane], s, share=(i, 2))
        for _ in job.steps():
            pass
        job.write_part(path)
        paths.append(path)
    M.job.BakeJob(bpy.context, [plane], s, parts=[parts.read_part(p) for p in paths]).run()
    merged = M.lightmap_store.read_values(plane.data).copy()
    merged_img = image_pixels(M.lightmap_store.images(plane.data)[0]).copy()
    M.job.BakeJob(bpy.context, [plane], s).run()
    np.testing.assert_array_equal(M.lightmap_store.read_values(plane.data), merged)
    np.testing.assert_array_equal(image_pixels(M.lightmap_store.images(plane.data)[0]), merged_img)


def test_zero_area_and_outside_uvs_never_show_an_unbaked_texel(clean_scene, M):
    """A quad whose UVs go past 1 and one of whose triangles is squashed to a line:
    every texel a render reads (the image under the UVs, with the margin) is
    finite and baked; the report counts both."""
    import bpy
    plane, _ = plane_under_box(clean_scene)
    uv = plane.data.uv_layers[0]
    coords = [(0.2, 0.2), (1.3, 0.2), (1.3, 0.8), (0.2, 0.8)]
    for k, li in enumerate(plane.data.polygons[0].loop_indices):
        uv.data[li].uv = coords[k]
    bpy.ops.mesh.primitive_plane_add(size=0.5, location=(0, 2, 0))
    sliver = bpy.context.object
    su = sliver.data.uv_layers[0]
    for k, li in enumerate(sliver.data.polygons[0].loop_indices):
        su.data[li].uv = [(0.1, 0.1), (0.5, 0.5), (0.9, 0.9), (0.1, 0.9)][k]
    assert bake_image([plane, sliver], image_size=32, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    for obj in (plane, sliver):
        entry = M.lightmap_store.read_meta(obj.data)["last_bake"]["lightmap"]
        img = image_pixels(M.lightmap_store.images(obj.data)[0])
        assert np.isfinite(img).all()
        uvs = M.lightmap_uv.triangle_uvs(obj.data, "UVMap")
        b = np.random.default_rng(1).dirichlet((1, 1, 1), (len(uvs), 300))
        pts = np.einsum("tsk,tkc->tsc", b, uvs).reshape(-1, 2)
        assert (bilinear(img, pts) > 0.05).all()
        if obj is plane:
            assert entry["triangles_outside_uv_range"] == 2
        else:
            assert entry["zero_area_uv_triangles"] == 1


def test_live_modifiers_bake_the_evaluated_uvs(clean_scene, M):
    """A box under a live Subdivision Surface modifier (its UVs smoothed by it):
    the texels are the evaluated mesh's (its digest), the image is finite and
    Relight reads the same texels again."""
    import bpy
    plane, box = plane_under_box(clean_scene)
    mod = box.modifiers.new("Subdivision", 'SUBSURF')
    mod.levels = 2
    bpy.ops.object.shade_smooth()
    assert bake_image([box], image_size=64, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    meta = M.lightmap_store.read_meta(box.data)
    evaluated = M.texel_target.evaluated_mesh(box)
    assert len(evaluated.polygons) == 16 * len(box.data.polygons)
    assert M.texel_target.read_texels(evaluated, meta["uv_map"], 64).digest == meta["uv_digest"]
    assert M.texel_target.read_texels(box.data, meta["uv_map"], 64).digest != meta["uv_digest"]
    before = image_pixels(M.lightmap_store.images(box.data)[0]).copy()
    assert np.isfinite(before).all() and before.max() > 0.1
    select_only(bpy.context, [box])
    assert bpy.ops.prt.relight() == {'FINISHED'}
    np.testing.assert_allclose(image_pixels(M.lightmap_store.images(box.data)[0]), before, atol=2e-3)


def test_a_failed_write_changes_nothing(clean_scene, M, monkeypatch):
    """The second object's image fails to be made (as out of memory would): the bake
    raises and neither object, nor bpy.data, changes (staged writes)."""
    import bpy
    from blender_helpers import snapshot
    plane, box = plane_under_box(clean_scene)
    assert bake_image([plane], image_size=16, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    before = ([snapshot(o.data) for o in (plane, box)], sorted(i.name for i in bpy.data.images),
              sorted(m.name for m in bpy.data.meshes))
    made = M.lightmap_store.new_image
    calls = []

    def failing(name, pixels):
        calls.append(name)
        if len(calls) == 3:
            raise MemoryError("out of memory")
        return made(name, pixels)
    monkeypatch.setattr(M.lightmap_store, "new_image", failing)
    job = M.job.BakeJob(bpy.context, [plane, box], M.settings.BakeSettings(
        target='IMAGE', image_size=32, mode='UNSHADOWED', suns='OFF'))
    with pytest.raises(MemoryError):
        job.run()
    assert len(calls) == 3
    assert ([snapshot(o.data) for o in (plane, box)], sorted(i.name for i in bpy.data.images),
            sorted(m.name for m in bpy.data.meshes)) == before


def test_two_objects_get_their_own_images(clean_scene, M):
    """Two lightmap-baked objects never share an image; a material they share is
    left alone by Use in Material with a warning (it cannot show two images)."""
    import bpy
    plane, box = plane_under_box(clean_scene)
    mat = bpy.data.materials.new("Shared")
    for o in (plane, box):
        o.data.materials.append(mat)
    assert bake_image([plane, box], image_size=32, mode='UNSHADOWED', suns='OFF') == {'FINISHED'}
    a, b = (M.lightmap_store.images(o.data)[0] for o in (plane, box))
    assert a is not None and b is not None and a != b
    select_only(bpy.context, [plane, box])
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    # Left alone: no node tree at all on 4.x (a new material has none there), else none of PRT's nodes.
    assert mat.node_tree is None or not any(n.name.startswith("PRT") for n in mat.node_tree.nodes), \
        [n.name for n in mat.node_tree.nodes]
