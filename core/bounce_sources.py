"""Where bounce light comes from: every surface a gather ray hits (issue 16).

The gather of ``core.interreflection`` reads, at each hit, the transfer of the
surface that was hit.  Three kinds of *nodes* hold such a transfer; each is a
row of one square sparse gather, so the bounces stay one sparse product each:

- **receivers**: the baked vertices (node ids 0 .. V-1, front side), with the
  transfer of the bake;
- **vertex sources**: a vertex of the scene seen from one side, with one
  normal, that is not a receiver: a vertex of an object outside the bake, or
  the back side of any vertex (``BACK``: the flipped normal, as Cycles shades
  the back of a face), or a corner of a flat-shaded face whose vertex normal is
  not the face's (a cube's corner gets one node per face);
- **point sources**: a place on a triangle that is coarse compared with the
  distance the ray travelled; the hits in one cell of the triangle (its size
  set by that distance, ``CELL``) share one.

A hit on a fine triangle reads its corners' nodes, interpolated
barycentrically (Sloan's scheme).  A hit on a coarse triangle reads the light
at the hit point instead: the point gets its own shadowed transfer, from rays
cast there (one more level of rays), so the bounce does not depend on how
coarsely the hit surface is tessellated.  Why the distance: what varies the
light over a surface near a receiver (its shadow, the receiver's own light) has
the scale of the distance between the two, which is the ray's length; a
triangle much larger than that cannot be interpolated from its corners.

Depth.  The receivers are depth 0; a node first hit by a ray from a depth-d
node is depth d + 1.  With N bounces a receiver reads T^(N-1) at depth 1, ...,
T^0 at depth N, so a node of depth d < N needs its own row (its rays' hits)
and a node of depth N only its shadowed transfer.  Point sources are made only
for the receivers' own hits (depth 1); deeper hits are interpolated, where the
light has already been reflected once more and matters less.

Pure numpy: never imports bpy or mathutils.
"""
import numpy as np

from .interreflection import barycentric

__all__ = ["Surfaces", "Nodes", "vertex_normals", "own_triangle", "FRONT", "BACK", "POINT_RATIO",
           "CELL", "RECEIVER", "VERTEX", "POINT"]

FRONT, BACK = 0, 1
RECEIVER, VERTEX, POINT = 0, 1, 2
#: A hit becomes a point source where its triangle's longest edge is more than
#: POINT_RATIO times the length of the ray (benchmarks/bench_bounce.py measures
#: the choice).
POINT_RATIO = 2.0
#: A flat-shaded corner shares its vertex's node when the vertex normal is within
#: this cosine of the face normal (a flat grid's vertices are; a cube's are not).
SAME_NORMAL = 0.9999
#: A point source stands for the hits in a square of CELL times their ray
#: length (rounded down to a power of 2) on their triangle.
CELL = 0.5
#: How far a flat corner's node sits inside its triangle, towards its centre.
INSET = 0.01


def _unit_rows(v):
    length = np.sqrt((v * v).sum(axis=1))
    ok = length > 0
    out = np.zeros_like(v)
    out[ok] = v[ok] / length[ok, None]
    return out


def vertex_normals(points, triangles):
    """Angle-weighted unit vertex normals (P, 3), Blender's rule for vertex
    normals; zero for vertices no (non-degenerate) triangle uses."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    out = np.zeros_like(p)
    if not len(tri):
        return out
    v = p[tri]
    face = _unit_rows(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]))
    for j in range(3):
        a = _unit_rows(v[:, (j + 1) % 3] - v[:, j])
        b = _unit_rows(v[:, (j + 2) % 3] - v[:, j])
        angle = np.arccos(np.clip((a * b).sum(axis=1), -1.0, 1.0))
        for c in range(3):
            out[:, c] += np.bincount(tri[:, j], weights=face[:, c] * angle, minlength=len(p))
    return _unit_rows(out)


def own_triangle(corners, own):
    """(M,) bool: triangle ``corners`` (M, 3) has one of the ``own`` (M, k) vertices.

    The self-hit rule of the sources: a ray that meets the *back* of such a
    triangle leaves through the surface around its own origin (a curved
    surface below its normal's hemisphere) and is cast on past it; a ray that
    meets the *front* of one is blocked by it, as by any surface: in a concave
    corner (a room's edge) the other wall is a real occluder, and casting on
    past it would leak the light outside into the room.
    """
    return (corners[:, :, None] == own[:, None, :]).any(axis=(1, 2))


class Surfaces:
    """The scene's triangles as the bounce reads them.

    points (P, 3) world; triangles (T, 3) rows of points, row t - 1 being BVH
    triangle t (index 0 is the tree's sentinel); smooth (T,) bool, smooth
    shaded; normals (P, 3) unit vertex normals; albedo (P, 3) diffuse albedo.
    """

    def __init__(self, points, triangles, smooth, normals, albedo):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        self.smooth = np.asarray(smooth, dtype=bool).reshape(-1)
        self.normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        self.albedo = np.asarray(albedo, dtype=np.float64).reshape(-1, 3)
        if not (len(self.smooth) == len(self.triangles)
                and len(self.normals) == len(self.albedo) == len(self.points)):
            raise ValueError("surfaces: one smooth flag per triangle, one normal and albedo per point")
        v = self.points[self.triangles]
        self.face_normals = _unit_rows(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]))
        edges = v - np.roll(v, 1, axis=1)
        self.longest = np.sqrt((edges * edges).sum(axis=2)).max(axis=1) if len(v) else np.zeros(0)


class _Level:
    """The nodes first reached at one depth, as arrays (one row per node)."""

    def __init__(self):
        self.parts = []

    def add(self, ids, kind, positions, normals, lift, own):
        self.parts.append((ids, kind, positions, normals, lift, own))

    def arrays(self):
        """(ids, kind, positions, shading normals, lift normals, own (n, 3) tree vertices)."""
        if not self.parts:
            return (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8), np.zeros((0, 3)),
                    np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
        return tuple(np.concatenate(x) for x in zip(*self.parts))


class Nodes:
    """The nodes of one bake's bounce and the gather entries between them.

    ``receivers`` (V,) the tree vertex (row of ``surfaces.points``) of each baked
    vertex, in the bake's global vertex numbering.  ``classify`` turns a batch
    of hits into gather entries, making the nodes they need; ``level(d)`` gives
    the nodes first reached at depth d, whose rays the caller casts next.
    """

    def __init__(self, surfaces, receivers):
        self.surfaces = surfaces
        rec = np.asarray(receivers, dtype=np.int64).reshape(-1)
        self.n_receivers = len(rec)
        self.count = len(rec)
        self.kinds = {RECEIVER: len(rec), VERTEX: 0, POINT: 0}
        self._span = len(surfaces.triangles) + 1
        keys = self._key(rec, np.full(len(rec), FRONT), np.zeros(len(rec), dtype=np.int64))
        self._ids = dict(zip(keys.tolist(), range(len(rec))))
        self._points = {}           # (triangle, side, level, cell x, cell y) -> point source
        pts = surfaces.points
        self.scale = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) if len(pts) else 1.0
        self.scale = self.scale or 1.0
        self._levels = {}
        self.entries = []

    def _key(self, vertex, side, group):
        return (vertex * 2 + side) * self._span + group

    def level(self, depth):
        return self._levels.setdefault(depth, _Level())

    def count_through(self, depth):
        """How many nodes have depth <= ``depth``: they are the first ids, since a
        node of depth d + 1 is made only while the rays of depth d are read."""
        return self.n_receivers + sum(len(ids) for d, lv in self._levels.items() if d <= depth
                                      for ids, *_ in lv.parts)

    def classify(self, senders, own, triangles, locations, dirs, distances, depth, points=False):
        """Gather entries of hits and the nodes they read (made at ``depth``).

        senders (M,) the node each ray was cast from; own (M, k) its own tree
        vertices (-1 pads: the receiver's vertex, a point source's triangle's
        corners): a hit on the back of a triangle that has one of them is a
        self-hit and sends nothing (``own_triangle``); triangles
        (M,) BVH indices of the hits (not 0); locations (M, 3); dirs (M, 3)
        unit ray directions; distances (M,) ray lengths; points: make point
        sources on coarse triangles.  Appends (senders, corner nodes (M, 3),
        barycentrics (M, 3), albedo at the hit (M, 3)) to ``entries``.
        """
        s = self.surfaces
        t = np.asarray(triangles, dtype=np.int64).reshape(-1) - 1
        if not t.size:
            return
        corners = s.triangles[t]
        own = np.asarray(own, dtype=np.int64).reshape(len(t), -1)
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        back = (d * s.face_normals[t]).sum(axis=1) > 0.0                 # the ray meets the back
        keep = ~(back & own_triangle(corners, own))
        t, corners, back = t[keep], corners[keep], back[keep]
        senders = np.asarray(senders, dtype=np.int64).reshape(-1)[keep]
        loc = np.asarray(locations, dtype=np.float64).reshape(-1, 3)[keep]
        d = d[keep]
        dist = np.asarray(distances, dtype=np.float64).reshape(-1)[keep]
        p = s.points[corners]
        bary = barycentric(loc, p[:, 0], p[:, 1], p[:, 2])
        albedo = np.einsum("mj,mjc->mc", bary, s.albedo[corners])
        face = s.face_normals[t]
        side = back.astype(np.int64)
        sign = (1 - 2 * side)[:, None].astype(np.float64)
        nodes = np.empty((len(t), 3), dtype=np.int64)
        coarse = (s.longest[t] / POINT_RATIO > dist) if points else np.zeros(len(t), dtype=bool)
        c = np.flatnonzero(coarse)
        if c.size:
            nodes[c] = self._point_nodes(t[c], side[c], loc[c], dist[c], depth)[:, None]
            bary[c] = (1.0, 0.0, 0.0)
        f = np.flatnonzero(~coarse)
        if f.size:
            nodes[f] = self._vertex_nodes(corners[f], t[f], side[f], depth)
        self.entries.append((senders, nodes, bary, albedo))

    def _new(self, n, kind):
        ids = np.arange(self.count, self.count + n, dtype=np.int64)
        self.count += n
        self.kinds[kind] += n
        return ids

    def _point_nodes(self, t, side, loc, dist, depth):
        """Point-source ids (M,) of hits on coarse triangles; new ones at ``depth``.

        Hits share a point source when they fall in the same cell of a square
        grid on their triangle's plane, on the same side, whose size is ``CELL``
        times their ray length rounded down to a power of 2 (of the scene's
        size): hits from far share wide cells, hits from close by get fine
        ones.  So the sources follow where the light can vary, and their number
        is bounded by the surface, not by the rays.  A source sits at its
        cell's centre, moved onto the triangle where the cell crosses an edge.
        """
        s = self.surfaces
        p = s.points[s.triangles[t]]
        face = s.face_normals[t]
        level = np.floor(np.log2(np.maximum(dist, 1e-12 * self.scale) / self.scale)).astype(np.int64)
        cell = CELL * self.scale * np.exp2(level)
        e1 = _unit_rows(p[:, 1] - p[:, 0])
        e2 = np.cross(face, e1)
        rel = loc - p[:, 0]
        ix = np.floor((rel * e1).sum(axis=1) / cell).astype(np.int64)
        iy = np.floor((rel * e2).sum(axis=1) / cell).astype(np.int64)
        rows = np.stack([t, side, level, ix, iy], axis=1)
        uniq, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
        found = np.array([self._points.get(k, -1) for k in map(tuple, uniq.tolist())], dtype=np.int64)
        missing = np.flatnonzero(found < 0)
        if missing.size:
            at = first[missing]
            centre = (p[at, 0] + (e1[at] * ((ix[at] + 0.5) * cell[at])[:, None])
                      + (e2[at] * ((iy[at] + 0.5) * cell[at])[:, None]))
            bary = barycentric(centre, p[at, 0], p[at, 1], p[at, 2])
            corners = s.triangles[t[at]]
            smooth_n = _unit_rows(np.einsum("mj,mjc->mc", bary, s.normals[corners]))
            use = s.smooth[t[at], None] & smooth_n.any(axis=1)[:, None]
            sign = (1 - 2 * side[at])[:, None].astype(np.float64)
            ids = self._new(missing.size, POINT)
            self.level(depth).add(ids, np.full(missing.size, POINT, dtype=np.int8),
                                  np.einsum("mj,mjc->mc", bary, p[at]),
                                  np.where(use, smooth_n, face[at]) * sign, face[at] * sign, corners)
            found[missing] = ids
            self._points.update(zip(map(tuple, uniq[missing].tolist()), ids.tolist()))
        return found[inverse.ravel()]

    def _vertex_nodes(self, corners, t, side, depth):
        """Node ids (M, 3) of hit triangles' corners seen from ``side``; new
        vertex sources at ``depth`` where there is none yet."""
        s = self.surfaces
        vn = s.normals[corners]                                             # (M, 3, 3)
        face = s.face_normals[t]
        same = s.smooth[t, None] | ((vn * face[:, None, :]).sum(axis=2) > SAME_NORMAL)
        group = np.where(same, 0, t[:, None] + 1)                          # a flat corner: its triangle
        keys = self._key(corners, side[:, None], group)
        uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        found = np.array([self._ids.get(k, -1) for k in uniq.tolist()], dtype=np.int64)
        missing = np.flatnonzero(found < 0)
        if missing.size:
            at = first[missing]                                             # a corner with the key
            v = corners.ravel()[at]
            m = at // 3
            sgn = (1 - 2 * side[m])[:, None].astype(np.float64)
            normal = np.where(same.ravel()[at][:, None], s.normals[v], face[m]) * sgn
            # A flat corner's node sits just inside its own triangle: at a concave
            # edge (a room's corner) the vertex itself lies on the other wall's
            # plane, where a ray towards that wall would start inside it.
            pos = s.points[v].copy()
            flat = ~same.ravel()[at]
            centre = s.points[s.triangles[t[m[flat]]]].mean(axis=1)
            pos[flat] += INSET * (centre - pos[flat])
            ids = self._new(missing.size, VERTEX)
            own = np.full((missing.size, 3), -1, dtype=np.int64)
            own[:, 0] = v
            self.level(depth).add(ids, np.full(missing.size, VERTEX, dtype=np.int8), pos,
                                  normal, normal, own)
            found[missing] = ids
            self._ids.update(zip(uniq[missing].tolist(), ids.tolist()))
        return found[inverse].reshape(corners.shape)

    def gather_entries(self):
        """(senders, corners, barycentrics, albedo) of every hit classified so far."""
        if not self.entries:
            return (np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.int64),
                    np.zeros((0, 3)), np.zeros((0, 3)))
        return tuple(np.concatenate(x) for x in zip(*self.entries))
