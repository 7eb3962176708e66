"""What one mesh object bakes: its elements (vertices, or distinct corner
normals), their world positions and normals, where their rays start, and the
contact rules (the module doc of casting.py says how the rays then go).

``SceneGeometry.target(obj)`` (geometry.py) builds one; ``occlusion(ids)`` is the
visibility callback of the core transfer estimator::

    tgt = geo.target(obj)
    occluded = tgt.occlusion(ids)          # a chunk of K elements
    blocked = occluded(dirs)               # dirs (K, R, 3) -> (K, R) bool, True = blocked
"""
import math
import threading

import numpy as np

from ..core import corners
from . import casting, targets
from .contact import ContactElements, contact_state


#: Triangles per block of ``BakeTarget.may_hit_own_faces`` (about 370 bytes of
#: temporaries a triangle: 24 MB a block).
OWN_FACE_BLOCK = 1 << 16


class BakeTarget(ContactElements):
    """Per-element world positions, normals and occlusion queries of one mesh object.

    An element is what one value is baked for (core.corners): a vertex (the POINT
    layout of a smooth mesh) or a distinct (vertex, corner normal) pair (CORNER).
    ``vertex_count`` is the number of elements, ``positions`` (E, 3) float64 world,
    ``normals`` (E, 3) float64 unit world normals (zero for elements without
    faces), ``offsets`` (E,) the ray-origin lift, ``layout`` the core.corners.Layout,
    ``placement`` where the results are stored (storage.Placement),
    ``cast_count`` the rays cast so far (re-casts past own triangles and contact
    probes included), ``culled_count`` the rays left uncast because they meet no
    object's box.  ``evaluated_mesh()`` gives the evaluated mesh of an evaluated
    bake (None otherwise).
    """

    def __init__(self, scene, rec, layout=None, placement=None):
        self.scene = scene
        self.object_name = rec.name
        if layout is None:
            layout = targets.mesh_layout(rec.normals_local, rec.triangles, None)
        self.layout = layout
        self.placement = placement if placement is not None else targets.placement_for(layout)
        self.evaluated_mesh = lambda: None
        self.vertex_count = layout.elements
        self.mesh_vertex_count = rec.vertex_count
        self.positions = rec.positions if layout.per_vertex else rec.positions[layout.vertex]
        self.triangle_range = (rec.start, rec.stop)
        self.cast_count = 0
        self.culled_count = 0
        self._lock = threading.Lock()        # the counts, from the bake's threads
        # Each element's own triangles (global indices), as CSR: the faces of its
        # corners, which the self-hit rule steps past (contact rules below).
        tri = self._triangles = layout.triangles
        self._tri_normals = None
        self._ring_up = None
        flat = tri.ravel()
        order = np.argsort(flat, kind="stable")
        self._adj_tris = (order // 3 + rec.start).astype(np.int64)
        counts = np.bincount(flat, minlength=self.vertex_count)
        self._adj_ptr = np.concatenate([[0], np.cumsum(counts)])
        self.normals = _world_normals(rec.matrix, layout.normals, counts > 0)
        self.offsets = scene.ray_offset(self.positions, self.normals, rec.box)
        self._nudges = None if layout.per_vertex else corners.contact_nudges(
            self.positions, self.normals, tri, self.offsets)
        self._box = rec.box

    def count_rays(self, cast=0, culled=0):
        with self._lock:
            self.cast_count += int(cast)
            self.culled_count += int(culled)

    def adjacent_triangles(self, vertex):
        """Global triangle indices of the triangles around ``vertex``."""
        return self._adj_tris[self._adj_ptr[vertex]:self._adj_ptr[vertex + 1]]

    # -- self-hit and contact rules (every ray caster of an element uses these) ----------
    # Cycles bakes a vertex from a point nudged into each of its triangles, offsets
    # along the geometric normal only where rounding needs it, and skips hits on the
    # shading triangle alone (kernel/integrator/init_from_bake.h, shade_surface.h).
    # Here, per element:
    # 1. Origin: the element's point lifted along its normal by ``offsets``
    #    (ray_offset).  A CORNER element (a face's own normal: the geometric one on
    #    flat faces) is also moved into its own faces by up to ten times that distance
    #    (core.corners.contact_nudges), so where a face meets another surface along an edge
    #    (a cube's side on the ground) its rays start above that surface, not on it, and
    #    the origin lies nearly on the face, as Cycles' does.
    # 2. Skip: a hit on one of the element's own triangles (the faces of its corners)
    #    is stepped past; every other triangle blocks, the neighbours across a sharp
    #    edge included (a concave corner shadows itself, as in Cycles).  In the POINT
    #    layout the own triangles are all those around the vertex, as before.
    # 3. Pressed: an element whose own faces lie on another surface that faces them
    #    (a face lying on another: a cube's bottom on the ground) is blocked in every
    #    direction: zero transfer, no sun (``pressed``; blender/contact.py).
    # 4. Behind: an element touching a surface it partly faces (the rim of a smooth
    #    box on the ground) gets its origin moved back in front of that surface, one
    #    offset above it (blender/contact.py), so the rays that go under it are
    #    blocked by it and the others leave.
    # 5. Edge-on: an element whose point lies on a surface it does not face, its
    #    origin less than a quarter offset above it (a split cube's side faces'
    #    bottom row on the ground, baked per vertex), gets its origin one offset
    #    in front of that surface (blender/contact.py).
    # POINT elements (smooth meshes) keep rules 1-2 exactly as before; rules 3-5 touch
    # only the ones inside another object's box that do touch it.

    @property
    def nudges(self):
        """Rule 1's moves into the own faces (E, 3), or None (the POINT layout)."""
        return self._nudges

    def own_triangles(self):
        """This object's loop triangles as element ids (T, 3); global index = local + start."""
        return self._triangles

    def owns(self, ids, local):
        """(n,) bool: whether this object's triangle ``local[i]`` (local index) is one
        of element ``ids[i]``'s own faces (rule 2; casting.py asks)."""
        return (self._triangles[local] == np.asarray(ids)[:, None]).any(axis=1)

    def triangle_corners(self, local):
        """World corners (n, 3, 3) of this object's triangles ``local`` (local indices)."""
        return self.positions[self._triangles[local]]

    def ray_origins(self, vertex_ids, shifted=True):
        ids = np.asarray(vertex_ids, dtype=np.int64)
        origins = self.positions[ids] + self.normals[ids] * self.offsets[ids, None]
        if self._nudges is not None:
            origins += self._nudges[ids]
        if shifted:
            self.shift_origins(origins, ids)
        return origins

    def find_contact(self):
        """Rules 3-5 (blender/contact.py; needs the scene's BVH): ContactElements."""
        return contact_state(self, self.scene, self._box)

    def may_hit_own_faces(self):
        """(V,) bool: whether a ray of the vertex can hit one of its own triangles.

        False where every corner of the element's own triangles lies below its
        ray origin's height over its tangent plane by at least half the ray lift
        (less the float32 margin of core.adaptive.OccluderCells, whose bound
        test this is, on the element's own triangles only): every ray starts at
        that height and climbs, so it cannot meet them. The height is the
        origin's as cast, contact rules 1, 4 and 5 included (for a POINT vertex
        that touches nothing it is the lift). Such rays need only an occlusion
        query; the others need the nearest hit, to skip own faces.
        """
        if self._ring_up is None:
            tri = self._triangles
            top = np.full(self.vertex_count, -np.inf)
            # In blocks of triangles: the temporaries of a whole object are about 370
            # bytes a triangle (355 MB for a 480k-vertex grid, issue 24); every row's
            # arithmetic is the same, and a maximum does not depend on the order.
            for a in range(0, len(tri), OWN_FACE_BLOCK):
                block = tri[a:a + OWN_FACE_BLOCK]
                corner = self.positions[block]                            # (t, 3, 3)
                owner = block.ravel()                                     # each corner's vertex
                # Height of every corner of every triangle above each of its three vertices' planes.
                p = self.positions[owner].reshape(-1, 3, 3)
                n = self.normals[owner].reshape(-1, 3, 3)
                height = np.einsum("tvc,tuc->tvu", n, corner) - np.einsum("tvc,tvc->tv", n, p)[:, :, None]
                np.maximum.at(top, owner, height.max(axis=2).ravel())     # per (triangle, vertex)
            big = float(np.abs(self.positions).max()) if len(self.positions) else 0.0
            margin = math.sqrt(3.0) * float(np.spacing(np.float32(big)))
            ids = np.arange(self.vertex_count)
            lift = ((self.ray_origins(ids) - self.positions) * self.normals).sum(axis=1)
            self._ring_up = top > lift - 0.5 * self.offsets - margin
        return self._ring_up

    def triangle_normals(self):
        """Unnormalised world normals (T, 3) of this object's triangles (lazily)."""
        if self._tri_normals is None:
            v = self.positions[self._triangles]
            self._tri_normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return self._tri_normals

    def surface_points(self, triangles, locations):
        """Where hits land on this object: for global triangle indices in
        ``triangle_range`` and world hit points, (corner vertex ids (M, 3) of this
        object, barycentrics (M, 3), interpolated unit vertex normal (M, 3))."""
        from ..core.interreflection import barycentric
        local = np.asarray(triangles, dtype=np.int64) - self.triangle_range[0]
        corners = self._triangles[local]
        p = self.positions[corners]
        bary = barycentric(locations, p[:, 0], p[:, 1], p[:, 2])
        nrm = np.einsum("mj,mjc->mc", bary, self.normals[corners])
        length = np.sqrt((nrm * nrm).sum(axis=1))
        nrm = np.where(length[:, None] > 0, nrm / np.where(length > 0, length, 1.0)[:, None], 0.0)
        return corners, bary, nrm

    def occlusion(self, vertex_ids, cull=True):
        """``casting.occlusion`` of these elements: a callback
        ``occluded(dirs (K, R, 3)) -> (K, R) bool``."""
        return casting.occlusion(self, vertex_ids, cull)

    def hits(self, vertex_ids, cull=True):
        """``casting.hits`` of these elements: a callback
        ``cast(dirs (K, R, 3)) -> (triangles (K, R), locations (K, R, 3))``."""
        return casting.hits(self, vertex_ids, cull)


def has_zero_scale(matrix):
    """Whether a 4x4 matrix_world squashes some axis to nothing (no world normals)."""
    return abs(np.linalg.det(np.asarray(matrix)[:3, :3])) < 1e-300


def _world_normals(matrix, normals_local, has_faces):
    """Local vertex normals to world: inverse transpose of matrix_world, renormalised.

    That map keeps outward normals outward under a mirroring (negative) scale too
    (a zero scale is refused before: ``has_zero_scale``). Vertices without faces,
    or with zero-length normals, get the zero vector.
    """
    m3 = matrix[:3, :3]
    n = normals_local @ np.linalg.inv(m3)   # rows: (M^-T n)^T = n^T M^-1
    length = np.linalg.norm(n, axis=1)
    ok = has_faces & (length > 1e-12) & (np.linalg.norm(normals_local, axis=1) > 1e-6)
    out = np.zeros_like(n)
    out[ok] = n[ok] / length[ok, None]
    return out
