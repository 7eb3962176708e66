"""Relighting: transfer vectors . lighting coefficients -> linear RGB colours.

``relight(T, L, albedo)`` is ``albedo * (T[:, :k] @ L[:k]) / pi`` with
``k = min(T.shape[1], L.shape[0])``: transfer and lighting may have different
orders, and only their common bands are used.  The 1/pi and an albedo of shape
(3,) are folded into the (k, 3) lighting matrix, so the whole relight is one
matrix product (plus one multiply for a per-vertex albedo).

Precision (measured at 1M x 25 on the 2-core development machine, best of 7):
a float32 transfer is multiplied in float32 (about 10-12 ms; error at most
3e-7 of sum_i |T_i L_i|, i.e. relative to the size of the terms), anything else
in float64 (about 26-32 ms; converting a float64 transfer to float32 first
costs about as much as the float64 product itself, so it buys nothing).  The
result is float32 either way.  The float32 path carries a value range of 3e38:
a term |T_i L_i| beyond it would overflow (the float32 output could not hold
such a colour anyway).

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

__all__ = ["relight", "clamp_negative"]


def is_square(m):
    r = int(round(np.sqrt(m)))
    return m > 0 and r * r == m


def albedo_factor(albedo, rows):
    """(albedo as float64, whether it is per vertex), checked: a scalar, (3,) or (rows, 3)."""
    alb = np.asarray(albedo, dtype=np.float64)
    per_vertex = alb.ndim == 2
    if (alb.shape != (rows, 3)) if per_vertex else (alb.shape not in ((), (3,))):
        raise ValueError(f"albedo must be a scalar, (3,) or ({rows}, 3), got {alb.shape}")
    return alb, per_vertex


def weighted_product(t, matrix, alb, per_vertex):
    """float32 ``t @ matrix`` (in float32 when t is float32, else float64), times
    the albedo where it is per vertex (else it is folded into ``matrix``)."""
    if t.dtype == np.float32:
        out = t @ matrix.astype(np.float32)
    else:
        out = (t @ matrix).astype(np.float32)
    if per_vertex:
        out *= alb.astype(np.float32)
    return out


def relight(transfer, lighting, albedo=1.0):
    """Relit colours ``albedo * (T . L) / pi``: (V, 3) float32.

    transfer: (V, n) transfer vectors (float32 kept as float32, else float64).
    lighting: (m, 3) SH radiance coefficients; n and m are squares (orders).
    albedo: scalar, (3,) or (V, 3).
    """
    t = np.asarray(transfer)
    if t.ndim != 2:
        raise ValueError(f"transfer must have shape (V, order^2), got {t.shape}")
    if t.dtype != np.float32:
        t = t.astype(np.float64, copy=False)
    lig = np.asarray(lighting, dtype=np.float64)
    if lig.ndim != 2 or lig.shape[1] != 3:
        raise ValueError(f"lighting must have shape (order^2, 3), got {lig.shape}")
    n, m = t.shape[1], lig.shape[0]
    if not is_square(n) or not is_square(m):
        raise ValueError(f"transfer ({n}) and lighting ({m}) coefficient counts must be squares")
    k = min(n, m)

    alb, per_vertex = albedo_factor(albedo, t.shape[0])
    lk = lig[:k] / np.pi if per_vertex else lig[:k] * (alb / np.pi)
    return weighted_product(t if k == n else t[:, :k], lk, alb, per_vertex)


def clamp_negative(colors):
    """Clamp negative values to 0.

    Returns (clamped copy, number of values that were negative) so the caller
    can report how much ringing was clamped.  NaN is left as it is.
    """
    c = np.asarray(colors)
    count = int(np.count_nonzero(c < 0))
    if not count:               # the usual case: no copy (a relight's fixed cost)
        return c, 0
    return np.maximum(c, c.dtype.type(0)), count
