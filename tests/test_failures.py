"""Failures with nothing lost (issue 6, "Failures").

A cancel (Esc) or an exception anywhere in a bake (reading the world, casting
rays, the error estimate, writing the attributes) leaves every mesh byte-identical
to before, a previous bake included; an interrupted bake re-run gives the clean
bake's bits; save and reload keep the transfer bit for bit; a topology edit makes
relight refuse; undo restores the attributes of the step before.

("Byte-identical" is tests/blender_helpers.snapshot: every attribute's data hash,
the custom properties, the active and render colour, the element counts.)
"""
import inspect
import json
import math
import types

import numpy as np
import pytest

from blender_helpers import bm_mesh, image_world, link_object, module, snapshot
from core import hdri

bpy = pytest.importorskip("bpy")
import bmesh  # noqa: E402


@pytest.fixture
def F(ext):
    bpy.ops.wm.read_homefile(use_empty=True)
    ns = types.SimpleNamespace(ext=ext, scene=bpy.context.scene)
    for name in ("job", "settings", "suns", "relight_job", "estimate", "world", "storage", "geometry",
                 "cache"):
        setattr(ns, name, module(ext, name))
    ns.PRTError = module(ext, "core.errors").PRTError
    ns.stale = module(ext, "bake.stale")
    ns.bake_op = module(ext, "operators.bake")
    ns.transfer = module(ext, "core.transfer")
    ns.cache.clear_all()
    return ns


# --- scene ---------------------------------------------------------------------------

def sun_sky_world(F, tmp_path):
    """A sky with a compact sun (so sun-aware bakes store their .prt_sun attributes)."""
    H, W = 64, 128
    v = 1.0 - (np.arange(H) + 0.5) / H
    el = (v - 0.5) * np.pi
    img = np.empty((H, W, 3), np.float32)
    img[:] = (0.2 + 0.8 * np.maximum(np.sin(el), 0))[:, None, None]
    img[12, 40] = 5000.0                                    # one texel: about 1.7 degrees
    path = tmp_path / "sunsky.exr"
    hdri.write_exr(path, img)
    return image_world(F.scene, bpy.data.images.load(str(path), check_existing=False))


def set_strength(scene, value):
    bg = next(n for n in scene.world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Strength"].default_value = value


def mesh_object(F, name, build, location=(0, 0, 0), smooth=True):
    return link_object(name, bm_mesh(name, build, smooth), location, collection=F.scene.collection)


def pydata_object(F, name, verts, faces, location=(0, 0, 0)):
    """A mesh from fixed lists: the same mesh, face order included, every time
    (bmesh primitives order their faces differently from run to run, and the
    vertex normals' last bit follows the face order)."""
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    for poly in me.polygons:
        poly.use_smooth = True
    me.update()
    obj = bpy.data.objects.new(name, me)
    F.scene.collection.objects.link(obj)
    obj.location = location
    return obj


def uv_sphere_lists(segments=16, rings=8):
    verts = [(0.0, 0.0, 1.0)]
    for r in range(1, rings):
        t = math.pi * r / rings
        verts += [(math.sin(t) * math.cos(2 * math.pi * k / segments),
                   math.sin(t) * math.sin(2 * math.pi * k / segments), math.cos(t)) for k in range(segments)]
    verts.append((0.0, 0.0, -1.0))
    ring = lambda r, k: 1 + (r - 1) * segments + k % segments       # noqa: E731
    faces = [(0, ring(1, k), ring(1, k + 1)) for k in range(segments)]
    faces += [(ring(r, k), ring(r + 1, k), ring(r + 1, k + 1), ring(r, k + 1))
              for r in range(1, rings - 1) for k in range(segments)]
    faces += [(ring(rings - 1, k), len(verts) - 1, ring(rings - 1, k + 1)) for k in range(segments)]
    return verts, faces


def grid_lists(n=7, half=3.0):
    xs = np.linspace(-half, half, n).tolist()
    verts = [(x, y, 0.0) for y in xs for x in xs]
    faces = [(j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i)
             for j in range(n - 1) for i in range(n - 1)]
    return verts, faces


def scene_objects(F, tmp_path):
    """A sphere over a ground grid, and a user colour attribute on the sphere
    (active), so restoring the colour state is tested too."""
    sun_sky_world(F, tmp_path)
    ball = pydata_object(F, "Ball", *uv_sphere_lists(), location=(0, 0, 0.3))
    ground = pydata_object(F, "Ground", *grid_lists(), location=(0, 0, -1.0))
    own = ball.data.color_attributes.new("Paint", 'FLOAT_COLOR', 'POINT')
    buf = np.random.default_rng(0).random(len(ball.data.vertices) * 4).astype(np.float32)
    own.data.foreach_set("color", buf)
    ball.data.color_attributes.active_color = own
    return [ball, ground]


def settings(F, **kw):
    base = dict(mode='SHADOWED', order=4, rays=32, seed=7, chunk=16, suns='AUTO')
    base.update(kw)
    return F.settings.BakeSettings(**base)


def snapshots(objs):
    return [snapshot(o.data) for o in objs]


def prt_state(mesh):
    """Every PRT attribute's bytes and the metadata that does not change per run."""
    attrs = {}
    for a in mesh.color_attributes:
        if a.name.startswith(".prt") or a.name == "prt_relit":
            buf = np.empty(len(a.data) * 4, dtype=np.float32)
            a.data.foreach_get("color", buf)
            attrs[a.name] = buf.tobytes()
    meta = json.loads(mesh["_prt_lighting"]) if "_prt_lighting" in mesh else {}
    volatile = {"bake_id", "last_bake"}
    return attrs, {k: v for k, v in meta.items() if k not in volatile}


def select(objs):
    for o in bpy.context.scene.objects:
        o.select_set(o in objs)
    bpy.context.view_layer.objects.active = objs[0] if objs else None


# --- Esc in the modal operator ---------------------------------------------------------

class FakeOperator:
    """Stands in for the operator instance, so PRT_OT_bake.modal runs as in the UI
    (background mode never runs modal operators): real job and step generator,
    recorded reports, no window timer."""

    def __init__(self, F, job):
        self.cls = F.bake_op.PRT_OT_bake
        self._job = job
        self._steps = job.steps()
        self.reports = []
        self.finished = None
        self._progress = types.SimpleNamespace(update=lambda f, t: None, end=lambda: None)

    def report(self, kind, msg):
        self.reports.append((set(kind), msg))

    def _cleanup(self, context):
        pass

    def _fail(self, exc):
        return self.cls._fail(self, exc)

    def _finished(self, context, report):
        self.finished = report

    def event(self, kind):
        context = types.SimpleNamespace(screen=types.SimpleNamespace(areas=[]))
        return self.cls.modal(self, context, types.SimpleNamespace(type=kind))


def test_escape_mid_bake_closes_the_job_and_changes_nothing(F, tmp_path):
    objs = scene_objects(F, tmp_path)
    select(objs)
    bpy.ops.prt.bake(mode='UNSHADOWED', order=3)            # an earlier bake must survive too
    before = snapshots(objs)
    op = FakeOperator(F, F.job.BakeJob(bpy.context, objs, settings(F)))
    assert op.event('TIMER') == {'RUNNING_MODAL'}
    assert op.event('MOUSEMOVE') == {'RUNNING_MODAL'}
    assert inspect.getgeneratorstate(op._steps) == inspect.GEN_SUSPENDED    # really mid-bake
    assert op.event('ESC') == {'CANCELLED'}
    assert inspect.getgeneratorstate(op._steps) == inspect.GEN_CLOSED
    assert any('WARNING' in k and "cancelled" in m for k, m in op.reports), op.reports
    assert op.finished is None and not op._job.committed
    assert snapshots(objs) == before


def test_modal_run_to_the_end_equals_the_synchronous_bake(F, tmp_path):
    objs = scene_objects(F, tmp_path)
    op = FakeOperator(F, F.job.BakeJob(bpy.context, objs, settings(F)))
    ticks = 0
    while (state := op.event('TIMER')) == {'RUNNING_MODAL'}:
        ticks += 1
        assert ticks < 10000
    assert state == {'FINISHED'} and op.finished is not None
    modal = [prt_state(o.data) for o in objs]
    for o in objs:
        F.storage.clear(o.data)
    F.job.BakeJob(bpy.context, objs, settings(F)).run()
    assert [prt_state(o.data) for o in objs] == modal


# --- exceptions anywhere ----------------------------------------------------------

class Boom(RuntimeError):
    pass


def arm(monkeypatch, owner, name, after=0, exc=Boom):
    """Make owner.name raise exc on its (after+1)-th call; returns the call counter."""
    real = getattr(owner, name)
    calls = {"n": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > after:
            raise exc(f"simulated failure in {name}")
        return real(*args, **kwargs)
    monkeypatch.setattr(owner, name, failing)
    return calls


FAILURE_POINTS = {
    "world": lambda F: (F.world, "world_lighting", 0),
    "geometry": lambda F: (F.geometry.SceneGeometry, "target", 1),          # the second object
    "rays": lambda F: (F.geometry.BakeTarget, "occlusion", 3),
    "estimate": lambda F: (F.estimate, "estimate_error", 1),
    "sun rays": lambda F: (F.suns, "cast_visibility", 1),
    "commit, second object": lambda F: (F.storage, "stage_bake", 1),
    "inside a write": lambda F: (F.storage, "_rgba", 3),
    "keyboard interrupt inside a write": lambda F: (F.storage, "_rgba", 8),
}


@pytest.mark.parametrize("point", list(FAILURE_POINTS))
def test_exception_anywhere_leaves_every_mesh_as_it_was(F, tmp_path, monkeypatch, point):
    """A failure at any point of a re-bake: both meshes, each with an earlier bake,
    are byte-identical afterwards, and the earlier bake still relights."""
    objs = scene_objects(F, tmp_path)
    F.job.BakeJob(bpy.context, objs, settings(F, mode='UNSHADOWED', order=3)).run()
    before = snapshots(objs)
    owner, name, after = FAILURE_POINTS[point](F)
    exc = KeyboardInterrupt if "keyboard" in point else Boom
    calls = arm(monkeypatch, owner, name, after, exc)
    with pytest.raises((Boom, KeyboardInterrupt, F.PRTError)):
        F.job.BakeJob(bpy.context, objs, settings(F, skip_unchanged=False)).run()
    assert calls["n"] > after, "the failure point was never reached"
    monkeypatch.undo()
    assert snapshots(objs) == before
    F.relight_job.relight_objects(F.scene, objs)                      # the earlier bake is intact


def test_exception_through_the_operator_reports_and_changes_nothing(F, tmp_path, monkeypatch):
    objs = scene_objects(F, tmp_path)
    select(objs)
    before = snapshots(objs)
    arm(monkeypatch, F.storage, "_rgba", 6, MemoryError)      # in the second object's writes
    with pytest.raises(RuntimeError, match="nothing was changed.*simulated failure"):
        bpy.ops.prt.bake(mode='SHADOWED', order=3, rays=8)
    assert snapshots(objs) == before


# --- interrupted, then re-run ------------------------------------------------------------

@pytest.mark.parametrize("how", ["closed after a few steps", "exception mid-rays", "committed other settings"])
def test_interrupted_then_rerun_equals_one_clean_bake(F, tmp_path, monkeypatch, how):
    """With a fixed seed, a bake interrupted (closed, failed or replaced by one of
    other settings) and then run again stores exactly the bits of one clean bake in
    a fresh scene, projection cache cold."""
    objs = scene_objects(F, tmp_path)
    if how == "closed after a few steps":
        steps = F.job.BakeJob(bpy.context, objs, settings(F)).steps()
        for _ in range(5):
            next(steps)
        steps.close()
    elif how == "exception mid-rays":
        arm(monkeypatch, F.geometry.BakeTarget, "occlusion", 4)
        with pytest.raises(Boom):
            F.job.BakeJob(bpy.context, objs, settings(F)).run()
        monkeypatch.undo()
    else:
        F.job.BakeJob(bpy.context, objs, settings(F, order=6, rays=16, seed=1)).run()
    F.job.BakeJob(bpy.context, objs, settings(F)).run()
    rerun = [prt_state(o.data) for o in objs]

    bpy.ops.wm.read_homefile(use_empty=True)
    F.cache.clear_all()
    F.scene = bpy.context.scene
    (tmp_path / "clean").mkdir()
    clean_objs = scene_objects(F, tmp_path / "clean")
    F.job.BakeJob(bpy.context, clean_objs, settings(F)).run()
    clean = [prt_state(o.data) for o in clean_objs]
    assert [sorted(a) for a, _ in rerun] == [sorted(a) for a, _ in clean]
    for (a_rerun, m_rerun), (a_clean, m_clean) in zip(rerun, clean):
        for name in a_clean:
            assert a_rerun[name] == a_clean[name], name
        assert m_rerun == m_clean


# --- save and reload ---------------------------------------------------------------

def test_save_and_reload_keep_the_transfer_bit_for_bit(F, tmp_path):
    objs = scene_objects(F, tmp_path)
    F.job.BakeJob(bpy.context, objs, settings(F)).run()
    F.relight_job.relight_objects(F.scene, objs)          # relit from the stored transfer
    saved = {o.name: prt_state(o.data) for o in objs}
    full = {o.name: snapshot(o.data) for o in objs}
    assert any(".prt_sun" in saved[o.name][0] for o in objs)     # sun-aware data is kept too
    path = str(tmp_path / "baked.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_homefile(use_empty=True)
    F.cache.clear_all()
    bpy.ops.wm.open_mainfile(filepath=path)
    scene = bpy.context.scene
    for name, state in saved.items():
        mesh = scene.objects[name].data
        assert prt_state(mesh) == state
        assert snapshot(mesh) == full[name]
        t, meta = F.storage.read_transfer(mesh)
        assert np.all(np.isfinite(t)) and t.shape[1] == 16
    # a relight after reload, same world: the same colours as before saving
    F.relight_job.relight_objects(scene, [scene.objects[n] for n in saved])
    for name, (attrs, _) in saved.items():
        now, _ = prt_state(scene.objects[name].data)
        assert now["prt_relit"] == attrs["prt_relit"]
    # and it follows the world: twice the strength, twice the colours
    set_strength(scene, 2.0)
    F.relight_job.relight_objects(scene, [scene.objects[n] for n in saved])
    for name, (attrs, _) in saved.items():
        was = np.frombuffer(attrs["prt_relit"], dtype=np.float32).reshape(-1, 4)[:, :3]
        now = np.frombuffer(prt_state(scene.objects[name].data)[0]["prt_relit"],
                            dtype=np.float32).reshape(-1, 4)[:, :3]
        np.testing.assert_allclose(now, 2 * was, rtol=1e-5, atol=1e-7)


# --- topology edits -----------------------------------------------------------------

def triangulated_grid(F, name="Tri", location=(0, 0, 0)):
    def build(bm):
        bmesh.ops.create_grid(bm, x_segments=4, y_segments=4, size=1.0)
        bmesh.ops.triangulate(bm, faces=bm.faces[:])
    return mesh_object(F, name, build, location)


def relit(obj):
    """The object's prt_relit colours (RGB rows)."""
    attr = obj.data.color_attributes["prt_relit"]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :3]


def edit_mesh(obj, fn):
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    fn(bm)
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()


def rotate_one_edge(bm):
    """Flip the diagonal of one inner quad: every count stays, the topology changes."""
    bm.edges.ensure_lookup_table()
    inner = [e for e in bm.edges if len(e.link_faces) == 2
             and all(len(f.verts) == 3 for f in e.link_faces)]
    bmesh.ops.rotate_edges(bm, edges=[inner[len(inner) // 2]], use_ccw=True)


@pytest.mark.parametrize("edit", ["delete a vertex", "rotate an edge (counts unchanged)",
                                  "subdivide", "merge two vertices"])
@pytest.mark.parametrize("cached", [True, False])
def test_topology_edit_makes_relight_skip_that_object_and_relight_the_others(F, tmp_path, edit, cached):
    """After a topology edit, a relight leaves that object as it was, names it in one
    warning an artist can act on ("needs a re-bake", what changed), and relights
    the untouched baked one -- whether or not the transfer is in the relight's
    in-memory cache; over the edited object alone it refuses and writes nothing."""
    sun_sky_world(F, tmp_path)
    tri = triangulated_grid(F)
    other = triangulated_grid(F, "Other", (3, 0, 0))
    F.job.BakeJob(bpy.context, [tri, other], settings(F, mode='UNSHADOWED', order=3)).run()
    if cached:
        F.relight_job.relight_objects(F.scene, [tri, other])           # fills the transfer cache
    else:
        F.cache.clear_all()
    fn = {"delete a vertex": lambda bm: (bm.verts.ensure_lookup_table(),
                                         bmesh.ops.delete(bm, geom=[bm.verts[0]], context='VERTS')),
          "rotate an edge (counts unchanged)": rotate_one_edge,
          "subdivide": lambda bm: bmesh.ops.subdivide_edges(bm, edges=bm.edges[:3], cuts=1),
          "merge two vertices": lambda bm: (bm.verts.ensure_lookup_table(),
                                            bmesh.ops.pointmerge(bm, verts=bm.verts[:2],
                                                                 merge_co=bm.verts[0].co))}[edit]
    counts = (len(tri.data.vertices), len(tri.data.edges), len(tri.data.polygons), len(tri.data.loops))
    edit_mesh(tri, fn)
    if edit.startswith("rotate"):
        assert (len(tri.data.vertices), len(tri.data.edges), len(tri.data.polygons),
                len(tri.data.loops)) == counts
    tri_before = snapshot(tri.data)
    with pytest.raises(F.PRTError, match="Nothing was relit: 1 object kept its old colours and needs a re-bake: 'Tri' "
                                      r"\(its mesh was edited since the bake"):
        F.relight_job.relight_objects(F.scene, [tri])
    assert snapshot(tri.data) == tri_before
    # the other object is relit: a brighter world gives it brighter colours
    F.scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value *= 2.0
    old = relit(other)
    rep = F.relight_job.relight_objects(F.scene, [tri, other])
    assert [o["name"] for o in rep["objects"]] == ["Other"]
    assert rep["stale"] == [{"name": "Tri", "reason": F.stale.EDITED}]
    assert any(w.startswith("1 object kept its old colours and needs a re-bake: 'Tri' (its mesh was edited")
               for w in rep["warnings"]), rep["warnings"]
    np.testing.assert_allclose(relit(other), 2.0 * old, rtol=1e-5, atol=1e-7)
    assert snapshot(tri.data) == tri_before
    # the operator: the same (a warning, not an error), and the panel flags 'Tri'
    F.scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value *= 2.0
    assert bpy.ops.prt.relight() == {'FINISHED'}
    np.testing.assert_allclose(relit(other), 4.0 * old, rtol=1e-5, atol=1e-7)
    assert snapshot(tri.data) == tri_before
    assert F.stale.reason_for(tri) == F.stale.EDITED and F.stale.reason_for(other) is None
    from test_ui import draw
    select([tri])
    bpy.context.view_layer.objects.active = tri
    lines = [e[1] for e in draw(F.ext.panels.object_data.PRT_PT_object_data, bpy.context) if e[0] == "label"]
    assert f"Needs a re-bake: {F.stale.EDITED}" in lines, lines


def test_moving_vertices_keeps_the_bake_usable(F, tmp_path):
    """Documented: moving vertices (same topology) does not invalidate the bake;
    relight still works with the transfer of the old shape until re-baked."""
    sun_sky_world(F, tmp_path)
    tri = triangulated_grid(F)
    F.job.BakeJob(bpy.context, [tri], settings(F, mode='UNSHADOWED', order=3)).run()
    t0 = F.storage.read_transfer(tri.data)[0].copy()
    tri.data.vertices[0].co.z += 0.3
    F.relight_job.relight_objects(F.scene, [tri])
    np.testing.assert_array_equal(F.storage.read_transfer(tri.data)[0], t0)


# --- undo ----------------------------------------------------------------------------

def test_undo_restores_the_previous_bake_and_relight(F, tmp_path):
    """Undo after a re-bake restores the first bake bit for bit (not just "no bake"),
    undo after a relight the colours before it, and a relight after the undo uses
    the restored transfer, not the undone one."""
    objs = scene_objects(F, tmp_path)
    select(objs)
    bpy.ops.prt.bake(mode='UNSHADOWED', order=3, suns='OFF')
    bpy.ops.ed.undo_push(message="bake 1")
    first = {o.name: prt_state(o.data) for o in objs}
    bpy.ops.prt.bake(mode='SHADOWED', order=4, rays=16, suns='AUTO')
    bpy.ops.ed.undo_push(message="bake 2")
    second = {o.name: prt_state(o.data) for o in objs}
    assert second != first
    bpy.ops.ed.undo()
    objs = [bpy.context.scene.objects[n] for n in first]
    assert {o.name: prt_state(o.data) for o in objs} == first
    # relight now: from the first bake's transfer (the cache holds the second's)
    set_strength(bpy.context.scene, 3.0)
    bpy.ops.prt.relight()
    bpy.ops.ed.undo_push(message="relight")
    for o in objs:
        was = np.frombuffer(first[o.name][0]["prt_relit"], np.float32).reshape(-1, 4)[:, :3]
        now = np.frombuffer(prt_state(o.data)[0]["prt_relit"], np.float32).reshape(-1, 4)[:, :3]
        np.testing.assert_allclose(now, 3 * was, rtol=1e-5, atol=1e-7)
    bpy.ops.ed.undo()
    objs = [bpy.context.scene.objects[n] for n in first]
    assert {o.name: prt_state(o.data) for o in objs} == first
