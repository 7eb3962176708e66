"""Which triangles' boxes come within a radius of which points, all at once.

``box_pairs`` returns every (point, triangle) pair whose triangle's axis-aligned
box lies within the point's radius: a superset of the triangles a range query
(the closest point of the triangle within the radius) returns, found without a
per-point loop.  The triangles, their boxes grown by the largest radius, are
hashed into a uniform grid of cells; each point looks in its own cell only.  A
triangle that would cover more than ``MAX_CELLS`` cells goes to a grid four times
coarser, and so on, so a few huge triangles (a ground of two) cost no more than
small ones.  Pure numpy.
"""
import numpy as np

#: A triangle covering more cells than this is hashed in a coarser grid.
MAX_CELLS = 64
#: Points looked up at once (bounds the pairs held in memory).
BLOCK = 65536
#: Cells per axis at most (the cell keys stay within int64).
MAX_SIDE = 1 << 20
#: Up to this many (point, triangle) pairs in all, every pair is tested (no grid):
#: fewer numpy calls for a few dozen points or triangles.
ALL_PAIRS = 1 << 14


def box_pairs(points, radii, lows, highs):
    """(point rows (K,) int64, triangle rows (K,) int64) of every pair whose box
    distance (the distance from the point to the triangle's box ``lows``..``highs``)
    is at most the point's radius.  ``points`` (N, 3), ``radii`` (N,) >= 0,
    ``lows``/``highs`` (T, 3).  Pairs come in no particular order, each once."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    lows = np.asarray(lows, dtype=np.float64).reshape(-1, 3)
    highs = np.asarray(highs, dtype=np.float64).reshape(-1, 3)
    empty = np.zeros(0, dtype=np.int64)
    if not len(points) or not len(lows):
        return empty, empty
    if len(points) * len(lows) <= ALL_PAIRS:
        gap = np.maximum(np.maximum(lows[None] - points[:, None], points[:, None] - highs[None]), 0.0)
        rows, tris = np.nonzero((gap * gap).sum(axis=2) <= (radii * radii)[:, None])
        return rows.astype(np.int64), tris.astype(np.int64)
    grow = float(radii.max())
    origin = np.minimum(points.min(axis=0), lows.min(axis=0)) - grow
    span = float((np.maximum(points.max(axis=0), highs.max(axis=0)) + grow - origin).max())
    extent = float(np.median((highs - lows).max(axis=1)))
    size = max(extent, 2.0 * grow, span / MAX_SIDE, 1e-30)
    rows, tris = [], []
    todo = np.arange(len(lows))
    while len(todo):
        first = np.floor((lows[todo] - grow - origin) / size).astype(np.int64)
        last = np.floor((highs[todo] + grow - origin) / size).astype(np.int64)
        dims = last - first + 1
        cells = dims.prod(axis=1)
        fine = (cells <= MAX_CELLS) | (size >= span)
        r, t = _level(points, radii, lows, highs, todo[fine], first[fine], dims[fine], origin, size, span)
        rows.append(r)
        tris.append(t)
        todo = todo[~fine]
        size *= 4.0
    return np.concatenate(rows), np.concatenate(tris)


def _level(points, radii, lows, highs, tri, first, dims, origin, size, span):
    """The pairs of the triangles ``tri`` hashed at one cell ``size``."""
    empty = np.zeros(0, dtype=np.int64)
    if not len(tri):
        return empty, empty
    side = int(np.floor(span / size)) + 2
    count = dims.prod(axis=1)
    owner = np.repeat(np.arange(len(tri)), count)
    local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    d = dims[owner]
    cell = first[owner] + np.stack([local // (d[:, 1] * d[:, 2]), (local // d[:, 2]) % d[:, 1],
                                    local % d[:, 2]], axis=1)
    keys = (cell[:, 0] * side + cell[:, 1]) * side + cell[:, 2]
    order = np.argsort(keys, kind="stable")
    keys, owner = keys[order], tri[owner[order]]
    rows, tris = [], []
    for a in range(0, len(points), BLOCK):
        p = points[a:a + BLOCK]
        c = np.floor((p - origin) / size).astype(np.int64)
        pk = (c[:, 0] * side + c[:, 1]) * side + c[:, 2]
        left = np.searchsorted(keys, pk, side="left")
        n = np.searchsorted(keys, pk, side="right") - left
        row = np.repeat(np.arange(len(p)), n)
        at = np.repeat(left, n) + (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))
        t = owner[at]
        q = p[row]
        gap = np.maximum(np.maximum(lows[t] - q, q - highs[t]), 0.0)
        keep = (gap * gap).sum(axis=1) <= radii[a:a + BLOCK][row] ** 2
        rows.append(row[keep] + a)
        tris.append(t[keep])
    return np.concatenate(rows), np.concatenate(tris)


def triangle_distance(points, corners):
    """(K,) the distance from each point (K, 3) to its triangle ``corners`` (K, 3, 3),
    float64: to the plane where the point projects inside, else to the nearest edge
    (a degenerate triangle: to its edges)."""
    p = np.asarray(points, dtype=np.float64)
    a, b, c = (np.asarray(corners[:, k], dtype=np.float64) for k in range(3))
    n = _cross(b - a, c - a)
    nn = (n * n).sum(axis=1)
    inside = nn > 0
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= (_cross(v - u, p - u) * n).sum(axis=1) >= 0
    plane = np.abs(((p - a) * n).sum(axis=1)) / np.sqrt(np.where(nn > 0, nn, 1.0))
    edge = np.full(len(p), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        ee = (e * e).sum(axis=1)
        t = np.clip(((p - u) * e).sum(axis=1) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
        q = u + t[:, None] * e - p
        edge = np.minimum(edge, np.sqrt((q * q).sum(axis=1)))
    return np.where(inside, plane, edge)


def _cross(u, v):
    """Row-wise cross products (K, 3) (np.cross's axis handling costs more than the
    products at a few hundred rows)."""
    return np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                     u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)
