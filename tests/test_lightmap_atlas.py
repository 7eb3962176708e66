"""Lightmap atlases (issue 23): small objects' lightmaps packed into shared images.
The atlas bake against the same objects baked alone, the render through the
rectangle mapping, bleeding between neighbours, Clear of one member, re-bakes in
place, reload, one image write per atlas per relight, linked duplicates."""
import numpy as np
import pytest

from blender_helpers import constant_world, diffuse_material, module, select_only


@pytest.fixture(scope="module")
def M(ext):
    import types
    names = ("blender.lightmap_store", "blender.lightmap_atlas", "bake.lightmap_job", "core.atlas",
             "evaluation.lightmaps")
    return types.SimpleNamespace(ext=ext, **{n.rsplit(".", 1)[-1]: module(ext, n) for n in names})


def image_pixels(image):
    w, h = image.size
    px = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[..., :3].copy()


def props_scene(scene, count=5, albedo=None):
    """A 4 m ground and ``count`` 0.3 m cubes on it in a row (their own UV maps)."""
    import bpy
    constant_world(scene, (0.8, 0.9, 1.0))
    bpy.ops.mesh.primitive_plane_add(size=4.0)
    ground = bpy.context.object
    cubes = []
    for i in range(count):
        bpy.ops.mesh.primitive_cube_add(size=0.3, location=(-1.2 + 0.6 * i, 0.0, 0.15))
        cubes.append(bpy.context.object)
        if albedo is not None:
            diffuse_material(cubes[-1], albedo[i % len(albedo)], name=f"Cube {i}")
    return ground, cubes


def bake(objects, **kw):
    import bpy
    select_only(bpy.context, list(objects))
    kw = {"target": 'IMAGE', "image_size": 256, "texel_density": 16.0, "rays": 32, "suns": 'OFF',
          "order": 3, **kw}
    return bpy.ops.prt.bake(**kw)


def tile(M, obj, which=0):
    """An atlas member's (or a lone lightmap's) own texels, (size, size, 3)."""
    return M.lightmap_atlas.own_pixels(obj.data, which)


def test_atlas_texels_equal_each_object_baked_alone(clean_scene, M):
    """Five cubes (32 px at 16 texels per metre) and the ground (64 px) in one
    atlas (two images, relit and irradiance, not twelve); each object's rectangle holds exactly the texels the
    same bake gives it in an image of its own (same seed), relit and irradiance."""
    import bpy
    ground, cubes = props_scene(clean_scene)
    objs = [ground] + cubes
    assert bake(objs, atlas=False) == {'FINISHED'}
    alone = {o.name: (tile(M, o, 0), tile(M, o, 1)) for o in objs}
    assert len([i for i in bpy.data.images if i.name.startswith("PRT")]) == 12
    assert bake(objs) == {'FINISHED'}
    images = {i.name for i in bpy.data.images if i.name.startswith("PRT")}
    assert all(n.startswith("PRT Atlas") for n in images) and len(images) == 2, images
    for o in objs:
        meta = M.lightmap_store.read_meta(o.data)
        assert meta["atlas"]["gutter"] * 2 == M.lightmap_job.MARGIN
        assert meta["last_bake"]["lightmap"]["atlas"]["image"] == meta["relit_image"]
        for which in (0, 1):
            np.testing.assert_array_equal(tile(M, o, which), alone[o.name][which])
    # the rectangles: inside their images, never overlapping one another with their margins
    by_image = {}
    for o in objs:
        meta = M.lightmap_store.read_meta(o.data)
        at, s = meta["atlas"], meta["size"]
        assert at["x"] >= 8 and at["y"] >= 8 and at["x"] + s + 8 <= at["width"] and at["y"] + s + 8 <= at["height"]
        by_image.setdefault(meta["relit_image"], []).append((at["x"] - 8, at["y"] - 8, at["x"] + s + 8,
                                                             at["y"] + s + 8))
    for rects in by_image.values():
        for i, a in enumerate(rects):
            for b in rects[i + 1:]:
                assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    # Relight writes each atlas image once, not once per object
    calls = []
    made = M.lightmap_store.set_pixels

    def counting(image, pixels, pack=True):
        calls.append(image.name)
        return made(image, pixels, pack)
    M.lightmap_store.set_pixels = counting
    try:
        select_only(bpy.context, objs)
        assert bpy.ops.prt.relight() == {'FINISHED'}
    finally:
        M.lightmap_store.set_pixels = made
    assert sorted(calls) == sorted(images)
    for o in objs:
        np.testing.assert_allclose(tile(M, o, 0), alone[o.name][0], rtol=2e-3, atol=1e-5)


def test_a_render_of_atlas_objects_equals_their_render_alone(clean_scene, M):
    """The rectangle mapping in the shader (Attribute nodes of type Object reading the
    mesh's rectangle): a Cycles render through Use in Material of atlas members,
    two of them sharing one material, is the render of the same bake with an
    image each (to the emission's float rounding)."""
    import bpy
    lm = M.lightmaps
    ground, cubes = props_scene(clean_scene, count=3)
    shared = lm.white_diffuse("Shared")
    for o in cubes[:2]:
        o.data.materials.append(shared)
    cubes[2].data.materials.append(lm.white_diffuse("Own"))
    ground.data.materials.append(lm.white_diffuse("Ground"))
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    clean_scene.collection.objects.link(cam)
    cam.data.type, cam.data.ortho_scale = 'ORTHO', 2.0
    cam.location, cam.rotation_euler = (-0.4, -2.5, 1.2), (1.15, 0.0, 0.0)
    clean_scene.camera = cam
    objs = [ground] + cubes
    renders = []
    for atlas in (True, False):     # the second bake moves every lightmap out of the atlas
        assert bake(objs, atlas=atlas) == {'FINISHED'}
        assert bpy.ops.prt.use_in_material() == {'FINISHED'}
        renders.append(lm.render_passes(clean_scene, 96, 4, [], passes=("Emit",))["Emit"])
        assert bool(M.lightmap_store.read_meta(cubes[0].data).get("atlas")) == atlas
        if atlas:       # one material for two members of one atlas: wired
            assert is_wired(shared)
            for o in cubes[:2]:     # lone lightmaps could not share it: a material each
                o.data.materials.clear()
                o.data.materials.append(lm.white_diffuse(f"Own {o.name}"))
    shared_render, alone = renders
    assert alone.max() > 0.3 and (alone > 0.05).mean() > 0.3
    np.testing.assert_allclose(shared_render, alone, atol=2e-3 * alone.max())


def is_wired(material):
    tree = material.node_tree
    return tree is not None and "PRT Relit Atlas Place" in tree.nodes


def test_a_bright_neighbour_never_bleeds_into_a_dark_one(clean_scene, M):
    """Black and white tiles (0.4 m planes, whose UVs fill 0..1: every tile edge is
    an island edge) side by side in one atlas: bilinear reads anywhere on a black
    one's UVs through its rectangle are black, and so is a top-down render of the
    black ones through Use in Material (edges included), with white tiles beside
    them in the atlas (without the gutter, both fail)."""
    import bpy
    lm = M.lightmaps
    constant_world(clean_scene, (0.8, 0.9, 1.0))
    tiles = []
    for i in range(8):
        bpy.ops.mesh.primitive_plane_add(size=0.4, location=(-1.05 + 0.6 * (i % 4), -0.3 + 0.6 * (i // 4), 0.0))
        tiles.append(bpy.context.object)
        diffuse_material(tiles[-1], (0.0, 0.0, 0.0) if (i + i // 4) % 2 == 0 else (1.0, 1.0, 1.0),
                         name=f"Tile {i}")
    dark = [o for i, o in enumerate(tiles) if (i + i // 4) % 2 == 0]
    assert bake(tiles, texel_density=70.0) == {"FINISHED"}
    metas = [M.lightmap_store.read_meta(o.data) for o in tiles]
    assert len({m["relit_image"] for m in metas}) == 1 and {m["size"] for m in metas} == {32}
    atlas_img = image_pixels(M.lightmap_store.images(tiles[0].data)[0])
    assert atlas_img.max() > 0.5
    from test_core_atlas import bilinear_extend
    lightmap_uv = module(M.ext, "blender.lightmap_uv")
    for o in dark:
        meta = M.lightmap_store.read_meta(o.data)
        uvs = lightmap_uv.triangle_uvs(o.data, meta["uv_map"])
        b = np.random.default_rng(2).dirichlet((0.3, 0.3, 0.3), (len(uvs), 500))
        pts = np.concatenate([np.einsum("tsk,tkc->tsc", b, uvs).reshape(-1, 2), uvs.reshape(-1, 2)])
        at = meta["atlas"]
        scale, off = M.atlas.transform(meta["size"], at["x"], at["y"], at["width"], at["height"])
        assert bilinear_extend(atlas_img, np.clip(pts, 0, 1) * np.array(scale) + np.array(off)).max() < 1e-6
    select_only(bpy.context, tiles)
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    clean_scene.collection.objects.link(cam)
    cam.data.type, cam.data.ortho_scale = 'ORTHO', 2.6
    cam.location = (0.0, 0.0, 3.0)
    clean_scene.camera = cam
    renders = []
    for show in (dark, [o for o in tiles if o not in dark]):
        for o in tiles:
            o.hide_render = o not in show
        renders.append(lm.render_passes(clean_scene, 128, 4, [], passes=("Emit",))["Emit"])
    black, bright = renders
    assert (bright > 0.2).sum() > 800              # the white tiles are in view, and bright
    assert black.max() < 1e-4 * bright.max(), black.max()


def test_clear_of_one_member_and_a_rebake_in_place_leave_the_others(clean_scene, M, tmp_path):
    """Clear of one atlas member: its rectangle goes to 0, every other texel of the
    atlas stays as it was; a re-bake of one member (more rays) rewrites only its
    rectangle; save and reload keep the atlas, and Relight after it agrees; Clear
    of the last members removes the atlas images."""
    import bpy
    ground, cubes = props_scene(clean_scene, count=4)
    assert bake(cubes) == {'FINISHED'}
    relit_name = M.lightmap_store.read_meta(cubes[0].data)["relit_image"]
    assert all(M.lightmap_store.read_meta(o.data)["relit_image"] == relit_name for o in cubes)
    before = image_pixels(bpy.data.images[relit_name])
    meta = M.lightmap_store.read_meta(cubes[1].data)
    at, s = meta["atlas"], meta["size"]
    own = np.zeros(before.shape[:2], dtype=bool)
    own[at["y"] - 8:at["y"] + s + 8, at["x"] - 8:at["x"] + s + 8] = True
    # re-bake one member: in place, the rest of the atlas byte for byte unchanged
    assert bake([cubes[1]], rays=64) == {'FINISHED'}
    assert M.lightmap_store.read_meta(cubes[1].data)["atlas"] == at
    again = image_pixels(bpy.data.images[relit_name])
    np.testing.assert_array_equal(again[~own], before[~own])
    assert not np.array_equal(again[own], before[own])
    meta = M.lightmap_store.read_meta(cubes[2].data)
    at, s = meta["atlas"], meta["size"]
    rect = np.zeros(before.shape[:2], dtype=bool)
    rect[at["y"] - 8:at["y"] + s + 8, at["x"] - 8:at["x"] + s + 8] = True
    select_only(bpy.context, [cubes[2]])
    assert bpy.ops.prt.clear() == {'FINISHED'}
    assert not M.lightmap_store.is_baked(cubes[2].data) and "_prt_atlas_scale" not in cubes[2].data
    after = image_pixels(bpy.data.images[relit_name])
    assert (after[rect] == 0).all() and again[rect].max() > 0     # (its bottom face, pressed on the ground, is 0 already)
    np.testing.assert_array_equal(after[~rect], again[~rect])
    # saved and loaded again: the atlas and the members' rectangles; Relight agrees
    path = str(tmp_path / "atlas.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    np.testing.assert_array_equal(image_pixels(bpy.data.images[relit_name]), after)
    cubes = [bpy.data.objects[o] for o in ("Cube", "Cube.001", "Cube.003")]
    meta = M.lightmap_store.read_meta(cubes[1].data)
    at = meta["atlas"]
    assert tuple(cubes[1].data["_prt_atlas_scale"]) == pytest.approx(
        (meta["size"] / at["width"], meta["size"] / at["height"], 1.0))
    select_only(bpy.context, cubes)
    assert bpy.ops.prt.relight() == {'FINISHED'}
    np.testing.assert_allclose(image_pixels(bpy.data.images[relit_name]), after, rtol=2e-3, atol=1e-5)
    assert bpy.ops.prt.clear() == {'FINISHED'}
    assert not [i for i in bpy.data.images if i.name.startswith("PRT")]


def test_linked_duplicates_are_one_clear_error_and_change_nothing(clean_scene, M):
    """Two objects of one mesh (Alt+D): the transfer lives on the mesh, so they are
    refused with a clear error (atlas on or off), nothing written."""
    import bpy
    ground, cubes = props_scene(clean_scene, count=2)
    twin = cubes[0].copy()
    twin.location.x += 2.0
    clean_scene.collection.objects.link(twin)
    with pytest.raises(RuntimeError, match="is shared with"):
        bake([ground, cubes[1], cubes[0], twin])
    assert not [i for i in bpy.data.images if i.name.startswith("PRT")]
    assert not any(M.lightmap_store.is_baked(o.data) for o in (ground, *cubes))


def test_live_toggle_and_a_failed_write_on_atlas_members(clean_scene, ext, M, monkeypatch):
    """Live relighting rewrites the atlas (three times the light: three times the
    texels); Toggle switches an atlas member's material; a bake whose atlas image
    fails to be made (as out of memory would) raises and changes nothing."""
    import bpy
    from blender_helpers import snapshot
    ground, cubes = props_scene(clean_scene, count=3)
    for o in cubes:
        diffuse_material(o, (0.5, 0.5, 0.5), name=f"M {o.name}")
    assert bake(cubes, mode='UNSHADOWED') == {'FINISHED'}
    first = {o.name: tile(M, o).copy() for o in cubes}
    live = module(ext, "live")
    clean_scene.prt_lighting.live = True
    try:
        bg = next(n for n in clean_scene.world.node_tree.nodes if n.type == 'BACKGROUND')
        bg.inputs["Strength"].default_value = 3.0
        event = live.relight_scene(clean_scene, force=True)
        assert all(o.name in event["objects"] for o in cubes)
    finally:
        clean_scene.prt_lighting.live = False
    for o in cubes:
        np.testing.assert_allclose(tile(M, o), 3.0 * first[o.name], rtol=1e-4, atol=1e-6)
    select_only(bpy.context, cubes[:1])
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    mix = cubes[0].material_slots[0].material.node_tree.nodes["PRT Relit Mix"]
    assert bpy.ops.prt.toggle() == {'FINISHED'} and mix.inputs["Fac"].default_value == 0.0
    assert bpy.ops.prt.toggle() == {'FINISHED'} and mix.inputs["Fac"].default_value == 1.0
    # a failed atlas image: nothing changes, the old atlas stays as it was
    before = ([snapshot(o.data) for o in cubes], sorted(i.name for i in bpy.data.images),
              sorted(m.name for m in bpy.data.meshes), image_pixels(M.lightmap_store.images(cubes[0].data)[0]))
    made, calls = M.lightmap_atlas.stage_image, []

    def failing(label, pixels):
        calls.append(label)
        if len(calls) == 2:
            raise MemoryError("out of memory")
        return made(label, pixels)
    monkeypatch.setattr(M.lightmap_atlas, "stage_image", failing)
    with pytest.raises(RuntimeError, match="out of memory"):
        bake(cubes + [ground], mode='UNSHADOWED', texel_density=8.0)
    after = ([snapshot(o.data) for o in cubes], sorted(i.name for i in bpy.data.images),
             sorted(m.name for m in bpy.data.meshes), image_pixels(M.lightmap_store.images(cubes[0].data)[0]))
    assert len(calls) == 2 and after[:3] == before[:3]
    np.testing.assert_array_equal(after[3], before[3])


def test_chunks_merge_byte_identical_atlases(clean_scene, ext, M, tmp_path):
    """Atlas members baked in two shares (bake --chunk) and merged: the very same
    atlas images and stores as one process's."""
    import bpy
    ground, cubes = props_scene(clean_scene, count=3)
    job_mod, settings, parts = (module(ext, n) for n in ("bake.job", "bake.settings", "bake.parts"))
    s = settings.BakeSettings(target='IMAGE', image_size=256, texel_density=16.0, rays=16, suns='OFF',
                              skip_unchanged=False, order=3)
    paths = []
    for i in range(2):
        job = job_mod.BakeJob(bpy.context, cubes, s, share=(i, 2))
        for _ in job.steps():
            pass
        paths.append(str(tmp_path / f"part{i}.npz"))
        job.write_part(paths[-1])
    job_mod.BakeJob(bpy.context, cubes, s, parts=[parts.read_part(p) for p in paths]).run()
    assert all(M.lightmap_atlas.placement(M.lightmap_store.read_meta(o.data)) for o in cubes)
    merged = [(tile(M, o, 0).copy(), M.lightmap_store.read_values(o.data).copy()) for o in cubes]
    job_mod.BakeJob(bpy.context, cubes, s).run()
    for o, (img, values) in zip(cubes, merged):
        np.testing.assert_array_equal(tile(M, o, 0), img)
        np.testing.assert_array_equal(M.lightmap_store.read_values(o.data), values)
