"""core.color_nodes and core.textures against closed forms (the Blender tests in
test_albedo.py check the same maths against Cycles' own bakes)."""
import colorsys

import numpy as np
import pytest

from core import color_nodes as cn
from core import textures

RNG = np.random.default_rng(7)
A = RNG.uniform(0.0, 1.0, (200, 3))
B = RNG.uniform(0.0, 1.0, (200, 3))
T = RNG.uniform(0.0, 1.0, 200)


def test_linear_blend_modes_match_their_closed_forms():
    t = T[:, None]
    expected = {
        'MIX': (1 - t) * A + t * B,
        'ADD': A + t * B,
        'SUBTRACT': A - t * B,
        'MULTIPLY': A * ((1 - t) + t * B),
        'SCREEN': 1 - ((1 - t) + t * (1 - B)) * (1 - A),
        'DIFFERENCE': (1 - t) * A + t * np.abs(A - B),
        'DARKEN': (1 - t) * A + t * np.minimum(A, B),
        'LIGHTEN': (1 - t) * A + t * np.maximum(A, B),
        'LINEAR_LIGHT': A + t * (2 * B - 1),
        'DIVIDE': (1 - t) * A + t * A / B,
        'EXCLUSION': (1 - t) * A + t * np.maximum(A + B - 2 * A * B, 0),
    }
    for mode, want in expected.items():
        np.testing.assert_allclose(cn.mix(mode, T, A, B), want, rtol=1e-12, atol=1e-12, err_msg=mode)


def test_blend_modes_at_full_factor_and_clamping():
    # at factor 1 Multiply is a*b and Screen 1-(1-a)(1-b); the factor is clamped to [0, 1]
    np.testing.assert_allclose(cn.mix('MULTIPLY', 3.0, A, B), A * B, rtol=1e-12)
    np.testing.assert_allclose(cn.mix('SCREEN', 1.0, A, B), 1 - (1 - A) * (1 - B), rtol=1e-12)
    np.testing.assert_allclose(cn.mix('MIX', -2.0, A, B), A)
    assert cn.mix('ADD', 1.0, A, B, clamp=True).max() <= 1.0
    assert cn.mix('ADD', 1.0, A, B).max() > 1.0
    # overlay: 2ab below a = 0.5, 1 - 2(1-a)(1-b) above
    np.testing.assert_allclose(cn.mix('OVERLAY', 1.0, A, B),
                               np.where(A < 0.5, 2 * A * B, 1 - 2 * (1 - A) * (1 - B)), rtol=1e-12)
    # dodge: a / (1 - b), at most 1; burn: 1 - (1 - a) / b, within [0, 1]
    np.testing.assert_allclose(cn.mix('DODGE', 1.0, A, B), np.minimum(A / (1 - B), 1.0), rtol=1e-12)
    np.testing.assert_allclose(cn.mix('BURN', 1.0, A, B), np.clip(1 - (1 - A) / B, 0, 1), rtol=1e-12)
    assert set(cn.BLENDS) >= {'HUE', 'SATURATION', 'VALUE', 'COLOR', 'SOFT_LIGHT'}
    with pytest.raises(ValueError):
        cn.mix('NOPE', 0.5, A, B)


def test_hsv_conversions_match_colorsys():
    hsv = cn.rgb_to_hsv(A)
    want = np.array([colorsys.rgb_to_hsv(*c) for c in A])
    np.testing.assert_allclose(hsv, want, atol=1e-12)
    np.testing.assert_allclose(cn.hsv_to_rgb(hsv), A, atol=1e-12)
    greys = np.array([[0.3, 0.3, 0.3], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(cn.rgb_to_hsv(greys)[:, :2], 0.0)


def test_hsv_blends_move_one_component():
    t = 1.0
    ha, hb = cn.rgb_to_hsv(A), cn.rgb_to_hsv(B)
    np.testing.assert_allclose(cn.rgb_to_hsv(cn.mix('HUE', t, A, B))[:, 0], hb[:, 0], atol=1e-9)
    np.testing.assert_allclose(cn.rgb_to_hsv(cn.mix('VALUE', t, A, B))[:, 2], hb[:, 2], atol=1e-12)
    np.testing.assert_allclose(cn.rgb_to_hsv(cn.mix('SATURATION', t, A, B))[:, 1], hb[:, 1], atol=1e-12)
    both = cn.rgb_to_hsv(cn.mix('COLOR', t, A, B))
    np.testing.assert_allclose(both[:, :2], hb[:, :2], atol=1e-9)
    np.testing.assert_allclose(both[:, 2], ha[:, 2], atol=1e-12)
    grey = np.full((1, 3), 0.4)
    np.testing.assert_allclose(cn.mix('HUE', 1.0, A[:1], grey), A[:1])     # a grey has no hue to give


def test_hue_saturation_value_node():
    np.testing.assert_allclose(cn.hue_saturation_value(0.5, 1.0, 1.0, 1.0, A), A, atol=1e-12)
    # hue + 0.5 turns red into cyan; value scales; saturation 0 is grey of the max
    red = np.array([[0.8, 0.1, 0.1]])
    np.testing.assert_allclose(cn.hue_saturation_value(1.0, 1.0, 1.0, 1.0, red), [[0.1, 0.8, 0.8]], atol=1e-12)
    np.testing.assert_allclose(cn.hue_saturation_value(0.5, 0.0, 2.0, 1.0, red), [[1.6, 1.6, 1.6]], atol=1e-12)
    np.testing.assert_allclose(cn.hue_saturation_value(1.0, 1.0, 1.0, 0.25, red),
                               0.75 * red + 0.25 * np.array([[0.1, 0.8, 0.8]]), atol=1e-12)


def test_invert_gamma_bright_contrast():
    np.testing.assert_allclose(cn.invert(1.0, A), 1 - A)
    np.testing.assert_allclose(cn.invert(0.3, A), 0.7 * A + 0.3 * (1 - A))
    np.testing.assert_allclose(cn.gamma(A, 2.2), A ** 2.2)
    neg = np.array([[-0.5, 0.0, 0.25]])
    np.testing.assert_allclose(cn.gamma(neg, 2.0), [[-0.5, 0.0, 0.0625]])
    np.testing.assert_allclose(cn.bright_contrast(A, 0.1, 0.4), np.maximum(1.4 * A + 0.1 - 0.2, 0.0))


def test_ramp_lookup_interpolates_the_table_as_cycles():
    x = np.linspace(-0.5, 1.5, 101)
    table = np.linspace(0.0, 1.0, cn.TABLE_SIZE)[:, None] * np.array([[1.0, 2.0, 3.0]])
    inside = cn.ramp_lookup(table, x)
    np.testing.assert_allclose(inside, np.clip(x, 0, 1)[:, None] * [1.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(cn.ramp_lookup(table, x, extrapolate=True), x[:, None] * [1.0, 2.0, 3.0],
                               atol=1e-12)
    steps = np.repeat(np.eye(2), [128, 128], axis=0)       # a constant ramp holds each entry
    const = cn.ramp_lookup(steps, np.array([0.49, 0.51]), interpolate=False)
    np.testing.assert_array_equal(const, [[1, 0], [0, 1]])


def test_rgb_curves_identity_and_range():
    table = np.repeat(np.linspace(0.0, 1.0, cn.TABLE_SIZE)[:, None], 3, axis=1)
    np.testing.assert_allclose(cn.rgb_curves(table, 0.0, 1.0, 1.0, A), A, atol=1e-12)
    squared = table ** 2
    np.testing.assert_allclose(cn.rgb_curves(squared, 0.0, 1.0, 1.0, A), A ** 2, atol=2e-5)
    wide = np.repeat(np.linspace(-1.0, 2.0, cn.TABLE_SIZE)[:, None], 3, axis=1)   # identity over [-1, 2]
    np.testing.assert_allclose(cn.rgb_curves(wide, -1.0, 2.0, 0.5, A), A, atol=1e-12)
    big = np.array([[1.5, 2.0, 3.0]])
    np.testing.assert_allclose(cn.rgb_curves(table, 0.0, 1.0, 1.0, big), [[1.0, 1.0, 1.0]])
    np.testing.assert_allclose(cn.rgb_curves(table, 0.0, 1.0, 1.0, big, extrapolate=True), big, atol=1e-9)


def test_luminance_and_srgb():
    np.testing.assert_allclose(cn.luminance(np.ones((1, 3))), [1.0], atol=1e-6)
    assert cn.srgb_to_linear(0.5) == pytest.approx(0.21404114, abs=1e-7)
    assert cn.srgb_to_linear(0.02) == pytest.approx(0.02 / 12.92)


# --- textures ----------------------------------------------------------------------

def gradient(h=8, w=16):
    """Texel (j, i) = (centre u, centre v, 1): a linear function of the position."""
    u = (np.arange(w) + 0.5) / w
    v = (np.arange(h) + 0.5) / h
    return np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((h, w))), axis=-1)


def test_linear_and_cubic_reproduce_a_linear_function_inside():
    tex = gradient()
    uv = RNG.uniform(0.2, 0.8, (300, 2))          # the 4 x 4 cubic footprint stays inside
    for interp in ('LINEAR', 'CUBIC', 'SMART'):
        s = textures.sample(tex, uv, interp, 'EXTEND')
        np.testing.assert_allclose(s[:, :2], uv, atol=1e-12, err_msg=interp)
        np.testing.assert_allclose(s[:, 2], 1.0, atol=1e-12)


def test_closest_takes_the_texel_the_point_lies_in():
    tex = gradient()
    uv = RNG.uniform(0.0, 1.0, (300, 2))
    s = textures.sample(tex, uv, 'CLOSEST', 'REPEAT')
    np.testing.assert_allclose(s[:, 0], (np.floor(uv[:, 0] * 16) + 0.5) / 16)
    np.testing.assert_allclose(s[:, 1], (np.floor(uv[:, 1] * 8) + 0.5) / 8)


def test_extensions():
    tex = gradient()
    uv = np.array([[1.25, 0.3], [-0.25, 0.3], [0.5, 2.0 - 0.3]])
    rep = textures.sample(tex, uv, 'CLOSEST', 'REPEAT')
    np.testing.assert_allclose(rep[:, 0], [(4 + 0.5) / 16, (12 + 0.5) / 16, (8 + 0.5) / 16])
    ext = textures.sample(tex, uv, 'LINEAR', 'EXTEND')
    np.testing.assert_allclose(ext[:2, 0], [15.5 / 16, 0.5 / 16])
    clip = textures.sample(tex, uv, 'LINEAR', 'CLIP')
    np.testing.assert_array_equal(clip[:2], 0.0)
    mir = textures.sample(tex, np.array([[1.25, 0.3], [-0.25, 0.3]]), 'LINEAR', 'MIRROR')
    np.testing.assert_allclose(mir[:, 0], [0.75, 0.25], atol=1e-12)
    # at the edge of the image CLIP fades over half a texel: the outer taps are 0
    edge = textures.sample(tex, np.array([[0.5 / 16 * 0.5, 0.5]]), 'LINEAR', 'CLIP')
    assert 0.0 < edge[0, 2] < 1.0
    with pytest.raises(ValueError):
        textures.sample(tex, uv, 'NEAREST', 'REPEAT')


def test_mapping_types():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(50, 3))
    loc, rot, scale = (0.3, -0.2, 0.1), (0.4, -1.1, 2.0), (2.0, 0.5, 1.5)
    r = textures.euler_xyz(rot)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    # XYZ Euler: X applied first, then Y, then Z
    rx = textures.euler_xyz((rot[0], 0, 0))
    rz = textures.euler_xyz((0, 0, rot[2]))
    ry = textures.euler_xyz((0, rot[1], 0))
    np.testing.assert_allclose(r, rz @ ry @ rx, atol=1e-12)
    point = textures.mapping(v, 'POINT', loc, rot, scale)
    np.testing.assert_allclose(point, (v * scale) @ r.T + loc, atol=1e-12)
    np.testing.assert_allclose(textures.mapping(point, 'TEXTURE', loc, rot, scale), v, atol=1e-12)
    np.testing.assert_allclose(textures.mapping(v, 'VECTOR', loc, rot, scale), (v * scale) @ r.T, atol=1e-12)
    n = textures.mapping(v, 'NORMAL', loc, rot, scale)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    with pytest.raises(ValueError):
        textures.mapping(v, 'OTHER')
