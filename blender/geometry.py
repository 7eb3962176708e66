"""Scene geometry for ray casting, and the per-vertex bake targets.

``SceneGeometry.from_depsgraph(depsgraph)`` gathers every visible mesh of an
evaluated depsgraph (meshes with their modifiers, and the mesh that curves, text,
metaballs, surfaces, geometry nodes and collection instances evaluate to) in world
space, as triangles in one ``mathutils.bvhtree.BVHTree``.

``SceneGeometry.target(obj)`` gives a ``BakeTarget``: world positions and unit
normals of the object's evaluated vertices (which must match the original mesh
one to one, since results are stored there), and ``occlusion(vertex_ids)``, the
visibility callback of the core transfer estimator::

    geo = SceneGeometry.from_depsgraph(context.evaluated_depsgraph_get())
    tgt = geo.target(obj)
    occluded = tgt.occlusion(ids)          # a chunk of K vertices
    blocked = occluded(dirs)               # dirs (K, R, 3) -> (K, R) bool, True = blocked

Self-hits are handled per vertex by two rules: the ray origin is lifted along the
vertex normal by ``ray_offset`` (see there for the rule and why), and hits on the
triangles around the vertex are ignored (the ray is cast again from just past the
hit).
"""
import gc
import math
import time
from itertools import chain, repeat
from operator import itemgetter
from typing import NamedTuple

import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree

from ..core import corners
from ..core import nonfinite
from ..core.culling import BoxCull
from ..core.errors import PRTError
from . import storage, targets
from .contact import contact_state


class GeometryError(PRTError):
    """A scene or object that cannot be baked; the message is meant for the user."""


# --- ray origin offset ------------------------------------------------------------
# offset(p) = max(OFFSET_RELATIVE * scene diagonal, OFFSET_ULPS * sum_i |n_i| ulp32(p_i));
# see SceneGeometry.ray_offset for why.
OFFSET_RELATIVE = 1e-5
OFFSET_ULPS = 2.0
# BVH index of the never-hit degenerate triangle: "ray_cast(...)[2] or 0" is 0 on a miss.
SENTINEL = 0
# How many adjacent-triangle hits one ray may step past before it counts as blocked.
MAX_RECASTS = 8
# Padding of the ray-culling boxes (core.culling): CULL_PAD_RELATIVE * scene diagonal
# plus CULL_PAD_ULPS float32 ULPs of the largest coordinate; well below the lift of
# ray origins (OFFSET_RELATIVE), so a flat ground's own box stays below its origins.
CULL_PAD_RELATIVE = 1e-6
CULL_PAD_ULPS = 8.0
# Cull a chunk's rays only when at least 1 in CULL_WORTH of them can be left out.
CULL_WORTH = 16

def float32_ulp(x):
    """The spacing of float32 numbers at |x| (elementwise), as float64."""
    return np.spacing(np.abs(np.asarray(x, dtype=np.float64)).astype(np.float32)).astype(np.float64)


def mesh_vertex_normals(mesh):
    """Unit vertex normals (V, 3) float64 in the mesh's local space.

    The one place where Blender versions differ: ``Mesh.vertex_normals`` exists
    since 4.1 (5.x), older releases only have ``MeshVertex.normal``. Loose vertices
    get whatever Blender gives them; callers zero those.
    """
    count = len(mesh.vertices)
    buf = np.empty(count * 3, dtype=np.float32)
    normals = getattr(mesh, "vertex_normals", None)
    if normals is not None and len(normals) == count:
        normals.foreach_get("vector", buf)
    else:
        mesh.vertices.foreach_get("normal", buf)
    return buf.reshape(count, 3).astype(np.float64)


def _mesh_arrays(mesh):
    """Local vertex coordinates (V, 3) float64, triangles (T, 3) int64, and the mask
    of vertices used by a triangle (None when all are)."""
    nv = len(mesh.vertices)
    co = np.empty(nv * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    tris = mesh.loop_triangles
    nt = len(tris)
    idx = np.empty(nt * 3, dtype=np.int32)
    if nt:
        tris.foreach_get("vertices", idx)
    tri = idx.reshape(nt, 3).astype(np.int64)
    used = np.zeros(nv, dtype=bool)
    used[tri.ravel()] = True
    return co.reshape(nv, 3).astype(np.float64), tri, None if used.all() else used


class Surface(NamedTuple):
    """One instance's part of the tree: its original object's name, BVH triangles
    [tri_start, tri_stop), tree vertices [vert_start, vert_start + vert_count)
    (rows of ``SceneGeometry.points``), and whether it is an instance."""
    name: str
    tri_start: int
    tri_stop: int
    vert_start: int
    vert_count: int
    instanced: bool


def _smooth_flags(mesh, count, cache):
    """Per loop triangle of ``mesh``: smooth shaded (cached per mesh in ``cache``)."""
    key = ("smooth", mesh.as_pointer(), count)
    if key not in cache:
        flags = np.zeros(count, dtype=bool)
        if count:
            mesh.loop_triangles.foreach_get("use_smooth", flags)
        cache[key] = flags
    return cache[key]


def _to_world(matrix, co):
    with np.errstate(invalid="ignore", over="ignore"):     # inf * 0: core.nonfinite takes it out
        return co @ matrix[:3, :3].T + matrix[:3, 3]


def _object_key(obj):
    """A key for the original object that survives renames."""
    obj = getattr(obj, "original", None) or obj
    uid = getattr(obj, "session_uid", None)
    return uid if uid is not None else obj.as_pointer()


class _Record:
    """What the scene build keeps of one original (non-instanced) mesh object."""
    __slots__ = ("name", "start", "stop", "matrix", "positions", "triangles",
                 "normals_local", "vertex_count", "edges", "local", "corners", "signature", "box")

    def __init__(self, name, start, stop, matrix, positions, triangles, normals_local, edges=None,
                 local=None, corners=None, signature=None):
        self.name = name
        self.edges = edges          # evaluated edges (E, 2), kept only when modifiers are on
        self.start = start
        self.stop = stop
        self.matrix = matrix
        self.positions = positions
        self.triangles = triangles
        self.normals_local = normals_local
        self.vertex_count = len(positions)
        self.local = local          # evaluated local coordinates (V, 3)
        self.corners = corners      # targets.read_corners of the evaluated mesh (None: smooth)
        self.signature = signature  # storage.topology_signature of it, when modifiers are on
        self.box = None             # its index in the scene's boxes (SceneGeometry.boxes)


class SceneGeometry:
    """All visible geometry of a depsgraph, in world space, in one BVHTree.

    ``bvh`` holds triangles; a ray_cast index is a triangle index, and
    ``polygon_range(obj)`` gives each original object's [start, stop) of them.
    Index 0 (``SENTINEL``) is a degenerate triangle that is never hit, so
    ``bvh.ray_cast(o, d)[2] or 0`` is 0 exactly on a miss; ``num_polygons``
    counts the real triangles, 1 .. num_polygons.
    """

    def __init__(self, bvh, num_polygons, bbox_min, bbox_max, records, mode, seconds):
        self._bvh = bvh
        self._bvh_source = None     # (corners, triangles) until the tree is first needed
        self.num_polygons = num_polygons
        self.bbox_min = bbox_min
        self.bbox_max = bbox_max
        self.diagonal = float(np.linalg.norm(bbox_max - bbox_min)) if num_polygons else 0.0
        self.seconds = seconds
        self.mode = mode
        self._records = records
        self._box_source = None     # (lows, highs) per instance, until ``cull`` is first used
        self._cull = None
        self.left_out = {}          # from_depsgraph: NaN or infinite vertices left out, per object

    @classmethod
    def from_depsgraph(cls, depsgraph):
        """Every visible mesh of an evaluated depsgraph (``context.evaluated_depsgraph_get()``
        for the viewport, or a render depsgraph), in world space, in one tree."""
        t0 = time.perf_counter()
        cache = {}          # evaluated mesh pointer -> arrays: instances share meshes
        records = {}
        left_out = {}       # object name -> vertices and triangles left out (core.nonfinite)
        verts, tris = [], []
        lows, highs = [], []
        nvert, ntri = 0, 1          # BVH index 0 is the sentinel (see SENTINEL)
        surfaces, smooth = [], [np.zeros(1, dtype=bool)]      # see ``surfaces`` below
        for inst in depsgraph.object_instances:
            if not inst.show_self:
                continue
            ob = inst.object
            # Curves, text, metaballs and surfaces also appear as instances of their
            # evaluated MESH, so reading MESH objects alone counts everything once.
            if ob.type != 'MESH' or ob.data is None:
                continue
            mesh = ob.data
            key = (mesh.as_pointer(), len(mesh.vertices), len(mesh.loop_triangles))
            arrays = cache.get(key)
            if arrays is None:
                arrays = cache[key] = _mesh_arrays(mesh)
            co, tri, used = arrays
            matrix = np.array(inst.matrix_world, dtype=np.float64)
            world = _to_world(matrix, co)
            bad = nonfinite.leave_out(world, tri)
            if bad is not None:         # NaN or infinite vertices: as if deleted
                world, tri, used = bad.points, bad.triangles, bad.used
                left_out.setdefault(ob.original.name, {"vertices": bad.vertices, "triangles": bad.dropped})
            if not inst.is_instance:
                original = ob.original
                normals = mesh_vertex_normals(mesh)
                if bad is not None and len(bad.around):    # world normals, back to local
                    normals[bad.around] = nonfinite.vertex_normals(world, tri, bad.around) @ matrix[:3, :3]
                modified = bool(_enabled_modifiers(original, depsgraph.mode))
                rec = records[_object_key(original)] = _Record(
                    original.name, ntri, ntri + len(tri), matrix, world, tri, normals,
                    _edge_pairs(mesh) if modified else None, co, targets.read_corners(mesh),
                    storage.topology_signature(mesh) if modified else None)
                rec.box = len(lows)
            if len(tri):
                faced = world if used is None else world[used]   # loose vertices don't count
                lows.append(faced.min(axis=0))
                highs.append(faced.max(axis=0))
                verts.append(world)
                tris.append(tri + nvert)
                surfaces.append(Surface(ob.original.name, ntri, ntri + len(tri), nvert, len(world),
                                        bool(inst.is_instance)))
                flags = _smooth_flags(mesh, len(arrays[1]), cache)
                smooth.append(flags if bad is None else flags[bad.kept])
                nvert += len(world)
                ntri += len(tri)
        if verts:
            all_verts = np.concatenate(verts)
            bbox_min, bbox_max = np.min(lows, axis=0), np.max(highs, axis=0)
        else:
            all_verts = np.zeros((0, 3))
            bbox_min = bbox_max = np.zeros(3)
        # The sentinel: a triangle collapsed to one point (a bbox corner, so the
        # tree's bounds do not grow), which no ray can hit, takes index 0.
        all_verts = np.concatenate([all_verts, bbox_min[None]])
        all_tris = np.concatenate([np.full((1, 3), nvert, dtype=np.int64)] + tris)
        # The tree is built on first use (``bvh``): an UNSHADOWED bake casts no ray and
        # never pays for it (1M vertices: about 3 s and 0.5 GB of Python lists).
        geo = cls(None, ntri - 1, bbox_min, bbox_max, records, depsgraph.mode,
                  time.perf_counter() - t0)
        geo.depsgraph = depsgraph   # evaluated meshes of evaluated bakes are read through it
        geo._bvh_source = (all_verts, all_tris)
        geo._box_source = (np.array(lows).reshape(-1, 3), np.array(highs).reshape(-1, 3))
        # What the tree holds, as arrays (world corners and triangles, sentinel left
        # out): the bake's open-hemisphere bound test and its fingerprint read them.
        geo.points = all_verts[:-1]
        geo.triangles = all_tris[1:]
        geo.left_out = left_out
        # Where each instance's triangles and vertices lie in the tree (``Surface``),
        # and per BVH triangle whether it is smooth shaded: the bounce light reads
        # the surfaces that are not baked (blender/bounce_scene.py).
        geo.surfaces = surfaces
        geo.smooth = np.concatenate(smooth)
        return geo

    @property
    def bvh(self):
        """The scene's BVHTree (built from the gathered triangles on first access)."""
        if self._bvh is None and self._bvh_source is not None:
            t0 = time.perf_counter()
            verts, tris = self._bvh_source
            self._bvh = BVHTree.FromPolygons(verts.tolist(), tris.tolist(), all_triangles=True)
            self._bvh_source = None
            self.seconds += time.perf_counter() - t0
        return self._bvh

    def boxes(self):
        """(lows (B, 3), highs (B, 3)): the world box of every instance with faces."""
        if self._box_source is None:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return self._box_source

    @property
    def cull(self):
        """The ray-culling boxes of every instance with faces (core.culling.BoxCull)."""
        if self._cull is None:
            lows, highs = self._box_source if self._box_source is not None else (np.zeros((0, 3)),) * 2
            extent = float(np.abs(np.concatenate([self.bbox_min, self.bbox_max])).max())
            pad = CULL_PAD_RELATIVE * self.diagonal + CULL_PAD_ULPS * float(float32_ulp(extent))
            self._cull = BoxCull(lows, highs, pad)
        return self._cull

    # ------------------------------------------------------------------------------
    def ray_offset(self, positions, normals=None):
        """Distance (V,) to lift ray origins at world ``positions`` (V, 3) along the normal.

        ``max(OFFSET_RELATIVE * D, OFFSET_ULPS * sum_i |n_i| ulp32(p_i))``, D the scene
        diagonal, n the unit normal (without normals, the bound for the worst
        direction, ``sqrt(3) ulp32(|p|_inf)``, stands in for the sum).

        - The relative term makes the answer independent of the scene's scale (at
          1e-3 or 1e3 it is the same as at 1). 1e-5 D is still about 80 float32 ULPs
          of the scene's extent, far above the BVH's rounding, yet small enough that
          a large ground plane (D = 140 m) costs only 1.4 mm of contact shadow; the
          1e-4 D of the field notes would cost 1.4 cm there.
        - The ULP term covers the BVH's float32 storage. Rounding the origin, and the
          vertices of a neighbouring face, moves each by up to half a ULP per
          coordinate, that is up to ``0.5 sum_i |n_i| ulp(p_i)`` along the normal;
          OFFSET_ULPS = 2 is twice the two together. It takes over only far from the
          origin (|p| beyond 25-50 D), where float32 itself quantises the scene:
          at 1e4 the lift is 2-3.4 mm, at 1e5 1.6-2.7 cm (axis-aligned to diagonal
          normals), against a float32 spacing of 1 mm and 8 mm there.

        Hits on the vertex's own triangles are skipped as well, so this offset only
        has to beat rounding, not the curvature of the surface.
        """
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        ulp = float32_ulp(p)
        if normals is None:
            spread = math.sqrt(3.0) * ulp.max(axis=1)
        else:
            spread = np.abs(np.asarray(normals, dtype=np.float64).reshape(-1, 3) * ulp).sum(axis=1)
        return np.maximum(OFFSET_RELATIVE * self.diagonal, OFFSET_ULPS * spread)

    def polygon_range(self, obj):
        """[start, stop) of ``obj``'s triangles in ``bvh``, or None if it is not there."""
        rec = self._records.get(_object_key(obj))
        return None if rec is None else (rec.start, rec.stop)

    @property
    def object_names(self):
        return sorted(r.name for r in self._records.values())

    def target(self, obj):
        """The ``BakeTarget`` of an original mesh object that is in the tree."""
        name = obj.name
        if obj.type != 'MESH':
            raise GeometryError(f"'{name}' is a {obj.type.lower()} object; only mesh objects can be baked")
        rec = self._records.get(_object_key(obj))
        if rec is None:
            raise GeometryError(
                f"'{name}' is not in the evaluated scene: it is hidden, disabled or not in "
                f"this view layer. Make it visible before baking")
        original = getattr(obj, "original", None) or obj
        if original.mode == 'EDIT':
            raise GeometryError(f"'{name}' is in Edit Mode; leave Edit Mode before baking")
        if rec.stop == rec.start and name in self.left_out:
            raise GeometryError(f"'{name}': every face has a vertex with a NaN or infinite coordinate "
                                f"({self.left_out[name]['vertices']} of {rec.vertex_count} vertices): "
                                f"fix its mesh or its transform before baking")
        if rec.stop == rec.start:
            raise GeometryError(f"'{name}' has no faces: PRT bakes surfaces, so add faces "
                                f"or pick another mesh")
        layout = targets.mesh_layout(rec.normals_local, rec.triangles, rec.corners)
        if _stored_on_mesh(original.data, rec, layout):
            return BakeTarget(self, rec, layout, targets.placement_for(layout))
        # The modifiers change the topology: bake the evaluated mesh and store it per
        # evaluated item (targets.py, evaluated.py), with a base map for the mesh itself.
        items_of_vertex = np.zeros(rec.vertex_count, dtype=np.int64)
        items_of_vertex[layout.vertex[::-1]] = layout.first_item[::-1]
        base = targets.base_map(_local_positions(original.data), rec.local, items_of_vertex)
        evaluated = {"signature": list(rec.signature), "base_map": base}
        target = BakeTarget(self, rec, layout, targets.placement_for(layout, original, evaluated))
        target.evaluated_mesh = lambda: original.evaluated_get(self.depsgraph).data
        return target


def _local_positions(mesh):
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def _stored_on_mesh(mesh, rec, layout):
    """Whether the evaluated elements are the mesh's own vertices (POINT) or corners
    (CORNER), one to one, so results are stored on the mesh: no modifier, or only
    ones that keep the vertices (deform, Triangulate for POINT) or the corners."""
    if rec.vertex_count != len(mesh.vertices):
        return False
    if rec.edges is not None and not _same_vertices(mesh, rec.edges):
        return False
    if layout.per_vertex or rec.signature is None:
        return True
    return (layout.items == len(mesh.loops)
            and np.array_equal(storage.corner_vertices(mesh), rec.corners[0]))


def _enabled_modifiers(obj, mode):
    flag = "show_render" if mode == 'RENDER' else "show_viewport"
    return [m for m in obj.modifiers if getattr(m, flag, True)]


def _edge_pairs(mesh):
    """Edges (E, 2) int64 of a mesh, as vertex index pairs."""
    ne = len(mesh.edges)
    ev = np.empty(2 * ne, dtype=np.int32)
    if ne:
        mesh.edges.foreach_get("vertices", ev)
    return ev.reshape(ne, 2).astype(np.int64)


def _same_vertices(mesh, evaluated_edges):
    """Whether evaluated vertex i is still vertex i of the mesh, judged by the edges:
    every edge of the mesh must be an edge of the evaluated mesh (deforming
    modifiers keep them all; Triangulate adds diagonals; a modifier that reorders
    or reconnects the vertices, e.g. Geometry Nodes' Sort Elements, does not)."""
    mine = _edge_pairs(mesh)
    if mine.shape == evaluated_edges.shape and np.array_equal(mine, evaluated_edges):
        return True
    nv = max(len(mesh.vertices), 1)

    def keys(e):
        return np.minimum(e[:, 0], e[:, 1]) * nv + np.maximum(e[:, 0], e[:, 1])
    return bool(np.isin(keys(mine), keys(evaluated_edges)).all())


class BakeTarget:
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
        # Each element's own triangles (global indices), as CSR: the faces of its
        # corners, which the self-hit rule steps past (contact rules below).
        tri = self._triangles = layout.triangles
        self._adj_sets = {}
        self._tri_normals = None
        flat = tri.ravel()
        order = np.argsort(flat, kind="stable")
        self._adj_tris = (order // 3 + rec.start).astype(np.int64)
        counts = np.bincount(flat, minlength=self.vertex_count)
        self._adj_ptr = np.concatenate([[0], np.cumsum(counts)])
        self.normals = _world_normals(rec.matrix, layout.normals, counts > 0, rec.name)
        self.offsets = scene.ray_offset(self.positions, self.normals)
        self._nudges = None if layout.per_vertex else corners.contact_nudges(
            self.positions, self.normals, tri, self.offsets)
        self._box = rec.box
        self._pressed = self._pressed_tri = self._shifts = None

    @property
    def _bvh(self):
        return self.scene.bvh

    def adjacent_triangles(self, vertex):
        """Global BVH indices of the triangles around ``vertex``."""
        return self._adj_tris[self._adj_ptr[vertex]:self._adj_ptr[vertex + 1]]

    def _adjacent_set(self, vertex):
        found = self._adj_sets.get(vertex)
        if found is None:
            found = self._adj_sets[vertex] = frozenset(self.adjacent_triangles(vertex).tolist())
        return found

    # -- self-hit and contact rules (every ray caster of an element uses these) ----------
    # Cycles bakes a vertex from a point nudged into each of its triangles, offsets
    # along the geometric normal only where rounding needs it, and skips hits on the
    # shading triangle alone (kernel/integrator/init_from_bake.h, shade_surface.h).
    # Here, per element:
    # 1. Origin: the element's point lifted along its normal by ``offsets``
    #    (ray_offset).  A CORNER element (a face's own normal: the geometric one on
    #    flat faces) is also moved into its own faces by up to the same distance
    #    (core.corners.contact_nudges), so where a face meets another surface along an edge
    #    (a cube's side on the ground) its rays start above that surface, not on it.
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
    # POINT elements (smooth meshes) keep rules 1-2 exactly as before; rules 3-4 touch
    # only the ones inside another object's box that do touch it.

    @property
    def nudges(self):
        """Rule 1's moves into the own faces (E, 3), or None (the POINT layout)."""
        return self._nudges

    def own_triangles(self):
        """This object's loop triangles as element ids (T, 3); global index = local + start."""
        return self._triangles

    def ray_origins(self, vertex_ids, shifted=True):
        ids = np.asarray(vertex_ids, dtype=np.int64)
        origins = self.positions[ids] + self.normals[ids] * self.offsets[ids, None]
        if self._nudges is not None:
            origins += self._nudges[ids]
        if shifted:
            self._contact()
            if self._shifts is not None:
                origins += self._shifts[ids]
        return origins

    def _contact(self):
        """Rules 3-4, found once (blender/contact.py; needs the scene's BVH)."""
        if self._pressed is None:
            self._pressed, self._pressed_tri, self._shifts = contact_state(self, self.scene, self._box)

    @property
    def pressed(self):
        """Rule 3 (E,) bool: the element lies on another surface facing it."""
        self._contact()
        return self._pressed

    @property
    def contact_count(self):
        """Elements found pressed against another surface (rule 3) so far: 0 until tested."""
        return 0 if self._pressed is None else int(self._pressed.sum())

    def _pressed_rows(self, ids):
        """Which of these elements are pressed (rule 3), or None when none is."""
        rows = self.pressed[ids]
        return rows if rows.any() else None

    def occlusion(self, vertex_ids, cull=True):
        """A callback ``occluded(dirs (K, R, 3)) -> (K, R) bool`` for these K vertices.

        True means the ray from the vertex in that direction hits scene geometry.
        Directions need not be unit length. The origin is the vertex lifted by its
        offset along its normal; hits on the vertex's own triangles are skipped
        (those rays are cast again from just past each such hit). Non-finite
        directions (core.transfer sends rows of NaN for the vertices it skips) are
        not cast, and come back False.

        With ``cull``, rays that meet no object's box (core.culling, the scene's
        ``cull``) are not cast either: they are certainly unblocked, so the result
        is the same (``culled_count`` counts them). A vertex inside one of its
        candidate boxes skips that test.

        The hot loop is ``map`` over bare ``ray_cast`` calls (``_cast_all``; a miss
        gives the sentinel index 0), turned into an int array in one go; the
        self-hit test and the re-casts are vectorised, so the per-ray cost stays
        close to a bare loop's.
        """
        ids, origin_arr, origins, steps_arr, may_hit = self._ray_setup(vertex_ids, cull)
        count, (start, stop), triangles, cast = len(ids), self.triangle_range, self._triangles, self._bvh.ray_cast
        press = self._pressed_rows(ids)

        def occluded(dirs):
            dirs = _ray_batch(dirs, count)
            nrays = dirs.shape[1]
            # One sum tells whether all are finite (NaN and inf propagate); only
            # then is the per-ray mask needed.
            all_finite = bool(np.isfinite(np.add.reduce(dirs, axis=None)))
            need = None if all_finite else np.isfinite(dirs).all(axis=2)
            if may_hit is not None:
                rows, may = may_hit(dirs)
                # Casting only some rays costs about 25 ns more per cast ray (the
                # masked path below), so a few culled rays are cast after all.
                if (may.size - int(np.count_nonzero(may))) * CULL_WORTH >= count * nrays:
                    if need is None:
                        need = np.ones((count, nrays), dtype=bool)
                    self._leave_out(need, rows, may)
            if press is not None:       # contact rule 3: blocked, nothing to cast
                if need is None:
                    need = np.ones((count, nrays), dtype=bool)
                need[press] = False
            # The hot loop allocates a list per ray; the cyclic GC has nothing to
            # find in them but would scan them (and every live object) repeatedly.
            paused = gc.isenabled()
            gc.disable()
            try:
                if need is None or need.all():
                    rows = chain.from_iterable(map(repeat, origins, repeat(nrays, count)))
                    hits = np.array(_cast_all(cast, rows, dirs.reshape(-1, 3)),
                                    dtype=np.int64).reshape(count, nrays)   # 0: a miss
                    self.cast_count += count * nrays
                else:
                    # Only the rays that may hit (finite, and not culled): not blocked
                    # otherwise.
                    hits = np.zeros((count, nrays), dtype=np.int64)
                    k, r = np.nonzero(need)
                    if len(k):
                        hits[k, r] = _cast_all(cast, map(origins.__getitem__, k.tolist()), dirs[k, r])
                    self.cast_count += len(k)
            finally:
                if paused:
                    gc.enable()
            blocked = hits != SENTINEL
            # Self-hits: a hit on one of this object's triangles that has the vertex.
            k, r = np.nonzero((hits >= start) & (hits < stop))
            if len(k):
                own = (triangles[hits[k, r] - start] == ids[k, None]).any(axis=1)
                if own.any():
                    k, r = k[own], r[own]
                    blocked[k, r] = self._recast_many(k, r, hits[k, r], dirs, origin_arr,
                                                      ids, steps_arr)
            if press is not None:
                blocked[press] = np.isfinite(dirs[press]).all(axis=2)
            return blocked

        return occluded

    def _box_test(self, ids, origin_arr):
        """The box test (core.culling) of these vertices' rays, or None where it
        can leave none out: ``may_hit(dirs) -> (rows, mask)``, ``rows`` (an index
        array, or a slice for all) the vertices it can answer for, ``mask`` which of
        their rays meet a box and must be cast."""
        boxes = self.scene.cull
        if not len(boxes):
            return None
        candidates, cullable = boxes.plan(origin_arr, self.normals[ids])
        rows = np.flatnonzero(cullable)
        if not rows.size:
            return None
        if rows.size == len(ids):
            rows = slice(None)
        origins, normals, candidates = origin_arr[rows], self.normals[ids[rows]], candidates[rows]
        return lambda dirs: (rows, boxes.may_hit(origins, normals, dirs[rows], candidates))

    def _leave_out(self, mask, rows, may):
        """mask[rows] &= may, counting the rays it leaves out in ``culled_count``."""
        before = int(np.count_nonzero(mask))
        mask[rows] &= may
        self.culled_count += before - int(np.count_nonzero(mask))

    def _triangle_normals(self):
        """Unnormalised world normals (T, 3) of this object's triangles (lazily)."""
        if self._tri_normals is None:
            v = self.positions[self._triangles]
            self._tri_normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return self._tri_normals

    def _past_own_hit(self, d, o, tri, step):
        """Distance along unit rays ``d`` from origins ``o`` to just past their hit on
        this object's triangles ``tri`` (global indices), ``step`` beyond it: the
        hit distance from the triangle's plane, in float64."""
        local = tri - self.triangle_range[0]
        n = self._triangle_normals()[local]
        corners = self.positions[self._triangles[local]] - o[:, None]     # (n, 3, 3)
        dn = (d * n).sum(axis=1)
        num = (corners[:, 0] * n).sum(axis=1)
        t = np.divide(num, dn, out=np.zeros_like(num), where=dn != 0)
        # The hit lies on the triangle, so no farther than its farthest corner; this
        # bounds the ill-conditioned plane distance of a grazing ray.
        reach = np.sqrt((corners * corners).sum(axis=2)).max(axis=1)
        return np.clip(np.nan_to_num(t), 0.0, reach) + step

    def _recast_many(self, k, r, tri, dirs, origin_arr, ids, steps):
        """Rays (k, r) of a chunk hit a triangle around their own vertex: cast them on
        from just past it. The hit distance comes from the triangle's plane, in
        float64, which saves casting each of them again from its origin."""
        d = dirs[k, r]
        d /= np.sqrt((d * d).sum(axis=1))[:, None]
        o = origin_arr[k]
        step = steps[k]
        t = self._past_own_hit(d, o, tri, step)
        # Rounds over all these rays at once: a miss is unblocked, a hit on another
        # triangle blocked, a hit on the vertex's own faces steps on past it.
        cast = self._bvh.ray_cast
        start, stop = self.triangle_range
        verts = ids[k]
        out = np.ones(len(d), dtype=bool)   # still inside its own faces at the end: blocked
        live = np.arange(len(d))
        for _ in range(MAX_RECASTS):
            if not live.size:
                break
            pts = o[live] + d[live] * t[live, None]
            hits = list(map(cast, pts.tolist(), d[live].tolist()))
            self.cast_count += len(live)
            idx = np.array([h[2] if h[2] is not None else -1 for h in hits], dtype=np.int64)
            out[live[idx < 0]] = False
            mine = (idx >= start) & (idx < stop)
            rows = np.flatnonzero(mine)
            mine[rows] = (self._triangles[idx[rows] - start] == verts[live[rows], None]).any(axis=1)
            rows = np.flatnonzero(mine)
            dist = np.array([hits[i][3] for i in rows.tolist()], dtype=np.float64)
            live = live[rows]
            t[live] += dist + step[live]
        return out.tolist()

    # -- hit recording (interreflection) --------------------------------------------
    def _ray_setup(self, vertex_ids, cull):
        """(ids, origins array, origins as Vectors (parsed fastest), re-cast steps,
        the box test with ``cull`` else None)."""
        ids = np.asarray(vertex_ids, dtype=np.int64).ravel()
        origin_arr = self.ray_origins(ids)
        may_hit = self._box_test(ids, origin_arr) if cull else None
        return ids, origin_arr, [Vector(o) for o in origin_arr.tolist()], self.offsets[ids], may_hit

    def hits(self, vertex_ids, cull=True):
        """Like ``occlusion``, but says what each ray hits (for the bounce gather).

        Returns a callback ``cast(dirs (K, R, 3)) -> (triangles, locations)``:
        triangles (K, R) int64 global BVH indices, ``SENTINEL`` (0) where the ray
        is not blocked; locations (K, R, 3) float64 world hit points (0 on a
        miss). The origin, self-hit and non-finite rules are those of
        ``occlusion``, so ``triangles != SENTINEL`` is its result ray for ray; a
        ray still inside the vertex's own faces after ``MAX_RECASTS`` reports the
        last own triangle it hit. With ``cull``, rays that meet no object's box are
        not cast (misses), as in ``occlusion``. A separate function, so the boolean
        callback of the shadowed bake keeps its speed.
        """
        ids, origin_arr, origins, steps_arr, may_hit = self._ray_setup(vertex_ids, cull)
        count, (start, stop), triangles, cast = len(ids), self.triangle_range, self._triangles, self._bvh.ray_cast
        press = self._pressed_rows(ids)

        def cast_hits(dirs):
            dirs = _ray_batch(dirs, count)
            nrays = dirs.shape[1]
            finite = np.isfinite(dirs).all(axis=2)
            length = np.sqrt((dirs * dirs).sum(axis=2))
            ok = finite & (length > 0)
            if may_hit is not None:
                self._leave_out(ok, *may_hit(dirs))
            if press is not None:
                ok[press] = False
            unit = np.where(ok[..., None], dirs / np.where(ok, length, 1.0)[..., None], 0.0)
            tri = np.zeros((count, nrays), dtype=np.int64)
            dist = np.zeros((count, nrays))
            k, r = np.nonzero(ok)
            paused = gc.isenabled()
            gc.disable()
            try:
                res = list(map(cast, map(origins.__getitem__, k.tolist()), unit[k, r].tolist()))
            finally:
                if paused:
                    gc.enable()
            self.cast_count += len(k)
            if len(k):
                tri[k, r] = [h[2] or 0 for h in res]
                dist[k, r] = [h[3] or 0.0 for h in res]
            loc = origin_arr[:, None, :] + unit * dist[..., None]
            k, r = np.nonzero((tri >= start) & (tri < stop))
            if len(k):
                own = (triangles[tri[k, r] - start] == ids[k, None]).any(axis=1)
                if own.any():
                    k, r = k[own], r[own]
                    t2, l2 = self._recast_hits(k, r, tri[k, r], unit, origin_arr, ids, steps_arr)
                    tri[k, r] = t2
                    loc[k, r] = l2
            if press is not None:       # contact rule 3: the surface it lies on, at its point
                blocked = finite[press] & (length[press] > 0)
                tri[press] = np.where(blocked, self._pressed_tri[ids[press], None], SENTINEL)
                loc[press] = origin_arr[press, None, :]
            loc[tri == SENTINEL] = 0.0
            return tri, loc

        return cast_hits

    def _recast_hits(self, k, r, tri, unit, origin_arr, ids, steps):
        """``_recast_many`` that keeps the hit: (triangles (n,), locations (n, 3))."""
        d = unit[k, r]
        o = origin_arr[k]
        step = steps[k]
        t = self._past_own_hit(d, o, tri, step)
        cast = self._bvh.ray_cast
        adjacent_set = self._adjacent_set
        out_tri = np.array(tri, dtype=np.int64)
        out_t = np.zeros(len(out_tri))
        casts = 0
        for i, (v, dd, oo, tt, st) in enumerate(zip(ids[k].tolist(), d.tolist(), o.tolist(),
                                                     t.tolist(), step.tolist())):
            adj = adjacent_set(v)
            ux, uy, uz = dd
            ox, oy, oz = oo
            for _ in range(MAX_RECASTS):
                hit = cast((ox + ux * tt, oy + uy * tt, oz + uz * tt), dd)
                casts += 1
                idx = hit[2]
                if idx is None:
                    out_tri[i] = SENTINEL
                    break
                out_tri[i] = idx
                out_t[i] = tt + hit[3]
                if idx not in adj:
                    break
                tt += hit[3] + st
        self.cast_count += casts
        return out_tri, o + d * out_t[:, None]

    def surface_points(self, triangles, locations):
        """Where hits land on this object: for global BVH triangle indices in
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


_HIT_INDEX = itemgetter(2)          # the triangle index of a ray_cast result (None: a miss)


def _cast_all(cast, origins, dirs):
    """Hit indices (a list, 0 = miss) of rays from ``origins`` (an iterable, one per
    ray) along ``dirs`` (N, 3). The loop runs in C (``map``): the directions go in
    as tuples that zip makes from three flat lists of floats, and only the index of
    each result is kept (measured 0.1 us per ray cheaper than a comprehension over
    a nested ``tolist``).
    """
    x, y, z = dirs.T.tolist()
    return [i or 0 for i in map(_HIT_INDEX, map(cast, origins, zip(x, y, z)))]


def _world_normals(matrix, normals_local, has_faces, name):
    """Local vertex normals to world: inverse transpose of matrix_world, renormalised.

    That map keeps outward normals outward under a mirroring (negative) scale too.
    Vertices without faces, or with zero-length normals, get the zero vector.
    """
    m3 = matrix[:3, :3]
    if abs(np.linalg.det(m3)) < 1e-300:
        raise GeometryError(f"'{name}' has a zero scale on some axis; give it a real size before baking")
    n = normals_local @ np.linalg.inv(m3)   # rows: (M^-T n)^T = n^T M^-1
    length = np.linalg.norm(n, axis=1)
    ok = has_faces & (length > 1e-12) & (np.linalg.norm(normals_local, axis=1) > 1e-6)
    out = np.zeros_like(n)
    out[ok] = n[ok] / length[ok, None]
    return out


def _ray_batch(dirs, count):
    """dirs as a float64 (count, R, 3) array; ValueError for any other shape."""
    dirs = np.asarray(dirs, dtype=np.float64)
    if dirs.ndim != 3 or dirs.shape[0] != count or dirs.shape[2] != 3:
        raise ValueError(f"dirs must be ({count}, R, 3), got {dirs.shape}")
    return dirs


def bare_raycast_rate(bvh, origins, dirs, clock=time.perf_counter):
    """Rays per second of a bare ``bvh.ray_cast`` loop over (N, 3) origins and dirs.

    The baseline for benchmarks: the lists are made before the clock starts.
    ``clock`` may be ``time.process_time`` for CPU time on a busy machine.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3).tolist()
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3).tolist()
    cast = bvh.ray_cast
    t0 = clock()
    for a, b in zip(o, d):
        cast(a, b)
    return len(o) / max(clock() - t0, 1e-9)
