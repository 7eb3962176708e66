"""Colour nodes of Blender's shader editor, evaluated per sample in numpy.

Each function follows Cycles' SVM kernel (``svm/color_util.h``, ``svm/mix.h``,
``svm/hsv.h``, ``svm/gamma.h``, ``svm/brightness.h``, ``svm/ramp.h``), so that
an albedo read here equals what a Cycles bake samples.  Colours are (N, 3)
arrays, factors (N,) arrays or scalars; nothing is clamped unless the node does.

* ``mix(blend, fac, a, b, clamp)``: the Mix node (colour) and the legacy Mix RGB
  node, every blend mode; the factor is clamped to [0, 1] as Cycles does.
* ``ramp_lookup(table, x, interpolate, extrapolate)``: a Color Ramp or RGB
  Curves table (Cycles bakes both into 256 entries and interpolates linearly
  between them; the adapter builds the table with Blender's own ``evaluate``).
* ``rgb_curves(table, min_x, max_x, fac, color)``, ``hue_saturation_value``,
  ``invert``, ``gamma``, ``bright_contrast``.
* ``rgb_to_hsv`` / ``hsv_to_rgb``, ``luminance`` (the implicit colour-to-float
  conversion), ``srgb_to_linear``.

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

__all__ = ["BLENDS", "mix", "ramp_lookup", "rgb_curves", "hue_saturation_value", "invert",
           "gamma", "bright_contrast", "rgb_to_hsv", "hsv_to_rgb", "luminance", "srgb_to_linear",
           "TABLE_SIZE", "REC709_LUMINANCE"]

#: Entries of a Color Ramp / RGB Curves table (Cycles' RAMP_TABLE_SIZE).
TABLE_SIZE = 256
#: Rec.709 luminance weights: Blender's colour-to-float conversion in the default
#: (Linear Rec.709) working space.
REC709_LUMINANCE = (0.2126729, 0.7151522, 0.0721750)


def _fac(fac, n):
    f = np.asarray(fac, dtype=np.float64)
    return np.broadcast_to(f.reshape(-1, 1) if f.ndim else f, (n, 1))


def _colors(c):
    return np.asarray(c, dtype=np.float64).reshape(-1, 3)


def srgb_to_linear(c):
    """The sRGB decoding curve (IEC 61966-2-1), elementwise."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def luminance(rgb, weights=REC709_LUMINANCE):
    """Colour -> float, as a colour socket linked into a float input converts."""
    return _colors(rgb) @ np.asarray(weights, dtype=np.float64)


def rgb_to_hsv(rgb):
    """(N, 3) RGB -> HSV, hue in [0, 1), as Cycles' rgb_to_hsv (0 hue for greys)."""
    rgb = _colors(rgb)
    cmax, cmin = rgb.max(axis=1), rgb.min(axis=1)
    delta = cmax - cmin
    s = np.where(cmax != 0.0, delta / np.where(cmax != 0.0, cmax, 1.0), 0.0)
    has = s != 0.0
    c = (cmax[:, None] - rgb) / np.where(has, delta, 1.0)[:, None]
    h = np.where(rgb[:, 0] == cmax, c[:, 2] - c[:, 1],
                 np.where(rgb[:, 1] == cmax, 2.0 + c[:, 0] - c[:, 2], 4.0 + c[:, 1] - c[:, 0])) / 6.0
    h = np.where(h < 0.0, h + 1.0, h)
    return np.stack([np.where(has, h, 0.0), s, cmax], axis=1)


def hsv_to_rgb(hsv):
    """(N, 3) HSV -> RGB, as Cycles' hsv_to_rgb."""
    hsv = _colors(hsv)
    h, s, v = hsv[:, 0], hsv[:, 1], hsv[:, 2]
    h6 = np.where(h == 1.0, 0.0, h) * 6.0
    i = np.floor(h6)
    f = h6 - i
    p, q, t = v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f))
    table = np.stack([np.stack(x, axis=1) for x in
                      ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))])
    k = np.clip(i, 0, 5).astype(np.int64)
    out = table[k, np.arange(len(h))]
    return np.where((s != 0.0)[:, None], out, v[:, None])


def _lerp(a, b, t):
    return (1.0 - t) * a + t * b


def _hsv_blend(a, b, t, mode):
    ha, hb = rgb_to_hsv(a), rgb_to_hsv(b)
    out = ha.copy()
    if mode == 'HUE':
        out[:, 0] = hb[:, 0]
        return np.where((hb[:, 1] != 0.0)[:, None], _lerp(a, hsv_to_rgb(out), t), a)
    if mode == 'COLOR':
        out[:, :2] = hb[:, :2]
        return np.where((hb[:, 1] != 0.0)[:, None], _lerp(a, hsv_to_rgb(out), t), a)
    if mode == 'SATURATION':
        out[:, 1] = _lerp(ha[:, 1], hb[:, 1], t[:, 0])
        return np.where((ha[:, 1] != 0.0)[:, None], hsv_to_rgb(out), a)
    out[:, 2] = _lerp(ha[:, 2], hb[:, 2], t[:, 0])           # VALUE
    return hsv_to_rgb(out)


def _dodge(a, b, t):
    tmp = 1.0 - t * b
    ratio = a / np.where(tmp > 0.0, tmp, 1.0)
    return np.where(a != 0.0, np.where(tmp <= 0.0, 1.0, np.minimum(ratio, 1.0)), a)


def _burn(a, b, t):
    tmp = (1.0 - t) + t * b
    val = 1.0 - (1.0 - a) / np.where(tmp > 0.0, tmp, 1.0)
    return np.where(tmp <= 0.0, 0.0, np.clip(val, 0.0, 1.0))


def _overlay(a, b, t):
    return np.where(a < 0.5, a * (1.0 - t + 2.0 * t * b),
                    1.0 - (1.0 - t + 2.0 * t * (1.0 - b)) * (1.0 - a))


_BLEND = {
    'MIX': lambda a, b, t: _lerp(a, b, t),
    'ADD': lambda a, b, t: a + t * b,
    'MULTIPLY': lambda a, b, t: a * (1.0 - t + t * b),
    'SUBTRACT': lambda a, b, t: a - t * b,
    'SCREEN': lambda a, b, t: 1.0 - (1.0 - t + t * (1.0 - b)) * (1.0 - a),
    'DIVIDE': lambda a, b, t: np.where(b != 0.0, (1.0 - t) * a + t * a / np.where(b != 0.0, b, 1.0), a),
    'DIFFERENCE': lambda a, b, t: _lerp(a, np.abs(a - b), t),
    'EXCLUSION': lambda a, b, t: _lerp(a, np.maximum(a + b - 2.0 * a * b, 0.0), t),
    'DARKEN': lambda a, b, t: _lerp(a, np.minimum(a, b), t),
    'LIGHTEN': lambda a, b, t: _lerp(a, np.maximum(a, b), t),
    'OVERLAY': _overlay,
    'DODGE': _dodge,
    'BURN': _burn,
    'SOFT_LIGHT': lambda a, b, t: (1.0 - t) * a + t * ((1.0 - a) * b * a + a * (1.0 - (1.0 - b) * (1.0 - a))),
    'LINEAR_LIGHT': lambda a, b, t: a + t * (2.0 * b - 1.0),
}
for _mode in ('HUE', 'SATURATION', 'VALUE', 'COLOR'):
    _BLEND[_mode] = (lambda m: lambda a, b, t: _hsv_blend(a, b, t, m))(_mode)
#: Every blend mode of the Mix (colour) and Mix RGB nodes.
BLENDS = tuple(_BLEND)


def mix(blend, fac, a, b, clamp=False, clamp_factor=True):
    """The Mix node on colours: (N, 3).  ``clamp`` clamps the result to [0, 1]."""
    a, b = _colors(a), _colors(b)
    n = max(len(a), len(b))
    a, b = np.broadcast_to(a, (n, 3)), np.broadcast_to(b, (n, 3))
    t = _fac(fac, n)
    if clamp_factor:
        t = np.clip(t, 0.0, 1.0)
    try:
        out = _BLEND[blend](a, b, t)
    except KeyError:
        raise ValueError(f"unknown blend mode {blend!r}") from None
    return np.clip(out, 0.0, 1.0) if clamp else np.asarray(out, dtype=np.float64)


def ramp_lookup(table, x, interpolate=True, extrapolate=False):
    """Cycles' rgb_ramp_lookup: ``table`` (T, C) sampled at x = i / (T - 1);
    x (N,) -> (N, C).  Outside [0, 1] the end entries are held, or, with
    ``extrapolate`` (RGB Curves), continued along the end segments' slopes."""
    table = np.asarray(table, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    size = len(table)
    f = np.clip(np.nan_to_num(x, nan=0.0), 0.0, 1.0) * (size - 1)
    i = np.clip(f.astype(np.int64), 0, size - 1)
    t = (f - i)[:, None]
    out = table[i]
    if interpolate:
        out = np.where(t > 0.0, (1.0 - t) * out + t * table[np.minimum(i + 1, size - 1)], out)
    if extrapolate and size > 1:
        lo, hi = x < 0.0, x > 1.0
        below = table[0] + (table[0] - table[1]) * (-x[:, None]) * (size - 1)
        above = table[-1] + (table[-1] - table[-2]) * (x[:, None] - 1.0) * (size - 1)
        out = np.where(lo[:, None], below, np.where(hi[:, None], above, out))
    return out


def rgb_curves(table, min_x, max_x, fac, color, extrapolate=False):
    """The RGB Curves node: ``table`` (T, 3), each channel's curve after the
    combined C curve, sampled over [min_x, max_x]; outside it the ends are held,
    or continued with ``extrapolate`` (the curves' Extend: Extrapolated)."""
    c = _colors(color)
    span = float(max_x) - float(min_x)
    x = (c - float(min_x)) / (span if span != 0.0 else 1.0)
    out = np.stack([ramp_lookup(table[:, k:k + 1], x[:, k], True, extrapolate)[:, 0] for k in range(3)], axis=1)
    return _lerp(c, out, _fac(fac, len(c)))


def hue_saturation_value(hue, saturation, value, fac, color):
    """The Hue/Saturation/Value node (hue shifted by hue - 0.5; negatives clamped)."""
    c = _colors(color)
    n = len(c)
    hsv = rgb_to_hsv(c)
    hue, saturation, value = (np.broadcast_to(np.asarray(v, dtype=np.float64).reshape(-1), (n,))
                              if np.ndim(v) else np.full(n, float(v)) for v in (hue, saturation, value))
    h = hsv[:, 0] + hue + 0.5
    hsv = np.stack([h - np.floor(h), np.clip(hsv[:, 1] * saturation, 0.0, 1.0), hsv[:, 2] * value], axis=1)
    return np.maximum(_lerp(c, hsv_to_rgb(hsv), _fac(fac, n)), 0.0)


def invert(fac, color):
    c = _colors(color)
    return _lerp(c, 1.0 - c, _fac(fac, len(c)))


def gamma(color, exponent):
    """Each channel above 0 raised to ``exponent``; the others as they are."""
    c = _colors(color)
    e = _fac(exponent, len(c))
    return np.where(c > 0.0, np.power(np.where(c > 0.0, c, 1.0), e), c)


def bright_contrast(color, bright, contrast):
    c = _colors(color)
    n = len(c)
    a = 1.0 + _fac(contrast, n)
    b = _fac(bright, n) - _fac(contrast, n) * 0.5
    return np.maximum(a * c + b, 0.0)
