"""Stale lightmaps (issue 23): a lightmap whose UVs, faces or stored transfer no
longer fit it is skipped by Relight and Live with one clear line, and the panel
says why (bake/stale.py); an image resized since its bake is written back at its
baked size; live relighting decodes a lightmap's metadata once."""
import re

import numpy as np
import pytest

from blender_helpers import constant_world, module, select_only
from test_ui import draw

bpy = pytest.importorskip("bpy")


@pytest.fixture(scope="module")
def M(ext):
    import types
    names = ("blender.lightmap_store", "bake.stale", "bake.relight_job", "live")
    ns = types.SimpleNamespace(**{n.rsplit(".", 1)[-1]: module(ext, n) for n in names})
    ns.panel = ext.panels.object_data.PRT_PT_object_data
    return ns


def bake(objects, **kw):
    select_only(bpy.context, list(objects))
    return bpy.ops.prt.bake(**dict(dict(order=3, mode='UNSHADOWED', suns='OFF'), **kw))


def pixels(image):
    w, h = image.size
    px = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[..., :3].copy()


def panel_lines(M, obj):
    select_only(bpy.context, [obj])
    bpy.context.view_layer.objects.active = obj
    return [e[1] for e in draw(M.panel, bpy.context) if e[0] == "label"]


def strength(scene, factor):
    bg = next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value *= factor


@pytest.fixture
def floor_and_ball(clean_scene):
    """A 2 x 2 grid floor baked to a 16 px lightmap, a ball baked per vertex."""
    constant_world(clean_scene, (0.6, 0.7, 0.8))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=2, y_subdivisions=2, size=2.0)
    floor = bpy.context.object
    bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=6, radius=0.3, location=(0.0, 0.0, 0.5))
    ball = bpy.context.object
    assert bake([floor], target='IMAGE', image_size=16) == {'FINISHED'}
    assert bake([ball]) == {'FINISHED'}
    return clean_scene, floor, ball


def _move_a_uv(obj):
    obj.data.uv_layers["UVMap"].data[0].uv = (0.3, 0.2)


def _delete_a_face(obj):
    import bmesh
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bm.faces.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.faces[0]], context='FACES_ONLY')
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()


def _subdivide(obj):
    obj.modifiers.new("Subdivision", 'SUBSURF').levels = 1


def _remove_the_store(obj, M):
    bpy.data.meshes.remove(bpy.data.meshes[M.lightmap_store.read_meta(obj.data)["store"]])


@pytest.mark.parametrize("edit, reason", [
    ("uv", "its UV map 'UVMap' or its faces changed since its lightmap was baked"),
    ("face", "its UV map 'UVMap' or its faces changed since its lightmap was baked"),
    ("modifier", "its UV map 'UVMap' or its faces changed since its lightmap was baked"),
    ("store", "its lightmap's stored transfer is missing or damaged"),
    ("rename", "its UV map 'UVMap' is gone (renamed or deleted since its lightmap was baked)"),
])
def test_a_stale_lightmap_is_skipped_with_one_line_and_flagged(floor_and_ball, M, edit, reason):
    scene, floor, ball = floor_and_ball
    image = M.lightmap_store.images(floor.data)[0]
    before = pixels(image)
    {"uv": _move_a_uv, "face": _delete_a_face, "modifier": _subdivide,
     "store": lambda o: _remove_the_store(o, M),
     "rename": lambda o: setattr(o.data.uv_layers["UVMap"], "name", "Renamed")}[edit](floor)
    strength(scene, 2.0)
    # alone: nothing to relight, one clear error, the image untouched
    with pytest.raises(M.relight_job.BakeInputError, match=r"Nothing was relit: 1 object kept its old colours "
                                                           r"and needs a re-bake: 'Grid' \("
                                                           + re.escape(reason)):
        M.relight_job.relight_objects(scene, [floor])
    np.testing.assert_array_equal(pixels(image), before)
    # the operator (the scene's baked objects): the ball relit, a warning names the floor
    assert bpy.ops.prt.relight() == {'FINISHED'}
    np.testing.assert_array_equal(pixels(image), before)
    strength(scene, 2.0)
    # with the ball: the ball is relit, the floor skipped and named in the report
    rep = M.relight_job.relight_objects(scene, [floor, ball])
    assert [o["name"] for o in rep["objects"]] == ["Sphere"]
    assert len(rep["stale"]) == 1 and rep["stale"][0]["name"] == "Grid"
    assert rep["stale"][0]["reason"].startswith(reason)
    assert any(w.startswith(f"1 object kept its old colours and needs a re-bake: 'Grid' ({reason}")
               for w in rep["warnings"]), rep["warnings"]
    np.testing.assert_array_equal(pixels(image), before)
    # the panel says why, for the floor only
    lines = panel_lines(M, floor)
    assert any(t.startswith("Lightmap 16 px on UV map 'UVMap'") for t in lines), lines
    assert any(t.startswith(f"Needs a re-bake: {reason}") for t in lines), lines
    assert not any(t.startswith("Needs a re-bake") for t in panel_lines(M, ball))
    # Live skips it the same way, with its line
    strength(scene, 2.0)
    event = M.live.relight_scene(scene, force=True)
    assert event["objects"] == ["Sphere"]
    assert [name for name, _ in event["stale"]] == ["Grid"]
    assert any(s.startswith(f"Grid: needs a re-bake: {reason}") for s in event["skipped"]), event["skipped"]
    np.testing.assert_array_equal(pixels(image), before)
    # a re-bake clears the flag
    assert bake([floor], target='IMAGE', image_size=16) == {'FINISHED'}
    assert M.stale.lightmap_reason_for(floor) is None
    assert not any(t.startswith("Needs a re-bake") for t in panel_lines(M, floor))


def test_undoing_the_uv_edit_makes_the_lightmap_relightable_again(floor_and_ball, M):
    scene, floor, ball = floor_and_ball
    uv = floor.data.uv_layers["UVMap"].data[0]
    old = tuple(uv.uv)
    image = M.lightmap_store.images(floor.data)[0]
    before = pixels(image)
    uv.uv = (0.3, 0.2)
    M.relight_job.relight_objects(scene, [floor, ball])
    assert M.stale.lightmap_reason_for(floor) is not None
    uv.uv = old
    strength(scene, 2.0)
    rep = M.relight_job.relight_objects(scene, [floor, ball])
    assert sorted(o["name"] for o in rep["objects"]) == ["Grid", "Sphere"] and rep["stale"] == []
    assert M.stale.lightmap_reason_for(floor) is None
    np.testing.assert_allclose(pixels(image), 2.0 * before, rtol=1e-4, atol=1e-6)


def test_a_resized_image_is_written_back_at_its_baked_size(floor_and_ball, M):
    scene, floor, _ = floor_and_ball
    select_only(bpy.context, [floor])
    assert bpy.ops.prt.use_in_material() == {'FINISHED'}
    relit, irradiance = M.lightmap_store.images(floor.data)
    before = pixels(relit)
    relit.scale(8, 8)
    lines = panel_lines(M, floor)
    assert f"Image '{relit.name}' is 8 x 8, baked at 16 x 16: Relight writes it back at that size" in lines, lines
    names = sorted(i.name for i in bpy.data.images)
    strength(scene, 3.0)
    assert bpy.ops.prt.relight() == {'FINISHED'}
    assert tuple(relit.size) == (16, 16)
    np.testing.assert_allclose(pixels(relit), 3.0 * before, rtol=1e-4, atol=1e-6)
    assert sorted(i.name for i in bpy.data.images) == names         # no new image beside it
    node = floor.material_slots[0].material.node_tree.nodes["PRT Relit Attribute"]
    assert node.image == relit                  # the material still shows it
    assert not any("x 8" in t for t in panel_lines(M, floor))


def test_live_decodes_a_lightmaps_metadata_once(floor_and_ball, M, monkeypatch):
    """Live relighting runs on every depsgraph update: while the world and the
    lightmap are unchanged it must not decode the lightmap's JSON again."""
    scene, floor, _ = floor_and_ball
    M.live.relight_scene(scene, force=True)
    calls = []
    read = M.lightmap_store.read_meta
    monkeypatch.setattr(M.lightmap_store, "read_meta", lambda mesh: calls.append(mesh.name) or read(mesh))
    for _ in range(5):
        assert M.live.relight_scene(scene) is None          # nothing changed: nothing to do
    assert calls == []
    strength(scene, 2.0)                                    # a change: relit, the JSON read again
    assert "Grid" in M.live.relight_scene(scene)["objects"]
