"""Rays that cannot hit anything, found without casting them: a test against boxes.

A ray from a vertex can only be blocked by geometry inside some object's
bounding box.  ``BoxCull`` keeps a few world-space boxes (one per object,
merged to at most ``max_boxes``, padded) and answers, for a chunk of vertices
and their rays, which rays meet at least one box: the others are certainly
unblocked and need no ``BVHTree.ray_cast`` (which costs 0.4-1.3 us each from
Python, against about 20 ns per ray and box here).

The test is conservative: every triangle lies inside its padded box, so a ray
that misses every padded box misses every triangle; the padding covers the
BVH's float32 storage and the tolerance of its triangle test.

Per vertex (``plan``), only the boxes that reach above the plane through the ray
origin with the vertex's normal are candidates (a ray into the vertex's upper
hemisphere stays above that plane; a ray that does not point clearly upwards,
``d.n <= 1e-6 |d|``, is never culled), and a vertex whose origin lies inside a
candidate box culls nothing (each of its rays meets that box), so it pays no
per-ray test.  A ground plane's own flat box lies below its lifted origins, so
its rays are tested only against the objects above it.  A box counts as above
the plane unless it lies below it by more than the padding, which covers a
float32 ray that sinks by rounding over the scene's length.

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

__all__ = ["BoxCull", "MAX_BOXES"]

#: Boxes tested at most.  With more objects, the largest half of this many keep
#: their own boxes (a ground plane merged with what stands on it would hold every
#: one of its own ray origins) and the rest are merged into groups, by their
#: centres along their longest axis.
MAX_BOXES = 16
#: Direction components of exactly 0 are replaced by this (so 0 * inf never
#: forms); the slab distances stay finite or infinite as they should.
_TINY = 1e-300


class BoxCull:
    """Padded boxes ``lows``/``highs`` (C, 3); see the module docstring."""

    def __init__(self, lows, highs, pad, max_boxes=MAX_BOXES):
        lo = np.asarray(lows, dtype=np.float64).reshape(-1, 3)
        hi = np.asarray(highs, dtype=np.float64).reshape(-1, 3)
        if lo.shape != hi.shape:
            raise ValueError(f"lows and highs must have the same shape, got {lo.shape} and {hi.shape}")
        if len(lo) > max_boxes:
            by_size = np.argsort(-(hi - lo).max(axis=1), kind="stable")
            keep, rest = by_size[:max_boxes // 2], by_size[max_boxes // 2:]
            centre = 0.5 * (lo[rest] + hi[rest])
            axis = int(np.argmax(hi[rest].max(axis=0) - lo[rest].min(axis=0)))
            groups = [rest[g] for g in np.array_split(np.argsort(centre[:, axis], kind="stable"),
                                                      max_boxes - len(keep))]
            groups = [[k] for k in keep] + groups
            lo = np.array([lo[g].min(axis=0) for g in groups])
            hi = np.array([hi[g].max(axis=0) for g in groups])
        pad = np.asarray(pad, dtype=np.float64)
        self.lows = lo - pad
        self.highs = hi + pad
        self.margin = float(np.max(pad))

    def __len__(self):
        return len(self.lows)

    def plan(self, origins, normals):
        """For K vertices with ray origins (K, 3) and unit normals (K, 3):
        (candidates (K, C) bool, cullable (K,) bool); see the module docstring."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        centre = 0.5 * (self.lows + self.highs)
        half = 0.5 * (self.highs - self.lows)
        # Highest point of each box above each vertex's plane: n.(c - o) + |n|.h
        reach = n @ centre.T - (n * o).sum(axis=1)[:, None] + np.abs(n) @ half.T
        cand = reach > -self.margin
        inside = ((o[:, None, :] >= self.lows[None]) & (o[:, None, :] <= self.highs[None])).all(axis=2)
        cullable = ~(cand & inside).any(axis=1)
        return cand, cullable

    def may_hit(self, origins, normals, dirs, candidates):
        """(K, R) bool: True where ray r of vertex k (origin (K, 3), unit normal
        (K, 3), direction (K, R, 3), any length) meets one of that vertex's
        candidate boxes (K, C), or does not point clearly above its plane.
        Non-finite directions give False."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        # One contiguous (K, R) array per component: the slab test runs on them
        # with no reductions over a short axis.
        d = np.ascontiguousarray(np.moveaxis(np.asarray(dirs, dtype=np.float64), 2, 0))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            up = d[0] * n[:, 0:1] + d[1] * n[:, 1:2] + d[2] * n[:, 2:3]
            out = up <= 1e-6 * np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            inv = 1.0 / np.where(d == 0.0, _TINY, d)
            for c in range(len(self.lows)):
                rows = np.flatnonzero(candidates[:, c])
                if not rows.size:
                    continue
                near = far = None
                for a in range(3):
                    ia = inv[a, rows]
                    t1 = (self.lows[c, a] - o[rows, a])[:, None] * ia
                    t2 = (self.highs[c, a] - o[rows, a])[:, None] * ia
                    lo_t, hi_t = np.minimum(t1, t2), np.maximum(t1, t2)
                    near = lo_t if near is None else np.maximum(near, lo_t)
                    far = hi_t if far is None else np.minimum(far, hi_t)
                out[rows] |= far >= np.maximum(near, 0.0)
        return out
