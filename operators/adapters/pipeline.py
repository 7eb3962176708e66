"""Bake and relight jobs: core numerics fed by the adapters, written by storage.

A BakeJob computes everything in memory, step by step (so a modal operator can
draw progress and cancel between steps), and touches no mesh until commit().
Operators and the CLI both drive it.
"""
import time
from dataclasses import dataclass

import numpy as np

from ...core import error as core_error
from ...core import relight as core_relight
from ...core import sampling, transfer
from ...core.sh import MAX_ORDER, check_order
from . import geometry, materials, storage, world

MODES = ('UNSHADOWED', 'SHADOWED')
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

    def validate(self):
        if self.mode not in MODES:
            raise BakeInputError(f"Unknown bake mode '{self.mode}'; use one of {', '.join(MODES)}")
        try:
            check_order(self.order)
        except ValueError as exc:
            n = int(self.order) ** 2 if int(self.order) > 0 else 0
            raise BakeInputError(f"{exc}: order {self.order} needs {n} coefficients per vertex, "
                                 f"{n * 4} bytes stored and {n * 8 * 2} bytes of working memory "
                                 f"per vertex") from exc
        if self.mode == 'SHADOWED' and not 1 <= int(self.rays) <= MAX_RAYS:
            raise BakeInputError(f"Rays per vertex must be between 1 and {MAX_RAYS}, got {self.rays}")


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


def world_lighting(scene, order, dering):
    try:
        return world.world_lighting(scene, order, dering=dering)
    except world.WorldError as exc:
        raise BakeInputError(str(exc)) from exc


def truncation_order(order):
    """Order of the reference projection used to estimate SH truncation."""
    return min(MAX_ORDER, max(2 * order, order + 4))


class BakeJob:
    def __init__(self, context, objects, settings):
        settings.validate()
        self.context = context
        self.scene = context.scene
        self.settings = settings
        self.objects = mesh_objects(objects)
        check_shared_meshes(self.scene, self.objects)
        for obj in self.objects:
            if len(obj.data.polygons) == 0:
                raise BakeInputError(f"Mesh '{obj.name}' has no faces, so it has no normals to bake")
        self.results = {}
        self.world_info = None
        self.seconds = {}
        self.committed = False

    # -- steps -------------------------------------------------------------
    def _time(self, stage, t0):
        self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0

    def steps(self):
        """Generator of (fraction, text); the work happens between yields."""
        s = self.settings
        yield 0.0, "reading the world"
        t0 = time.perf_counter()
        self.lighting, self.world_info = world_lighting(self.scene, s.order, s.dering)
        self.lighting_high, _ = world_lighting(self.scene, truncation_order(s.order), s.dering)
        self._time("world", t0)
        for stage, sec in self.world_info.get("seconds", {}).items():
            self.seconds[f"world_{stage}"] = sec

        t0 = time.perf_counter()
        depsgraph = self.context.evaluated_depsgraph_get()
        try:
            geo = geometry.SceneGeometry.from_depsgraph(depsgraph)
            targets = [geo.target(obj) for obj in self.objects]
        except geometry.GeometryError as exc:
            raise BakeInputError(str(exc)) from exc
        self._time("bvh_build", t0)

        total = sum(t.vertex_count for t in targets) or 1
        done = 0
        for obj, target in zip(self.objects, targets):
            yield done / total, f"baking '{obj.name}'"
            res = yield from self._bake_target(obj, target, done, total)
            self.results[obj.name] = res
            done += target.vertex_count
        yield 1.0, "done"

    def _bake_target(self, obj, target, done, total):
        s = self.settings
        normals = target.normals
        nv = target.vertex_count
        albedo, albedo_notes = materials.vertex_albedo(obj, obj.data)
        t0 = time.perf_counter()
        unshadowed = transfer.unshadowed_transfer(normals, s.order)
        rays_cast = 0
        noise_std = None
        if s.mode == 'UNSHADOWED':
            coeffs = unshadowed
        else:
            coeffs = np.empty_like(unshadowed)
            noise_std = np.zeros((nv, 3))
            seeds = sampling.vertex_seeds(s.seed, np.arange(nv))
            for start in range(0, nv, s.chunk):
                ids = np.arange(start, min(nv, start + s.chunk))
                res = transfer.shadowed_transfer(normals[ids], s.order, s.rays, target.occlusion(ids),
                                                 seeds[ids], lighting=self.lighting)
                coeffs[ids] = res.transfer
                noise_std[ids] = res.relit_std
                rays_cast += res.rays_cast
                yield (done + ids[-1] + 1) / total, f"baking '{obj.name}'"
            noise_std *= albedo
        self._time("rays", t0)

        t0 = time.perf_counter()
        relit = core_relight.relight(coeffs, self.lighting, albedo).astype(np.float64)
        relit, clamped = core_relight.clamp_negative(relit)
        self._time("relight", t0)
        high = truncation_order(s.order)
        full = core_relight.relight(transfer.unshadowed_transfer(normals, high), self.lighting_high, albedo)
        cut = core_relight.relight(unshadowed, self.lighting, albedo)
        estimate = core_error.estimate(relit, noise_std, cut, full)
        rays_requested = nv * s.rays if s.mode == 'SHADOWED' else 0
        return {
            "object": obj, "transfer": coeffs, "relit": relit,
            "report": {
                "name": obj.name, "vertices": nv, "order": s.order, "mode": s.mode,
                "rays": s.rays if s.mode == 'SHADOWED' else 0,
                "rays_cast": int(rays_cast), "rays_skipped": int(max(rays_requested - rays_cast, 0)),
                "clamped_values": int(clamped), "albedo": albedo_notes,
                "error_estimate": estimate,
            },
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
        t0 = time.perf_counter()
        for res in self.results.values():
            try:
                storage.check_writable(res["object"].data, res["transfer"], res["relit"])
            except storage.StorageError as exc:
                raise BakeInputError(str(exc)) from exc
        s = self.settings
        for res in self.results.values():
            obj = res["object"]
            meta = {"order": s.order, "mode": s.mode, "rays": res["report"]["rays"], "seed": s.seed,
                    "dering": s.dering, "object": obj.name, "last_bake": res["report"]}
            storage.write_bake(obj.data, res["transfer"], res["relit"], meta)
            storage.show(obj.data, 'RELIT')
        self._time("attribute_writes", t0)
        self.committed = True
        return self.report()

    def report(self):
        objs = []
        for res in self.results.values():
            entry = dict(res["report"])
            entry["seconds"] = {k: round(v, 6) for k, v in self.seconds.items()}
            objs.append(entry)
        return {"objects": objs, "world": _jsonable(self.world_info)}


def relight_objects(scene, objects, dering='AUTO'):
    """Relight baked objects from their stored transfer and the current world.

    Validates every object before writing any. Returns a report dict.
    """
    baked = []
    for obj in objects:
        if obj.type != 'MESH' or not storage.is_baked(obj.data):
            continue
        try:
            t, meta = storage.read_transfer(obj.data)
        except storage.StorageError as exc:
            raise BakeInputError(str(exc)) from exc
        baked.append((obj, t, meta))
    if not baked:
        raise BakeInputError("No baked mesh among the objects: bake first")
    order = max(int(np.sqrt(t.shape[1])) for _, t, _ in baked)
    t0 = time.perf_counter()
    lighting, info = world_lighting(scene, order, dering)
    t_world = time.perf_counter() - t0
    out = []
    writes = []
    for obj, t, meta in baked:
        t0 = time.perf_counter()
        albedo, _ = materials.vertex_albedo(obj, obj.data)
        relit, clamped = core_relight.clamp_negative(core_relight.relight(t, lighting, albedo))
        writes.append((obj, relit))
        out.append({"name": obj.name, "vertices": len(obj.data.vertices), "order": meta["order"],
                    "mode": meta["mode"], "clamped_values": int(clamped),
                    "seconds": {"world": t_world, "relight": time.perf_counter() - t0}})
    for (obj, relit), entry in zip(writes, out):
        t0 = time.perf_counter()
        storage.write_relit(obj.data, relit)
        entry["seconds"]["attribute_writes"] = time.perf_counter() - t0
    return {"objects": out, "world": _jsonable(info)}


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
