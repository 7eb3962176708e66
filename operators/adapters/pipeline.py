"""Bake and relight jobs: core numerics fed by the adapters, written by storage.

A BakeJob computes everything in memory, step by step (so a modal operator can
draw progress and cancel between steps), and touches no mesh until commit().
Operators and the CLI both drive it.
"""
import dataclasses
import hashlib
import json
import time
import uuid
from dataclasses import dataclass

import numpy as np

from ...core import adaptive
from ...core import error as core_error
from ...core import interreflection
from ...core import relight as core_relight
from ...core import sampling, transfer
from ...core.sh import MAX_ORDER, check_order
from . import geometry, materials, storage, world
from . import suns as sun_shadows
from ...core import sun as core_sun

MODES = ('UNSHADOWED', 'SHADOWED', 'INTERREFLECTED')
RAY_MODES = ('SHADOWED', 'INTERREFLECTED')      # modes that cast rays
MAX_RAYS = 65536


class BakeInputError(Exception):
    """Bad input the user can fix; nothing has been changed."""


@dataclass
class BakeSettings:
    mode: str = 'SHADOWED'
    order: int = 5
    rays: int = 256
    dering: str = 'AUTO'
    seed: int = 0
    chunk: int = 256
    bounces: int = 2        # INTERREFLECTED only
    # Sun-aware (core.sun, adapters/suns.py; README "Sun-aware PRT"):
    suns: object = 'AUTO'   # 'AUTO', 'OFF' or a count 1..4 (core.sun.parse_mode)
    sun_rays: int = sun_shadows.DEFAULT_RAYS   # shadow rays per vertex and sun, over its disc

    @property
    def sun_mode(self):
        """The suns setting as core.sun.parse_mode reads it; 'OFF' for INTERREFLECTED
        (the stored transfer then includes bounces, which the sun's direct part
        cannot be split from)."""
        mode = core_sun.parse_mode(self.suns)
        return 'OFF' if self.mode == 'INTERREFLECTED' else mode
    # Leave-out and speed (core.adaptive; README "Leave-out and speed"):
    tolerance: float = 0.05     # order 'AUTO': the estimated error to meet
    noise_target: float = 0.0   # adaptive rays: stop a vertex once its estimated relit error is
    #                             below this fraction of the object's RMS relit level; 0 (the
    #                             default) casts `rays` at every vertex the bound test leaves
    first_rays: int = 32        # rays of the first adaptive round
    leave_out: bool = True      # exact open-hemisphere test: analytic transfer, no rays
    skip_unchanged: bool = True  # skip a bake whose inputs all match the stored fingerprint
    ray_batch: int = 256        # rays per occlusion call (results depend on it: fixed)

    @property
    def auto_order(self):
        return isinstance(self.order, str) and self.order.upper() == AUTO

    def validate(self, vertices=None):
        """Raise BakeInputError for any bad setting; ``vertices`` (the selection's
        vertex count, if known) puts the memory an over-large order would need in
        the message in total, not only per vertex."""
        if self.mode not in MODES:
            raise BakeInputError(f"Unknown bake mode '{self.mode}'; use one of {', '.join(MODES)}")
        if self.auto_order:
            if not 0.0 < float(self.tolerance) < 1.0:
                raise BakeInputError(f"The Auto order's tolerance must be between 0 and 1 "
                                     f"(a relative error), got {self.tolerance}")
        if not 0.0 <= float(self.noise_target) < 1.0:
            raise BakeInputError(f"The noise target must be between 0 and 1 (a relative error; "
                                 f"0 casts every ray), got {self.noise_target}")
        if int(self.first_rays) < 2:
            raise BakeInputError(f"The first adaptive round needs at least 2 rays, got {self.first_rays}")
        try:
            if not self.auto_order:
                check_order(self.order)
        except ValueError as exc:
            n = int(self.order) ** 2 if int(self.order) > 0 else 0
            total = ""
            if vertices and n:
                total = (f" ({_megabytes(vertices * n * 4)} stored and "
                         f"{_megabytes(vertices * n * 16)} working for the {vertices} selected vertices)")
            raise BakeInputError(f"{exc}: order {self.order} needs {n} coefficients per vertex, "
                                 f"{n * 4} bytes stored and {n * 8 * 2} bytes of working memory "
                                 f"per vertex{total}") from exc
        if self.mode in RAY_MODES and not 1 <= int(self.rays) <= MAX_RAYS:
            raise BakeInputError(f"Rays per vertex must be between 1 and {MAX_RAYS}, got {self.rays}")
        try:
            core_sun.parse_mode(self.suns)
        except ValueError as exc:
            raise BakeInputError(str(exc)) from exc
        if isinstance(self.sun_rays, bool) or not 1 <= int(self.sun_rays) <= sun_shadows.MAX_RAYS:
            raise BakeInputError(f"Sun rays per vertex must be between 1 and {sun_shadows.MAX_RAYS}, "
                                 f"got {self.sun_rays}")
        if self.mode == 'INTERREFLECTED' and not 0 <= int(self.bounces) <= interreflection.MAX_BOUNCES:
            raise BakeInputError(f"Bounces must be between 0 and {interreflection.MAX_BOUNCES}, "
                                 f"got {self.bounces}")


def _megabytes(n):
    return f"{n / 2 ** 20:,.1f} MB" if n < 2 ** 30 else f"{n / 2 ** 30:,.1f} GB"


def mesh_objects(objects):
    """The mesh objects among `objects`, with a clear error when there are none."""
    objects = list(objects)
    if not objects:
        raise BakeInputError("Nothing is selected: select the mesh objects to bake")
    meshes = [o for o in objects if o.type == 'MESH']
    if not meshes:
        raise BakeInputError("No mesh among the selected objects: select mesh objects to bake")
    return meshes


def check_shared_meshes(scene, objects):
    """Transfer is stored on the mesh, so two placements of one mesh cannot share it."""
    for obj in objects:
        users = [o.name for o in scene.objects if o.data is obj.data and o is not obj and o.type == 'MESH']
        if users:
            raise BakeInputError(
                f"Mesh '{obj.data.name}' of '{obj.name}' is shared with {', '.join(sorted(users))} "
                f"(linked duplicates sit in different places, so their transfer differs). "
                f"Make it single user first: Object > Relations > Make Single User > Object & Data")


def world_lighting(scene, order, dering, suns='OFF'):
    try:
        return world.world_lighting(scene, order, dering=dering, suns=suns)
    except world.WorldError as exc:
        raise BakeInputError(str(exc)) from exc


def truncation_order(order):
    """Order of the reference projection used to estimate SH truncation."""
    return min(MAX_ORDER, max(2 * order, order + 4))


#: ``BakeSettings.order`` for the Auto order (core.adaptive.choose_order).
AUTO = 'AUTO'
#: Orders the Auto order chooses from.
AUTO_ORDERS = range(1, 17)
#: Rays per step of the shadowed loop, at most (about 0.1-0.2 s of casting).
STEP_RAYS = 65536
#: Changes whenever a code change makes old bakes differ (part of the bake fingerprint).
BAKE_ALGORITHM = "prt-bake-2"


class BakeJob:
    def __init__(self, context, objects, settings, share=None, parts=None):
        """share: (I, N) to bake only share I of N (``bake --chunk I/N``; no commit,
        see ``write_part``); parts: loaded parts (``read_part``) whose shares cover
        every vertex, merged instead of casting rays (``merge``)."""
        settings = dataclasses.replace(settings)
        objects = list(objects)
        settings.validate(vertices=sum(len(o.data.vertices) for o in objects
                                       if getattr(o, "type", None) == 'MESH' and o.data is not None))
        self.order_requested = AUTO if settings.auto_order else int(settings.order)
        if settings.auto_order:
            settings.order = AUTO
        self.context = context
        self.scene = context.scene
        self.settings = settings
        self.share = None if share is None else _normal_share(share)
        self.parts = parts
        if self.share is not None and self.parts is not None:
            raise BakeInputError("A job either bakes a share or merges parts, not both")
        if (self.share is not None or self.parts is not None) and settings.mode == 'INTERREFLECTED':
            raise BakeInputError("Chunked bakes (--chunk, --workers, merge) support SHADOWED and "
                                 "UNSHADOWED only: bounce light needs the whole scene's transfer")
        self.objects = mesh_objects(objects)
        check_shared_meshes(self.scene, self.objects)
        for obj in self.objects:
            if len(obj.data.polygons) == 0:
                raise BakeInputError(f"Mesh '{obj.name}' has no faces, so it has no normals to bake")
        self.results = {}
        self.world_info = None
        self.geometry = None
        self._occluders = None
        self.order_choice = None
        self.cache_hits = {"world_projection": 0}
        self.seconds = {}           # job-wide stages, counted once (world_*, bvh_build)
        self.object_seconds = {}    # per-object stages (rays, relight, attribute_writes)
        self.committed = False

    # -- steps -------------------------------------------------------------
    def _time(self, stage, t0, obj=None):
        table = self.seconds if obj is None else self.object_seconds.setdefault(obj.name, {})
        table[stage] = table.get(stage, 0.0) + time.perf_counter() - t0

    def steps(self):
        """Generator of (fraction, text); the work happens between yields."""
        s = self.settings
        yield 0.0, "reading the world"
        if not s.auto_order:
            self._read_world(s.order)

        t0 = time.perf_counter()
        depsgraph = self.context.evaluated_depsgraph_get()
        try:
            geo = geometry.SceneGeometry.from_depsgraph(depsgraph)
            targets = [geo.target(obj) for obj in self.objects]
        except geometry.GeometryError as exc:
            raise BakeInputError(str(exc)) from exc
        if s.mode in RAY_MODES:
            geo.bvh             # built here, so "bvh_build" times it (UNSHADOWED needs none)
        self.geometry = geo
        self._time("bvh_build", t0)
        if s.auto_order:
            yield 0.0, "choosing the order"
            self._choose_order(targets)

        total = sum(t.vertex_count for t in targets) or 1
        done = 0
        for obj, target in zip(self.objects, targets):
            yield done / total, f"baking '{obj.name}'"
            res = yield from self._bake_target(obj, target, done, total)
            if s.sun_mode != 'OFF' and "relit" in res and not res.get("share"):
                yield from self._add_suns(obj, target, res, done, total)
            self.results[obj.name] = res
            done += target.vertex_count
        if s.mode == 'INTERREFLECTED':
            yield from self._bounce_phase(targets)
        yield 1.0, "done"

    def _read_world(self, order):
        """The bake's lighting at ``order`` and at its truncation reference order."""
        s = self.settings
        t0 = time.perf_counter()
        self.lighting, self.world_info = world_lighting(self.scene, order, s.dering, s.sun_mode)
        self.lighting_high, info_high = world_lighting(self.scene, truncation_order(order), s.dering,
                                                       s.sun_mode)
        self.suns = sun_shadows.world_suns(self.world_info)
        infos = [self.world_info, info_high]
        if self.suns:       # the plain SH lighting, for the estimate without the suns
            self.plain_lighting, info = world_lighting(self.scene, order, s.dering)
            infos.append(info)
            self.plain_high, info = world_lighting(self.scene, truncation_order(order), s.dering)
            infos.append(info)
        if s.mode == 'INTERREFLECTED' and core_sun.parse_mode(s.suns) != 'OFF':
            self.world_info["sun_note"] = ("suns stay in the SH in Interreflected mode (its transfer "
                                           "holds the bounces, the sun's direct part cannot be split off)")
        self._time("world", t0)
        for info in infos:      # every projection of the bake: the stages add up to "world"
            for stage, sec in info.get("seconds", {}).items():
                self.seconds[f"world_{stage}"] = self.seconds.get(f"world_{stage}", 0.0) + sec
        self.cache_hits["world_projection"] += int(bool(self.world_info.get("cache_hit"))) + \
            int(bool(info_high.get("cache_hit")))

    def _choose_order(self, targets):
        """Order 'AUTO': the smallest order whose estimated error meets the tolerance
        (core.adaptive.choose_order), over all objects of the job together; then the
        world at that order."""
        s = self.settings
        t0 = time.perf_counter()
        top = max(AUTO_ORDERS)
        raw, _ = world_lighting(self.scene, truncation_order(top), 'NONE', s.sun_mode)
        cache = {}

        def lighting_for(order):
            if order not in cache:
                cache[order] = world.dering_for_diffuse(raw[:order * order], s.dering)[0]
            return cache[order]

        normals = np.concatenate([t.normals for t in targets])
        albedo = np.concatenate([np.broadcast_to(materials.vertex_albedo(o, o.data)[0],
                                                 (t.vertex_count, 3)) for o, t in zip(self.objects, targets)])
        noise = s.noise_target if s.mode in RAY_MODES else 0.0
        order, choice = adaptive.choose_order(normals, lighting_for, float(s.tolerance), noise=noise,
                                              albedo=albedo, reference=truncation_order,
                                              orders=AUTO_ORDERS)
        self._time("order_choice", t0)
        s.order = int(order)
        self.order_choice = _jsonable(choice)
        self._read_world(s.order)

    def _occluder_cells(self):
        if self._occluders is None:
            t0 = time.perf_counter()
            self._occluders = adaptive.OccluderCells(self.geometry.points)
            self._time("bound_tree", t0)
        return self._occluders

    def _scene_digest(self):
        if getattr(self, "_scene_hash", None) is None:
            h = hashlib.sha1()
            for a in (self.geometry.points, self.geometry.triangles):
                a = np.ascontiguousarray(a)
                h.update(str(a.shape).encode())
                h.update(a.tobytes())
            self._scene_hash = h.hexdigest()
        return self._scene_hash

    def bake_fingerprint(self, target):
        """What a bake of ``target`` depends on: its vertices and normals (mesh,
        modifiers, placement), every occluder of the scene, the settings and, where
        the result depends on the lighting (adaptive rays, Auto order), the world's
        coefficients.  Stored in the mesh metadata; an equal fingerprint means a
        bake now would reproduce the stored transfer."""
        s = self.settings
        keys = {"algorithm": BAKE_ALGORITHM, "mode": s.mode, "order": self.order_requested,
                "order_used": s.order, "rays": int(s.rays) if s.mode in RAY_MODES else 0,
                "seed": int(s.seed), "dering": s.dering}
        lighting_matters = self.order_requested == AUTO
        if s.mode in RAY_MODES:
            keys.update(noise_target=float(s.noise_target), first_rays=int(s.first_rays),
                        leave_out=bool(s.leave_out), ray_batch=int(s.ray_batch))
            lighting_matters |= s.noise_target > 0
        if self.order_requested == AUTO:
            keys["tolerance"] = float(s.tolerance)
        if s.mode == 'INTERREFLECTED':
            keys["bounces"] = int(s.bounces)
        if s.sun_mode != 'OFF':
            keys["suns"], keys["sun_rays"] = str(s.sun_mode), int(s.sun_rays)
        h = hashlib.sha1(json.dumps(keys, sort_keys=True).encode())
        for a in (target.positions, target.normals):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        if s.mode in RAY_MODES:
            h.update(self._scene_digest().encode())
        if lighting_matters:
            for a in (self.lighting, self.lighting_high):
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()

    def _unchanged(self, obj, target, fingerprint, albedo, albedo_notes):
        """The stored bake, relit now, when its fingerprint matches (else None)."""
        s = self.settings
        if (not s.skip_unchanged or self.share is not None or self.parts is not None
                or s.mode == 'INTERREFLECTED' or not storage.is_baked(obj.data)):
            return None
        try:
            meta = storage.read_meta(obj.data)
            if meta.get("bake_fingerprint") != fingerprint:
                return None
            stored, meta = storage.read_transfer(obj.data)
        except storage.StorageError:
            return None
        t0 = time.perf_counter()
        relit = relight_stored(stored, meta, self.lighting, albedo).astype(np.float64)
        relit, clamped = core_relight.clamp_negative(relit)
        self._time("relight", t0, obj)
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
        return {"object": obj, "transfer": stored, "relit": relit, "skipped": True,
                "fingerprint": fingerprint, "report": report}

    def all_unchanged(self):
        """True when every object's stored bake has the fingerprint a bake now would
        have (so the bake would only relight); reads the world and the scene, casts
        nothing.  The CLI asks before starting worker processes."""
        s = self.settings
        if not s.skip_unchanged or s.mode == 'INTERREFLECTED':
            return False
        if not all(storage.is_baked(o.data) for o in self.objects):
            return False
        if not s.auto_order:
            self._read_world(s.order)
        try:
            geo = geometry.SceneGeometry.from_depsgraph(self.context.evaluated_depsgraph_get())
            targets = [geo.target(obj) for obj in self.objects]
        except geometry.GeometryError as exc:
            raise BakeInputError(str(exc)) from exc
        self.geometry = geo
        if s.auto_order:
            self._choose_order(targets)
        for obj, target in zip(self.objects, targets):
            try:
                if (storage.read_meta(obj.data) or {}).get("bake_fingerprint") != self.bake_fingerprint(target):
                    return False
            except storage.StorageError:
                return False
        return True

    def _share_ids(self, obj, nv):
        """The vertex ids of this job's share of ``obj`` (all of them without one)."""
        if self.share is None:
            return np.arange(nv)
        index = [o.name for o in self.objects].index(obj.name)
        offset = sum(-(-len(o.data.vertices) // SHARE_BLOCK) for o in self.objects[:index])
        return share_ids(nv, self.share[0], self.share[1], offset)

    def _adaptive_chunk(self, target, ids, order, seed, tol):
        """The shadowed transfer of vertices ``ids`` of ``target``: the exact
        open-hemisphere test and the occluder bound (leave-out), then adaptive
        rounds (core.adaptive).  Returns (AdaptiveResult, seconds of bound tests)."""
        s = self.settings
        cells = self._occluder_cells() if s.leave_out else None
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
        res = adaptive.adaptive_transfer(
            target.normals[ids], order, s.rays, lambda rows: target.occlusion(ids[rows]), ids, seed,
            self.lighting, tol, first=s.first_rays, open_mask=mask, occluded_bound=bound,
            ray_batch=s.ray_batch)
        return res, t_bound

    def _bake_target(self, obj, target, done, total):
        s = self.settings
        normals = target.normals
        nv = target.vertex_count
        albedo, albedo_notes = materials.vertex_albedo(obj, obj.data)
        fingerprint = self.bake_fingerprint(target)
        skipped = self._unchanged(obj, target, fingerprint, albedo, albedo_notes)
        if skipped is not None:
            return skipped
        t0 = time.perf_counter()
        n = s.order * s.order
        ids_all = self._share_ids(obj, nv)
        coeffs = np.zeros((nv, n))
        noise = np.zeros((nv, 3))
        miss = np.zeros((nv, 3))
        per_vertex = np.zeros(nv, dtype=np.int64)
        open_ = np.zeros(nv, dtype=bool)
        valid = np.zeros(nv, dtype=bool)
        tol = 0.0
        if s.mode in RAY_MODES:
            tol = float(s.noise_target) * adaptive.relit_level(normals, s.order, self.lighting)
        if self.parts is not None:
            coeffs, noise, miss, per_vertex, open_, valid = _merge_parts(self.parts, obj.name, nv, n,
                                                                         fingerprint, s.order)
        elif s.mode == 'UNSHADOWED':
            coeffs[ids_all] = transfer.unshadowed_transfer(normals[ids_all], s.order)
            valid[ids_all] = sampling.normalize_normals(normals[ids_all])[1]
        else:
            t_bound = 0.0
            # At most about STEP_RAYS rays between two yields, so the modal bake keeps
            # the UI responsive at any ray count (results do not depend on the step).
            step = max(1, min(int(s.chunk), STEP_RAYS // max(1, int(s.rays))))
            for start in range(0, len(ids_all), step):
                ids = ids_all[start:start + step]
                res, tb = self._adaptive_chunk(target, ids, s.order, s.seed, tol)
                t_bound += tb
                coeffs[ids], noise[ids], per_vertex[ids] = res.transfer, res.noise, res.rays
                miss[ids], open_[ids], valid[ids] = res.miss, res.open, res.valid
                yield (done + (start + len(ids)) * nv / max(len(ids_all), 1)) / total, \
                    f"baking '{obj.name}'"
            self.object_seconds.setdefault(obj.name, {})["bound_test"] = t_bound
        self._time("rays", t0, obj)
        stats = _leave_out_stats(per_vertex[ids_all], open_[ids_all], valid[ids_all], s, tol)
        if self.share is not None:
            return {"object": obj, "share": True, "ids": ids_all, "transfer": coeffs[ids_all],
                    "noise": noise[ids_all], "miss": miss[ids_all], "rays": per_vertex[ids_all],
                    "open": open_[ids_all],
                    "valid": valid[ids_all], "fingerprint": fingerprint,
                    "report": {"name": obj.name, "vertices": nv, "order": s.order, "mode": s.mode,
                               "share_vertices": int(len(ids_all)), **stats}}
        # The estimate's Monte Carlo part: the noise and what agreeing rays may have
        # missed (core.adaptive.adaptive_transfer), per vertex.
        noise_std = np.sqrt(noise * noise + miss * miss) * albedo if s.mode in RAY_MODES else None

        t0 = time.perf_counter()
        relit = core_relight.relight(coeffs, self.lighting, albedo).astype(np.float64)
        relit, clamped = core_relight.clamp_negative(relit)
        self._time("relight", t0, obj)
        t0 = time.perf_counter()
        estimate, estimate_detail = estimate_error(
            bake_estimator(self, target, tol) if s.mode in RAY_MODES else None, normals, albedo,
            relit, self.lighting, estimate_lighting(self, s.order), noise_std, seed=s.seed,
            noisy=noise.max(axis=1) > 0)
        if s.mode == 'INTERREFLECTED':
            estimate_detail["covers"] = "direct light only (before the bounces)"
        self._time("error_estimate", t0, obj)
        report = {
            "name": obj.name, "vertices": nv, "order": s.order, "mode": s.mode,
            "rays": s.rays if s.mode in RAY_MODES else 0,
            "clamped_values": int(clamped), "albedo": albedo_notes,
            "error_estimate": estimate, "error_estimate_detail": estimate_detail, **stats,
        }
        if self.order_requested == AUTO:
            report["order_requested"] = AUTO
            report["order_choice"] = self.order_choice
        if self.parts is not None:
            report["merged_parts"] = len(self.parts)
        return {"object": obj, "transfer": coeffs, "relit": relit, "fingerprint": fingerprint,
                "report": report}

    # -- suns (sun-aware bakes; adapters/suns.py, README "Sun-aware PRT") --------
    def _add_suns(self, obj, target, res, done, total):
        """The suns' part of one object's bake, after its transfer: per vertex and
        sun the visible fraction of the sun's disc (``sun_rays`` jittered rays; V = 1
        without rays in UNSHADOWED mode), the relit colours with the suns added
        (albedo (T . L_residual + sum P_s max(N.s, 0) V_s) / pi), and in the report
        the suns, the sun rays (also counted in rays_cast) and the error estimate
        with the suns ("error_estimate") and without them ("error_estimate_without_suns":
        plain SH's truncation plus "sun_band_limit", the distance between the
        plain-SH relit colours and these)."""
        s = self.settings
        rep = res["report"]
        res.setdefault("meta", {})["sun"] = sun_shadows.meta_entry(s.sun_mode, s.sun_rays, self.suns, s.mode)
        rep["suns"] = sun_shadows.describe(self.suns)
        if not self.suns:
            return
        t0 = time.perf_counter()
        nv = target.vertex_count
        normals = target.normals
        shadowed = s.mode != 'UNSHADOWED'
        cast = 0
        vis = None
        if res.get("skipped"):
            vis = sun_shadows.reuse_visibility(obj.data, storage.read_meta(obj.data), self.suns,
                                               s.sun_rays if shadowed else 0)
        if vis is None:
            if shadowed:
                vis, cast = yield from sun_shadows.relabel(
                    sun_shadows.cast_visibility(target, self.suns, s.sun_rays, s.seed),
                    lambda f: ((done + f * nv) / total, f"sun shadows on '{obj.name}'"))
            else:
                vis = sun_shadows.unshadowed_visibility(target, self.suns)
            res["sun_changed"] = True
        self._time("sun_rays", t0, obj)
        t0 = time.perf_counter()
        albedo, _ = materials.vertex_albedo(obj, obj.data)
        sh_part = core_relight.relight(res["transfer"], self.lighting, albedo).astype(np.float64)
        relit, clamped = core_relight.clamp_negative(sh_part + sun_shadows.sun_part(normals, self.suns, vis, albedo))
        self._time("relight", t0, obj)
        level = sun_shadows.rms(relit)
        noise = sun_shadows.rms(sun_shadows.sun_noise(normals, self.suns, vis,
                                                     s.sun_rays if shadowed else 1, albedo))
        # The estimate so far is relative to the SH part's level (its detail's, else the RMS).
        old_level = (rep.get("error_estimate_detail") or {}).get("level") or sun_shadows.rms(res["relit"])
        sh_only = sun_shadows.rescale_estimate(rep.get("error_estimate"), old_level, level, 0.0)
        plain = np.maximum(core_relight.relight(res["transfer"], self.plain_lighting, albedo), 0.0)
        high = truncation_order(s.order)
        full = core_relight.relight(transfer.unshadowed_transfer(normals, high), self.plain_high, albedo)
        cut = core_relight.relight(transfer.unshadowed_transfer(normals, s.order), self.plain_lighting, albedo)
        scale = level if level > 0 else 1.0
        band = sun_shadows.rms(plain - relit) / scale
        trunc = sun_shadows.rms(full - cut) / scale
        sh_noise = sh_only.get("noise") if isinstance(sh_only, dict) else None
        rep["error_estimate_without_suns"] = {
            "noise": sh_noise, "truncation": float(np.hypot(trunc, band)), "sun_band_limit": band,
            "total": None if sh_noise is None else float(np.sqrt(sh_noise ** 2 + trunc ** 2 + band ** 2))}
        rep["error_estimate"] = sun_shadows.rescale_estimate(rep.get("error_estimate"), old_level,
                                                             level, noise)
        if isinstance(rep.get("error_estimate_detail"), dict):
            rep["error_estimate_detail"] = dict(rep["error_estimate_detail"], level=level,
                                                suns="sun part added: its visibility noise in 'noise'")
        rep["sun_rays"] = int(s.sun_rays) if shadowed else 0
        rep["sun_rays_cast"] = int(cast)
        rep["rays_cast"] = int(rep.get("rays_cast", 0)) + int(cast)
        if cast:
            rep["rays_skipped"] = int(rep.get("rays_skipped", 0)) + max(nv * len(self.suns) * int(s.sun_rays) - cast, 0)
        rep["clamped_values"] = int(clamped)
        res["relit"] = relit
        res["sun"] = (vis, normals)

    # -- interreflection (mode INTERREFLECTED) -----------------------------------
    def _bounce_phase(self, targets):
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
        s = self.settings
        objs = list(zip(self.objects, targets))
        offsets = np.cumsum([0] + [t.vertex_count for _, t in objs])
        nv_all = int(offsets[-1]) or 1
        albedos = [materials.vertex_albedo(obj, obj.data)[0] for obj, _ in objs]
        rays_per = np.zeros(int(offsets[-1]))
        parts = []
        gather_rays = 0
        t_start = time.perf_counter()
        for (obj, target), off in zip(objs, offsets[:-1]):
            unit, valid = sampling.normalize_normals(target.normals)
            seeds = sampling.vertex_seeds(s.seed, np.arange(target.vertex_count))
            ids_all = np.flatnonzero(valid)
            for c0 in range(0, ids_all.size, GATHER_CHUNK):
                ids = ids_all[c0:c0 + GATHER_CHUNK]
                cast = target.hits(ids)
                for r0 in range(0, s.rays, GATHER_RAY_BATCH):
                    r1 = min(s.rays, r0 + GATHER_RAY_BATCH)
                    dirs = sampling.directions_batch("low_discrepancy", s.rays, r0, r1,
                                                     unit[ids], seeds[ids])
                    tri, loc = cast(dirs)
                    parts.append(_gather_hits(target, off + ids, ids, dirs, tri, loc,
                                              objs, offsets, albedos))
                rays_per[off + ids] = s.rays
                gather_rays += ids.size * s.rays
                yield (off + ids[-1] + 1) / nv_all, f"bounce light: gathering on '{obj.name}'"
        rec, cor, bar, alb = (np.concatenate([p[i] for p in parts]) if parts else
                              np.zeros((0,) + shape) for i, shape in
                              enumerate(((), (3,), (3,), (3,))))
        g = interreflection.build_gather(rec, cor.astype(np.int64), bar, alb, rays_per,
                                         int(offsets[-1]))
        self._time("bounce_gather", t_start)
        t0_all = np.concatenate([self.results[obj.name]["transfer"] for obj, _ in objs])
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
        self.seconds["bounces"] = self.seconds.get("bounces", 0.0) + sum(per_bounce)
        for (obj, target), off, albedo in zip(objs, offsets[:-1], albedos):
            res = self.results[obj.name]
            t1 = time.perf_counter()
            packed, channels = interreflection.pack_channels(total[off:off + target.vertex_count])
            relit = interreflection.relight(packed, self.lighting, albedo, channels).astype(np.float64)
            relit, clamped = core_relight.clamp_negative(relit)
            self._time("relight", t1, obj)
            res["transfer"], res["relit"] = packed, relit
            res.setdefault("meta", {}).update(channels=int(channels), bounces=int(s.bounces))
            rep = res["report"]
            rep["clamped_values"] = int(clamped)
            if not rep.get("rays"):
                rep["rays"] = int(s.rays)
                rep["rays_skipped"] = int(max(target.vertex_count * s.rays - rep.get("rays_cast", 0), 0))
            rep["interreflection"] = {
                "bounces": int(s.bounces), "channels": int(channels),
                "gather_rays": int(gather_rays), "gather_hits": int(g.rays), "gather_entries": g.nnz,
                "seconds_gather": round(self.seconds["bounce_gather"], 6),
                "seconds_per_bounce": [round(x, 6) for x in per_bounce],
            }

    def run(self, progress=None):
        """Synchronous path (background mode, CLI, scripts)."""
        for fraction, text in self.steps():
            if progress is not None:
                progress.update(fraction, text)
        return self.commit()

    # -- commit ------------------------------------------------------------
    def commit(self):
        """Write every object's bake; validates all of them before writing any."""
        if self.share is not None:
            raise BakeInputError("A share of a bake (--chunk) is written with write_part, not committed")
        for res in self.results.values():
            try:
                storage.check_writable(res["object"].data, res["transfer"], res["relit"], res.get("sun"))
            except storage.StorageError as exc:
                raise BakeInputError(str(exc)) from exc
        s = self.settings
        # Every object's new attributes first, under staging names: a failure
        # there (memory, Ctrl-C) removes them all again, so no mesh changes.
        staged = {}
        try:
            for res in self.results.values():
                if not res.get("skipped"):
                    t0 = time.perf_counter()
                    staged[res["object"].name] = storage.stage_bake(
                        res["object"].data, res["transfer"], res["relit"], res.get("sun"))
                    self._time("attribute_writes", t0, res["object"])
        except BaseException:
            for res in self.results.values():
                if res["object"].name in staged:
                    storage.discard_staged(res["object"].data)
            raise
        for res in self.results.values():
            obj = res["object"]
            t0 = time.perf_counter()
            if res.get("skipped"):
                # Unchanged since the stored bake: only the relit colours are new.
                storage.write_relit(obj.data, res["relit"])
                if res.get("sun_changed"):          # the suns moved since (adapters/suns.py)
                    storage.write_sun(obj.data, *res["sun"])
                    storage.update_meta(obj.data, sun=res["meta"]["sun"])
                storage.show(obj.data, 'RELIT')
                self._time("attribute_writes", t0, obj)
                continue
            shared = {k: self.seconds[k] for k in ("world", "bvh_build") if k in self.seconds}
            last = dict(res["report"], seconds={**shared, **self.object_seconds.get(obj.name, {})})
            meta = {"order": s.order, "mode": s.mode, "rays": res["report"]["rays"], "seed": s.seed,
                    "dering": s.dering, "object": obj.name, "last_bake": _jsonable(last),
                    "order_requested": self.order_requested, "noise_target": s.noise_target,
                    "bake_fingerprint": res.get("fingerprint"), "bake_id": uuid.uuid4().hex,
                    **res.get("meta", {})}
            storage.finish_bake(obj.data, staged[obj.name], meta)
            storage.show(obj.data, 'RELIT')
            _remember_transfer(obj.data, meta["bake_id"], res["transfer"])
            self._time("attribute_writes", t0, obj)
        self.committed = True
        return self.report()

    def report(self):
        """Per object: its own stages; the job-wide stages (world, BVH build) are
        in the top-level "seconds", counted once."""
        objs = []
        for res in self.results.values():
            entry = dict(res["report"])
            own = self.object_seconds.get(entry["name"], {})
            entry["seconds"] = {k: round(v, 6) for k, v in own.items()}
            objs.append(entry)
        rep = {"objects": objs, "seconds": {k: round(v, 6) for k, v in self.seconds.items()},
               "world": _jsonable(self.world_info), "cache_hits": dict(self.cache_hits)}
        if self.order_requested == AUTO:
            rep["order_choice"] = self.order_choice
        rep["warnings"] = report_warnings(rep)
        return rep

    # -- chunks (bake --chunk I/N --chunk-out PART) -----------------------------
    def part(self):
        """This share's results as a part: (header dict, {name: numpy array})."""
        if self.share is None:
            raise BakeInputError("Only a share of a bake (--chunk I/N) makes a part")
        s = self.settings
        header = {"format": PART_FORMAT, "version": PART_VERSION,
                  "chunk": format_chunk(*self.share), "shares": list(self.share[0]),
                  "count": self.share[1],
                  "blend": _blend_path(), "objects": [], "settings": _settings_dict(s, self.order_requested),
                  "order": s.order, "order_choice": self.order_choice,
                  "seconds": {k: round(v, 6) for k, v in self.seconds.items()}}
        arrays = {}
        for k, res in enumerate(self.results.values()):
            rep = res["report"]
            header["objects"].append({"name": rep["name"], "vertices": rep["vertices"],
                                      "fingerprint": res["fingerprint"], "rays_cast": rep["rays_cast"],
                                      "seconds": {a: round(b, 6) for a, b in
                                                  self.object_seconds.get(rep["name"], {}).items()}})
            for key in ("ids", "transfer", "noise", "miss", "rays", "open", "valid"):
                arrays[f"{key}_{k}"] = np.asarray(res[key])
        return header, arrays

    def write_part(self, path):
        """Write this share (``bake --chunk I/N --chunk-out PATH``); returns the header."""
        header, arrays = self.part()
        write_part(path, header, arrays)
        return header


GATHER_RAY_BATCH = 256
GATHER_CHUNK = 64           # vertices per step of the gather (a step stays well under 0.1 s)


def _gather_hits(target, receivers, ids, dirs, tri, loc, objs, offsets, albedos):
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


def stored_channels(meta):
    """Colour channels of a stored transfer: 3 for a coloured interreflected bake."""
    return int(meta.get("channels", 1) or 1)


def relight_stored(transfer, meta, lighting, albedo):
    """Relit colours (V, 3) float32 of a stored transfer, whatever its channels."""
    return interreflection.relight(transfer, lighting, albedo, stored_channels(meta))


def relight_objects(scene, objects, dering='AUTO'):
    """Relight baked objects from their stored transfer and the current world.

    Validates every object before writing any. Returns a report dict.
    """
    baked = []
    hits = 0
    for obj in objects:
        if obj.type != 'MESH' or not storage.is_baked(obj.data):
            continue
        try:
            t, meta, hit = cached_transfer(obj.data)
        except storage.StorageError as exc:
            raise BakeInputError(str(exc)) from exc
        hits += hit
        baked.append((obj, t, meta))
    if not baked:
        raise BakeInputError("No baked mesh among the objects: bake first")
    order = max(int(meta.get("order") or np.sqrt(t.shape[1] // stored_channels(meta)))
                for _, t, meta in baked)
    t0 = time.perf_counter()
    lighting, info = world_lighting(scene, order, dering)
    t_world = time.perf_counter() - t0
    out = []
    writes = []
    sun_relight = SunRelight(scene, order, dering)
    for obj, t, meta in baked:
        t0 = time.perf_counter()
        albedo, _ = materials.vertex_albedo(obj, obj.data)
        lig, sun_add, sun_entry = sun_relight.prepare(obj, meta, lighting, albedo)
        relit, clamped = core_relight.clamp_negative(relight_stored(t, meta, lig, albedo) + sun_add)
        writes.append((obj, relit))
        out.append({"name": obj.name, "vertices": len(obj.data.vertices), "order": meta["order"],
                    "mode": meta["mode"], "clamped_values": int(clamped),
                    "seconds": {"world": t_world, "relight": time.perf_counter() - t0}})
        if sun_entry is not None:
            out[-1]["suns"] = sun_entry
    for (obj, relit), entry in zip(writes, out):
        t0 = time.perf_counter()
        storage.write_relit(obj.data, relit)
        sun_relight.write(obj)
        entry["seconds"]["attribute_writes"] = time.perf_counter() - t0
    rep = {"objects": out, "world": _jsonable(info),
           "cache_hits": {"transfer": hits, "world_projection": int(bool(info.get("cache_hit")))}}
    rep["warnings"] = report_warnings(rep)
    return rep


class SunRelight:
    """The suns' part of a relight (adapters/suns.py "Relight policy").

    A mesh baked sun-aware is relit with the residual lighting of the current
    world (same sun mode as baked) plus its suns: from the stored visibility
    when the suns are where they were at the bake, else with the sun rays cast
    again (one BVH of the current scene for all objects, ``rays`` per vertex
    and sun as baked, the bake's seed), and the new visibility is stored."""

    def __init__(self, scene, order, dering):
        self.scene, self.order, self.dering = scene, order, dering
        self._lighting = {}
        self._geometry = None
        self.pending = {}

    def _world(self, mode):
        if mode not in self._lighting:
            self._lighting[mode] = world_lighting(self.scene, self.order, self.dering, mode)
        return self._lighting[mode]

    def _target(self, obj):
        import bpy
        try:
            if self._geometry is None:
                self._geometry = geometry.SceneGeometry.from_depsgraph(bpy.context.evaluated_depsgraph_get())
            return self._geometry.target(obj)
        except geometry.GeometryError as exc:
            raise BakeInputError(f"The suns moved since '{obj.name}' was baked, so its sun shadows must "
                                 f"be cast again, which needs the object in the scene: {exc}") from exc

    def prepare(self, obj, meta, lighting, albedo):
        """(lighting to use, sun part (V, 3) or 0.0, report entry or None)."""
        stored = sun_shadows.stored_suns(meta)
        if stored is None or stored_channels(meta) != 1:
            return lighting, 0.0, None
        mode, rays, old = stored
        lig, info = self._world(mode)
        current = sun_shadows.world_suns(info)
        entry = {"mode": mode, "suns": sun_shadows.describe(current), "visibility": "none",
                 "sun_rays_cast": 0}
        if not current:
            return lig, 0.0, entry
        vis = sun_shadows.reuse_visibility(obj.data, meta, current, rays)
        normals = None
        if vis is not None:
            try:
                normals = storage.read_sun(obj.data, len(current))[1].astype(np.float64)
            except storage.StorageError:
                vis = None
        if vis is None:
            t0 = time.perf_counter()
            target = self._target(obj)
            normals = target.normals
            cast = 0
            if meta.get("mode") == 'UNSHADOWED':
                vis = sun_shadows.unshadowed_visibility(target, current)
            else:
                vis, cast = _generator_value(sun_shadows.cast_visibility(
                    target, current, rays, int(meta.get("seed", 0))))
            try:
                storage.check_sun(obj.data, (vis, normals))
            except storage.StorageError as exc:
                raise BakeInputError(str(exc)) from exc
            self.pending[obj.name] = (vis, normals, sun_shadows.meta_entry(mode, rays, current, meta.get("mode")))
            entry.update(visibility="re-cast", sun_rays_cast=int(cast),
                         seconds=round(time.perf_counter() - t0, 6))
        else:
            entry["visibility"] = "stored"
        return lig, sun_shadows.sun_part(normals, current, vis, albedo), entry

    def write(self, obj):
        if obj.name in self.pending:
            vis, normals, entry = self.pending.pop(obj.name)
            storage.write_sun(obj.data, vis, normals)
            storage.update_meta(obj.data, sun=entry)


def _generator_value(gen):
    """Run a generator to its end; its return value."""
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value


# --- the transfer kept in memory between relights --------------------------------

#: mesh pointer -> (bake_id, counts, float32 transfer as stored); see cached_transfer.
_TRANSFER_CACHE = {}
#: Bytes of transfer kept at most (oldest entries dropped first).
TRANSFER_CACHE_BYTES = 1 << 30


def _mesh_counts(mesh):
    """Counts and a CRC of the corner vertices and edges (storage.topology_signature):
    a topology edit that keeps every count (an edge rotation, a vertex sort)
    changes it too, so a cached transfer is never used for another topology."""
    return storage.topology_signature(mesh)


def _remember_transfer(mesh, bake_id, transfer_values):
    t32 = np.array(transfer_values, dtype=np.float32)
    t32.setflags(write=False)
    key = mesh.as_pointer()
    _TRANSFER_CACHE.pop(key, None)
    _TRANSFER_CACHE[key] = (bake_id, _mesh_counts(mesh), t32)
    while sum(e[2].nbytes for e in _TRANSFER_CACHE.values()) > TRANSFER_CACHE_BYTES and len(_TRANSFER_CACHE) > 1:
        _TRANSFER_CACHE.pop(next(iter(_TRANSFER_CACHE)))


def clear_transfer_cache():
    _TRANSFER_CACHE.clear()


def cached_transfer(mesh):
    """(transfer (V, n) float32 read-only, meta, cache hit) of a baked mesh.

    A relight reads the transfer from the mesh once (storage.read_transfer, which
    checks the topology fingerprint) and then keeps it in memory, keyed by the
    mesh's pointer; an entry is used only while the mesh's metadata carries the
    same ``bake_id`` (every bake writes a new one, undo restores the old one) and
    its topology signature (counts, corner vertices, edges) is unchanged, so any
    topology edit makes the next relight do the full check and refuse.
    """
    meta = storage.read_meta(mesh)
    entry = _TRANSFER_CACHE.get(mesh.as_pointer())
    if (meta is not None and entry is not None and meta.get("bake_id") is not None
            and entry[0] == meta.get("bake_id") and entry[1] == _mesh_counts(mesh)
            and meta.get("format_version") == storage.FORMAT_VERSION):
        return entry[2], meta, True
    t, meta = storage.read_transfer(mesh)
    if meta.get("bake_id") is not None:
        _remember_transfer(mesh, meta["bake_id"], t)
    return t, meta, False


# --- shares, parts and merging -----------------------------------------------------

#: Vertices per block of a share: block b of the job (numbered across its objects in
#: order) belongs to share b mod N, so every share samples the whole scene.
SHARE_BLOCK = 64
PART_FORMAT = "prt-lighting-bake-part"
PART_VERSION = 1


def _normal_share(share):
    """(indices, N) from (I, N) or (iterable of I, N), checked."""
    idx, count = share
    idx = (int(idx),) if np.isscalar(idx) else tuple(sorted({int(i) for i in idx}))
    count = int(count)
    if count < 1 or not idx or idx[0] < 0 or idx[-1] >= count:
        raise BakeInputError(f"Chunk {format_chunk(idx, count)}: need N >= 1 and 0 <= I < N")
    return idx, count


def share_ids(nv, index, count, block_offset=0, block=SHARE_BLOCK):
    """Vertex ids (sorted) of share ``index`` (an index or several) of ``count`` of an
    object with nv vertices whose first block is block number ``block_offset`` of the job."""
    indices, count = _normal_share((index, count))
    blocks = np.arange(-(-nv // block))
    mine = blocks[np.isin((blocks + block_offset) % count, indices)]
    if not len(mine):
        return np.zeros(0, dtype=np.int64)
    ids = (mine[:, None] * block + np.arange(block)[None, :]).ravel()
    return ids[ids < nv].astype(np.int64)


def parse_chunk(text):
    """'I/N', 'I-J/N' (shares I to J) or 'I,J,K/N' -> ((indices), N), with a clear error."""
    try:
        spec, n = str(text).split("/")
        idx = []
        for item in spec.split(","):
            a, _, b = item.partition("-")
            idx += list(range(int(a), int(b) + 1)) if b else [int(a)]
        n = int(n)
    except ValueError:
        raise BakeInputError(f"--chunk takes I/N (share I of N, counted from 0; or I-J/N, "
                             f"I,J/N), got '{text}'") from None
    if n < 1 or not idx or min(idx) < 0 or max(idx) >= n:
        raise BakeInputError(f"--chunk {text}: need N >= 1 and 0 <= I < N")
    return tuple(sorted(set(idx))), n


def format_chunk(indices, count):
    """The --chunk spelling of shares ``indices`` of ``count``."""
    idx = sorted(int(i) for i in ((indices,) if np.isscalar(indices) else indices))
    if len(idx) > 1 and idx == list(range(idx[0], idx[-1] + 1)):
        return f"{idx[0]}-{idx[-1]}/{count}"
    return f"{','.join(str(i) for i in idx)}/{count}"


def _blend_path():
    import bpy
    return bpy.data.filepath or None


def _settings_dict(s, order_requested):
    """Every field of the settings (whatever fields BakeSettings has), as JSON."""
    d = _jsonable(dataclasses.asdict(s))
    d["order"] = order_requested
    return d


def settings_from_part(header):
    """The BakeSettings a part was baked with."""
    d = dict(header["settings"])
    known = {f.name for f in dataclasses.fields(BakeSettings)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise BakeInputError(f"{header.get('path', 'A part')} was baked by another version of PRT "
                             f"Lighting (settings {', '.join(unknown)}): bake the parts again")
    return BakeSettings(**d)


def write_part(path, header, arrays):
    """One share of a bake as an uncompressed .npz: a JSON header and, per object k,
    ids_k (global vertex ids), transfer_k (float64), noise_k, miss_k, rays_k, open_k, valid_k."""
    import os
    payload = {"header": np.frombuffer(json.dumps(_jsonable(header)).encode("utf-8"), dtype=np.uint8)}
    payload.update(arrays)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.abspath(path) + ".tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **payload)
    os.replace(tmp, path)


def read_part(path):
    """(header, arrays) of a part file, with clear errors for anything else."""
    import os
    if not os.path.isfile(path):
        raise BakeInputError(f"No such part file: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode("utf-8"))
            arrays = {k: z[k] for k in z.files if k != "header"}
    except (OSError, ValueError, KeyError) as exc:
        raise BakeInputError(f"'{path}' is not a PRT bake part ({exc})") from exc
    if header.get("format") != PART_FORMAT or header.get("version") != PART_VERSION:
        raise BakeInputError(f"'{path}' is not a PRT bake part of version {PART_VERSION}")
    header["path"] = str(path)
    return header, arrays


def check_parts(parts):
    """Parts that belong together and cover every share exactly once; returns
    (settings, object names)."""
    if not parts:
        raise BakeInputError("merge needs at least one part")
    first = parts[0][0]
    count = int(first["count"])
    seen = {}
    for header, _ in parts:
        n = int(header["count"])
        if n != count:
            raise BakeInputError(f"Parts of different splits: {first['path']} is of {count} shares, "
                                 f"{header['path']} of {n}")
        if header["settings"] != first["settings"] or header["order"] != first["order"]:
            raise BakeInputError(f"{header['path']} was baked with other settings than {first['path']}")
        names = [o["name"] for o in header["objects"]]
        prints = [o["fingerprint"] for o in header["objects"]]
        if names != [o["name"] for o in first["objects"]] or \
                prints != [o["fingerprint"] for o in first["objects"]]:
            raise BakeInputError(f"{header['path']} and {first['path']} are of different scenes or objects")
        for i in header["shares"]:
            if i in seen:
                raise BakeInputError(f"Share {i}/{n} is given twice: {seen[i]} and {header['path']}")
            seen[i] = header["path"]
    missing = sorted(set(range(count)) - set(seen))
    if missing:
        raise BakeInputError(f"Missing shares of {count}: {', '.join(f'{m}/{count}' for m in missing)}")
    return settings_from_part(first), [o["name"] for o in first["objects"]]


def _merge_parts(parts, name, nv, n, fingerprint, order):
    """Full per-vertex arrays of object ``name`` from the parts (checked)."""
    coeffs = np.zeros((nv, n))
    noise = np.zeros((nv, 3))
    miss = np.zeros((nv, 3))
    rays = np.zeros(nv, dtype=np.int64)
    open_ = np.zeros(nv, dtype=bool)
    valid = np.zeros(nv, dtype=bool)
    covered = np.zeros(nv, dtype=np.int64)
    for header, arrays in parts:
        names = [o["name"] for o in header["objects"]]
        if name not in names:
            raise BakeInputError(f"Part {header['path']} has no object '{name}'")
        k = names.index(name)
        entry = header["objects"][k]
        if entry["fingerprint"] != fingerprint or int(header["order"]) != int(order):
            raise BakeInputError(
                f"'{name}' changed since {header['path']} was baked (mesh, placement, occluders, "
                f"world or settings differ): bake the parts again from this file")
        ids = arrays[f"ids_{k}"].astype(np.int64)
        t = arrays[f"transfer_{k}"]
        if t.shape != (len(ids), n) or (len(ids) and (ids.min() < 0 or ids.max() >= nv)):
            raise BakeInputError(f"Part {header['path']}: '{name}' has arrays of the wrong shape")
        coeffs[ids] = t
        noise[ids] = arrays[f"noise_{k}"]
        miss[ids] = arrays[f"miss_{k}"]
        rays[ids] = arrays[f"rays_{k}"]
        open_[ids] = arrays[f"open_{k}"]
        valid[ids] = arrays[f"valid_{k}"]
        np.add.at(covered, ids, 1)
    if not (covered == 1).all():
        raise BakeInputError(f"The parts do not cover every vertex of '{name}' exactly once")
    return coeffs, noise, miss, rays, open_, valid


def _leave_out_stats(per_vertex, open_, valid, s, tol):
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


_SANITIZED_LABELS = (("nan", "NaN"), ("posinf", "+Inf"), ("neginf", "-Inf"), ("negative", "negative"))


def report_warnings(report):
    """What a bake or relight report must tell the user, as sentences (issue 6):
    world texels replaced by 0 while reading (NaN, +Inf, -Inf, negative: the
    counts), relit values clamped at 0 (ringing: the count), and vertices without
    a normal (loose or degenerate geometry: they get zero transfer, so black).
    The operators report each as a WARNING, the CLI prints them."""
    out = []
    world_info = report.get("world") or {}
    counts = world_info.get("sanitized") or {}
    bad = [(int(counts.get(key) or 0), label) for key, label in _SANITIZED_LABELS]
    if any(n for n, _ in bad):
        what = ", ".join(f"{n} {label}" for n, label in bad if n)
        where = f"image '{world_info['image']}'" if world_info.get("image") else "colour"
        out.append(f"World {where}: {what} texel value(s) replaced by 0")
    for o in report.get("objects", []):
        if o.get("clamped_values"):
            out.append(f"'{o['name']}': {o['clamped_values']} negative relit value(s) (SH ringing) "
                       f"clamped to 0")
        invalid = int((o.get("leave_out") or {}).get("vertices_invalid") or 0)
        if invalid:
            out.append(f"'{o['name']}': {invalid} vertex(es) without a normal (loose or degenerate "
                       f"geometry) have zero transfer and stay black")
    return out


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


# -- the bake's error estimate (issue 5) ------------------------------------------

#: Vertices per object in the error estimate's random subset, and the number of
#: independent randomisations of the bake's estimator cast there (so the
#: estimate costs about ESTIMATE_VERTICES * ESTIMATE_REPLICATES * rays rays per
#: object, reported apart from the bake's own).
ESTIMATE_VERTICES = 64
ESTIMATE_REPLICATES = 4
#: Vertices (a random sample) for the analytic, unshadowed part of the truncation.
ESTIMATE_ANALYTIC_VERTICES = 20000
#: Share of the uniform draw in the subset's sampling probability (the rest is
#: proportional to the bake's own per-vertex variance).
ESTIMATE_UNIFORM_SHARE = 0.3


def _estimate_seed(seed, replicate):
    """A 64-bit seed of replicate r, independent of the bake's own seed streams."""
    return int(sampling.vertex_seeds(int(seed) ^ 0x5EED0E57, np.array([1 << 40 | int(replicate)]))[0])


def estimate_error(estimator, normals, albedo, relit, lighting, lighting_full, noise_std=None,
                   seed=0, vertices=ESTIMATE_VERTICES, replicates=ESTIMATE_REPLICATES,
                   analytic_vertices=ESTIMATE_ANALYTIC_VERTICES, noisy=None):
    """The bake's predicted error against the exact integral, for one object.

    estimator(ids, order, seed) -> (transfer (len(ids), order^2), noise (len(ids), 3)
        white relit standard error or None, rays cast): the bake's own estimator
        (rays, sampler, adaptive rule, leave-out) for the global vertex ids, at any
        order, with its per-vertex randomisation drawn from ``seed``; None for an
        analytic (UNSHADOWED) bake.
    normals (V, 3), albedo (V, 3), relit (V, 3): the object's bake as stored.
    lighting: the bake's (order^2, 3) lighting (deringed); lighting_full: the same
        world at the reference order H (truncation_order), not deringed.
    noise_std: (V, 3) the bake's own per-vertex standard errors (with albedo), or None.
    noisy: (V,) bool, the vertices whose rays disagreed; only those draw the subset
        by their variance (default: wherever noise_std > 0).

    Method (core.error.replicate_error / combine): ``replicates`` independent
    randomisations of the bake's estimator on ``vertices`` random vertices, at
    order H; the spread gives the noise, the mean the truncation carried through
    the shadowed transfer; the analytic transfer over all vertices is the
    control variate of the truncation, the bake's standard errors the ratio
    estimator of the noise.  The subset is drawn (with replacement) with
    probability 0.3 / V + 0.7 x (the vertex's share of the bake's own variance;
    only where its rays disagreed, ``noisy``) and weighted by 1 / probability.
    Measured (tests/test_error_estimate.py, 6 estimate seeds on Suzanne over a
    plane under forest, sunrise and a constant world, orders 3-8, 16-256 rays):
    estimate / error against the exact reference 0.65-1.30.  Returns (estimate {"noise", "truncation", "total"},
    detail {"method", "level", "reference_order", "vertices", "replicates",
    "rays_cast", "seconds"}).
    """
    t0 = time.perf_counter()
    unit, valid = sampling.normalize_normals(normals)
    ids_valid = np.flatnonzero(valid)
    order_full = int(round(np.sqrt(np.asarray(lighting_full).shape[0])))
    albedo = np.broadcast_to(np.asarray(albedo, dtype=np.float64), (len(unit), 3))
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5EED])
    detail = {"method": "analytic", "reference_order": order_full, "vertices": 0,
              "replicates": 0, "rays_cast": 0}
    if not len(ids_valid):
        detail.update(level=0.0, seconds=time.perf_counter() - t0)
        return {"noise": 0.0, "truncation": 0.0, "total": 0.0}, detail
    relit_v = np.asarray(relit, dtype=np.float64)[ids_valid]
    bake_ms = float(np.mean(relit_v ** 2))
    pick = ids_valid
    if len(pick) > analytic_vertices:
        pick = np.sort(rng.choice(ids_valid, size=analytic_vertices, replace=False))
    control_ms = core_error.unshadowed_truncation_ms(unit[pick], lighting, lighting_full, albedo[pick])
    if estimator is None:
        # Analytic bake: the truncation over (a sample of) every vertex is the estimate.
        from ...core.relight import relight
        tu = transfer.unshadowed_transfer(unit[pick], order_full)
        ref_ms = float(np.mean(relight(tu, lighting_full, albedo[pick]).astype(np.float64) ** 2))
        b_ms = float(np.mean(np.maximum(relight(tu[:, :len(lighting)], lighting, albedo[pick]), 0.0)
                             .astype(np.float64) ** 2))
        sub = {"noise": 0.0, "truncation": control_ms, "reference": ref_ms, "bake": b_ms}
        est = core_error.combine(sub, bake_ms)
        detail["vertices"] = int(len(pick))
    else:
        # The subset is drawn with probability growing with the bake's own per-vertex
        # standard error (a defensive mixture with the uniform draw), and weighted by
        # 1 / probability: the vertices that carry the error (shadow edges) are
        # sampled more often, and every vertex keeps a chance.
        std_all = None if noise_std is None else np.nan_to_num(
            np.asarray(noise_std, dtype=np.float64), posinf=0.0)
        q = np.zeros(len(ids_valid))
        if std_all is not None:
            q = (std_all[ids_valid] ** 2).mean(axis=1)
            if noisy is not None:           # vertices whose rays agreed: the uniform share only
                q[~np.asarray(noisy, dtype=bool).reshape(len(unit))[ids_valid]] = 0.0
        uniform = np.full(len(ids_valid), 1.0 / len(ids_valid))
        prob = uniform if q.sum() <= 0 else (ESTIMATE_UNIFORM_SHARE * uniform
                                             + (1.0 - ESTIMATE_UNIFORM_SHARE) * q / q.sum())
        if len(ids_valid) <= int(vertices):
            rows_sel, weights = np.arange(len(ids_valid)), np.ones(len(ids_valid))
        else:
            rows_sel = np.sort(rng.choice(len(ids_valid), size=int(vertices), replace=True, p=prob))
            weights = 1.0 / prob[rows_sel]
        sub_ids = ids_valid[rows_sel]
        reps, noises, rays = [], [], 0
        for r in range(int(replicates)):
            t, nz, cast = estimator(sub_ids, order_full, _estimate_seed(seed, r))
            reps.append(np.asarray(t, dtype=np.float64))
            noises.append(None if nz is None else np.asarray(nz, dtype=np.float64) * albedo[sub_ids])
            rays += int(cast)
        have_std = std_all is not None and all(nz is not None for nz in noises)
        sub = core_error.replicate_error(
            np.stack(reps), lighting, lighting_full, albedo[sub_ids],
            control=transfer.unshadowed_transfer(unit[sub_ids], order_full),
            noise_std=np.stack(noises) if have_std else None, weights=weights)
        std_ms = None
        if have_std:
            std_ms = float(np.mean(std_all[ids_valid] ** 2))
        est = core_error.combine(sub, bake_ms, control_ms, std_ms)
        detail.update(method="replicates", vertices=int(len(sub_ids)),
                      distinct_vertices=int(len(np.unique(sub_ids))), replicates=int(replicates),
                      rays_cast=int(rays))
    level = est.pop("level")
    detail.update(level=level, seconds=time.perf_counter() - t0)
    return est, detail


def estimate_lighting(job, order):
    """The reference lighting of the estimate: the bake's world (suns taken out as
    the bake takes them out) at truncation_order(order), not deringed; cached on
    the job."""
    cache = job.__dict__.setdefault("_estimate_lighting", {})
    suns = getattr(job.settings, "sun_mode", 'OFF')
    key = (int(order), str(suns))
    if key not in cache:
        cache[key] = world_lighting(job.scene, truncation_order(order), 'NONE', suns)[0]
    return cache[key]


def bake_estimator(job, target, tol):
    """The bake's own shadowed estimator, as ``estimate_error`` wants it: the same
    call as the bake's ray loop (BakeJob._adaptive_chunk: bound tests, leave-out,
    adaptive rounds), at any order and seed; the standard error it returns is the
    bake's (noise and what agreeing rays may have missed, in quadrature)."""
    def estimator(ids, order, seed):
        res, _ = job._adaptive_chunk(target, ids, order, seed, tol)
        miss = getattr(res, "miss", None)
        noise = res.noise if miss is None else np.sqrt(res.noise * res.noise + miss * miss)
        return res.transfer, noise, res.rays_cast
    return estimator
