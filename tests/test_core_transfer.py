"""core.transfer and core.relight: zonal factors, unshadowed and shadowed transfer,
relighting.

The independent reference for the shadowed transfer is a numerical integral of
``[w.z >= h] max(N.w, 0) Y_i(w)`` over the sphere that knows nothing about SH
projection: the outer integral runs over z = w.z from h to 1, split where the
clamped cosine's arc changes shape (z = +-|N_xy|) and smoothed at the ends by a
smoothstep substitution; the inner integral over the azimuth covers exactly the
arc where N.w > 0 with Gauss-Legendre nodes (the integrand is smooth there).  It
is checked against scipy's adaptive quad_vec below, and with h = -1 it is the
brute-force reference of the unshadowed transfer.
"""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import quad, quad_vec
from scipy.special import eval_legendre

from core import sampling as S
from core.relight import clamp_negative, relight
from core.sh import eval_sh
from core.transfer import (
    LD_STD_CALIBRATION,
    ShadowedResult,
    clamped_cosine_zonal,
    shadowed_transfer,
    unshadowed_transfer,
)

# --- the reference integral --------------------------------------------------------

_ZX, _ZW = np.polynomial.legendre.leggauss(64)
_ZT, _ZTW = 0.5 * (_ZX + 1.0), 0.5 * _ZW
_PX, _PW = np.polynomial.legendre.leggauss(48)


def _arc(N, z):
    """Half-width of the azimuth arc where N.w > 0 on the circle w.z = z."""
    rho = np.hypot(N[0], N[1])
    s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(rho * s > 0, -N[2] * z / (rho * s), np.where(N[2] * z > 0, -2.0, 2.0))
    return np.arccos(np.clip(c, -1.0, 1.0)), s


def _circle_dirs(N, z, al, s, x, w):
    phi = np.arctan2(N[1], N[0]) + al[..., None] * x
    d = np.stack([s[..., None] * np.cos(phi), s[..., None] * np.sin(phi),
                  np.broadcast_to(z[..., None], phi.shape)], -1)
    return d, al[..., None] * w


def ref_halfspace(N, h, order):
    """integral over {w.z >= h} of max(N.w, 0) Y(w) dw; N unit."""
    N = np.asarray(N, float) / np.linalg.norm(N)
    rho = np.hypot(N[0], N[1])
    lo = max(h, -1.0)
    edges = [lo] + sorted(p for p in (-rho, rho) if lo < p < 1.0) + [1.0]
    total = np.zeros(order * order)
    for a, b in zip(edges[:-1], edges[1:]):
        z = a + (b - a) * (3 * _ZT ** 2 - 2 * _ZT ** 3)
        dz = (b - a) * (6 * _ZT - 6 * _ZT ** 2) * _ZTW
        al, s = _arc(N, z)
        d, w = _circle_dirs(N, z, al, s, _PX, _PW)
        f = np.maximum(d @ N, 0.0) * w * dz[:, None]
        total += np.einsum("ij,ijk->k", f, eval_sh(d, order))
    return total


def ref_quad_vec(N, h, order):
    """The same integral by scipy's adaptive quad_vec (slow; cross-check only)."""
    N = np.asarray(N, float) / np.linalg.norm(N)
    rho = np.hypot(N[0], N[1])

    def inner(z):
        al, s = _arc(N, np.array([z]))
        d, w = _circle_dirs(N, np.array([z]), al, s, _PX, _PW)
        return (np.maximum(d @ N, 0.0) * w)[0] @ eval_sh(d[0], order)

    lo = max(h, -1.0)
    pts = [p for p in (-rho, rho) if lo < p < 1.0]
    return quad_vec(inner, lo, 1.0, epsabs=1e-13, epsrel=1e-12, points=pts or None, limit=400)[0]


def _random_unit(rng, k):
    n = rng.normal(size=(k, 3))
    return n / np.linalg.norm(n, axis=1)[:, None]


def _halfspace(h):
    """Occlusion callback: blocks every direction with w.z < h (h scalar or per row)."""
    h = np.asarray(h, float)

    def occluded(dirs):
        hh = h[:, None] if h.ndim else h
        return dirs[..., 2] < hh
    return occluded


@pytest.fixture(scope="module")
def scene():
    """120 random normals, each with its own horizontal occluding plane, and their
    reference transfer at order 5."""
    rng = np.random.default_rng(20240601)
    k = 120
    normals = _random_unit(rng, k)
    h = rng.uniform(-0.7, 0.7, k)
    ref = np.array([ref_halfspace(normals[i], h[i], 5) for i in range(k)])
    band = np.repeat(np.arange(5), 2 * np.arange(5) + 1)
    lighting = rng.normal(size=(25, 3)) / (1.0 + band[:, None]) ** 1.5
    lighting[0] += 2.0
    return normals, h, ref, lighting


# --- clamped cosine zonal factors ----------------------------------------------------

def test_zonal_known_values():
    a = clamped_cosine_zonal(8)
    pi = np.pi
    np.testing.assert_allclose(a, [pi, 2 * pi / 3, pi / 4, 0, -pi / 24, 0, pi / 64, 0], rtol=1e-15, atol=0)
    z = a[:3] * np.sqrt((2 * np.arange(3) + 1) / (4 * pi))
    np.testing.assert_allclose(z, [0.886227, 1.023327, 0.495416], atol=6e-7)


def test_zonal_matches_quadrature_to_l20():
    a = clamped_cosine_zonal(21)
    for l in range(21):
        ref = 2 * np.pi * quad(lambda t: max(t, 0.0) * eval_legendre(l, t), -1.0, 1.0,
                               points=[0.0], epsabs=1e-14, epsrel=1e-12, limit=200)[0]
        assert abs(a[l] - ref) <= 1e-10 * abs(ref) + 1e-13, (l, a[l], ref)


def test_zonal_high_order_finite_and_accurate():
    a = clamped_cosine_zonal(201)          # bands 0..200, past sh.MAX_ORDER
    assert np.all(np.isfinite(a))
    assert np.all(a[3::2] == 0.0)
    assert np.all(a[2::2] != 0.0)
    np.testing.assert_array_equal(np.sign(a[2::4]), 1.0)
    np.testing.assert_array_equal(np.sign(a[4::4]), -1.0)
    # l = 100: t P_100(t) is a polynomial of degree 101, which 80-node Gauss-Legendre
    # on [0, 1] integrates exactly; adaptive quad agrees.
    x, w = np.polynomial.legendre.leggauss(80)
    t = 0.5 * (x + 1.0)
    exact = 2 * np.pi * 0.5 * np.sum(w * t * eval_legendre(100, t))
    assert abs(a[100] - exact) <= 1e-10 * abs(exact)
    q = 2 * np.pi * quad(lambda t: t * eval_legendre(100, t), 0.0, 1.0,
                         epsabs=1e-15, epsrel=1e-10, limit=2000)[0]
    assert abs(a[100] - q) <= 1e-8 * abs(q)
    # l = 200: asymptotics of c_l = binom(l, l/2) / 2^l, A_l = 2 pi (-1)^(l/2+1) c_l / ((l+2)(l-1))
    l = 200
    c = a[l] * (l + 2) * (l - 1) / (2 * np.pi) * (-1) ** (l // 2 + 1)
    asym = np.sqrt(2 / (np.pi * l)) * (1 - 1 / (4 * l) + 1 / (32 * l * l))
    assert abs(c / asym - 1) < 1e-6


def test_zonal_bad_order():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError):
            clamped_cosine_zonal(bad)


# --- unshadowed transfer -------------------------------------------------------------

def test_unshadowed_under_y00_and_uniform_sky():
    """Lighting Y_0^0 (coefficient 1): T_00 = A_0 Y_00 = pi / (2 sqrt(pi)), so the white
    relit value is A_0 Y_00 / pi = 1 / (2 sqrt(pi)) for every normal.  A uniform sky of
    radiance 1 has L_00 = 4 pi Y_00 = 2 sqrt(pi) and relights to exactly 1."""
    rng = np.random.default_rng(1)
    normals = np.vstack([_random_unit(rng, 20) * rng.uniform(0.1, 10, (20, 1)), [[0, 0, 1], [0, 0, -1]]])
    t = unshadowed_transfer(normals, 4)
    lig = np.zeros((16, 3))
    lig[0] = 1.0
    np.testing.assert_allclose(relight(t, lig), 0.5 / np.sqrt(np.pi), rtol=1e-6)
    lig[0] = 2.0 * np.sqrt(np.pi)
    np.testing.assert_allclose(relight(t, lig), 1.0, rtol=1e-6)


def test_unshadowed_under_y10():
    """Lighting Y_1^0: relit = A_1 Y_10(N) / pi = (2/3) sqrt(3 / (4 pi)) N_z."""
    normals = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [0, 0.6, 0.8]])
    lig = np.zeros((4, 3))
    lig[2] = 1.0
    got = relight(unshadowed_transfer(normals, 2), lig)
    want = (2 / 3) * np.sqrt(3 / (4 * np.pi)) * normals[:, 2]
    np.testing.assert_allclose(got, np.repeat(want[:, None], 3, 1), rtol=1e-6, atol=1e-8)


def test_reference_integrator_agrees_with_adaptive_quad():
    for N, h in [((0.3, -0.5, 0.81), 0.2), ((1.0, 0.0, 0.0), -1.0), ((0.0, 0.2, -0.9), -0.4)]:
        N = np.array(N) / np.linalg.norm(N)
        np.testing.assert_allclose(ref_halfspace(N, h, 4), ref_quad_vec(N, h, 4), atol=1e-11)


def test_unshadowed_matches_numerical_integration():
    rng = np.random.default_rng(2)
    normals = np.vstack([_random_unit(rng, 12), np.eye(3), -np.eye(3)])
    got = unshadowed_transfer(normals, 8)
    ref = np.array([ref_halfspace(n, -1.0, 8) for n in normals])
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_unshadowed_zero_invalid_and_scaled_normals():
    n = np.array([[0.0, 0, 0], [np.nan, 0, 1], [np.inf, 0, 0], [0, 3e-320, 0], [0, 1e300, 0], [0, 1, 0]])
    t = unshadowed_transfer(n, 3)
    assert t.shape == (6, 9) and t.dtype == np.float64
    np.testing.assert_array_equal(t[:3], 0.0)
    np.testing.assert_allclose(t[3], t[5], rtol=1e-15)
    np.testing.assert_allclose(t[4], t[5], rtol=1e-15)


# --- shadowed transfer ---------------------------------------------------------------

def test_nothing_occluded_is_exactly_unshadowed(scene):
    normals, _, _, lighting = scene
    seeds = S.vertex_seeds(1, np.arange(len(normals)))
    for sampler in S.SAMPLERS:
        res = shadowed_transfer(normals, 5, 300, lambda d: np.zeros(d.shape[:2], bool), seeds, lighting,
                                sampler=sampler)
        assert isinstance(res, ShadowedResult)
        np.testing.assert_array_equal(res.transfer, unshadowed_transfer(normals, 5))
        np.testing.assert_array_equal(res.occluded_fraction, 0.0)
        np.testing.assert_array_equal(res.relit_std, 0.0)
        assert res.rays_cast == 300 * len(normals)


def test_everything_occluded_is_zero(scene):
    normals, _, _, lighting = scene
    seeds = S.vertex_seeds(1, np.arange(len(normals)))
    res = shadowed_transfer(normals, 5, 300, lambda d: np.ones(d.shape[:2], bool), seeds, lighting)
    np.testing.assert_array_equal(res.transfer, 0.0)
    np.testing.assert_array_equal(res.occluded_fraction, 1.0)
    np.testing.assert_array_equal(res.relit_std, 0.0)


def _rel_rms(res, ref):
    return np.sqrt(np.mean((res.transfer - ref) ** 2)) / np.sqrt(np.mean(ref ** 2))


def test_error_falls_with_rays(scene):
    normals, h, ref, _ = scene
    seeds = S.vertex_seeds(7, np.arange(len(normals)))
    err = {}
    for sampler in S.SAMPLERS:
        for rays in (64, 1024):
            res = shadowed_transfer(normals, 5, rays, _halfspace(h), seeds, sampler=sampler)
            err[sampler, rays] = _rel_rms(res, ref)
    # measured about 0.078 -> 0.0082 (ratio 9.5, ~ R^-0.8) and 0.21 -> 0.051 (ratio 4, R^-0.5)
    assert err["low_discrepancy", 64] / err["low_discrepancy", 1024] > 6.0, err
    assert err["random", 64] / err["random", 1024] > 2.5, err
    assert err["low_discrepancy", 1024] < 0.015, err
    assert err["random", 1024] > 3.0 * err["low_discrepancy", 1024], err


def test_estimator_unbiased():
    """Mean over many independent randomisations of one vertex -> the reference.
    The iid estimator (leave-one-out form) is unbiased; the low-discrepancy one has
    an O(1/R) bias, measured at 2-3% of its RMS error at R = 16."""
    N = np.array([0.3, 0.2, 0.9]) / np.linalg.norm([0.3, 0.2, 0.9])
    h, order, reps = 0.1, 3, 4000
    ref = ref_halfspace(N, h, order)
    normals = np.tile(N, (reps, 1))
    seeds = S.vertex_seeds(1, np.arange(reps))
    res = shadowed_transfer(normals, order, 8, _halfspace(h), seeds, sampler="random")
    se = res.transfer.std(axis=0) / np.sqrt(reps)
    assert np.all(np.abs(res.transfer.mean(axis=0) - ref) < 4 * se)
    res = shadowed_transfer(normals, order, 16, _halfspace(h), seeds)
    rms = np.sqrt(np.mean((res.transfer - ref) ** 2))
    assert np.max(np.abs(res.transfer.mean(axis=0) - ref)) < 0.08 * rms


def test_chunking_is_bit_identical(scene):
    normals, h, _, lighting = scene
    normals = normals[:41].copy()
    normals[[3, 20]] = 0.0                       # invalid normals mixed in
    h = h[:41]
    seeds = S.vertex_seeds(5, np.arange(41))
    for sampler in S.SAMPLERS:
        whole = shadowed_transfer(normals, 5, 700, _halfspace(h), seeds, lighting, sampler=sampler)
        parts = [shadowed_transfer(normals[a:b], 5, 700, _halfspace(h[a:b]), seeds[a:b], lighting,
                                   sampler=sampler)
                 for a, b in [(0, 1), (1, 6), (6, 19), (19, 41)]]
        for field in ("transfer", "relit_std", "occluded_fraction", "valid"):
            np.testing.assert_array_equal(np.concatenate([getattr(p, field) for p in parts]),
                                          getattr(whole, field))
        perm = np.random.default_rng(0).permutation(41)
        shuffled = shadowed_transfer(normals[perm], 5, 700, _halfspace(h[perm]), seeds[perm], lighting,
                                     sampler=sampler)
        np.testing.assert_array_equal(shuffled.transfer, whole.transfer[perm])
        # another ray batch only changes the order of the sums
        other = shadowed_transfer(normals, 5, 700, _halfspace(h), seeds, lighting, sampler=sampler,
                                  ray_batch=64)
        np.testing.assert_allclose(other.transfer, whole.transfer, rtol=0, atol=1e-13)


def test_relit_std_is_calibrated(scene):
    """relit_std is the iid standard error of (T . L) / pi.  For iid rays the real
    RMS error matches it (measured 1.02 at 256 rays); for low-discrepancy rays it
    is an upper bound, the real error being LD_STD_CALIBRATION[R] times it
    (measured 0.20 at 256 rays).  Asserted: iid within [0.8, 1.25], LD within a
    factor 1.5 of the documented factor, and below 1."""
    normals, h, ref, lighting = scene
    relit_ref = ref @ lighting / np.pi
    ratios = {}
    for sampler in S.SAMPLERS:
        errs, stds = [], []
        for rep in range(2):
            seeds = S.vertex_seeds(100 + rep, np.arange(len(normals)))
            res = shadowed_transfer(normals, 5, 256, _halfspace(h), seeds, lighting, sampler=sampler)
            errs.append(res.transfer @ lighting / np.pi - relit_ref)
            stds.append(res.relit_std)
        ratios[sampler] = np.sqrt(np.mean(np.square(errs))) / np.sqrt(np.mean(np.square(stds)))
    assert 0.8 < ratios["random"] < 1.25, ratios
    f = LD_STD_CALIBRATION[256]
    assert f / 1.5 < ratios["low_discrepancy"] < min(1.0, f * 1.5), ratios


def test_relit_std_matches_per_sample_formula():
    """White-box check of the sums: relit_std from the per-ray terms
    h_k = (vis_k - v) y_k, y_k = Y(w_k) . L, computed directly."""
    rng = np.random.default_rng(4)
    normals = _random_unit(rng, 6)
    h = rng.uniform(-0.5, 0.5, 6)
    seeds = S.vertex_seeds(3, np.arange(6))
    lig = rng.normal(size=(9, 3))
    for sampler, gen in [("low_discrepancy", S.cosine_hemisphere), ("random", S.random_cosine_hemisphere)]:
        rays = 50
        res = shadowed_transfer(normals, 3, rays, _halfspace(h), seeds, lig, sampler=sampler)
        d = gen(rays, normals, seeds)
        vis = ~(d[..., 2] < h[:, None])
        y = eval_sh(d, 3) @ lig                                      # (K, R, 3)
        v = vis.mean(axis=1)[:, None, None]
        hk = (vis[..., None] - v) * y
        denom = rays - 1 if sampler == "random" else rays
        std = hk.std(axis=1, ddof=1) / np.sqrt(rays) * rays / denom
        np.testing.assert_allclose(res.relit_std, std, rtol=1e-9, atol=1e-15)
        relit = v[:, 0] * (unshadowed_transfer(normals, 3) @ lig / np.pi) + hk.sum(axis=1) / denom
        np.testing.assert_allclose(res.transfer @ lig / np.pi, relit, rtol=1e-12, atol=1e-14)


def test_callback_contract_and_kept_samples():
    rng = np.random.default_rng(5)
    normals = _random_unit(rng, 9)
    normals[4] = 0.0
    h = rng.uniform(-0.5, 0.5, 9)
    seeds = S.vertex_seeds(8, np.arange(9))
    for sampler, gen in [("low_discrepancy", S.cosine_hemisphere), ("random", S.random_cosine_hemisphere)]:
        seen = []

        def occluded(dirs):
            seen.append(dirs.copy())
            return dirs[..., 2] < h[:, None]

        res = shadowed_transfer(normals, 3, 200, occluded, seeds, sampler=sampler, ray_batch=64,
                                keep_samples=True)
        assert [s.shape for s in seen] == [(9, 64, 3)] * 3 + [(9, 8, 3)]
        dirs = np.concatenate(seen, axis=1)
        assert np.all(np.isnan(dirs[4]))                           # no rays for the zero normal
        valid = np.arange(9) != 4
        np.testing.assert_array_equal(dirs[valid], gen(200, normals, seeds)[valid])
        np.testing.assert_array_equal(res.valid, valid)
        assert res.rays_cast == 8 * 200 and res.rays == 200
        np.testing.assert_array_equal(res.transfer[4], 0.0)
        assert res.occluded_fraction[4] == 0.0
        mask = dirs[..., 2] < h[:, None]
        mask[4] = False
        np.testing.assert_array_equal(res.occluded_mask, mask)
        np.testing.assert_array_equal(res.occluded_fraction[valid], mask[valid].mean(axis=1))


def test_all_invalid_normals_cast_nothing():
    def occluded(dirs):
        raise AssertionError("called")
    res = shadowed_transfer(np.zeros((3, 3)), 2, 16, occluded, np.arange(3, dtype=np.uint64), np.ones((4, 3)))
    np.testing.assert_array_equal(res.transfer, 0.0)
    np.testing.assert_array_equal(res.relit_std, 0.0)
    assert res.rays_cast == 0


def test_lighting_of_another_order_and_bad_arguments():
    rng = np.random.default_rng(6)
    normals = _random_unit(rng, 4)
    seeds = S.vertex_seeds(0, np.arange(4))
    occ = _halfspace(0.1)
    small = shadowed_transfer(normals, 4, 32, occ, seeds, rng.normal(size=(4, 3)))
    big = shadowed_transfer(normals, 4, 32, occ, seeds, rng.normal(size=(36, 3)))
    assert small.relit_std.shape == big.relit_std.shape == (4, 3)
    assert np.all(small.relit_std > 0)
    with pytest.raises(ValueError):
        shadowed_transfer(normals, 4, 32, lambda d: np.zeros((4, 1), bool), seeds)
    with pytest.raises(ValueError):
        shadowed_transfer(normals, 4, 32, occ, seeds, np.ones((5, 3)))
    with pytest.raises(ValueError):
        shadowed_transfer(normals, 4, 0, occ, seeds)
    with pytest.raises(ValueError):
        shadowed_transfer(normals, 4, 32, occ, seeds[:3])
    with pytest.raises(ValueError):
        shadowed_transfer(normals, 4, 32, occ, seeds, sampler="sobol")


# --- relight -------------------------------------------------------------------------

def test_relight_precision_and_dtype():
    rng = np.random.default_rng(7)
    t64 = rng.normal(size=(2000, 25))
    lig = rng.normal(size=(25, 3)) * 10.0
    ref = t64 @ lig / np.pi
    scale = np.abs(t64) @ np.abs(lig) / np.pi
    for t in (t64, t64.astype(np.float32)):
        out = relight(t, lig)
        assert out.dtype == np.float32 and out.shape == (2000, 3)
        exact = t.astype(np.float64) @ lig / np.pi
        assert np.max(np.abs(out - exact) / scale) < 1e-6
    np.testing.assert_allclose(relight(t64, lig), ref, rtol=1e-6, atol=1e-6 * scale.max())


def test_relight_common_bands_and_albedo():
    rng = np.random.default_rng(8)
    t = rng.normal(size=(50, 25))
    l9 = rng.normal(size=(9, 3))
    l36 = rng.normal(size=(36, 3))
    np.testing.assert_allclose(relight(t, l9), t[:, :9] @ l9 / np.pi, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(relight(t, l36), t @ l36[:25] / np.pi, rtol=1e-6, atol=1e-6)
    alb3 = np.array([0.2, 0.5, 0.9])
    albv = rng.uniform(0, 1, (50, 3))
    base = t @ l36[:25] / np.pi
    np.testing.assert_allclose(relight(t, l36, 0.5), 0.5 * base, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(relight(t, l36, alb3), alb3 * base, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(relight(t, l36, albv), albv * base, rtol=1e-6, atol=1e-6)
    for bad in [dict(transfer=t[:, :24], lighting=l9), dict(transfer=t, lighting=l9[:, :2]),
                dict(transfer=t, lighting=l9, albedo=np.ones((49, 3))),
                dict(transfer=t, lighting=l9, albedo=np.ones(2))]:
        with pytest.raises(ValueError):
            relight(**bad)


def test_clamp_negative():
    c = np.array([[-1.0, 0.5, 0.0], [2.0, -1e-30, -0.0]], dtype=np.float32)
    out, count = clamp_negative(c)
    assert count == 2 and out.dtype == np.float32
    np.testing.assert_array_equal(out, [[0, 0.5, 0], [2, 0, 0]])
    assert c[0, 0] == -1.0                        # the input is left alone


# --- hypothesis: extreme inputs stay finite ------------------------------------------

_component = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),          # spans denormals to 1.8e308
    st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e-310, 1e308, -1e308, 1e-200]),
)
_normals = st.lists(st.tuples(_component, _component, _component), min_size=1, max_size=6)
_magnitude = st.floats(-1e30, 1e30, allow_nan=False)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_normals, st.lists(st.tuples(_magnitude, _magnitude, _magnitude), min_size=16, max_size=16),
       st.floats(-1.0, 1.0), st.integers(0, 2**64 - 1))
def test_extreme_inputs_give_finite_results(normals, lighting, h, seed):
    normals = np.array(normals, dtype=np.float64)
    lighting = np.array(lighting, dtype=np.float64)
    k = len(normals)
    zero = np.all(normals == 0, axis=1)
    t = unshadowed_transfer(normals, 4)
    assert np.all(np.isfinite(t))
    assert np.all(np.abs(t) <= np.pi)
    np.testing.assert_array_equal(t[zero], 0.0)
    assert np.all(np.any(t[~zero] != 0, axis=1))
    out = relight(t, lighting)
    assert np.all(np.isfinite(out))
    res = shadowed_transfer(normals, 4, 12, _halfspace(h), S.vertex_seeds(seed, np.arange(k)), lighting)
    assert np.all(np.isfinite(res.transfer)) and np.all(np.isfinite(res.relit_std))
    assert np.all(np.isfinite(relight(res.transfer, lighting)))
    np.testing.assert_array_equal(res.transfer[zero], 0.0)
    assert res.rays_cast == 12 * int(np.sum(~zero))
