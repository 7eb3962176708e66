"""Bake and relight jobs: core numerics fed by the adapters, written by storage.

A BakeJob computes everything in memory, step by step (so a modal operator can
draw progress and cancel between steps), and touches no mesh until commit().
Operators and the CLI both drive it.
"""
import time
from dataclasses import dataclass

import numpy as np

from ...core import error as core_error
from ...core import interreflection
from ...core import relight as core_relight
from ...core import sampling, transfer
from ...core.sh import MAX_ORDER, check_order
from . import geometry, materials, storage, world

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
        if self.mode in RAY_MODES and not 1 <= int(self.rays) <= MAX_RAYS:
            raise BakeInputError(f"Rays per vertex must be between 1 and {MAX_RAYS}, got {self.rays}")
        if self.mode == 'INTERREFLECTED' and not 0 <= int(self.bounces) <= interreflection.MAX_BOUNCES:
            raise BakeInputError(f"Bounces must be between 0 and {interreflection.MAX_BOUNCES}, "
                                 f"got {self.bounces}")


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
        if s.mode == 'INTERREFLECTED':
            yield from self._bounce_phase(targets)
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
        self._time("rays", t0, obj)

        t0 = time.perf_counter()
        relit = core_relight.relight(coeffs, self.lighting, albedo).astype(np.float64)
        relit, clamped = core_relight.clamp_negative(relit)
        self._time("relight", t0, obj)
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
            for c0 in range(0, ids_all.size, s.chunk):
                ids = ids_all[c0:c0 + s.chunk]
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
            yield 1.0, f"bounce light: bounce {b + 1} of {s.bounces}"
            t1 = time.perf_counter()
            prev = interreflection.gather(g, prev)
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
            res["meta"] = {"channels": int(channels), "bounces": int(s.bounces)}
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
        for res in self.results.values():
            try:
                storage.check_writable(res["object"].data, res["transfer"], res["relit"])
            except storage.StorageError as exc:
                raise BakeInputError(str(exc)) from exc
        s = self.settings
        for res in self.results.values():
            obj = res["object"]
            t0 = time.perf_counter()
            shared = {k: self.seconds[k] for k in ("world", "bvh_build") if k in self.seconds}
            last = dict(res["report"], seconds={**shared, **self.object_seconds.get(obj.name, {})})
            meta = {"order": s.order, "mode": s.mode, "rays": res["report"]["rays"], "seed": s.seed,
                    "dering": s.dering, "object": obj.name, "last_bake": _jsonable(last),
                    **res.get("meta", {})}
            storage.write_bake(obj.data, res["transfer"], res["relit"], meta)
            storage.show(obj.data, 'RELIT')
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
        return {"objects": objs, "seconds": {k: round(v, 6) for k, v in self.seconds.items()},
                "world": _jsonable(self.world_info)}


GATHER_RAY_BATCH = 256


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
    order = max(int(meta.get("order") or np.sqrt(t.shape[1] // stored_channels(meta)))
                for _, t, meta in baked)
    t0 = time.perf_counter()
    lighting, info = world_lighting(scene, order, dering)
    t_world = time.perf_counter() - t0
    out = []
    writes = []
    for obj, t, meta in baked:
        t0 = time.perf_counter()
        albedo, _ = materials.vertex_albedo(obj, obj.data)
        relit, clamped = core_relight.clamp_negative(relight_stored(t, meta, lighting, albedo))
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
