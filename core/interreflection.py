"""Interreflected diffuse transfer: Sloan, Kautz & Snyder (2002), section 5.

The shadowed transfer T^0 (core.transfer) counts the light that reaches a
vertex straight from the environment.  A ray that is *occluded* does not bring
darkness: it brings the light that the surface it hit sends back.  For a diffuse
surface of albedo rho that is ``rho / pi`` times its irradiance, and its
irradiance under lighting L is ``T(hit) . L``, so bounce b adds::

    T^b(v) = integral_occluded (rho(hit) / pi) T^(b-1)(hit) max(N.w, 0) dw
           ~ (1 / R) sum_k occ_k rho(hit_k) T^(b-1)(hit_k)        (cosine-weighted rays)

The rays have density cos/pi, so each carries the weight pi / R and the pi
cancels the 1/pi of the BRDF.  ``T^(b-1)(hit)`` is interpolated barycentrically
from the hit triangle's vertex transfer (Sloan's scheme), or read at the hit
point itself on a coarse triangle, on whichever side the ray meets, for baked
and unbaked surfaces alike (core.bounce_sources), and ``rho(hit)`` is the hit
surface's albedo at the hit point.  The total is ``T^0 + T^1 + ... + T^N``.
Each bounce uses only the bounce before it (never the running sum), so no path
is counted twice: T^b is exactly the light that has been reflected b times
before it reaches v.  The relit value stays ``albedo(v) (T . L) / pi``; the
receiver's own albedo is applied at relight time, the albedos along the path
are inside T.

Colour.  The albedos along the path are RGB, so from the first bounce on the
transfer is per channel: ``(V, n, 3)``, one SH vector per colour channel.  It is
stored channel-major as ``(V, 3 n)`` (``pack_channels``): R's n coefficients,
then G's, then B's; a scene whose bounces are the same in every channel (grey
albedos) keeps ``(V, n)``.

The gather is linear and the same for every bounce (the rays, their hits and
the albedos do not change), so it is built once as a sparse matrix per channel
(``Gather``) and each bounce is one sparse product: O(nnz n) per bounce, with
nnz at most 3 x the number of gathered rays (entries with the same receiver and
source vertex are merged).

Geometry in closed form (the tests' analytic case).  Inside a sphere, the
cosine-weighted view factor from any point of the surface to a patch of it is
``area / (4 pi r^2)``, whatever the two places.  Cut a cap of height h off a
sphere of radius r: every interior point sees the opening with the same view
factor ``f = h / (2 r)`` and the rest of the cavity with ``1 - f``.  Under a
uniform environment of radiance L, with albedo a everywhere inside, the direct
relit value is ``a L f`` at every point, bounce k adds ``a L f (a (1 - f))^k``
and the infinite series sums to ``a L f / (1 - a (1 - f))``; for a = 1 that is
L: a white cavity in a white furnace disappears, which is energy conservation.

Pure numpy: never imports bpy or mathutils.
"""
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Gather",
    "build_gather",
    "gather",
    "iter_gather",
    "interreflect",
    "barycentric",
    "pack_channels",
    "unpack_channels",
    "relight",
    "MAX_BOUNCES",
]

#: Largest bounce count accepted (each bounce is one sparse product).
MAX_BOUNCES = 64
#: Budget, in float64 values, of one block of the sparse product.
_BLOCK_VALUES = 2_000_000


@dataclass
class Gather:
    """The linear map of one bounce, per colour channel c::

        T^b[v, :, c] = sum_e weights[e, c] T^(b-1)[sources[e], :, c]   over e with receivers[e] == v

    receivers (nnz,) int64 sorted ascending; sources (nnz,) int64; weights
    (nnz, 3) float64; n_vertices the number of rows; rays the number of
    gathered rays that hit a surface (before merging).
    """
    receivers: np.ndarray
    sources: np.ndarray
    weights: np.ndarray
    n_vertices: int
    rays: int

    @property
    def nnz(self):
        return int(self.receivers.size)

    @property
    def grey(self):
        """True when the weights are the same in every channel (grey albedos)."""
        w = self.weights
        return bool(np.array_equal(w[:, 0], w[:, 1]) and np.array_equal(w[:, 0], w[:, 2]))

    def dense(self):
        """(3, V, V) dense matrices, for tests on small cases."""
        out = np.zeros((3, self.n_vertices, self.n_vertices))
        for c in range(3):
            np.add.at(out[c], (self.receivers, self.sources), self.weights[:, c])
        return out


def build_gather(receivers, corners, bary, hit_albedo, rays, n_vertices):
    """The sparse gather of the hits of one ray set.

    receivers (M,) int: the vertex each hitting ray was cast from; corners
    (M, 3) int: the hit triangle's vertices; bary (M, 3): the hit's barycentric
    coordinates on them; hit_albedo (M, 3): the diffuse albedo at the hit;
    rays: rays cast per receiver, an int or (n_vertices,) (the estimator's R:
    every ray cast counts, hit or not); n_vertices: V.  All vertex indices are
    in one numbering 0..V-1 (several objects concatenated, and the sources of
    core.bounce_sources after them).  Rays that hit nothing, or hit something
    that cannot send light back (a self-hit), are simply not passed.
    """
    rec = np.asarray(receivers, dtype=np.int64).ravel()
    m = rec.size
    cor = np.asarray(corners, dtype=np.int64).reshape(m, 3)
    bar = np.asarray(bary, dtype=np.float64).reshape(m, 3)
    alb = np.asarray(hit_albedo, dtype=np.float64).reshape(m, 3)
    n_vertices = int(n_vertices)
    if n_vertices < 0:
        raise ValueError(f"n_vertices must be non-negative, got {n_vertices}")
    if m and (rec.min() < 0 or rec.max() >= n_vertices or cor.min() < 0 or cor.max() >= n_vertices):
        raise ValueError(f"vertex indices must lie in 0..{n_vertices - 1}")
    if not (np.isfinite(bar).all() and np.isfinite(alb).all()):
        raise ValueError("barycentrics and albedos must be finite")
    r = np.broadcast_to(np.asarray(rays, dtype=np.float64), (n_vertices,))
    if m and np.any(r[rec] <= 0):
        raise ValueError("every receiver must have cast at least one ray")
    # One entry per (ray, corner): weight bary_j * albedo_c / R.
    scale = bar / np.where(r[rec] > 0, r[rec], 1.0)[:, None]              # (M, 3)
    w = scale[:, :, None] * alb[:, None, :]                                 # (M, 3 corners, 3 channels)
    rec3 = np.repeat(rec, 3)
    src3 = cor.ravel()
    w3 = w.reshape(-1, 3)
    keep = np.any(w3 != 0.0, axis=1)
    rec3, src3, w3 = rec3[keep], src3[keep], w3[keep]
    # Merge equal (receiver, source) pairs; sorting by the key also sorts by receiver.
    key = rec3 * max(n_vertices, 1) + src3
    uniq, inverse = np.unique(key, return_inverse=True)
    merged = np.zeros((uniq.size, 3))
    for c in range(3):
        merged[:, c] = np.bincount(inverse, weights=w3[:, c], minlength=uniq.size)
    nv = max(n_vertices, 1)
    return Gather(receivers=uniq // nv, sources=uniq % nv, weights=merged,
                  n_vertices=n_vertices, rays=int(m))


def gather(g, t_prev):
    """One bounce: ``T^b`` (V, n, 3) from ``T^(b-1)``, (V, n) (the same in every
    channel, e.g. the shadowed transfer) or (V, n, 3)."""
    steps = iter_gather(g, t_prev)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def iter_gather(g, t_prev, rows=None):
    """``gather`` as a generator: yields the fraction done after each block of
    entries (so a modal bake can draw progress and stay responsive) and returns
    the bounce (``result = yield from iter_gather(...)``).  With ``rows``, only
    the first ``rows`` rows are computed (the others stay 0): the rows a later
    bounce, or the result, reads."""
    t = np.asarray(t_prev, dtype=np.float64)
    if t.ndim not in (2, 3) or t.shape[0] != g.n_vertices or (t.ndim == 3 and t.shape[2] != 3):
        raise ValueError(f"transfer must be ({g.n_vertices}, n) or ({g.n_vertices}, n, 3), got {t.shape}")
    n = t.shape[1]
    out = np.zeros((g.n_vertices, n, 3))
    if g.nnz == 0:
        return out
    nnz = g.nnz if rows is None else int(np.searchsorted(g.receivers, int(rows)))
    rec, src, w = g.receivers[:nnz], g.sources[:nnz], g.weights[:nnz]
    if t.ndim == 3 and g.grey and np.array_equal(t[..., 0], t[..., 1]) and np.array_equal(t[..., 0], t[..., 2]):
        t = t[..., 0]            # grey all the way: one channel is enough
    grey = t.ndim == 2 and g.grey
    # Channel by channel (one channel when neither the input nor the weights
    # depend on it), in blocks of entries: gather the source rows, weight them
    # and sum the runs of equal receivers (they are sorted).
    block = max(1, _BLOCK_VALUES // n)
    channels = 1 if grey else 3
    blocks = max(1, -(-nnz // block))
    # Coefficient-major (n, V): the sums then run along contiguous rows
    # (measured 3-4x faster than reducing (entries, n) blocks along axis 0).
    for c in range(channels):
        tc = np.ascontiguousarray((t if t.ndim == 2 else t[:, :, c]).T)
        acc = np.zeros((n, g.n_vertices))
        for i, s0 in enumerate(range(0, nnz, block)):
            s1 = min(nnz, s0 + block)
            r = rec[s0:s1]
            contrib = tc[:, src[s0:s1]]
            contrib *= w[s0:s1, c]
            starts = np.flatnonzero(np.concatenate([[True], r[1:] != r[:-1]]))
            acc[:, r[starts]] += np.add.reduceat(contrib, starts, axis=1)
            yield (c * blocks + i + 1) / (channels * blocks)
        if grey:
            out[:] = acc.T[:, :, None]
        else:
            out[:, :, c] = acc.T
    return out


def interreflect(t0, g, bounces):
    """Sloan's iteration: ``[T^1, ..., T^N]``, each (V, n, 3), from T^0 (V, n)
    or (V, n, 3).  The total transfer is ``T^0 + sum of the list``."""
    bounces = _check_bounces(bounces)
    out = []
    prev = t0
    for _ in range(bounces):
        prev = gather(g, prev)
        out.append(prev)
    return out


def _check_bounces(bounces):
    if isinstance(bounces, bool) or int(bounces) != bounces or not 0 <= int(bounces) <= MAX_BOUNCES:
        raise ValueError(f"bounces must be a whole number from 0 to {MAX_BOUNCES}, got {bounces!r}")
    return int(bounces)


def barycentric(points, a, b, c):
    """Barycentric coordinates (M, 3) of points (M, 3) on triangles (a, b, c),
    each (M, 3), in float64; points off the plane are projected onto it, and
    the result is clipped to the triangle (BVH hit points carry float32
    rounding).  Degenerate triangles give (1/3, 1/3, 1/3)."""
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    v0 = np.asarray(b, dtype=np.float64) - a
    v1 = np.asarray(c, dtype=np.float64) - a
    v2 = p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-30 * np.maximum(d00 * d11, 1e-300)
    safe = np.where(ok, den, 1.0)
    v = np.where(ok, (d11 * d20 - d01 * d21) / safe, 1.0 / 3.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / safe, 1.0 / 3.0)
    out = np.stack([1.0 - v - w, v, w], axis=1)
    out = np.clip(out, 0.0, None)
    out /= out.sum(axis=1, keepdims=True)
    return out


def pack_channels(t):
    """(V, n, 3) per-channel transfer -> (stored (V, n) or (V, 3 n), channels 1 or 3).

    Channel-major: columns [c n, (c + 1) n) hold channel c.  When the three
    channels are identical (grey albedos) one copy is kept."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 3 or t.shape[2] != 3:
        raise ValueError(f"per-channel transfer must be (V, n, 3), got {t.shape}")
    if np.array_equal(t[..., 0], t[..., 1]) and np.array_equal(t[..., 0], t[..., 2]):
        return np.ascontiguousarray(t[..., 0]), 1
    v, n, _ = t.shape
    return np.ascontiguousarray(t.transpose(0, 2, 1).reshape(v, 3 * n)), 3


def unpack_channels(stored, channels):
    """Inverse of ``pack_channels``: (V, n, 3)."""
    s = np.asarray(stored)
    if channels == 1:
        return np.repeat(s[:, :, None], 3, axis=2)
    if channels != 3 or s.ndim != 2 or s.shape[1] % 3:
        raise ValueError(f"stored transfer {s.shape} does not hold {channels} channels")
    v, m = s.shape
    return s.reshape(v, 3, m // 3).transpose(0, 2, 1)


def relight(transfer, lighting, albedo=1.0, channels=1):
    """Relit colours ``albedo_c (T_c . L_c) / pi``: (V, 3) float32.

    transfer: stored layout, (V, n) for channels=1 (exactly core.relight.relight)
    or (V, 3 n) channel-major for channels=3; lighting (m, 3); only the common
    bands are used.  The per-channel case is one matrix product with a
    block-diagonal (3 n, 3) lighting matrix.  float32 transfer is multiplied in
    float32, like core.relight.
    """
    from . import relight as _relight
    if channels == 1:
        return _relight.relight(transfer, lighting, albedo)
    if channels != 3:
        raise ValueError(f"channels must be 1 or 3, got {channels!r}")
    t = np.asarray(transfer)
    if t.dtype != np.float32:
        t = t.astype(np.float64, copy=False)
    if t.ndim != 2 or t.shape[1] % 3:
        raise ValueError(f"per-channel transfer must be (V, 3 n), got {t.shape}")
    n = t.shape[1] // 3
    lig = np.asarray(lighting, dtype=np.float64)
    if lig.ndim != 2 or lig.shape[1] != 3:
        raise ValueError(f"lighting must have shape (order^2, 3), got {lig.shape}")
    if not (_relight.is_square(n) and _relight.is_square(lig.shape[0])):
        raise ValueError(f"transfer ({n} per channel) and lighting ({lig.shape[0]}) counts must be squares")
    k = min(n, lig.shape[0])
    alb, per_vertex = _relight.albedo_factor(albedo, t.shape[0])
    scale = np.ones(3) if per_vertex else np.broadcast_to(alb, (3,))
    block = np.zeros((3 * n, 3))
    for c in range(3):
        block[c * n:c * n + k, c] = lig[:k, c] * (scale[c] / np.pi)
    return _relight.weighted_product(t, block, alb, per_vertex)
