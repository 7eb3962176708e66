"""Lightmap atlases in the .blend: small objects' lightmaps in shared images.

An atlas member keeps everything of its own lightmap (blender/lightmap_store.py:
the store mesh, the metadata ``_prt_lightmap``, its UV map untouched); only its
images are shared.  Its metadata names the atlas images (``relit_image``,
``irradiance_image``) and its rectangle, ``atlas`` = {x, y, width, height,
gutter}: the tile's lower-left texel in the atlas and the atlas's size
(core/atlas.py).

The render finds the rectangle through two custom properties of the *mesh*,
``_prt_atlas_scale`` (su, sv, 1) and ``_prt_atlas_offset`` (u, v, 0), which an
Attribute node of type Object reads (Cycles and Eevee look an object's data's
custom properties up too): the lightmap's own UVs, clamped to 0..1, times the
scale plus the offset (blender/atlas_nodes.py).  A lightmap of its own has
the identity (1, 1, 1) and (0, 0, 0), so every lightmap material is wired alike
and a material shared by objects of one atlas shows each its own rectangle.

Atlas images: ``PRT Atlas <k>`` (relit) and ``PRT Atlas Irradiance <k>``, linear
float, packed.  Which meshes are an atlas's members is read from the meshes'
metadata (``members``), never stored twice.
"""
import numpy as np

from ..core import atlas as core_atlas
from . import lightmap_store

SCALE_KEY = "_prt_atlas_scale"
OFFSET_KEY = "_prt_atlas_offset"
PREFIX = "PRT Atlas"


def placement(meta):
    """The ``atlas`` entry of a lightmap's metadata, or None for an image of its own."""
    return (meta or {}).get("atlas") or None


def set_rectangle(mesh, meta=None):
    """Write the rectangle properties the render reads (identity without an atlas)."""
    meta = lightmap_store.read_meta(mesh) if meta is None else meta
    at = placement(meta)
    if at is None:
        scale, offset = (1.0, 1.0), (0.0, 0.0)
    else:
        scale, offset = core_atlas.transform(int(meta["size"]), at["x"], at["y"], at["width"], at["height"])
    mesh[SCALE_KEY] = (float(scale[0]), float(scale[1]), 1.0)
    mesh[OFFSET_KEY] = (float(offset[0]), float(offset[1]), 0.0)


def remove_rectangle(mesh):
    for key in (SCALE_KEY, OFFSET_KEY):
        if key in mesh:
            del mesh[key]


def new_names():
    """(relit, irradiance) names of a new atlas: the lowest k neither name is taken."""
    import bpy
    k = 1
    while f"{PREFIX} {k}" in bpy.data.images or f"{PREFIX} Irradiance {k}" in bpy.data.images:
        k += 1
    return f"{PREFIX} {k}", f"{PREFIX} Irradiance {k}"


def members(image_name, skip=None):
    """The meshes whose lightmap lives in the atlas image named ``image_name``."""
    import bpy
    out = []
    for mesh in bpy.data.meshes:
        if mesh is skip or not lightmap_store.is_baked(mesh):
            continue
        meta = lightmap_store.read_meta(mesh)
        if placement(meta) and image_name in (meta.get("relit_image"), meta.get("irradiance_image")):
            out.append(mesh)
    return out


def read_pixels(image):
    """(H, W, 3) float32 of an image's pixels (rows from v = 0)."""
    w, h = image.size
    px = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[..., :3].copy()


def paste_tiles(pixels, tiles):
    """Paste [(tile (s, s, 3), atlas entry)] into ``pixels`` (H, W, 3); in place."""
    for tile, at in tiles:
        core_atlas.paste(pixels, tile, int(at["x"]), int(at["y"]), int(at["gutter"]))
    return pixels


def write_tiles(groups, pack=True):
    """A relight's atlas writes, each atlas image once: ``groups`` {(relit name,
    irradiance name, width, height): [(relit tile, irradiance tile, atlas entry)]}.  The
    other members' texels stay as they were."""
    import bpy
    for (relit_name, irr_name, width, height), tiles in groups.items():
        for name, k in ((relit_name, 0), (irr_name, 1)):
            image = bpy.data.images.get(name)
            if image is None or tuple(image.size) != (width, height):     # gone: made again, blank
                if image is not None:
                    image.name = f"{name} (old)"
                image = lightmap_store.new_image(name, np.zeros((height, width, 3), np.float32))
                image.name = name
            pixels = paste_tiles(read_pixels(image), [(t[k], t[2]) for t in tiles])
            lightmap_store.set_pixels(image, pixels, pack)


def release(mesh, meta=None):
    """Take ``mesh`` out of its atlas: its tile and gutter set to 0 in both images,
    the others' texels left as they are; an atlas left without members is removed.
    Nothing happens for a lightmap of its own."""
    import bpy
    meta = lightmap_store.read_meta(mesh) if meta is None else meta
    at = placement(meta)
    if at is None:
        return
    names = [meta.get("relit_image"), meta.get("irradiance_image")]
    alone = not members(names[0], skip=mesh)
    for name in names:
        image = bpy.data.images.get(name or "")
        if image is None:
            continue
        if alone:
            bpy.data.images.remove(image)
            continue
        pixels = read_pixels(image)
        if pixels.shape[0] >= at["y"] + int(meta["size"]) + at["gutter"]:
            core_atlas.blank(pixels, int(meta["size"]), int(at["x"]), int(at["y"]), int(at["gutter"]))
            lightmap_store.set_pixels(image, pixels)


def image(name):
    import bpy
    return bpy.data.images.get(name or "")


def stage_image(label, pixels):
    """A staged atlas image (``lightmap_store.discard`` removes it again)."""
    return lightmap_store.new_image(f"{lightmap_store.STAGE}{label}", pixels)


def swap_in(staged, name):
    """The staged image takes ``name``; an image of that name (an atlas re-baked in
    place) is replaced everywhere it is used, then removed."""
    import bpy
    old = bpy.data.images.get(name)
    if old is not None and old is not staged:
        old.user_remap(staged)
        bpy.data.images.remove(old)
    staged.name = name
    return staged.name


def own_pixels(mesh, which=0):
    """(size, size, 3) float32: a lightmap's own texels (``which`` 0 relit, 1
    irradiance), cut out of its atlas for a member; None without the image."""
    meta = lightmap_store.read_meta(mesh)
    found = lightmap_store.images(mesh, meta)[which]
    if found is None:
        return None
    pixels = read_pixels(found)
    at = placement(meta)
    if at is None:
        return pixels
    s = int(meta["size"])
    return pixels[at["y"]:at["y"] + s, at["x"]:at["x"] + s].copy()
