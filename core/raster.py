"""UV triangles to texels: conservative rasterisation for texel bakes (lightmaps).

``rasterize(uv, size)`` finds every texel of a ``size`` x ``size`` image whose
square a UV triangle touches (conservative: closed squares, so a sliver or an
island under one texel still gets the texels it touches), and gives each such
texel exactly one triangle and the barycentrics of the point it is baked at:

* The triangle whose inside reaches deepest over the texel's centre wins
  (score: the signed distance of the centre from the triangle's nearest edge,
  in texels; ties go to the lowest triangle index), so a texel inside a face is
  that face's and a texel on a seam goes to the side that covers more of it.
* The point is the texel centre where the triangle holds it, else the nearest
  point of the triangle to it, moved INSET of the way towards the triangle's
  centroid (so it lies strictly inside: its rays start on that face alone).
* Zero-area UV triangles (all corners on a line) cover no area: they take only
  the texels no other triangle touches, baked at their centroid (barycentrics
  1/3 each), so a render that reads them reads a baked texel.
* UVs outside 0..1 are not wrapped: the parts outside the image are left out
  (a render with the Image Texture's EXTEND reads the border texels there).

Texels are indexed row-major from the bottom row (v = 0), as Blender stores an
image's pixels: texel (i, j) covers u in [i, i+1] / size, v in [j, j+1] / size and
is pixel ``j * size + i``.  ``overlap`` counts texels whose centre lies well inside
two triangles (stacked or mirrored UVs), which a lightmap must not have.
"""
from typing import NamedTuple

import numpy as np

#: How far (as a fraction) a clamped point moves towards the triangle's centroid.
INSET = 1e-3
#: A texel centre this deep (in texels) inside two triangles counts as an overlap.
OVERLAP_DEPTH = 1e-3
#: Twice a UV triangle's area (in texels squared) at most this counts as zero area.
ZERO_AREA = 1e-9
#: Candidate (triangle, texel) pairs handled per block (memory bound).
BLOCK = 1 << 21


class Raster(NamedTuple):
    """``pixels`` (E,) int64 the baked texels (ascending), ``triangles`` (E,) each
    one's triangle, ``bary`` (E, 3) its barycentrics, ``size`` the image side,
    ``overlap`` texels inside two triangles, ``degenerate`` zero-area triangles,
    ``outside`` triangles that reach outside 0..1."""
    pixels: np.ndarray
    triangles: np.ndarray
    bary: np.ndarray
    size: int
    overlap: int
    degenerate: int
    outside: int


def _edge_frames(p):
    """Per triangle (T, 3, 2) inward edge normals (unit) and (T, 3) offsets, so that
    n . x - d is the signed distance of x inside each edge; and (T,) twice the
    signed area."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    sign = np.where(area2 < 0, -1.0, 1.0)
    starts = np.stack([a, b, c], axis=1)
    ends = np.stack([b, c, a], axis=1)
    e = ends - starts
    n = np.stack([-e[..., 1], e[..., 0]], axis=-1) * sign[:, None, None]
    length = np.sqrt((n * n).sum(axis=-1))
    n = n / np.where(length > 0, length, 1.0)[..., None]
    d = (n * starts).sum(axis=-1)
    return n, d, area2


def _candidates(lo, hi, size):
    """(triangle, i, j) of every texel in each triangle's closed pixel box, clipped
    to the image."""
    i0 = np.clip(np.floor(lo[:, 0]).astype(np.int64), 0, size - 1)
    j0 = np.clip(np.floor(lo[:, 1]).astype(np.int64), 0, size - 1)
    i1 = np.clip(np.floor(hi[:, 0]).astype(np.int64), 0, size - 1)
    j1 = np.clip(np.floor(hi[:, 1]).astype(np.int64), 0, size - 1)
    inside = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] <= size) & (lo[:, 1] <= size)
    w = np.where(inside, i1 - i0 + 1, 0)
    h = np.where(inside, j1 - j0 + 1, 0)
    count = w * h
    tri = np.repeat(np.arange(len(lo)), count)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    k = np.arange(int(count.sum())) - np.repeat(first, count)
    ww = w[tri]
    return tri, i0[tri] + k % np.maximum(ww, 1), j0[tri] + k // np.maximum(ww, 1)


def _closest_bary(p, x):
    """Barycentrics (M, 3) of the point of triangles p (M, 3, 2) nearest to x (M, 2)."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    v0, v1, v2 = b - a, c - a, x - a
    d00 = (v0 * v0).sum(1)
    d01 = (v0 * v1).sum(1)
    d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1)
    d21 = (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 0, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.stack([1.0 - v - w, v, w], axis=1)
    out = bary.copy()
    bad = (bary < 0).any(axis=1)
    if bad.any():
        best = np.full(int(bad.sum()), np.inf)
        pick = np.zeros((int(bad.sum()), 3))
        pb, xb = p[bad], x[bad]
        for s, e in ((0, 1), (1, 2), (2, 0)):
            seg = pb[:, e] - pb[:, s]
            ll = (seg * seg).sum(1)
            t = np.clip(((xb - pb[:, s]) * seg).sum(1) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
            q = pb[:, s] + seg * t[:, None]
            dist = ((xb - q) ** 2).sum(1)
            closer = dist < best
            best = np.where(closer, dist, best)
            cand = np.zeros_like(pick)
            cand[:, s] = 1.0 - t
            cand[:, e] = t
            pick[closer] = cand[closer]
        out[bad] = pick
    return out


def rasterize(uv, size):
    """The texels of ``size`` x ``size`` that UV triangles ``uv`` (T, 3, 2) touch (Raster)."""
    size = int(size)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 3, 2)
    p = uv * size
    finite = np.isfinite(p).all(axis=(1, 2))
    p = np.where(finite[:, None, None], p, 0.0)
    n, d, area2 = _edge_frames(p)
    flat = ~finite | (np.abs(area2) <= ZERO_AREA)
    outside = int((finite & ((uv < 0) | (uv > 1)).any(axis=(1, 2))).sum())
    lo, hi = p.min(axis=1), p.max(axis=1)
    best_score = np.full(size * size, -np.inf)
    best_tri = np.full(size * size, -1, dtype=np.int64)
    deep = np.zeros(size * size, dtype=np.int32)
    solid = np.flatnonzero(~flat)
    # Candidates in blocks of triangles, so the (triangle, texel) pairs stay bounded.
    clo, chi = np.clip(lo[solid], 0, size), np.clip(hi[solid], 0, size)
    cum = np.cumsum((np.floor(chi) - np.floor(clo) + 1).prod(axis=1))
    start = 0
    while start < len(solid):
        base = cum[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(cum, base + BLOCK, side="right")))
        tris = solid[start:stop]
        start = stop
        t, i, j = _candidates(lo[tris], hi[tris], size)
        t = tris[t]
        centre = np.stack([i + 0.5, j + 0.5], axis=1)
        dist = (n[t] * centre[:, None, :]).sum(-1) - d[t]               # (M, 3) inside distances
        reach = 0.5 * np.abs(n[t]).sum(-1)                              # half the square's extent
        touch = (dist + reach >= 0).all(axis=1)
        t, pix, score = t[touch], (j * size + i)[touch], dist[touch].min(axis=1)
        np.add.at(deep, pix[score > OVERLAP_DEPTH], 1)
        # Keep the highest score per texel (ties: lowest triangle index).
        order = np.lexsort((t, -score, pix))
        pix, t, score = pix[order], t[order], score[order]
        head = np.concatenate([[True], pix[1:] != pix[:-1]]) if len(pix) else np.zeros(0, bool)
        pix, t, score = pix[head], t[head], score[head]
        better = (score > best_score[pix]) | ((score == best_score[pix]) & (t < best_tri[pix])) | \
            (best_tri[pix] < 0)
        best_score[pix[better]] = score[better]
        best_tri[pix[better]] = t[better]
    # Zero-area triangles: the texels of their points that no other triangle took.
    degenerate = np.flatnonzero(finite & flat)
    for k in degenerate:
        pts = np.concatenate([p[k], p[k].mean(axis=0, keepdims=True)])
        inside = (pts >= 0).all(axis=1) & (pts <= size).all(axis=1)
        ij = np.clip(np.floor(pts[inside]).astype(np.int64), 0, size - 1)
        for pix in np.unique(ij[:, 1] * size + ij[:, 0]):
            if best_tri[pix] < 0:
                best_tri[pix] = k
    pixels = np.flatnonzero(best_tri >= 0)
    tri = best_tri[pixels]
    centre = np.stack([pixels % size + 0.5, pixels // size + 0.5], axis=1)
    bary = np.full((len(pixels), 3), 1.0 / 3.0)
    solid_rows = ~flat[tri]
    if solid_rows.any():
        b = _closest_bary(p[tri[solid_rows]], centre[solid_rows])
        bary[solid_rows] = b * (1.0 - INSET) + INSET / 3.0
    return Raster(pixels, tri, bary, size, int((deep > 1).sum()), int(len(degenerate)), outside)


def image_mask(raster):
    """(size, size) bool: the baked texels (rows from v = 0)."""
    mask = np.zeros(raster.size * raster.size, dtype=bool)
    mask[raster.pixels] = True
    return mask.reshape(raster.size, raster.size)
