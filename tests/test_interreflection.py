"""Interreflected transfer (core.interreflection, the INTERREFLECTED bake).

* The sparse gather against a dense reference, bounces kept separate,
  channels, relight layout (pure numpy).
* The hit-recording ray caster against the boolean one (same rays blocked) and
  its hit points on the reported triangles.
* Energy, in closed form: a spherical cavity (a sphere of radius r with the cap
  above z = r/2 cut away, normals inward) under a uniform world L.  Inside a
  sphere the cosine-weighted view factor from any point of the surface to a
  patch of it is area / (4 pi r^2), so every point sees the opening with
  f = h / (2 r) = 1/4 and the cavity with 1 - f.  With albedo a: direct
  a L f, bounce k a L f (a (1 - f))^k, all bounces a L f / (1 - a (1 - f));
  for a = 1 that is L (a white cavity in a white furnace vanishes).
* Against Cycles DIFFUSE bakes with DIRECT + INDIRECT + COLOR at the same
  bounce count, on a white sphere next to a bright red wall.
"""
import importlib
import json
import time

import numpy as np
import pytest

from core import interreflection as ir
from core import relight as core_relight


# --------------------------------------------------------------------------
# core

def _random_gather(rng, V=12, M=80, R=8):
    rec = rng.integers(0, V, M)
    cor = rng.integers(0, V, (M, 3))
    bar = rng.dirichlet([1.0, 1.0, 1.0], M)
    alb = rng.uniform(0.1, 0.9, (M, 3))
    rays = rng.integers(R, 2 * R, V)
    return rec, cor, bar, alb, rays, V


def _dense_reference(rec, cor, bar, alb, rays, V):
    W = np.zeros((3, V, V))
    for m in range(len(rec)):
        for j in range(3):
            W[:, rec[m], cor[m, j]] += bar[m, j] * alb[m] / rays[rec[m]]
    return W


def test_gather_matches_a_dense_reference():
    rng = np.random.default_rng(0)
    args = _random_gather(rng)
    g = ir.build_gather(*args)
    W = _dense_reference(*args)
    np.testing.assert_allclose(g.dense(), W, rtol=1e-13, atol=1e-15)
    assert g.nnz <= 3 * len(args[0]) and np.all(np.diff(g.receivers) >= 0)
    T0 = rng.normal(size=(args[-1], 9))
    b1 = ir.gather(g, T0)
    np.testing.assert_allclose(b1, np.einsum("cij,jn->inc", W, T0), rtol=1e-12, atol=1e-14)
    T = rng.normal(size=(args[-1], 9, 3))
    np.testing.assert_allclose(ir.gather(g, T), np.einsum("cij,jnc->inc", W, T), rtol=1e-12, atol=1e-14)


def test_bounces_are_kept_separate():
    """T^b uses T^(b-1) only: the list is W T0, W^2 T0, ...; the total counts each path once."""
    rng = np.random.default_rng(1)
    args = _random_gather(rng)
    g = ir.build_gather(*args)
    W = _dense_reference(*args)
    T0 = rng.normal(size=(args[-1], 4))
    bounces = ir.interreflect(T0, g, 3)
    Wk = np.repeat(np.eye(args[-1])[None], 3, axis=0)
    for b in bounces:
        Wk = np.einsum("cij,cjk->cik", W, Wk)
        np.testing.assert_allclose(b, np.einsum("cij,jn->inc", Wk, T0), rtol=1e-11, atol=1e-13)
    assert ir.interreflect(T0, g, 0) == []
    with pytest.raises(ValueError):
        ir.interreflect(T0, g, ir.MAX_BOUNCES + 1)


def test_energy_of_a_closed_uniform_gather_is_geometric():
    """Every ray of every vertex hits a surface of albedo a: each bounce multiplies a
    constant transfer by a exactly, the sum is the geometric series."""
    rng = np.random.default_rng(2)
    V, R, a = 30, 16, np.array([0.7, 0.5, 0.2])
    rec = np.repeat(np.arange(V), R)
    cor = rng.integers(0, V, (V * R, 3))
    bar = rng.dirichlet([1.0, 1.0, 1.0], V * R)
    g = ir.build_gather(rec, cor, bar, np.broadcast_to(a, (V * R, 3)), R, V)
    T0 = np.tile(rng.normal(size=(1, 9)), (V, 1))
    bounces = ir.interreflect(T0, g, 6)
    for k, b in enumerate(bounces, start=1):
        np.testing.assert_allclose(b, T0[:, :, None] * a ** k, rtol=1e-12)
    total = T0[:, :, None] + sum(bounces)
    np.testing.assert_allclose(total, T0[:, :, None] * (1 - a ** 7) / (1 - a), rtol=1e-12)


def test_grey_albedo_and_zero_albedo():
    rng = np.random.default_rng(3)
    rec, cor, bar, alb, rays, V = _random_gather(rng)
    grey = np.repeat(alb[:, :1], 3, axis=1)
    g = ir.build_gather(rec, cor, bar, grey, rays, V)
    assert g.grey
    T0 = rng.normal(size=(V, 9))
    b = ir.gather(g, T0)
    np.testing.assert_array_equal(b[..., 0], b[..., 2])
    packed, channels = ir.pack_channels(T0[:, :, None] + b)
    assert channels == 1 and packed.shape == (V, 9)
    g0 = ir.build_gather(rec, cor, bar, np.zeros_like(alb), rays, V)
    assert g0.nnz == 0 and not ir.gather(g0, T0).any()


def test_pack_and_relight_layout():
    rng = np.random.default_rng(4)
    V, n = 7, 16
    T = rng.normal(size=(V, n, 3))
    L = rng.normal(size=(25, 3))
    alb = rng.uniform(0, 1, (V, 3))
    packed, channels = ir.pack_channels(T)
    assert channels == 3 and packed.shape == (V, 3 * n)
    np.testing.assert_array_equal(ir.unpack_channels(packed, 3), T)
    got = ir.relight(packed, L, alb, channels=3)
    want = np.stack([core_relight.relight(T[:, :, c], L, alb)[:, c] for c in range(3)], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    got32 = ir.relight(packed.astype(np.float32), L, np.array([0.2, 0.5, 1.0]), channels=3)
    want32 = np.stack([core_relight.relight(T[:, :, c], L, np.array([0.2, 0.5, 1.0]))[:, c]
                       for c in range(3)], axis=1)
    np.testing.assert_allclose(got32, want32, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(ir.relight(T[:, :, 0], L, alb, channels=1),
                                  core_relight.relight(T[:, :, 0], L, alb))


def test_barycentric():
    rng = np.random.default_rng(5)
    a, b, c = (rng.normal(size=(50, 3)) for _ in range(3))
    w = rng.dirichlet([1.0, 1.0, 1.0], 50)
    p = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c
    np.testing.assert_allclose(ir.barycentric(p, a, b, c), w, atol=1e-9)
    deg = ir.barycentric(a[:1], a[:1], a[:1], a[:1])
    np.testing.assert_allclose(deg, [[1 / 3, 1 / 3, 1 / 3]])


def test_build_gather_rejects_bad_input():
    with pytest.raises(ValueError):
        ir.build_gather([0], [[0, 1, 5]], [[1, 0, 0]], [[1, 1, 1]], 4, 3)
    with pytest.raises(ValueError):
        ir.build_gather([0], [[0, 1, 2]], [[np.nan, 0, 0]], [[1, 1, 1]], 4, 3)
    with pytest.raises(ValueError):
        ir.build_gather([0], [[0, 1, 2]], [[1, 0, 0]], [[1, 1, 1]], 0, 3)


# --------------------------------------------------------------------------
# Blender

@pytest.fixture(scope="module")
def mods(ext):
    def m(name):
        return importlib.import_module(f"{ext.__name__}.{name}")
    return {k: m(v) for k, v in {
        "geometry": "blender.geometry", "sampling": "core.sampling",
        "refs": "evaluation.references", "materials": "blender.materials",
        "storage": "blender.storage", "error": "core.error"}.items()}


@pytest.fixture
def bpy_mod(ext):
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy


def _material(bpy, name, color):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED')
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Specular IOR Level"].default_value = 0.0      # diffuse albedo = Base Color
    return mat


def test_hit_callback_blocks_the_same_rays_and_hits_on_the_triangle(bpy_mod, mods):
    bpy = bpy_mod
    bpy.ops.mesh.primitive_monkey_add(size=1.0, location=(0, 0, 0.55))
    suz = bpy.context.object
    bpy.ops.object.shade_smooth()
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=10, y_subdivisions=10, size=4.0)
    geometry, sampling = mods["geometry"], mods["sampling"]
    geo = geometry.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
    tgt = geo.target(suz)
    ids = np.arange(0, tgt.vertex_count, 3)
    dirs = sampling.cosine_hemisphere(64, tgt.normals[ids], sampling.vertex_seeds(0, ids))
    dirs[0, 5] = np.nan                                    # a skipped ray is not cast
    blocked = tgt.occlusion(ids)(dirs)
    tri, loc = tgt.hits(ids)(dirs)
    np.testing.assert_array_equal(tri != geometry.SENTINEL, blocked)
    assert 0.1 < blocked.mean() < 0.9 and tri[0, 5] == geometry.SENTINEL
    # Every hit point lies on its triangle (as far as float32 BVH storage allows).
    k, r = np.nonzero(tri != geometry.SENTINEL)
    verts = []
    for o in bpy.context.scene.objects:
        t2 = geo.target(o)
        a, b = t2.triangle_range
        m = (tri[k, r] >= a) & (tri[k, r] < b)
        if m.any():
            corners, bary, _ = t2.surface_points(tri[k, r][m], loc[k, r][m])
            p = np.einsum("mj,mjc->mc", bary, t2.positions[corners])
            verts.append(np.abs(p - loc[k, r][m]).max())
            assert bary.min() >= 0 and np.allclose(bary.sum(axis=1), 1)
    assert max(verts) < 1e-5
    # ... and along its ray from the lifted origin.
    o = tgt.ray_origins(ids)[k]
    d = loc[k, r] - o
    cos = (d * dirs[k, r]).sum(axis=1) / np.linalg.norm(d, axis=1)
    assert cos.min() > 1 - 1e-9
    # The ground's rays that pass beside Suzanne meet no box: not cast, same answer.
    ground = geo.target(bpy.context.object)
    gids = np.arange(ground.vertex_count)
    gdirs = sampling.cosine_hemisphere(64, ground.normals, sampling.vertex_seeds(1, gids))
    culled = ground.hits(gids, cull=True)(gdirs)
    assert ground.culled_count > 0.3 * gdirs.shape[0] * gdirs.shape[1]
    cast_all = ground.hits(gids, cull=False)(gdirs)
    for a, b in zip(culled, cast_all):
        np.testing.assert_array_equal(a, b)
    assert (cast_all[0] != geometry.SENTINEL).any()


def _cavity(bpy, albedo=None, segments=48, rings=24):
    import bmesh
    bpy.ops.mesh.primitive_uv_sphere_add(segments=segments, ring_count=rings, radius=1.0)
    obj = bpy.context.object
    obj.name = "Cavity"
    bpy.ops.object.shade_smooth()
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bmesh.ops.delete(bm, geom=[v for v in bm.verts if v.co.z > 0.5 + 1e-6], context='VERTS')
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bm.to_mesh(obj.data)
    bm.free()
    if albedo is not None:
        obj.data.materials.append(_material(bpy, "CavityMat", (albedo,) * 3))
    return obj


def _constant_world(bpy, scene, rgb=(1.0, 1.0, 1.0)):
    from blender_helpers import constant_world
    constant_world(scene, rgb)


def _bake(bpy, objs, **kw):
    from blender_helpers import relit_colors, select_only
    select_only(bpy.context, objs)
    bpy.ops.prt.bake(**kw)
    return {o.name: relit_colors(o.data) for o in objs}


def test_cavity_bounces_follow_the_geometric_series(bpy_mod, mods):
    bpy = bpy_mod
    _constant_world(bpy, bpy.context.scene)
    a = 0.8
    cav = _cavity(bpy, albedo=a)
    alb, _ = mods["materials"].vertex_albedo(cav, cav.data)
    np.testing.assert_allclose(alb, a, rtol=1e-6)          # Specular IOR Level 0: Base Color
    z = np.array([v.co.z for v in cav.data.vertices])
    assert z.max() == pytest.approx(0.5, abs=1e-6)          # rings every 7.5 degrees: rim at z = r/2
    inner = z < 0.45                                        # not the rim ring (tilted normals)
    f = 0.25
    res = _bake(bpy, [cav], mode='INTERREFLECTED', order=3, rays=128, bounces=4)["Cavity"][inner]
    meta = json.loads(cav.data["_prt_lighting"])
    assert meta["mode"] == 'INTERREFLECTED' and meta["bounces"] == 4 and meta["channels"] == 1
    inter = meta["last_bake"]["interreflection"]
    print(f"\ncavity: {cav.data.vertices.__len__()} vertices, gather {inter['seconds_gather']:.2f} s, "
          f"per bounce {np.mean(inter['seconds_per_bounce']):.3f} s")
    levels = []
    for b in range(5):
        r = _bake(bpy, [cav], mode='INTERREFLECTED', order=3, rays=128, bounces=b)["Cavity"][inner]
        levels.append(r.mean())
    np.testing.assert_allclose(res.mean(), levels[4], rtol=1e-6)
    direct = levels[0]
    # Direct: a L f.  About +1.8% measured: rays grazing a vertex's own (concave)
    # faces are cast on past them and some leave the polygonal sphere.
    assert direct == pytest.approx(a * f, rel=0.03)
    for k in range(1, 5):
        bounce = levels[k] - levels[k - 1]
        assert bounce == pytest.approx(direct * (a * (1 - f)) ** k, rel=0.03), k
        # each bounce is a (1 - f) times the one before
        ratio = bounce / (levels[k - 1] - (levels[k - 2] if k > 1 else 0.0))
        assert ratio == pytest.approx(a * (1 - f), rel=0.015), k
    # Per vertex, the bounces are as uniform as the direct light (closed form: constant).
    assert res.std() / res.mean() < 0.05
    expected_total = a * f * (1 - (a * (1 - f)) ** 5) / (1 - a * (1 - f))
    assert levels[4] == pytest.approx(expected_total, rel=0.03)


def test_white_furnace_cavity_conserves_energy(bpy_mod, mods):
    """Albedo 1 (no material: white): with N bounces the cavity shows
    L (1 - (1 - f)^(N + 1)), which tends to L whatever the mesh's own f."""
    bpy = bpy_mod
    _constant_world(bpy, bpy.context.scene, (0.5, 0.5, 0.5))
    cav = _cavity(bpy, albedo=None, segments=36, rings=18)      # rings every 10 degrees: rim at z = 0.5
    z = np.array([v.co.z for v in cav.data.vertices])
    assert z.max() == pytest.approx(0.5, abs=1e-6)
    inner = z < 0.49
    r = _bake(bpy, [cav], mode='INTERREFLECTED', order=1, rays=96, bounces=40)["Cavity"][inner]
    # 0.75^41 = 7e-6: all the energy that enters leaves again, on average exactly;
    # per vertex up to the direct estimator's noise (at 96 rays).
    assert r.mean() == pytest.approx(0.5, rel=0.01)
    np.testing.assert_allclose(r, 0.5, rtol=0.1)
    direct = _bake(bpy, [cav], mode='SHADOWED', order=1, rays=96)["Cavity"][inner]
    assert direct.mean() == pytest.approx(0.5 * 0.25, rel=0.04)


def _wall_scene(bpy):
    from blender_helpers import uv_sphere
    sphere = uv_sphere(segments=24, rings=12, radius=0.5)
    sphere.data.materials.append(_material(bpy, "White", (0.8, 0.8, 0.8)))
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=12, y_subdivisions=12, size=2.5,
                                    location=(-0.75, 0.0, 0.0), rotation=(0.0, np.pi / 2, 0.0))
    wall = bpy.context.object
    wall.name = "Wall"
    wall.data.materials.append(_material(bpy, "Red", (0.95, 0.1, 0.05)))
    bpy.context.view_layer.update()
    n = np.array(wall.matrix_world.to_3x3() @ wall.data.polygons[0].normal)
    assert n[0] > 0.99                                     # it faces the sphere
    return sphere, wall


@pytest.mark.slow
@pytest.mark.parametrize("bounces", [1, 2])
def test_closer_to_cycles_than_shadowed(bpy_mod, mods, bounces):
    """A white sphere beside a bright red wall under a uniform world: the
    interreflected bake is closer to Cycles' DIFFUSE DIRECT + INDIRECT + COLOR
    (max/diffuse bounces = ours) than the shadowed one, and the red bleed is there."""
    bpy = bpy_mod
    scene = bpy.context.scene
    _constant_world(bpy, scene)
    sphere, wall = _wall_scene(bpy)
    objs = [sphere, wall]
    shadowed = _bake(bpy, objs, mode='SHADOWED', order=3, rays=128)
    t0 = time.perf_counter()
    inter = _bake(bpy, objs, mode='INTERREFLECTED', order=3, rays=128, bounces=bounces)
    seconds = time.perf_counter() - t0
    info = json.loads(sphere.data["_prt_lighting"])["last_bake"]["interreflection"]
    c = scene.cycles
    c.max_bounces = c.diffuse_bounces = bounces
    c.glossy_bounces = c.transmission_bounces = c.volume_bounces = c.transparent_max_bounces = 0
    cycles = mods["refs"].cycles_bake(scene, objs, samples=256, with_color=True, indirect=True)
    rel = mods["error"].rel_rmse
    e_inter = {o.name: rel(inter[o.name], cycles[o.name]) for o in objs}
    e_shad = {o.name: rel(shadowed[o.name], cycles[o.name]) for o in objs}
    print(f"\nbounces {bounces}: bake {seconds:.2f} s (gather {info['seconds_gather']:.2f} s, "
          f"per bounce {np.mean(info['seconds_per_bounce']):.3f} s); rel_rmse vs Cycles "
          f"interreflected {e_inter}, shadowed {e_shad}")
    for o in objs:
        assert e_inter[o.name] < 0.5 * e_shad[o.name], o.name
        assert e_inter[o.name] < 0.05, o.name
    # The red bleed on the sphere's side that faces the wall, as Cycles has it.
    facing = np.array([v.co.x for v in sphere.data.vertices]) < -0.3
    bleed_c = (cycles["Sphere"] - shadowed["Sphere"])[facing].mean(axis=0)
    bleed_p = (inter["Sphere"] - shadowed["Sphere"])[facing].mean(axis=0)
    assert bleed_c[0] > 3 * bleed_c[2] and bleed_p[0] > 3 * bleed_p[2]
    np.testing.assert_allclose(bleed_p, bleed_c, rtol=0.15, atol=0.01)


def test_interreflected_storage_relight_and_validation(bpy_mod, mods):
    bpy = bpy_mod
    _constant_world(bpy, bpy.context.scene, (0.4, 0.6, 1.0))
    sphere, wall = _wall_scene(bpy)
    baked = _bake(bpy, [sphere, wall], mode='INTERREFLECTED', order=3, rays=32, bounces=2)
    meta = json.loads(sphere.data["_prt_lighting"])
    assert meta["channels"] == 3 and meta["num_coeffs"] == 27
    t, _ = mods["storage"].read_transfer(sphere.data)
    assert t.shape == (len(sphere.data.vertices), 27)
    from blender_helpers import relit_colors, snapshot
    bpy.ops.prt.relight()
    for o in (sphere, wall):
        np.testing.assert_allclose(relit_colors(o.data), baked[o.name], rtol=1e-5, atol=1e-6)
    before = snapshot(sphere.data)
    for kwargs in ({"bounces": 65}, {"rays": 0}):
        with pytest.raises(RuntimeError):
            bpy.ops.prt.bake(mode='INTERREFLECTED', order=3, **{"rays": 32, "bounces": 1, **kwargs})
    assert snapshot(sphere.data) == before
