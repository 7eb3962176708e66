"""core.sh against scipy's complex spherical harmonics (an independent reference)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.sh import MAX_ORDER, band_of, check_order, eval_sh, num_coeffs, sh_index

scipy_special = pytest.importorskip("scipy.special")


def scipy_real_sh(dirs, order):
    """Real SH with the Condon-Shortley phase, built from scipy.special.sph_harm_y:
    m > 0: sqrt2 Re Y_l^m, m < 0: sqrt2 Im Y_l^|m|, m = 0: Y_l^0."""
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    phi = np.arctan2(d[:, 1], d[:, 0])
    out = np.empty((len(d), order * order))
    for l in range(order):
        for m in range(-l, l + 1):
            c = scipy_special.sph_harm_y(l, abs(m), theta, phi)
            out[:, l * (l + 1) + m] = (c.real if m == 0 else
                                      np.sqrt(2) * (c.real if m > 0 else c.imag))
    return out


def special_directions():
    eps = 1e-12
    return np.array([
        [0, 0, 1], [0, 0, -1],                      # poles
        [eps, 0, 1], [0, eps, -1], [-eps, eps, 1],  # next to the poles
        [-1, 0, 0], [-1, 1e-15, 0], [-1, -1e-15, 0],  # the seam (phi = +-pi)
        [1, 0, 0], [0, 1, 0], [0, -1, 0],
        [-0.6, 1e-14, 0.8], [-0.6, -1e-14, -0.8],
    ], dtype=np.float64)


@pytest.mark.parametrize("order", [1, 2, 5, 12, 30])
def test_matches_scipy_including_poles_and_seam(order):
    rng = np.random.default_rng(order)
    dirs = np.vstack([rng.normal(size=(400, 3)), special_directions()])
    err = np.abs(eval_sh(dirs, order) - scipy_real_sh(dirs, order)).max()
    assert err <= 1e-10, err


def test_maximum_order_near_poles_and_seam():
    dirs = special_directions()
    err = np.abs(eval_sh(dirs, MAX_ORDER) - scipy_real_sh(dirs, MAX_ORDER)).max()
    assert err <= 1e-9, err


def test_band1_convention_is_sloans():
    c = np.sqrt(3 / (4 * np.pi))
    d = np.array([[0.3, -0.4, np.sqrt(1 - 0.25)]])
    y = eval_sh(d, 2)[0]
    np.testing.assert_allclose(y[1:], [-c * d[0, 1], c * d[0, 2], -c * d[0, 0]], atol=1e-15)
    assert y[0] == pytest.approx(0.5 / np.sqrt(np.pi), abs=1e-16)


def test_orthonormal_under_fine_quadrature():
    # Gauss-Legendre in cos(theta) x uniform phi integrates products up to order 16 exactly.
    order = 8
    x, w = np.polynomial.legendre.leggauss(32)
    phi = (np.arange(64) + 0.5) * 2 * np.pi / 64
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st_ = np.sqrt(1 - ct ** 2)
    dirs = np.stack([st_ * np.cos(ph), st_ * np.sin(ph), ct], -1).reshape(-1, 3)
    weights = (w[:, None] * np.full(64, 2 * np.pi / 64)).ravel()
    y = eval_sh(dirs, order)
    gram = (y * weights[:, None]).T @ y
    assert np.abs(gram - np.eye(order * order)).max() < 1e-12


def test_shapes_indices_and_zero_vector():
    assert num_coeffs(5) == 25 and sh_index(2, -2) == 4 and sh_index(4, 4) == 24
    assert list(band_of(3)) == [0, 1, 1, 1, 2, 2, 2, 2, 2]
    y = eval_sh(np.zeros((2, 4, 3)), 3)
    assert y.shape == (2, 4, 9)
    assert np.all(y[..., 0] == 0.5 / np.sqrt(np.pi)) and np.all(y[..., 1:] == 0)
    # unnormalised input is normalised
    np.testing.assert_allclose(eval_sh([[0, 0, 7.0]], 4), eval_sh([[0, 0, 1.0]], 4), atol=1e-15)


@pytest.mark.parametrize("bad", [0, -1, MAX_ORDER + 1, 2.5, True])
def test_bad_orders_are_refused(bad):
    with pytest.raises(ValueError):
        check_order(bad)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(min_value=-1e150, max_value=1e150, allow_nan=False), min_size=3, max_size=3),
       st.integers(min_value=1, max_value=20))
def test_any_finite_direction_gives_finite_bounded_values(v, order):
    y = eval_sh(np.array([v]), order)
    assert np.all(np.isfinite(y))
    # |Y_lm| <= sqrt((2l+1)/(4pi)) for the orthonormal real basis (addition theorem)
    bound = np.sqrt((2 * band_of(order) + 1) / (4 * np.pi)) * np.sqrt(2) + 1e-12
    assert np.all(np.abs(y[0]) <= bound)
