"""The transfer pass: each object's SH transfer, unshadowed (analytic), shadowed
(the adaptive ray loop: the exact open-hemisphere test, the occluder bound, ray
culling, adaptive rounds; core.adaptive) or merged from the parts of a chunked
bake, and its error estimate (estimate.py).  Returns the object's ObjectResult;
a share of a chunked bake keeps its per-vertex arrays for its part file instead
of relighting."""
import time

import numpy as np

from ..core import adaptive, sampling, stopping, transfer
from ..core import relight as core_relight
from ..blender import targets as mesh_targets
from . import early_stop
from . import estimate as error_estimate
from . import fingerprint as bake_fingerprint
from . import parts as bake_parts
from . import shared_chunks
from .lighting import estimate_lighting
from .results import ObjectResult, ShareArrays
from .settings import AUTO, RAY_MODES
from .threads import cast_threads, engine_threads

#: Rays per step of the shadowed loop, at most (about 0.1-0.2 s of casting).
STEP_RAYS = 65536


def adaptive_chunk(job, target, ids, order, seed, tol):
    """The shadowed transfer of vertices ``ids`` of ``target``: the exact
    open-hemisphere test, the occluder bound and ray culling against object
    boxes (leave-out), then adaptive rounds (core.adaptive).  Returns
    (AdaptiveResult, seconds of bound tests)."""
    s = job.settings
    cells = job.occluder_cells() if s.leave_out else None
    mask = bound = None
    t_bound = 0.0
    if cells is not None:
        tb = time.perf_counter()
        pos, nrm, lift = target.positions[ids], target.normals[ids], target.offsets[ids]
        mask = cells.open_hemisphere(pos, nrm, lift)
        bound = np.ones(len(ids))
        rest = np.flatnonzero(~mask)
        if len(rest) and s.noise_target > 0:
            bound[rest] = cells.occluded_fraction_bound(pos[rest], nrm[rest], lift[rest],
                                                        cap=1.0 / max(int(s.first_rays), 1))
        t_bound = time.perf_counter() - tb
    occluded_for = lambda rows: target.occlusion(ids[rows], cull=s.leave_out)     # noqa: E731
    tau = stop_threshold(job, target)
    first = stopping.first_round(s.rays, s.first_rays)
    if tau is not None and len(stopping.useful_rounds(s.rays, first, tau)) > 1:
        # Only the rays the error needs (core.stopping); with one useful round, the
        # plain loop below casts the very same rays.
        res = stopping.nested_transfer(target.normals[ids], order, s.rays, occluded_for, ids, seed, tau,
                                       job.lighting, first=first, open_mask=mask, ray_batch=s.ray_batch)
        return res, t_bound
    res = adaptive.adaptive_transfer(
        target.normals[ids], order, s.rays, occluded_for, ids, seed,
        job.lighting, tol, first=s.first_rays, open_mask=mask, occluded_bound=bound,
        ray_batch=s.ray_batch)
    return res, t_bound


def stop_threshold(job, target):
    """The early-stop threshold of ``target`` (bake/early_stop.py), once per
    object, or None when this bake casts every ray."""
    if not early_stop.applies(job.settings):
        return None
    found = job.stops.get(target.object_name)
    if found is None:
        cells = job.occluder_cells() if job.settings.leave_out else None
        members = job.batches.members(target.object_name) if job.batches is not None else [target]
        found = early_stop.threshold(members, job.settings, cells)
        for k, t in enumerate(members):         # a batch's pilot: its rays counted on the first
            job.stops[t.object_name] = found if k == 0 else (found[0], dict(found[1], pilot_rays=0))
        found = job.stops[target.object_name]
    return found[0]


def estimate_vertices(job, target):
    """The error estimate's vertices of ``target``: its share of its batch's
    (bake/batches.py; an object alone: estimate.ESTIMATE_VERTICES, as ever)."""
    if job.batches is None:
        return error_estimate.ESTIMATE_VERTICES
    return job.batches.estimate_vertices(
        target.object_name,
        lambda n: int(np.count_nonzero(sampling.normalize_normals(job.batches.by_name[n].normals)[1])),
        error_estimate.ESTIMATE_VERTICES)


def chunk_threads(job, target):
    """How many threads bake ``target``'s chunks (``cast_threads``), its early-stop
    threshold found first."""
    threads = cast_threads(job, target)
    stop_threshold(job, target)
    return threads


def bake_estimator(job, target, tol):
    """The bake's own shadowed estimator, as ``estimate.estimate_error`` wants it: the
    same call as the bake's ray loop (adaptive_chunk: bound tests, leave-out,
    adaptive rounds), at any order and seed; the standard error it returns is the
    bake's (noise and what agreeing rays may have missed, in quadrature)."""
    def estimator(ids, order, seed):
        res, _ = adaptive_chunk(job, target, ids, order, seed, tol)
        miss = getattr(res, "miss", None)
        noise = res.noise if miss is None else np.sqrt(res.noise * res.noise + miss * miss)
        return res.transfer, noise, res.rays_cast
    return estimator


def _prepared_ids(job, obj, target):
    """``obj``'s vertex ids of this job's share, what its chunks build first built."""
    chunk_threads(job, target)
    return share_ids(job, obj, target.vertex_count)


def share_ids(job, obj, nv):
    """The vertex ids of this job's share of ``obj`` (all of them without one)."""
    if job.share is None:
        return np.arange(nv)
    index = [o.name for o in job.objects].index(obj.name)
    offset = sum(-(-len(o.data.vertices) // bake_parts.SHARE_BLOCK) for o in job.objects[:index])
    return bake_parts.share_ids(nv, job.share[0], job.share[1], offset)


def leave_out_stats(per_vertex, open_, valid, s, tol):
    """What was left out, counted: rays, analytic vertices, early stops."""
    ray_mode = s.mode in RAY_MODES
    cast = int(per_vertex.sum())
    budget = int(len(per_vertex) * s.rays) if ray_mode else 0
    counts = np.bincount(per_vertex) if len(per_vertex) else np.zeros(1, dtype=np.int64)
    hist = {str(int(r)): int(c) for r, c in enumerate(counts) if c}
    traced = valid & ~open_
    return {
        "rays_cast": cast,
        "rays_skipped": max(budget - cast, 0),
        "leave_out": {
            "vertices_analytic": int((open_ & valid).sum()) if ray_mode else int(valid.sum()),
            "vertices_invalid": int((~valid).sum()),
            "vertices_traced": int(traced.sum()),
            "vertices_stopped_early": int((traced & (per_vertex < int(s.rays))).sum()) if ray_mode else 0,
            "rays_per_vertex": hist,
            "mean_rays_traced": float(per_vertex[traced].mean()) if traced.any() else 0.0,
            "noise_target": float(s.noise_target) if ray_mode else 0.0,
            "noise_tolerance_abs": float(tol),
            "first_rays": int(s.first_rays) if ray_mode else 0,
            "bound_test": bool(s.leave_out) if ray_mode else False,
        },
    }


def transfer_pass(job, obj, target, res, span):
    """The object's transfer (``res`` is None: this is the first pass); a generator
    of (fraction, text) in ``span`` (a progress.Range) that returns the object's
    ObjectResult."""
    s = job.settings
    normals = target.normals
    nv = target.vertex_count
    albedo, albedo_notes = mesh_targets.element_albedo(obj, target)
    fingerprint = bake_fingerprint.bake_fingerprint(job, target)
    skipped = bake_fingerprint.unchanged(job, obj, target, fingerprint, albedo, albedo_notes)
    if skipped is not None:
        return skipped
    t0 = time.perf_counter()
    n = s.order * s.order
    ids_all = share_ids(job, obj, nv)
    coeffs = np.zeros((nv, n))
    noise = np.zeros((nv, 3))
    miss = np.zeros((nv, 3))
    per_vertex = np.zeros(nv, dtype=np.int64)
    open_ = np.zeros(nv, dtype=bool)
    valid = np.zeros(nv, dtype=bool)
    tol = 0.0
    if s.mode in RAY_MODES:
        tol = float(s.noise_target) * adaptive.relit_level(normals, s.order, job.lighting)
    if job.parts is not None:
        bake_parts.merge_parts(job.parts, obj.name, fingerprint, s.order,
                               (coeffs, noise, miss, per_vertex, open_, valid))
    elif s.mode == 'UNSHADOWED':
        coeffs[ids_all] = transfer.unshadowed_transfer(normals[ids_all], s.order)
        valid[ids_all] = sampling.normalize_normals(normals[ids_all])[1]
    else:
        t_bound = 0.0
        culled0 = shared_chunks.culled_before(job, target)
        # At most about STEP_RAYS rays between two yields, so the modal bake keeps
        # the UI responsive at any ray count (results do not depend on the step).
        step = max(1, min(int(s.chunk), STEP_RAYS // max(1, int(s.rays))))
        starts = range(0, len(ids_all), step)
        # Chunks in threads where the engine lets go of the GIL (Embree); the
        # results are one thread's, in order (core.parallel); a small object's
        # together with its batch's next objects' (shared_chunks.py).
        chunks = shared_chunks.chunks(
            job, target, ids_all, step, tol,
            lambda t, ids, tol_t: adaptive_chunk(job, t, ids, s.order, s.seed, tol_t),
            chunk_threads(job, target), lambda o, t: _prepared_ids(job, o, t))
        for start, (r, tb) in zip(starts, chunks):
            ids = ids_all[start:start + step]
            t_bound += tb
            coeffs[ids], noise[ids], per_vertex[ids] = r.transfer, r.noise, r.rays
            miss[ids], open_[ids], valid[ids] = r.miss, r.open, r.valid
            yield span.at((start + len(ids)) / max(len(ids_all), 1)), f"baking '{obj.name}'"
        job.object_seconds.setdefault(obj.name, {})["bound_test"] = t_bound
        job.culled[obj.name] = target.culled_count - culled0
        touching = ids_all[target.pressed[ids_all]]     # a face lying on another: no light
        coeffs[touching], noise[touching], miss[touching] = 0.0, 0.0, 0.0
    job.add_seconds("rays", t0, obj)
    stats = leave_out_stats(per_vertex[ids_all], open_[ids_all], valid[ids_all], s, tol)
    if job.parts is not None:
        job.culled[obj.name] = sum(int(o.get("rays_culled", 0)) for h, _ in job.parts
                                   for o in h["objects"] if o["name"] == obj.name)
    stats["leave_out"]["rays_culled"] = int(job.culled.get(obj.name, 0))
    if obj.name in job.stops:
        stats["early_stop"] = job.stops[obj.name][1]
    # The estimate's Monte Carlo part: the noise and what agreeing rays may have
    # missed (core.adaptive.adaptive_transfer), per vertex.
    noise_std = np.sqrt(noise * noise + miss * miss) * albedo if s.mode in RAY_MODES else None
    if job.share is not None:
        arrays = ShareArrays(ids=ids_all, noise=noise[ids_all], miss=miss[ids_all], rays=per_vertex[ids_all],
                             open=open_[ids_all], valid=valid[ids_all])
        arrays.estimate_draw = _share_draw(job, obj, target, albedo, noise, noise_std, ids_all, tol)
        return ObjectResult(object=obj, transfer=coeffs[ids_all], relit=None, fingerprint=fingerprint,
                            share=arrays,
                            report={"name": obj.name, "vertices": nv, "order": s.order, "mode": s.mode,
                                    "share_vertices": int(len(ids_all)), **stats})

    # What the relight and the estimate below do not read, let go (issue 24: 58 bytes
    # a vertex of the object).
    noisy = noise.max(axis=1) > 0
    noise = miss = per_vertex = open_ = valid = None
    t0 = time.perf_counter()
    irradiance, clamped = core_relight.clamp_negative(
        core_relight.relight(coeffs, job.lighting, 1.0).astype(np.float64))
    relit = irradiance * albedo
    job.add_seconds("relight", t0, obj)
    t0 = time.perf_counter()
    estimate, estimate_detail = error_estimate.estimate_error(
        bake_estimator(job, target, tol) if s.mode in RAY_MODES else None, normals, albedo,
        relit, job.lighting, estimate_lighting(job, s.order), noise_std, seed=s.seed,
        noisy=noisy, vertices=estimate_vertices(job, target),
        draws=None if job.parts is None else bake_parts.estimate_draws(job.parts, obj.name),
        workers=engine_threads(job) if s.mode in RAY_MODES and job.parts is None else 1)
    if s.mode == 'INTERREFLECTED':
        estimate_detail["covers"] = "direct light only (before the bounces)"
    job.add_seconds("error_estimate", t0, obj)
    report = {
        "name": obj.name, "vertices": nv, "order": s.order, "mode": s.mode,
        "rays": s.rays if s.mode in RAY_MODES else 0,
        "ray_engine": job.ray_engine if s.mode in RAY_MODES else None,
        "clamped_values": int(clamped), "albedo": albedo_notes,
        "error_estimate": estimate, "error_estimate_detail": estimate_detail, **stats,
    }
    if job.order_requested == AUTO:
        report["order_requested"] = AUTO
        report["order_choice"] = job.order_choice
    if job.parts is not None:
        report["merged_parts"] = len(job.parts)
    return ObjectResult(object=obj, transfer=coeffs, relit=relit, fingerprint=fingerprint, report=report,
                        irradiance=irradiance)


def _share_draw(job, obj, target, albedo, noise, noise_std, ids_all, tol):
    """A share draws its own stratum of the error estimate, in parallel with the
    other shares (estimate.draw_replicates); the merge joins the draws.  None for
    an unshadowed bake."""
    s = job.settings
    if s.mode not in RAY_MODES:
        return None
    t0 = time.perf_counter()
    lighting_full = estimate_lighting(job, s.order)
    all_valid = sampling.normalize_normals(target.normals)[1]
    rng = np.random.default_rng([int(s.seed) & 0xFFFFFFFF, 0x5EED, *job.share[0], job.share[1]])
    draw = error_estimate.draw_replicates(
        bake_estimator(job, target, tol), target.normals, albedo, noise_std,
        noise.max(axis=1) > 0, s.seed, rng, ids_all[all_valid[ids_all]],
        error_estimate.share_count(all_valid, ids_all, estimate_vertices(job, target)), int(round(np.sqrt(len(lighting_full)))),
        workers=engine_threads(job))
    job.add_seconds("error_estimate", t0, obj)
    return draw
