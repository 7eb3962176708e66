"""The transfer denoiser (core/denoise.py; issue 25) on a synthetic surface with an
exact reference (test_core_transfer.ref_halfspace): it removes noise where the
occlusion varies smoothly, stops at a shadow edge and at a crease, and its noise
model and graph are checked against independent computations."""
import numpy as np
import pytest

from test_core_transfer import ref_halfspace

from core import denoise, sampling, transfer

ORDER = 4
N0 = np.array([0.3, 0.0, 0.954])
N0 = N0 / np.linalg.norm(N0)


def _grid(n):
    """An n x n grid of elements on [0, 1]^2 with its triangles."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    pos = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return pos, tris


def _horizon(x):
    """The occluder: the sky is visible where w.z >= h(x); smooth, with a step at x = 0.5."""
    return np.where(x < 0.5, -0.2 + 0.4 * x, 0.65)


def _bake(pos, normals, rays, seed):
    h = _horizon(pos[:, 0])
    res = transfer.shadowed_transfer(normals, ORDER, rays, lambda dirs: dirs[..., 2] < h[:, None],
                                     sampling.vertex_seeds(seed, np.arange(len(pos))))
    return res


def _exact(pos, normal):
    hs = _horizon(pos[:, 0])
    table = {v: ref_halfspace(normal, v, ORDER) for v in np.unique(hs)}
    return np.array([table[v] for v in hs])


def _filter(pos, tris, normals, res, rays, **kw):
    tu = transfer.unshadowed_transfer(normals, ORDER)
    var = denoise.transfer_variance(denoise.visible_fraction(res.transfer), rays, ORDER)
    return denoise.denoise(res.transfer, tu, var, denoise.element_edges(tris, len(pos)), pos, normals, **kw)


@pytest.fixture(scope="module")
def surface():
    pos, tris = _grid(41)
    normals = np.tile(N0, (len(pos), 1))
    return pos, tris, normals, _exact(pos, N0)


def test_element_edges_are_the_triangles_edges_once():
    tris = np.array([[0, 1, 2], [2, 1, 3], [3, 4, 2], [4, 4, 2]])
    brute = {tuple(sorted((int(t[a]), int(t[b])))) for t in tris for a, b in ((0, 1), (1, 2), (2, 0))
             if t[a] != t[b]}
    got = denoise.element_edges(tris, 5)
    assert {tuple(e) for e in got.tolist()} == brute and len(got) == len(brute)
    assert (got[:, 0] < got[:, 1]).all()


def test_visible_fraction_is_read_exactly_from_the_transfer(surface):
    pos, tris, normals, _ = surface
    res = _bake(pos, normals, 64, 1)
    assert np.allclose(denoise.visible_fraction(res.transfer), 1.0 - res.occluded_fraction, atol=1e-12)


def test_transfer_variance_bounds_the_iid_noise(surface):
    """With iid rays (no low-discrepancy calibration) the closed form is the
    expected squared transfer error up to the covariance term it leaves out."""
    pos, _, normals, exact = surface
    rows = np.flatnonzero(pos[:, 0] < 0.45)[::7]
    h = _horizon(pos[rows, 0])
    errs = []
    for seed in range(24):
        res = transfer.shadowed_transfer(normals[rows], ORDER, 64, lambda d: d[..., 2] < h[:, None],
                                         sampling.vertex_seeds(seed, rows), sampler="random")
        errs.append(((res.transfer - exact[rows]) ** 2).sum(axis=1))
    measured = np.mean(errs)
    v = denoise.visible_fraction(exact[rows])
    model = denoise.transfer_variance(v, 64, ORDER, sampler="random").mean()
    assert 0.6 * model <= measured <= 1.1 * model, (measured, model)


def test_filter_removes_noise_and_stops_at_the_shadow_edge(surface):
    pos, tris, normals, exact = surface
    res = _bake(pos, normals, 64, 3)
    filtered, filt = _filter(pos, tris, normals, res, 64)
    err_raw = ((res.transfer - exact) ** 2).sum(axis=1)
    err_f = ((filtered - exact) ** 2).sum(axis=1)
    spacing = 1.0 / 40
    smooth = pos[:, 0] < 0.5 - 2.5 * spacing
    edge = np.abs(pos[:, 0] - 0.5) < 1.5 * spacing
    # Where the occlusion varies smoothly, most of the noise is gone (measured: 0.31-0.35
    # of the squared error left over seeds 3-5; 0.71-0.77 with the edge stop on the
    # raw values instead of the one-ring guide).
    assert err_f[smooth].mean() < 0.5 * err_raw[smooth].mean(), (err_f[smooth].mean(), err_raw[smooth].mean())
    # At the step the filter does not smear one side into the other ...
    assert err_f[edge].mean() < 1.2 * err_raw[edge].mean(), (err_f[edge].mean(), err_raw[edge].mean())
    # ... which it would without the edge stop (so the check above can fail).
    blurred, _ = _filter(pos, tris, normals, res, 64, strength=1e6)
    err_b = ((blurred - exact) ** 2).sum(axis=1)
    assert err_b[edge].mean() > 3.0 * err_raw[edge].mean()
    summary = filt.summary()
    assert summary["elements_changed"] > 0 and 0.0 < summary["mean_variance_ratio"] < 1.0
    # The passes are linear: apply() repeats them on the occluded part itself.
    tu = transfer.unshadowed_transfer(normals, ORDER)
    assert np.allclose(denoise.apply(filt, res.transfer - tu) + tu, filtered, atol=1e-12)


def test_no_mixing_across_a_crease_or_from_kept_elements(surface):
    pos, tris, _, _ = surface
    n = len(pos)
    normals = np.tile(N0, (n, 1))
    right = pos[:, 1] > 0.5
    normals[right] = [0.954, 0.0, 0.3]          # a crease along y = 0.5 (72 degrees)
    res = transfer.shadowed_transfer(normals, ORDER, 32, lambda d: d[..., 2] < 0.1,
                                     sampling.vertex_seeds(5, np.arange(n)))
    keep = pos[:, 0] > 0.8
    filtered, filt = _filter(pos, tris, normals, res, 32, keep=keep)
    dst, src, w, changed, _ = filt.passes[0]
    assert not (w[right[dst] != right[src]] > 0).any()
    assert not (w[keep[src] | keep[dst]] > 0).any()
    assert np.array_equal(filtered[keep], res.transfer[keep])
    # Elements whose rays all agreed keep their value.
    agree = (res.occluded_fraction == 0) | (res.occluded_fraction == 1)
    assert np.array_equal(filtered[agree], res.transfer[agree])


def test_calibration_measures_the_real_noise(surface):
    """Replicates of the same elements give the real noise over the model's: the
    same figure as the error against the exact transfer does."""
    pos, _, normals, exact = surface
    rows = np.flatnonzero(pos[:, 0] < 0.45)[::3]
    h = _horizon(pos[rows, 0])
    reps = np.stack([transfer.shadowed_transfer(normals[rows], ORDER, 64, lambda d: d[..., 2] < h[:, None],
                                                sampling.vertex_seeds(seed, rows)).transfer
                     for seed in range(6)])
    got = denoise.measured_calibration(reps[:3], 64, ORDER)
    real = ((reps - exact[rows]) ** 2).sum(axis=2).mean()
    model = denoise.transfer_variance(denoise.visible_fraction(exact[rows]), 64, ORDER).mean()
    assert got == pytest.approx(real / model, rel=0.35), (got, real / model)
    assert denoise.measured_calibration(reps[:1], 64, ORDER) is None


def _gate_case(n, rays, full, slope, seed=7):
    """A grid whose occluder's horizon rises by ``slope`` across it: the filter of
    ``rays`` rays and its gate against ``full`` rays, and the errors both make."""
    pos, tris = _grid(n)
    normals = np.tile(N0, (len(pos), 1))
    hs = -0.5 + slope * pos[:, 0]
    table = {v: ref_halfspace(N0, v, ORDER) for v in np.unique(hs)}
    exact = np.array([table[v] for v in hs])

    def bake(r, s):
        return transfer.shadowed_transfer(normals, ORDER, r, lambda d: d[..., 2] < hs[:, None],
                                          sampling.vertex_seeds(s, np.arange(len(pos)))).transfer
    few, many = bake(rays, seed), bake(full, seed + 1)
    tu = transfer.unshadowed_transfer(normals, ORDER)
    var = denoise.transfer_variance(denoise.visible_fraction(few), rays, ORDER)
    noisy = np.flatnonzero(var > 0)[::2]        # the bake's calibration: replicates there
    reps = np.stack([few[noisy], bake(rays, seed + 2)[noisy], bake(rays, seed + 3)[noisy]])
    cal = denoise.measured_calibration(reps, rays, ORDER)
    filtered, filt = denoise.denoise(few, tu, var, denoise.element_edges(tris, len(pos)), pos, normals,
                                     calibration=cal)
    ok, detail = denoise.gate(few, filtered, filt, var,
                              denoise.transfer_variance(denoise.visible_fraction(few), full, ORDER), ORDER,
                              band_calibration=denoise.measured_calibration(reps, rays, ORDER, by_band=True))
    err = lambda t: ((t - exact)[:, :1] ** 2).mean()         # noqa: E731  (band 0: the constant world)
    return ok, detail, err(filtered), err(many)


def test_gate_passes_where_the_filter_pays_and_fails_where_its_bias_wins():
    # A fine grid under a gentle slope: the filter of 32 rays beats 64 plain rays.
    ok, detail, filtered, full = _gate_case(41, 32, 64, 0.4)
    assert filtered < full and ok, detail
    # A coarse grid under a steep slope (neighbours truly differ): it does not.
    ok, detail, filtered, full = _gate_case(11, 128, 256, 1.0)
    assert filtered > full and not ok, detail


# --------------------------------------------------------------------------
# the denoised bake (bake/denoised.py), in Blender


@pytest.fixture
def bake_scene(ext):
    import bpy
    from blender_helpers import module, select_only
    demo = module(ext, "demo_scene")
    bpy.ops.wm.read_homefile(use_empty=True)
    objs = list(demo.suzanne_over_plane(2, grid=60))    # bench_vs_cycles' courtyard scene
    demo.make_world(bpy.context.scene, demo.bundled_hdri("courtyard"))
    select_only(bpy.context, objs)
    return bpy.context, objs


def test_denoised_bake_against_every_ray_under_other_worlds(ext, bake_scene):
    """Each object is either filtered (half the rays; then, relit under other worlds
    against a dense reference, within 10% of the error of every ray) or, where the
    gate says the filter loses, baked with every ray exactly as without it.  (Here
    the ground is filtered and Suzanne, coarse for its shadows, is not.)"""
    import bpy
    from blender_helpers import module
    J, S, W, demo = (module(ext, n) for n in ("job", "settings", "world", "demo_scene"))
    context, objs = bake_scene

    def bake(**kw):
        job = J.BakeJob(context, objs, S.BakeSettings(order=5, suns='OFF', skip_unchanged=False, **kw))
        rep = job.run()
        return {o.name: job.results[o.name] for o in objs}, {o["name"]: o for o in rep["objects"]}

    ref, _ = bake(rays=1024, early_stop=False, seed=5)
    plain, plain_rep = bake(rays=256)
    dn, dn_rep = bake(rays=256, denoise=True)
    every, every_rep = bake(rays=256, denoise=True, early_stop=False)      # --all-rays: no filter
    all_rays, all_rep = bake(rays=256, early_stop=False)    # (the default stops early: issue 25)
    for name in plain:
        assert "denoise" not in every_rep[name]
        assert np.array_equal(every[name].transfer, all_rays[name].transfer)
        assert dn[name].fingerprint not in (every[name].fingerprint, plain[name].fingerprint)
    used = {n: o["denoise"]["used"] for n, o in dn_rep.items()}
    assert set(used) == set(plain)
    for name, on in used.items():
        if not on:
            assert np.array_equal(dn[name].transfer, plain[name].transfer)
            continue
        d = dn_rep[name]["denoise"]
        assert d["rays_cast_per_element"] == 128 and dn_rep[name]["rays_cast"] < all_rep[name]["rays_cast"]
        assert dn_rep[name]["rays"] == 256
    for world in ("sunset", "studio"):
        demo.make_world(bpy.context.scene, demo.bundled_hdri(world), rotation=(0.3, 0.0, 1.1))
        lig = W.world_lighting(bpy.context.scene, 5, dering='NONE')[0]
        for name in used:
            r = ref[name].transfer @ lig
            err = {k: np.sqrt(np.mean((t[name].transfer @ lig - r) ** 2) / np.mean(r ** 2))
                   for k, t in (("plain", plain), ("denoised", dn))}
            print(world, name, used[name], err)
            assert err["denoised"] <= 1.1 * err["plain"] + 1e-4, (world, name, err)
    assert any(used.values()), used
