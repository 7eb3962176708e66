"""The batch ray engine: whole arrays of rays against the scene's triangles.

One small interface, two backends (issue 17):

- ``EmbreeEngine``: Intel Embree through the ``embreex`` wheel. One call casts a
  whole array of rays in C and releases the GIL, so a batch is cut into pieces
  cast by a small thread pool (one thread per core). Every ray is answered on
  its own, and the pieces are put back in order, so the answers do not depend
  on the threads: a bake is bit-identical with any number of them.
- ``BVHTreeEngine``: Blender's ``mathutils.bvhtree.BVHTree``, one Python call per
  ray (it holds the GIL, so no threads). The engine wherever embreex cannot be
  imported (a platform without a wheel), and selectable everywhere.

``make_engine(points, triangles, engine)`` builds one from float64 world corners
(P, 3) and triangles (T, 3) (``engine``: 'AUTO', 'BVHTREE' or 'EMBREE'; Auto
is Embree when it imports). Both store the corners as float32 and take origins
and directions as float32 (mathutils vectors are single precision too), and both
use the triangle indices as given: index 0 is the caller's never-hit sentinel
(``SENTINEL``), so 0 means "no hit" in every answer.

Every method takes ``origins`` (K, 3) and ``dirs`` (N, 3) unit vectors, with
``index`` the origin of each ray: an (N,) int array, an int R (R rays from each
origin in turn, N = K R) or ``None`` (N == K, ray i from origin i); and ``tnear`` / ``tfar``: the ray is the segment [tnear, tfar] of
origin + t dir (scalars or (N,) arrays; tnear moves the origin, in float64, the
same way for both engines)::

    engine.occluded(origins, dirs, index)     -> (N,) bool, some triangle on the segment
    engine.first_triangles(origins, dirs, index) -> (N,) int64, the nearest one (0: none)
    engine.intersect(origins, dirs, index)    -> (triangles (N,) int64, t (N,) float64, inf: none)

The origin offsets and self-hit rules are not here: they are the caller's
(geometry.BakeTarget), one rule for both engines.

Precision. Both engines are float32 inside. Embree (built with its robust flag,
embreex's default) and the BVHTree agree on every hit of 200k rays on the
Stanford bunny (FIELD_NOTES) and on 0.5M rays of the benchmark scene; near a
triangle edge or at grazing angles the two roundings can differ, which changes
single rays, well below the bake's own noise (tests/test_rays.py).
"""
import gc
import math
import os
import threading
from itertools import chain, repeat
from operator import itemgetter

import numpy as np

from ..core import parallel
from ..core.errors import PRTError

ENGINES = ('AUTO', 'BVHTREE', 'EMBREE')
SENTINEL = 0
#: Rays per piece of a threaded Embree call (below twice this a batch is one call).
PIECE_RAYS = 8192
#: Environment variable that chooses the engine Auto means (tests, CI).
ENV_OVERRIDE = "PRT_RAY_ENGINE"
_INF = float("inf")


class RayEngineError(PRTError):
    """The ray engine asked for cannot be used here."""


def embree_status():
    """(True, version) when embreex imports, else (False, the reason)."""
    try:
        import embreex
        from embreex import mesh_construction, rtcore_scene  # noqa: F401
    except Exception as exc:        # ImportError, or a wheel for another platform
        return False, f"{type(exc).__name__}: {exc}"
    return True, getattr(embreex, "__version__", "embreex")


def resolve(engine):
    """The engine a setting means here: 'EMBREE' or 'BVHTREE'. Auto is Embree when
    embreex imports (the environment variable PRT_RAY_ENGINE=BVHTREE or EMBREE
    makes Auto mean that one: CI runs the whole suite on each path); Embree asked
    for and missing is a RayEngineError."""
    name = str(engine or 'AUTO').upper()
    if name not in ENGINES:
        raise RayEngineError(f"Unknown ray engine '{engine}'; use one of {', '.join(ENGINES)}")
    if name == 'AUTO':
        name = os.environ.get(ENV_OVERRIDE, 'AUTO').upper()
        if name not in ENGINES:
            raise RayEngineError(f"{ENV_OVERRIDE}={os.environ[ENV_OVERRIDE]!r}: use one of "
                                 f"{', '.join(ENGINES)}")
    if name == 'BVHTREE':
        return name
    ok, why = embree_status()
    if ok:
        return 'EMBREE'
    if name == 'EMBREE':
        raise RayEngineError(f"The Embree ray engine is not available here ({why}): the embreex "
                             f"wheel is bundled for Linux x64, Windows x64 and macOS 13+ only. "
                             f"Use the Auto or BVHTree ray engine")
    return 'BVHTREE'


def resolve_or_auto(engine):
    """``resolve(engine)``, or Auto's engine where that one cannot run here (a
    relight re-casting the sun rays of a bake made on another machine)."""
    try:
        return resolve(engine)
    except RayEngineError:
        return resolve('AUTO')


def make_engine(points, triangles, engine='AUTO', threads=None):
    """An engine over world corners ``points`` (P, 3) and ``triangles`` (T, 3)."""
    name = resolve(engine)
    if name == 'EMBREE':
        return EmbreeEngine(points, triangles, threads)
    return BVHTreeEngine(points, triangles)


def _per_ray(origins, index):
    """The origin of every ray, (N, 3)."""
    origins = np.asarray(origins).reshape(-1, 3)
    if index is None:
        return origins
    if isinstance(index, (int, np.integer)):
        return np.repeat(origins, int(index), axis=0)
    return origins[np.asarray(index)]


def _segments(origins, dirs, index, tnear):
    """Per-ray float64 origins moved to tnear (or None when tnear is 0)."""
    if tnear is None or not np.any(tnear):
        return None
    o = _per_ray(np.asarray(origins, dtype=np.float64), index)
    return o + dirs * np.asarray(tnear, dtype=np.float64).reshape(-1, 1)


def _far(tfar, tnear, n):
    """Distances along the ray from the (moved) origin: (N,) float64 or a scalar."""
    if tfar is None:
        return _INF
    far = np.asarray(tfar, dtype=np.float64)
    if tnear is not None and np.any(tnear):
        far = far - np.asarray(tnear, dtype=np.float64)
    return np.broadcast_to(far, (n,)) if far.ndim else float(far)


class EmbreeEngine:
    """Embree (embreex) over the scene; pieces of each batch cast by threads."""

    name = 'EMBREE'

    def __init__(self, points, triangles, threads=None):
        from embreex import mesh_construction, rtcore_scene
        self._scene = rtcore_scene.EmbreeScene()
        mesh_construction.TriangleMesh(self._scene, np.ascontiguousarray(points, dtype=np.float32),
                                       np.ascontiguousarray(triangles, dtype=np.int32))
        one = np.zeros((1, 3), dtype=np.float32)
        self._scene.run(one, one + 1.0, query='OCCLUDED')        # commits (builds) the BVH now
        self.threads = max(1, int(threads or os.cpu_count() or 1))
        self._pool = None
        self._lock = threading.Lock()

    def _map(self, fn, count):
        """fn(a, b) over pieces [a, b) of count rays, in order, on the pool; in
        one piece in the calling thread where that is a worker of the bake's own
        threads (core.parallel), which already keep every core busy (handing the
        pieces to this pool and back cost about 15% there)."""
        if self.threads == 1 or count < 2 * PIECE_RAYS or parallel.in_worker():
            return [fn(0, count)]
        pieces = min(self.threads * 4, -(-count // PIECE_RAYS))
        edges = np.linspace(0, count, pieces + 1).astype(np.int64).tolist()
        with self._lock:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="prt-embree")
        return list(self._pool.map(fn, edges[:-1], edges[1:]))

    def _run(self, origins, dirs, index, tnear, tfar, query):
        moved = _segments(origins, dirs, index, tnear)
        if moved is not None:
            o32 = moved.astype(np.float32)
        else:
            o32 = _per_ray(np.asarray(origins, dtype=np.float32), index)
        o32 = np.ascontiguousarray(o32)
        d32 = np.ascontiguousarray(np.asarray(dirs, dtype=np.float32).reshape(-1, 3))
        n = len(d32)
        far = _far(tfar, tnear, n)
        far32 = None if np.ndim(far) == 0 and math.isinf(far) else \
            np.ascontiguousarray(np.broadcast_to(np.asarray(far, dtype=np.float32), (n,)))
        run = self._scene.run

        def piece(a, b):
            dist = None if far32 is None else far32[a:b].copy()      # embreex writes into it
            if query == 'INTERSECT':
                return run(o32[a:b], d32[a:b], dist, 'INTERSECT', 1)
            if query == 'PRIMITIVE':        # the nearest hit's primID alone, -1: none
                return run(o32[a:b], d32[a:b], dist, 'INTERSECT')
            return run(o32[a:b], d32[a:b], dist, 'OCCLUDED')         # 0 where occluded
        return n, self._map(piece, n)

    def occluded(self, origins, dirs, index=None, tnear=None, tfar=None):
        n, parts = self._run(origins, dirs, index, tnear, tfar, 'OCCLUDED')
        return np.concatenate(parts) == 0 if parts else np.zeros(n, dtype=bool)

    def intersect(self, origins, dirs, index=None, tnear=None, tfar=None):
        n, parts = self._run(origins, dirs, index, tnear, tfar, 'INTERSECT')
        prim = np.concatenate([p["primID"] for p in parts]).astype(np.int64)
        dist = np.concatenate([p["tfar"] for p in parts]).astype(np.float64)
        hit = prim >= 0
        tri = np.where(hit, prim, SENTINEL)
        t = np.where(hit, dist, _INF)
        if tnear is not None and np.any(tnear):
            t = np.where(hit, t + np.asarray(tnear, dtype=np.float64), _INF)
        return tri, t

    def first_triangles(self, origins, dirs, index=None, tnear=None, tfar=None):
        # The nearest hit's primitive alone (embreex's INTERSECT without its hit
        # record): the same triangle as ``intersect`` gives, a little sooner.
        n, parts = self._run(origins, dirs, index, tnear, tfar, 'PRIMITIVE')
        prim = np.concatenate(parts).astype(np.int64) if parts else np.zeros(n, dtype=np.int64)
        return np.where(prim >= 0, prim, SENTINEL)

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


_HIT_INDEX = itemgetter(2)          # the triangle index of a ray_cast result (None: a miss)


class BVHTreeEngine:
    """Blender's BVHTree: one ``ray_cast`` per ray from a C-level ``map`` loop."""

    name = 'BVHTREE'
    threads = 1

    def __init__(self, points, triangles):
        from mathutils.bvhtree import BVHTree
        self.bvh = BVHTree.FromPolygons(np.asarray(points, dtype=np.float64).tolist(),
                                        np.asarray(triangles, dtype=np.int64).tolist(),
                                        all_triangles=True)

    def _rays(self, origins, dirs, index, tnear):
        """(origin per ray as an iterable, directions as tuples of floats)."""
        from mathutils import Vector
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        moved = _segments(origins, dirs, index, tnear)
        if moved is not None:
            rows = moved.tolist()
        else:
            # Vectors are parsed fastest; one per origin, repeated for its rays.
            vecs = [Vector(o) for o in np.asarray(origins, dtype=np.float64).reshape(-1, 3).tolist()]
            if index is None:
                rows = vecs
            elif isinstance(index, (int, np.integer)):
                rows = chain.from_iterable(map(repeat, vecs, repeat(int(index), len(vecs))))
            else:
                rows = map(vecs.__getitem__, np.asarray(index).tolist())
        x, y, z = dirs.T.tolist()
        return rows, zip(x, y, z), len(dirs)

    def _cast(self, origins, dirs, index, tnear, tfar):
        rows, d, n = self._rays(origins, dirs, index, tnear)
        far = _far(tfar, tnear, n)
        cast = self.bvh.ray_cast
        if np.ndim(far) == 0:
            if math.isinf(far):
                return map(cast, rows, d)
            return map(cast, rows, d, repeat(float(far), n))
        return map(cast, rows, d, np.asarray(far, dtype=np.float64).tolist())

    def first_triangles(self, origins, dirs, index=None, tnear=None, tfar=None):
        hits = self._cast(origins, dirs, index, tnear, tfar)
        with _gc_paused():
            return np.array([i or 0 for i in map(_HIT_INDEX, hits)], dtype=np.int64)

    def occluded(self, origins, dirs, index=None, tnear=None, tfar=None):
        return self.first_triangles(origins, dirs, index, tnear, tfar) != SENTINEL

    def intersect(self, origins, dirs, index=None, tnear=None, tfar=None):
        with _gc_paused():
            hits = list(self._cast(origins, dirs, index, tnear, tfar))
        tri = np.array([h[2] or 0 for h in hits], dtype=np.int64)
        t = np.array([h[3] if h[3] is not None else _INF for h in hits], dtype=np.float64)
        if tnear is not None and np.any(tnear):
            t = np.where(tri != SENTINEL, t + np.asarray(tnear, dtype=np.float64), _INF)
        return tri, t

    def close(self):
        pass



class _gc_paused:
    """The cyclic GC off for a hot loop: ``ray_cast`` makes a tuple per ray, which
    the GC would scan (with every live object) over and over, finding nothing."""

    def __enter__(self):
        self.was = gc.isenabled()
        gc.disable()

    def __exit__(self, *exc):
        if self.was:
            gc.enable()
