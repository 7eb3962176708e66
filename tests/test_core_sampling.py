"""core.sampling: seeds, frames and cosine-weighted hemisphere directions."""
import numpy as np
import pytest

from core import sampling as S


def _random_unit(rng, k):
    n = rng.normal(size=(k, 3))
    return n / np.linalg.norm(n, axis=1)[:, None]


# --- seeds ---------------------------------------------------------------------------

def test_vertex_seeds_are_stable_per_vertex_and_distinct():
    ids = np.arange(10_000)
    a = S.vertex_seeds(42, ids)
    assert a.dtype == np.uint64 and a.shape == ids.shape
    # the same vertex gets the same seed whatever array it comes in
    b = S.vertex_seeds(42, ids[::-1][:137])
    np.testing.assert_array_equal(b, a[::-1][:137])
    assert S.vertex_seeds(42, [7])[0] == a[7]
    assert len(np.unique(a)) == a.size
    # another base seed gives other seeds; Python ints of any size/sign work
    assert not np.any(S.vertex_seeds(43, ids) == a)
    S.vertex_seeds(-1, ids)
    S.vertex_seeds(2**70 + 3, ids)
    # the bits look random: every bit is set in about half the seeds
    bits = (a[:, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)
    assert np.all(np.abs(bits.mean(axis=0) - 0.5) < 0.03)


def test_vertex_seeds_rejects_float_ids():
    with pytest.raises(ValueError):
        S.vertex_seeds(0, np.array([0.5]))


# --- normals and frames --------------------------------------------------------------

def test_normalize_normals_robust():
    n = np.array([
        [0.0, 0.0, 0.0],
        [5e-324, 0.0, 0.0],          # smallest denormal
        [3e-320, -3e-320, 1e-321],
        [1e308, 1e308, -1e308],      # squares overflow
        [1e-200, 2e-200, 2e-200],    # squares underflow
        [np.inf, 0.0, 0.0],
        [np.nan, 1.0, 0.0],
        [0.0, 0.0, -2.0],
    ])
    unit, valid = S.normalize_normals(n)
    np.testing.assert_array_equal(valid, [False, True, True, True, True, False, False, True])
    np.testing.assert_allclose(np.linalg.norm(unit, axis=1), 1.0, rtol=1e-15)
    np.testing.assert_array_equal(unit[0], [0, 0, 1])
    np.testing.assert_array_equal(unit[1], [1, 0, 0])
    np.testing.assert_allclose(unit[3], np.array([1, 1, -1]) / np.sqrt(3), rtol=1e-15)
    np.testing.assert_allclose(unit[4], np.array([1, 2, 2]) / 3, rtol=1e-15)
    np.testing.assert_array_equal(unit[7], [0, 0, -1])


def test_tangent_frames_orthonormal_right_handed():
    rng = np.random.default_rng(0)
    special = np.array([
        [0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0],
        [0, 0, -0.0], [1e-9, 0, -1], [1e-300, -1e-300, -1], [0.6, 0.0, -0.8],
        [1, 1, 1e-17], [1, 1, -1e-17],
    ], dtype=float)
    n = np.vstack([special, _random_unit(rng, 2000)])
    f = S.tangent_frames(n)
    unit, _ = S.normalize_normals(n)
    eye = np.einsum("kij,klj->kil", f, f)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=2e-15)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-14)
    np.testing.assert_array_equal(f[:, 2], unit)
    # zero normal -> identity frame
    np.testing.assert_array_equal(S.tangent_frames(np.zeros((1, 3)))[0], np.eye(3))


# --- directions ----------------------------------------------------------------------

@pytest.mark.parametrize("gen", [S.cosine_hemisphere, S.random_cosine_hemisphere])
def test_directions_unit_in_hemisphere_and_chunk_independent(gen):
    rng = np.random.default_rng(1)
    n = _random_unit(rng, 50)
    seeds = S.vertex_seeds(9, np.arange(50))
    d = gen(100, n, seeds)
    assert d.shape == (50, 100, 3) and d.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-15)
    assert np.all(np.einsum("krc,kc->kr", d, n) > 0)
    # per-vertex: any subset / order of vertices gives the same rows, bit for bit
    sel = np.array([49, 3, 17, 17, 0])
    np.testing.assert_array_equal(gen(100, n[sel], seeds[sel]), d[sel])
    # other seeds give other directions
    assert not np.allclose(gen(100, n, seeds + np.uint64(1)), d)


@pytest.mark.parametrize("sampler", S.SAMPLERS)
def test_directions_batch_slices_the_full_set(sampler):
    rng = np.random.default_rng(2)
    n = _random_unit(rng, 20)
    seeds = S.vertex_seeds(3, np.arange(20))
    full = S.directions_batch(sampler, 300, 0, 300, n, seeds)
    parts = [S.directions_batch(sampler, 300, a, min(300, a + 77), n, seeds) for a in range(0, 300, 77)]
    np.testing.assert_array_equal(np.concatenate(parts, axis=1), full)


def test_zero_normals_give_directions_about_z():
    d = S.cosine_hemisphere(64, np.zeros((2, 3)), np.array([1, 2], dtype=np.uint64))
    assert np.all(d[..., 2] > 0)


def test_low_discrepancy_set_is_stratified_cosine():
    """Under a cosine density, 1 - cos^2(theta) and the azimuth are uniform; for the
    Fibonacci set the first is exactly stratified (one point per 1/n interval) and
    the azimuth has a small star discrepancy."""
    rng = np.random.default_rng(3)
    n = _random_unit(rng, 5)
    seeds = S.vertex_seeds(11, np.arange(5))
    count = 512
    d = S.cosine_hemisphere(count, n, seeds)
    f = S.tangent_frames(n)
    local = np.einsum("krc,kjc->krj", d, f)     # coordinates in (t, b, n)
    u1 = np.sort(1.0 - local[..., 2] ** 2, axis=1)
    grid = (np.arange(count) + 0.5) / count
    # stratified: the sorted values are the grid shifted by one constant (mod 1)
    assert np.all(np.floor(u1 * count) == np.arange(count))
    az = np.sort(np.mod(np.arctan2(local[..., 1], local[..., 0]) / (2 * np.pi), 1.0), axis=1)
    star = np.max(np.abs(az - grid), axis=1) + 0.5 / count
    assert np.all(star < 6.0 / count)            # iid would be ~ 1/sqrt(count) = 0.044


def test_random_set_moments():
    """iid cosine-weighted: E[cos] = 2/3, E[cos^2] = 1/2, E[tangential] = 0."""
    n = np.array([[0.0, 0.6, 0.8]])
    d = S.random_cosine_hemisphere(200_000, n, np.array([5], dtype=np.uint64))[0]
    c = d @ n[0]
    se = 1.0 / np.sqrt(d.shape[0])
    assert abs(c.mean() - 2 / 3) < 5 * 0.236 * se
    assert abs((c ** 2).mean() - 0.5) < 5 * 0.29 * se
    t = S.tangent_frames(n)[0, 0]
    assert abs((d @ t).mean()) < 5 * 0.5 * se


def test_bad_arguments():
    n = np.zeros((3, 3))
    with pytest.raises(ValueError):
        S.cosine_hemisphere(0, n, np.zeros(3, np.uint64))
    with pytest.raises(ValueError):
        S.cosine_hemisphere(4, n, np.zeros(2, np.uint64))
    with pytest.raises(ValueError):
        S.cosine_hemisphere(4, np.zeros((3, 2)), np.zeros(3, np.uint64))
    with pytest.raises(ValueError):
        S.directions_batch("sobol", 4, 0, 4, n, np.zeros(3, np.uint64))
