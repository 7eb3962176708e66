"""Per-corner bakes (issue 15): a flat or hard-edged mesh is baked per distinct
(vertex, corner normal) pair and stored per face corner (core.corners,
blender/storage.py).  Bake, relight, a live turn, save and reload, toggle, clear,
chunks and merge, suns and bounces all keep the CORNER domain; the closed form of
the linear world a + b z (a + (2/3) b N_z per corner normal) is the reference.
"""
import numpy as np
import pytest

from blender_helpers import module, select_only
from test_geometry_extreme import A, B_, bm_mesh, linear_world, snapshot
from test_modifiers import P, relight_or_turn_live, turn_world  # noqa: F401 (P: the fixture)

bpy = pytest.importorskip("bpy")
import bmesh  # noqa: E402


def colors(mesh, name="prt_relit", channels=3):
    attr = mesh.attributes[name]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :channels].astype(np.float64)


def corner_normals(mesh, matrix=None):
    buf = np.empty(len(mesh.loops) * 3, dtype=np.float32)
    mesh.corner_normals.foreach_get("vector", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def scene_objects(P):
    """A flat box (corner normals differ) standing on a flat ground (all one normal:
    stays per vertex), the box turned so its faces are not axis-aligned."""
    box = bm_mesh("Box", lambda bm: bmesh.ops.create_cube(bm, size=1.0), smooth=False)
    obj = bpy.data.objects.new("Box", box)
    P.scene.collection.objects.link(obj)
    obj.location = (0.2, -0.1, 0.8)
    obj.rotation_euler = (0.4, 0.3, 0.2)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=6, y_subdivisions=6, size=4.0)
    ground = bpy.context.object
    bpy.context.view_layer.update()
    return obj, ground


def bake(objects, **kw):
    select_only(bpy.context, objects)
    kw.setdefault("suns", 'OFF')
    bpy.ops.prt.bake(**kw)


def world_normals(obj):
    m = np.array(obj.matrix_world.to_3x3().inverted().transposed())
    n = corner_normals(obj.data) @ m.T
    return n / np.linalg.norm(n, axis=1)[:, None]


def test_flat_box_is_stored_per_corner_and_relights_exactly(P, tmp_path):
    linear_world(P, tmp_path)
    box, ground = scene_objects(P)
    bake([box, ground], mode='UNSHADOWED', order=3, dering='NONE')
    P.scene.prt_lighting.dering = 'NONE'
    meta = P.storage.read_meta(box.data)
    assert meta["domain"] == 'CORNER' and meta["format_version"] == 2
    assert "domain" not in P.storage.read_meta(ground.data)        # a flat ground: one normal per vertex
    for a in box.data.color_attributes:
        if a.name.startswith((".prt", "prt")):
            assert a.domain == 'CORNER' and len(a.data) == 24, a.name
    np.testing.assert_allclose(colors(box.data)[:, 0], A + 2 * B_ / 3 * world_normals(box)[:, 2],
                               rtol=1e-5, atol=1e-6)
    # a relight after a turn about X, then a live turn: the closed form at R^T z
    for step, angle in enumerate((0.9, -0.5)):
        turn_world(P, angle)
        relight_or_turn_live(P, step, "Box")
        axis = np.array([0.0, np.sin(angle), np.cos(angle)])
        np.testing.assert_allclose(colors(box.data)[:, 0], A + 2 * B_ / 3 * (world_normals(box) @ axis),
                                   rtol=1e-5, atol=1e-6)
    P.scene.prt_lighting.live = False


def test_save_reload_toggle_and_clear(P, tmp_path):
    linear_world(P, tmp_path)
    box, ground = scene_objects(P)
    user = box.data.color_attributes.new("Paint", 'BYTE_COLOR', 'CORNER')
    box.data.color_attributes.active_color = user
    before = snapshot(box.data)
    bake([box, ground], mode='SHADOWED', order=3, rays=16)
    stored = {a.name: colors(box.data, a.name, 4) for a in box.data.color_attributes if "prt" in a.name}
    path = str(tmp_path / "corners.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    box = bpy.data.objects["Box"]
    for name, values in stored.items():
        np.testing.assert_array_equal(colors(box.data, name, 4), values)
    select_only(bpy.context, [box, bpy.data.objects["Grid"]])
    bpy.ops.prt.relight()
    np.testing.assert_allclose(colors(box.data), stored["prt_relit"][:, :3], rtol=1e-6, atol=1e-7)
    assert box.data.color_attributes.active_color_name == "prt_relit"
    bpy.ops.prt.toggle()
    assert box.data.color_attributes.active_color_name == "Paint"
    bpy.ops.prt.toggle()
    assert box.data.color_attributes.active_color_name == "prt_relit"
    bpy.ops.prt.clear()
    assert snapshot(box.data) == before


def test_chunks_merge_to_the_one_process_bake(P, tmp_path):
    """Three shares of the elements, merged: every attribute bit for bit the bake of
    one process (fixed seed)."""
    P.demo_scene.make_world(P.scene, P.demo_scene.bundled_hdri("forest"))
    box, ground = scene_objects(P)
    settings = P.settings.BakeSettings(mode='SHADOWED', order=3, rays=32, seed=3, suns='OFF')
    P.job.BakeJob(bpy.context, [box, ground], settings).run()
    one = {a.name: colors(box.data, a.name, 4) for a in box.data.color_attributes if "prt" in a.name}
    P.storage.clear(box.data)
    P.storage.clear(ground.data)
    parts = []
    for i in range(3):
        job = P.job.BakeJob(bpy.context, [box, ground], settings, share=(i, 3))
        for _ in job.steps():
            pass
        path = str(tmp_path / f"p{i}.npz")
        job.write_part(path)
        parts.append(P.parts.read_part(path))
    rep = P.job.BakeJob(bpy.context, [box, ground], settings, parts=parts).run()
    assert next(o for o in rep["objects"] if o["name"] == "Box")["domain"] == 'CORNER'
    for name, values in one.items():
        np.testing.assert_array_equal(colors(box.data, name, 4), values, err_msg=name)


def test_suns_keep_the_corners(P, tmp_path):
    """A sun-aware bake (the sun's visibility per corner) relights after a turn (its
    sun rays cast again per element, spread to the corners)."""
    P.demo_scene.make_world(P.scene, P.demo_scene.bundled_hdri("sunset"), rotation=(0.0, 0.0, 0.6))
    box, ground = scene_objects(P)
    bake([box, ground], mode='SHADOWED', order=3, rays=16, suns='AUTO')
    vis = colors(box.data, ".prt_sun", 4)
    assert box.data.attributes[".prt_sun"].domain == 'CORNER' and len(vis) == 24
    assert 0 < vis[:, 0].mean() < 1                       # some faces see the sun, some not
    mapping = next(n for n in P.scene.world.node_tree.nodes if n.type == 'MAPPING')
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, 2.4)
    select_only(bpy.context, [box, ground])
    bpy.ops.prt.relight()
    assert not np.array_equal(colors(box.data, ".prt_sun", 4), vis)


def test_bounces_keep_the_corners_against_cycles(P):
    """An interreflected bake (1 bounce) bounces the ground's light onto the box's
    faces per corner, as Cycles' one-bounce bake (DIRECT + INDIRECT, max and diffuse
    bounces 1, 128 spp, per corner) does: the faces turned to the ground, which
    see little sky, gain many times their direct light (measured: 0.036 -> 0.600,
    Cycles 0.031 -> 0.591), and every corner is within 8% of Cycles."""
    P.demo_scene.make_world(P.scene, P.demo_scene.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))
    box, ground = scene_objects(P)
    for o in (box, ground):
        o.data.materials.append(P.demo_scene.principled(o.name, (0.8, 0.8, 0.8)))
    bake([box, ground], mode='SHADOWED', order=8, rays=64)
    direct = colors(box.data)
    bake([box, ground], mode='INTERREFLECTED', order=8, rays=64, bounces=1)
    bounced = colors(box.data)
    assert box.data.attributes["prt_relit"].domain == 'CORNER' and bounced.shape == (24, 3)
    P.scene.cycles.max_bounces = P.scene.cycles.diffuse_bounces = 1
    refs = module(P.ext, "references")
    ref_direct = refs.cycles_bake(P.scene, [box], samples=128, with_color=True, domain='CORNER')["Box"]
    ref = refs.cycles_bake(P.scene, [box], samples=128, with_color=True, indirect=True,
                           domain='CORNER')["Box"]
    down = np.array([n[2] < -0.5 for n in world_normals(box)])
    gain, ref_gain = (bounced - direct)[down].mean(), (ref - ref_direct)[down].mean()
    err = module(P.ext, "core.error").rel_rmse(bounced, ref)
    print(f"\nbox per corner, 1 bounce: down faces {direct[down].mean():.3f} -> {bounced[down].mean():.3f}"
          f" (Cycles {ref_direct[down].mean():.3f} -> {ref[down].mean():.3f}), all corners {err:.2%}")
    assert ref_gain > 5 * ref_direct[down].mean()          # the reference does bounce
    assert 0.85 < gain / ref_gain < 1.15
    assert err < 0.08
