"""The scene's geometry for ray casting, and the bake target of each object.

``SceneGeometry.from_depsgraph(depsgraph)`` gathers every visible mesh of an
evaluated depsgraph (meshes with their modifiers, and the mesh that curves, text,
metaballs, surfaces, geometry nodes and collection instances evaluate to) in world
space, as triangles for one ray engine (blender/rays.py: Embree or Blender's
``BVHTree``, setting ``ray_engine``).

``SceneGeometry.target(obj)`` gives a ``BakeTarget`` (bake_target.py): the
object's elements (vertices, or distinct corner normals), where their rays start
and the contact rules; its ``occlusion`` and ``hits`` callbacks cast through the
engine (casting.py)::

    geo = SceneGeometry.from_depsgraph(context.evaluated_depsgraph_get())
    tgt = geo.target(obj)
    occluded = tgt.occlusion(ids)          # a chunk of K elements
    blocked = occluded(dirs)               # dirs (K, R, 3) -> (K, R) bool, True = blocked

Where the results are stored (on the mesh, or per evaluated item of a live
modifier stack) is decided here too (``target``), with targets.py.
"""
import math
import time
from typing import NamedTuple

import numpy as np

from ..core import nonfinite
from ..core.extent import body_diagonal
from ..core.culling import BoxCull
from ..core.errors import PRTError
from . import rays as ray_engines
from . import targets, topology
from .bake_target import BakeTarget, has_zero_scale


class GeometryError(PRTError):
    """A scene or object that cannot be baked; the message is meant for the user."""


# --- ray origin offset ------------------------------------------------------------
# offset(p) = max(OFFSET_RELATIVE * scene diagonal, OFFSET_ULPS * sum_i |n_i| ulp32(p_i));
# see SceneGeometry.ray_offset for why.
OFFSET_RELATIVE = 1e-5
OFFSET_ULPS = 2.0
# The relative term's length: the scene's diagonal, but at most LOCAL_REACH times the
# diagonal of the point's own object box (see SceneGeometry.ray_offset).
LOCAL_REACH = 100.0
# Index of the never-hit degenerate triangle: the engines answer 0 for a miss.
SENTINEL = ray_engines.SENTINEL
# Padding of the ray-culling boxes (core.culling): CULL_PAD_RELATIVE * scene diagonal
# plus CULL_PAD_ULPS float32 ULPs of the largest coordinate; well below the lift of
# ray origins (OFFSET_RELATIVE), so a flat ground's own box stays below its origins.
CULL_PAD_RELATIVE = 1e-6
CULL_PAD_ULPS = 8.0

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
                 "normals_local", "vertex_count", "edges", "local", "corners", "signature", "box", "row")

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
        self.local = local          # evaluated local coordinates (V, 3), kept only when modifiers are on
        self.corners = corners      # targets.read_corners of the evaluated mesh (None: smooth)
        self.signature = signature  # topology.topology_signature of it, when modifiers are on
        self.box = None             # its index in the scene's boxes (SceneGeometry.boxes)
        self.row = 0                # its first vertex's row in the tree's (SceneGeometry.points)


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
        self._body_sizes = {}       # box index -> its body's diagonal (body_sizes), as asked for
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
                    _edge_pairs(mesh) if modified else None, co if modified else None,
                    targets.read_corners(mesh), topology.topology_signature(mesh) if modified else None)
                rec.box, rec.row = len(lows), nvert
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
            bbox_min, bbox_max = np.min(lows, axis=0), np.max(highs, axis=0)
        else:
            bbox_min = bbox_max = np.zeros(3)
        # The sentinel: a triangle collapsed to one point (a bbox corner, so the
        # tree's bounds do not grow), which no ray can hit, takes index 0.
        all_verts = np.concatenate(verts + [np.asarray(bbox_min, dtype=np.float64)[None]])
        all_tris = np.concatenate([np.full((1, 3), nvert, dtype=np.int64)] + tris)
        for rec in records.values():    # its world vertices as rows of the tree's: held once (issue 24)
            if rec.stop > rec.start:
                rec.positions = all_verts[rec.row:rec.row + rec.vertex_count]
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
    def built_engine(self):
        """The ray engine if a bake has built it (``rays``), else None."""
        return self._rays

    @property
    def engine_threads(self):
        """The threads of the engine a bake built (after ``release`` too), or None."""
        engine = self._rays
        return int(getattr(engine, "threads", 1)) if engine is not None else getattr(self, "_released_threads", None)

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
    def ray_offset(self, positions, normals=None, box=None):
        """Distance (V,) to lift ray origins at world ``positions`` (V, 3) along the normal.

        ``max(OFFSET_RELATIVE * D, OFFSET_ULPS * sum_i |n_i| ulp32(p_i))``, D the scene
        diagonal, n the unit normal (without normals, the bound for the worst
        direction, ``sqrt(3) ulp32(|p|_inf)``, stands in for the sum). With ``box``
        (an index into ``boxes()``, or one per point, -1 for none: the object the
        points lie on), D is at most LOCAL_REACH times that box's diagonal, so one
        far-off face elsewhere (a stray vertex at 1e7 in another mesh makes D 1e7)
        does not lift every origin by metres and take every shadow with it; where
        the scene is under LOCAL_REACH times the object, nothing changes.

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
        length = _relative_length(self.diagonal, body_sizes(self, box), len(p), box)
        return np.maximum(OFFSET_RELATIVE * length, OFFSET_ULPS * spread)

    def polygon_range(self, obj):
        """[start, stop) of ``obj``'s triangles in ``rays``, or None if it is not there."""
        rec = self._records.get(_object_key(obj))
        return None if rec is None else (rec.start, rec.stop)

    @property
    def object_names(self):
        return sorted(r.name for r in self._records.values())

    def target(self, obj):
        """The ``BakeTarget`` of an original mesh object that is in the tree."""
        rec = self.checked_record(obj)
        original = getattr(obj, "original", None) or obj
        return _vertex_target(self, rec, original)

    def checked_record(self, obj):
        """What the tree holds of an original mesh object (its world vertices and
        triangles, matrix, [start, stop) of its triangles, box), after the checks
        every bake target of it needs (GeometryError for the user)."""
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
        if has_zero_scale(rec.matrix):
            raise GeometryError(f"'{name}' has a zero scale on some axis; give it a real size before baking")
        return rec


def release(geo):
    """Let go of ``geo``'s ray engine and of the arrays only a bake's passes read
    (the triangles, the objects' records), once they are done (bake/job.py,
    issue 24); what the report reads stays (``left_out``, ``seconds``,
    ``engine_threads``).  Nothing can be cast or targeted after it."""
    if geo._rays is not None:
        geo._released_threads = int(getattr(geo._rays, "threads", 1))
        geo._rays.close()
    geo._rays = geo._bvh = geo._cull = None
    geo._engine_source = geo._box_source = None
    geo.points = geo.triangles = geo.smooth = None
    geo._records = {}
    geo.surfaces = []
    geo._body_sizes = {}


def _vertex_target(geometry, rec, original):
    """The per-vertex (or per-corner) BakeTarget of a checked record."""
    layout = targets.mesh_layout(rec.normals_local, rec.triangles, rec.corners)
    if _stored_on_mesh(original.data, rec, layout):
        return BakeTarget(geometry, rec, layout, targets.placement_for(layout))
    # The modifiers change the topology: bake the evaluated mesh and store it per
    # evaluated item (targets.py, evaluated.py), with a base map for the mesh itself.
    items_of_vertex = np.zeros(rec.vertex_count, dtype=np.int64)
    items_of_vertex[layout.vertex[::-1]] = layout.first_item[::-1]
    base = targets.base_map(_local_positions(original.data), rec.local, items_of_vertex)
    evaluated = {"signature": list(rec.signature), "base_map": base}
    target = BakeTarget(geometry, rec, layout, targets.placement_for(layout, original, evaluated))
    target.evaluated_mesh = lambda: original.evaluated_get(geometry.depsgraph).data
    return target


def body_sizes(geo, box=None):
    """(B,) per box of ``geo.boxes()``, the diagonal of its instance's body: its
    faces' corners without the stray ones (core.extent.body_diagonal, a
    LOCAL_REACH-fold jump in distance), so a stray vertex of an object's own
    mesh does not grow its ray lift.  Found (once per SceneGeometry) for the
    boxes in ``box`` (an index, an array of them, or None: none), NaN for the
    others."""
    lows, _ = geo.boxes()
    out = np.full(len(lows), np.nan)
    if box is None or not len(lows):
        return out
    found = geo._body_sizes
    for b in np.unique(np.asarray(box, dtype=np.int64)).tolist():
        if not 0 <= b < len(lows):
            continue
        if b not in found:
            surface = geo.surfaces[b]
            corners = np.unique(geo.triangles[surface.tri_start - 1:surface.tri_stop - 1])
            found[b] = body_diagonal(geo.points[corners], LOCAL_REACH)
        out[b] = found[b]
    return out


def _relative_length(diagonal, sizes, count, box):
    """(count,) the length of ray_offset's relative term: the scene's diagonal,
    capped per point by LOCAL_REACH times the diagonal of its box's body
    (``sizes``, SceneGeometry.body_sizes; ``box``: None, an index into the boxes,
    or one per point, -1 for none)."""
    out = np.full(count, diagonal)
    if box is None or not len(sizes):
        return out
    index = np.broadcast_to(np.asarray(box, dtype=np.int64), (count,))
    known = (index >= 0) & (index < len(sizes))
    out[known] = np.minimum(out[known], LOCAL_REACH * sizes[index[known]])
    return out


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
            and np.array_equal(topology.corner_vertices(mesh), rec.corners[0]))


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
