"""A bake target's rays through the scene's ray engine (blender/rays.py): the
occlusion and hit callbacks of geometry's BakeTarget, and contact rule 2 (hits
on an element's own faces are stepped past).

Where a ray starts (rules 1, 3, 4, 5) is the target's (bake_target.py); what the
box test leaves out is core.culling's. Whole batches go to the engine, so every
rule holds for Embree and the BVHTree alike.
"""
import numpy as np

from .rays import SENTINEL

# How many own-triangle hits one ray may step past before it counts as blocked.
MAX_RECASTS = 8
# Cull a chunk's rays only when at least 1 in CULL_WORTH of them can be left out.
CULL_WORTH = 16


def occlusion(target, vertex_ids, cull=True):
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
    ids, origin_arr, steps_arr, may_hit = _setup(target, vertex_ids, cull)
    count, engine = len(ids), target.scene.rays
    press = target.pressed_rows(ids)
    own_rows = target.may_hit_own_faces()[ids]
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
                _leave_out(target, need, rows, may)
        if press is not None:       # contact rule 3: blocked, nothing to cast
            if need is None:
                need = np.ones((count, nrays), dtype=bool)
            need[press] = False
        blocked = np.zeros((count, nrays), dtype=bool)
        if own_rows is None:            # no ray can meet its own faces: one query
            _cast_rays(target, blocked, need, origin_arr, dirs, engine.occluded)
        else:
            hits = np.zeros((count, nrays), dtype=np.int64)
            if isinstance(own_rows, slice):
                _cast_rays(target, hits, need, origin_arr, dirs, engine.first_triangles)
            else:
                # Rows split by whether their rays can meet their own faces.
                for rows, fn, out in ((np.flatnonzero(~own_rows), engine.occluded, blocked),
                                      (np.flatnonzero(own_rows), engine.first_triangles, hits)):
                    sub = np.zeros((len(rows), nrays), dtype=out.dtype)
                    _cast_rays(target, sub, None if need is None else need[rows], origin_arr[rows],
                                    dirs[rows], fn)
                    out[rows] = sub
            blocked |= hits != SENTINEL
            k, r = _own_hits(target, hits, ids)
            if len(k):
                d = dirs[k, r]
                d = d / np.sqrt((d * d).sum(axis=1))[:, None]
                tri, _ = _past_own_faces(target, k, d, hits[k, r], origin_arr, ids, steps_arr)
                blocked[k, r] = tri != SENTINEL
        if press is not None:
            blocked[press] = np.isfinite(dirs[press]).all(axis=2)
        return blocked

    return occluded


def hits(target, vertex_ids, cull=True):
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
    ids, origin_arr, steps_arr, may_hit = _setup(target, vertex_ids, cull)
    count, engine = len(ids), target.scene.rays
    press = target.pressed_rows(ids)

    def cast_hits(dirs):
        dirs = _ray_batch(dirs, count)
        nrays = dirs.shape[1]
        finite = np.isfinite(dirs).all(axis=2)
        length = np.sqrt((dirs * dirs).sum(axis=2))
        ok = finite & (length > 0)
        if may_hit is not None:
            _leave_out(target, ok, *may_hit(dirs))
        if press is not None:
            ok[press] = False
        unit = np.where(ok[..., None], dirs / np.where(ok, length, 1.0)[..., None], 0.0)
        tri = np.zeros((count, nrays), dtype=np.int64)
        dist = np.zeros((count, nrays))
        k, r = np.nonzero(ok)
        if len(k):
            tri[k, r], t = engine.intersect(origin_arr, unit[k, r], k)
            dist[k, r] = np.where(tri[k, r] != SENTINEL, t, 0.0)
        target.count_rays(cast=len(k))
        k, r = _own_hits(target, tri, ids)
        if len(k):
            tri[k, r], dist[k, r] = _past_own_faces(target, k, unit[k, r], tri[k, r], origin_arr,
                                                         ids, steps_arr)
        loc = origin_arr[:, None, :] + unit * dist[..., None]
        if press is not None:       # contact rule 3: the surface it lies on, at its point
            blocked = finite[press] & (length[press] > 0)
            tri[press] = np.where(blocked, target.pressed_triangles[ids[press], None], SENTINEL)
            loc[press] = origin_arr[press, None, :]
        loc[tri == SENTINEL] = 0.0
        return tri, loc

    return cast_hits


def _setup(target, vertex_ids, cull):
    """(ids, origins array, re-cast steps, the box test with ``cull`` else None)."""
    ids = np.asarray(vertex_ids, dtype=np.int64).ravel()
    origin_arr = target.ray_origins(ids)
    may_hit = _box_test(target, ids, origin_arr) if cull else None
    return ids, origin_arr, target.offsets[ids], may_hit


def _cast_rays(target, out, need, origins, dirs, fn):
    """out (K, R) = fn over the rays of ``origins`` (K, 3) along ``dirs`` (K, R, 3)
    where ``need`` (K, R) is True (every ray for None); counts them."""
    nrays = dirs.shape[1]
    if need is None or need.all():
        out[...] = fn(origins, dirs.reshape(-1, 3), nrays).reshape(out.shape)
        target.count_rays(cast=out.size)
        return
    k, r = np.nonzero(need)
    if len(k):
        out[k, r] = fn(origins, dirs[k, r], k)
    target.count_rays(cast=len(k))


def _own_hits(target, hits, ids):
    """(k, r) of the hits (K, R) global triangle indices on a triangle of the
    ray's own vertex ``ids[k]``."""
    start, stop = target.triangle_range
    k, r = np.nonzero((hits >= start) & (hits < stop))
    if len(k):
        own = target.owns(ids[k], hits[k, r] - start)
        k, r = k[own], r[own]
    return k, r


def _box_test(target, ids, origin_arr):
    """The box test (core.culling) of these vertices' rays, or None where it
    can leave none out: ``may_hit(dirs) -> (rows, mask)``, ``rows`` (an index
    array, or a slice for all) the vertices it can answer for, ``mask`` which of
    their rays meet a box and must be cast."""
    boxes = target.scene.cull
    if not len(boxes):
        return None
    candidates, cullable = boxes.plan(origin_arr, target.normals[ids])
    rows = np.flatnonzero(cullable)
    if not rows.size:
        return None
    if rows.size == len(ids):
        rows = slice(None)
    origins, normals, candidates = origin_arr[rows], target.normals[ids[rows]], candidates[rows]
    return lambda dirs: (rows, boxes.may_hit(origins, normals, dirs[rows], candidates))


def _leave_out(target, mask, rows, may):
    """mask[rows] &= may, counting the rays it leaves out in ``culled_count``."""
    before = int(np.count_nonzero(mask))
    mask[rows] &= may
    target.count_rays(culled=before - int(np.count_nonzero(mask)))


def _past_own_hit(target, d, o, tri, step):
    """Distance along unit rays ``d`` from origins ``o`` to just past their hit on
    this object's triangles ``tri`` (global indices), ``step`` beyond it: the
    hit distance from the triangle's plane, in float64."""
    local = tri - target.triangle_range[0]
    n = target.triangle_normals()[local]
    corners = target.triangle_corners(local) - o[:, None]     # (n, 3, 3)
    dn = (d * n).sum(axis=1)
    num = (corners[:, 0] * n).sum(axis=1)
    t = np.divide(num, dn, out=np.zeros_like(num), where=dn != 0)
    # The hit lies on the triangle, so no farther than its farthest corner; this
    # bounds the ill-conditioned plane distance of a grazing ray.
    reach = np.sqrt((corners * corners).sum(axis=2)).max(axis=1)
    return np.clip(np.nan_to_num(t), 0.0, reach) + step


def _past_own_faces(target, k, d, tri, origin_arr, ids, steps):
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
    t = _past_own_hit(target, d, o, tri, step)
    engine = target.scene.rays
    start, stop = target.triangle_range
    verts = ids[k]
    out_tri = np.array(tri, dtype=np.int64)
    out_t = np.zeros(len(out_tri))
    live = np.arange(len(d))
    for _ in range(MAX_RECASTS):
        if not live.size:
            break
        hit, dist = engine.intersect(o[live] + d[live] * t[live, None], d[live])
        target.count_rays(cast=len(live))
        out_tri[live] = hit
        out_t[live] = t[live] + np.where(hit != SENTINEL, dist, 0.0)
        mine = (hit >= start) & (hit < stop)
        rows = np.flatnonzero(mine)
        mine[rows] = target.owns(verts[live[rows]], hit[rows] - start)
        rows = np.flatnonzero(mine)
        live = live[rows]
        t[live] += dist[rows] + step[live]
    return out_tri, out_t

# -- hit recording (interreflection) --------------------------------------------


def _ray_batch(dirs, count):
    """dirs as a float64 (count, R, 3) array; ValueError for any other shape."""
    dirs = np.asarray(dirs, dtype=np.float64)
    if dirs.ndim != 3 or dirs.shape[0] != count or dirs.shape[2] != 3:
        raise ValueError(f"dirs must be ({count}, R, 3), got {dirs.shape}")
    return dirs
