"""The bounce pass (mode INTERREFLECTED): Sloan's interreflected transfer, the
light bouncing off the whole visible scene (core.interreflection,
core.bounce_sources; issue 16).

After the per-object (shadowed) transfer:

1. **The receivers' rays.**  ``rays`` hit-recording rays per baked vertex
   (``geometry.BakeTarget.hits``: the same seeds, directions and self-hit rules
   as the shadowed rays).  Each hit is classified (``Nodes.classify``): on a
   coarse triangle it becomes a point source, else it reads the hit triangle's
   corners, from the side the ray meets.
2. **The sources' rays, depth by depth.**  Every source (a vertex outside the
   bake or seen from the back, a hit point on a coarse triangle) gets its
   shadowed transfer from rays cast there: ``SOURCE_RAYS`` per vertex source,
   ``POINT_RAYS`` per point source (at most the bake's ``rays``), through
   ``core.transfer.shadowed_transfer`` (so the same low-discrepancy rays and
   control variate).  Sources that deeper bounces read record their hits too.
   Nothing of this is stored on any mesh.
3. **The bounces.**  One sparse gather over all nodes (``build_gather``); each
   bounce is one sparse product; the receivers' total ``T^0 + ... + T^N`` is
   relit and stored as before (``channels`` 1 or 3).
"""
import time

import numpy as np

from ..core import bounce_sources as nodes_mod
from ..core import interreflection, sampling, transfer
from ..core import relight as core_relight
from ..blender import bounce_scene, geometry
from ..blender import targets as mesh_targets

#: Rays per vertex source and per point source (each at most the bake's rays):
#: their transfer is read only through the bounces, averaged over many hits.
SOURCE_RAYS = 64
POINT_RAYS = 32
GATHER_RAY_BATCH = 256
GATHER_CHUNK = 64           # receivers per step of the gather (a step stays well under 0.1 s)
SOURCE_STEP_RAYS = 16384    # rays per step of the sources
#: Seed stream of the sources' rays (the receivers' rays use the bake's seed).
_SOURCE_SEED = 0xB0C5


def bounce_pass(job, targets):
    """Generator of (fraction, text): the bounces of ``job`` (a BakeJob whose
    per-object transfer is done); updates each object's result in place: the
    per-channel transfer (``channels`` 1 or 3 in the metadata), the relit
    colours and an "interreflection" entry in its report."""
    s = job.settings
    if s.mode != 'INTERREFLECTED':
        return
    objs = list(zip(job.objects, targets))
    offsets = np.cumsum([0] + [t.vertex_count for _, t in objs])
    nv = int(offsets[-1])
    albedos = [mesh_targets.element_albedo(obj, target)[0] for obj, target in objs]
    t_start = time.perf_counter()
    surfaces, starts = bounce_scene.surfaces(job.geometry, [(o, t, a) for (o, t), a in zip(objs, albedos)])
    tree_ids = np.concatenate([start + t.layout.vertex for start, (_, t) in zip(starts, objs)])   # per element
    nodes = nodes_mod.Nodes(surfaces, tree_ids)
    gather = yield from _receivers_rays(s, objs, offsets, tree_ids, nodes)
    t_sources = time.perf_counter()
    bounces = int(s.bounces)
    rays = {nodes_mod.RECEIVER: int(s.rays), nodes_mod.VERTEX: min(int(s.rays), SOURCE_RAYS),
            nodes_mod.POINT: min(int(s.rays), POINT_RAYS)}
    caster = bounce_scene.SourceRays(job.geometry, surfaces)
    # (node ids, their shadowed transfer, rays each cast): the receivers', then the sources'.
    t0_parts = [(np.arange(nv), np.concatenate([job.results[o.name].transfer for o, _ in objs]),
                 np.where(gather["cast"], rays[nodes_mod.RECEIVER], 0))]
    levels = []
    for depth in range(1, bounces + 1):
        level = nodes.level(depth).arrays()
        levels.append({"depth": depth, "vertex_sources": int((level[1] == nodes_mod.VERTEX).sum()),
                       "point_sources": int((level[1] == nodes_mod.POINT).sum())})
        for kind in (nodes_mod.VERTEX, nodes_mod.POINT):
            pick = np.flatnonzero(level[1] == kind)
            for ids, rows in (yield from _source_rays(s, caster, nodes, [a[pick] for a in level],
                                                      rays[kind], depth < bounces, depth)):
                t0_parts.append((ids, rows, rays[kind]))
    t_sources = time.perf_counter() - t_sources
    t0_all = np.zeros((nodes.count, s.order * s.order))
    rays_per = np.zeros(nodes.count)
    for ids, rows, count in t0_parts:
        t0_all[ids] = rows
        rays_per[ids] = count
    rec, cor, bar, alb = nodes.gather_entries()
    g = interreflection.build_gather(rec, cor, bar, alb, rays_per, nodes.count)
    job.add_seconds("bounce_gather", t_start)
    # Bounce b is read at depth <= N - b only (the last one by the receivers alone).
    total, per_bounce = yield from _bounces(g, t0_all, nv, [nodes.count_through(bounces - b)
                                                            for b in range(1, bounces + 1)])
    job.seconds["bounces"] = job.seconds.get("bounces", 0.0) + sum(per_bounce)
    sources = {
        "vertex_sources": nodes.kinds[nodes_mod.VERTEX], "point_sources": nodes.kinds[nodes_mod.POINT],
        "vertex_source_rays": rays[nodes_mod.VERTEX], "point_source_rays": rays[nodes_mod.POINT],
        "rays_cast": int(caster.cast_count), "rays_culled": int(caster.culled_count), "levels": levels,
        "seconds": round(t_sources, 6),
    }
    for (obj, target), off, albedo in zip(objs, offsets[:-1], albedos):
        _finish(job, obj, target, albedo, total[off:off + target.vertex_count], g, gather, sources,
                per_bounce)


def _receivers_rays(s, objs, offsets, tree_ids, nodes):
    """Step 1: the baked vertices' hit-recording rays, classified into ``nodes``
    (depth 1, point sources allowed).  Returns the counts."""
    nv_all = int(offsets[-1]) or 1
    cast_mask = np.zeros(int(offsets[-1]), dtype=bool)
    rays = culled = hits = 0
    for (obj, target), off in zip(objs, offsets[:-1]):
        culled0 = target.culled_count
        unit, valid = sampling.normalize_normals(target.normals)
        seeds = sampling.vertex_seeds(s.seed, np.arange(target.vertex_count))
        ids_all = np.flatnonzero(valid)
        for c0 in range(0, ids_all.size, GATHER_CHUNK):
            ids = ids_all[c0:c0 + GATHER_CHUNK]
            cast = target.hits(ids, cull=s.leave_out)
            origins = target.ray_origins(ids)
            for r0 in range(0, s.rays, GATHER_RAY_BATCH):
                r1 = min(s.rays, r0 + GATHER_RAY_BATCH)
                dirs = sampling.directions_batch("low_discrepancy", s.rays, r0, r1, unit[ids], seeds[ids])
                tri, loc = cast(dirs)
                k, r = np.nonzero(tri != geometry.SENTINEL)
                hits += k.size
                dist = np.sqrt(((loc[k, r] - origins[k]) ** 2).sum(axis=1))
                senders = off + ids[k]
                nodes.classify(senders, tree_ids[senders][:, None], tri[k, r], loc[k, r], dirs[k, r],
                               dist, depth=1, points=True)
            cast_mask[off + ids] = True
            rays += ids.size * s.rays
            yield (off + ids[-1] + 1) / nv_all, f"bounce light: gathering on '{obj.name}'"
        culled += target.culled_count - culled0
    return {"rays": rays, "culled": culled, "hits": hits, "cast": cast_mask}


def _source_rays(s, caster, nodes, level, rays, record, depth):
    """Step 2 for one kind of node of one depth: their shadowed transfer, and with
    ``record`` their hits classified at depth + 1.  Returns [(ids, transfer)]."""
    ids, _, pos, nrm, lift, own = level
    out = []
    step = max(1, SOURCE_STEP_RAYS // rays)
    for c0 in range(0, len(ids), step):
        c = slice(c0, c0 + step)
        cast = caster.caster(pos[c], lift[c], nrm[c], own[c], cull=s.leave_out)
        seen = []

        def occluded(dirs):
            tri, loc, dist = cast(dirs)
            seen.append((dirs, tri, loc, dist))
            return tri != geometry.SENTINEL

        res = transfer.shadowed_transfer(nrm[c], s.order, rays, occluded,
                                         sampling.vertex_seeds(s.seed ^ _SOURCE_SEED, ids[c]),
                                         ray_batch=rays)
        out.append((ids[c], res.transfer))
        if record:
            for dirs, tri, loc, dist in seen:
                k, r = np.nonzero(tri != geometry.SENTINEL)
                nodes.classify(ids[c][k], own[c][k], tri[k, r], loc[k, r], dirs[k, r], dist[k, r],
                               depth=depth + 1)
        yield min(1.0, (c0 + step) / len(ids)), f"bounce light: sources at depth {depth}"
    return out


def _bounces(g, t0_all, receivers, rows):
    """Step 3: the receivers' ``T^0 + T^1 + ... + T^N`` (receivers, n, 3) and the
    seconds per bounce; bounce b is computed on the first ``rows[b - 1]`` nodes."""
    bounces = len(rows)
    total = np.repeat(t0_all[:receivers, :, None], 3, axis=2)
    per_bounce = []
    prev = t0_all
    for b in range(bounces):
        t1 = time.perf_counter()
        steps = interreflection.iter_gather(g, prev, rows=rows[b])
        while True:
            try:
                fraction = next(steps)
            except StopIteration as done:
                prev = done.value
                break
            spent = time.perf_counter() - t1
            yield fraction, f"bounce light: bounce {b + 1} of {bounces}"
            t1 = time.perf_counter() - spent          # the time outside this generator is not ours
        total += prev[:receivers]
        per_bounce.append(time.perf_counter() - t1)
    return total, per_bounce


def _finish(job, obj, target, albedo, total, g, gather, sources, per_bounce):
    """One object's result: packed transfer, relit colours, report entry."""
    s = job.settings
    res = job.results[obj.name]
    t1 = time.perf_counter()
    packed, channels = interreflection.pack_channels(total)
    irradiance, clamped = core_relight.clamp_negative(
        interreflection.relight(packed, job.lighting, 1.0, channels).astype(np.float64))
    relit = irradiance * albedo
    job.add_seconds("relight", t1, obj)
    res.transfer, res.relit, res.irradiance = packed, relit, irradiance
    res.meta.update(channels=int(channels), bounces=int(s.bounces))
    rep = res.report
    rep["clamped_values"] = int(clamped)
    if not rep.get("rays"):
        rep["rays"] = int(s.rays)
        rep["rays_skipped"] = int(max(target.vertex_count * s.rays - rep.get("rays_cast", 0), 0))
    rep["interreflection"] = {
        "bounces": int(s.bounces), "channels": int(channels),
        "gather_rays": int(gather["rays"]), "gather_rays_culled": int(gather["culled"]),
        "gather_hits": int(gather["hits"]), "gather_entries": g.nnz,
        "sources": sources,
        "seconds_gather": round(job.seconds["bounce_gather"], 6),
        "seconds_per_bounce": [round(x, 6) for x in per_bounce],
    }
