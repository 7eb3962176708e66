"""Relighting baked meshes from their stored transfer (the Relight operator, the
CLI's relight, live relight): the transfer kept in memory between relights
(cached_transfer) and the relight itself (relight_objects, SunRelight for the
suns' part).  Not to be confused with core/relight.py (the numerics) or
operators/relight.py (the operator)."""
import time

import numpy as np

from ..core import interreflection
from ..core import relight as core_relight
from ..core import sun as core_sun
from ..blender import cache, geometry, rays, storage, targets, topology, world
from . import lightmap_relight
from . import suns as sun_shadows
from .errors import BakeInputError
from .results import jsonable, report_warnings


# --- the transfer kept in memory between relights --------------------------------

#: Bytes of transfer kept at most (oldest entries dropped first).
TRANSFER_CACHE_BYTES = 1 << 30
#: mesh pointer -> (bake_id, counts, float32 transfer as stored); see cached_transfer.
_TRANSFER_CACHE = cache.Cache("relight transfers", max_bytes=TRANSFER_CACHE_BYTES)


def _mesh_counts(mesh):
    """Counts and a CRC of the corner vertices and edges (topology.topology_signature):
    a topology edit that keeps every count (an edge rotation, a vertex sort)
    changes it too, so a cached transfer is never used for another topology."""
    return topology.topology_signature(mesh)


def remember_transfer(mesh, bake_id, transfer_values):
    t32 = np.array(transfer_values, dtype=np.float32)
    t32.setflags(write=False)
    _TRANSFER_CACHE.put(mesh.as_pointer(), (bake_id, _mesh_counts(mesh), t32), size=t32.nbytes)


def cached_transfer(mesh, obj=None):
    """(transfer (V, n) float32 read-only, meta, cache hit) of a baked mesh.

    A relight reads the transfer from the mesh once (storage.read_transfer, which
    checks the topology fingerprint) and then keeps it in memory, keyed by the
    mesh's pointer; an entry is used only while the mesh's metadata carries the
    same ``bake_id`` (every bake writes a new one, undo restores the old one) and
    its topology signature (counts, corner vertices, edges) is unchanged, so any
    topology edit makes the next relight do the full check and refuse.  With
    ``obj``, an evaluated bake (modifiers that change the topology) is also checked
    against what the modifiers give now (targets.check_evaluated).
    """
    if obj is not None:
        targets.check_evaluated(obj, storage.read_meta(mesh))
    meta = storage.read_meta(mesh)
    entry = _TRANSFER_CACHE.get(mesh.as_pointer())
    if (meta is not None and entry is not None and meta.get("bake_id") is not None
            and entry[0] == meta.get("bake_id") and entry[1] == _mesh_counts(mesh)
            and meta.get("format_version") in storage.READABLE_VERSIONS):
        return entry[2], meta, True
    t, meta = storage.read_transfer(mesh)
    if meta.get("bake_id") is not None:
        remember_transfer(mesh, meta["bake_id"], t)
    return t, meta, False


# --- relighting ---------------------------------------------------------------------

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
    objects = list(objects)
    maps = lightmap_relight.baked(objects)         # lightmaps (Bake to Image)
    baked = []
    hits = 0
    for obj in objects:
        if obj.type != 'MESH' or not storage.is_baked(obj.data):
            continue
        t, meta, hit = cached_transfer(obj.data, obj)
        hits += hit
        baked.append((obj, t, meta))
    if not baked and not maps:
        raise BakeInputError("No baked mesh among the objects: bake first")
    order = max([int(meta.get("order") or np.sqrt(t.shape[1] // stored_channels(meta)))
                 for _, t, meta in baked] + lightmap_relight.orders(maps))
    t0 = time.perf_counter()
    sun_relight = SunRelight(scene, order, dering)
    # The plain lighting, unless every object is sun-aware (each uses its sun mode's).
    modes = {SunRelight.lighting_mode(meta) for _, _, meta in baked}
    lighting, info = sun_relight.world(modes.pop() if len(modes) == 1 else 'OFF')
    t_world = time.perf_counter() - t0
    out = []
    writes = []
    for obj, t, meta in baked:
        t0 = time.perf_counter()
        lig, sun_add, sun_entry = sun_relight.prepare(obj, meta, lighting, 1.0)
        irradiance, clamped = core_relight.clamp_negative(relight_stored(t, meta, lig, 1.0) + sun_add)
        colors, warnings = targets.item_colors(obj, meta, irradiance)
        storage.check_colors(obj.data, *colors)        # every object valid before any write
        writes.append((obj, colors))
        out.append({"name": obj.name, "vertices": len(obj.data.vertices), "items": len(irradiance),
                    "domain": meta.get("domain", 'POINT'), "order": meta["order"],
                    "mode": meta["mode"], "clamped_values": int(clamped), "albedo_warnings": warnings,
                    "seconds": {"world": t_world, "relight": time.perf_counter() - t0}})
        if sun_entry is not None:
            out[-1]["suns"] = sun_entry
    out += lightmap_relight.relight(maps, None, sun_relight)
    for (obj, colors), entry in zip(writes, out):
        t0 = time.perf_counter()
        storage.write_relit(obj.data, *colors)
        sun_relight.write(obj)
        entry["seconds"]["attribute_writes"] = time.perf_counter() - t0
    rep = {"objects": out, "world": jsonable(info),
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

    def world(self, mode):
        """(lighting, info) of the world with the suns of ``mode`` taken out, read once."""
        if mode not in self._lighting:
            self._lighting[mode] = world.world_lighting(self.scene, self.order, dering=self.dering, suns=mode)
        return self._lighting[mode]

    @staticmethod
    def lighting_mode(meta):
        """The sun mode whose residual lighting relights this bake ('OFF': plain)."""
        stored = sun_shadows.stored_suns(meta)
        return 'OFF' if stored is None or stored_channels(meta) != 1 else stored[0]

    def _target(self, obj, meta):
        import bpy
        try:
            if self._geometry is None:
                # The engine the bake cast with (bit-identical sun rays), where it runs here.
                engine = rays.resolve_or_auto((meta.get("last_bake") or {}).get("ray_engine") or 'AUTO')
                self._geometry = geometry.SceneGeometry.from_depsgraph(
                    bpy.context.evaluated_depsgraph_get(), engine)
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
        lig, info = self.world(mode)
        current = sun_shadows.world_suns(info)
        entry = {"mode": mode, "suns": sun_shadows.describe(current), "visibility": "none",
                 "sun_rays_cast": 0}
        if not current:
            return lig, 0.0, entry
        key = _sun_key(meta, rays, current)
        found = _SUN_WEIGHTS.get(obj.data.as_pointer())
        if found is not None and found[0] == key:          # the same suns over the same bake
            entry["visibility"] = "stored"
            return lig, core_sun.sun_colour(found[1], [s.power for s in current], albedo), entry
        vis = sun_shadows.reuse_visibility(obj.data, meta, current, rays)
        normals = None
        if vis is not None:
            try:
                normals = storage.read_sun(obj.data, len(current))[1].astype(np.float64)
            except storage.StorageError:
                vis = None
        if vis is None:
            t0 = time.perf_counter()
            target = self._target(obj, meta)
            spread = target.placement.to_items          # per element -> per stored item
            normals = spread(target.normals)
            cast = 0
            if meta.get("mode") == 'UNSHADOWED':
                vis = spread(sun_shadows.unshadowed_visibility(target, current))
            else:
                vis, cast = _generator_value(sun_shadows.cast_visibility(
                    target, current, rays, int(meta.get("seed", 0))))
                vis = spread(vis)
            storage.check_sun(obj.data, (vis, normals))
            self.pending[obj.name] = (vis, normals, sun_shadows.meta_entry(mode, rays, current, meta.get("mode")))
            entry.update(visibility="re-cast", sun_rays_cast=int(cast),
                         seconds=round(time.perf_counter() - t0, 6))
        else:
            entry["visibility"] = "stored"
        weights = core_sun.sun_weights(normals, [s.direction for s in current], vis, np.float32)
        if obj.name in self.pending:                # re-cast: kept once written
            self.pending[obj.name] += (key, weights)
        else:
            _remember_sun_weights(obj.data, key, weights)
        return lig, core_sun.sun_colour(weights, [s.power for s in current], albedo), entry

    def write(self, obj):
        if obj.name in self.pending:
            vis, normals, entry, key, weights = self.pending.pop(obj.name)
            storage.write_sun(obj.data, vis, normals)
            storage.update_meta(obj.data, sun=entry)
            _remember_sun_weights(obj.data, key, weights)


#: mesh pointer -> (key, sun weights (V, S) float32, core.sun.sun_weights): what a
#: relight needs of a sun-aware bake while its suns stay put, without reading the
#: sun attributes again (the key: bake id, sun rays, the suns' directions and radii).
_SUN_WEIGHTS = cache.Cache("sun weights", max_entries=64, max_bytes=TRANSFER_CACHE_BYTES // 4)


def _sun_key(meta, rays, suns):
    return (meta.get("bake_id"), int(rays),
            tuple((tuple(float(x) for x in s.direction), float(s.radius)) for s in suns))


def _remember_sun_weights(mesh, key, weights):
    weights.setflags(write=False)
    _SUN_WEIGHTS.put(mesh.as_pointer(), (key, weights), size=weights.nbytes)


def _generator_value(gen):
    """Run a generator to its end; its return value."""
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value
