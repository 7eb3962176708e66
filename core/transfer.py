"""Diffuse transfer vectors: unshadowed (analytic) and shadowed (ray-traced).

A transfer vector (README, binding) is ``T_i = integral V(w) max(N.w, 0) Y_i(w) dw``
and the relit value of a white surface is ``(T . L) / pi``.

Unshadowed (V = 1)
    By the Funk-Hecke theorem the clamped cosine about N, a zonal function,
    projects as ``T_lm(N) = A_l Y_lm(N)`` with
    ``A_l = 2 pi integral_0^1 t P_l(t) dt``:
    A_0 = pi, A_1 = 2 pi / 3, and for even l >= 2
    ``A_l = 2 pi (-1)^(l/2 + 1) c_l / ((l + 2)(l - 1))``, ``c_l = binom(l, l/2) / 2^l``,
    zero for odd l > 1.  c_l comes from the ratio recurrence
    ``c_l = c_(l-2) (l - 1) / l``, so no factorial is formed and any l works.
    (The zonal coefficients of max(cos, 0) are ``A_l sqrt((2l + 1) / (4 pi))``.)

Shadowed: the estimator
    R cosine-weighted directions w_k per vertex (density cos/pi, so each ray
    carries the weight pi / R), occluded or visible as the caller's ray caster
    says.  With ``Tu`` the analytic unshadowed transfer, ``v`` the visible
    fraction of the R rays and the sample sums ``S_vis = sum_k vis_k Y(w_k)``,
    ``S_all = sum_k Y(w_k)``, for low-discrepancy rays::

        T = v Tu + (pi / R) (S_vis - v S_all)
          = Tu - (pi / R) sum_k occ_k Y(w_k)  -  (1 - v) (Tu - (pi / R) S_all)

    i.e. the control variate of the brief (analytic unshadowed transfer minus
    the estimated occluded part) plus a correction by the ray set's own, known
    quadrature error of the unshadowed integral, weighted by the occluded
    fraction (a regression estimator with the coefficient v).  It is exact,
    bit for bit, where nothing occludes (v = 1 gives Tu) and exactly 0 where
    everything occludes (v = 0), which the pure control variate is not: that
    one leaves the ray set's quadrature error of Tu.  For iid rays (sampler="random") the divisor
    is R - 1 instead of R: that is the leave-one-out form
    ``(pi/R) sum_k (vis_k - v_(-k)) Y(w_k) + v Tu`` with v_(-k) the visible
    fraction of the other rays, which is exactly unbiased for independent rays.
    For low-discrepancy rays the plain form is kept: its bias, O(1/R), measured
    at 2-3% of its RMS error at R = 16 (4000 randomisations), is far below the
    noise, while the leave-one-out form made it worse (those rays are not
    independent).

    Measured (benchmarks/bench_sampling.py: 200 random normals, each under its
    own half-space occluder, order 5, 3 seeds), transfer RMS error relative to
    the RMS transfer coefficient, pure control variate / this estimator:

        rays   low-discrepancy          iid
        64     9.3e-2 / 7.5e-2      4.3e-1 / 2.3e-1
        1024   8.9e-3 / 8.3e-3      1.04e-1 / 5.7e-2
        4096   2.8e-3 / 2.7e-3      5.2e-2 / 2.8e-2

    never worse, 10-20% better for low-discrepancy rays, half the error for
    iid ones.  The price is the SH basis at every ray of the vertices whose
    rays disagree (0 < v < 1), not only at the occluded rays: about 0.1 us per
    ray at order 5 with the coefficient-major basis (0.37 us before it; best
    of 7, 256 x 256 rays), against 0.4-1.3 us for a Python BVH ray cast.  Rays
    are cast in a first pass and the basis sums made in a second pass (the
    directions kept from the first, or regenerated bit-identical above a
    memory budget), so vertices whose rays all agree cost nothing more.

Standard error of the relit value (``relit_std``)
    Given lighting L, the relit value is ``(T . L) / pi = v mu + (1/D) sum_k h_k``
    with ``y_k = Y(w_k) . L``, ``h_k = (vis_k - v) y_k``, mu the analytic
    unshadowed value and D the divisor above (R, or R - 1 for iid rays), so the
    estimate is, up to the constant R/D, a mean of R per-ray terms; relit_std
    is their sample standard deviation over sqrt(R), times R/D, per channel:
    the iid standard error.  For iid rays it is honest (measured real/predicted
    RMS ratio 0.96-1.04 at every R from 16 to 4096).  Low-discrepancy rays
    converge faster (about R^-0.8 against R^-0.5 here), so for them it is a
    conservative upper bound, by the factor ``LD_STD_CALIBRATION`` (0.42 at
    16 rays, 0.20 at 256, 0.09 at 4096).  It is 0 where all rays are visible
    or all occluded, and inf for R = 1.

The occlusion callback
    ``occluded(dirs) -> bool array`` with dirs (K, b, 3) float64 unit vectors
    and the result (K, b), True where the ray from vertex k (row k of the chunk
    passed in) in that direction is blocked.  It is called once per batch of
    ``ray_batch`` consecutive rays (the last batch may be shorter), so the
    memory held is bounded by K * ray_batch, not K * R.  Rows of vertices with
    an invalid normal (zero or not finite) are all NaN: cast nothing for them
    (their result is ignored; they count in no ``rays_cast``); the callback is
    not called at all when no normal is valid.  The direction of ray j of
    vertex k is exactly ``sampling.cosine_hemisphere(R, normals, seeds)[k, j]``
    (or ``random_cosine_hemisphere`` for sampler="random").

Interreflection (not implemented; a later issue adds it)
    Green's interreflected transfer adds, per bounce b, the light that arrives
    along the *occluded* rays from the surface they hit::

        T^(b)(v) = (pi / R) sum_k occ_k (albedo(hit_k) / pi) T^(b-1)(hit_k)
                 = (1 / R) sum_k occ_k albedo(hit_k) T^(b-1)(hit_k)

    with T^(0) the shadowed transfer of this module and T^(b-1)(hit_k) the
    previous bounce's transfer interpolated at the hit point (barycentric over
    the hit triangle); the total is T^(0) + T^(1) + ... .  What that estimator
    needs from here: which rays were occluded (``ShadowedResult.occluded_mask``,
    with ``keep_samples=True``), the ray directions (regenerated exactly from
    (R, normals, seeds, sampler), see above) and, from the caller's ray caster,
    the hit triangle and barycentrics of each occluded ray, which the present
    boolean callback does not return; it will need a callback that does.  Its
    weight is the uniform 1/R per ray (the cosine is in the sampling density)
    and, unlike the direct part, it has no analytic control variate.

Pure numpy: never imports bpy or mathutils.
"""
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from .sampling import SAMPLERS, check_count, check_seeds, directions_at, normalize_normals
from .sh import band_of, check_order, eval_sh, eval_sh_components

__all__ = [
    "clamped_cosine_zonal",
    "unshadowed_transfer",
    "shadowed_transfer",
    "ShadowedResult",
    "LD_STD_CALIBRATION",
]

#: Measured ratio (real RMS error of the relit value) / (RMS of relit_std) for
#: the low-discrepancy sampler, by ray count: random normals, each with a
#: random half-space occluder (w.z < h, h uniform in [-0.7, 0.7]), order 5,
#: random lighting; mean of two runs (300 vertices x 3 seeds, and
#: benchmarks/bench_sampling.py's 200 x 3), which differed by up to 10%.
#: Roughly 0.85 R^-0.25.  The same measurement with iid rays gives 0.96..1.04
#: at every R.  On real meshes (more shadow edges per hemisphere) the
#: low-discrepancy advantage, hence this factor's distance from 1, is expected
#: to be smaller: treat relit_std as an upper bound, and relit_std * factor as
#: an optimistic estimate.
LD_STD_CALIBRATION = {16: 0.42, 64: 0.30, 256: 0.20, 1024: 0.135, 4096: 0.09}

#: Budget, in float64 values, for the SH basis evaluated at one block of rays:
#: about 1 MB, which stays in cache (measured 0.15 us per ray for the whole
#: shadowed_transfer at order 5 and 256 rays, against 0.20 at 16 MB; 1 MB was
#: 15% faster than 2 MB, 20 vertices of 256 rays a block; the results do not
#: depend on it).
_BLOCK_VALUES = 128_000
#: Rays of one call whose directions pass 1 keeps for pass 2 (24 bytes each);
#: above it they are regenerated, bit-identical.
_KEEP_RAYS = 2_000_000


def clamped_cosine_zonal(order):
    """A_l, l = 0..order-1, with ``T_lm(N) = A_l Y_lm(N)`` for the unshadowed transfer.

    A_0 = pi, A_1 = 2 pi/3, A_2 = pi/4, A_3 = 0, A_4 = -pi/24, A_6 = pi/64, ...,
    zero for odd l > 1.  Stable for any order (no factorials; not capped at
    sh.MAX_ORDER).  Returns float64 (order,).
    """
    if isinstance(order, bool) or int(order) != order or int(order) < 1:
        raise ValueError(f"order must be a positive whole number, got {order!r}")
    order = int(order)
    a = np.zeros(order)
    a[0] = np.pi
    if order > 1:
        a[1] = 2.0 * np.pi / 3.0
    c = 1.0  # c_l = binom(l, l/2) / 2^l
    for l in range(2, order, 2):
        c *= (l - 1.0) / l
        sign = 1.0 if (l // 2) % 2 == 1 else -1.0
        a[l] = sign * 2.0 * np.pi * c / ((l + 2.0) * (l - 1.0))
    return a


def _unshadowed_unit(unit, valid, order):
    t = eval_sh(unit, order)
    t *= clamped_cosine_zonal(order)[band_of(order)]
    t[~valid] = 0.0
    return t


def unshadowed_transfer(normals, order):
    """Analytic unshadowed transfer ``A_l Y_lm(N)``: (K, order^2) float64.

    normals (K, 3) need not be unit; zero or non-finite ones give a zero row.
    """
    order = check_order(order)
    unit, valid = normalize_normals(normals)
    return _unshadowed_unit(unit, valid, order)


@dataclass
class ShadowedResult:
    """Result of ``shadowed_transfer`` for one chunk of K vertices.

    transfer           (K, n) float64 shadowed transfer vectors, n = order^2.
    occluded_fraction  (K,) float64, occluded rays / R (0 for invalid normals).
    rays_cast          int, rays handed to the caller's ray caster for valid
                       normals (valid count * R).
    valid              (K,) bool, False where the normal is zero or not finite
                       (transfer row 0, no rays).
    rays               R, rays per valid vertex.
    relit_std          (K, 3) float64 iid standard error of the white relit
                       value (T . L) / pi, if lighting was given (see the
                       module docstring for its calibration), else None.
    occluded_mask      (K, R) bool, which rays were occluded, if
                       keep_samples=True (input of the future interreflection
                       estimator), else None.
    """
    transfer: np.ndarray
    occluded_fraction: np.ndarray
    rays_cast: int
    valid: np.ndarray
    rays: int
    relit_std: Optional[np.ndarray] = None
    occluded_mask: Optional[np.ndarray] = None


def _check_lighting(lighting, n):
    lig = np.asarray(lighting, dtype=np.float64)
    if lig.ndim != 2 or lig.shape[1] != 3:
        raise ValueError(f"lighting must have shape (order^2, 3), got {lig.shape}")
    m = lig.shape[0]
    if int(round(np.sqrt(m))) ** 2 != m or m == 0:
        raise ValueError(f"lighting must have a square number of rows, got {m}")
    if not np.isfinite(lig).all():
        raise ValueError("lighting coefficients must be finite")
    lk = np.zeros((n, 3))
    k = min(n, m)
    lk[:k] = lig[:k]
    return lk


def shadowed_transfer(normals, order, rays, occluded: Callable, seeds, lighting=None, *,
                      sampler="low_discrepancy", ray_batch=256, keep_samples=False,
                      indices=None, known=None, directions=None):
    """Shadowed transfer of one chunk of K vertices by ray casting.

    normals: (K, 3); order: SH order; rays: R rays per vertex; occluded: the
    caller's ray caster (see "The occlusion callback" in the module docstring);
    seeds: (K,) uint64 per-vertex seeds (``sampling.vertex_seeds``); lighting:
    optional (m, 3) coefficients for ``relit_std`` (common bands only).
    sampler: "low_discrepancy" (default) or "random" (the iid baseline).
    ray_batch: rays per callback call; results are bit-identical for any
    chunking of the vertices at a fixed ray_batch.
    keep_samples: also return the (K, R) occluded mask.
    indices: use only these samples (sorted, distinct, in 0..rays-1) of each
    vertex's rays-direction set: R = len(indices) rays (core.stopping's strided
    rounds); default all of them.  known: their occlusion (K, R) bool, already
    cast: then ``occluded`` is not called; directions: those rays' directions
    (K, R, 3), if kept (else they are made again, bit-identical).
    """
    order = check_order(order)
    n = order * order
    set_size = check_count(rays)
    ray_ids = (np.arange(set_size, dtype=np.float64) if indices is None
               else np.asarray(indices, dtype=np.float64).ravel())
    rays = check_count(len(ray_ids))
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; expected one of {SAMPLERS}")
    ray_batch = check_count(ray_batch)
    unit, valid = normalize_normals(normals)
    k_all = unit.shape[0]
    seeds = check_seeds(seeds, k_all)
    lk = None if lighting is None else _check_lighting(lighting, n)
    if lk is not None:
        # Scale the lighting to max |coefficient| 1 for the squared sums; the
        # standard error is scaled back at the end (no overflow for any L).
        l_scale = float(np.max(np.abs(lk))) or 1.0
        lk_unit = lk / l_scale

    t_unsh = _unshadowed_unit(unit, valid, order)
    idx = np.flatnonzero(valid)
    kv = idx.size
    unit_v, seeds_v = unit[idx], seeds[idx]

    # Pass 1: cast every ray, batch by batch; keep the occluded mask (and, within
    # a memory budget, the directions, which pass 2 would otherwise regenerate).
    occ_v = np.zeros((kv, rays), dtype=bool)
    # (Known occlusion: pass 2 makes the directions of the rows that need them.)
    kept = [] if kv * rays <= _KEEP_RAYS and known is None else None
    if known is not None:
        occ_v[:] = np.asarray(known, dtype=bool).reshape(k_all, rays)[idx]
        if directions is not None:
            given = np.asarray(directions, dtype=np.float64)[idx]
            kept = [given[:, a:a + ray_batch] for a in range(0, rays, ray_batch)]
    for start in range(0, rays if kv and known is None else 0, ray_batch):
        stop = min(rays, start + ray_batch)
        dirs_v = directions_at(sampler, set_size, ray_ids[start:stop], unit_v, seeds_v)
        if kept is not None:
            kept.append(dirs_v)
        if kv == k_all:
            dirs_call = dirs_v
        else:   # NaN rows for the invalid normals, component-major as dirs_v is
            comp = np.full((3, k_all, stop - start), np.nan)
            comp[:, idx] = np.moveaxis(dirs_v, 2, 0)
            dirs_call = np.moveaxis(comp, 0, 2)
        occ = np.asarray(occluded(dirs_call))
        if occ.shape != (k_all, stop - start):
            raise ValueError(f"occluded() must return shape {(k_all, stop - start)}, got {occ.shape}")
        occ_v[:, start:stop] = occ[idx]
    n_occ = occ_v.sum(axis=1)
    n_vis = rays - n_occ

    # Pass 2: the basis sums, only where the rays disagree (0 < visible < R);
    # elsewhere the estimator is exactly Tu or 0 and needs no sums.  Batch by
    # batch and in row blocks, the basis coefficient-major (sh.eval_sh_rows) so
    # that every sum runs over a contiguous axis; each row's arithmetic is the
    # same whatever the block, so results do not depend on the chunking.
    part = np.flatnonzero((n_vis > 0) & (n_vis < rays))
    kp = part.size
    s_all = np.zeros((kp, n))
    s_vis = np.zeros((kp, n))
    if lk is not None:
        q_all = np.zeros((kp, 3))  # sum_k y_k^2
        q_vis = np.zeros((kp, 3))  # sum_k vis_k y_k^2
    unit_p, seeds_p = unit_v[part], seeds_v[part]
    for j, start in enumerate(range(0, rays if kp else 0, ray_batch)):
        stop = min(rays, start + ray_batch)
        b = stop - start
        rows = max(1, _BLOCK_VALUES // (b * n))
        for r0 in range(0, kp, rows):
            r1 = min(kp, r0 + rows)
            kb = r1 - r0
            if kept is not None:     # (3, kb, b): one contiguous array per component
                rows_p = part[r0:r1]
                if rows_p[-1] - rows_p[0] == kb - 1:      # consecutive rows: a view
                    rows_p = slice(int(rows_p[0]), int(rows_p[-1]) + 1)
                comp = np.moveaxis(kept[j], 2, 0)[:, rows_p]
            else:
                comp = np.moveaxis(directions_at(sampler, set_size, ray_ids[start:stop], unit_p[r0:r1],
                                                 seeds_p[r0:r1]), 2, 0)
            y = eval_sh_components(comp[0], comp[1], comp[2], order)        # (n, kb * b)
            y3 = y.reshape(n, kb, b)
            vis = (~occ_v[part[r0:r1], start:stop]).astype(np.float64)
            s_all[r0:r1] += y3.sum(axis=2).T
            s_vis[r0:r1] += np.einsum("nkb,kb->kn", y3, vis)
            if lk is not None:
                yl = np.einsum("nr,nc->cr", y, lk_unit).reshape(3, kb, b)
                yl *= yl
                q_all[r0:r1] += yl.sum(axis=2).T
                q_vis[r0:r1] += np.einsum("ckb,kb->kc", yl, vis)

    v = n_vis / float(rays)
    transfer = t_unsh.copy()
    transfer[idx[n_vis == 0]] = 0.0
    vp = v[part]
    tp = idx[part]
    # iid rays: R - 1, not R, the leave-one-out form that makes the estimator
    # unbiased (see the module docstring).  No partial rows exist when R = 1.
    denom = float(rays - 1 if sampler == "random" else rays)
    transfer[tp] = vp[:, None] * t_unsh[tp] + (np.pi / denom) * (s_vis - vp[:, None] * s_all)
    occ_frac = np.zeros(k_all)
    occ_frac[idx] = n_occ / float(rays)

    relit_std = None
    if lk is not None:
        relit_std = np.zeros((k_all, 3))
        if rays == 1:
            relit_std[idx] = np.inf
        elif kp:
            sum_h = (s_vis - vp[:, None] * s_all) @ lk_unit              # sum_k h_k
            sum_h2 = q_vis * (1.0 - 2.0 * vp[:, None]) + (vp * vp)[:, None] * q_all
            var = np.maximum(sum_h2 - sum_h * sum_h / rays, 0.0) / (rays - 1)
            relit_std[tp] = np.sqrt(var / rays) * (l_scale * rays / denom)
    mask = None
    if keep_samples:
        mask = np.zeros((k_all, rays), dtype=bool)
        mask[idx] = occ_v
    return ShadowedResult(transfer=transfer, occluded_fraction=occ_frac,
                          rays_cast=int(kv) * rays, valid=valid, rays=rays,
                          relit_std=relit_std, occluded_mask=mask)
