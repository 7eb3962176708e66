"""Lightmaps (texel bakes, docs/lightmaps.md) in the real-time export (docs/export.md).

A lightmap-baked object goes into ``scene.glb`` relightable, and lit for engines
that know nothing of PRT:

* **The transfer as data textures**, in a file beside ``scene.glb``
  (``scene.lightmap<i>.bin``, named in the object's glTF node ``extras.prt``):
  ``blocks`` images of ``size`` x ``size`` RGBA half floats (IEEE binary16,
  little-endian), one after the other, rows from the top (glTF's UV v = 0, so the
  mesh's TEXCOORD_0 addresses them as it addresses any glTF image).  Block k holds
  coefficients 4k..4k+3 (zero past the last); the last block holds the albedo
  (RGB) and the coverage (A: 1 on a baked texel or its island margin, 0 where no
  texel is).  glTF 2.0 has no float textures, so these are plain binary files; the
  viewer loads them as three.js DataTextures (RGBA16F, bilinear, clamped).  Half
  floats are what the .blend stores (blender/lightmap_store.py) except the first
  three coefficients (float32 there): relit, below 1e-3 relative.  Each pixel is
  the texel the lightmap's image shows there (the island margin included), so
  bilinear filtering never reads an unbaked texel, as in Blender's own image.
* **The relit lightmap** (what Blender's relight writes, under the lighting the
  export holds) as the baseColorTexture of an unlit material (KHR_materials_unlit),
  8-bit sRGB (Blender's Standard view), on the lightmap's UV map.

Sun-aware lightmaps are refused (one clear error): their stored sun weights hold
the baked direction's cosine, which a turned sun would need apart.  The
lightmap is read through lightmap_store's public readers only (``read_lightmap``
is the one place that reads it).
"""
import os

import numpy as np

from ..core import dilate, raster
from ..core import relight as core_relight
from ..blender import gltf_export, lightmap_store, texel_target
from . import suns as sun_shadows
from .errors import BakeInputError

DATA_NAME = "scene.lightmap{}.bin"
DATA_LAYOUT = ("RGBA float16 little-endian, blocks x size x size x 4, rows from the top (glTF v = 0); "
               "block k: coefficients 4k..4k+3; last block: albedo RGB, A = coverage")


def baked(objects):
    """The lightmap-baked meshes of ``objects``."""
    return [o for o in objects if o.type == 'MESH' and lightmap_store.is_baked(o.data)]


def read_meta(obj):
    return lightmap_store.read_meta(obj.data)


class Lightmap:
    """What the export reads of one object's lightmap: ``meta``, ``transfer`` (E, n)
    float32 per baked texel, ``albedo`` (E, 3) per texel, ``elements`` (size x size,)
    the texel each pixel shows (rows bottom-up, -1: none), ``uv_map``, ``size``."""

    def __init__(self, meta, transfer, albedo, elements):
        self.meta, self.transfer, self.albedo, self.elements = meta, transfer, albedo, elements
        self.uv_map, self.size = meta["uv_map"], int(meta["size"])


def read_lightmap(obj, depsgraph):
    """The Lightmap of a lightmap-baked object (BakeInputError when its UVs changed)."""
    meta = lightmap_store.read_meta(obj.data)
    mesh = texel_target.evaluated_mesh(obj, depsgraph)
    texels = texel_target.read_texels(mesh, meta["uv_map"], int(meta["size"]))
    if texels.digest != meta.get("uv_digest") or len(texels.raster.pixels) != int(meta["elements"]):
        raise BakeInputError(f"'{obj.name}': its UV map '{meta['uv_map']}' or its faces changed since its "
                             f"lightmap was baked; bake it again, then export")
    values = lightmap_store.read_values(obj.data, meta)
    n = int(meta["coefficients"])
    source = dilate.source_map(raster.image_mask(texels.raster), int(meta.get("margin", 0)))
    albedo = texel_target.texel_albedo(obj, mesh, texels)[0]
    return Lightmap(meta, np.ascontiguousarray(values[:, :n], dtype=np.float32), albedo.astype(np.float32),
                    dilate.pixel_elements(texels.raster.pixels, source))


def data_blocks(lightmap, n):
    """(blocks, size, size, 4) float16: the first ``n`` coefficients in blocks of
    four, then the albedo and coverage; rows from the top."""
    size, el = lightmap.size, lightmap.elements
    blocks = (n + 3) // 4
    per_texel = np.zeros((len(lightmap.transfer), 4 * (blocks + 1)), dtype=np.float32)
    per_texel[:, :n] = lightmap.transfer[:, :n]
    per_texel[:, 4 * blocks:4 * blocks + 3] = lightmap.albedo
    per_texel[:, 4 * blocks + 3] = 1.0
    pixels = dilate.gather(per_texel, el).reshape(size, size, blocks + 1, 4)[::-1]
    if not np.isfinite(pixels).all() or np.abs(pixels).max(initial=0.0) > lightmap_store.HALF_MAX:
        raise BakeInputError("a lightmap's transfer does not fit half floats: bake it again")
    return np.ascontiguousarray(pixels.transpose(2, 0, 1, 3)).astype("<f2")


def bytes_per_texel(order):
    """The data file's bytes per lightmap pixel at ``order``: 8 per block of 4."""
    return 8 * ((order * order + 3) // 4 + 1)


def srgb(linear):
    """Blender's Standard view: clipped to 0..1, the sRGB transfer function."""
    c = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)


def relit_pixels(lightmap, lighting, n):
    """(size, size, 3) linear, rows bottom-up: albedo x max(T . L / pi, 0) per
    texel gathered into the image, as lightmap_relight writes it."""
    irradiance = core_relight.relight(lightmap.transfer[:, :n], np.asarray(lighting, np.float32)[:n], 1.0)
    irradiance, _ = core_relight.clamp_negative(irradiance)
    relit = np.asarray(irradiance, dtype=np.float32) * lightmap.albedo
    return dilate.gather(relit, lightmap.elements).reshape(lightmap.size, lightmap.size, 3)


def export_mesh(obj, order, lighting, sun_relight, index, depsgraph):
    """(gltf_export.ExportMesh, extras entry, (file name, float16 blocks)) of one
    lightmap-baked object, ``index``: its data file's number."""
    lightmap = read_lightmap(obj, depsgraph)
    meta = lightmap.meta
    if sun_shadows.stored_suns(meta) is not None and \
            sun_shadows.world_suns(sun_relight.world(sun_relight.lighting_mode(meta))[1]):
        raise BakeInputError(f"'{obj.name}' has a sun-aware lightmap, which export does not write yet: "
                             f"bake its lightmap with Suns Off (the suns in the SH), then export")
    n = min(lightmap.transfer.shape[1], order * order)
    blocks = data_blocks(lightmap, n)
    name = DATA_NAME.format(index)
    info = {"file": name, "size": lightmap.size, "blocks": int(blocks.shape[0]), "coefficients": int(n),
            "order": int(round(np.sqrt(n))), "texcoord": 0, "layout": DATA_LAYOUT,
            "base_color": "the relit lightmap, unlit baseColorTexture (sRGB)"}
    extras = {"name": obj.name, "lightmap": info}
    texture = gltf_export.LightmapTexture(lightmap.uv_map, srgb(relit_pixels(lightmap, lighting, n)), extras)
    entry = {"name": obj.name, "order": info["order"], "baked_order": int(meta.get("order") or 0),
             "mode": meta.get("mode"), "domain": "TEXEL", "items": int(len(lightmap.transfer)),
             "store": "lightmap", "suns": 0, "lightmap": info}
    mesh = gltf_export.ExportMesh(obj, None, 'TEXEL', None, 'TEXEL', lightmap=texture)
    return mesh, entry, (name, blocks)


def write_data(folder, files):
    """Write each (name, blocks) into ``folder``; the paths written."""
    out = []
    for name, blocks in files:
        path = os.path.join(folder, name)
        with open(path, "wb") as f:
            f.write(blocks.tobytes())
        out.append(path)
    return out
