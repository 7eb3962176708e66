"""Relighting lightmaps (texel bakes) from their stored transfer: prt.relight and
live relighting write each object's relit and irradiance images.

Per object, kept in memory between relights (keyed by the mesh, checked against
its bake id and its UVs' digest): the transfer (E, n) float32, the suns'
weights, the albedo per texel and the pixel -> texel map with the island margin
(core.dilate).  A relight is then one (E, n) x (n, 3) product, the suns' part, a
gather into the image and one image write.  Suns that moved since the bake are
cast again from the texels (blender/texel_target.py), kept in memory.
"""
import time

import numpy as np

from ..core import dilate, raster
from ..core import relight as core_relight
from ..core import sun as core_sun
from ..blender import cache, lightmap_atlas, lightmap_store, stored_meta, texel_target
from . import stale as stale_bakes
from . import suns as sun_shadows

_ENTRIES = cache.Cache("lightmap relights", max_bytes=1 << 30)


class Entry:
    """What a relight of one lightmap needs (see the module doc)."""

    def __init__(self, meta, values, texels, albedo, elements):
        self.meta = meta
        self.bake_id = meta.get("bake_id")
        n = int(meta["coefficients"])
        self.transfer = np.ascontiguousarray(values[:, :n], dtype=np.float32)
        self.weights = np.ascontiguousarray(values[:, n:].T, dtype=np.float32)    # (S, E)
        self.texels = texels
        self.albedo = albedo.astype(np.float32)
        self.elements = elements            # (P,) the texel each pixel shows, -1: none
        self.recast = None                  # (sun key, weights) cast again for moved suns
        self.nbytes = self.transfer.nbytes + self.weights.nbytes + self.albedo.nbytes + elements.nbytes


def baked(objects):
    return [o for o in objects if o.type == 'MESH' and lightmap_store.is_baked(o.data)]


def orders(objects):
    """The SH orders the lightmaps of ``objects`` were baked at (live reads them on
    every depsgraph update: the decoded metadata is cached; an unreadable one is
    left out here and skipped as stale by entry)."""
    out = []
    for o in objects:
        try:
            out.append(int(stored_meta.read_lightmap_meta_shared(o.data)["order"]))
        except (lightmap_store.LightmapStoreError, KeyError, TypeError, ValueError):
            continue
    return out


def entry(obj, depsgraph, fresh_albedo=False):
    """The Entry of a lightmap-baked object; stale.NeedsRebake when its UVs or faces
    changed, or its stored lightmap is unreadable (the reason in an artist's words)."""
    try:
        meta = stored_meta.read_lightmap_meta_shared(obj.data)
    except lightmap_store.LightmapStoreError:
        raise stale_bakes.NeedsRebake(obj.name, "its lightmap metadata is unreadable") from None
    mesh = texel_target.evaluated_mesh(obj, depsgraph)
    if mesh.uv_layers.get(meta['uv_map']) is None:
        raise stale_bakes.NeedsRebake(obj.name, f"its UV map '{meta['uv_map']}' is gone (renamed or "
                                                f"deleted since its lightmap was baked)")
    stale = stale_bakes.NeedsRebake(obj.name, stale_bakes.lightmap_changed(meta['uv_map']))
    found = _ENTRIES.get(obj.data.as_pointer())
    if found is not None and found.bake_id == meta.get("bake_id") and found.bake_id is not None:
        if texel_target.read_texels(mesh, meta["uv_map"], int(meta["size"]), True) != meta.get("uv_digest"):
            raise stale
        if fresh_albedo:
            found.albedo = texel_target.texel_albedo(obj, mesh, found.texels)[0].astype(np.float32)
        return found
    # Not in memory: the UVs read once, for the digest and the raster both.
    texels = texel_target.read_texels(mesh, meta["uv_map"], int(meta["size"]))
    if texels.digest != meta.get("uv_digest") or len(texels.raster.pixels) != int(meta["elements"]):
        raise stale
    try:
        values = lightmap_store.read_values(obj.data, meta)
    except lightmap_store.LightmapStoreError:
        raise stale_bakes.NeedsRebake(obj.name, "its lightmap's stored transfer is missing or "
                                                "damaged") from None
    source = dilate.source_map(raster.image_mask(texels.raster), int(meta.get("margin", 0)))
    made = Entry(meta, values, texels, texel_target.texel_albedo(obj, mesh, texels)[0],
                 dilate.pixel_elements(texels.raster.pixels, source))
    return _ENTRIES.put(obj.data.as_pointer(), made, size=made.nbytes)


def sun_part(obj, found, current, sun_relight):
    """(E, 3) the suns' irradiance of the current suns (0.0 without), and how."""
    stored = sun_shadows.stored_suns(found.meta)
    if stored is None or not current:
        return 0.0, "none"
    mode, rays, old = stored
    powers = [s.power for s in current]
    if found.weights.shape[0] == len(current) and sun_shadows.same_suns(old, current):
        return core_sun.sun_colour(found.weights, powers, 1.0), "stored"
    key = tuple((tuple(s.direction), float(s.radius)) for s in current)
    if found.recast is None or found.recast[0] != key:
        meta = found.meta
        target = texel_target.scene_texel_target(obj, meta["uv_map"], int(meta["size"]))
        if meta.get("mode") == 'UNSHADOWED':
            vis = sun_shadows.unshadowed_visibility(target, current)
        else:
            gen = sun_shadows.cast_visibility(target, current, rays, int(meta.get("seed", 0)))
            while True:
                try:
                    next(gen)
                except StopIteration as stop:
                    vis = stop.value[0]
                    break
        found.recast = (key, core_sun.sun_weights(target.normals, [s.direction for s in current], vis,
                                                  np.float32))
    return core_sun.sun_colour(found.recast[1], powers, 1.0), "re-cast"


def images(found, irradiance):
    """(relit, irradiance) (size, size, 3) float32 images of per-texel irradiance."""
    size = int(found.meta["size"])
    relit = irradiance * found.albedo
    return (dilate.gather(relit, found.elements).reshape(size, size, 3),
            dilate.gather(irradiance, found.elements).reshape(size, size, 3))


def relight(objects, depsgraph, sun_relight, fresh_albedo=True, pack=True, found=None):
    """Relight the lightmaps of ``objects`` (every one checked before any image is
    written); ``sun_relight``: the relight's relight_job.SunRelight (the world per
    sun mode, read once); ``pack`` False: the images are packed when the file is
    saved (live relighting); ``found``: object name -> Entry already loaded (entry).
    Returns the report entries."""
    pending, out = [], []
    found_entries = found or {}
    for obj in objects:
        t0 = time.perf_counter()
        found = found_entries.get(obj.name) or entry(obj, depsgraph, fresh_albedo)
        lighting, info = sun_relight.world(sun_relight.lighting_mode(found.meta))
        current = sun_shadows.world_suns(info)
        suns, how = sun_part(obj, found, current, sun_relight)
        irradiance = core_relight.relight(found.transfer, lighting.astype(np.float32), 1.0)
        irradiance, clamped = core_relight.clamp_negative(irradiance + suns)
        irradiance = irradiance.astype(np.float32, copy=False)
        lightmap_store.check(obj.data, np.zeros((0, 3)), (irradiance, found.albedo))
        relit, irr = images(found, irradiance)
        pending.append((obj, relit, irr))
        out.append({"name": obj.name, "target": "IMAGE", "texels": int(len(found.transfer)),
                    "image_size": int(found.meta["size"]), "order": found.meta.get("order"),
                    "mode": found.meta.get("mode"), "clamped_values": int(clamped),
                    "suns": {"visibility": how},
                    "seconds": {"relight": time.perf_counter() - t0}})
    groups, shared = {}, []          # atlases: each image written once, with all its tiles
    for (obj, relit, irr), rep in zip(pending, out):
        t0 = time.perf_counter()
        meta = lightmap_store.read_meta(obj.data)
        at = lightmap_atlas.placement(meta)
        if at is None:
            lightmap_store.write_images(obj.data, relit, irr, pack)
            rep["seconds"]["image_writes"] = time.perf_counter() - t0
            continue
        key = (meta["relit_image"], meta["irradiance_image"], int(at["width"]), int(at["height"]))
        groups.setdefault(key, []).append((relit, irr, at))
        rep["atlas"] = meta["relit_image"]
        shared.append(rep)
    t0 = time.perf_counter()
    lightmap_atlas.write_tiles(groups, pack)
    for rep in shared:          # the atlas writes' time shared out over their tiles
        rep["seconds"]["image_writes"] = (time.perf_counter() - t0) / len(shared)
    return out
