"""Tests of core.projection: environment maps to SH.

Independent references: polynomial moments and a Vandermonde-solved
interpolatory rule for the Fejer weights; the full (H W, L^2) basis from
core.sh.eval_sh (which the module itself never forms); maps rendered from
known coefficients through hand-written uv -> direction formulas; the analytic
coefficients of linear functions; an exact repeat-and-mean reference for the
fractional box downsample.
"""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from core.projection import (
    constant_coefficients,
    direction_to_equirect_uv,
    direction_to_mirrorball,
    downsample_area,
    equirect_directions,
    fejer_row_weights,
    mirrorball_to_direction,
    project_equirect,
    project_mirror_ball,
    reconstruct,
    reconstruct_equirect,
    required_resolution,
)
from core.sh import eval_sh, sh_index

SQRT4PI = math.sqrt(4.0 * math.pi)
C1 = math.sqrt(3.0 / (4.0 * math.pi))


def texel_weights(H, W):
    """Solid-angle weight per texel from the Fejer row weights, (H, W)."""
    return np.repeat(fejer_row_weights(H)[:, None] * (2 * np.pi / W), W, axis=1)


def pixel_centre_dirs(H, W):
    """Written out here from the Cycles formulas, independent of the module."""
    u = (np.arange(W) + 0.5) / W
    v = 1.0 - (np.arange(H) + 0.5) / H
    phi = np.pi - 2 * np.pi * u[None, :]            # atan2(y, x)
    elev = (v[:, None] - 0.5) * np.pi               # asin(z)
    x = np.cos(elev) * np.cos(phi)
    y = np.cos(elev) * np.sin(phi)
    z = np.sin(elev) * np.ones_like(phi)
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1), u, v


def band_limited_map(H, W, order, seed, channels=3):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(order * order, channels))
    img = eval_sh(pixel_centre_dirs(H, W)[0], order) @ c
    return c, img


# ---------------------------------------------------------------------------
# Mapping convention
# ---------------------------------------------------------------------------

def test_pixel_centre_directions_match_the_cycles_formula():
    H, W = 9, 20
    d, u, v = pixel_centre_dirs(H, W)
    np.testing.assert_allclose(equirect_directions(H, W), d, atol=1e-15)
    uu, vv = direction_to_equirect_uv(d)
    np.testing.assert_allclose(uu, np.broadcast_to(u[None, :], (H, W)), atol=1e-14)
    np.testing.assert_allclose(vv, np.broadcast_to(v[:, None], (H, W)), atol=1e-14)
    # row 0 is the top (+Z side), and directions are unit vectors
    assert d[0, :, 2].min() > 0.9 and d[-1, :, 2].max() < -0.9
    np.testing.assert_allclose(np.linalg.norm(equirect_directions(H, W), axis=-1), 1.0, atol=1e-15)


@pytest.mark.parametrize(
    "d, uv",
    [
        ((1, 0, 0), (0.5, 0.5)),     # image centre looks along +X
        ((0, 1, 0), (0.25, 0.5)),
        ((0, -1, 0), (0.75, 0.5)),
        ((-1, 0, 0), (0.0, 0.5)),    # atan2(0, -1) = pi -> u = 0 (the seam)
        ((0, 0, 1), (0.5, 1.0)),     # top
        ((0, 0, -2), (0.5, 0.0)),    # not unit: normalised
    ],
)
def test_direction_to_uv_cardinal_points(d, uv):
    u, v = direction_to_equirect_uv(np.array(d, dtype=float))
    assert (float(u), float(v)) == pytest.approx(uv, abs=1e-15)


def test_linear_function_projects_to_the_analytic_band_one_coefficients():
    # f(d) = b + a.d, with Y_1^-1 = -c y, Y_1^0 = c z, Y_1^1 = -c x:
    # c_0 = b sqrt(4 pi), c_(1,-1) = -a_y sqrt(4pi/3), c_(1,0) = a_z sqrt(4pi/3), c_(1,1) = -a_x sqrt(4pi/3)
    a = np.array([0.3, -0.7, 0.45])
    b = 2.0
    H, W = 16, 32
    d, _, _ = pixel_centre_dirs(H, W)
    img = (b + d @ a)[..., None] * np.array([1.0, 2.0, -1.0])
    c = project_equirect(img, 4)
    k = math.sqrt(4 * math.pi / 3)
    expect = np.zeros(16)
    expect[0] = b * SQRT4PI
    expect[sh_index(1, -1)] = -a[1] * k
    expect[sh_index(1, 0)] = a[2] * k
    expect[sh_index(1, 1)] = -a[0] * k
    np.testing.assert_allclose(c, expect[:, None] * np.array([1.0, 2.0, -1.0]), atol=1e-13)


@pytest.mark.parametrize(
    "where, direction",
    [
        ("centre", (1, 0, 0)),       # u = v = 0.5 -> +X (not -X)
        ("u=0.25", (0, 1, 0)),
        ("u=0.75", (0, -1, 0)),
        ("seam", (-1, 0, 0)),
        ("top", (0, 0, 1)),
    ],
)
def test_bright_spot_lands_where_the_formula_says(where, direction):
    H, W = 32, 64
    img = np.zeros((H, W, 3))
    if where == "centre":
        img[H // 2 - 1:H // 2 + 1, W // 2 - 1:W // 2 + 1] = 1.0
    elif where == "u=0.25":
        img[H // 2 - 1:H // 2 + 1, W // 4 - 1:W // 4 + 1] = 1.0
    elif where == "u=0.75":
        img[H // 2 - 1:H // 2 + 1, 3 * W // 4 - 1:3 * W // 4 + 1] = 1.0
    elif where == "seam":
        img[H // 2 - 1:H // 2 + 1, [0, -1]] = 1.0
    else:
        img[0] = 1.0
    c = project_equirect(img, 2)[:, 0]
    # band 1 is -c x, -c y... : the dipole direction is (-c_11, -c_1-1, c_10)
    dipole = np.array([-c[sh_index(1, 1)], -c[sh_index(1, -1)], c[sh_index(1, 0)]])
    dipole /= np.linalg.norm(dipole)
    assert dipole @ np.array(direction, dtype=float) > 0.999


# ---------------------------------------------------------------------------
# Quadrature
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("H", [1, 2, 3, 4, 7, 8, 16, 33, 64])
def test_fejer_weights_integrate_polynomials_up_to_degree_H_minus_1(H):
    w = fejer_row_weights(H)
    x = np.cos((np.arange(H) + 0.5) * np.pi / H)
    assert np.all(w > 0)
    for p in range(H):
        exact = 2.0 / (p + 1) if p % 2 == 0 else 0.0
        assert abs((w * x ** p).sum() - exact) < 1e-13, p
    if H % 2 == 0:  # degree H is not exact: T_H vanishes at the nodes, its integral is 2 / (1 - H^2)
        TH = np.cos(H * (np.arange(H) + 0.5) * np.pi / H)
        assert abs((w * TH).sum() - 2.0 / (1 - H * H)) > 0.9 * 2.0 / (H * H)


def test_fejer_weights_equal_the_interpolatory_rule():
    # independent: solve the moment equations in the Chebyshev basis
    H = 12
    theta = (np.arange(H) + 0.5) * np.pi / H
    V = np.cos(np.outer(np.arange(H), theta))            # T_k(x_j)
    mom = np.array([(1 + (-1) ** k) / (1 - k * k) if k != 1 else 0.0 for k in range(H)])
    ref = np.linalg.solve(V, mom)
    np.testing.assert_allclose(fejer_row_weights(H), ref, atol=1e-14)


def test_orthonormality_under_the_quadrature_is_exact():
    H, W, L = 64, 128, 8
    Y = eval_sh(equirect_directions(H, W), L).reshape(-1, L * L)
    G = (Y * texel_weights(H, W).reshape(-1, 1)).T @ Y
    assert np.abs(G - np.eye(L * L)).max() < 1e-12
    # the exact per-row solid angle is not exact for SH products (FIELD_NOTES: ~1e-4)
    t = np.arange(H + 1) * np.pi / H
    omega = np.repeat(((np.cos(t[:-1]) - np.cos(t[1:])) * 2 * np.pi / W)[:, None], W, axis=1)
    G2 = (Y * omega.reshape(-1, 1)).T @ Y
    assert np.abs(G2 - np.eye(L * L)).max() > 1e-5


def test_projection_equals_the_full_basis_sum():
    # a non-band-limited map: the row-wise algorithm must equal the brute-force sum
    rng = np.random.default_rng(3)
    H, W, L = 24, 50, 6
    img = rng.random((H, W, 3)) ** 4 * 10
    Y = eval_sh(equirect_directions(H, W), L).reshape(-1, L * L)
    ref = (Y * texel_weights(H, W).reshape(-1, 1)).T @ img.reshape(-1, 3)
    got = project_equirect(img, L, downsample=False)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("order, H, W", [(1, 2, 4), (1, 1, 1), (5, 11, 22), (5, 12, 13), (10, 21, 40), (10, 32, 64)])
def test_band_limited_round_trip(order, H, W):
    c, img = band_limited_map(H, W, order, seed=order + H)
    got = project_equirect(img, order)
    np.testing.assert_allclose(got, c, rtol=0, atol=1e-10)
    # and through float32 storage, the error is only float32 rounding
    got32 = project_equirect(img.astype(np.float32), order)
    assert np.abs(got32 - c).max() < 1e-5 * np.abs(img).max()


def test_round_trip_fails_below_the_exactness_limit():
    order = 6
    c, img = band_limited_map(8, 16, order, seed=1)    # H = 8 < 2L - 1
    assert np.abs(project_equirect(img, order) - c).max() > 1e-3


def test_grey_and_multichannel_maps():
    c, img = band_limited_map(14, 28, 4, seed=2, channels=1)
    np.testing.assert_allclose(project_equirect(img[..., 0], 4), c[:, 0], atol=1e-12)
    c5, img5 = band_limited_map(14, 28, 4, seed=5, channels=5)
    np.testing.assert_allclose(project_equirect(img5, 4), c5, atol=1e-12)


@pytest.mark.parametrize("shape", [(1, 1), (1, 2), (2, 1), (3, 5), (64, 128), (512, 1024)])
@pytest.mark.parametrize("order", [1, 3, 8])
def test_constant_map_is_exact(shape, order):
    img = np.ones(shape + (3,), dtype=np.float32)
    c = project_equirect(img, order)
    assert c.shape == (order * order, 3)
    assert np.all(np.isfinite(c))
    np.testing.assert_allclose(c[0], SQRT4PI, rtol=0, atol=1e-12)
    if shape[0] >= 2 * order and order > 1:
        assert np.abs(c[1:]).max() < 1e-12


def test_projection_rejects_bad_input():
    with pytest.raises(ValueError, match="sanitize"):
        project_equirect(np.full((4, 8, 3), np.nan), 2)
    with pytest.raises(ValueError):
        project_equirect(np.ones((4, 8, 3)), 0)
    with pytest.raises(ValueError):
        project_equirect(np.ones((0, 8, 3)), 2)
    with pytest.raises(ValueError):
        project_equirect(np.ones(8), 2)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    H=st.integers(1, 24),
    W=st.integers(1, 48),
    order=st.integers(1, 10),
    exponent=st.floats(-30, 30),
    seed=st.integers(0, 2 ** 31),
    f32=st.booleans(),
)
def test_extreme_magnitudes_give_finite_linear_coefficients(H, W, order, exponent, seed, f32):
    rng = np.random.default_rng(seed)
    base = rng.random((H, W, 3)) * rng.choice([0.0, 1.0, 1e3], size=(H, W, 1))
    img = (base * 10.0 ** exponent).astype(np.float32 if f32 else np.float64)
    c = project_equirect(img, order)
    assert np.all(np.isfinite(c))
    # linearity: the coefficients scale with the map (no overflow, no flush to zero)
    ref = project_equirect(img.astype(np.float64) / 10.0 ** exponent, order)
    np.testing.assert_allclose(c / 10.0 ** exponent, ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(ref).max()))


# ---------------------------------------------------------------------------
# Downsampling and the resolution rule
# ---------------------------------------------------------------------------

def box_reference(img, H2, W2):
    """Exact box average: repeat each texel (H2, W2) times, then mean (H, W) blocks."""
    H, W = img.shape[:2]
    fine = np.repeat(np.repeat(img, H2, axis=0), W2, axis=1)
    return fine.reshape(H2, H, W2, W, *img.shape[2:]).mean(axis=(1, 3))


@pytest.mark.parametrize("src, dst", [((12, 24), (4, 8)), ((37, 91), (5, 7)), ((37, 91), (36, 90)),
                                      ((10, 10), (10, 3)), ((7, 13), (1, 1)), ((200, 9), (64, 9))])
def test_downsample_is_the_exact_box_average(src, dst):
    rng = np.random.default_rng(0)
    img = rng.random(src + (3,)).astype(np.float32) * 5
    got = downsample_area(img, *dst)
    assert got.shape == dst + (3,) and got.dtype == np.float64
    np.testing.assert_allclose(got, box_reference(img.astype(np.float64), *dst), rtol=1e-13, atol=1e-13)
    assert abs(got.mean() - img.astype(np.float64).mean()) < 1e-13
    # a constant stays constant
    np.testing.assert_allclose(downsample_area(np.full(src, 2.5), *dst), 2.5, rtol=1e-14)


def test_downsample_keeps_huge_and_tiny_values_apart():
    img = np.full((9, 14), 1e-30)
    img[0, 0] = 1e30
    out = downsample_area(img, 4, 5)
    assert np.all(out > 0)       # no cancellation (a cumulative-sum method would lose 1e-30)
    assert out[-1, -1] == pytest.approx(1e-30, rel=1e-12)


def test_downsample_refuses_to_upsample():
    with pytest.raises(ValueError):
        downsample_area(np.ones((4, 8)), 5, 8)
    with pytest.raises(ValueError):
        downsample_area(np.ones((4, 8)), 0, 8)


@pytest.mark.parametrize("order", [1, 2, 5, 10])
def test_required_resolution_is_exact_and_equirect(order):
    H, W = required_resolution(order)
    assert H >= 2 * order and W == 2 * H
    c, img = band_limited_map(H, W, order, seed=order)
    np.testing.assert_allclose(project_equirect(img, order, downsample=False), c, atol=1e-10)
    assert required_resolution(64) == (1024, 2048)


def test_automatic_downsample_of_a_smooth_map_costs_under_0p2_percent():
    # A sky gradient plus a broad (8 degree) sun, 512 x 1024 -> 128 x 256 at order 8
    H, W = 512, 1024
    d = equirect_directions(H, W)
    sun = np.array([0.3, -0.5, 0.6])
    sun /= np.linalg.norm(sun)
    img = (1 + 0.5 * d[..., 2:3]) * np.array([0.4, 0.6, 1.0])
    img = img + 50 * np.exp(-(1 - d @ sun) / (1 - math.cos(math.radians(8))))[..., None]
    full = project_equirect(img, 8, downsample=False)
    auto = project_equirect(img, 8)                     # downsamples by 4
    err = np.linalg.norm(auto - full) / np.linalg.norm(full)
    assert 1e-6 < err < 2e-3
    assert np.abs(auto[0] - full[0]).max() / np.abs(full[0]).max() < 1e-3


def test_small_maps_are_not_downsampled():
    # 1.5 x required: projected as given (exact quadrature of the map itself)
    H, W = required_resolution(4)
    rng = np.random.default_rng(1)
    img = rng.random((H * 3 // 2, W * 3 // 2, 3))
    np.testing.assert_array_equal(project_equirect(img, 4), project_equirect(img, 4, downsample=False))


# ---------------------------------------------------------------------------
# Mirror ball
# ---------------------------------------------------------------------------

def test_mirrorball_maps_are_cycles_formulas_and_inverse():
    rng = np.random.default_rng(0)
    u, v = rng.random(2000), rng.random(2000)
    d, inside = mirrorball_to_direction(u, v)
    assert np.all(d[~inside] == 0)
    np.testing.assert_allclose(np.linalg.norm(d[inside], axis=1), 1.0, atol=1e-14)
    uu, vv = direction_to_mirrorball(d[inside])
    np.testing.assert_allclose(uu, u[inside], atol=1e-12)
    np.testing.assert_allclose(vv, v[inside], atol=1e-12)
    # written out from Cycles' direction_to_mirrorball: dir.y -= 1; div = 2 sqrt(-0.5 dir.y); (dir / div + 1) / 2
    w = rng.normal(size=(50, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    div = 2 * np.sqrt(-0.5 * (w[:, 1] - 1))
    uu, vv = direction_to_mirrorball(w)
    np.testing.assert_allclose(uu, 0.5 * (w[:, 0] / div + 1), atol=1e-14)
    np.testing.assert_allclose(vv, 0.5 * (w[:, 2] / div + 1), atol=1e-14)


@pytest.mark.parametrize(
    "uv, direction",
    [((0.5, 0.5), (0, -1, 0)),                              # centre reflects back at the camera (-Y)
     ((0.5, 0.5 + 0.5 * math.sqrt(0.5)), (0, 0, 1)),        # radius sin 45 deg, up: +Z
     ((0.5 + 0.5 * math.sqrt(0.5), 0.5), (1, 0, 0)),        # right: +X
     ((0.5, 1.0), (0, 1, 0))],                              # rim: +Y
)
def test_mirrorball_cardinal_points(uv, direction):
    d, inside = mirrorball_to_direction(*uv)
    assert inside
    np.testing.assert_allclose(d, direction, atol=1e-12)


def ball_image(S, c, order):
    """A mirror-ball image (row 0 = top, v = 1) of the expansion c, texel centres; outside -> rim."""
    j = np.arange(S)
    x = 2 * (j[None, :] + 0.5) / S - 1
    z = 1 - 2 * (j[:, None] + 0.5) / S
    r = np.hypot(x, z)
    scale = np.where(r > 1, 1 / np.maximum(r, 1e-300), 1.0)
    d, _ = mirrorball_to_direction(0.5 * (x * scale + 1), 0.5 * (z * scale + 1))
    return eval_sh(d, order) @ c


@pytest.mark.parametrize("order, S, tol", [(3, 128, 2e-3), (5, 256, 3e-3), (8, 256, 6e-3)])
def test_mirror_ball_of_a_band_limited_function(order, S, tol):
    # measured relative error: 8.2e-4 (L=3, 128^2), 1.4e-3 (L=5, 256^2), 3.5e-3 (L=8, 256^2);
    # the rim limits it (texels there stand for long arcs of the sphere near +Y)
    rng = np.random.default_rng(order)
    c = rng.normal(size=(order * order, 3))
    c[0] += 10
    got = project_mirror_ball(ball_image(S, c, order), order)
    err = np.linalg.norm(got - c) / np.linalg.norm(c)
    assert err < tol
    # it converges with resolution
    coarse = project_mirror_ball(ball_image(S // 4, c, order), order)
    assert np.linalg.norm(coarse - c) / np.linalg.norm(c) > 1.5 * err


def test_mirror_ball_constant_is_exact_and_outside_ignored():
    S = 64
    img = np.full((S, S, 3), 2.0)
    j = np.arange(S)
    r = np.hypot(2 * (j[None, :] + 0.5) / S - 1, 2 * (j[:, None] + 0.5) / S - 1)
    img[r > 1.1] = 1e6                            # garbage around the ball is never read
    c = project_mirror_ball(img, 3)
    np.testing.assert_allclose(c[0], 2 * SQRT4PI, rtol=1e-12)
    assert np.abs(c[1:]).max() < 1e-2             # rim texels are the only asymmetry


def test_mirror_ball_agrees_with_equirect_of_the_same_environment():
    order = 4
    rng = np.random.default_rng(7)
    c = rng.normal(size=(order * order, 3))
    c[0] += 8
    H, W = 16, 32
    eq = project_equirect(eval_sh(pixel_centre_dirs(H, W)[0], order) @ c, order)
    mb = project_mirror_ball(ball_image(256, c, order), order)
    assert np.linalg.norm(mb - eq) / np.linalg.norm(eq) < 2e-3


def test_mirror_ball_downsample_is_close():
    order = 2
    rng = np.random.default_rng(9)
    c = rng.normal(size=(4, 3))
    c[0] += 6
    img = ball_image(512, c, order).astype(np.float32)    # > 4 x 32 rows: downsampled by 4
    full = project_mirror_ball(img, order, downsample=False)
    auto = project_mirror_ball(img, order)
    assert not np.array_equal(full, auto)
    assert np.linalg.norm(auto - full) / np.linalg.norm(full) < 1e-3


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------

def test_constant_coefficients_and_reconstruct():
    c = constant_coefficients([0.2, 0.5, 1.5], 4)
    assert c.shape == (16, 3) and np.all(c[1:] == 0)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(100, 3))
    np.testing.assert_allclose(reconstruct(c, d), np.broadcast_to([0.2, 0.5, 1.5], (100, 3)), rtol=1e-14)
    assert constant_coefficients(1.0, 2).shape == (4, 3)
    # reconstruct is the expansion (reference: eval_sh directly), any leading shape, 1-D coeffs
    k = rng.normal(size=(25, 3))
    d3 = rng.normal(size=(4, 5, 3))
    np.testing.assert_allclose(reconstruct(k, d3), eval_sh(d3, 5) @ k, atol=1e-13)
    np.testing.assert_allclose(reconstruct(k[:, 1], d3), eval_sh(d3, 5) @ k[:, 1], atol=1e-13)
    with pytest.raises(ValueError):
        reconstruct(np.ones(5), d)


def test_reconstruct_equirect_is_reconstruct_on_the_pixel_grid():
    rng = np.random.default_rng(4)
    k = rng.normal(size=(36, 2))
    np.testing.assert_allclose(reconstruct_equirect(k, 7, 15), eval_sh(equirect_directions(7, 15), 6) @ k,
                               atol=1e-13)
    # round trip: reconstruct on an exact grid, project back
    np.testing.assert_allclose(project_equirect(reconstruct_equirect(k, 12, 24), 6), k, atol=1e-12)
