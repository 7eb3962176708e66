"""The denoised transfer pass (issue 25, ``--denoise``, off by default): half
the rays, then the transfer filtered across the surface (core/denoise.py), where
a gate predicts that this is at least as good as every ray.

``transfer_pass`` takes the place of ``shadowed.transfer_pass`` in the job's
object passes and calls it.  Where it applies (``applies``: SHADOWED, early stop
and denoise on, no noise target, no chunked share or merge) it first tries the
gate on a patch of the object (``patch_gate``); if the filter loses there, the
object is baked with every ray as without the setting.  Else the plain transfer
pass runs with ``cast_rays`` rays per element (``--rays`` / ``FRACTION``, at
least ``MIN_RAYS``; ``--rays`` stays the cap) and no early stop, the noise model
is calibrated on replicates of the bake's own rays (``replicates``), the object's
transfer is filtered over its element graph (its own triangles) and the gate is
judged on the whole object; if it fails there, every ray is cast after all.
Elsewhere it is the plain pass, unchanged: ``--all-rays`` (or no ``--denoise``)
is the exact old bake.

The report's error estimate is carried through the filter (``adjust_estimate``):
the replicates measure the noise of the rays actually cast; simulated noise of
each element's own size pushed through the filter's very passes gives the share
of it that remains, and the change the filter made, less the noise it removed,
measures the bias it added, which joins the truncation (systematic error).
"""
import dataclasses
import time

import numpy as np

from ..core import denoise as core_denoise
from ..core import relight as core_relight
from ..core import sampling, transfer
from ..blender import targets as mesh_targets
from . import fingerprint as bake_fingerprint
from . import shadowed

#: A denoised bake casts this fraction of ``--rays``.
FRACTION = 2
#: ... and never fewer rays than this per element.
MIN_RAYS = 16
#: Draws of simulated noise for the estimate's noise ratio.
SIMULATED_DRAWS = 4
#: Elements (whose rays disagreed) of the noise calibration's replicates.
PILOT_VERTICES = 64
#: Seeds of those replicates, apart from the bake's, the estimate's and the early stop's.
PILOT_SALT = 0xDE_5EED
#: Centres of the patch the gate is first tried on (each with its one-ring), and
#: the ratio it must pass there: a screen for objects the filter clearly loses on
#: (the object's own gate, on every element, then asks core.denoise.GATE_LIMIT).
PATCH_CENTRES = 48
PATCH_LIMIT = 1.0


def applies(job):
    """Whether this job's transfer pass denoises (vertex bakes only: a lightmap's texels
    have no element graph here yet)."""
    s = job.settings
    return (bool(getattr(s, "denoise", False)) and bool(s.early_stop) and s.mode == 'SHADOWED'
            and float(s.noise_target) == 0.0 and job.share is None and job.parts is None
            and int(s.rays) >= 2 * MIN_RAYS and s.target == 'VERTEX')


def cast_rays(settings):
    """Rays per element a denoised bake casts (``--rays`` is the cap)."""
    return min(int(settings.rays), max(MIN_RAYS, int(settings.rays) // FRACTION))


def transfer_pass(job, obj, target, res, span):
    """The object's transfer, denoised where ``applies`` (module docstring); a
    generator as shadowed.transfer_pass, returning the ObjectResult."""
    if not applies(job):
        return (yield from shadowed.transfer_pass(job, obj, target, res, span))
    full = job.settings
    rays = cast_rays(full)
    job.settings = dataclasses.replace(full, rays=rays, early_stop=False)
    job.denoise_rays = rays                     # the fingerprint's (bake/fingerprint.py)
    try:
        t0 = time.perf_counter()
        unchanged = bake_fingerprint.may_skip(job) and bake_fingerprint.matches(
            obj, bake_fingerprint.bake_fingerprint(job, target))
        first = None if unchanged else patch_gate(job, target, rays, int(full.rays), int(full.order))
        if first is not None and not first[0]:
            job.settings, job.denoise_rays = full, None
            res = yield from shadowed.transfer_pass(job, obj, target, res, span)
            res.report["denoise"] = {"used": False, "patch": first[1], "pilot_rays": int(first[2]),
                                     "rays_cap": int(full.rays), "seconds": round(first[3], 6),
                                     "reason": "a patch of the object predicts the filter to leave more "
                                               "error than every ray"}
            return res
        res = yield from shadowed.transfer_pass(job, obj, target, res, span)
        if res.skipped:
            return res
        t0 = time.perf_counter() - (first[3] if first else 0.0)
        reps, pilot_rays = replicates(job, target, res.transfer, rays, int(full.order))
        calibration = core_denoise.measured_calibration(reps, rays, int(full.order))
        filtered, filt, variance = filter_transfer(target, res.transfer, rays, int(full.order), calibration)
        variance_full = core_denoise.transfer_variance(core_denoise.visible_fraction(res.transfer),
                                                       int(full.rays), int(full.order))
        kept = first[1].get("kept_measured") if first else None
        ok, gate = core_denoise.gate(
            res.transfer, filtered, filt, variance, variance_full, int(full.order), seed=full.seed,
            band_calibration=core_denoise.measured_calibration(reps, rays, int(full.order), by_band=True),
            kept_floor=kept)
    finally:
        job.settings, job.denoise_rays = full, None
    summary = dict(filt.summary(), rays_cast_per_element=rays, rays_cap=int(full.rays),
                   pilot_rays=int(pilot_rays) + (int(first[2]) if first else 0), gate=gate,
                   patch=first[1] if first else None, seconds=round(time.perf_counter() - t0, 6))
    job.add_seconds("denoise", t0, obj)
    if not ok:
        # Predicted worse than the full budget under some test world (a coarse mesh
        # whose neighbours truly differ): the plain bake of every ray, as without.
        discarded = int(res.report.get("rays_cast", 0)) + int(pilot_rays)
        res = yield from shadowed.transfer_pass(job, obj, target, None, span)
        res.report["denoise"] = dict(summary, used=False, rays_discarded=discarded,
                                     reason="the filter is predicted to leave more error than every ray")
        return res
    albedo, _ = mesh_targets.element_albedo(obj, target)
    irradiance, clamped = core_relight.clamp_negative(
        core_relight.relight(filtered, job.lighting, 1.0).astype(np.float64))
    relit = irradiance * albedo
    est, detail = adjust_estimate(res.report["error_estimate"], res.report["error_estimate_detail"],
                                  res.relit, relit, variance * filt.calibration, filt, albedo, target,
                                  job.lighting, full.seed, kept_floor=kept)
    res.report.update(error_estimate=est, error_estimate_detail=detail, clamped_values=int(clamped),
                      rays=int(full.rays))
    res.report["denoise"] = dict(summary, used=True)
    res.transfer, res.relit, res.irradiance = filtered, relit, irradiance
    return res


def patch_gate(job, target, rays, full_rays, order):
    """The gate tried first on a patch, before the object's rays: ``PATCH_CENTRES``
    elements evenly spaced by index with their one-rings, cast three times with the
    bake's estimator (its own seed and two others), filtered as the object would be,
    and judged on the centres (core.denoise.gate).  (ok, detail, rays cast,
    seconds), or None where no centre's rays disagreed (then the object's own gate
    decides)."""
    t0 = time.perf_counter()
    unit, valid = sampling.normalize_normals(target.normals)
    pressed = np.asarray(target.pressed, dtype=bool)
    cand = np.flatnonzero(valid & ~pressed)
    if not cand.size:
        return None
    centres = np.unique(cand[np.linspace(0, cand.size - 1, min(PATCH_CENTRES, cand.size)).round()
                             .astype(np.int64)])
    edges = core_denoise.element_edges(target.own_triangles(), target.vertex_count)
    member = np.zeros(target.vertex_count, dtype=bool)
    member[centres] = True
    is_c = member.copy()
    member[edges[is_c[edges[:, 0]], 1]] = True
    member[edges[is_c[edges[:, 1]], 0]] = True
    patch = np.flatnonzero(member)
    local = np.full(target.vertex_count, -1, dtype=np.int64)
    local[patch] = np.arange(patch.size)
    inside = member[edges[:, 0]] & member[edges[:, 1]]
    estimator = shadowed.bake_estimator(job, target, 0.0)
    seeds = [int(job.settings.seed)] + [int(sampling.vertex_seeds(int(job.settings.seed) ^ PILOT_SALT,
                                                                  np.array([r]))[0]) for r in range(2)]
    reps, cast = [], 0
    for seed in seeds:
        t, _, c = estimator(patch, order, seed)
        reps.append(np.asarray(t, dtype=np.float64))
        cast += int(c)
    reps = np.stack(reps)
    variance = core_denoise.transfer_variance(core_denoise.visible_fraction(reps[0]), rays, order)
    variance[~valid[patch]] = 0.0
    rows = local[centres]
    noisy = variance > 0
    if not noisy[rows].any():
        return None
    cal = core_denoise.measured_calibration(reps[:, noisy], rays, order)
    tu = transfer.unshadowed_transfer(target.normals[patch], order)
    filtered, filt = core_denoise.denoise(reps[0], tu, variance, local[edges[inside]], target.positions[patch],
                                          unit[patch], keep=pressed[patch] | ~valid[patch], calibration=cal)
    full_var = core_denoise.transfer_variance(core_denoise.visible_fraction(reps[0]), int(full_rays), order)
    kept = core_denoise.kept_share(filt, reps, tu, rows)
    ok, detail = core_denoise.gate(reps[0], filtered, filt, variance, full_var, order, seed=seeds[0],
                                   band_calibration=core_denoise.measured_calibration(reps[:, noisy], rays, order,
                                                                                      by_band=True),
                                   rows=rows, kept_floor=kept, limit=PATCH_LIMIT)
    detail.update(centres=int(centres.size), elements=int(patch.size),
                  kept_measured=None if kept is None else round(kept, 6))
    return ok, detail, cast, time.perf_counter() - t0


def replicates(job, target, coeffs, rays, order):
    """(replicates (3, S, order^2) or None, rays cast) for the noise calibration: the
    bake's own estimator (shadowed.bake_estimator, the rays the bake casts) run
    twice more, with other seeds, on up to ``PILOT_VERTICES`` elements whose rays
    disagreed (evenly spaced), beside the bake's own result there."""
    variance = core_denoise.transfer_variance(core_denoise.visible_fraction(coeffs), rays, order)
    noisy = np.flatnonzero(variance > 0)
    if not noisy.size:
        return None, 0
    ids = np.unique(noisy[np.linspace(0, noisy.size - 1, min(PILOT_VERTICES, noisy.size)).round().astype(np.int64)])
    estimator = shadowed.bake_estimator(job, target, 0.0)
    reps, cast = [np.asarray(coeffs, dtype=np.float64)[ids]], 0
    for r in range(2):
        t, _, c = estimator(ids, order, int(sampling.vertex_seeds(int(job.settings.seed) ^ PILOT_SALT,
                                                                   np.array([r]))[0]))
        reps.append(np.asarray(t, dtype=np.float64))
        cast += int(c)
    return np.stack(reps), cast


def filter_transfer(target, coeffs, rays, order, calibration=None):
    """(filtered transfer, core.denoise.Filter, each element's transfer variance
    before the filter, the model's) of a target's shadowed transfer cast with
    ``rays`` rays."""
    unit, valid = sampling.normalize_normals(target.normals)
    tu = transfer.unshadowed_transfer(target.normals, order)
    variance = core_denoise.transfer_variance(core_denoise.visible_fraction(coeffs), rays, order)
    variance[~valid] = 0.0
    edges = core_denoise.element_edges(target.own_triangles(), target.vertex_count)
    filtered, filt = core_denoise.denoise(coeffs, tu, variance, edges, target.positions, unit,
                                          keep=np.asarray(target.pressed, dtype=bool) | ~valid,
                                          calibration=calibration)
    return filtered, filt, variance


def adjust_estimate(estimate, detail, relit_before, relit_after, variance, filt, albedo, target,
                    lighting, seed, kept_floor=None):
    """The error estimate of the unfiltered transfer carried through the filter:
    (estimate, detail).  Noise: times the share of simulated noise (each element's
    own size, ``variance`` relit under ``lighting`` with its albedo) the filter
    keeps.  Bias: the mean square change the filter made, less the part of it the
    removed noise explains, joins the truncation."""
    level = float(detail.get("level") or 0.0)
    if not level > 0.0:
        return estimate, detail
    valid = sampling.normalize_normals(target.normals)[1]
    lig = np.asarray(lighting, dtype=np.float64)
    size = np.sqrt(variance * float((lig * lig).sum(axis=0).mean()) / (4.0 * np.pi)) / np.pi
    size = size * np.sqrt((np.asarray(albedo, dtype=np.float64) ** 2).mean(axis=-1))
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xDE9015E])
    eps = rng.standard_normal((len(size), SIMULATED_DRAWS)) * size[:, None]
    after = core_denoise.apply(filt, eps)
    e2 = float((eps[valid] ** 2).sum())
    kept = float((after[valid] ** 2).sum()) / e2 if e2 > 0 else 1.0
    if kept_floor is not None:          # the patch's replicates (patch_gate): the larger
        kept = max(kept, float(kept_floor))
    removed = float(((after - eps)[valid] ** 2).sum()) / e2 if e2 > 0 else 0.0
    noise_ms = (float(estimate["noise"]) * level) ** 2
    trunc_ms = (float(estimate["truncation"]) * level) ** 2
    change = np.asarray(relit_after, dtype=np.float64) - np.asarray(relit_before, dtype=np.float64)
    change_ms = float(np.mean(change[valid] ** 2)) if valid.any() else 0.0
    bias_ms = max(change_ms - removed * noise_ms, 0.0)
    noise_f = np.sqrt(kept * noise_ms) / level
    trunc_f = np.sqrt(trunc_ms + bias_ms) / level
    out = {"noise": float(noise_f), "truncation": float(trunc_f), "total": float(np.hypot(noise_f, trunc_f))}
    detail = dict(detail, denoise={"noise_before": float(estimate["noise"]), "noise_kept": round(kept, 6),
                                   "bias": float(np.sqrt(bias_ms) / level),
                                   "truncation_before": float(estimate["truncation"])})
    return out, detail
