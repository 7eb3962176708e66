"""The scene as the bounce light reads it (issue 16): every surface in the tree,
baked or not, and rays from any point of it.

``surfaces(geo, baked)`` gives the ``core.bounce_sources.Surfaces`` of a
``SceneGeometry``: its triangles, per tree vertex a normal and an albedo (read
with ``materials``, as for the baked objects), and per triangle its shading.
``SourceRays(geo)`` casts the rays of the bounce's sources: from a point lifted
off its surface, skipping hits on the triangles around the point's own
vertices (the self-hit rule of ``geometry.BakeTarget``), with the same box
culling.
"""

import bpy
import numpy as np

from ..core.bounce_sources import Surfaces, own_triangle, vertex_normals
from . import materials, targets
from .casting import MAX_RECASTS
from .rays import SENTINEL


def _object_albedo(obj, count):
    """(count, 3) albedo of an object outside the bake (an instance of it, or
    the mesh it evaluates to): per vertex where its mesh has those vertices,
    else its materials' mean; an object without material has Cycles' default
    surface (``materials.material_albedo(None)``), as it renders."""
    if obj is None or not obj.material_slots:
        return np.broadcast_to(materials.material_albedo(None)[0], (count, 3))
    mesh = obj.data if obj.type == 'MESH' else None
    if mesh is not None and len(mesh.vertices) == count:
        return materials.vertex_albedo(obj, mesh)[0]
    colours = [materials.material_albedo(s.material)[0] for s in obj.material_slots]
    return np.broadcast_to(np.mean(colours, axis=0), (count, 3))


def surfaces(geo, baked):
    """(Surfaces, receivers): the scene's surfaces, and per baked object the tree
    vertices of its vertices (first row of ``geo.points`` of each).

    baked: (object, BakeTarget, albedo (V, 3)) of each baked object; their
    normals and albedo are the bake's own.
    """
    normals = vertex_normals(geo.points, geo.triangles)
    albedo = np.ones((len(geo.points), 3))
    for surf in geo.surfaces:
        obj = bpy.data.objects.get(surf.name)
        albedo[surf.vert_start:surf.vert_start + surf.vert_count] = _object_albedo(obj, surf.vert_count)
    starts = []
    own = {surf.name: surf for surf in geo.surfaces if not surf.instanced}
    for obj, target, alb in baked:
        surf = own.get(obj.name)
        if surf is None or surf.vert_count != target.mesh_vertex_count:
            raise ValueError(f"'{obj.name}' is not in the scene's tree as one surface")
        rows = slice(surf.vert_start, surf.vert_start + surf.vert_count)
        normals[rows], albedo[rows] = targets.per_vertex(target, target.normals, alb)
        starts.append(surf.vert_start)
    return Surfaces(geo.points, geo.triangles, geo.smooth[1:], normals, albedo), starts


def _boxes_of(geo, tree_vertices):
    """(V,) the box (``geo.boxes()``; one per surface, in order) of the instance each
    tree vertex (a row of ``geo.points``) belongs to, -1 for none (a negative input)."""
    v = np.asarray(tree_vertices, dtype=np.int64)
    starts = np.array([surf.vert_start for surf in geo.surfaces], dtype=np.int64)
    found = np.searchsorted(starts, v, side="right") - 1 if len(starts) else np.full(v.shape, -1)
    return np.where(v >= 0, found, -1)


class SourceRays:
    """Rays from the bounce's sources; ``cast_count`` and ``culled_count`` count
    what they cast and what the box test left out."""

    def __init__(self, geo, surfaces):
        self.geo = geo
        self.face_normals = surfaces.face_normals
        self.cast_count = 0
        self.culled_count = 0

    def caster(self, positions, lift, normals, own, cull=True):
        """``cast(dirs (K, R, 3)) -> (triangles (K, R), locations (K, R, 3), distances (K, R))``
        for K points: ``positions`` (K, 3) on their surface, lifted along ``lift``
        (K, 3) unit (the side they are seen from) by ``geo.ray_offset``; rays in
        the hemisphere of ``normals`` (K, 3); hits on the back of a triangle that
        has one of ``own`` (K, k) tree vertices (-1: none) are stepped past
        (``core.bounce_sources.own_triangle``; at most ``MAX_RECASTS`` times, then
        the last such hit is reported).  Triangles are
        BVH indices, ``SENTINEL`` (0) for no hit; non-finite directions are not
        cast."""
        geo = self.geo
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        lift = np.asarray(lift, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        own = np.asarray(own, dtype=np.int64).reshape(len(pos), -1)
        step = geo.ray_offset(pos, lift, _boxes_of(geo, own[:, 0]) if own.shape[1] else None)
        origins = pos + lift * step[:, None]
        plan = None
        boxes = geo.cull
        if cull and len(boxes) and len(pos):
            candidates, cullable = boxes.plan(origins, nrm)
            rows = np.flatnonzero(cullable)
            if rows.size:
                plan = (rows, candidates[rows])

        def cast(dirs):
            dirs = np.asarray(dirs, dtype=np.float64)
            k, r = dirs.shape[:2]
            length = np.sqrt((dirs * dirs).sum(axis=2))
            ok = np.isfinite(length) & (length > 0)
            unit = np.where(ok[..., None], dirs / np.where(ok, length, 1.0)[..., None], 0.0)
            if plan is not None:
                rows, cand = plan
                may = boxes.may_hit(origins[rows], nrm[rows], unit[rows], cand)
                before = int(np.count_nonzero(ok))
                ok[rows] &= may
                self.culled_count += before - int(np.count_nonzero(ok))
            tri = np.zeros((k, r), dtype=np.int64)
            dist = np.zeros((k, r))
            kk, rr = np.nonzero(ok)
            if kk.size:
                tri[kk, rr], dist[kk, rr] = self._first_hits(origins, kk, unit[kk, rr], own, step)
            loc = origins[:, None, :] + unit * dist[..., None]
            loc[tri == SENTINEL] = 0.0
            return tri, loc, dist

        return cast

    def _first_hits(self, origins, rows, dirs, own, step):
        """(triangle (M,), distance from the origin (M,)) of each ray's first hit
        that is not a self-hit (the back of a triangle around its ``own``
        vertices); ray m starts at ``origins[rows[m]]``."""
        tri_rows = self.geo.triangles
        idx, out_t = self._cast(origins, dirs, rows)
        out_tri = idx.copy()
        live = np.arange(len(dirs))
        for _ in range(MAX_RECASTS):
            back = (dirs[live] * self.face_normals[np.maximum(idx, 1) - 1]).sum(axis=1) > 0.0
            mine = (idx != SENTINEL) & back & own_triangle(tri_rows[np.maximum(idx, 1) - 1],
                                                           own[rows[live]])
            live = live[mine]
            if not live.size:
                break
            t = out_t[live] + step[rows[live]]
            from_ = origins[rows[live]] + dirs[live] * t[:, None]
            idx, dist = self._cast(from_, dirs[live])
            out_tri[live] = idx
            out_t[live] = t + dist
        return out_tri, out_t

    def _cast(self, origins, dirs, rows=None):
        """The scene's ray engine (blender/rays.py) along ``dirs`` (M, 3), ray m from
        ``origins[rows[m]]`` (``origins[m]`` without rows): (triangle index (M,),
        0 on a miss; distance (M,), 0 on a miss)."""
        idx, t = self.geo.rays.intersect(origins, dirs, rows)
        self.cast_count += len(idx)
        return idx, np.where(idx != SENTINEL, t, 0.0)
