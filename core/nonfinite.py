"""Vertices with a NaN or infinite coordinate (a broken import, a script that
divided by zero, an object scaled by NaN), left out of a bake as if deleted.

One such vertex anywhere in the scene used to take every shadow out of the bake,
silently: the scene's bounds became NaN, and with them every ray's start offset.
Now the bake drops the triangles that use such a vertex (they neither cast nor
receive), gives the vertex the position of a finite vertex of the same mesh (so
nothing non-finite reaches the ray caster, the bounds or the stored data), and
recomputes the normals of the vertices around it from the triangles that are
left, as Blender would for the mesh with the vertex deleted. The vertex itself
has no faces left, so it gets zero transfer (black), and the bake warns, naming
the object and the count.

Pure numpy.
"""
import numpy as np


class LeftOut:
    """What ``leave_out`` took out of one mesh: ``bad`` (V,) bool, the vertices
    with a non-finite coordinate; ``points`` (V, 3), the positions with each bad
    row replaced by a finite vertex of the mesh; ``kept`` (T,) bool, which
    triangles stay, and ``triangles`` (T', 3), those; ``dropped``, how many went;
    ``around``, the finite vertices that lost a triangle (their normals are to be
    recomputed)."""

    def __init__(self, bad, points, kept, triangles, around):
        self.bad = bad
        self.points = points
        self.kept = kept
        self.triangles = triangles
        self.dropped = int((~kept).sum())
        self.around = around

    @property
    def vertices(self):
        return int(self.bad.sum())

    @property
    def used(self):
        """Vertices used by a kept triangle (None when all are)."""
        used = np.zeros(len(self.points), dtype=bool)
        used[self.triangles.ravel()] = True
        return None if used.all() else used


def leave_out(points, triangles):
    """None when every point (V, 3) is finite; else the ``LeftOut`` of the mesh
    (triangles (T, 3) int indices into points)."""
    points = np.asarray(points, dtype=np.float64)
    bad = ~np.isfinite(points).all(axis=1)
    if not bad.any():
        return None
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    drop = bad[triangles].any(axis=1)
    around = np.zeros(len(points), dtype=bool)
    around[triangles[drop].ravel()] = True
    around &= ~bad
    fixed = points.copy()
    finite = np.flatnonzero(~bad)
    fixed[bad] = points[finite[0]] if len(finite) else 0.0
    return LeftOut(bad, fixed, ~drop, triangles[~drop], np.flatnonzero(around))


def vertex_normals(points, triangles, ids):
    """Unit normals (len(ids), 3) of vertices ``ids`` by Blender's rule: each
    corner adds its triangle's unit normal times the corner's angle. For a mesh
    of planar polygons this is Blender's vertex normal (a polygon's corner angle
    is the sum of its triangles' angles there). Zero for a vertex without a
    triangle or whose triangles have no area."""
    p = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    ids = np.asarray(ids, dtype=np.int64)
    slot = np.full(len(p), -1, dtype=np.int64)
    slot[ids] = np.arange(len(ids))
    out = np.zeros((len(ids), 3))
    mine = (slot[tri] >= 0).any(axis=1)
    tri = tri[mine]
    if not len(tri):
        return out
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1)
    keep = length > 0
    normal[keep] /= length[keep, None]
    normal[~keep] = 0.0
    for k in range(3):
        here, nxt, prv = p[tri[:, k]], p[tri[:, (k + 1) % 3]], p[tri[:, (k + 2) % 3]]
        e1, e2 = nxt - here, prv - here
        angle = np.arctan2(np.linalg.norm(np.cross(e1, e2), axis=1), (e1 * e2).sum(axis=1))
        at = slot[tri[:, k]]
        sel = at >= 0
        np.add.at(out, at[sel], normal[sel] * angle[sel, None])
    length = np.linalg.norm(out, axis=1)
    ok = length > 0
    out[ok] /= length[ok, None]
    return out
