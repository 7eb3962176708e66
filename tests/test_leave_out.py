"""Leave-out (core.adaptive and the bake pipeline): the exact open-hemisphere test,
adaptive rays, the Auto order, skipping unchanged bakes and the relight cache.

References: brute-force point tests for the bound test; the closed-form half-space
integral of tests/test_core_transfer.py for the adaptive estimator; the plain
fixed-ray bake for "leave-out changes nothing where it claims to be exact"."""
import json

import numpy as np
import pytest

from core import adaptive as A
from core import sampling as S
from core.transfer import shadowed_transfer, unshadowed_transfer
from test_core_transfer import ref_halfspace


# --- core: the bound test -------------------------------------------------------------

def brute_open(points, positions, normals, lift, margin):
    n = normals / np.linalg.norm(normals, axis=1)[:, None]
    h = points @ n.T - np.einsum("ij,ij->i", n, positions)[None, :]
    return h.max(axis=0) <= 0.5 * lift - margin


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_open_hemisphere_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(1500, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    blobs = rng.normal(size=(300, 3)) * 0.2 + rng.normal(size=(1, 3)) * 1.5      # one occluder
    flat = np.c_[rng.uniform(-3, 3, (400, 2)), np.full(400, -1.2)]                # a floor
    pts = np.concatenate([d, blobs, flat])
    cells = A.OccluderCells(pts, leaf=8)
    lift = np.full(len(d), 1e-5)
    got = cells.open_hemisphere(d, d, lift)
    want = brute_open(pts, d, d, lift, cells.margin)
    assert np.array_equal(got, want)
    assert 0 < got.sum() < len(d)          # a real mix of open and covered vertices


def test_open_hemisphere_margin_and_invalid_normals():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    p = np.zeros((4, 3))
    n = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 0.0], [np.nan, 0, 1]])
    cells = A.OccluderCells(np.concatenate([pts, [[0.5, 0.0, 0.4e-5]]]))
    # a point at height 0.4e-5 is below half the lift 1e-5 (open), above half of 0.6e-5 (not)
    got = cells.open_hemisphere(p, n, np.array([1e-5, 0.6e-5, 1e-5, 1e-5]))
    assert got.tolist() == [True, False, False, False]
    assert A.OccluderCells(np.zeros((0, 3))).open_hemisphere(p[:2], n[:2], 1e-5).tolist() == [True, True]


def test_convex_point_set_is_all_open():
    # Vertex normals of a convex polytope's vertices, averaged from the faces, lie in
    # the normal cone: every tangent plane supports the hull.
    rng = np.random.default_rng(5)
    d = rng.normal(size=(800, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    d *= [1.0, 2.0, 0.5]                     # an ellipsoid: convex, not a sphere
    normals = d / np.array([1.0, 2.0, 0.5]) ** 2
    assert A.OccluderCells(d).open_hemisphere(d, normals, np.full(len(d), 1e-5)).all()


# --- core: adaptive rays ---------------------------------------------------------------

@pytest.fixture(scope="module")
def halfspace():
    rng = np.random.default_rng(123)
    k = 240
    normals = rng.normal(size=(k, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    h = rng.uniform(-0.7, 0.7, k)
    h[:80] = -2.0                            # never occluded
    h[80:120] = 2.0                          # always occluded
    lighting = rng.normal(size=(25, 3)) * 0.3
    lighting[0] += 2.0
    ref = np.array([ref_halfspace(normals[i], max(h[i], -1.0), 5) if h[i] < 1 else np.zeros(25)
                    for i in range(k)])
    return normals, h, lighting, ref


def _occ_for(h):
    def occ_for(rows):
        hr = h[rows]
        return lambda dirs: dirs[..., 2] < hr[:, None]
    return occ_for


def test_adaptive_is_chunk_independent_and_deterministic(halfspace):
    normals, h, lighting, _ = halfspace
    ids = np.arange(len(normals))
    whole = A.adaptive_transfer(normals, 5, 256, _occ_for(h), ids, 7, lighting, 0.004)
    again = A.adaptive_transfer(normals, 5, 256, _occ_for(h), ids, 7, lighting, 0.004)
    assert np.array_equal(whole.transfer, again.transfer) and np.array_equal(whole.rays, again.rays)
    order = np.random.default_rng(0).permutation(len(ids))
    for size in (1, 17, 100):
        t = np.zeros_like(whole.transfer)
        r = np.zeros_like(whole.rays)
        for a in range(0, len(ids), size):
            rows = order[a:a + size]
            part = A.adaptive_transfer(normals[rows], 5, 256, lambda sub, rows=rows: _occ_for(h)(rows[sub]),
                                       ids[rows], 7, lighting, 0.004)
            t[rows], r[rows] = part.transfer, part.rays
        assert np.array_equal(t, whole.transfer) and np.array_equal(r, whole.rays)


def test_without_target_it_is_the_plain_bake(halfspace):
    normals, h, lighting, _ = halfspace
    ids = np.arange(len(normals))
    res = A.adaptive_transfer(normals, 5, 96, _occ_for(h), ids, 3, lighting, 0.0)
    plain = shadowed_transfer(normals, 5, 96, _occ_for(h)(ids), S.vertex_seeds(3, ids), lighting)
    assert np.array_equal(res.transfer, plain.transfer)
    assert res.rays_cast == plain.rays_cast == 96 * len(ids)


def test_adaptive_spends_rays_on_shadow_edges_and_meets_the_target(halfspace):
    normals, h, lighting, ref = halfspace
    ids = np.arange(len(normals))
    level = A.relit_level(normals, 5, lighting)
    bound = np.ones(len(ids))
    bound[:40] = 0.0                 # known to be unoccludable (what the bound test says)
    res = A.adaptive_transfer(normals, 5, 1024, _occ_for(h), ids, 11, lighting, 0.003 * level,
                              occluded_bound=bound)
    # agreeing rounds stop once nothing large enough can hide between the rays: at
    # once where the bound says nothing can occlude, else once mu / N meets the target
    assert (res.rays[:40] == 32).all() and (res.miss[:40] == 0).all()
    mu = np.abs(unshadowed_transfer(normals, 5) @ lighting / np.pi).max(axis=1)
    need = np.array([next(n for n in (32, 256, 1024) if m / n <= 0.003 * level or n == 1024)
                     for m in mu])
    assert np.array_equal(res.rays[40:120], need[40:120])
    assert np.array_equal(res.transfer[:80], unshadowed_transfer(normals[:80], 5))
    assert np.all(res.transfer[80:120] == 0.0)
    edge = res.rays[120:]
    assert edge.mean() > 4 * 32 and edge.max() == 1024
    # the error it reaches, against the closed form, is of the size of the target it
    # aimed at (pooled calibrated estimate), and far below the fixed first round's
    relit = res.transfer @ lighting / np.pi
    relit_ref = ref @ lighting / np.pi
    err = np.sqrt(np.mean((relit - relit_ref)[120:] ** 2)) / level
    first = A.adaptive_transfer(normals, 5, 32, _occ_for(h), ids, 11, lighting, 0.0)
    err_first = np.sqrt(np.mean((first.transfer @ lighting / np.pi - relit_ref)[120:] ** 2)) / level
    print(f"edge vertices: error {err:.2e} at {edge.mean():.0f} rays, {err_first:.2e} at 32")
    assert err < 0.01 and err < err_first / 4
    est = np.sqrt(np.mean(res.noise[120:] ** 2)) / level
    assert est / 3 < err < est * 3


def test_ray_rounds():
    assert A.ray_rounds(256) == [32, 224]
    assert A.ray_rounds(1024) == [32, 224, 768]
    assert A.ray_rounds(1024, 16) == [16, 48, 192, 768]
    assert A.ray_rounds(64) == [32, 32] and A.ray_rounds(65) == [32, 33]
    assert A.ray_rounds(20) == [20] and A.ray_rounds(256, adaptive=False) == [256]
    for rays in range(33, 3000, 37):
        r = A.ray_rounds(rays)
        assert sum(r) == rays and all(x > 0 for x in r) and r[-1] == max(r)


# --- core: Auto order ---------------------------------------------------------------------

def test_choose_order_constant_world_is_band_zero():
    normals = S.normalize_normals(np.random.default_rng(0).normal(size=(500, 3)))[0]

    def constant(order):
        c = np.zeros((order * order, 3))
        c[0] = [1.0, 2.0, 0.5]
        return c
    order, info = A.choose_order(normals, constant, 0.01)
    assert order == 1 and info["candidates"][0]["truncation"] == 0.0
    assert "band 0" in info["reason"]


def test_choose_order_is_the_smallest_meeting_the_tolerance():
    rng = np.random.default_rng(1)
    normals = S.normalize_normals(rng.normal(size=(800, 3)))[0]
    high = rng.normal(size=(32 * 32, 3))
    band = np.repeat(np.arange(32), 2 * np.arange(32) + 1)
    high /= (1.0 + band[:, None]) ** 1.2
    high[0] += 3.0
    lighting_for = lambda order: high[:order * order]                                  # noqa: E731
    order, info = A.choose_order(normals, lighting_for, 0.02, noise=0.005)
    rows = {r["order"]: r for r in info["candidates"]}
    assert rows[order]["total"] <= 0.02
    assert all(rows[L]["total"] > 0.02 for L in rows if L < order)
    assert order > 1 and f"order {order}" in info["reason"]
    # the truncation it estimated is the real one (closed form: unshadowed relits)
    cut = unshadowed_transfer(normals, order) @ high[:order ** 2] / np.pi
    L2 = max(2 * order, order + 4)
    full = unshadowed_transfer(normals, L2) @ high[:L2 ** 2] / np.pi
    real = np.sqrt(np.mean((full - cut) ** 2)) / np.sqrt(np.mean(cut ** 2))
    assert abs(rows[order]["truncation"] - real) < 0.1 * real + 1e-4
    order2, info2 = A.choose_order(normals, lighting_for, 0.001, noise=0.005)
    assert "no order" in info2["reason"] and "noise target" in info2["reason"]


# --- the bake pipeline (Blender) ------------------------------------------------------------

bpy = pytest.importorskip("bpy")
from blender_helpers import module, constant_world, delete_first_vertex, relit_colors, select_only, uv_sphere  # noqa: E402


@pytest.fixture
def mods(ext):
    out = {name: module(ext, name)
           for name in ("job", "settings", "shadowed", "relight_job", "demo_scene", "storage", "cache")}
    out["PRTError"] = module(ext, "core.errors").PRTError
    return out


@pytest.fixture(autouse=True)
def _fresh(ext):
    bpy.ops.wm.read_homefile(use_empty=True)
    yield
    bpy.ops.wm.read_homefile(use_empty=True)


def transfer_of(mods, obj):
    t, _ = mods["storage"].read_transfer(obj.data)
    return np.array(t)


def bake(mods, objects, **kw):
    s = mods["settings"].BakeSettings(**{"order": 3, "rays": 64, "suns": "OFF", **kw}) \
        if "suns" in mods["settings"].BakeSettings.__dataclass_fields__ else \
        mods["settings"].BakeSettings(**{"order": 3, "rays": 64, **kw})
    return mods["job"].BakeJob(bpy.context, objects, s).run()


def hdri_world(mods):
    d = mods["demo_scene"]
    d.make_world(bpy.context.scene, d.bundled_hdri("forest"), rotation=(0.0, 0.0, 0.6))


def test_lone_convex_object_casts_no_rays(mods):
    hdri_world(mods)
    ball = uv_sphere("Ball", segments=16, rings=8)
    select_only(bpy.context, [ball])
    rep = bake(mods, [ball], mode='SHADOWED', order=4, rays=64)["objects"][0]
    assert rep["rays_cast"] == 0 and rep["rays_skipped"] == rep["vertices"] * 64
    assert rep["leave_out"]["vertices_analytic"] == rep["vertices"]
    shadowed = transfer_of(mods, ball)
    bake(mods, [ball], mode='UNSHADOWED', order=4)
    assert np.array_equal(shadowed, transfer_of(mods, ball))


def test_bound_test_is_exact_where_it_leaves_rays_out(mods):
    hdri_world(mods)
    ball = uv_sphere("Ball", segments=16, rings=8, location=(0, 0, 1.2))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=12, y_subdivisions=12, size=4.0)
    ground = bpy.context.object
    objs = [ball, ground]
    rep = bake(mods, objs, rays=64, noise_target=0.0)
    out = {o["name"]: o for o in rep["objects"]}
    analytic = out["Ball"]["leave_out"]["vertices_analytic"]
    assert 0 < analytic < out["Ball"]["vertices"]          # the upper half sees nothing
    assert out[ground.name]["leave_out"]["vertices_analytic"] == 0   # the ball is above every one
    assert out["Ball"]["rays_cast"] == (out["Ball"]["vertices"] - analytic) * 64
    # The ground's rays that pass beside the ball meet no object's box: not cast.
    culled = out[ground.name]["leave_out"]["rays_culled"]
    assert 0.2 * out[ground.name]["rays_cast"] < culled < out[ground.name]["rays_cast"]
    with_leave_out = {o.name: transfer_of(mods, o) for o in objs}
    rep = bake(mods, objs, rays=64, noise_target=0.0, leave_out=False, skip_unchanged=False)
    assert all(o["leave_out"]["rays_culled"] == 0 for o in rep["objects"])
    for o in objs:        # the rays it left out would not have been blocked: bit-identical
        assert np.array_equal(with_leave_out[o.name], transfer_of(mods, o))


def test_culling_with_more_objects_than_boxes_is_exact(mods):
    """24 cubes over a ground: more objects than core.culling.MAX_BOXES, so the
    boxes are merged into groups; the bake is still bit-identical to casting every
    ray, and the ground's rays between the groups are culled."""
    hdri_world(mods)
    rng = np.random.default_rng(4)
    cubes = []
    for i in range(24):
        x, y = rng.uniform(-3.0, 3.0, 2)
        bpy.ops.mesh.primitive_cube_add(size=0.3, location=(x, y, rng.uniform(0.3, 1.5)))
        cubes.append(bpy.context.object)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=16, y_subdivisions=16, size=8.0)
    ground = bpy.context.object
    objs = cubes[:2] + [ground]
    rep = bake(mods, objs, rays=48, noise_target=0.0)
    g = {o["name"]: o for o in rep["objects"]}[ground.name]
    assert 0.2 * g["rays_cast"] < g["leave_out"]["rays_culled"] < g["rays_cast"]
    with_cull = {o.name: transfer_of(mods, o) for o in objs}
    bake(mods, objs, rays=48, noise_target=0.0, leave_out=False, skip_unchanged=False)
    for o in objs:
        assert np.array_equal(with_cull[o.name], transfer_of(mods, o))
    assert not np.array_equal(with_cull[ground.name][:, 0], with_cull[ground.name][0, 0])  # shadows


def test_adaptive_rays_on_a_mesh(mods):
    hdri_world(mods)
    ball = uv_sphere("Ball", segments=16, rings=8, location=(0, 0, 1.05))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=16, y_subdivisions=16, size=6.0)
    ground = bpy.context.object
    rep = bake(mods, [ball, ground], rays=512, noise_target=0.004)
    g = [o for o in rep["objects"] if o["name"] == ground.name][0]
    hist = {int(k): v for k, v in g["leave_out"]["rays_per_vertex"].items()}
    assert sum(hist.values()) == g["vertices"] and sum(k * v for k, v in hist.items()) == g["rays_cast"]
    assert g["rays_cast"] + g["rays_skipped"] == g["vertices"] * 512
    assert hist.get(512, 0) > 0 and hist.get(32, 0) > 0   # both stop early and go the distance
    # the ground under the ball (shadow edges) gets more rays than the far ground
    job_rays = _ground_rays(mods, ball, ground)
    co = np.array([v.co[:] for v in ground.data.vertices])
    r = np.hypot(co[:, 0], co[:, 1])
    assert job_rays[r < 1.5].mean() > 1.5 * job_rays[r > 2.5].mean()


def _ground_rays(mods, ball, ground):
    S = mods["settings"]
    kw = {"suns": "OFF"} if "suns" in S.BakeSettings.__dataclass_fields__ else {}
    job = mods["job"].BakeJob(bpy.context, [ground], S.BakeSettings(order=3, rays=512, noise_target=0.004,
                                                           skip_unchanged=False, **kw), share=(0, 1))
    for _ in job.steps():
        pass
    return job.results[ground.name].share.rays


def test_constant_world_auto_order_bakes_band_zero(mods):
    constant_world(bpy.context.scene, (0.5, 1.0, 2.0))
    ball = uv_sphere("Ball", segments=12, rings=6, location=(0, 0, 1.2))
    bpy.ops.mesh.primitive_plane_add(size=4.0)
    rep = bake(mods, [ball], order='AUTO', rays=32)
    o = rep["objects"][0]
    assert o["order"] == 1 and o["order_requested"] == "AUTO"
    assert "band 0" in o["order_choice"]["reason"]
    assert transfer_of(mods, ball).shape[1] == 1
    meta = json.loads(ball.data["_prt_lighting"])
    assert meta["order"] == 1 and meta["order_requested"] == "AUTO"


def test_auto_order_on_an_hdri(mods):
    hdri_world(mods)
    ball = uv_sphere("Ball", segments=16, rings=8)
    rep = bake(mods, [ball], order='AUTO', tolerance=0.02, mode='UNSHADOWED')
    o = rep["objects"][0]
    rows = {r["order"]: r for r in o["order_choice"]["candidates"]}
    assert o["order"] > 1 and rows[o["order"]]["total"] <= 0.02
    assert all(rows[L]["total"] > 0.02 for L in rows if L < o["order"])
    assert transfer_of(mods, ball).shape[1] == o["order"] ** 2
    # the bake's own estimate of the truncation agrees with the choice (same definition)
    assert abs(o["error_estimate"]["truncation"] - rows[o["order"]]["truncation"]) \
        < 0.3 * rows[o["order"]]["truncation"] + 1e-3


def test_unchanged_bake_is_skipped_and_changes_are_not(mods):
    hdri_world(mods)
    ball = uv_sphere("Ball", segments=12, rings=6, location=(0, 0, 1.2))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=8, y_subdivisions=8, size=4.0)
    ground = bpy.context.object
    first = bake(mods, [ball], rays=48, noise_target=0.005)["objects"][0]
    assert not first.get("skipped") and first["rays_cast"] > 0
    t0 = transfer_of(mods, ball)
    again = bake(mods, [ball], rays=48, noise_target=0.005)["objects"][0]
    assert again["skipped"] and again["rays_cast"] == 0 and "unchanged" in again["skip_reason"]
    assert again["rays_skipped"] == again["vertices"] * 48
    assert np.array_equal(t0, transfer_of(mods, ball))
    # every input of the fingerprint makes it bake again
    for change in ("rays", "occluder", "placement", "world"):
        kw = {"rays": 48, "noise_target": 0.005}    # adaptive: the lighting plays a part
        if change == "rays":
            kw["rays"] = 40
        elif change == "occluder":
            ground.location.z -= 0.1
        elif change == "placement":
            ball.location.x += 0.05
        else:
            bpy.context.scene.world.node_tree.nodes["Mapping"].inputs["Rotation"].default_value[2] += 0.3
        bpy.context.view_layer.update()
        rep = bake(mods, [ball], **kw)["objects"][0]
        assert not rep.get("skipped"), change
        rep2 = bake(mods, [ball], **kw)["objects"][0]
        assert rep2.get("skipped"), change
    # without the adaptive target the lighting plays no part: a turned world only relights
    bake(mods, [ball], rays=48, noise_target=0.0)
    bpy.context.scene.world.node_tree.nodes["Mapping"].inputs["Rotation"].default_value[2] += 0.3
    rep = bake(mods, [ball], rays=48, noise_target=0.0)["objects"][0]
    assert rep["skipped"]
    assert bake(mods, [ball], rays=48, noise_target=0.0, skip_unchanged=False)["objects"][0]["rays_cast"] > 0


def test_relight_keeps_the_transfer_in_memory(mods):
    R = mods["relight_job"]
    hdri_world(mods)
    ball = uv_sphere("Ball", segments=12, rings=6)
    bake(mods, [ball], mode='UNSHADOWED', order=3)
    scene = bpy.context.scene
    assert R.relight_objects(scene, [ball])["cache_hits"]["transfer"] == 1      # kept at commit
    mods["cache"].clear_all()
    assert R.relight_objects(scene, [ball])["cache_hits"]["transfer"] == 0
    assert R.relight_objects(scene, [ball])["cache_hits"]["transfer"] == 1
    before = relit_colors(ball.data)
    # a new bake replaces the cached transfer (new bake id): the relight follows it
    bake(mods, [ball], mode='UNSHADOWED', order=4)
    scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 2.0
    R.relight_objects(scene, [ball])
    t, meta = mods["storage"].read_transfer(ball.data)
    assert t.shape[1] == 16
    np.testing.assert_allclose(relit_colors(ball.data).mean(), 2 * before.mean(), rtol=0.02)
    # a topology edit is refused, cache or not
    delete_first_vertex(ball)
    with pytest.raises(mods["PRTError"], match="topology|re-bake|changed"):
        R.relight_objects(scene, [ball])


def test_operator_auto_order_and_noise_target(mods):
    constant_world(bpy.context.scene, (0.3, 0.6, 0.9))
    ball = uv_sphere("Ball", segments=12, rings=6, location=(0, 0, 1.2))
    bpy.ops.mesh.primitive_plane_add(size=4.0)
    select_only(bpy.context, [ball])
    bpy.ops.prt.bake(mode='SHADOWED', auto_order=True, tolerance=0.02, noise_target=0.01, rays=64)
    meta = json.loads(ball.data["_prt_lighting"])
    assert (meta["order"], meta["order_requested"]) == (1, "AUTO")
    assert meta["noise_target"] == pytest.approx(0.01)
    assert meta["last_bake"]["rays_cast"] < meta["last_bake"]["vertices"] * 64


def test_steps_stay_short_at_any_ray_count(mods):
    """The modal bake yields between steps; a step casts at most about STEP_RAYS rays."""
    S = mods["settings"]
    hdri_world(mods)
    ball = uv_sphere("Ball", segments=16, rings=8, location=(0, 0, 1.1))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=8, y_subdivisions=8, size=4.0)
    kw = {"suns": "OFF"} if "suns" in S.BakeSettings.__dataclass_fields__ else {}
    job = mods["job"].BakeJob(bpy.context, [ball], S.BakeSettings(order=2, rays=8192, skip_unchanged=False, **kw))
    steps = sum(1 for _ in job.steps())
    rep = job.results["Ball"].report
    per_step = mods["shadowed"].STEP_RAYS // 8192                       # 8 vertices
    assert rep["rays_cast"] > 0
    assert steps >= rep["vertices"] / per_step           # one yield per 8 vertices at least
