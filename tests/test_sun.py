"""Sun-aware PRT (core.sun, bake/suns.py): detection on synthetic and
bundled maps, and bakes against Cycles DIFFUSE bakes and the exact per-vertex
reference (evaluation/references.py).

Figures in the comments were measured on the 2-core development machine with
bpy 5.3.1 (deterministic: fixed Cycles and PRT seeds).  Scene: Suzanne (no
subdivision, 507 vertices) 0.55 over a 16x16 grid plane of size 4 (289
vertices), worlds turned 0.6 rad about Z; PRT order 5 (8 where said), 256 rays,
8 sun rays; every error is core.error.rel_rmse over both objects together.
"""
import math
import os

import numpy as np
import pytest

from blender_helpers import module, relit_colors, select_only, uv_sphere

from core import hdri as core_hdri
from core import projection, sh
from core import sun


def sky(H, W, level=0.05):
    d = projection.equirect_directions(H, W)
    return ((level + level * np.clip(d[..., 2:3], 0, None)) * np.array([0.8, 0.9, 1.0])).astype(np.float32)


def texel_direction(H, W, row, col):
    return projection.equirect_directions(H, W)[row, col]


def angle(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return 2.0 * math.asin(min(1.0, np.linalg.norm(a / np.linalg.norm(a) - b / np.linalg.norm(b)) / 2.0))


# ---------------------------------------------------------------------------
# core: detection

def test_parse_mode():
    assert sun.parse_mode("auto") == "AUTO"
    assert sun.parse_mode("OFF") == "OFF"
    assert sun.parse_mode(0) == "OFF"
    assert sun.parse_mode("3") == 3
    assert sun.parse_mode(4) == 4
    for bad in (5, -1, "x", True, 1.5, None):
        with pytest.raises(ValueError, match="AUTO, OFF or a count"):
            sun.parse_mode(bad)


def test_one_texel_sun_is_exact_in_power_direction_and_sh():
    H, W, row, col = 64, 128, 20, 77
    img = sky(H, W)
    img[row, col] = 1e6
    det = sun.detect_suns(img)
    assert len(det.suns) == 1
    s = det.suns[0]
    omega = sun.texel_solid_angles(H, W)
    fill = det.residual[row, col].astype(np.float64)
    np.testing.assert_allclose(fill, img[row, col - 3], rtol=1e-6)      # the local sky level
    np.testing.assert_allclose(s.power, (1e6 - fill) * omega[row], rtol=1e-12)
    assert angle(s.direction, texel_direction(H, W, row, col)) < 1e-12
    assert s.share > 0.999 and s.texels == 1
    assert s.spread == 0.0
    assert s.radius == pytest.approx(math.sqrt(2.0 * omega[row] / 3.0), rel=1e-12)
    # Only that texel changed.
    changed = np.argwhere(np.any(det.residual != img, axis=2))
    assert changed.tolist() == [[row, col]]
    # Energy: residual + sun = original, and in SH exactly: c(original) = c(residual) + P Y(s).
    order = 8
    c_orig = projection.project_equirect(img.astype(np.float64), order, downsample=False)
    c_res = projection.project_equirect(det.residual.astype(np.float64), order, downsample=False)
    c_sun = sh.eval_sh(np.asarray(s.direction), order)[:, None] * np.asarray(s.power)[None, :]
    np.testing.assert_allclose(c_res + c_sun, c_orig, rtol=0, atol=1e-9 * np.abs(c_orig).max())


def test_energy_is_conserved_and_residual_never_exceeds_the_map():
    rng = np.random.default_rng(3)
    H, W = 96, 192
    img = sky(H, W) * rng.uniform(0.5, 2.0, (H, W, 1)).astype(np.float32)
    for r, c, v in ((30, 40, 5e4), (31, 41, 2e4), (60, 150, 3e3), (10, 100, 800)):
        img[r, c] = v * np.array([1.0, 0.7, 0.3])
    det = sun.detect_suns(img, 4)
    omega = sun.texel_solid_angles(H, W)
    total = np.einsum("hwc,h->c", img.astype(np.float64), omega)
    res = np.einsum("hwc,h->c", det.residual.astype(np.float64), omega)
    moved = np.sum([s.power for s in det.suns], axis=0)
    np.testing.assert_allclose(res + moved, total, rtol=1e-12)
    assert np.all(det.residual <= img) and np.all(det.residual >= 0)
    assert len(det.suns) == 3                         # the 2x1 pair is one cluster
    assert [s.texels for s in det.suns] == [2, 1, 1]
    shares = [s.share for s in det.suns]
    assert shares == sorted(shares, reverse=True)


def test_cluster_across_the_seam_is_one_sun():
    H, W = 256, 512
    img = sky(H, W, level=0.0) + 0.1
    cols = (W - 2, W - 1, 0, 1)
    for c in cols:
        img[120:122, c] = 1e4
    det = sun.detect_suns(img)
    assert len(det.suns) == 1 and det.suns[0].texels == 8
    d = projection.equirect_directions(H, W)
    omega = sun.texel_solid_angles(H, W)                         # equal excess: solid-angle weights
    centroid = sum(omega[r] * d[r, c] for r in (120, 121) for c in cols)
    assert angle(det.suns[0].direction, centroid) < 1e-9
    assert det.suns[0].direction[0] < -0.99                      # u = 0 looks along -X


def test_cluster_over_the_pole_is_one_sun():
    H, W = 128, 256
    img = sky(H, W)
    img[0:2, :] = 1e4                  # a cap of 2.8 degrees around +Z, across all columns
    det = sun.detect_suns(img)
    assert len(det.suns) == 1
    s = det.suns[0]
    assert s.texels == 2 * W
    assert angle(s.direction, [0, 0, 1]) < 1e-9
    assert math.degrees(s.spread) < 3.0


def test_wide_bright_region_stays_in_the_sh_and_a_sun_in_a_glow_is_its_core():
    H, W = 128, 256
    d = projection.equirect_directions(H, W)
    img = sky(H, W)
    c = np.array([0.5, -0.5, 0.7071])
    c /= np.linalg.norm(c)
    cosang = d @ c
    # a uniform bright patch of radius 10 degrees
    patch = img.copy()
    patch[cosang > math.cos(math.radians(10))] = 50.0
    det = sun.detect_suns(patch)
    assert det.suns == []
    np.testing.assert_array_equal(det.residual, patch)
    # a sun (one texel of 1e5) inside a gaussian glow of 5 degrees peaking at 40
    theta = np.arccos(np.clip(cosang, -1, 1))
    glow = img + (40.0 * np.exp(-0.5 * (theta / math.radians(5)) ** 2))[..., None].astype(np.float32)
    r, k = np.unravel_index(np.argmax(cosang), cosang.shape)
    glow[r, k] = 1e5
    det = sun.detect_suns(glow)
    assert len(det.suns) == 1
    s = det.suns[0]
    assert math.degrees(s.spread) <= 3.0
    assert angle(s.direction, d[r, k]) < math.radians(1.0)
    omega = sun.texel_solid_angles(H, W)
    glow_power = float((np.exp(-0.5 * (theta / math.radians(5)) ** 2) * 40 * omega[:, None]).sum())
    left = float(((det.residual - img).astype(np.float64) @ sun.LUMA * omega[:, None]).sum())
    assert left > 0.5 * glow_power           # most of the glow stays in the SH


def test_modes_and_share():
    H, W = 64, 128
    img = sky(H, W)
    img[20, 10] = 1e5
    img[40, 90] = 2e4
    img[30, 60] = 500.0                # a faint compact lamp: above the candidate level, 0.5% of the power
    auto = sun.detect_suns(img, "AUTO")
    assert len(auto.suns) == 2
    assert auto.suns[0].share > auto.suns[1].share > 0.01
    faint = [c for c in auto.info["candidates"] if not c["kept"]]
    assert len(faint) == 1 and "below" in faint[0]["reason"]
    one = sun.detect_suns(img, 1)
    assert len(one.suns) == 1 and one.suns[0].direction == auto.suns[0].direction
    assert one.residual[40, 90, 0] == img[40, 90, 0]         # the second one stays in the map
    three = sun.detect_suns(img, 3)
    assert len(three.suns) == 3                               # a count ignores the share
    four = sun.detect_suns(img, 4)
    assert len(four.suns) == 3 and "4 sun(s) asked for" in four.info["note"]
    off = sun.detect_suns(img, "OFF")
    assert off.suns == [] and np.array_equal(off.residual, img)
    black = np.zeros((32, 64, 3), np.float32)
    assert sun.detect_suns(black).suns == []
    black[5, 5] = 10.0                         # median 0: the peak floor still finds it
    assert len(sun.detect_suns(black).suns) == 1
    with pytest.raises(ValueError, match="finite"):
        sun.detect_suns(np.full((8, 16, 3), np.nan, np.float32))


def test_in_world_direction_looks_the_image_up_at_the_sun():
    H, W, row, col = 64, 128, 22, 30
    img = sky(H, W)
    img[row, col] = 1e5
    s = sun.detect_suns(img).suns[0]
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    w = np.asarray(sun.in_world([s], R, strength=2.5)[0].direction)
    u, v = projection.direction_to_equirect_uv(R @ w)      # world w looks the image up at R w
    assert int(u * W) == col and int((1 - v) * H) == row
    assert sun.in_world([s], R, 2.5)[0].power == pytest.approx(tuple(2.5 * p for p in s.power))


def test_disc_directions():
    d = np.array([0.3, -0.4, 0.866])
    d /= np.linalg.norm(d)
    seeds = np.arange(5, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    one = sun.disc_directions(d, 0.1, 1, seeds)
    np.testing.assert_allclose(one, np.broadcast_to(d, (5, 1, 3)))
    r = math.radians(2.0)
    many = sun.disc_directions(d, r, 400, seeds)
    assert many.shape == (5, 400, 3)
    np.testing.assert_allclose(np.linalg.norm(many, axis=2), 1.0, atol=1e-12)
    cos = many @ d
    assert cos.min() >= math.cos(r) - 1e-12
    # uniform in solid angle: half the rays inside the cap of half the area
    half = 1.0 - 0.5 * (1.0 - math.cos(r))
    np.testing.assert_allclose((cos > half).mean(axis=1), 0.5, atol=0.01)
    assert angle(many[0].mean(axis=0), d) < r / 20
    assert not np.allclose(many[0], many[1])                 # per-vertex rotation
    np.testing.assert_array_equal(many, sun.disc_directions(d, r, 400, seeds))


def test_sun_term_closed_form():
    n = np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 0, 0.0], [1.0, 0, 0]])
    s = np.array([math.sin(math.pi / 3), 0, math.cos(math.pi / 3)])
    P = np.array([3.0, 2.0, 1.0])
    vis = np.array([[1.0], [1.0], [1.0], [0.25]])
    got = sun.sun_term(n, [s], [P], vis, albedo=np.array([0.5, 1.0, 1.0]))
    np.testing.assert_allclose(got[0], P * 0.5 / math.pi * np.array([0.5, 1, 1]))
    np.testing.assert_allclose(got[1:3], 0.0)
    np.testing.assert_allclose(got[3], P * math.sin(math.pi / 3) * 0.25 / math.pi * np.array([0.5, 1, 1]))
    np.testing.assert_allclose(sun.visibility_std(np.array([0.0, 0.5, 1.0]), 8),
                               [0.0, math.sqrt(0.25 / 8), 0.0])
    assert np.all(sun.visibility_std(np.array([0.5]), 1) == 0)


def _bundled(name):
    bpy = pytest.importorskip("bpy")
    folder = bpy.utils.system_resource('DATAFILES', path="studiolights/world")
    return np.asarray(core_hdri.read_exr(os.path.join(folder, f"{name}.exr")), dtype=np.float32)


def test_bundled_maps():
    """Measured: sunrise one sun of 55.8% (0.48 deg), sunset one of 2.3% (0.43 deg),
    forest three compact pieces of 6.4%, 1.5% and 1.4% (1.1-2.9 deg) while its
    wide sky patch (8.8 deg at 30x the median, 1655 texels) stays in the SH."""
    pytest.importorskip("OpenEXR")
    rise = sun.detect_suns(_bundled("sunrise"))
    assert len(rise.suns) == 1 and 0.5 < rise.suns[0].share < 0.65
    assert math.degrees(rise.suns[0].radius) < 1.0
    assert rise.suns[0].direction[2] > 0.0                   # above the horizon
    sunset = sun.detect_suns(_bundled("sunset"))
    assert len(sunset.suns) == 1 and 0.015 < sunset.suns[0].share < 0.04
    forest = sun.detect_suns(_bundled("forest"))
    assert all(math.degrees(s.spread) <= 3.0 for s in forest.suns)
    assert sum(s.share for s in forest.suns) < 0.15
    assert sum(s.texels for s in forest.suns) < 400


# ---------------------------------------------------------------------------
# Blender: bakes against Cycles and the exact reference

bpy = pytest.importorskip("bpy")

SPP = 64
ROTATION = (0.0, 0.0, 0.6)
_CACHE = {}


@pytest.fixture(scope="module")
def mods(ext):
    names = ("references", "demo_scene", "storage", "settings", "errors", "relight_job", "world", "geometry",
             "materials", "suns", "live")
    out = {n: module(ext, n) for n in names}
    out["rel_rmse"] = module(ext, "core.error").rel_rmse
    out["hdri"] = module(ext, "core.hdri")
    out["core_sun"] = module(ext, "core.sun")
    out["relight"] = module(ext, "core.relight")
    return out


def _synthetic_path(mods, tmp_dir):
    path = os.path.join(tmp_dir, "one_texel_sun_64x128.exr")
    if not os.path.exists(path):
        img = sky(64, 128)
        img[16, 80] = 1e6              # 44 degrees up
        mods["hdri"].write_exr(path, img)
    return path


def _scene(mods, image_path, strength=1.0):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    demo = mods["demo_scene"]
    demo.make_world(scene, image_path, rotation=ROTATION, strength=strength)
    suz, plane = demo.suzanne_over_plane(suzanne_color=(1.0, 1.0, 1.0), ground_color=(1.0, 1.0, 1.0))
    return scene, [plane, suz]


def _bake(objects, order, suns, rays=256, mode='SHADOWED'):
    select_only(bpy.context, list(objects))
    bpy.ops.prt.bake(mode=mode, order=order, rays=rays, suns=suns)
    return np.concatenate([relit_colors(o.data) for o in objects])


def _references(mods, key, scene, objects, spp=SPP, resolution=(32, 64)):
    if key not in _CACHE:
        refs = mods["references"]
        c = refs.cycles_bake(scene, objects, samples=spp)
        e = refs.exact_reference(scene, objects, resolution=resolution)
        _CACHE[key] = (np.concatenate([c[o.name] for o in objects]),
                       np.concatenate([e[o.name] for o in objects]))
    return _CACHE[key]


@pytest.mark.parametrize("name, spp", [("sunrise", 64), ("sunset", 256)])
def test_bundled_sun_beats_plain_sh(mods, name, spp):
    """Measured (512 spp, order 5): sunrise plain 16.8% / sun-aware 9.8% off
    Cycles (the exact integral 11.4%: the creases), 17.8% / 6.1% off the exact
    (64x128); sunset 5.1% / 4.8% off Cycles, 2.9% / 2.1% off the exact.
    Here with 64 spp for sunrise and 256 for sunset (its sun holds only 2.3% of
    the power, so the gain is small next to Cycles' noise at 64 spp)."""
    scene, objects = _scene(mods, mods["demo_scene"].bundled_hdri(name))
    cycles, exact = _references(mods, name, scene, objects, spp=spp)
    rel = mods["rel_rmse"]
    plain = _bake(objects, 5, 'OFF')
    aware = _bake(objects, 5, 'AUTO')
    e = {k: (rel(v, cycles), rel(v, exact)) for k, v in (("plain", plain), ("sun", aware))}
    print(f"{name} order 5 (vs Cycles {spp} spp, vs exact 32x64):", e)
    assert e["sun"][0] < e["plain"][0]
    assert e["sun"][1] < e["plain"][1]
    if name == "sunrise":
        assert e["sun"][0] < 0.75 * e["plain"][0]
        assert e["sun"][1] < 0.6 * e["plain"][1]


def test_one_texel_sun_within_the_exact_references_distance(mods, tmp_path_factory):
    """A 64x128 map: dim sky plus one texel of 1e6 (99.96% of the power).
    Measured (256 spp): plain SH order 5 47.9% off Cycles (AUTO deringing
    windows a near-delta down to band 0-1; 15.2% with deringing off), the exact
    per-texel integral 8.05% and sun-aware order 5 5.8% (8 rays over the sun's
    disc, whose radius includes Cycles' bilinear texel footprint; one ray gives
    exactly the exact integral's 8.05%).  The brief's bound is 1.1x the exact."""
    path = _synthetic_path(mods, str(tmp_path_factory.mktemp("suns")))
    scene, objects = _scene(mods, path)
    cycles, exact = _references(mods, "synthetic", scene, objects, spp=128, resolution=(64, 128))
    rel = mods["rel_rmse"]
    plain = _bake(objects, 5, 'OFF')
    aware = _bake(objects, 5, 'AUTO')
    e_exact, e_plain, e_sun = rel(exact, cycles), rel(plain, cycles), rel(aware, cycles)
    print(f"one-texel sun vs Cycles 128 spp: exact {e_exact:.4f}, plain {e_plain:.4f}, sun-aware {e_sun:.4f}")
    assert e_sun <= 1.1 * e_exact
    assert e_plain > 2.0 * e_sun


def test_forest_is_not_worse(mods):
    """Measured (512 spp): order 5 plain 5.05% / AUTO 4.16% off Cycles, order 8
    3.98% / 3.69% (forest's three compact pieces hold 9%; its wide patch stays
    in the SH)."""
    scene, objects = _scene(mods, mods["demo_scene"].bundled_hdri("forest"))
    cycles, exact = _references(mods, "forest", scene, objects)
    rel = mods["rel_rmse"]
    for order in (5, 8):
        plain = _bake(objects, order, 'OFF')
        aware = _bake(objects, order, 'AUTO')
        e = {k: (rel(v, cycles), rel(v, exact)) for k, v in (("plain", plain), ("sun", aware))}
        print(f"forest order {order} (vs Cycles {SPP} spp, vs exact 32x64):", e)
        assert e["sun"][0] <= e["plain"][0]
        assert e["sun"][1] <= e["plain"][1]


def test_unshadowed_sun_is_exact_where_sh_rings(mods, tmp_path_factory):
    """No rays: V = 1, so the sun's clamped cosine is exact, not band-limited."""
    path = _synthetic_path(mods, str(tmp_path_factory.mktemp("suns")))
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    mods["demo_scene"].make_world(scene, path, rotation=ROTATION)
    obj = uv_sphere()
    exact = mods["references"].exact_reference(scene, [obj], resolution=(64, 128), shadowed=False)["Sphere"]
    rel = mods["rel_rmse"]
    plain = _bake([obj], 5, 'OFF', mode='UNSHADOWED')
    aware = _bake([obj], 5, 'AUTO', mode='UNSHADOWED')
    e_plain, e_sun = rel(plain, exact), rel(aware, exact)
    print(f"unshadowed sphere, one-texel sun, order 5 vs exact: plain {e_plain:.4f}, sun-aware {e_sun:.5f}")
    assert e_sun < 0.002
    assert e_plain > 0.05
    meta = mods["storage"].read_meta(obj.data)
    assert meta["last_bake"]["sun_rays_cast"] == 0


def test_storage_report_and_clear(mods):
    storage, core_sun = mods["storage"], mods["core_sun"]
    scene, objects = _scene(mods, mods["demo_scene"].bundled_hdri("sunrise"))
    plane, suz = objects
    select_only(bpy.context, objects)
    bpy.ops.prt.bake(mode='SHADOWED', order=3, rays=32, suns='AUTO', sun_rays=4)
    for obj in objects:
        mesh = obj.data
        for name in (storage.SUN, storage.SUN_NORMAL):
            attr = mesh.color_attributes[name]
            assert (attr.domain, attr.data_type) == ('POINT', 'FLOAT_COLOR')
        vis, normals = storage.read_sun(mesh, 1)
        assert np.all(np.isfinite(vis)) and vis.min() >= 0.0 and vis.max() <= 1.0
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
        meta = storage.read_meta(mesh)
        assert meta["sun"]["mode"] == "AUTO" and meta["sun"]["rays"] == 4
        stored = core_sun.Sun.from_dict(meta["sun"]["suns"][0])
        last = meta["last_bake"]
        rep_sun = last["suns"][0]
        assert set(rep_sun) >= {"direction", "share", "radius_degrees"}
        assert 0.5 < rep_sun["share"] < 0.65 and rep_sun["radius_degrees"] < 1.0
        facing = int(np.count_nonzero(normals.astype(np.float64) @ np.asarray(stored.direction) > 0))
        assert last["sun_rays_cast"] == 4 * facing > 0
        assert last["rays_cast"] >= last["sun_rays_cast"]
        with_, without = last["error_estimate"], last["error_estimate_without_suns"]
        assert with_["total"] is not None and without["total"] is not None
        assert without["sun_band_limit"] > 0.0
    # the plane under Suzanne: part of it does not see the sun
    vis, _ = storage.read_sun(plane.data, 1)
    assert vis.min() == 0.0 and vis.max() == 1.0
    # The ground is shadowed where a ray from it towards the sun hits Suzanne.
    assert 0 < np.count_nonzero(vis[:, 0] < 1) < len(vis)
    # Re-baking without suns removes the sun attributes; Clear removes everything.
    bpy.ops.prt.bake(mode='SHADOWED', order=3, rays=32, suns='AUTO', sun_rays=4)
    bpy.ops.prt.bake(mode='SHADOWED', order=3, rays=32, suns='OFF')
    assert storage.SUN not in plane.data.color_attributes
    assert "sun" not in storage.read_meta(plane.data) or storage.read_meta(plane.data)["sun"] is None
    bpy.ops.prt.bake(mode='SHADOWED', order=3, rays=32, suns='1', sun_rays=2)
    bpy.ops.prt.clear()
    for obj in objects:
        names = [a.name for a in obj.data.color_attributes]
        assert not any(n.startswith(".prt") or n == "prt_relit" for n in names)
        assert not storage.is_baked(obj.data)


def test_relight_strength_and_rotation(mods):
    storage, world, suns = mods["storage"], mods["world"], mods["suns"]
    relight_job = mods["relight_job"]
    rel_fn = mods["relight"].relight
    scene, objects = _scene(mods, mods["demo_scene"].bundled_hdri("sunrise"))
    plane = objects[0]
    select_only(bpy.context, objects)
    bpy.ops.prt.bake(mode='SHADOWED', order=3, rays=32, suns='AUTO', sun_rays=4)
    base = relit_colors(plane.data)
    vis0, _ = storage.read_sun(plane.data, 1)
    bg = next(n for n in scene.world.node_tree.nodes if n.type == 'BACKGROUND')
    bg.inputs["Strength"].default_value = 2.0
    rep = relight_job.relight_objects(scene, objects)
    entry = next(o for o in rep["objects"] if o["name"] == "Ground")["suns"]
    assert entry["visibility"] == "stored" and entry["sun_rays_cast"] == 0
    np.testing.assert_allclose(relit_colors(plane.data), 2.0 * base, rtol=1e-5, atol=1e-6)
    # Turn the world: the sun moves, its rays are cast again and stored.
    mapping = next(n for n in scene.world.node_tree.nodes if n.type == 'MAPPING')
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, 2.1)
    rep = relight_job.relight_objects(scene, objects)
    entry = next(o for o in rep["objects"] if o["name"] == "Ground")["suns"]
    assert entry["visibility"] == "re-cast" and entry["sun_rays_cast"] > 0
    vis1, normals = storage.read_sun(plane.data, 1)
    assert np.count_nonzero(vis1 != vis0) > 5                  # the shadow moved
    meta = storage.read_meta(plane.data)
    s_new = mods["core_sun"].Sun.from_dict(meta["sun"]["suns"][0])
    lighting, info = world.world_lighting(scene, 3, dering='AUTO', suns='AUTO')
    assert suns.same_suns([s_new], suns.world_suns(info))
    # The relit colours are the residual SH plus the re-cast sun, as stored.
    t, _ = storage.read_transfer(plane.data)
    albedo = mods["materials"].vertex_albedo(plane, plane.data)[0]
    want = np.maximum(rel_fn(t, lighting, albedo).astype(np.float64)
                      + suns.sun_part(normals.astype(np.float64), [s_new], vis1, albedo), 0)
    np.testing.assert_allclose(relit_colors(plane.data), want, rtol=1e-4, atol=1e-5)
    # A fresh bake under the turned world casts the same sun rays (same seeds).
    bpy.ops.prt.bake(mode='SHADOWED', order=3, rays=32, suns='AUTO', sun_rays=4)
    np.testing.assert_array_equal(storage.read_sun(plane.data, 1)[0], vis1)
    again = relight_job.relight_objects(scene, objects)
    assert next(o for o in again["objects"] if o["name"] == "Ground")["suns"]["visibility"] == "stored"
    # Live relighting (live.py) follows the same policy.
    live = mods["live"]
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, -0.4)
    live.relight_scene(scene, force=True)
    live_relit = relit_colors(plane.data)
    vis_live = storage.read_sun(plane.data, 1)[0]
    rep = relight_job.relight_objects(scene, objects)
    assert next(o for o in rep["objects"] if o["name"] == "Ground")["suns"]["visibility"] == "stored"
    np.testing.assert_array_equal(storage.read_sun(plane.data, 1)[0], vis_live)
    np.testing.assert_allclose(relit_colors(plane.data), live_relit, rtol=1e-6, atol=1e-7)
    assert np.count_nonzero(vis_live != vis1) > 5


def test_settings_and_cli(mods, ext):
    settings, errors = mods["settings"], mods["errors"]
    for bad in (7, "many", -1):
        with pytest.raises(errors.BakeInputError, match="AUTO, OFF or a count"):
            settings.BakeSettings(suns=bad).validate()
    with pytest.raises(errors.BakeInputError, match="Sun rays"):
        settings.BakeSettings(sun_rays=0).validate()
    assert settings.BakeSettings().sun_mode == "AUTO"
    assert settings.BakeSettings(mode='INTERREFLECTED', suns='2').sun_mode == "OFF"
    cli = module(ext, "cli")
    args = cli.build_parser().parse_args(["bake", "--suns", "off", "--sun-rays", "3"])
    assert (args.suns, args.sun_rays) == ("OFF", 3)
    assert cli.build_parser().parse_args(["bake"]).suns == "AUTO"


def test_truncation_rms_in_blocks_and_threads(ext):
    """bake/suns.truncation_rms (the report's plain-SH truncation): in blocks and in
    threads it is the whole-object figure (two threads: one thread's, bit for bit)."""
    suns = module(ext, "suns")
    from core import relight, transfer
    from core.error import truncation_order
    rng = np.random.default_rng(7)
    normals = rng.normal(size=(5000, 3))
    albedo = rng.uniform(0.2, 0.9, (5000, 3))
    high = truncation_order(5)
    lig_high = rng.normal(size=(high * high, 3))
    lig = lig_high[:25]
    diff = (relight.relight(transfer.unshadowed_transfer(normals, high), lig_high, albedo)
            - relight.relight(transfer.unshadowed_transfer(normals, 5), lig, albedo))
    want = np.sqrt(np.mean(np.square(diff.astype(np.float64))))
    one = suns.truncation_rms(normals, albedo, 5, lig, lig_high, block=700)
    two = suns.truncation_rms(normals, albedo, 5, lig, lig_high, block=700, workers=2)
    assert one == two and want > 1e-3
    np.testing.assert_allclose(one, want, rtol=1e-9)
