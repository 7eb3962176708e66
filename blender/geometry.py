"""Scene geometry for ray casting, and the per-vertex bake targets.

``SceneGeometry.from_depsgraph(depsgraph)`` gathers every visible mesh of an
evaluated depsgraph (meshes with their modifiers, and the mesh that curves, text,
metaballs, surfaces, geometry nodes and collection instances evaluate to) in world
space, as triangles for one ray engine (blender/rays.py: Embree or Blender's
``BVHTree``, setting ``ray_engine``).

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
hit). Both rules live here, in BakeTarget, and hold for either engine alike.
"""
import math
import threading
import time
from typing import NamedTuple

import numpy as np

from ..core import corners
from ..core import nonfinite
from ..core.culling import BoxCull
from ..core.errors import PRTError
from . import rays as ray_engines
from . import storage, targets
from .contact import contact_state


class GeometryError(PRTError):
    """A scene or object that cannot be baked; the message is meant for the user."""


# --- ray origin offset ------------------------------------------------------------
# offset(p) = max(OFFSET_RELATIVE * scene diagonal, OFFSET_ULPS * sum_i |n_i| ulp32(p_i));
# see SceneGeometry.ray_offset for why.
OFFSET_RELATIVE = 1e-5
OFFSET_ULPS = 2.0
# Index of the never-hit degenerate triangle: the engines answer 0 for a miss.
SENTINEL = ray_engines.SENTINEL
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
    """All visible geometry of a depsgraph, in world space, for one ray engine.

    ``rays`` (blender/rays.py) holds the triangles; a hit's index is a triangle
    index, and ``polygon_range(obj)`` gives each original object's [start, stop)
    of them. Index 0 (``SENTINEL``) is a degenerate triangle that is never hit,
    so 0 means a miss; ``num_polygons`` counts the real triangles,
    1 .. num_polygons. ``ray_engine`` is the setting ('AUTO', 'BVHTREE',
    'EMBREE'); ``engine_name`` the engine it resolves to here.
    """

    def __init__(self, bvh, num_polygons, bbox_min, bbox_max, records, mode, seconds,
                 ray_engine='AUTO'):
        self._bvh = bvh
        self._rays = None
        self.engine_name = ray_engines.resolve(ray_engine)
        self._engine_source = None     # (corners, triangles) until the engine is first needed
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
    def from_depsgraph(cls, depsgraph, ray_engine='AUTO'):
        """Every visible mesh of an evaluated depsgraph (``context.evaluated_depsgraph_get()``
        for the viewport, or a render depsgraph), in world space, for one ray engine
        (``ray_engine``: 'AUTO', 'BVHTREE' or 'EMBREE'; rays.RayEngineError when
        Embree is asked for and missing)."""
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
        # The engine is built on first use (``rays``): an UNSHADOWED bake casts no ray and
        # never pays for it (1M vertices: about 3 s and 0.5 GB of Python lists).
        geo = cls(None, ntri - 1, bbox_min, bbox_max, records, depsgraph.mode,
                  time.perf_counter() - t0, ray_engine)
        geo.depsgraph = depsgraph   # evaluated meshes of evaluated bakes are read through it
        geo._engine_source = (all_verts, all_tris)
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
    def engine_arrays(self):
        """(corners (P, 3) float64, triangles (T, 3)) as the engine holds them, the
        never-hit sentinel triangle 0 included."""
        return self._engine_source

    @property
    def rays(self):
        """The scene's ray engine (built from the gathered triangles on first access)."""
        if self._rays is None and self._engine_source is not None:
            t0 = time.perf_counter()
            self._rays = ray_engines.make_engine(*self._engine_source, self.engine_name)
            self.seconds += time.perf_counter() - t0
        return self._rays

    @property
    def bvh(self):
        """A BVHTree of the scene (the BVHTree engine's own; for the benchmarks' bare
        ``ray_cast`` loops and the tests)."""
        if self._bvh is None:
            engine = self.rays
            if isinstance(engine, ray_engines.BVHTreeEngine):
                self._bvh = engine.bvh
            elif self._engine_source is not None:
                self._bvh = ray_engines.BVHTreeEngine(*self._engine_source).bvh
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
        """[start, stop) of ``obj``'s triangles in ``rays``, or None if it is not there."""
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
        self.normals = _world_normals(rec.matrix, layout.normals, counts > 0, rec.name)
        self.offsets = scene.ray_offset(self.positions, self.normals)
        self._nudges = None if layout.per_vertex else corners.contact_nudges(
            self.positions, self.normals, tri, self.offsets)
        self._box = rec.box
        self._pressed = self._pressed_tri = self._shifts = None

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

    def may_hit_own_faces(self):
        """(V,) bool: whether a ray of the vertex can hit one of its own triangles.

        False where every corner of the element's own triangles lies below its
        ray origin's height over its tangent plane by at least half the ray lift
        (less the float32 margin of core.adaptive.OccluderCells, whose bound
        test this is, on the element's own triangles only): every ray starts at
        that height and climbs, so it cannot meet them. The height is the
        origin's as cast, contact rules 1 and 4 included (for a POINT vertex
        that touches nothing it is the lift). Such rays need only an occlusion
        query; the others need the nearest hit, to skip own faces.
        """
        if self._ring_up is None:
            tri = self._triangles
            corner = self.positions[tri]                                  # (T, 3, 3)
            owner = tri.ravel()                                           # each corner's vertex
            # Height of every corner of every triangle above each of its three vertices' planes.
            p = self.positions[owner].reshape(-1, 3, 3)
            n = self.normals[owner].reshape(-1, 3, 3)
            height = np.einsum("tvc,tuc->tvu", n, corner) - np.einsum("tvc,tvc->tv", n, p)[:, :, None]
            reach = height.max(axis=2).ravel()                            # per (triangle, vertex)
            top = np.full(self.vertex_count, -np.inf)
            np.maximum.at(top, owner, reach)
            big = float(np.abs(self.positions).max()) if len(self.positions) else 0.0
            margin = math.sqrt(3.0) * float(np.spacing(np.float32(big)))
            ids = np.arange(self.vertex_count)
            lift = ((self.ray_origins(ids) - self.positions) * self.normals).sum(axis=1)
            self._ring_up = top > lift - 0.5 * self.offsets - margin
        return self._ring_up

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

        Rays of vertices that cannot hit their own faces (``may_hit_own_faces``)
        are occlusion queries; the others ask for the nearest triangle, and those
        that hit one of their own go on past it (``_past_own_faces``). Whole
        batches go to the engine (blender/rays.py), so the same rules hold for
        Embree and the BVHTree.
        """
        ids, origin_arr, steps_arr, may_hit = self._ray_setup(vertex_ids, cull)
        count, engine = len(ids), self.scene.rays
        press = self._pressed_rows(ids)
        own_rows = self.may_hit_own_faces()[ids]
        if not own_rows.any():
            own_rows = None
        elif own_rows.all():
            own_rows = slice(None)

        def occluded(dirs):
            dirs = _ray_batch(dirs, count)
            nrays = dirs.shape[1]
            # One sum tells whether all are finite (NaN and inf propagate); only
            # then is the per-ray mask needed.
            all_finite = bool(np.isfinite(np.add.reduce(dirs, axis=None)))
            need = None if all_finite else np.isfinite(dirs).all(axis=2)
            if may_hit is not None:
                rows, may = may_hit(dirs)
                # Casting only some rays costs a little more per cast ray (a gather),
                # so a few culled rays are cast after all.
                if (may.size - int(np.count_nonzero(may))) * CULL_WORTH >= count * nrays:
                    if need is None:
                        need = np.ones((count, nrays), dtype=bool)
                    self._leave_out(need, rows, may)
            if press is not None:       # contact rule 3: blocked, nothing to cast
                if need is None:
                    need = np.ones((count, nrays), dtype=bool)
                need[press] = False
            blocked = np.zeros((count, nrays), dtype=bool)
            if own_rows is None:            # no ray can meet its own faces: one query
                self._cast_rays(blocked, need, origin_arr, dirs, engine.occluded)
            else:
                hits = np.zeros((count, nrays), dtype=np.int64)
                if isinstance(own_rows, slice):
                    self._cast_rays(hits, need, origin_arr, dirs, engine.first_triangles)
                else:
                    # Rows split by whether their rays can meet their own faces.
                    for rows, fn, out in ((np.flatnonzero(~own_rows), engine.occluded, blocked),
                                          (np.flatnonzero(own_rows), engine.first_triangles, hits)):
                        sub = np.zeros((len(rows), nrays), dtype=out.dtype)
                        self._cast_rays(sub, None if need is None else need[rows], origin_arr[rows],
                                        dirs[rows], fn)
                        out[rows] = sub
                blocked |= hits != SENTINEL
                k, r = self._own_hits(hits, ids)
                if len(k):
                    d = dirs[k, r]
                    d = d / np.sqrt((d * d).sum(axis=1))[:, None]
                    tri, _ = self._past_own_faces(k, d, hits[k, r], origin_arr, ids, steps_arr)
                    blocked[k, r] = tri != SENTINEL
            if press is not None:
                blocked[press] = np.isfinite(dirs[press]).all(axis=2)
            return blocked

        return occluded

    def _cast_rays(self, out, need, origins, dirs, fn):
        """out (K, R) = fn over the rays of ``origins`` (K, 3) along ``dirs`` (K, R, 3)
        where ``need`` (K, R) is True (every ray for None); counts them."""
        nrays = dirs.shape[1]
        if need is None or need.all():
            out[...] = fn(origins, dirs.reshape(-1, 3), nrays).reshape(out.shape)
            self.count_rays(cast=out.size)
            return
        k, r = np.nonzero(need)
        if len(k):
            out[k, r] = fn(origins, dirs[k, r], k)
        self.count_rays(cast=len(k))

    def _own_hits(self, hits, ids):
        """(k, r) of the hits (K, R) global triangle indices on a triangle of the
        ray's own vertex ``ids[k]``."""
        start, stop = self.triangle_range
        k, r = np.nonzero((hits >= start) & (hits < stop))
        if len(k):
            own = (self._triangles[hits[k, r] - start] == ids[k, None]).any(axis=1)
            k, r = k[own], r[own]
        return k, r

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
        self.count_rays(culled=before - int(np.count_nonzero(mask)))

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

    def _past_own_faces(self, k, d, tri, origin_arr, ids, steps):
        """Rays of chunk rows ``k`` (unit directions ``d``) whose nearest hit is
        ``tri``, a triangle around their own vertex: cast on from just past it
        (the distance from the triangle's plane, in float64, which saves casting
        each again from its origin), over and over while the hit is one of the
        vertex's own, at most MAX_RECASTS times, all these rays at once.

        Returns (triangles (n,), distances (n,) float64 from the origin): the
        first other triangle hit and how far, ``SENTINEL`` where the ray gets
        out; a ray still inside its own faces after MAX_RECASTS keeps the last
        own triangle it hit (it counts as blocked)."""
        o = origin_arr[k]
        step = steps[k]
        t = self._past_own_hit(d, o, tri, step)
        engine = self.scene.rays
        start, stop = self.triangle_range
        verts = ids[k]
        out_tri = np.array(tri, dtype=np.int64)
        out_t = np.zeros(len(out_tri))
        live = np.arange(len(d))
        for _ in range(MAX_RECASTS):
            if not live.size:
                break
            hit, dist = engine.intersect(o[live] + d[live] * t[live, None], d[live])
            self.count_rays(cast=len(live))
            out_tri[live] = hit
            out_t[live] = t[live] + np.where(hit != SENTINEL, dist, 0.0)
            mine = (hit >= start) & (hit < stop)
            rows = np.flatnonzero(mine)
            mine[rows] = (self._triangles[hit[rows] - start] == verts[live[rows], None]).any(axis=1)
            rows = np.flatnonzero(mine)
            live = live[rows]
            t[live] += dist[rows] + step[live]
        return out_tri, out_t

    # -- hit recording (interreflection) --------------------------------------------
    def _ray_setup(self, vertex_ids, cull):
        """(ids, origins array, re-cast steps, the box test with ``cull`` else None)."""
        ids = np.asarray(vertex_ids, dtype=np.int64).ravel()
        origin_arr = self.ray_origins(ids)
        may_hit = self._box_test(ids, origin_arr) if cull else None
        return ids, origin_arr, self.offsets[ids], may_hit

    def hits(self, vertex_ids, cull=True):
        """Like ``occlusion``, but says what each ray hits (for the bounce gather).

        Returns a callback ``cast(dirs (K, R, 3)) -> (triangles, locations)``:
        triangles (K, R) int64 global triangle indices, ``SENTINEL`` (0) where the
        ray is not blocked; locations (K, R, 3) float64 world hit points (0 on a
        miss). The origin, self-hit and non-finite rules are those of
        ``occlusion``, so ``triangles != SENTINEL`` is its result ray for ray; a
        ray still inside the vertex's own faces after ``MAX_RECASTS`` reports the
        last own triangle it hit. With ``cull``, rays that meet no object's box are
        not cast (misses), as in ``occlusion``. A separate function, so the boolean
        callback of the shadowed bake keeps its speed.
        """
        ids, origin_arr, steps_arr, may_hit = self._ray_setup(vertex_ids, cull)
        count, engine = len(ids), self.scene.rays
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
            if len(k):
                tri[k, r], t = engine.intersect(origin_arr, unit[k, r], k)
                dist[k, r] = np.where(tri[k, r] != SENTINEL, t, 0.0)
            self.count_rays(cast=len(k))
            k, r = self._own_hits(tri, ids)
            if len(k):
                tri[k, r], dist[k, r] = self._past_own_faces(k, unit[k, r], tri[k, r], origin_arr,
                                                             ids, steps_arr)
            loc = origin_arr[:, None, :] + unit * dist[..., None]
            if press is not None:       # contact rule 3: the surface it lies on, at its point
                blocked = finite[press] & (length[press] > 0)
                tri[press] = np.where(blocked, self._pressed_tri[ids[press], None], SENTINEL)
                loc[press] = origin_arr[press, None, :]
            loc[tri == SENTINEL] = 0.0
            return tri, loc

        return cast_hits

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
