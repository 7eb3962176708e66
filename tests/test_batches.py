"""Small objects baked in batches (bake/batches.py, bake/shared_chunks.py, issue
24): the batches and the estimate's shares of vertices by closed cases; over a
scene of small props, one pilot per batch, each object's own estimate from its
share of the vertices, chunks cast together giving the transfer bit for bit, and
the shares of a chunked bake giving the one-process bake."""
import numpy as np
import pytest

from blender_helpers import module, select_only


def test_groups_cut_runs_of_small_objects_and_leave_large_ones_alone(ext):
    B = module(ext, "bake.batches")
    names = list("abcdefg")
    counts = [100, 200, 5000, 300, 300, 300, 10]
    assert B.group(names, counts, small=4096, limit=650) == [
        ["a", "b"], ["c"], ["d", "e"], ["f", "g"]]
    assert B.group(["x"], [10]) == [["x"]]
    assert B.group([], []) == []


def test_estimate_vertices_share_out_the_batch_by_count(ext):
    B = module(ext, "bake.batches")
    assert B.estimate_vertices([500], 64) == [64]                 # alone: as ever
    assert B.estimate_vertices([100, 300], 64) == [16, 48]
    assert B.estimate_vertices([1, 1, 1], 64) == [22, 21, 21]     # largest remainders, in order
    got = B.estimate_vertices([10] * 100 + [0], 64, least=2)
    assert got[:100] == [2] * 100 and got[100] == 0                 # at least 2; none without a vertex
    assert sum(B.estimate_vertices([162] * 10 + [289], 64)) == 64


@pytest.fixture
def props(ext):
    import bpy
    demo = module(ext, "demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    objs = []
    for i in range(6):
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, radius=0.3,
                                              location=(-1.5 + 0.6 * i, 0.2 * (i % 2), 0.32))
        objs.append(bpy.context.object)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=15, y_subdivisions=15, size=4.0)
    objs.append(bpy.context.object)
    demo.make_world(bpy.context.scene, demo.bundled_hdri("forest"))
    select_only(bpy.context, objs)
    return bpy.context, objs


def _bake(J, S, context, objs, **kw):
    job = J.BakeJob(context, objs, S.BakeSettings(order=3, rays=64, suns='OFF', skip_unchanged=False, **kw))
    for _ in job.steps():
        pass
    return job


def test_a_batch_shares_one_pilot_and_shares_out_the_estimate(ext, props, monkeypatch):
    J, S, E = module(ext, "job"), module(ext, "settings"), module(ext, "early_stop")
    monkeypatch.setattr(E, "MIN_SAVING", 0.0)
    context, objs = props
    job = _bake(J, S, context, objs)
    assert job.batches.groups == [[o.name for o in objs]]
    stops = [job.results[o.name].report["early_stop"] for o in objs]
    assert all(st["batch_objects"] == len(objs) and st["tau"] == stops[0]["tau"] for st in stops)
    assert stops[0]["pilot_rays"] > 0 and all(st["pilot_rays"] == 0 for st in stops[1:])
    assert stops[0]["pilot_vertices"] == E.PILOT_VERTICES
    # A bake of the ground alone: its own pilot over its own vertices, as ever.
    one = _bake(J, S, context, [objs[-1]])
    assert "batch_objects" not in one.results[objs[-1].name].report["early_stop"]
    assert one.results[objs[-1].name].report["error_estimate_detail"]["vertices"] == 64
    sampling, geometry = module(ext, "core.sampling"), module(ext, "blender.geometry")
    # The job let go of its targets once the batch was done (bake/held.py): the
    # valid vertices from the scene's geometry read anew.
    assert not job.batches.by_name
    geo = geometry.SceneGeometry.from_depsgraph(context.evaluated_depsgraph_get())
    valid = [int(np.count_nonzero(sampling.normalize_normals(geo.target(o).normals)[1])) for o in objs]
    want = module(ext, "bake.batches").estimate_vertices(valid, 64)
    got = [job.results[o.name].report["error_estimate_detail"]["vertices"] for o in objs]
    assert got == want and sum(got) == 64
    for o in objs:                  # each object's own estimate: finite, of its own level
        est = job.results[o.name].report["error_estimate"]
        assert np.isfinite(est["total"]) and est["total"] > 0


def test_chunks_cast_together_give_the_transfer_bit_for_bit(ext, props):
    J, S, C = module(ext, "job"), module(ext, "settings"), module(ext, "bake.shared_chunks")
    context, objs = props
    calls = []
    real = C.parallel.ordered_map

    def counted(fn, items, workers=1, ahead=None):
        items = list(items)
        calls.append(len(items))
        return real(fn, items, workers, ahead)
    import types
    monkey = types.SimpleNamespace(ordered_map=counted)     # the loop's maps only, not the estimate's
    C.parallel, core_parallel = monkey, C.parallel
    try:
        shared = _bake(J, S, context, objs)
        grouped = list(calls)
        calls.clear()
        C.GROUP_CHUNKS, old = 0, C.GROUP_CHUNKS          # every object its own chunks
        try:
            plain = _bake(J, S, context, objs)
        finally:
            C.GROUP_CHUNKS = old
    finally:
        C.parallel = core_parallel
    if shared.engine_info()["threads"] > 1:         # several objects' chunks in one map
        assert max(calls) == 1 and max(grouped) == C.GROUP_CHUNKS * shared.engine_info()["threads"]
        assert len(grouped) < len(calls)
    for o in objs:
        assert np.array_equal(shared.results[o.name].transfer, plain.results[o.name].transfer)
        assert shared.results[o.name].report["rays_cast"] == plain.results[o.name].report["rays_cast"]
        assert (shared.results[o.name].report["leave_out"]["rays_culled"]
                == plain.results[o.name].report["leave_out"]["rays_culled"])


def test_shares_of_a_batched_bake_give_the_one_process_bake(ext, props, monkeypatch):
    J, S = module(ext, "job"), module(ext, "settings")
    monkeypatch.setattr(module(ext, "early_stop"), "MIN_SAVING", 0.0)
    context, objs = props
    full = _bake(J, S, context, objs)
    for i in range(2):
        share = J.BakeJob(context, objs, S.BakeSettings(order=3, rays=64, suns='OFF', skip_unchanged=False),
                          share=(i, 2))
        for _ in share.steps():
            pass
        for o in objs:
            r = share.results[o.name]
            assert np.array_equal(r.transfer.astype(np.float32), full.results[o.name].transfer[r.share.ids])
            assert r.report["early_stop"]["tau"] == full.results[o.name].report["early_stop"]["tau"]
