"""Support points of a point set: for each of a fixed set of directions, the point
that lies farthest along it.  They are real points of the set, so a support point
above a plane proves that the set reaches above it; the occluder cells
(core.adaptive.OccluderCells) ask them first, before walking their tree.

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

__all__ = ["fibonacci_directions", "support_points", "certainly_above"]

#: Directions the support points are taken along.
DIRECTIONS = 64
#: Points per block when the support points are found (bounds the (block, D) products).
_BLOCK = 1 << 16


def fibonacci_directions(count):
    """``count`` unit directions spread evenly over the sphere (spherical Fibonacci
    points), (count, 3) float64."""
    i = np.arange(count, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def support_points(points, count=DIRECTIONS):
    """The distinct points of ``points`` ((P, 3), finite) farthest along each of
    ``count`` Fibonacci directions: (E, 3) float64, E <= count (empty for P = 0)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(pts):
        return np.zeros((0, 3))
    # Which point is farthest needs no precision (any point of the set is a valid
    # support point for certainly_above), so the products are float32.
    d = fibonacci_directions(count).astype(np.float32)
    best = np.full(count, -np.inf, dtype=np.float32)
    arg = np.zeros(count, dtype=np.int64)
    for b0 in range(0, len(pts), _BLOCK):
        h = d @ pts[b0:b0 + _BLOCK].astype(np.float32).T      # (count, block)
        i = h.argmax(axis=1)
        top = h[np.arange(count), i]
        better = top > best
        best[better], arg[better] = top[better], b0 + i[better]
    return pts[np.unique(arg)]


def certainly_above(support, normals, base):
    """(K,) bool: True where some support point q has n.q > base by more than the
    rounding of any way of computing n.q and base (so any exact-arithmetic test
    of the same points agrees).  normals (K, 3) unit; base (K,)."""
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(base, dtype=np.float64).reshape(-1)
    if not len(support) or not len(n):
        return np.zeros(len(n), dtype=bool)
    h = (n @ support.T).max(axis=1)
    # |n.q| <= |q|, so each side's rounding is a few ulps of max |q| (and |base|).
    scale = float(np.abs(support).max()) * np.sqrt(3.0) + np.abs(b)
    return h > b + 16.0 * np.finfo(np.float64).eps * scale
