"""Stiff and extreme lighting (issue 6, "Lighting"): every case ends in a finite,
non-negative result close to an independent reference, or in a clear message.

References: closed forms (a constant map relights to albedo x constant; the mean of
the diffuse response over all normals is the map's power / 4 pi; the band-0
coefficient of a two-texel map), scipy.special.sph_harm_y for the basis, and the
float32 path of the same map for the other file formats.

The Blender tests bake through job.BakeJob (what the operators and the CLI
run) or the operators themselves, where what the user sees is the point.
"""
import gc
import json
import math
import os
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from core import hdri, projection, relight as core_relight, transfer
from core.sh import MAX_ORDER, eval_sh, sh_index

from blender_helpers import module, constant_world, diffuse_material, image_world

SQRT4PI = math.sqrt(4.0 * math.pi)


# ---------------------------------------------------------------------------
# Pure numpy helpers (no Blender)
# ---------------------------------------------------------------------------

def fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def row_solid_angles(H, W):
    """Exact solid angle of one texel of each row (H,), from the README mapping."""
    edges = np.pi / 2 - np.arange(H + 1) * np.pi / H
    return (2.0 * np.pi / W) * (np.sin(edges[:-1]) - np.sin(edges[1:]))


def texel_direction(row, col, H, W):
    u = (col + 0.5) / W
    v = 1.0 - (row + 0.5) / H
    phi = np.pi - 2.0 * np.pi * u
    el = (v - 0.5) * np.pi
    return np.array([math.cos(el) * math.cos(phi), math.cos(el) * math.sin(phi), math.sin(el)])


def sun_map(H=64, W=128, sun=1e6, sky=0.01, where=(20, 45)):
    img = np.full((H, W, 3), sky, dtype=np.float32)
    img[where] = sun
    return img


def map_power(img):
    """integral of the map over the sphere (3,), with exact texel solid angles."""
    H, W = img.shape[:2]
    return np.einsum("hwc,h->c", img.astype(np.float64), row_solid_angles(H, W))


# ---------------------------------------------------------------------------
# Blender helpers
# ---------------------------------------------------------------------------

@pytest.fixture
def B(ext):
    """Fresh empty scene; the extension's modules, caches cleared."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    mods = {name: module(ext, name)
            for name in ("job", "settings", "errors", "relight_job", "world", "storage", "geometry", "cache")}
    mods["cache"].clear_all()
    ns = type("B", (), mods)()
    ns.bpy = bpy
    ns.scene = bpy.context.scene
    ns.ext = ext
    return ns


def exr_world(B, img, path, half=False, strength=1.0):
    """World Output <- Background <- Environment Texture (an EXR written from img)."""
    bpy = B.bpy
    hdri.write_exr(path, img, half=half)
    image = bpy.data.images.load(str(path), check_existing=False)
    return image_world(B.scene, image, strength)


def sphere(B, name="Sphere", segments=32, rings=16, location=(0, 0, 0), albedo=(1, 1, 1)):
    import bmesh
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=segments, v_segments=rings, radius=1.0)
    for f in bm.faces:
        f.smooth = True
    me = B.bpy.data.meshes.new(name)
    bm.to_mesh(me)
    bm.free()
    obj = B.bpy.data.objects.new(name, me)
    B.scene.collection.objects.link(obj)
    obj.location = location
    diffuse_material(obj, albedo)
    return obj


def ground(B, half=4.0, z=-1.2, n=9):
    xs = np.linspace(-half, half, n)
    verts = [(x, y, z) for y in xs for x in xs]
    faces = [(j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i)
             for j in range(n - 1) for i in range(n - 1)]
    me = B.bpy.data.meshes.new("Ground")
    me.from_pydata(verts, [], faces)
    me.update()
    obj = B.bpy.data.objects.new("Ground", me)
    B.scene.collection.objects.link(obj)
    diffuse_material(obj, (1, 1, 1))
    return obj


def bake(B, objects, **kw):
    """Run a BakeJob as the operators do; returns (report, job)."""
    kw.setdefault("suns", 'OFF')
    job = B.job.BakeJob(B.bpy.context, objects, B.settings.BakeSettings(**kw))
    return job.run(), job


def relit(obj):
    attr = obj.data.color_attributes["prt_relit"]
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)[:, :3].astype(np.float64)


def entry(report, name):
    return next(o for o in report["objects"] if o["name"] == name)


def select(B, objects):
    for o in B.scene.objects:
        o.select_set(o in objects)
    B.bpy.context.view_layer.objects.active = objects[0] if objects else None


# ---------------------------------------------------------------------------
# A one-texel sun of 1e6 on a dim sky
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("order", [3, 5, 8, 12])
def test_sun_diffuse_response_is_non_negative_and_keeps_the_power(ext, order):
    """AUTO deringing judged on the diffuse response: over 20k normals the
    unshadowed relit value is >= 0, and its mean is the map's power / (4 pi)
    (deringing never touches band 0), an identity independent of the SH code."""
    dering_for_diffuse = module(ext, "core.dering").dering_for_diffuse
    img = sun_map()
    c = projection.project_equirect(img, order, downsample=False)
    raw_min = core_relight.relight(transfer.unshadowed_transfer(fibonacci_sphere(4000), order), c).min()
    lighting, info = dering_for_diffuse(c, 'AUTO')
    normals = fibonacci_sphere(20000)
    values = core_relight.relight(transfer.unshadowed_transfer(normals, order), lighting).astype(np.float64)
    peak = np.abs(values).max()
    assert values.min() >= -1e-9 * peak, (values.min(), info)
    np.testing.assert_allclose(values.mean(axis=0), map_power(img) / (4 * np.pi), rtol=2e-3)
    if order >= 5:
        assert raw_min < 0 and info["window"] is not None      # it was a stiff case


@pytest.mark.parametrize("order", [5, 8])
def test_sun_unshadowed_bake_needs_no_clamping(B, tmp_path, order):
    exr_world(B, sun_map(), tmp_path / "sun.exr")
    obj = sphere(B)
    report, job = bake(B, [obj], mode='UNSHADOWED', order=order, dering='AUTO')
    values = relit(obj)
    assert np.all(np.isfinite(values)) and values.min() >= 0.0
    assert entry(report, "Sphere")["clamped_values"] == 0
    assert report["world"]["dering"]["window"] is not None      # deringing did the work
    # without deringing the same bake rings below zero, and that is clamped and counted
    B.cache.clear_all()
    report_none, _ = bake(B, [obj], mode='UNSHADOWED', order=order, dering='NONE', skip_unchanged=False)
    assert entry(report_none, "Sphere")["clamped_values"] > 0
    assert relit(obj).min() >= 0.0


@pytest.mark.parametrize("dering", ['AUTO', 'NONE'])
def test_sun_shadowed_bake_clamps_as_last_resort_and_counts_it(B, tmp_path, dering):
    """Shadowed transfer is not the clamped cosine, so even deringed lighting could
    give negative values in a shadow: those are clamped to 0, as the last resort,
    and the count in the report (and in the mesh's last_bake) is exactly the number
    of negative values of T . L.  Measured: AUTO needs no clamping here, NONE does."""
    exr_world(B, sun_map(where=(8, 64)), tmp_path / "sun.exr")      # high sun, shadow below
    obj, plane = sphere(B), ground(B)
    report, job = bake(B, [obj, plane], mode='SHADOWED', order=8, rays=64, dering=dering,
                       noise_target=0.0)
    total = 0
    for o in (obj, plane):
        values = relit(o)
        assert np.all(np.isfinite(values)) and values.min() >= 0.0
        raw = core_relight.relight(job.results[o.name].transfer, job.lighting, np.ones(3))
        count = entry(report, o.name)["clamped_values"]
        assert count == int(np.count_nonzero(raw < 0))
        assert json.loads(o.data["_prt_lighting"])["last_bake"]["clamped_values"] == count
        total += count
    assert (total > 0) == (dering == 'NONE'), total
    assert json.loads(json.dumps(report))["objects"][0]["clamped_values"] == entry(report, "Sphere")["clamped_values"]
    if total:
        assert any("clamped" in w for w in report.get("warnings", [])), report.get("warnings")


def test_sun_aware_default_matches_the_closed_form(B, tmp_path):
    """The default bake (suns AUTO) takes the sun out as a directional light:
    unshadowed, the exact answer is sky + P max(N.s, 0) / pi per vertex."""
    img = sun_map(where=(20, 45))
    exr_world(B, img, tmp_path / "sun.exr")
    obj = sphere(B)
    report, _ = bake(B, [obj], mode='UNSHADOWED', order=5, suns='AUTO')
    H, W = img.shape[:2]
    s = texel_direction(20, 45, H, W)
    power = (1e6 - 0.01) * row_solid_angles(H, W)[20]
    co = np.array([v.co[:] for v in obj.data.vertices])
    n = co / np.linalg.norm(co, axis=1)[:, None]
    exact = 0.01 + power * np.maximum(n @ s, 0.0) / np.pi
    got = relit(obj)
    assert got.min() >= 0.0 and entry(report, "Sphere")["clamped_values"] == 0
    assert len(report["world"].get("suns") or []) == 1
    err = np.sqrt(np.mean((got - exact[:, None]) ** 2)) / np.sqrt(np.mean(exact ** 2))
    print(f"\n1e6 sun, suns AUTO, unshadowed: rel RMSE {err:.2e} against sky + P max(N.s, 0) / pi")
    assert err < 0.01, err


def brute_force_irradiance(img, normals, size=(128, 256)):
    """(1/pi) sum over texels of L max(N.w, 0) dOmega, no SH: the exact diffuse
    response of an (area-averaged) map, per normal (V, 3)."""
    small = projection.downsample_area(img, *size) if img.shape[:2] != size else img.astype(np.float64)
    H, W = size
    d = np.stack([texel_direction(r, c, H, W) for r in range(H) for c in range(W)])
    omega = np.repeat(row_solid_angles(H, W), W)
    cos = np.maximum(normals @ d.T, 0.0)
    return (cos * omega) @ small.reshape(-1, 3) / np.pi


def test_bundled_sunset_bakes_without_clamping(B):
    """The mild stiff case: Blender's own sunset HDRI (sun ~6000 against a sky of
    ~1).  Order 5, AUTO deringing: nothing clamped, and within 3% of the exact
    per-texel irradiance (no SH) of the same map."""
    folder = B.bpy.utils.system_resource('DATAFILES', path='studiolights/world')
    path = os.path.join(folder or "", "sunset.exr")
    if not os.path.isfile(path):
        pytest.skip("the bundled sunset.exr is not in this bpy build")
    image_world(B.scene, B.bpy.data.images.load(path, check_existing=False))
    obj = sphere(B)
    report, _ = bake(B, [obj], mode='UNSHADOWED', order=5, dering='AUTO')
    values = relit(obj)
    assert np.all(np.isfinite(values)) and values.min() >= 0.0
    assert entry(report, "Sphere")["clamped_values"] == 0
    co = np.array([v.co[:] for v in obj.data.vertices])
    exact = brute_force_irradiance(hdri.read_exr(path), co / np.linalg.norm(co, axis=1)[:, None])
    err = np.sqrt(np.mean((values - exact) ** 2)) / np.sqrt(np.mean(exact ** 2))
    print(f"\nsunset, order 5, AUTO: rel RMSE {err:.3%} against the per-texel exact irradiance")
    assert err < 0.03, err


# ---------------------------------------------------------------------------
# NaN, +Inf, -Inf and negative texels
# ---------------------------------------------------------------------------

def bad_texel_map():
    img = np.full((16, 32, 3), 0.5, dtype=np.float32)
    img[2, 3, 0] = np.nan
    img[4, 5, :] = np.inf
    img[6, 7, 1] = -np.inf
    img[8, 9, 2] = -2.0
    img[9, 9, :] = -1.0
    return img, {"nan": 1, "posinf": 3, "neginf": 1, "negative": 4}


def test_bad_texels_are_replaced_counted_and_warned(B, tmp_path, capfd):
    img, counts = bad_texel_map()
    exr_world(B, img, tmp_path / "bad.exr")
    obj = sphere(B)
    select(B, [obj])
    capfd.readouterr()
    B.bpy.ops.prt.bake(mode='SHADOWED', order=4, rays=16, suns='OFF')
    out = capfd.readouterr()
    text = out.out + out.err
    warning = [line for line in text.splitlines() if "warning" in line.lower() and "nan" in line.lower()]
    assert warning, text
    assert all(w in warning[0] for w in ("1 NaN", "3 +Inf", "1 -Inf", "4 negative")), warning[0]
    values = relit(obj)
    assert np.all(np.isfinite(values)) and values.min() >= 0.0
    # the replaced texels are 0: the map is the clean one with those texels black
    clean = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0).clip(0.0)
    c_ref = projection.project_equirect(clean, 4, downsample=False)
    meta = json.loads(obj.data["_prt_lighting"])
    assert meta["last_bake"]["vertices"] == len(obj.data.vertices)
    # the report JSON carries the counts (as does the relight's)
    report, _ = bake(B, [obj], mode='UNSHADOWED', order=4)
    assert json.loads(json.dumps(report))["world"]["sanitized"] == counts
    assert any("NaN" in w for w in report.get("warnings", [])), report.get("warnings")
    c, info = B.world.world_lighting(B.scene, 4, dering='NONE')
    np.testing.assert_allclose(c, c_ref, rtol=1e-9, atol=1e-12)
    rel = B.relight_job.relight_objects(B.scene, [obj])
    assert rel["world"]["sanitized"] == counts
    capfd.readouterr()
    B.bpy.ops.prt.relight()
    text = "".join(capfd.readouterr())
    assert "1 NaN" in text, text


def test_bad_constant_colour_is_sanitized_too(B):
    """A NaN in a constant world colour is replaced and counted too (Blender itself
    clamps a negative socket colour to 0, and +Inf to the largest float32)."""
    constant_world(B.scene, (float("nan"), 1.0, -3.0))
    obj = sphere(B)
    report, _ = bake(B, [obj], mode='UNSHADOWED', order=3)
    assert report["world"]["sanitized"] == {"nan": 1, "posinf": 0, "neginf": 0, "negative": 0}
    assert any("1 NaN" in w for w in report["warnings"]), report["warnings"]
    np.testing.assert_allclose(relit(obj), np.broadcast_to([0.0, 1.0, 0.0], relit(obj).shape), atol=1e-6)


def test_infinite_colour_is_the_largest_float32_and_bakes(B):
    """Blender stores a colour of +Inf as 3.4e38 (the largest float32): that is a
    finite world, and it relights to exactly that value (T_00 L_00 / pi)."""
    constant_world(B.scene, (float("inf"), 1.0, 1.0))
    obj = sphere(B)
    bake(B, [obj], mode='UNSHADOWED', order=3)
    values = relit(obj)
    assert np.all(np.isfinite(values))
    np.testing.assert_allclose(values[:, 0], np.finfo(np.float32).max, rtol=1e-6)
    np.testing.assert_allclose(values[:, 1:], 1.0, rtol=1e-6)


def test_overflowing_world_is_refused_and_writes_nothing(B):
    """Colour 1e10 at Strength 1e30 relights to 1e40, beyond float32: the bake
    refuses with a clear message rather than store Inf, and the mesh is left as
    it was."""
    constant_world(B.scene, (1e10, 1.0, 1.0), strength=1e30)
    obj = sphere(B)
    select(B, [obj])
    before = {a.name for a in obj.data.attributes}, dict(obj.data.items())
    with pytest.raises(RuntimeError, match="float32 range.*too bright"):
        B.bpy.ops.prt.bake(mode='UNSHADOWED', order=3)
    assert ({a.name for a in obj.data.attributes}, dict(obj.data.items())) == before


# ---------------------------------------------------------------------------
# All-black and constant maps: exact
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ['UNSHADOWED', 'SHADOWED'])
def test_all_black_map_gives_exactly_zero(B, tmp_path, mode):
    exr_world(B, np.zeros((32, 64, 3), np.float32), tmp_path / "black.exr")
    obj, plane = sphere(B), ground(B)
    report, _ = bake(B, [obj, plane], mode=mode, order=5, rays=16, suns='AUTO')
    for o in (obj, plane):
        np.testing.assert_array_equal(relit(o), 0.0)
        assert entry(report, o.name)["clamped_values"] == 0
        t, _ = B.storage.read_transfer(o.data)
        assert np.all(np.isfinite(t))


@pytest.mark.parametrize("mode", ['UNSHADOWED', 'SHADOWED'])
@pytest.mark.parametrize("strength", [1.0, 2.5])
def test_constant_map_gives_albedo_times_constant(B, tmp_path, mode, strength):
    rgb = np.array([0.3, 0.6, 1.2], dtype=np.float32)
    exr_world(B, np.broadcast_to(rgb, (32, 64, 3)).copy(), tmp_path / "const.exr", strength=strength)
    albedo = np.array([0.2, 0.5, 0.9])
    obj = sphere(B, albedo=tuple(albedo))           # alone: nothing occludes it
    report, _ = bake(B, [obj], mode=mode, order=5, rays=16)
    expected = albedo * rgb * strength
    np.testing.assert_allclose(relit(obj), np.broadcast_to(expected, relit(obj).shape), rtol=2e-6)
    assert entry(report, "Sphere")["clamped_values"] == 0


# ---------------------------------------------------------------------------
# Tiny maps
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(1, 2), (2, 1), (1, 1)])
def test_tiny_maps(B, tmp_path, shape):
    """1x2, 2x1 (and 1x1) maps bake; band 0 is exact: for these maps every texel
    covers the same solid angle, 4 pi / (H W), so c_00 = sqrt(4 pi) x mean."""
    H, W = shape
    rng = np.random.default_rng(H * 10 + W)
    img = rng.uniform(0.2, 3.0, size=(H, W, 3)).astype(np.float32)
    exr_world(B, img, tmp_path / f"tiny_{H}x{W}.exr")
    c, info = B.world.world_lighting(B.scene, 5, dering='AUTO')
    assert info["resolution"] == [W, H]
    np.testing.assert_allclose(c[0], SQRT4PI * img.reshape(-1, 3).astype(np.float64).mean(axis=0),
                               rtol=1e-12)
    obj = sphere(B)
    report, _ = bake(B, [obj], mode='SHADOWED', order=5, rays=16)
    values = relit(obj)
    assert np.all(np.isfinite(values)) and values.min() >= 0.0
    # the mean over the sphere's normals of the diffuse response is c_00 / sqrt(4 pi)
    normals = fibonacci_sphere(20000)
    resp = core_relight.relight(transfer.unshadowed_transfer(normals, 5), B.world.world_lighting(
        B.scene, 5, dering='AUTO')[0]).astype(np.float64)
    np.testing.assert_allclose(resp.mean(axis=0), c[0] / SQRT4PI, rtol=1e-3)


# ---------------------------------------------------------------------------
# A huge map: 8192 x 4096
# ---------------------------------------------------------------------------

HUGE = (4096, 8192)


def huge_map():
    """A smooth sky a + b cos(theta) + a one-texel sun, as half floats."""
    H, W = HUGE
    theta = (np.arange(H) + 0.5) * np.pi / H
    img = np.empty((H, W, 3), dtype=np.float16)
    img[:] = (1.0 + 0.5 * np.cos(theta)).astype(np.float16)[:, None, None]
    img[H // 4, W // 3] = 6e4
    return img


@pytest.fixture(scope="session")
def huge_exr(tmp_path_factory):
    path = tmp_path_factory.mktemp("huge") / "huge_8192x4096.exr"
    hdri.write_exr(path, huge_map(), half=True)
    return path


@pytest.mark.parametrize("suns", ['OFF', 'AUTO'])
def test_huge_map_projects_within_bounded_memory(B, huge_exr, suns):
    """Reading and projecting an 8192 x 4096 EXR through the world adapter, as a
    bake does: the peak of numpy/Python memory (tracemalloc) stays below 2x the
    float32 image (402 MB) with suns OFF (the read itself: the half-float planes
    plus the float32 image; sanitizing is in place, the projection by rows), and
    below 4x with the sun detection of the default bake (luminance, the argsort
    for its median and the residual map); the coefficients match the closed form
    of the sky plus the sun texel."""
    H, W = HUGE
    image = B.bpy.data.images.load(str(huge_exr), check_existing=False)
    image_world(B.scene, image)
    image_bytes = H * W * 3 * 4
    gc.collect()
    tracemalloc.start()
    try:
        c, info = B.world.world_lighting(B.scene, 5, dering='AUTO', cache=False, suns=suns)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"\nhuge map {W}x{H}, suns {suns}: traced peak {peak / 2**20:.0f} MB = {peak / image_bytes:.2f} x "
          f"the float32 image; seconds {info['seconds']}")
    assert info["resolution"] == [W, H] and info["reader"] == "OpenEXR"
    # order 5 needs 160 x 80 (16 rows per band); the whole map is projected
    assert info["resolution_needed"] == [160, 80] and info["resolution_projected"] == [W, H]
    assert peak < (2.0 if suns == 'OFF' else 4.0) * image_bytes, peak / image_bytes
    assert not info.get("suns")      # one 8K texel holds too little of the power to be a sun
    # closed form: a + b cos(theta) has c_00 = sqrt(4 pi) a, c_10 = b sqrt(4 pi / 3)
    sun_dir = texel_direction(H // 4, W // 3, H, W)
    sun_term = (float(np.float16(6e4)) - float(np.float16(1.0 + 0.5 * np.cos((H // 4 + 0.5) * np.pi / H)))) \
        * row_solid_angles(H, W)[H // 4] * eval_sh(sun_dir, 5)
    expected = np.zeros(25)
    expected[0] = SQRT4PI * 1.0
    expected[sh_index(1, 0)] = 0.5 * math.sqrt(4 * math.pi / 3)
    expected = expected + sun_term
    # float16 rounding of the sky rows is at most 2^-11 relative
    np.testing.assert_allclose(c[:, 0], expected, atol=2e-3 * SQRT4PI)
    np.testing.assert_allclose(c[:, 0], c[:, 2], rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------
# File formats: half-float, RGBA, multi-part, .hdr through Blender, packed
# ---------------------------------------------------------------------------

def format_map(H=16, W=32, seed=3):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0.05, 4.0, size=(H, W, 3)).astype(np.float32)
    img[3, 7] = 300.0
    return img


def test_half_float_exr(B, tmp_path):
    img = format_map()
    exr_world(B, img, tmp_path / "half.exr", half=True)
    c, info = B.world.world_lighting(B.scene, 5, dering='NONE')
    ref = projection.project_equirect(img.astype(np.float16).astype(np.float32), 5, downsample=False)
    np.testing.assert_allclose(c, ref, rtol=1e-12, atol=1e-12)
    full = projection.project_equirect(img, 5, downsample=False)
    np.testing.assert_allclose(c, full, rtol=0, atol=1e-3 * np.abs(full).max())


@pytest.mark.parametrize("alpha_mode, scale", [("PREMUL", 1.0), ("CHANNEL_PACKED", 1.0),
                                               ("STRAIGHT", None)])
def test_rgba_exr(B, tmp_path, alpha_mode, scale):
    """Alpha is ignored for Premultiplied and Channel Packed images; a Straight image
    is multiplied by alpha in the Blender releases where Cycles does so
    (compat.cycles_premultiplied_alpha_modes)."""
    compat = module(B.ext, "compat")
    img = format_map()
    rgba = np.concatenate([img, np.full(img.shape[:2] + (1,), 0.5, np.float32)], axis=2)
    path = tmp_path / "rgba.exr"
    hdri.write_exr(path, rgba)
    image = B.bpy.data.images.load(str(path), check_existing=False)
    image.alpha_mode = alpha_mode
    image_world(B.scene, image)
    c, info = B.world.world_lighting(B.scene, 5, dering='NONE')
    if scale is None:
        scale = 0.5 if "STRAIGHT" in compat.cycles_premultiplied_alpha_modes(True) else 1.0
    ref = projection.project_equirect(img, 5, downsample=False) * scale
    np.testing.assert_allclose(c, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())


def test_multipart_exr_uses_the_first_part(B, tmp_path):
    import OpenEXR
    a, b = format_map(seed=1), format_map(seed=2) * 10
    path = tmp_path / "multi.exr"

    def part(img, name):
        return OpenEXR.Part({}, {c: np.ascontiguousarray(img[..., k]) for k, c in enumerate("RGB")}, name)
    OpenEXR.File([part(a, "beauty"), part(b, "other")]).write(str(path))
    image_world(B.scene, B.bpy.data.images.load(str(path), check_existing=False))
    c, info = B.world.world_lighting(B.scene, 5, dering='NONE')
    np.testing.assert_allclose(c, projection.project_equirect(a, 5, downsample=False), rtol=1e-12, atol=1e-12)


def write_rgbe(path, img):
    """Flat Radiance RGBE (.hdr), rows top-down; returns the values it can hold."""
    h, w, _ = img.shape
    v = img.astype(np.float64).max(axis=2)
    m, e = np.frexp(v)
    scale = np.where(v > 1e-32, m * 256.0 / np.where(v > 0, v, 1.0), 0.0)
    rgbe = np.zeros((h, w, 4), np.uint8)
    rgbe[..., :3] = np.clip(np.floor(img * scale[..., None]), 0, 255)
    rgbe[..., 3] = np.where(v > 1e-32, e + 128, 0)
    with open(path, "wb") as f:
        f.write(f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n".encode() + rgbe.tobytes())
    # what a reader decodes: (code + 0.5) 2^(e - 136), Blender's (and Radiance's) rule
    ex = rgbe[..., 3:].astype(np.float64)
    return np.where(ex > 0, (rgbe[..., :3] + 0.5) * np.ldexp(1.0, (ex - 136).astype(int)), 0.0)


def test_radiance_hdr_through_blenders_loader(B, tmp_path):
    img = format_map()
    decoded = write_rgbe(tmp_path / "map.hdr", img)
    image = B.bpy.data.images.load(str(tmp_path / "map.hdr"), check_existing=False)
    image_world(B.scene, image)
    c, info = B.world.world_lighting(B.scene, 5, dering='NONE')
    assert info["reader"] == "blender"
    ref = projection.project_equirect(decoded, 5, downsample=False)
    # RGBE keeps 8 bits of mantissa: the decoding rule may differ by half a code
    np.testing.assert_allclose(c, ref, rtol=0, atol=5e-3 * np.abs(ref).max())
    obj = sphere(B)
    bake(B, [obj], mode='UNSHADOWED', order=5)
    assert np.all(np.isfinite(relit(obj))) and relit(obj).min() >= 0.0


def test_packed_image_survives_the_file_being_deleted(B, tmp_path):
    img = format_map()
    path = tmp_path / "packed.exr"
    exr_world(B, img, path)
    c_file, _ = B.world.world_lighting(B.scene, 5, dering='NONE', cache=False)
    image = B.scene.world.node_tree.nodes["Environment Texture"].image
    image.pack()
    blend = tmp_path / "packed.blend"
    B.bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    os.remove(path)
    B.bpy.ops.wm.open_mainfile(filepath=str(blend))
    B.cache.clear_all()
    scene = B.bpy.context.scene
    c, info = B.world.world_lighting(scene, 5, dering='NONE')
    assert info["source"].get("packed") is True
    np.testing.assert_allclose(c, c_file, rtol=1e-6, atol=1e-6 * np.abs(c_file).max())


# ---------------------------------------------------------------------------
# Orders: 1 works, above the maximum is refused up front
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ['UNSHADOWED', 'SHADOWED'])
def test_order_one(B, mode):
    constant_world(B.scene, (0.5, 1.0, 2.0))
    obj = sphere(B, albedo=(0.2, 0.4, 0.8))
    report, _ = bake(B, [obj], mode=mode, order=1, rays=8)
    np.testing.assert_allclose(relit(obj), np.broadcast_to([0.1, 0.4, 1.6], relit(obj).shape), rtol=2e-6)
    t, meta = B.storage.read_transfer(obj.data)
    assert t.shape == (len(obj.data.vertices), 1) and meta["order"] == 1
    np.testing.assert_allclose(t[:, 0], math.pi / SQRT4PI, rtol=1e-6)     # A_0 Y_00


def test_order_above_the_maximum_is_refused_before_any_work(B, monkeypatch):
    constant_world(B.scene, (1, 1, 1))
    obj = sphere(B)
    calls = []
    monkeypatch.setattr(B.world, "world_lighting", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(B.geometry.SceneGeometry, "from_depsgraph",
                        classmethod(lambda cls, *a: calls.append(a)))
    order = MAX_ORDER + 1
    with pytest.raises(B.errors.BakeInputError) as info:
        B.job.BakeJob(B.bpy.context, [obj], B.settings.BakeSettings(mode='UNSHADOWED', order=order))
    msg = str(info.value)
    n = order * order
    nv = len(obj.data.vertices)
    assert str(MAX_ORDER) in msg and f"{n} coefficients" in msg and f"{n * 4} bytes" in msg, msg
    assert f"{nv * n * 4 / 2**20:,.1f} MB stored" in msg and f"{nv} selected vertices" in msg, msg
    assert calls == []
    # the operator says the same and changes nothing
    select(B, [obj])
    before = dict(obj.data.items())
    with pytest.raises(RuntimeError, match=f"{n * 4} bytes"):
        B.bpy.ops.prt.bake(mode='UNSHADOWED', order=order)
    assert dict(obj.data.items()) == before and calls == []


# ---------------------------------------------------------------------------
# SH accuracy near the poles and on the seam at the maximum order
# ---------------------------------------------------------------------------

def _real_sh_scipy(order, theta, phi):
    from scipy.special import sph_harm_y
    out = np.empty((len(theta), order * order))
    for l in range(order):
        for m in range(-l, l + 1):
            y = sph_harm_y(l, abs(m), theta, phi)
            out[:, sh_index(l, m)] = (y.real if m == 0 else
                                      math.sqrt(2) * (y.real if m > 0 else y.imag))
    return out


def test_sh_at_the_maximum_order_near_poles_and_seam():
    """Real SH (Condon-Shortley phase: scipy's, real part sqrt(2) Re / Im) at
    L = MAX_ORDER, at directions within 1e-300 .. 1e-2 rad of both poles, on the
    seam phi = +-pi (and the float next to it) and at phi = 0, against scipy."""
    eps = [0.0, 1e-300, 1e-150, 1e-12, 1e-8, 1e-4, 1e-2]
    thetas = np.array(eps + [np.pi - e for e in eps] + [np.pi / 2])
    phis = np.array([0.0, np.pi, -np.pi, np.nextafter(np.pi, 0), -np.nextafter(np.pi, 0),
                     np.pi - 1e-12, 1.0])
    T, P = (a.ravel() for a in np.meshgrid(thetas, phis, indexing="ij"))
    dirs = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=1)
    ours = eval_sh(dirs, MAX_ORDER)
    ref = _real_sh_scipy(MAX_ORDER, T, P)
    band = np.repeat(np.arange(MAX_ORDER), 2 * np.arange(MAX_ORDER) + 1)
    scale = np.sqrt((2 * band + 1) / (4 * np.pi))         # |Y_lm| <= this
    err = np.abs(ours - ref) / scale
    assert np.all(np.isfinite(ours))
    assert err.max() < 1e-11, err.max()
    # exactly at the poles only m = 0 survives, with value sqrt((2l+1)/4pi) (+-1)^l
    poles = eval_sh(np.array([[0, 0, 1.0], [0, 0, -1.0]]), MAX_ORDER)
    zonal = [sh_index(l, 0) for l in range(MAX_ORDER)]
    l = np.arange(MAX_ORDER)
    np.testing.assert_allclose(poles[0, zonal], np.sqrt((2 * l + 1) / (4 * np.pi)), rtol=1e-13)
    np.testing.assert_allclose(poles[1, zonal], (-1.0) ** l * np.sqrt((2 * l + 1) / (4 * np.pi)), rtol=1e-13)
    others = np.setdiff1d(np.arange(MAX_ORDER ** 2), zonal)
    assert np.abs(poles[:, others]).max() < 1e-300 or np.abs(poles[:, others]).max() == 0.0
    # the two sides of the seam agree: the basis is continuous there
    a = eval_sh(np.array([[-1.0, 1e-15, 0.3]]), MAX_ORDER)
    b = eval_sh(np.array([[-1.0, -1e-15, 0.3]]), MAX_ORDER)
    assert np.abs(a - b).max() < 1e-12


# ---------------------------------------------------------------------------
# Property: random maps of extreme magnitudes, random small meshes
# ---------------------------------------------------------------------------

_magnitude = st.one_of(
    st.sampled_from([0.0, 1e-30, 1e30, 1e-30, 3e29, 1.0]),
    st.floats(-30, 30).map(lambda e: 10.0 ** e),
)
_texel = st.one_of(_magnitude, st.sampled_from([float("nan"), float("inf"), -float("inf"), -1e30, -1.0]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(1, 12), st.integers(1, 24), st.integers(1, 8), st.integers(0, 2**32 - 1),
       st.lists(_texel, min_size=1, max_size=6), st.sampled_from(['AUTO', 'HANNING', 'LANCZOS', 'NONE']),
       st.integers(1, 24))
def test_property_extreme_maps_relight_finite_and_non_negative(ext, H, W, order, seed, specials, mode, nv):
    """Random maps with magnitudes from 1e-30 to 1e30 (mixed, with NaN/Inf/negative
    texels), sanitized, projected, deringed on the diffuse response, relit on random
    (shadowed and unshadowed) transfer of random normals, then clamped: always
    finite and >= 0, and unshadowed relit needs no clamping in AUTO mode."""
    dering_for_diffuse = module(ext, "core.dering").dering_for_diffuse
    rng = np.random.default_rng(seed)
    exps = rng.uniform(-30, 30, size=(H, W, 3))
    img = (10.0 ** exps) * (rng.random((H, W, 3)) < 0.7)
    flat = img.reshape(-1)
    for k, v in enumerate(specials):
        flat[rng.integers(flat.size)] = v
    clean, counts = hdri.sanitize(img)
    assert np.all(np.isfinite(clean)) and clean.min() >= 0.0
    c = projection.project_equirect(clean, order, downsample=False)
    assert np.all(np.isfinite(c))
    lighting, info = dering_for_diffuse(c, mode)
    assert np.all(np.isfinite(lighting))
    normals = rng.normal(size=(nv, 3))
    normals[rng.random(nv) < 0.1] = 0.0                      # a few vertices without a normal
    t_un = transfer.unshadowed_transfer(normals, order)
    h = rng.uniform(-1, 1)

    def halfspace(dirs):
        return dirs[..., 2] < h
    from core.sampling import vertex_seeds
    t_sh = transfer.shadowed_transfer(normals, order, 8, halfspace, vertex_seeds(seed, np.arange(nv)),
                                      lighting).transfer
    for t in (t_un, t_sh, t_sh.astype(np.float32)):
        out, clamped = core_relight.clamp_negative(core_relight.relight(t, lighting, rng.uniform(0, 1, 3)))
        assert np.all(np.isfinite(out)) and out.min() >= 0.0
    if mode == 'AUTO':
        raw = core_relight.relight(t_un, lighting).astype(np.float64)
        scale = max(np.abs(c[0]).max() / SQRT4PI, 1e-300)
        assert raw.min() >= -1e-9 * scale, (raw.min(), scale)
