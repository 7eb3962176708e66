"""Tests of core.dering: windows, the reconstruction minimum, AUTO deringing.

Independent references: functions whose minimum is known in closed form,
brute-force minima over dense point sets evaluated with core.sh.eval_sh, the
window formulas written out, and a sun-like map.
"""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from core.dering import apply_window, dering, reconstruction_minimum, window_weights
from core.projection import project_equirect
from core.sh import band_of, eval_sh, sh_index

SQRT4PI = math.sqrt(4 * math.pi)
C1 = math.sqrt(3 / (4 * math.pi))


def fibonacci(n):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = i * math.pi * (3 - math.sqrt(5))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


DENSE = fibonacci(60000)


def dense_min(c, order):
    return (eval_sh(DENSE, order) @ np.asarray(c).reshape(order * order, -1)).min(axis=0)


def sun_map(H=32, W=64, sun=1e6, sky=1.0):
    img = np.full((H, W, 3), sky)
    img[H // 3, W // 5] = sun
    return img


# ---------------------------------------------------------------------------
# Windows
# ---------------------------------------------------------------------------

def test_window_formulas():
    w = 6.0
    l = np.arange(10)
    s = np.where(l == 0, 1.0, np.sin(np.pi * l / w) / np.where(l == 0, 1, np.pi * l / w))
    np.testing.assert_allclose(window_weights("LANCZOS", w, 10), np.where(l < w, s, 0), atol=1e-15)
    np.testing.assert_allclose(window_weights("SINC4", w, 10), np.where(l < w, s ** 4, 0), atol=1e-15)
    np.testing.assert_allclose(window_weights("HANNING", w, 10),
                               np.where(l < w, 0.5 * (1 + np.cos(np.pi * l / w)), 0), atol=1e-15)
    assert window_weights("SINC4", 4, 5)[2] == pytest.approx((2 / math.pi) ** 4)
    for name in ("SINC4", "LANCZOS", "HANNING"):
        h = window_weights(name, 0.5, 4)
        assert h[0] == 1 and np.all(h[1:] == 0)           # the strongest window keeps band 0 only
        assert np.all(window_weights(name, 1e6, 8) > 0.999999)
    with pytest.raises(ValueError):
        window_weights("BOX", 3, 4)


def test_apply_window_scales_whole_bands():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(16, 3))
    h = np.array([1.0, 0.5, 0.25, 0.0])
    out = apply_window(c, h)
    np.testing.assert_array_equal(out, c * h[band_of(4)][:, None])
    np.testing.assert_array_equal(apply_window(c[:, 0], h), out[:, 0])


# ---------------------------------------------------------------------------
# Minimum of a reconstruction
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("b", [0.3, 1.0, 2.5])
def test_minimum_of_a_dipole_is_analytic(b):
    # f = 1 + b c z (c = Y_1^0 normalisation) along a tilted axis: min = 1 - b c exactly
    c = np.zeros(9)
    c[0] = SQRT4PI
    axis = np.array([0.2, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    k = b * np.array([-axis[1], axis[2], -axis[0]])       # Y_1^-1, Y_1^0, Y_1^1 = -c y, c z, -c x
    c[1:4] = k
    assert reconstruction_minimum(c) == pytest.approx(1 - b * C1, abs=1e-11)


@pytest.mark.parametrize("order", [2, 4, 7, 12])
def test_minimum_matches_a_dense_search(order):
    rng = np.random.default_rng(order)
    c = rng.normal(size=(order * order, 3)) / np.sqrt(2 * band_of(order) + 1)[:, None]
    got = reconstruction_minimum(c)
    ref = dense_min(c, order)
    scale = np.abs(c).sum(axis=0)
    assert got.shape == (3,)
    assert np.all(got <= ref + 1e-12)            # a true minimum is never above a sampled one
    assert np.all(ref - got < 2e-3 * scale)      # and 60k points get close to it
    # the plain grid minimum is a sample too: never below the refined minimum
    assert np.all(reconstruction_minimum(c, refine=False) >= got - 1e-12)


def test_minimum_of_a_constant_and_one_dimensional_input():
    assert reconstruction_minimum(np.array([2 * SQRT4PI])) == pytest.approx(2.0, rel=1e-14)
    c = np.zeros(16)
    c[0] = SQRT4PI
    assert isinstance(reconstruction_minimum(c), float)


# ---------------------------------------------------------------------------
# dering
# ---------------------------------------------------------------------------

def test_auto_leaves_non_negative_lighting_bit_for_bit():
    rng = np.random.default_rng(1)
    H, W = 24, 48
    img = 1 + rng.random((H, W, 3))            # positive everywhere, mild
    c = project_equirect(img, 3)
    assert reconstruction_minimum(c).min() > 0
    out, info = dering(c, "AUTO")
    assert out is not c
    np.testing.assert_array_equal(out, c)
    assert info["window"] is None and info["cutoff"] is None and info["clamped"] is False
    assert info["min_before"] == info["min_after"] > 0
    out[0, 0] = 99                              # the result is a copy
    assert c[0, 0] != 99


@pytest.mark.parametrize("order", [3, 5, 8])
def test_auto_on_a_sun(order):
    c = project_equirect(sun_map(), order)
    before = c.copy()
    out, info = dering(c, "AUTO")
    np.testing.assert_array_equal(c, before)                   # input untouched
    assert info["mode"] == "AUTO" and info["window"] == "SINC4"
    assert info["min_before"] < -1.0                           # a sun rings
    assert info["min_after"] >= -1e-9
    assert info["clamped"] is False
    assert np.array_equal(out[0], c[0])                        # DC kept exactly
    # independent check on 60k points
    assert dense_min(out, order).min() >= -1e-9
    # one weight per band, equal to the window at the reported cut-off
    h = window_weights("SINC4", info["cutoff"], order)
    np.testing.assert_allclose(out, c * h[band_of(order)][:, None], rtol=1e-15, atol=0)
    np.testing.assert_allclose(info["weights"], h)
    # the weakest window: 3% weaker rings again
    weaker = apply_window(c, window_weights("SINC4", info["cutoff"] * 1.03, order))
    assert reconstruction_minimum(weaker).min() < 0


@pytest.mark.parametrize("window", ["LANCZOS", "HANNING"])
def test_auto_with_other_window_families(window):
    c = project_equirect(sun_map(sun=3e3), 6)
    out, info = dering(c, "AUTO", window=window)
    assert info["window"] == window and info["min_after"] >= -1e-9
    np.testing.assert_array_equal(out[0], c[0])


def test_fixed_windows_use_cutoff_equal_to_order():
    order = 5
    c = project_equirect(sun_map(sun=50.0), order)
    for mode in ("HANNING", "LANCZOS"):
        out, info = dering(c, mode)
        h = window_weights(mode, order, order)
        np.testing.assert_allclose(out, c * h[band_of(order)][:, None], rtol=1e-15)
        assert info["cutoff"] == order and info["window"] == mode
        assert info["clamped"] == (info["min_after"] < 0)


def test_none_mode_reports_and_flags_ringing():
    c = project_equirect(sun_map(), 4)
    out, info = dering(c, "NONE")
    np.testing.assert_array_equal(out, c)
    assert info["min_before"] == info["min_after"] < 0 and info["clamped"] is True


def test_negative_dc_cannot_be_fixed_and_says_so():
    c = np.zeros((9, 3))
    c[0] = [-1.0, 1.0, 1.0]
    c[sh_index(1, 0)] = 3.0
    out, info = dering(c, "AUTO")
    assert info["clamped"] is True and info["min_after"] < 0
    np.testing.assert_array_equal(out[0], c[0])


def test_single_channel_and_bad_input():
    c = project_equirect(sun_map()[..., 0], 4)
    out, info = dering(c)
    assert out.shape == (16,) and info["min_after"] >= -1e-9
    with pytest.raises(ValueError):
        dering(c, "SOMETIMES")
    with pytest.raises(ValueError):
        dering(np.ones(5))
    with pytest.raises(ValueError):
        dering(np.full(4, np.nan))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(order=st.integers(1, 6), exponent=st.floats(-30, 30), seed=st.integers(0, 2 ** 31),
       sun=st.floats(0, 1e6))
def test_auto_property(order, exponent, seed, sun):
    rng = np.random.default_rng(seed)
    img = rng.random((16, 32, 3)) * 10.0 ** exponent
    img[rng.integers(16), rng.integers(32)] += sun * 10.0 ** exponent
    c = project_equirect(img, order)
    out, info = dering(c, "AUTO")
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[0], c[0])
    scale = np.abs(c[0]).max() / SQRT4PI
    assert info["min_after"] >= -1e-9 * scale
    assert not info["clamped"]
