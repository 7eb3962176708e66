"""The bake job: core numerics fed by the adapters, written by storage.

A BakeJob computes everything in memory, step by step (so a modal operator can
draw progress and cancel between steps), and touches no mesh until commit().
Operators and the CLI both drive it.  Here too: the settings (BakeSettings,
MODES), BakeInputError and the report helpers.  Beside it, one idea each:
parts.py (chunked bakes: shares and part files), estimate.py (the bake's error
estimate), relight_job.py (the transfer cache and relighting).  Those import
from here; this module imports them inside the methods that use them, so no
import cycle.
"""
import dataclasses
import hashlib
import json
import time
import uuid
from dataclasses import dataclass

import numpy as np

from ..core import adaptive
from ..core import interreflection
from ..core import relight as core_relight
from ..core import parallel, sampling, stopping, transfer
from ..core.sh import MAX_ORDER, check_order
from ..blender import geometry, materials, rays, storage, world
from . import suns as sun_shadows
from ..core import sun as core_sun

MODES = ('UNSHADOWED', 'SHADOWED', 'INTERREFLECTED')
RAY_MODES = ('SHADOWED', 'INTERREFLECTED')      # modes that cast rays
MAX_RAYS = 65536
NO_SHARES_MESSAGE = ("Chunked bakes (--chunk, --workers, merge) support SHADOWED and UNSHADOWED "
                     "only: bounce light needs the whole scene's transfer")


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
    ray_engine: str = 'AUTO'    # 'AUTO' (Embree where embreex imports), 'BVHTREE' or 'EMBREE'
    early_stop: bool = True     # a vertex stops casting once more rays would not change its
    #                             error under any test world (core.stopping; --rays stays the cap)

    @property
    def auto_order(self):
        return isinstance(self.order, str) and self.order.upper() == AUTO

    def validate(self, vertices=None):
        """Raise BakeInputError for any bad setting; ``vertices`` (the selection's
        vertex count, if known) puts the memory an over-large order would need in
        the message in total, not only per vertex."""
        if self.mode not in MODES:
            raise BakeInputError(f"Unknown bake mode '{self.mode}'; use one of {', '.join(MODES)}")
        try:
            rays.resolve(self.ray_engine)
        except rays.RayEngineError as exc:
            raise BakeInputError(str(exc)) from exc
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
        from . import parts as bake_parts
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
        self.share = None if share is None else bake_parts._normal_share(share)
        self.parts = parts
        if self.share is not None and self.parts is not None:
            raise BakeInputError("A job either bakes a share or merges parts, not both")
        if (self.share is not None or self.parts is not None) and settings.mode == 'INTERREFLECTED':
            raise BakeInputError(NO_SHARES_MESSAGE)
        # The engine that casts (blender/rays.py); a merge takes the parts' own.
        self.ray_engine = (parts[0][0].get("ray_engine") or rays.resolve(settings.ray_engine)
                           if parts else rays.resolve(settings.ray_engine))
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
        self.culled = {}            # per-object rays the box test answered (core.culling), not cast
        self._stops = {}            # per-object early-stop threshold and its detail (early_stop.py)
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
            geo = geometry.SceneGeometry.from_depsgraph(depsgraph, self.ray_engine)
            targets = [geo.target(obj) for obj in self.objects]
        except geometry.GeometryError as exc:
            raise BakeInputError(str(exc)) from exc
        if s.mode in RAY_MODES:
            geo.rays            # built here, so "bvh_build" times it (UNSHADOWED needs none)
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
                        leave_out=bool(s.leave_out), ray_batch=int(s.ray_batch),
                        ray_engine=self.ray_engine, early_stop=bool(s.early_stop))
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
        from . import relight_job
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
        relit = relight_job.relight_stored(stored, meta, self.lighting, albedo).astype(np.float64)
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
            geo = geometry.SceneGeometry.from_depsgraph(self.context.evaluated_depsgraph_get(),
                                                        self.ray_engine)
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
        from . import parts
        if self.share is None:
            return np.arange(nv)
        index = [o.name for o in self.objects].index(obj.name)
        offset = sum(-(-len(o.data.vertices) // parts.SHARE_BLOCK) for o in self.objects[:index])
        return parts.share_ids(nv, self.share[0], self.share[1], offset)

    def _adaptive_chunk(self, target, ids, order, seed, tol):
        """The shadowed transfer of vertices ``ids`` of ``target``: the exact
        open-hemisphere test, the occluder bound and ray culling against object
        boxes (leave-out), then adaptive rounds (core.adaptive).  Returns
        (AdaptiveResult, seconds of bound tests)."""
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
        occluded_for = lambda rows: target.occlusion(ids[rows], cull=s.leave_out)     # noqa: E731
        tau = self._stop_threshold(target)
        if tau is not None:         # only the rays the error needs (core.stopping)
            res = stopping.nested_transfer(target.normals[ids], order, s.rays, occluded_for, ids, seed, tau,
                                           self.lighting, first=stopping.first_round(s.rays, s.first_rays),
                                           open_mask=mask, ray_batch=s.ray_batch)
            return res, t_bound
        res = adaptive.adaptive_transfer(
            target.normals[ids], order, s.rays, occluded_for, ids, seed,
            self.lighting, tol, first=s.first_rays, open_mask=mask, occluded_bound=bound,
            ray_batch=s.ray_batch)
        return res, t_bound

    def _prepare_threads(self, target):
        """How many threads bake ``target``'s chunks: the engine's (1 for the
        BVHTree, which holds the GIL). What the chunks share and build on first
        use is built here first."""
        threads = int(getattr(self.geometry.rays, "threads", 1))
        if threads > 1:
            self.geometry.cull
            target.may_hit_own_faces()
            if self.settings.leave_out:
                self._occluder_cells()
        self._stop_threshold(target)
        return threads

    def _stop_threshold(self, target):
        """The early-stop threshold of ``target`` (bake/early_stop.py), once per
        object, or None when this bake casts every ray."""
        from . import early_stop
        if not early_stop.applies(self.settings):
            return None
        found = self._stops.get(target.object_name)
        if found is None:
            cells = self._occluder_cells() if self.settings.leave_out else None
            found = self._stops[target.object_name] = early_stop.threshold(target, self.settings, cells)
        return found[0]

    def _bake_target(self, obj, target, done, total):
        from . import estimate as error_estimate, parts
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
            parts._merge_parts(self.parts, obj.name, fingerprint, s.order,
                               (coeffs, noise, miss, per_vertex, open_, valid))
        elif s.mode == 'UNSHADOWED':
            coeffs[ids_all] = transfer.unshadowed_transfer(normals[ids_all], s.order)
            valid[ids_all] = sampling.normalize_normals(normals[ids_all])[1]
        else:
            t_bound = 0.0
            culled0 = target.culled_count
            # At most about STEP_RAYS rays between two yields, so the modal bake keeps
            # the UI responsive at any ray count (results do not depend on the step).
            step = max(1, min(int(s.chunk), STEP_RAYS // max(1, int(s.rays))))
            starts = range(0, len(ids_all), step)
            # Chunks in threads where the engine lets go of the GIL (Embree); the
            # results are a thread's, in order (core.parallel).
            workers = self._prepare_threads(target)
            chunks = parallel.ordered_map(
                lambda a: self._adaptive_chunk(target, ids_all[a:a + step], s.order, s.seed, tol),
                starts, workers)
            for start, (res, tb) in zip(starts, chunks):
                ids = ids_all[start:start + step]
                t_bound += tb
                coeffs[ids], noise[ids], per_vertex[ids] = res.transfer, res.noise, res.rays
                miss[ids], open_[ids], valid[ids] = res.miss, res.open, res.valid
                yield (done + (start + len(ids)) * nv / max(len(ids_all), 1)) / total, \
                    f"baking '{obj.name}'"
            self.object_seconds.setdefault(obj.name, {})["bound_test"] = t_bound
            self.culled[obj.name] = target.culled_count - culled0
        self._time("rays", t0, obj)
        stats = _leave_out_stats(per_vertex[ids_all], open_[ids_all], valid[ids_all], s, tol)
        if self.parts is not None:
            self.culled[obj.name] = sum(int(o.get("rays_culled", 0)) for h, _ in self.parts
                                        for o in h["objects"] if o["name"] == obj.name)
        stats["leave_out"]["rays_culled"] = int(self.culled.get(obj.name, 0))
        if obj.name in self._stops:
            stats["early_stop"] = self._stops[obj.name][1]
        # The estimate's Monte Carlo part: the noise and what agreeing rays may have
        # missed (core.adaptive.adaptive_transfer), per vertex.
        noise_std = np.sqrt(noise * noise + miss * miss) * albedo if s.mode in RAY_MODES else None
        if self.share is not None:
            # A share draws its own stratum of the error estimate, in parallel with the
            # other shares (estimate.draw_replicates); the merge joins the draws.
            draw = None
            if s.mode in RAY_MODES:
                t0 = time.perf_counter()
                lighting_full = error_estimate.estimate_lighting(self, s.order)
                all_valid = sampling.normalize_normals(normals)[1]
                rng = np.random.default_rng([int(s.seed) & 0xFFFFFFFF, 0x5EED, *self.share[0], self.share[1]])
                draw = error_estimate.draw_replicates(
                    error_estimate.bake_estimator(self, target, tol), normals, albedo, noise_std,
                    noise.max(axis=1) > 0, s.seed, rng, ids_all[all_valid[ids_all]],
                    error_estimate.share_count(all_valid, ids_all), int(round(np.sqrt(len(lighting_full)))))
                self._time("error_estimate", t0, obj)
            return {"object": obj, "share": True, "ids": ids_all, "transfer": coeffs[ids_all],
                    "noise": noise[ids_all], "miss": miss[ids_all], "rays": per_vertex[ids_all],
                    "open": open_[ids_all],
                    "valid": valid[ids_all], "fingerprint": fingerprint, "estimate_draw": draw,
                    "report": {"name": obj.name, "vertices": nv, "order": s.order, "mode": s.mode,
                               "share_vertices": int(len(ids_all)), **stats}}

        t0 = time.perf_counter()
        relit = core_relight.relight(coeffs, self.lighting, albedo).astype(np.float64)
        relit, clamped = core_relight.clamp_negative(relit)
        self._time("relight", t0, obj)
        t0 = time.perf_counter()
        estimate, estimate_detail = error_estimate.estimate_error(
            error_estimate.bake_estimator(self, target, tol) if s.mode in RAY_MODES else None, normals, albedo,
            relit, self.lighting, error_estimate.estimate_lighting(self, s.order), noise_std, seed=s.seed,
            noisy=noise.max(axis=1) > 0,
            draws=None if self.parts is None else parts.estimate_draws(self.parts, obj.name))
        if s.mode == 'INTERREFLECTED':
            estimate_detail["covers"] = "direct light only (before the bounces)"
        self._time("error_estimate", t0, obj)
        report = {
            "name": obj.name, "vertices": nv, "order": s.order, "mode": s.mode,
            "rays": s.rays if s.mode in RAY_MODES else 0,
            "ray_engine": self.ray_engine if s.mode in RAY_MODES else None,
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
                    parts.append(_gather_hits(target, off + ids, ids, dirs, tri, loc,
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
                "gather_rays": int(gather_rays), "gather_rays_culled": int(gather_culled),
                "gather_hits": int(g.rays), "gather_entries": g.nnz,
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
        from . import relight_job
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
            relight_job._remember_transfer(obj.data, meta["bake_id"], res["transfer"])
            self._time("attribute_writes", t0, obj)
        self.committed = True
        return self.report()

    def engine_info(self):
        """The report's "ray_engine": the setting, the engine that ran and its threads."""
        engine = getattr(self.geometry, "_rays", None)
        return {"setting": str(self.settings.ray_engine).upper(), "engine": self.ray_engine,
                "threads": int(getattr(engine, "threads", 1)) if engine is not None else None}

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
               "ray_engine": self.engine_info(),
               "world": _jsonable(self.world_info), "cache_hits": dict(self.cache_hits)}
        if self.order_requested == AUTO:
            rep["order_choice"] = self.order_choice
        rep["warnings"] = report_warnings(rep)
        return rep

    # -- chunks (bake --chunk I/N --chunk-out PART) -----------------------------
    def part(self):
        """This share's results as a part: (header dict, {name: numpy array})."""
        from . import parts
        if self.share is None:
            raise BakeInputError("Only a share of a bake (--chunk I/N) makes a part")
        s = self.settings
        header = {"format": parts.PART_FORMAT, "version": parts.PART_VERSION,
                  "chunk": parts.format_chunk(*self.share), "shares": list(self.share[0]),
                  "count": self.share[1],
                  "blend": parts._blend_path(), "objects": [], "settings": parts._settings_dict(s, self.order_requested),
                  "order": s.order, "order_choice": self.order_choice, "ray_engine": self.ray_engine,
                  "seconds": {k: round(v, 6) for k, v in self.seconds.items()}}
        arrays = {}
        for k, res in enumerate(self.results.values()):
            rep = res["report"]
            header["objects"].append({"name": rep["name"], "vertices": rep["vertices"],
                                      "fingerprint": res["fingerprint"], "rays_cast": rep["rays_cast"],
                                      "rays_culled": int(self.culled.get(rep["name"], 0)),
                                      "estimate_rays": int((res.get("estimate_draw") or {}).get("rays", 0)),
                                      "seconds": {a: round(b, 6) for a, b in
                                                  self.object_seconds.get(rep["name"], {}).items()}})
            for key in ("ids",) + parts.PER_VERTEX_ARRAYS:
                arrays[f"{key}_{k}"] = np.asarray(res[key])
            draw = res.get("estimate_draw")
            if draw is not None:
                for key in ("ids", "weights", "reps", "noises"):
                    if draw[key] is not None:
                        arrays[f"est_{key}_{k}"] = np.asarray(draw[key])
        return header, arrays

    def write_part(self, path):
        """Write this share (``bake --chunk I/N --chunk-out PATH``); returns the header."""
        from . import parts
        header, arrays = self.part()
        parts.write_part(path, header, arrays)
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
