"""Sun-aware bakes and relights (core.sun): shadow rays toward each sun and the
suns' share of the relit colour.

A sun-aware bake projects the residual map (the suns taken out, see
world.world_lighting(..., suns=...)) to SH as usual and, per vertex and sun,
stores the visible fraction V_s of the sun's disc (``rays`` jittered rays,
core.sun.disc_directions, through geometry.BakeTarget.occlusion; one ray is
the centre only).  The relit colour is

    albedo * (T . L_residual + sum_s P_s max(N . s, 0) V_s) / pi

with N the baked world vertex normal (stored in ``.prt_sun_normal``, see
storage).  Rays are cast only where the sun is above the vertex's horizon
(N . s > 0); elsewhere V is 0 and nothing is cast.  An UNSHADOWED bake gets
V = 1 (no rays): the sun's clamped cosine is then exact instead of band-limited.

Relight policy: a new Strength or a new residual (the same suns, other sky)
relights from the stored V at once.  When a sun's world direction or radius
differs from the stored one (a turned Mapping, another map), the sun rays are
cast again from the current scene, ``rays`` per vertex and sun as baked (cheap
next to a bake: 8 rays against the bake's hundreds), and the new V is stored.
"""
import math
import time

import numpy as np

from ..core import relight as core_relight
from ..core import parallel, sampling, transfer
from ..core import sun as core_sun
from ..core.error import truncation_order
from ..blender import storage
from ..blender import targets as mesh_targets
from . import threads as ray_threads
from .settings import SUN_RAYS

#: Salt that separates the sun rays' per-vertex seeds from the transfer's.
SUN_SEED_SALT = 0x5A17_5EED
#: Vertices per occlusion call.
CHUNK = 1024
#: A sun counts as moved (its visibility is re-cast) beyond this angle (rad).
DIRECTION_TOLERANCE = 1e-6
RADIUS_TOLERANCE = 1e-6


def world_suns(info):
    """The world-space suns (core.sun.Sun) listed in a world_lighting info."""
    return [core_sun.Sun.from_dict(d) for d in (info or {}).get("suns", [])]


def seeds_for(seed, sun_index, vertex_ids):
    return sampling.vertex_seeds((int(seed) ^ SUN_SEED_SALT) + 7919 * int(sun_index), vertex_ids)


def cast_visibility(target, suns, rays, seed=0, chunk=CHUNK, workers=1):
    """Generator of progress fractions in [0, 1]; returns (V (nv, S) float64,
    rays cast).  V is the visible fraction of each sun's disc per vertex, 0
    where the sun is below the vertex's horizon (or the vertex has no normal).
    Chunks run in ``workers`` threads (core.parallel: the same values as one
    thread's; what the casts share must be built before: threads.cast_threads)."""
    nv = target.vertex_count
    normals = np.asarray(target.normals, dtype=np.float64)
    vis = np.zeros((nv, len(suns)))
    cast = 0
    steps = max(1, len(suns) * ((nv + chunk - 1) // chunk))
    step = 0
    for j, sun in enumerate(suns):
        d = np.asarray(sun.direction, dtype=np.float64)
        up = (normals @ d) > 0.0
        seeds = seeds_for(seed, j, np.arange(nv))

        def one(start):
            ids = np.arange(start, min(nv, start + chunk))
            up_c = up[ids]
            if not up_c.any():
                return ids, None
            dirs = core_sun.disc_directions(d, sun.radius, rays, seeds[ids])
            dirs[~up_c] = np.nan               # not cast (geometry skips non-finite rows)
            blocked = np.asarray(target.occlusion(ids)(dirs), dtype=bool)
            return ids, (np.where(up_c, 1.0 - blocked.mean(axis=1), 0.0), int(up_c.sum()) * int(rays))
        for ids, got in parallel.ordered_map(one, range(0, nv, chunk), workers):
            if got is not None:
                vis[ids, j] = got[0]
                cast += got[1]
            step += 1
            yield step / steps
    return vis, cast


def unshadowed_visibility(target, suns):
    """V for an UNSHADOWED bake: 1 wherever the sun is above the horizon."""
    normals = np.asarray(target.normals, dtype=np.float64)
    d = np.array([s.direction for s in suns], dtype=np.float64).reshape(-1, 3)
    return (normals @ d.T > 0.0).astype(np.float64)


def sun_part(normals, suns, vis, albedo=1.0):
    """albedo * sum_s P_s max(N.s, 0) V_s / pi: (V, 3) float64."""
    return core_sun.sun_term(normals, [s.direction for s in suns], [s.power for s in suns],
                             vis, albedo)


def sun_noise(normals, suns, vis, rays, albedo=1.0):
    """Standard error (V, 3) of the sun part from the binomial error of each V."""
    std = core_sun.visibility_std(vis, rays)
    out = np.zeros((np.asarray(normals).shape[0], 3))
    for j, sun in enumerate(suns):
        part = core_sun.sun_term(normals, [sun.direction], [sun.power], std[:, j:j + 1], albedo)
        out += part * part
    return np.sqrt(out)


def describe(suns):
    """The report's view of the suns: direction, share, radius, power."""
    return [{"direction": [round(float(x), 6) for x in s.direction], "share": float(s.share),
             "radius_degrees": float(math.degrees(s.radius)), "power": [float(x) for x in s.power],
             "texels": int(s.texels)} for s in suns]


def stored_suns(meta):
    """(mode, rays, [Sun]) of a stored bake, or None when it was baked without suns."""
    info = (meta or {}).get("sun")
    if not info or info.get("mode", "OFF") == "OFF":
        return None
    return info["mode"], int(info.get("rays", SUN_RAYS)), [core_sun.Sun.from_dict(d) for d in info.get("suns", [])]


def same_suns(a, b):
    """True when two sun lists have the same directions and radii (to tolerance)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        dx, dy = np.asarray(x.direction), np.asarray(y.direction)
        angle = 2.0 * math.asin(min(1.0, float(np.linalg.norm(dx - dy)) / 2.0))
        if angle > DIRECTION_TOLERANCE or abs(x.radius - y.radius) > RADIUS_TOLERANCE:
            return False
    return True


def meta_entry(mode, rays, suns, bake_mode):
    return {"mode": mode, "rays": int(rays) if bake_mode != 'UNSHADOWED' else 0,
            "suns": [s.as_dict() for s in suns]}


def rescale_estimate(estimate, old_level, new_level, extra_noise):
    """An error estimate relative to the SH part's level, made relative to the
    sun-aware relit level, with the suns' visibility noise (absolute RMS) added
    in quadrature to the noise."""
    if not isinstance(estimate, dict):
        return estimate
    old = old_level if old_level > 0 else 1.0
    new = new_level if new_level > 0 else 1.0
    out = dict(estimate)
    for key in ("noise", "truncation"):
        if isinstance(out.get(key), (int, float)):
            out[key] = float(out[key]) * old / new
    if isinstance(out.get("noise"), (int, float)):
        out["noise"] = float(math.hypot(out["noise"], extra_noise / new))
    if isinstance(out.get("noise"), (int, float)) and isinstance(out.get("truncation"), (int, float)):
        out["total"] = float(math.hypot(out["noise"], out["truncation"]))
    return out


def relabel(gen, fn):
    """Yield fn(x) for each x of a generator; return its return value."""
    while True:
        try:
            x = next(gen)
        except StopIteration as stop:
            return stop.value
        yield fn(x)


def reuse_visibility(mesh, meta, suns, rays):
    """The stored visibility (V, S) float64 when it was cast for these suns with
    this many rays, else None."""
    stored = stored_suns(meta)
    if stored is None or stored[1] != int(rays) or not same_suns(stored[2], suns):
        return None
    try:
        vis, _ = storage.read_sun(mesh, len(suns))
    except storage.StorageError:
        return None
    return vis.astype(np.float64)


def rms(x):
    return float(np.sqrt(np.mean(np.square(np.asarray(x, dtype=np.float64))))) if np.size(x) else 0.0


#: Vertices per block of truncation_rms (its order-H transfer is H^2 float64 a vertex).
TRUNCATION_BLOCK = 16384


def truncation_rms(normals, albedo, order, lighting, lighting_high, block=TRUNCATION_BLOCK, workers=1):
    """RMS over vertices and channels of the unshadowed relit colours at the
    reference order (core.error.truncation_order) minus those at ``order``: plain
    SH's truncation.  Done ``block`` vertices at a time, so the order-H transfer
    (100 float64 per vertex at order 5) never exists for the whole object at once;
    the blocks in ``workers`` threads, summed in order (one thread's figure)."""
    normals = np.asarray(normals)
    nv = normals.shape[0]
    if nv == 0:
        return 0.0
    high = truncation_order(order)
    per_vertex = np.ndim(albedo) == 2 and np.shape(albedo)[0] == nv

    def squares(a):
        nb = normals[a:a + block]
        alb = albedo[a:a + block] if per_vertex else albedo
        full = core_relight.relight(transfer.unshadowed_transfer(nb, high), lighting_high, alb)
        cut = core_relight.relight(transfer.unshadowed_transfer(nb, order), lighting, alb)
        return float(np.square(np.asarray(full - cut, dtype=np.float64)).sum())
    total = 0.0
    for part in parallel.ordered_map(squares, range(0, nv, block), workers):
        total += part
    return float(np.sqrt(total / (nv * 3)))


# --- the sun pass of a bake ------------------------------------------------------------

def sun_pass(job, obj, target, res, span):
    """The suns' part of one object's bake, after its transfer (an ObjectResult,
    updated in place and returned; a share of a chunked bake has none; progress in
    ``span``, a progress.Range): per vertex
    and sun the visible fraction of the sun's disc (``sun_rays`` jittered rays; V = 1
    without rays in UNSHADOWED mode), the relit colours with the suns added
    (albedo (T . L_residual + sum P_s max(N.s, 0) V_s) / pi), and in the report
    the suns, the sun rays (also counted in rays_cast) and the error estimate
    with the suns ("error_estimate") and without them ("error_estimate_without_suns":
    plain SH's truncation plus "sun_band_limit", the distance between the
    plain-SH relit colours and these)."""
    s = job.settings
    if s.sun_mode == 'OFF' or res.share is not None:
        return res
    rep = res.report
    res.meta["sun"] = meta_entry(s.sun_mode, s.sun_rays, job.suns, s.mode)
    rep["suns"] = describe(job.suns)
    if not job.suns:
        return res
    t0 = time.perf_counter()
    nv = target.vertex_count
    normals = target.normals
    shadowed = s.mode != 'UNSHADOWED'
    cast = 0
    vis = None
    if res.skipped:
        vis = target.layout.to_elements(reuse_visibility(
            obj.data, storage.read_meta(obj.data), job.suns, s.sun_rays if shadowed else 0))
    if vis is None:
        if shadowed:
            vis, cast = yield from relabel(
                cast_visibility(target, job.suns, s.sun_rays, s.seed,
                                workers=ray_threads.cast_threads(job, target)),
                lambda f: (span.at(f), f"sun shadows on '{obj.name}'"))
        else:
            vis = unshadowed_visibility(target, job.suns)
        res.sun_changed = True
    job.add_seconds("sun_rays", t0, obj)
    t0 = time.perf_counter()
    albedo, _ = mesh_targets.element_albedo(obj, target)
    # The estimate so far is relative to the SH part's level (its detail's, else the RMS);
    # then the transfer pass's colours are let go before these are made (issue 24).
    old_level = (rep.get("error_estimate_detail") or {}).get("level") or rms(res.relit)
    res.relit = res.irradiance = None
    sh_part = core_relight.relight(res.transfer, job.lighting, 1.0).astype(np.float64)
    sh_part += sun_part(normals, job.suns, vis)
    irradiance, clamped = core_relight.clamp_negative(sh_part)
    del sh_part
    relit = irradiance * albedo
    job.add_seconds("relight", t0, obj)
    level = rms(relit)
    noise = rms(sun_noise(normals, job.suns, vis, s.sun_rays if shadowed else 1, albedo))
    sh_only = rescale_estimate(rep.get("error_estimate"), old_level, level, 0.0)
    plain = np.maximum(core_relight.relight(res.transfer, job.plain_lighting, albedo), 0.0)
    scale = level if level > 0 else 1.0
    band = rms(plain - relit) / scale
    trunc = truncation_rms(normals, albedo, s.order, job.plain_lighting, job.plain_high,
                           workers=ray_threads.engine_threads(job) if shadowed else 1) / scale
    sh_noise = sh_only.get("noise") if isinstance(sh_only, dict) else None
    rep["error_estimate_without_suns"] = {
        "noise": sh_noise, "truncation": float(np.hypot(trunc, band)), "sun_band_limit": band,
        "total": None if sh_noise is None else float(np.sqrt(sh_noise ** 2 + trunc ** 2 + band ** 2))}
    rep["error_estimate"] = rescale_estimate(rep.get("error_estimate"), old_level, level, noise)
    if isinstance(rep.get("error_estimate_detail"), dict):
        rep["error_estimate_detail"] = dict(rep["error_estimate_detail"], level=level,
                                            suns="sun part added: its visibility noise in 'noise'")
    rep["sun_rays"] = int(s.sun_rays) if shadowed else 0
    rep["sun_rays_cast"] = int(cast)
    rep["rays_cast"] = int(rep.get("rays_cast", 0)) + int(cast)
    if cast:
        rep["rays_skipped"] = int(rep.get("rays_skipped", 0)) + max(nv * len(job.suns) * int(s.sun_rays) - cast, 0)
    rep["clamped_values"] = int(clamped)
    res.relit, res.irradiance = relit, irradiance
    res.sun = (vis, normals)
    return res
