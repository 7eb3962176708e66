"""Texel bakes (``target`` IMAGE) inside a BakeJob: each object's UV map (and the
``PRT Lightmap`` UV map where it has none fit), its texels as bake elements
(blender/texel_target.py), the memory a bake needs, and the staged commit of
the lightmap store and images (blender/lightmap_store.py).

The passes (shadowed, suns, the estimate, early stop) run on the texel targets
unchanged; this module is only where they are made and where their results go.
"""
import os

import numpy as np

from ..core import dilate, raster
from ..core import sun as core_sun
from ..blender import atlas_nodes, lightmap_atlas, lightmap_store, lightmap_uv, texel_target
from . import lightmap_atlases
from . import suns as sun_shadows
from .errors import BakeInputError
from .settings import megabytes

#: Texels of margin around each UV island (Cycles' bake margin default).
MARGIN = 16
#: Working bytes per baked texel beside its coefficients (positions, normals,
#: noise, relit, albedo, estimate, images ...), measured on the 512 px floor.
TEXEL_BYTES = 640
#: Bytes per image pixel of the rasterisation and the margin.
PIXEL_BYTES = 56
#: A bake may use at most this fraction of the machine's memory.
MEMORY_SHARE = 0.5


def applies(settings):
    return str(settings.target).upper() == 'IMAGE'


def is_texel(res):
    return getattr(res.placement, "domain", None) == 'TEXEL'


def physical_memory():
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 16 * 2 ** 30


def needed_bytes(texels, pixels, order):
    """Working memory of a texel bake: per texel its coefficients (float64, with
    the round buffers) and the rest, per pixel the raster and margin."""
    n = order * order
    return int(texels * (n * 8 * 3 + TEXEL_BYTES) + pixels * PIXEL_BYTES)


def image_size(settings, obj, mesh, uv_map):
    """The lightmap side of ``obj``: ``image_size``, or with ``texel_density`` (texels
    per metre) the power of two that gives its surface that density on UV map
    ``uv_map`` (the UV area it covers), between 16 and ``image_size``."""
    density = float(settings.texel_density)
    if density <= 0 or uv_map is None or mesh.uv_layers.get(uv_map) is None:
        return int(settings.image_size)
    uv = lightmap_uv.triangle_uvs(mesh, uv_map)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    uv_area = float(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() / 2.0)
    world_area = texel_target.world_area(obj, mesh)
    if uv_area <= 0 or world_area <= 0:
        return int(settings.image_size)
    want = density * np.sqrt(world_area / uv_area)
    size = 1 << int(np.ceil(np.log2(max(want, 16.0))))
    return int(min(size, int(settings.image_size)))


def check_memory(job, obj, mesh, uv_map, size=None):
    """A clear error when the bake of ``obj`` would not fit in memory (how much it
    needs); ``uv_map`` None: the whole image counted as covered."""
    s = job.settings
    size = int(s.image_size) if size is None else int(size)
    area = 1.0
    if uv_map is not None and mesh.uv_layers.get(uv_map) is not None:
        uv = lightmap_uv.triangle_uvs(mesh, uv_map)
        e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        area = min(float(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() / 2.0), 1.0)
    texels = area * size * size
    order = 16 if s.auto_order else int(s.order)
    need = needed_bytes(texels, size * size, order)
    have = physical_memory()
    if need > MEMORY_SHARE * have:
        raise BakeInputError(
            f"'{obj.name}': a {size} x {size} lightmap at order {order} needs about {megabytes(need)} "
            f"of memory ({int(texels):,} texels), more than half of this machine's {megabytes(have)}: "
            f"choose a smaller Image Size")


def choose_uvs(job):
    """Before the scene is read: each object's UV map (notes where PRT Lightmap was
    made), and the memory check.  Returns {object name: (uv map, note)}."""
    s = job.settings
    out = {}
    try:
        for obj in job.objects:
            mesh = texel_target.evaluated_mesh(obj, job.context.evaluated_depsgraph_get())
            guess = s.uv_map or lightmap_uv.render_uv(mesh)
            check_memory(job, obj, mesh, guess)
            # overlaps looked for at the size the lightmap will have (texel density: a
            # small prop's 32 px, not Image Size: 400 props' checks took minutes)
            uv_map, note = lightmap_uv.choose(obj, s.uv_map, image_size(s, obj, mesh, guess), evaluated=mesh)
            mesh = texel_target.evaluated_mesh(obj, job.context.evaluated_depsgraph_get())
            size = image_size(s, obj, mesh, uv_map)
            check_memory(job, obj, mesh, uv_map, size)
            out[obj.name] = (uv_map, note, size)
    except lightmap_uv.LightmapUVError as exc:
        raise BakeInputError(str(exc)) from exc
    return out


def targets(job, uvs):
    """The TexelTarget of each object (overlaps left after Lightmap Pack refused)."""
    out = []
    for obj in job.objects:
        uv_map, note, size = uvs[obj.name]
        try:
            target = texel_target.texel_target(job.geometry, obj, uv_map, size)
        except lightmap_uv.LightmapUVError as exc:
            raise BakeInputError(str(exc)) from exc
        if target.raster.overlap:
            raise BakeInputError(f"'{obj.name}': UV map '{uv_map}' still overlaps as the modifiers "
                                 f"give it ({target.raster.overlap} texels; a Mirror or Array "
                                 f"modifier stacks UVs): apply the modifier or unwrap by hand")
        target.note = note
        out.append(target)
    return out


def report_entry(target):
    """What the report says about a texel bake's image."""
    r = target.raster
    entry = {"uv_map": target.uv_map, "image_size": int(target.size), "texels": int(len(r.pixels)),
             "coverage": round(len(r.pixels) / float(target.size * target.size), 6),
             "zero_area_uv_triangles": int(r.degenerate), "triangles_outside_uv_range": int(r.outside),
             "margin": MARGIN}
    if getattr(target, "note", None):
        entry["lightmap_warnings"] = [target.note]
    return entry


def sun_values(res, suns):
    """The suns' weights (E, S) to store (core.sun.sun_weights), or (E, 0)."""
    if res.sun is None or not suns:
        return np.zeros((len(res.transfer), 0))
    vis, normals = res.sun
    return core_sun.sun_weights(normals, [s.direction for s in suns], vis).T


def images(target, res):
    """(relit, irradiance) (size, size, 3) float32 with the island margin."""
    source = dilate.source_map(raster.image_mask(target.raster), MARGIN)
    return (dilate.fill(res.relit, target.raster.pixels, source),
            dilate.fill(res.irradiance, target.raster.pixels, source))


class Staged(dict):
    """{name: (staged store and images, value count)} of a bake's lightmaps, and
    ``plan`` (lightmap_atlases.Plan) with ``atlas_images`` its staged atlases."""
    plan = None
    atlas_images = ()


def stage(job, results, targets_by_name):
    """Stage every texel result's store and images (atlas members: their atlases'
    images, lightmap_atlases.py); a Staged."""
    staged = Staged()
    sizes = {r.name: int(targets_by_name[r.name].size) for r in results}
    staged.plan = lightmap_atlases.plan(job.settings, results, sizes, MARGIN // 2)
    tiles = {}
    try:
        for res in results:
            target = targets_by_name[res.name]
            values = np.concatenate([res.transfer, sun_values(res, job.suns if res.sun else [])], axis=1)
            relit, irradiance = images(target, res)
            mesh = res.object.data
            if res.name in staged.plan.where:       # into an atlas: no images of its own
                lightmap_store.check(mesh, np.zeros((0, 3)), (relit, irradiance))
                tiles[res.name] = (relit, irradiance)
                relit = irradiance = None
            staged[res.name] = (lightmap_store.stage(mesh, values, relit, irradiance), values.shape[1])
        staged.atlas_images = lightmap_atlases.stage(staged.plan, tiles)
    except BaseException:
        discard(staged)
        raise
    return staged


def discard(staged):
    for made, _ in staged.values():
        lightmap_store.discard(made)
    lightmap_store.discard(getattr(staged, "atlas_images", ()))


def finish_all(job, results, staged, meta_of):
    """Swap every staged lightmap in: the atlases first, then each object
    (``meta_of(res)``: the job's metadata of its bake)."""
    names = lightmap_atlases.finish(staged.plan) if staged.plan is not None else {}
    for res in results:
        at = staged.plan.where.get(res.name) if staged.plan is not None else None
        if at is not None and "lightmap" in res.report:     # the report names the atlas
            res.report["lightmap"]["atlas"] = dict(at, image=names[res.name][0])
        finish(job, res, staged[res.name], meta_of(res), at, names.get(res.name))


def finish(job, res, staged, meta, at=None, atlas_names=None):
    """Swap one staged texel bake in (meta: the job's metadata of the bake; ``at``
    its atlas entry and ``atlas_names`` the atlas's images, None: its own images).
    An object that left an atlas has its old rectangle there cleared."""
    target = job.texel_targets[res.name]
    made, values = staged
    mesh = res.object.data
    old = lightmap_store.read_meta(mesh) if lightmap_store.is_baked(mesh) else None
    stored_suns = sun_shadows.stored_suns(res.meta) if res.sun is not None else None
    meta = dict(meta, uv_map=target.uv_map, size=int(target.size), margin=MARGIN,
                elements=int(target.vertex_count), values=int(values),
                coefficients=int(res.transfer.shape[1]), sun_values=int(values - res.transfer.shape[1]),
                uv_digest=target.texels.digest, stored_suns=len(stored_suns[2]) if stored_suns else 0)
    if at is not None:
        meta.update(atlas=at, relit_image=atlas_names[0], irradiance_image=atlas_names[1])
    lightmap_store.finish(mesh, made, meta)
    was = lightmap_atlas.placement(old)
    if was is not None and (at is None or old.get("relit_image") != atlas_names[0]
                            or (was["x"], was["y"]) != (at["x"], at["y"])):
        lightmap_atlas.release(mesh, old)
    lightmap_atlas.set_rectangle(mesh)
    atlas_nodes.point_materials(res.object, *lightmap_store.images(mesh))
