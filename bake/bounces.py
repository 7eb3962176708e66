"""The bounce pass (mode INTERREFLECTED): Sloan's interreflected transfer over the
objects baked together, from one gather of hit-recording rays and one sparse
product per bounce (core.interreflection)."""
import time

import numpy as np

from ..core import interreflection
from ..core import relight as core_relight
from ..core import sampling
from ..blender import geometry, materials

GATHER_RAY_BATCH = 256
GATHER_CHUNK = 64           # vertices per step of the gather (a step stays well under 0.1 s)


def gather_hits(target, receivers, ids, dirs, tri, loc, objs, offsets, albedos):
    """The hits of one batch of gather rays that can send light back: on a baked
    object, on the front of a face, not on the receiver's own faces.
    Returns (receivers (M,), corners (M, 3) global, barycentrics (M, 3), albedo (M, 3))."""
    k, r = np.nonzero(tri != geometry.SENTINEL)
    tri_h, loc_h, d_h = tri[k, r], loc[k, r], dirs[k, r]
    out = ([], [], [], [])
    for (_, other), off, alb in zip(objs, offsets[:-1], albedos):
        a, b = other.triangle_range
        m = (tri_h >= a) & (tri_h < b)
        if not m.any():
            continue
        corners, bary, nrm = other.surface_points(tri_h[m], loc_h[m])
        keep = (d_h[m] * nrm).sum(axis=1) < 0.0                    # front faces only
        if other is target:
            keep &= ~(corners == ids[k[m], None]).any(axis=1)     # never the own faces
        corners, bary = corners[keep], bary[keep]
        out[0].append(receivers[k[m]][keep])
        out[1].append(corners + off)
        out[2].append(bary)
        out[3].append(np.einsum("mj,mjc->mc", bary, alb[corners]))
    if not out[0]:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    return tuple(np.concatenate(x) for x in out)


def bounce_pass(job, targets):
    """Sloan's interreflected transfer over the objects of this bake.

    After the per-object (shadowed) transfer: one gather pass of ``rays``
    hit-recording rays per vertex (geometry.BakeTarget.hits; the same
    per-vertex seeds and directions as the shadowed rays), built once into a
    sparse gather, then one sparse product per bounce
    (core.interreflection).  Light bounces only off the objects baked
    together: a ray that hits any other object, or the back of a face, brings
    no light back (black).  Updates each object's result in place: the
    per-channel transfer (``channels`` 1 or 3 in the metadata), the relit
    colours and an "interreflection" entry in its report.
    """
    s = job.settings
    if s.mode != 'INTERREFLECTED':
        return
    objs = list(zip(job.objects, targets))
    offsets = np.cumsum([0] + [t.vertex_count for _, t in objs])
    nv_all = int(offsets[-1]) or 1
    albedos = [materials.vertex_albedo(obj, obj.data)[0] for obj, _ in objs]
    rays_per = np.zeros(int(offsets[-1]))
    parts = []
    gather_rays = gather_culled = 0
    t_start = time.perf_counter()
    for (obj, target), off in zip(objs, offsets[:-1]):
        culled0 = target.culled_count
        unit, valid = sampling.normalize_normals(target.normals)
        seeds = sampling.vertex_seeds(s.seed, np.arange(target.vertex_count))
        ids_all = np.flatnonzero(valid)
        for c0 in range(0, ids_all.size, GATHER_CHUNK):
            ids = ids_all[c0:c0 + GATHER_CHUNK]
            cast = target.hits(ids, cull=s.leave_out)
            for r0 in range(0, s.rays, GATHER_RAY_BATCH):
                r1 = min(s.rays, r0 + GATHER_RAY_BATCH)
                dirs = sampling.directions_batch("low_discrepancy", s.rays, r0, r1,
                                                 unit[ids], seeds[ids])
                tri, loc = cast(dirs)
                parts.append(gather_hits(target, off + ids, ids, dirs, tri, loc,
                                          objs, offsets, albedos))
            rays_per[off + ids] = s.rays
            gather_rays += ids.size * s.rays
            yield (off + ids[-1] + 1) / nv_all, f"bounce light: gathering on '{obj.name}'"
        gather_culled += target.culled_count - culled0
    rec, cor, bar, alb = (np.concatenate([p[i] for p in parts]) if parts else
                          np.zeros((0,) + shape) for i, shape in
                          enumerate(((), (3,), (3,), (3,))))
    g = interreflection.build_gather(rec, cor.astype(np.int64), bar, alb, rays_per,
                                     int(offsets[-1]))
    job.add_seconds("bounce_gather", t_start)
    t0_all = np.concatenate([job.results[obj.name].transfer for obj, _ in objs])
    total = np.repeat(t0_all[:, :, None], 3, axis=2)
    per_bounce = []
    prev = t0_all
    for b in range(int(s.bounces)):
        t1 = time.perf_counter()
        steps = interreflection.iter_gather(g, prev)
        while True:
            try:
                fraction = next(steps)
            except StopIteration as done:
                prev = done.value
                break
            spent = time.perf_counter() - t1
            yield fraction, f"bounce light: bounce {b + 1} of {s.bounces}"
            t1 = time.perf_counter() - spent          # the time outside this generator is not ours
        total += prev
        per_bounce.append(time.perf_counter() - t1)
    job.seconds["bounces"] = job.seconds.get("bounces", 0.0) + sum(per_bounce)
    for (obj, target), off, albedo in zip(objs, offsets[:-1], albedos):
        res = job.results[obj.name]
        t1 = time.perf_counter()
        packed, channels = interreflection.pack_channels(total[off:off + target.vertex_count])
        relit = interreflection.relight(packed, job.lighting, albedo, channels).astype(np.float64)
        relit, clamped = core_relight.clamp_negative(relit)
        job.add_seconds("relight", t1, obj)
        res.transfer, res.relit = packed, relit
        res.meta.update(channels=int(channels), bounces=int(s.bounces))
        rep = res.report
        rep["clamped_values"] = int(clamped)
        if not rep.get("rays"):
            rep["rays"] = int(s.rays)
            rep["rays_skipped"] = int(max(target.vertex_count * s.rays - rep.get("rays_cast", 0), 0))
        rep["interreflection"] = {
            "bounces": int(s.bounces), "channels": int(channels),
            "gather_rays": int(gather_rays), "gather_rays_culled": int(gather_culled),
            "gather_hits": int(g.rays), "gather_entries": g.nnz,
            "seconds_gather": round(job.seconds["bounce_gather"], 6),
            "seconds_per_bounce": [round(x, 6) for x in per_bounce],
        }
