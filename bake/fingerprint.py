"""Fingerprints and skip-unchanged: what a bake of an object depends on, hashed
(stored in the mesh metadata as ``bake_fingerprint``), and the stored bake,
relit only, when a bake now would reproduce it."""
import hashlib
import json
import time

import numpy as np

from ..core import relight as core_relight
from ..blender import storage
from . import relight_job
from .results import ObjectResult
from .settings import AUTO, RAY_MODES

#: Changes whenever a code change makes old bakes differ (part of the bake fingerprint).
BAKE_ALGORITHM = "prt-bake-2"


def scene_digest(geometry):
    """A hash of every occluder of the scene (its points and triangles)."""
    h = hashlib.sha1()
    for a in (geometry.points, geometry.triangles):
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def bake_fingerprint(job, target):
    """What a bake of ``target`` depends on: its vertices and normals (mesh,
    modifiers, placement), every occluder of the scene, the settings and, where
    the result depends on the lighting (adaptive rays, Auto order), the world's
    coefficients.  Stored in the mesh metadata; an equal fingerprint means a
    bake now would reproduce the stored transfer."""
    s = job.settings
    keys = {"algorithm": BAKE_ALGORITHM, "mode": s.mode, "order": job.order_requested,
            "order_used": s.order, "rays": int(s.rays) if s.mode in RAY_MODES else 0,
            "seed": int(s.seed), "dering": s.dering}
    lighting_matters = job.order_requested == AUTO
    if s.mode in RAY_MODES:
        keys.update(noise_target=float(s.noise_target), first_rays=int(s.first_rays),
                    leave_out=bool(s.leave_out), ray_batch=int(s.ray_batch),
                    ray_engine=job.ray_engine, early_stop=bool(s.early_stop))
        lighting_matters |= s.noise_target > 0
        rays = getattr(job, "denoise_rays", None)     # inside bake/denoised.py's pass
        if rays is None:
            from . import denoised          # (it imports shadowed.py, which imports this module)
            rays = denoised.cast_rays(s) if denoised.applies(job) else None
        if rays:                            # a denoised bake: these rays, then the filter
            keys.update(rays=int(rays), early_stop=False, denoise=["core-denoise-1", int(rays)])
    if job.order_requested == AUTO:
        keys["tolerance"] = float(s.tolerance)
    if s.mode == 'INTERREFLECTED':
        keys["bounces"] = int(s.bounces)
    if s.sun_mode != 'OFF':
        keys["suns"], keys["sun_rays"] = str(s.sun_mode), int(s.sun_rays)
    h = hashlib.sha1(json.dumps(keys, sort_keys=True).encode())
    for a in (target.positions, target.normals):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    if s.mode in RAY_MODES:
        if job.scene_hash is None:
            job.scene_hash = scene_digest(job.geometry)
        h.update(job.scene_hash.encode())
    if lighting_matters:
        for a in (job.lighting, job.lighting_high):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def may_skip(job):
    """Whether this job may skip unchanged objects at all."""
    s = job.settings
    return (s.skip_unchanged and job.share is None and job.parts is None
            and s.mode != 'INTERREFLECTED')


def matches(obj, fingerprint):
    """True when ``obj``'s stored bake has this fingerprint."""
    try:
        return storage.is_baked(obj.data) and \
            (storage.read_meta(obj.data) or {}).get("bake_fingerprint") == fingerprint
    except storage.StorageError:
        return False


def unchanged(job, obj, target, fingerprint, albedo, albedo_notes):
    """The stored bake, relit now, when its fingerprint matches (else None)."""
    s = job.settings
    if not may_skip(job) or not matches(obj, fingerprint):
        return None
    try:
        stored, meta = storage.read_transfer(obj.data)
    except storage.StorageError:
        return None
    if stored.shape[0] != target.layout.items:
        return None
    stored = target.layout.to_elements(stored)      # per stored item -> per bake element
    t0 = time.perf_counter()
    irradiance, clamped = core_relight.clamp_negative(
        relight_job.relight_stored(stored, meta, job.lighting, 1.0).astype(np.float64))
    relit = irradiance * albedo
    job.add_seconds("relight", t0, obj)
    nv = target.vertex_count
    last = dict(meta.get("last_bake") or {})
    last.pop("seconds", None)
    report = dict(last, name=obj.name, vertices=nv, order=int(meta.get("order", s.order)),
                  mode=s.mode, rays_cast=0,
                  rays_skipped=int(nv * s.rays) if s.mode in RAY_MODES else 0,
                  clamped_values=int(clamped), albedo=albedo_notes, skipped=True,
                  skip_reason="mesh, placement, occluders and settings are unchanged since "
                              "the stored bake (same fingerprint): relit only")
    report["leave_out"] = dict(report.get("leave_out") or {}, vertices_skipped=nv)
    return ObjectResult(object=obj, transfer=stored, relit=relit, fingerprint=fingerprint,
                        report=report, skipped=True, irradiance=irradiance)
