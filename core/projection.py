"""Environment maps to spherical-harmonic lighting coefficients (Cycles' conventions).

Equirectangular maps (README "Conventions", FIELD_NOTES "Mapping conventions"):
an image (H, W, C) has row 0 at the top (+Z, v = 1).  Direction d maps to

    u = (pi - atan2(d.y, d.x)) / (2 pi),   v = 0.5 + asin(d.z) / pi,

so the pixel centre of row j, column k has polar angle theta_j = (j + 0.5) pi / H
(from +Z) and azimuth phi_k = atan2(y, x) = pi - 2 pi (k + 0.5) / W.  The image
centre (u = v = 0.5) looks along +X, u = 0.25 along +Y, u = 0.75 along -Y and the
left/right edge (u = 0 or 1) along -X.

Projection c_i = integral f(w) Y_i(w) dw is a product quadrature: the sum over phi
is done first, per row, against cos(m phi) and sin(m phi) (exact for trigonometric
polynomials of degree < W); the sum over rows uses Fejer's first-rule weights in
cos(theta) at the pixel-centre rows (exact for polynomials in cos(theta) of degree
< H).  So for order L, products Y_i Y_j (and the projection of any map sampled
from a function of order L) are integrated exactly when H >= 2L and W >= 2L.  The
work is O(H W L), never an (H W, L^2) basis matrix.

Mirror-ball maps use Cycles' ``direction_to_mirrorball``: the camera looks along
+Y at a mirror ball, the image centre reflects -Y, the rim reflects +Y, and the
map is Lambert's azimuthal equal-area projection, so every texel inside the ball
subtends the same solid angle, 16 / (W H) (a 4 pi sphere over a disk of area
pi/4 in (u, v)).

Everything here is pure numpy (no bpy).
"""
import functools
import math

import numpy as np

from .sh import check_order, eval_sh, num_coeffs, sh_index

__all__ = [
    "equirect_directions",
    "equirect_uv_to_direction",
    "direction_to_equirect_uv",
    "fejer_row_weights",
    "required_resolution",
    "downsample_area",
    "project_equirect",
    "direction_to_mirrorball",
    "mirrorball_to_direction",
    "project_mirror_ball",
    "constant_coefficients",
    "reconstruct",
    "reconstruct_equirect",
]

_ROW_CHUNK = 64          # rows converted to float64 at a time (bounds memory)
_POINT_CHUNK = 2048      # directions per eval_sh call: small blocks stay in cache (3-4x faster than 64k)

_RIM_TEXELS = 2

#: Rows per band used by required_resolution (see its docstring for the measurement).
ROWS_PER_BAND = 16


# ---------------------------------------------------------------------------
# Equirectangular mapping
# ---------------------------------------------------------------------------

def equirect_uv_to_direction(u, v):
    """Unit direction(s) (..., 3) for equirect coordinates u, v (inverse of the map)."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    phi = np.pi - 2.0 * np.pi * u
    theta = np.pi * (1.0 - v)
    st = np.sin(theta)
    return np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)), axis=-1)


def equirect_directions(H, W):
    """Pixel-centre directions of an (H, W) equirect image, float64 (H, W, 3), row 0 = top."""
    H, W = _check_size(H, W)
    u = (np.arange(W) + 0.5) / W
    v = 1.0 - (np.arange(H) + 0.5) / H
    return equirect_uv_to_direction(u[None, :], v[:, None])


def direction_to_equirect_uv(dirs):
    """Cycles' equirect coordinates (u, v) of directions (..., 3); need not be unit.

    u = (pi - atan2(y, x)) / (2 pi) in [0, 1], v = 0.5 + asin(z / |d|) / pi, v = 1 at +Z.
    A zero vector gives (0.5, 0.5).
    """
    d = np.asarray(dirs, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have a last axis of 3, got shape {d.shape}")
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    n = np.sqrt(x * x + y * y + z * z)
    zn = np.divide(z, n, out=np.zeros_like(z), where=n > 0)
    u = (np.pi - np.arctan2(y, x)) / (2.0 * np.pi)
    v = 0.5 + np.arcsin(np.clip(zn, -1.0, 1.0)) / np.pi
    return u, v


def _check_size(H, W):
    for name, n in (("H", H), ("W", W)):
        if isinstance(n, bool) or int(n) != n or int(n) < 1:
            raise ValueError(f"image size {name} must be a positive whole number, got {n!r}")
    return int(H), int(W)


# ---------------------------------------------------------------------------
# Quadrature
# ---------------------------------------------------------------------------

@functools.lru_cache(maxsize=32)
def _fejer_cached(H):
    theta = (np.arange(H) + 0.5) * np.pi / H
    k = np.arange(1, H // 2 + 1)
    w = np.ones(H)
    if k.size:
        # (H, H/2) at most 2048 x 1024 doubles; done once per H (cached)
        w -= 2.0 * (np.cos(2.0 * np.outer(theta, k)) / (4.0 * k * k - 1.0)).sum(axis=1)
    w *= 2.0 / H
    w.flags.writeable = False
    return w


def fejer_row_weights(H):
    """Fejer first-rule weights in x = cos(theta) at theta_j = (j + 0.5) pi / H.

    sum_j w_j p(cos theta_j) = integral_{-1}^{1} p(x) dx for every polynomial p of
    degree <= H - 1; the weights are positive and sum to 2.  The solid-angle
    weight of texel (j, k) of an (H, W) equirect map is w_j * 2 pi / W.
    """
    H, _ = _check_size(H, 1)
    return _fejer_cached(H).copy()


def required_resolution(order):
    """Smallest equirect size (H, W) = (max(2L, 16 L), 2 H) that order L needs.

    Rule and reason: the quadrature is exact for order L as soon as H >= 2L
    (and W >= 2L).  The margin (16 rows per band, as in FIELD_NOTES' 256 x 128
    at L = 8) is for the automatic box-average downsample in
    project_equirect: a box of width pi / H attenuates band l by about
    1 - (l pi / H)^2 / 24 and mixes the rows' solid angles, which at 16 L rows
    stays below 0.2% for maps whose light is spread out.  W = 2H keeps equal
    angular steps in theta and phi.

    Measured (relative coefficient error ||c_auto - c_full|| / ||c_full||
    against the exact projection of the full map):
      * band-limited maps (order 5 and 10) sampled at 2048 x 1024: 0.03%;
      * a sky gradient plus an 8-degree sun, 1024 x 512, orders 3..10: <= 0.06%;
      * Blender's bundled HDRIs (1024 x 512), order 5 at 80 rows / order 10 at
        160 rows: courtyard, forest, studio, sunset 0.06-0.3%; but city,
        interior, night and sunrise (many small bright lights) 1-2%, and still
        about 1% at 256 rows: box averaging moves a point light to the centre
        of its coarse texel, a first-order error no margin short of the full
        resolution removes.  Use downsample=False for such maps (it is not
        slower, see project_equirect).
    """
    order = check_order(order)
    H = max(2 * order, ROWS_PER_BAND * order)
    return H, 2 * H


# ---------------------------------------------------------------------------
# Area-preserving downsample
# ---------------------------------------------------------------------------

def _area_axis0(x, n2):
    """Box-average axis 0 of x (float64) from n to n2 <= n cells, exact fractional overlaps."""
    n = x.shape[0]
    if n2 == n:
        return x
    if n % n2 == 0:
        f = n // n2
        return x.reshape((n2, f) + x.shape[1:]).mean(axis=1)
    # Scaled units: source cell j spans [j n2, (j+1) n2], destination d spans
    # [d n, (d+1) n]; both grids share 0 and n n2.  Each source cell meets at most
    # two destination cells (n >= n2), the one holding its start and the next.
    j = np.arange(n, dtype=np.int64)
    start = j * n2
    end = start + n2
    d = start // n
    split = np.minimum(end, (d + 1) * n)
    w_left = (split - start) / n
    w_right = (end - split) / n
    first = np.searchsorted(d, np.arange(n2))      # strictly increasing since n >= n2
    shape = (n,) + (1,) * (x.ndim - 1)
    out = np.add.reduceat(x * w_left.reshape(shape), first, axis=0)
    spill = np.add.reduceat(x * w_right.reshape(shape), first, axis=0)
    out[1:] += spill[:-1]                            # spill[-1] is exactly 0
    return out


def downsample_area(image, H2, W2):
    """Area-preserving (box-average) downsample of (H, W[, C]) to (H2, W2[, C]), float64.

    Each output texel is the average of the input over its footprint, with
    fractional overlap weights when the sizes do not divide (integer factors
    take a reshape-mean fast path).  So the plain texel mean is preserved (to
    rounding).  Needs 1 <= H2 <= H and 1 <= W2 <= W; upsampling is refused.
    The input is read in row blocks, so a large float32 map is never copied
    whole to float64.
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {img.shape}")
    H, W = img.shape[:2]
    H2, W2 = _check_size(H2, W2)
    if H2 > H or W2 > W:
        raise ValueError(f"downsample_area cannot upsample ({H}x{W} -> {H2}x{W2})")
    cols = np.empty((H, W2) + img.shape[2:], dtype=np.float64)
    for r0 in range(0, H, _ROW_CHUNK):
        blk = np.asarray(img[r0:r0 + _ROW_CHUNK], dtype=np.float64)
        cols[r0:r0 + _ROW_CHUNK] = np.moveaxis(_area_axis0(np.moveaxis(blk, 1, 0), W2), 0, 1)
    return _area_axis0(cols, H2)


def _auto_size(H, W, order):
    """Target size for the automatic downsample: an integer factor when one fits."""
    Hr, Wr = required_resolution(order)
    fmax = min(H // Hr, W // Wr)
    if fmax < 2:
        return H, W
    for f in range(fmax, 1, -1):
        if H % f == 0 and W % f == 0:
            return H // f, W // f
    return H // fmax, W // fmax


# ---------------------------------------------------------------------------
# Projection
# ---------------------------------------------------------------------------

def _as_image(image):
    img = np.asarray(image)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    if img.ndim != 3 or img.shape[0] < 1 or img.shape[1] < 1 or img.shape[2] < 1:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {np.shape(image)}")
    if not np.issubdtype(img.dtype, np.number) or np.iscomplexobj(img):
        raise ValueError(f"image must hold real numbers, got dtype {img.dtype}")
    return img, squeeze


def _check_finite(img):
    for r0 in range(0, img.shape[0], 4 * _ROW_CHUNK):
        if not np.isfinite(img[r0:r0 + 4 * _ROW_CHUNK]).all():
            raise ValueError("image holds NaN or Inf values; clean it with core.hdri.sanitize first")


def _legendre_rows(theta, order):
    """A[j, i] = Y_i at (theta_j, phi = 0), so Y_l^{+-m}(theta, phi) = A[:, (l, m)] * (cos | sin)(m phi)."""
    dirs = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=-1)
    return eval_sh(dirs, order)


def _coefficient_layout(order):
    """For each coefficient i: (column of A holding its theta factor, trig column)."""
    a_col = np.empty(num_coeffs(order), dtype=np.int64)
    t_col = np.empty(num_coeffs(order), dtype=np.int64)
    for l in range(order):
        for m in range(-l, l + 1):
            i = sh_index(l, m)
            a_col[i] = sh_index(l, abs(m))
            t_col[i] = 0 if m == 0 else (2 * m - 1 if m > 0 else 2 * (-m))
    return a_col, t_col


def _project_grid(img, order):
    """Exact product quadrature of an (H, W, C) equirect map; returns (L^2, C) float64."""
    H, W, C = img.shape
    phi = np.pi - 2.0 * np.pi * (np.arange(W) + 0.5) / W
    trig = np.empty((W, 2 * order - 1))
    trig[:, 0] = 1.0
    for m in range(1, order):
        trig[:, 2 * m - 1] = np.cos(m * phi)
        trig[:, 2 * m] = np.sin(m * phi)
    # per-row azimuthal sums F[j, c, t] = sum_k f[j, k, c] trig[k, t]
    F = np.empty((H, C, 2 * order - 1))
    for r0 in range(0, H, _ROW_CHUNK):
        blk = np.asarray(img[r0:r0 + _ROW_CHUNK], dtype=np.float64)
        F[r0:r0 + _ROW_CHUNK] = np.matmul(blk.transpose(0, 2, 1), trig)
    theta = (np.arange(H) + 0.5) * np.pi / H
    wrow = _fejer_cached(H) * (2.0 * np.pi / W)
    a_col, t_col = _coefficient_layout(order)
    A = _legendre_rows(theta, order)[:, a_col] * wrow[:, None]      # (H, L^2)
    return np.einsum("ji,jci->ic", A, F[:, :, t_col])


def project_equirect(image, order, downsample=True):
    """SH coefficients of an equirect environment map, float64 (order^2, C).

    image: (H, W, C) (C = 3 for RGB; any C works) or (H, W) -> (order^2,).
    Row 0 is the top (+Z).  Values must be finite (see core.hdri.sanitize).

    downsample=True box-averages the map first when it is at least twice
    required_resolution(order) in both axes (by the largest integer factor
    that divides both sizes, else by a fractional one); see
    required_resolution for what that costs (<= 0.3% on maps with spread-out
    light, 1-2% on maps lit by many point lights).  downsample=False gives
    the exact quadrature of the map as given.  Both are O(H W L) and about
    equally fast (measured on 4096 x 2048 at order 10: ~0.25 s either way,
    the float64 conversion dominates), so the downsample buys no speed here.
    Maps smaller than required are projected as they are (bands above H/2
    then alias, but a constant map stays exact).
    """
    order = check_order(order)
    img, squeeze = _as_image(image)
    _check_finite(img)
    H, W = img.shape[:2]
    if downsample:
        H2, W2 = _auto_size(H, W, order)
        if (H2, W2) != (H, W):
            img = downsample_area(img, H2, W2)
    coeffs = _project_grid(img, order)
    return coeffs[:, 0] if squeeze else coeffs


# ---------------------------------------------------------------------------
# Mirror ball
# ---------------------------------------------------------------------------

def mirrorball_to_direction(u, v):
    """Cycles' mirrorball_to_direction: (u, v) in [0, 1]^2 -> (dirs (..., 3), inside mask).

    Ball point (x, z) = (2u - 1, 2v - 1), normal n = (x, -sqrt(1 - x^2 - z^2), z),
    the view ray I = (0, -1, 0) reflected: R = 2 (n.I) n - I.  Outside the ball
    (x^2 + z^2 > 1) Cycles returns a zero vector; so does this (mask False).
    """
    x = 2.0 * np.asarray(u, dtype=np.float64) - 1.0
    z = 2.0 * np.asarray(v, dtype=np.float64) - 1.0
    x, z = np.broadcast_arrays(x, z)
    r2 = x * x + z * z
    inside = r2 <= 1.0
    s = np.sqrt(np.maximum(1.0 - r2, 0.0))      # = n.I
    d = np.stack([2.0 * s * x, 2.0 * r2 - 1.0, 2.0 * s * z], axis=-1)
    d[~inside] = 0.0
    return d, inside


def direction_to_mirrorball(dirs):
    """Cycles' direction_to_mirrorball: directions (..., 3) (normalised here) -> (u, v).

    With d unit, div = sqrt(2 (1 - d.y)); u = (d.x / div + 1) / 2, v = (d.z / div + 1) / 2.
    -Y maps to the centre, +Y to (0.5, 0.5) as in Cycles (it is the whole rim
    in the limit).  v = 1 is the top row of the image.
    """
    d = np.asarray(dirs, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have a last axis of 3, got shape {d.shape}")
    n = np.sqrt(np.einsum("...i,...i->...", d, d))
    d = d / np.where(n > 0, n, 1.0)[..., None]
    div = 2.0 * np.sqrt(np.maximum(-0.5 * (d[..., 1] - 1.0), 0.0))
    safe = np.where(div > 0, div, 1.0)
    u = 0.5 * (d[..., 0] / safe + 1.0)
    v = 0.5 * (d[..., 2] / safe + 1.0)
    return u, v


def _mirrorball_samples(H, W, supersample):
    """Quadrature points of an (H, W) mirror-ball image inside the ball.

    Returns (texel flat index, direction (N, 3), weight (N,)) with weights in
    steradians summing to 4 pi.  Texels wholly inside the ball use their centre
    (solid angle 16 / (W H)); texels crossing the rim are split into
    supersample^2 sub-texels, and those whose centre is inside the ball keep
    their share.  The weights are then scaled by the (small) factor that makes
    them sum to exactly 4 pi.
    """
    ku = np.arange(W)
    jv = np.arange(H)
    # texel extents in ball coordinates x = 2u - 1, z = 2v - 1 (row 0 = top = v 1)
    x0 = 2.0 * ku / W - 1.0
    x1 = 2.0 * (ku + 1) / W - 1.0
    z1 = 1.0 - 2.0 * jv / H
    z0 = 1.0 - 2.0 * (jv + 1) / H
    far_x = np.maximum(np.abs(x0), np.abs(x1))
    far_z = np.maximum(np.abs(z0), np.abs(z1))
    near_x = np.where(x0 * x1 <= 0, 0.0, np.minimum(np.abs(x0), np.abs(x1)))
    near_z = np.where(z0 * z1 <= 0, 0.0, np.minimum(np.abs(z0), np.abs(z1)))
    # texels near the rim (within RIM_TEXELS texels) are supersampled: there the map
    # from (u, v) to the sphere is singular (d beta / dr ~ 1 / sqrt(1 - r^2))
    r_in = max(0.0, 1.0 - _RIM_TEXELS * 2.0 / min(H, W))
    full = (far_z[:, None] ** 2 + far_x[None, :] ** 2) <= r_in * r_in
    edge = ~full & ((near_z[:, None] ** 2 + near_x[None, :] ** 2) < 1.0)
    area = 16.0 / (W * H)

    idx_full = np.flatnonzero(full)
    jj, kk = np.divmod(idx_full, W)
    d_full, _ = mirrorball_to_direction((kk + 0.5) / W, 1.0 - (jj + 0.5) / H)
    w_full = np.full(idx_full.size, area)

    s = int(supersample)
    idx_edge = np.flatnonzero(edge)
    je, ke = np.divmod(idx_edge, W)
    off = (np.arange(s) + 0.5) / s
    su = (ke[:, None, None] + off[None, None, :]) / W
    sv = 1.0 - (je[:, None, None] + off[None, :, None]) / H
    su, sv = np.broadcast_arrays(su, sv)
    d_sub, inside = mirrorball_to_direction(su, sv)
    tex_sub = np.broadcast_to(idx_edge[:, None, None], su.shape)
    idx = np.concatenate([idx_full, tex_sub[inside]])
    dirs = np.concatenate([d_full, d_sub[inside]])
    w = np.concatenate([w_full, np.full(int(inside.sum()), area / (s * s))])
    if w.size:
        w *= 4.0 * np.pi / w.sum()
    return idx, dirs, w


def _required_ball_size(order):
    return 4 * required_resolution(order)[0]


def project_mirror_ball(image, order, downsample=True, supersample=8):
    """SH coefficients of a MIRROR_BALL environment image, float64 (order^2, C).

    The image (H, W, C) or (H, W) is what Blender's Environment Texture with
    projection MIRROR_BALL reads: u across the width, v = 1 at the top row,
    through Cycles' direction_to_mirrorball (see the module docstring).  Texels
    outside the ball are ignored.  Because the map is equal-area, each texel
    inside the ball weighs 16 / (W H) sr, taken at its centre direction;
    texels within 2 texels of the rim are supersampled (supersample^2 points,
    kept where inside the ball).

    downsample=True first box-averages a ball larger than 4x the equirect
    required_resolution(order) rows by an integer factor (an equal-area map, so
    a box average in the image is a solid-angle average on the sphere); rim
    texels are averaged over their inside part only.

    Measured relative coefficient error on balls rendered (at texel centres)
    from random band-limited functions: 8e-4 (order 3, 128^2), 1.4e-3
    (order 5, 256^2), 3.5e-3 (order 8, 256^2), about 3e-4 (order 5, 512^2),
    falling about as S^-1.5: the rim, where a texel stands for a long arc of
    the sphere near +Y, limits it.  The automatic downsample changes the
    result by 2e-4 (order 5, 1024^2 -> 512^2) to 5e-4 (order 10, 2048^2 ->
    1024^2).  Cost about 1 s for a 1024^2 ball at order 10 (eval_sh per texel).
    """
    order = check_order(order)
    img, squeeze = _as_image(image)
    _check_finite(img)
    H, W, C = img.shape
    if downsample:
        need = _required_ball_size(order)
        f = min(H // need, W // need)
        while f >= 2 and (H % f or W % f):
            f -= 1
        if f >= 2:
            img, H, W = _downsample_ball(img, f), H // f, W // f
    idx, dirs, w = _mirrorball_samples(H, W, supersample)
    flat = img.reshape(H * W, C)
    out = np.zeros((num_coeffs(order), C))
    for p0 in range(0, idx.size, _POINT_CHUNK):
        sl = slice(p0, p0 + _POINT_CHUNK)
        vals = np.asarray(flat[idx[sl]], dtype=np.float64) * w[sl, None]
        out += eval_sh(dirs[sl], order).T @ vals
    return out[:, 0] if squeeze else out


def _downsample_ball(img, f):
    """Integer-factor box average of a mirror-ball image over the inside of the ball only."""
    H, W, C = img.shape
    # coverage of each fine texel (fraction inside the ball), by 4x4 supersampling
    s = 4
    off = (np.arange(s) + 0.5) / s
    x = 2.0 * (np.arange(W)[:, None] + off[None, :]) / W - 1.0          # (W, s)
    z = 1.0 - 2.0 * (np.arange(H)[:, None] + off[None, :]) / H          # (H, s)
    inside = (z[:, None, :, None] ** 2 + x[None, :, None, :] ** 2) <= 1.0  # (H, W, s, s)
    cov = inside.mean(axis=(2, 3))
    num = np.empty((H // f, W // f, C))
    for r0 in range(0, H, f * _ROW_CHUNK):
        blk = np.asarray(img[r0:r0 + f * _ROW_CHUNK], dtype=np.float64) * cov[r0:r0 + f * _ROW_CHUNK, :, None]
        h = blk.shape[0] // f
        num[r0 // f:r0 // f + h] = blk.reshape(h, f, W // f, f, C).sum(axis=(1, 3))
    den = cov.reshape(H // f, f, W // f, f).sum(axis=(1, 3))
    return num / np.where(den > 0, den, 1.0)[..., None]


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------

def constant_coefficients(rgb, order):
    """Coefficients (order^2, C) of a constant environment of colour rgb (C values).

    Only band 0 is nonzero: c_0 = rgb * sqrt(4 pi) (Y_0^0 = 1 / sqrt(4 pi)).
    A scalar gives grey (order^2, 3).
    """
    order = check_order(order)
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.ndim == 0:
        rgb = np.repeat(rgb, 3)
    if rgb.ndim != 1:
        raise ValueError(f"rgb must be a scalar or a 1-D colour, got shape {rgb.shape}")
    out = np.zeros((num_coeffs(order), rgb.size))
    out[0] = rgb * math.sqrt(4.0 * math.pi)
    return out


def order_of(n):
    order = math.isqrt(int(n))
    if order * order != n or order < 1:
        raise ValueError(f"coefficient count must be a square (order^2), got {n}")
    return check_order(order)


def _coefficient_columns(coeffs):
    """(coefficients as float64 (order^2, C), whether the input was 1-D, order)."""
    c = np.asarray(coeffs, dtype=np.float64)
    squeeze = c.ndim == 1
    if squeeze:
        c = c[:, None]
    if c.ndim != 2:
        raise ValueError(f"coefficients must be (order^2,) or (order^2, C), got shape {c.shape}")
    return c, squeeze, order_of(c.shape[0])


def reconstruct(coeffs, dirs):
    """Evaluate the SH expansion at directions: (..., 3) dirs -> (..., C) (or (...,) for 1-D coeffs)."""
    c, squeeze, order = _coefficient_columns(coeffs)
    d = np.asarray(dirs, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have a last axis of 3, got shape {d.shape}")
    lead = d.shape[:-1]
    d = d.reshape(-1, 3)
    out = np.empty((d.shape[0], c.shape[1]))
    for p0 in range(0, d.shape[0], _POINT_CHUNK):
        out[p0:p0 + _POINT_CHUNK] = eval_sh(d[p0:p0 + _POINT_CHUNK], order) @ c
    out = out.reshape(lead + (c.shape[1],))
    return out[..., 0] if squeeze else out


def reconstruct_equirect(coeffs, H, W):
    """Evaluate the SH expansion at the pixel centres of an (H, W) equirect grid.

    Returns float64 (H, W, C) (or (H, W) for 1-D coeffs), row 0 at the top,
    the same grid as equirect_directions(H, W).  Separable, like the
    projection: O(H L^2 C + H W L C) work, no (H W, L^2) matrix.
    """
    c, squeeze, order = _coefficient_columns(coeffs)
    H, W = _check_size(H, W)
    theta = (np.arange(H) + 0.5) * np.pi / H
    phi = np.pi - 2.0 * np.pi * (np.arange(W) + 0.5) / W
    A = _legendre_rows(theta, order)
    a_col, t_col = _coefficient_layout(order)
    # M[j, t, c] = sum over coefficients i with trig column t of A[j, a_col[i]] c[i]
    M = np.zeros((H, 2 * order - 1, c.shape[1]))
    for t in range(2 * order - 1):
        sel = np.flatnonzero(t_col == t)
        M[:, t] = A[:, a_col[sel]] @ c[sel]
    trig = np.empty((W, 2 * order - 1))
    trig[:, 0] = 1.0
    for m in range(1, order):
        trig[:, 2 * m - 1] = np.cos(m * phi)
        trig[:, 2 * m] = np.sin(m * phi)
    out = np.einsum("jtc,kt->jkc", M, trig)
    return out[..., 0] if squeeze else out
