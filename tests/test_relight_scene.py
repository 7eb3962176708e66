"""Relighting a scene in one pass (bake/relight_job.py) and the objects it skips
(bake/stale.py): issues 24 and 26.

* Many small objects relit together (their products stacked into one) get the
  colours each gets from its own stored data, computed here independently:
  the stored transfer (read back from the attributes) times the world's SH
  lighting, plus the suns from the stored visibility and normals
  (core.sun.sun_term), times the object's own albedo.
* One stale object no longer stops the relight: a smooth Suzanne baked without
  modifiers, then given a Subdivision Surface or a Mirror modifier, or with a
  vertex deleted, is skipped and named in words an artist can act on (no
  internal "sun visibility has shape" message), and the baked sphere beside it
  is relit; Live does the same.
* The metadata is decoded once while it is unchanged, and again once it changes.
"""
import numpy as np
import pytest

from blender_helpers import delete_first_vertex, diffuse_material, module, relit_colors, select_only, snapshot, uv_sphere

bpy = pytest.importorskip("bpy")


@pytest.fixture
def R(ext):
    import types
    bpy.ops.wm.read_homefile(use_empty=True)
    ns = types.SimpleNamespace(ext=ext, scene=bpy.context.scene)
    for name in ("job", "settings", "relight_job", "storage", "world", "live", "cache", "demo_scene"):
        setattr(ns, name, module(ext, name))
    ns.stale = module(ext, "bake.stale")
    ns.stored_meta = module(ext, "blender.stored_meta")
    ns.sun = module(ext, "core.sun")
    ns.PRTError = module(ext, "core.errors").PRTError
    ns.cache.clear_all()
    ns.demo_scene.make_world(ns.scene, ns.demo_scene.bundled_hdri("forest"))
    return ns


def bake(R, objs, **kw):
    base = dict(order=3, rays=16, skip_unchanged=False, early_stop=False)
    base.update(kw)
    return R.job.BakeJob(bpy.context, objs, R.settings.BakeSettings(**base)).run()


def strength(R, factor):
    bg = next(n for n in R.scene.world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Strength"].default_value *= factor


def expected_relit(R, obj):
    """The object's relit colours from its own stored data, without the relight's code:
    read the transfer and sun attributes back, T . L / pi + the suns' term, times
    the object's one albedo colour."""
    t, meta = R.storage.read_transfer(obj.data)
    mode = (meta.get("sun") or {}).get("mode", "OFF")
    lighting, info = R.world.world_lighting(R.scene, meta["order"], dering=meta["dering"], suns=mode)
    irr = t.astype(np.float64) @ np.asarray(lighting, dtype=np.float64)[:t.shape[1]] / np.pi
    suns = [R.sun.Sun.from_dict(d) for d in info.get("suns", [])] if mode != "OFF" else []
    if suns:
        vis, normals = R.storage.read_sun(obj.data, len(suns))
        irr = irr + R.sun.sun_term(normals.astype(np.float64), [s.direction for s in suns],
                                   [s.power for s in suns], vis.astype(np.float64))
    mat = obj.data.materials[0]
    rgb = np.array(mat.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value[:3])
    return np.maximum(irr, 0.0) * rgb


def test_props_relit_together_get_each_its_own_colours(R):
    """Nine flat icospheres of six colours over a ground, sun-aware (forest, suns
    Auto): one relight pass (stacked product, one RGBA buffer for all) gives each
    the colours computed from its own stored data, after a world change too."""
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=8, y_subdivisions=8, size=6.0)
    ground = bpy.context.object
    diffuse_material(ground, (0.8, 0.8, 0.8))
    props = []
    for i in range(9):
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, radius=0.4,
                                              location=((i % 3 - 1) * 1.2, (i // 3 - 1) * 1.2, 0.45))
        o = bpy.context.object
        o.name = f"Prop{i}"
        diffuse_material(o, (0.2 + 0.1 * (i % 6), 0.9 - 0.1 * (i % 6), 0.5))
        props.append(o)
    bake(R, [ground] + props, suns='AUTO')
    assert R.storage.read_meta(props[0].data).get("domain") == 'CORNER'
    assert R.storage.read_meta(props[0].data)["sun"]["mode"] != "OFF"
    for step in range(2):
        rep = R.relight_job.relight_objects(R.scene, [ground] + props)
        assert len(rep["objects"]) == 10 and not rep["stale"]
        for o in [ground] + props:
            np.testing.assert_allclose(relit_colors(o.data), expected_relit(R, o), rtol=2e-5, atol=1e-6)
        strength(R, 1.7)
    # two props sharing one matrix product still differ by their own colour
    a, b = relit_colors(props[0].data), relit_colors(props[1].data)
    assert not np.allclose(a.mean(axis=0) / a.mean(), b.mean(axis=0) / b.mean(), rtol=1e-3)


def suzanne_and_sphere(R):
    bpy.ops.mesh.primitive_monkey_add(location=(-1.5, 0, 0))
    suz = bpy.context.object
    suz.name = "Suzanne"
    bpy.ops.object.shade_smooth()
    ball = uv_sphere("Ball", segments=16, rings=8, location=(1.5, 0, 0))
    for o in (suz, ball):
        diffuse_material(o, (0.7, 0.7, 0.7))
    bake(R, [suz, ball], suns='AUTO')
    return suz, ball


def add_subdivision(obj):
    obj.modifiers.new("Subdivision", 'SUBSURF').levels = 1


def add_mirror(obj):
    obj.modifiers.new("Mirror", 'MIRROR')


EDITS = {"Subdivision": (add_subdivision, "modifier 'Subdivision' now changes its mesh, which was baked without it"),
         "Mirror": (add_mirror, "modifier 'Mirror' now changes its mesh, which was baked without it"),
         "delete a vertex": (delete_first_vertex, "its mesh was edited since the bake")}


@pytest.mark.parametrize("edit", list(EDITS))
def test_one_stale_object_does_not_stop_the_relight(R, edit):
    """Issue 26: a smooth Suzanne baked without modifiers beside a baked sphere,
    then edited: prt.relight, relight_objects and Live relight the sphere (a
    brighter world, brighter colours), leave Suzanne as it was, and say in one
    warning that it needs a re-bake and why; the panel flags it."""
    suz, ball = suzanne_and_sphere(R)
    fn, reason = EDITS[edit]
    fn(suz)
    bpy.context.view_layer.update()
    suz_before = snapshot(suz.data)
    old = relit_colors(ball.data)
    strength(R, 2.0)
    rep = R.relight_job.relight_objects(R.scene, R.scene.objects)
    assert [o["name"] for o in rep["objects"]] == ["Ball"]
    assert [s["name"] for s in rep["stale"]] == ["Suzanne"] and rep["stale"][0]["reason"].startswith(reason)
    told = [w for w in rep["warnings"] if "re-bake" in w]
    assert told == [f"1 object kept its old colours and needs a re-bake: 'Suzanne' ({rep['stale'][0]['reason']})"]
    assert not any("shape" in w or "expected" in w for w in rep["warnings"]), rep["warnings"]
    np.testing.assert_allclose(relit_colors(ball.data), 2.0 * old, rtol=1e-5, atol=1e-7)
    assert snapshot(suz.data) == suz_before
    assert R.stale.reason_for(suz).startswith(reason) and R.stale.reason_for(ball) is None
    # the operator: finishes (a warning), the same colours
    strength(R, 1.5)
    assert bpy.ops.prt.relight() == {'FINISHED'}
    np.testing.assert_allclose(relit_colors(ball.data), 3.0 * old, rtol=1e-5, atol=1e-7)
    assert snapshot(suz.data) == suz_before
    # Live: the same
    strength(R, 0.5)
    ev = R.live.relight_scene(R.scene, force=True)
    assert ev["objects"] == ["Ball"] and [n for n, _ in ev["stale"]] == ["Suzanne"] and "re-bake" in ev["warning"]
    np.testing.assert_allclose(relit_colors(ball.data), 1.5 * old, rtol=1e-5, atol=1e-7)
    assert snapshot(suz.data) == suz_before
    # over Suzanne alone: one clear error, nothing written
    with pytest.raises(R.PRTError, match="Nothing was relit: 1 object kept its old colours and needs a re-bake"):
        R.relight_job.relight_objects(R.scene, [suz])
    assert snapshot(suz.data) == suz_before


def test_a_re_bake_clears_the_flag(R):
    suz, ball = suzanne_and_sphere(R)
    add_subdivision(suz)
    bpy.context.view_layer.update()
    R.relight_job.relight_objects(R.scene, R.scene.objects)
    assert R.stale.reason_for(suz) is not None
    bake(R, [suz], suns='AUTO')                 # now an evaluated bake through the modifier
    assert R.stale.reason_for(suz) is None
    rep = R.relight_job.relight_objects(R.scene, R.scene.objects)
    assert sorted(o["name"] for o in rep["objects"]) == ["Ball", "Suzanne"] and not rep["stale"]


def test_metadata_is_decoded_once_while_it_is_unchanged(R):
    ball = uv_sphere("Ball", segments=8, rings=4)
    bake(R, [ball], mode='UNSHADOWED')
    first = R.stored_meta.read_meta_shared(ball.data)
    assert R.stored_meta.read_meta_shared(ball.data) is first
    assert first == R.storage.read_meta(ball.data)
    R.storage.update_meta(ball.data, display="ORIGINAL")
    second = R.stored_meta.read_meta_shared(ball.data)
    assert second is not first and second["display"] == "ORIGINAL"
    bake(R, [ball], mode='UNSHADOWED')
    third = R.stored_meta.read_meta_shared(ball.data)
    assert third["bake_id"] != first["bake_id"]
    select_only(bpy.context, [ball])


def test_ringing_is_clamped_and_counted_per_object(R, tmp_path):
    """A one-texel sun, plain SH (suns Off, no deringing): the relit values go
    negative on the dark sides; each object's report counts its own negative
    values (stacked product) and its colours are the product clamped at 0."""
    from blender_helpers import image_world
    from core import hdri
    img = np.full((32, 64, 3), 0.05, np.float32)
    img[6, 20] = 4000.0
    path = tmp_path / "sun.exr"
    hdri.write_exr(path, img)
    image_world(R.scene, bpy.data.images.load(str(path), check_existing=False))
    props = []
    for i in range(4):                  # other sizes: other counts per object
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1 + i % 3, radius=0.4, location=(i * 1.2, 0, 0))
        o = bpy.context.object
        o.name = f"Prop{i}"
        diffuse_material(o, (0.5 + 0.1 * i, 0.5, 0.5))
        props.append(o)
    bake(R, props, suns='OFF', dering='NONE', mode='UNSHADOWED')
    rep = R.relight_job.relight_objects(R.scene, props, dering='NONE')
    counts = {o["name"]: o["clamped_values"] for o in rep["objects"]}
    total = 0
    for o in props:
        t, meta = R.storage.read_transfer(o.data)
        lighting, _ = R.world.world_lighting(R.scene, meta["order"], dering='NONE', suns='OFF')
        raw = t.astype(np.float64) @ np.asarray(lighting, dtype=np.float64)[:t.shape[1]] / np.pi
        # float32 against float64: only values within 1e-6 of 0 may fall either way
        assert abs(counts[o.name] - int(np.count_nonzero(raw < 0))) <= int(np.count_nonzero(np.abs(raw) < 1e-6))
        rgb = np.array([0.5 + 0.1 * int(o.name[-1]), 0.5, 0.5])
        np.testing.assert_allclose(relit_colors(o.data), np.maximum(raw, 0.0) * rgb, rtol=2e-5, atol=1e-5)
        total += counts[o.name]
    assert total > 0 and len(set(counts.values())) > 1, counts


def test_corner_signatures_made_at_once_are_each_meshs_own(R):
    """topology.corner_signatures (a relight's, all meshes at once) gives what
    corner_signature gives mesh by mesh: meshes with odd and even corner counts,
    one without faces, and one whose corners were rotated in place (the same
    counts, other corner vertices), which changes its value and no other's."""
    topo = module(R.ext, "blender.topology")
    bpy.ops.mesh.primitive_monkey_add()
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1)        # 60 corners
    bpy.ops.mesh.primitive_cone_add(vertices=5)                  # 5 x 4 + 5 + 5 = 30 corners
    tri = bpy.data.meshes.new("Tri")
    tri.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])    # 3 corners: odd
    empty = bpy.data.meshes.new("Empty")
    empty.from_pydata([(0, 0, 0)], [], [])
    meshes = [o.data for o in bpy.context.scene.objects] + [tri, empty]
    got = topo.corner_signatures(meshes)
    assert got == [topo.corner_signature(m) for m in meshes]
    assert len({g[4] for g in got[:4]}) == 4 and got[4][4] == 0 and got[3][2] == 3
    cv = np.empty(len(tri.loops), dtype=np.int32)
    tri.loops.foreach_get("vertex_index", cv)
    tri.polygons[0].vertices = [int(v) for v in np.roll(cv, 1)]
    again = topo.corner_signatures(meshes)
    assert again[3] != got[3] and again[3] == topo.corner_signature(tri) and again[:3] == got[:3]
    assert topo.corner_signatures([]) == []
