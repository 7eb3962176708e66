"""The bake job: a short driver over the bake's passes, then one transactional
commit.

A BakeJob checks its input, reads the world (lighting.py) and the scene's
geometry, runs the passes (each a generator of (fraction, text), so a modal
operator can draw progress and cancel between steps) and touches no mesh until
commit().  Operators and the CLI both drive it.  The passes, one module each:

    shadowed.transfer_pass   per object: the transfer (analytic, rays, or merged parts)
    denoised.transfer_pass   ... or, with --denoise, half the rays and the filter over the surface
    suns.sun_pass            per object: the suns' shadows and relit part (sun-aware)
    bounces.bounce_pass      all objects together: the bounces (INTERREFLECTED)

Beside them: fingerprint.py (skip-unchanged), parts.py (shares and part files),
estimate.py (the error estimate), results.py (the typed results and reports).
"""
import dataclasses
import time
import uuid

from ..core import adaptive
from ..blender import geometry, linked, progress, rays, storage
from ..blender import targets as mesh_targets
from . import (batches, blas_threads, bounces, denoised, held, lighting, lightmap_job, parts as bake_parts,
               relight_job)
from . import fingerprint as bake_fingerprint
from . import suns as sun_shadows
from .errors import BakeInputError
from .results import JobReport, jsonable
from .settings import AUTO, NO_SHARES_MESSAGE, RAY_MODES

#: The passes run on each object in turn: (job, obj, target, result so far or None,
#: the object's progress.Range of the job) -> generator of (fraction, text) returning
#: the object's ObjectResult.
OBJECT_PASSES = (denoised.transfer_pass, sun_shadows.sun_pass)
#: The passes run over all objects together, after the object passes: (job, targets)
#: -> generator of (fraction of the whole job, text).
SCENE_PASSES = (bounces.bounce_pass,)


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


class BakeJob:
    def __init__(self, context, objects, settings, share=None, parts=None):
        """share: (I, N) to bake only share I of N (``bake --chunk I/N``; no commit,
        see ``write_part``); parts: loaded parts (``parts.read_part``) whose shares
        cover every vertex, merged instead of casting rays (``merge``)."""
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
        self.share = None if share is None else bake_parts.normal_share(share)
        self.parts = parts
        if self.share is not None and self.parts is not None:
            raise BakeInputError("A job either bakes a share or merges parts, not both")
        if (self.share is not None or self.parts is not None) and settings.mode == 'INTERREFLECTED':
            raise BakeInputError(NO_SHARES_MESSAGE)
        # The engine that casts (blender/rays.py); a merge takes the parts' own.
        self.ray_engine = (parts[0][0].get("ray_engine") if parts else None) or rays.resolve(settings.ray_engine)
        self.objects = mesh_objects(objects)
        self.texel_targets = None   # Bake to Image: object name -> TexelTarget (lightmap_job.py)
        check_shared_meshes(self.scene, self.objects)
        for obj in self.objects:
            if len(obj.data.polygons) == 0:
                raise BakeInputError(f"Mesh '{obj.name}' has no faces, so it has no normals to bake")
            if linked.mesh_message(obj):
                raise BakeInputError(linked.mesh_message(obj))
        self.results = {}           # object name -> results.ObjectResult
        self.world_info = None
        self.geometry = None
        self.scene_hash = None      # fingerprint.scene_digest of the geometry, once
        self.estimate_lightings = {}   # lighting.estimate_lighting, per (order, suns)
        self._occluders = None
        self.order_choice = None
        self.cache_hits = {"world_projection": 0}
        self.seconds = {}           # job-wide stages, counted once (world_*, bvh_build)
        self.object_seconds = {}    # per-object stages (rays, relight, attribute_writes)
        self.culled = {}            # per-object rays the box test answered (core.culling), not cast
        self.stops = {}             # per-object early-stop threshold and its detail (early_stop.py)
        self.batches = None         # batches.Batches of the targets: small objects' shared work
        self.committed = False

    def add_seconds(self, stage, t0, obj=None):
        """Count the time since ``t0`` to ``stage``, job-wide or of ``obj``."""
        table = self.seconds if obj is None else self.object_seconds.setdefault(obj.name, {})
        table[stage] = table.get(stage, 0.0) + time.perf_counter() - t0

    def occluder_cells(self):
        """The occluder bound's cells of the scene (core.adaptive), built once."""
        if self._occluders is None:
            t0 = time.perf_counter()
            self._occluders = adaptive.OccluderCells(self.geometry.points)
            self.add_seconds("bound_tree", t0)
        return self._occluders

    def _read_scene(self):
        """The scene's geometry and the job's objects' targets in it (their texels
        for Bake to Image: lightmap_job.py)."""
        uvs = lightmap_job.choose_uvs(self) if lightmap_job.applies(self.settings) else None
        self.geometry = geometry.SceneGeometry.from_depsgraph(self.context.evaluated_depsgraph_get(),
                                                              self.ray_engine)
        if uvs is not None:
            found = lightmap_job.targets(self, uvs)
            self.texel_targets = {t.object_name: t for t in found}
            return found
        return [self.geometry.target(obj) for obj in self.objects]

    # -- the passes -------------------------------------------------------------
    def steps(self):
        """Generator of (fraction, text); the work happens between yields, with
        numpy's OpenBLAS on one thread (blas_threads.py: its spinning threads
        would take cores from the bake's own)."""
        with blas_threads.one_thread():
            yield from self._steps()

    def _steps(self):
        s = self.settings
        yield 0.0, "reading the world"
        if not s.auto_order:
            lighting.read_world(self, s.order)
        t0 = time.perf_counter()
        targets = self._read_scene()
        self.batches = batches.Batches(targets)
        if s.mode in RAY_MODES:
            self.geometry.rays  # built here, so "bvh_build" times it (UNSHADOWED needs none)
        self.add_seconds("bvh_build", t0)
        if s.auto_order:
            yield 0.0, "choosing the order"
            lighting.choose_order(self, targets)
        whole = progress.Range()
        total = sum(t.vertex_count for t in targets) or 1
        done = 0
        for k, (obj, target) in enumerate(zip(self.objects, targets)):   # each object its share of the job
            with whole.range(done / total, (done + target.vertex_count) / total) as span:
                yield span.at(0.0), f"baking '{obj.name}'"
                res = None
                for run_pass in OBJECT_PASSES:
                    res = yield from run_pass(self, obj, target, res, span)
                res.placement = target.placement        # per vertex, per corner or evaluated items
                res.report.update(mesh_targets.report_entry(obj, target))
                if self.texel_targets is not None:
                    res.report["lightmap"] = lightmap_job.report_entry(target)
            self.results[obj.name] = held.keep_for_commit(self, res)   # float32 until the commit
            done += target.vertex_count
            target = res = None
            held.let_go(self, targets, k)       # the targets no later pass reads
        for run_pass in SCENE_PASSES:
            yield from run_pass(self, targets)
        targets = None
        self.release_scene()
        yield 1.0, "done"

    def release_scene(self):
        """Every pass done: let go of what only the passes read (the ray engine, the
        occluder cells, the scene's geometry and the bake targets; issue 24: at 961k
        vertices the commit's peak fell from 1,122 to 676 MB over the meshes), so the
        commit does not hold it beside the attributes it stages.  The report's figures of it stay.  Bake to Image
        keeps it: its commit reads the texel targets."""
        if self.texel_targets is not None or self.geometry is None:
            return
        self._occluders = None
        geometry.release(self.geometry)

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
            lighting.read_world(self, s.order)
        targets = self._read_scene()
        if s.auto_order:
            lighting.choose_order(self, targets)
        return all(bake_fingerprint.matches(obj, bake_fingerprint.bake_fingerprint(self, target))
                   for obj, target in zip(self.objects, targets))

    def run(self, shown=None):
        """Synchronous path (background mode, CLI, scripts); ``shown``: a
        progress.Progress (or Range) to show the steps in."""
        (shown or progress.Range()).follow(self.steps())
        return self.commit()

    # -- commit ------------------------------------------------------------------
    def commit(self):
        """Write every object's bake; validates all of them before writing any."""
        if self.share is not None:
            raise BakeInputError("A share of a bake (--chunk) is written with write_part, not committed")
        texels = [r for r in self.results.values() if lightmap_job.is_texel(r)]
        results = [r for r in self.results.values() if not lightmap_job.is_texel(r)]
        colors = {}         # what prt_relit / prt_irradiance get: (relit, irradiance, domain)
        for res in results:
            colors[res.name], res.report["albedo_warnings"] = mesh_targets.stored_colors(
                res.object, res.placement, res.irradiance)
            storage.check_writable(res.object.data, res.transfer, colors[res.name][0], res.sun,
                                   *colors[res.name][1:], placement=res.placement)
        # Every object's new attributes first, under staging names: a failure
        # there (memory, Ctrl-C) removes them all again, so no mesh changes.
        staged = {}
        staged_maps = {}
        try:
            staged_maps = lightmap_job.stage(self, texels, self.texel_targets or {})
            for res in results:
                if not res.skipped:
                    t0 = time.perf_counter()
                    staged[res.name] = storage.stage_bake(res.object.data, res.transfer, colors[res.name][0],
                                                          res.sun, *colors[res.name][1:],
                                                          placement=res.placement)
                    self.add_seconds("attribute_writes", t0, res.object)
        except BaseException:
            lightmap_job.discard(staged_maps)
            for res in results:
                if res.name in staged:
                    storage.discard_staged(res.object.data)
            raise
        lightmap_job.finish_all(self, texels, staged_maps, self._meta)
        for res in results:
            t0 = time.perf_counter()
            if res.skipped:
                # Unchanged since the stored bake: only the relit colours are new.
                storage.write_relit(res.object.data, *colors[res.name], placement=res.placement)
                if res.sun_changed:          # the suns moved since (bake/suns.py)
                    storage.write_sun(res.object.data, *(res.placement.to_items(a) for a in res.sun))
                    storage.update_meta(res.object.data, sun=res.meta["sun"])
            else:
                meta = self._meta(res)
                storage.finish_bake(res.object.data, staged[res.name], meta)
                relight_job.remember_transfer(res.object.data, meta["bake_id"],
                                              res.placement.to_items(res.transfer))
            storage.show(res.object.data, 'RELIT')
            self.add_seconds("attribute_writes", t0, res.object)
        self.committed = True
        return self.report()

    def _meta(self, res):
        """The stored metadata of a new bake of ``res``."""
        s = self.settings
        shared = {k: self.seconds[k] for k in ("world", "bvh_build") if k in self.seconds}
        last = dict(res.report, seconds={**shared, **self.object_seconds.get(res.name, {})})
        return {"order": s.order, "mode": s.mode, "rays": res.report["rays"], "seed": s.seed,
                "dering": s.dering, "object": res.name, "last_bake": jsonable(last),
                "order_requested": self.order_requested, "noise_target": s.noise_target,
                "bake_fingerprint": res.fingerprint, "bake_id": uuid.uuid4().hex, **res.meta}

    def report(self):
        """The job's report (results.JobReport) as its JSON dict."""
        objs = []
        for res in self.results.values():
            entry = dict(res.report)
            own = self.object_seconds.get(entry["name"], {})
            entry["seconds"] = {k: round(v, 6) for k, v in own.items()}
            objs.append(entry)
        return JobReport(objects=objs, seconds=self.seconds, world=self.world_info,
                         cache_hits=self.cache_hits, order_choice=self.order_choice,
                         auto_order=self.order_requested == AUTO,
                         nonfinite_vertices=getattr(self.geometry, "left_out", None),
                         ray_engine=self.engine_info()).as_dict()

    def engine_info(self):
        """The report's "ray_engine": the setting, the engine that ran and its threads."""
        return {"setting": str(self.settings.ray_engine).upper(), "engine": self.ray_engine,
                "threads": self.geometry.engine_threads if self.geometry is not None else None}

    # -- chunks (bake --chunk I/N --chunk-out PART) ------------------------------
    def write_part(self, path):
        """Write this share (``bake --chunk I/N --chunk-out PATH``); returns the header."""
        header, arrays = bake_parts.job_part(self)
        bake_parts.write_part(path, header, arrays)
        return header
