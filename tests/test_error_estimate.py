"""The error estimate every bake reports, against the error it actually makes.

The measured error is core.error.rel_rmse of the stored relit colours against
the exact per-vertex reference (evaluation/references.exact_reference:
one visibility ray per texel, no SH), which holds SH truncation and ray noise
but not Cycles' own geometry floor.  The estimate (estimate.estimate_error,
core.error.replicate_error / combine) must be within a factor of 2 of it, per
object, on every scene below.

Measured with this file's settings (2-core machine, bpy 5.3.1; deterministic:
fixed seeds), estimate / measured per object:

    scene                               setting              Suzanne  Ground  Sphere
    sphere, forest (no occlusion)       UNSHADOWED order 3                     0.98
    Suzanne over plane, constant world  order 3, 16 rays      0.99     0.97
      (pure ray noise)
    Suzanne over plane, sunrise (sun)   order 3, 64 rays      1.05     1.33
    Suzanne over plane, forest          order 5, 256 rays     1.28     0.99
    Suzanne (subdivided twice) over a   order 5, 256 rays,    1.02     1.14
      60x60 plane, courtyard            --denoise (the ground filtered)

Over six estimate seeds (the subset and the replicates' randomisation) on these
scenes at orders 3-8 and 16-256 rays the ratio stayed within 0.65-1.30.
The estimate it replaced (iid standard error, truncation of the unshadowed
transfer) was 2.3x too high on the constant world (ray noise of low-discrepancy
rays) and 0.45x too low under sunrise (truncation through the shadows).
"""
import importlib

import numpy as np
import pytest

from core import error as E

# --------------------------------------------------------------------------
# core: replicate_error / combine / pool on synthetic data (no Blender)


def _synthetic(k, s, n_full, noise_scale, rng):
    """K noisy replicates of S transfer vectors with a known mean and spread."""
    mean = rng.normal(size=(s, n_full)) * np.linspace(1.0, 0.2, n_full)
    mean[:, 0] += 3.0
    reps = mean[None] + noise_scale * rng.normal(size=(k, s, n_full))
    return mean, reps


def test_replicate_error_is_unbiased_on_synthetic_replicates():
    rng = np.random.default_rng(1)
    order, order_full = 2, 4
    n, nf = order * order, order_full * order_full
    lighting_full = rng.normal(size=(nf, 3))
    lighting = lighting_full[:n] * 0.9          # a "deringed" low-order part
    k, s, sigma = 4, 4000, 0.05
    mean, reps = _synthetic(k, s, nf, sigma, rng)
    out = E.replicate_error(reps, lighting, lighting_full, clamp=False)
    # truth: relit = T . L / pi; the noise of the cut relit is sigma^2 |L[:n]|^2 / pi^2 per channel
    noise_true = np.mean(sigma ** 2 * (lighting ** 2).sum(axis=0)) / np.pi ** 2
    d_true = (mean @ lighting_full - mean[:, :n] @ lighting) / np.pi
    ref_true = (mean @ lighting_full) / np.pi
    assert out["noise"] == pytest.approx(noise_true, rel=0.05)
    assert out["truncation"] == pytest.approx(np.mean(d_true ** 2), rel=0.05)
    assert out["reference"] == pytest.approx(np.mean(ref_true ** 2), rel=0.01)


def test_truncation_square_is_bias_corrected():
    """Where the cut part is pure noise (zero mean), the corrected truncation is
    about 0, while the plain mean of squares would be the noise over K."""
    rng = np.random.default_rng(2)
    nf, n = 9, 4
    lighting_full = np.zeros((nf, 3))
    lighting_full[n:] = 1.0
    lighting_full[:n] = 0.5
    mean = np.zeros((3000, nf))
    mean[:, 0] = 1.0                             # no energy beyond band 1
    reps = mean[None] + 0.3 * rng.normal(size=(2, 3000, nf))
    out = E.replicate_error(reps, lighting_full[:n], lighting_full, clamp=False)
    plain = np.mean((reps[:, :, n:] @ lighting_full[n:]).mean(axis=0) ** 2) / np.pi ** 2
    assert out["truncation"] < 0.05 * plain


def test_weights_count_a_vertex_as_often_as_its_weight():
    rng = np.random.default_rng(4)
    nf, n = 9, 4
    lighting_full = rng.normal(size=(nf, 3))
    reps = rng.normal(size=(3, 5, nf))
    control = rng.normal(size=(5, nf))
    std = np.abs(rng.normal(size=(3, 5, 3)))
    w = np.array([3.0, 1.0, 2.0, 1.0, 1.0])
    rows = np.repeat(np.arange(5), w.astype(int))
    a = E.replicate_error(reps, lighting_full[:n], lighting_full, control=control, noise_std=std, weights=w)
    b = E.replicate_error(reps[:, rows], lighting_full[:n], lighting_full, control=control[rows],
                          noise_std=std[:, rows])
    assert a == pytest.approx(b, rel=1e-12)


def test_combine_control_variate_and_ratio():
    sub = {"noise": 4.0, "truncation": 9.0, "reference": 100.0, "bake": 96.0,
           "control": 5.0, "noise_std": 16.0}
    est = E.combine(sub, bake_ms=96.0, control_ms=7.0, noise_std_ms=8.0)
    assert est["level"] == pytest.approx(10.0)
    assert est["truncation"] == pytest.approx(np.sqrt(7.0 + 9.0 - 5.0) / 10.0)
    assert est["noise"] == pytest.approx(np.sqrt(8.0 * 4.0 / 16.0) / 10.0)
    assert est["total"] == pytest.approx(np.hypot(est["noise"], est["truncation"]))
    # without the bake's own standard errors: the subset's noise
    assert E.combine(sub, 96.0)["noise"] == pytest.approx(0.2)


def test_pool_matches_rel_rmse_of_concatenated_objects():
    rng = np.random.default_rng(3)
    refs = [rng.uniform(0.5, 2.0, size=(n, 3)) * s for n, s in ((300, 1.0), (50, 3.0))]
    errs = [rng.normal(size=r.shape) * e for r, e in zip(refs, (0.05, 0.2))]
    ests = []
    for r, e in zip(refs, errs):
        level = np.sqrt(np.mean(r ** 2))
        ests.append({"noise": np.sqrt(np.mean(e ** 2)) / level, "truncation": 0.0, "level": level})
    pooled = E.pool(ests, [len(r) for r in refs])
    measured = E.rel_rmse(np.concatenate([r + e for r, e in zip(refs, errs)]), np.concatenate(refs))
    assert pooled["total"] == pytest.approx(measured, rel=1e-9)


def test_replicate_error_rejects_bad_shapes():
    with pytest.raises(ValueError):
        E.replicate_error(np.zeros((1, 3, 4)), np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        E.replicate_error(np.zeros((2, 3, 4)), np.zeros((9, 3)), np.zeros((4, 3)))


# --------------------------------------------------------------------------
# bakes against the exact reference

RESOLUTION = (32, 64)


@pytest.fixture(scope="module")
def mods(ext):
    name = ext.__name__
    return {k: importlib.import_module(f"{name}.{p}") for k, p in (
        ("refs", "evaluation.references"), ("demo", "evaluation.demo_scene"),
        ("job", "bake.job"), ("settings", "bake.settings"), ("error", "core.error"))}


def _world(scene, demo, hdri):
    if hdri == "constant":
        from blender_helpers import constant_world
        constant_world(scene, (1.0, 1.0, 1.0))
    else:
        demo.make_world(scene, demo.bundled_hdri(hdri), rotation=(0.0, 0.0, 0.6))


def _suzanne_over_plane(bpy, demo):
    return list(demo.suzanne_over_plane())


def _suzanne_over_fine_plane(bpy, demo):
    return list(demo.suzanne_over_plane(2, grid=60))     # a ground the denoiser's gate lets it filter


def _sphere(bpy, demo):
    from blender_helpers import uv_sphere
    return [uv_sphere(color=(0.9, 0.9, 0.9))]


SCENES = {
    # id: (world, geometry, mode, order, rays)
    "sphere-forest-unshadowed": ("forest", _sphere, 'UNSHADOWED', 3, 1),
    "suzanne-constant-noise": ("constant", _suzanne_over_plane, 'SHADOWED', 3, 16),
    "suzanne-sunrise-shadowed-truncation": ("sunrise", _suzanne_over_plane, 'SHADOWED', 3, 64),
    "suzanne-forest": ("forest", _suzanne_over_plane, 'SHADOWED', 5, 256),
    # Denoised (bake/denoised.py: 128 of the 256 rays, then the filter, on the ground
    # the gate lets through; Suzanne casts every ray): the estimate carries the noise
    # through the filter and adds its bias.
    "suzanne-courtyard-denoised": ("courtyard", _suzanne_over_fine_plane, 'SHADOWED', 5, 256, {"denoise": True}),
}


@pytest.mark.parametrize("scene_id", list(SCENES))
def test_estimate_within_a_factor_of_two_of_the_measured_error(ext, mods, scene_id):
    import bpy
    from blender_helpers import select_only
    hdri, geometry, mode, order, rays, *extra = SCENES[scene_id]
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    _world(scene, mods["demo"], hdri)
    objects = geometry(bpy, mods["demo"])
    exact = mods["refs"].exact_reference(scene, objects, resolution=RESOLUTION, with_color=True)
    select_only(bpy.context, objects)
    settings = mods["settings"].BakeSettings(mode=mode, order=order, rays=rays, **(extra[0] if extra else {}))
    if hasattr(settings, "suns"):
        settings.suns = 'OFF'           # plain SH: the suns stay in the SH (sun-aware has its own estimate)
    job = mods["job"].BakeJob(bpy.context, objects, settings)
    report = job.run()
    ratios = {}
    for o in report["objects"]:
        measured = mods["error"].rel_rmse(job.results[o["name"]].relit, exact[o["name"]])
        est = o["error_estimate"]
        assert set(est) >= {"noise", "truncation", "total"}
        assert est["total"] == pytest.approx(np.hypot(est["noise"], est["truncation"]))
        detail = o["error_estimate_detail"]
        assert detail["method"] == ("analytic" if mode == 'UNSHADOWED' else "replicates")
        assert o["seconds"]["error_estimate"] >= 0.0
        if extra:
            assert "denoise" in o
            print(f"{scene_id} {o['name']}: denoise used {o['denoise']['used']}")
        ratios[o["name"]] = est["total"] / measured
        print(f"{scene_id} {o['name']}: measured {measured:.4f}, estimate {est['total']:.4f} "
              f"(noise {est['noise']:.4f}, truncation {est['truncation']:.4f}), "
              f"ratio {ratios[o['name']]:.2f}, estimate rays {detail['rays_cast']}")
    for name, ratio in ratios.items():
        assert 0.5 <= ratio <= 2.0, f"{scene_id}/{name}: estimate/measured = {ratio:.2f}"
