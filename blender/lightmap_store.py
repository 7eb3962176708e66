"""Where a texel bake (lightmap) lives in the .blend, and the only code that writes it.

* **Transfer** per baked texel, on a hidden store mesh (``.PRT Lightmap <mesh>``,
  fake user, no object): one loose vertex per baked texel.  The first three
  coefficients are its position (float32); the rest, and the suns' weights, are
  half floats packed two to a 32-bit INT attribute (``.prt_h00``, ``.prt_h01``,
  ...).  Order 5 with one sun: 3 float32 + 23 halves = 60 bytes a texel, 63 MB for
  a 1024 x 1024 map whose every texel is baked (docs/lightmaps.md measures what
  half floats cost: below 1e-3 relative).  A mesh, because Blender saves its
  attributes natively and fast (``foreach_set``), with the file, on every
  platform, and undo restores it; which texel each vertex is, is found again
  from the UV map (core.raster, deterministic), checked by a digest of the UVs.
* **Images**: ``PRT Lightmap <mesh>`` (relit colour) and ``PRT Irradiance <mesh>``
  (the irradiance, for textured materials), linear float RGBA, packed into the
  .blend (OpenEXR, float32) at every bake and relight.
* **Metadata**: the mesh's ID property ``_prt_lightmap`` (JSON): UV map, size,
  margin, order, element count, the UVs' digest, the store's and images' names,
  suns, the last bake's figures.

A bake is written under staging names first (``stage``) and swapped in by
renames (``finish``), so a mesh is either fully written or left as it was;
nothing non-finite is ever stored (``check``).
"""
import json

import numpy as np

from ..core.errors import PRTError

META_KEY = "_prt_lightmap"
FORMAT = 1
STAGE = ".prt_stage "
HALF_PREFIX = ".prt_h"
#: The largest value a half float holds.
HALF_MAX = 65504.0


class LightmapStoreError(PRTError):
    """A lightmap that cannot be stored or read; the message is meant for the user."""


def is_baked(mesh):
    return mesh is not None and META_KEY in mesh


def read_meta(mesh):
    raw = mesh.get(META_KEY) if mesh is not None else None
    if raw is None:
        return None
    try:
        return json.loads(raw)
    except (TypeError, ValueError) as exc:
        raise LightmapStoreError(f"Mesh '{mesh.name}': its lightmap metadata is unreadable ({exc}); "
                                 f"bake it again") from exc


def write_meta(mesh, meta):
    mesh[META_KEY] = json.dumps(meta, sort_keys=True)


def update_meta(mesh, **changes):
    meta = read_meta(mesh)
    meta.update(changes)
    write_meta(mesh, meta)


# --- packing ----------------------------------------------------------------------

def pack(values):
    """(E, k) floats -> (positions (E, 3) float32, ints (E, m) int32): the first three
    columns in float32, the rest as half floats two to an int."""
    values = np.asarray(values, dtype=np.float64)
    e, k = values.shape
    co = np.zeros((e, 3), dtype=np.float32)
    co[:, :min(3, k)] = values[:, :3]
    rest = values[:, 3:].astype(np.float16)
    if rest.shape[1] % 2:
        rest = np.concatenate([rest, np.zeros((e, 1), dtype=np.float16)], axis=1)
    return co, np.ascontiguousarray(rest).view(np.int32).reshape(e, -1)


def unpack(co, ints, k):
    """``pack``'s inverse: (E, k) float32."""
    co = np.asarray(co, dtype=np.float32)
    e = len(co)
    rest = np.ascontiguousarray(ints, dtype=np.int32).view(np.float16).reshape(e, -1)
    return np.concatenate([co[:, :min(3, k)], rest[:, :max(k - 3, 0)].astype(np.float32)], axis=1)


def bytes_per_texel(k):
    """Bytes the store keeps per baked texel for k values."""
    halves = max(k - 3, 0)
    return 12 + 4 * ((halves + 1) // 2)


# --- checks -----------------------------------------------------------------------

def check(mesh, values, images):
    """Raise LightmapStoreError unless everything is finite and fits a half float."""
    values = np.asarray(values)
    if not np.isfinite(values).all():
        raise LightmapStoreError(f"Mesh '{mesh.name}': the lightmap has non-finite values; nothing "
                                 f"was written")
    if values.size and np.abs(values[:, 3:]).max(initial=0.0) > HALF_MAX:
        raise LightmapStoreError(f"Mesh '{mesh.name}': lightmap values beyond {HALF_MAX:g} do not fit "
                                 f"its half floats; nothing was written")
    for img in images:
        if img is not None and not np.isfinite(img).all():
            raise LightmapStoreError(f"Mesh '{mesh.name}': the relit lightmap has non-finite texels; "
                                     f"nothing was written")


# --- images -----------------------------------------------------------------------

def image_names(mesh):
    return f"PRT Lightmap {mesh.name}", f"PRT Irradiance {mesh.name}"


def _rgba(img):
    img = np.asarray(img, dtype=np.float32)
    h, w = img.shape[:2]
    out = np.ones((h, w, 4), dtype=np.float32)
    out[..., :3] = img[..., :3]
    return out


def new_image(name, pixels):
    """A packed linear float image holding ``pixels`` (H, W, 3)."""
    import bpy
    h, w = pixels.shape[:2]
    image = bpy.data.images.new(name, w, h, alpha=False, float_buffer=True)
    image.use_fake_user = True
    try:
        image.colorspace_settings.name = 'Linear Rec.709'
    except TypeError:
        image.colorspace_settings.is_data = True
    set_pixels(image, pixels)
    return image


def set_pixels(image, pixels, pack=True):
    """Write (H, W, 3) linear pixels into ``image`` and pack it (``pack`` False:
    live relighting, whose images ``pack_images`` packs when the file is saved)."""
    image.pixels.foreach_set(_rgba(pixels).ravel())
    image.update()
    if pack:
        image.pack()


def pack_images(meshes):
    """Pack the lightmap images of every lightmap-baked mesh (before a save: live
    relighting writes their pixels without packing)."""
    for mesh in meshes:
        if is_baked(mesh):
            for image in images(mesh):
                if image is not None and (image.is_dirty or image.packed_file is None):
                    image.pack()


def images(mesh, meta=None):
    """(relit image, irradiance image) of a baked mesh (None where missing)."""
    import bpy
    meta = read_meta(mesh) if meta is None else meta
    return tuple(bpy.data.images.get(meta.get(k, "")) for k in ("relit_image", "irradiance_image"))


def write_images(mesh, relit, irradiance, pack=True):
    """A relight's images (H, W, 3), made of checked texels (``check``): into the
    stored images (made again if gone; one resized since is scaled back, so the
    materials that show it keep showing it)."""
    meta = read_meta(mesh)
    names = image_names(mesh)
    found = images(mesh, meta)
    for key, image, pixels, name in zip(("relit_image", "irradiance_image"), found, (relit, irradiance),
                                        names):
        if image is None:
            meta[key] = new_image(name, pixels).name
            continue
        if tuple(image.size) != (pixels.shape[1], pixels.shape[0]):
            image.scale(pixels.shape[1], pixels.shape[0])
        set_pixels(image, pixels, pack)
    write_meta(mesh, meta)


# --- the staged bake --------------------------------------------------------------

def _new_store(name, co, ints):
    import bpy
    store = bpy.data.meshes.new(name)
    store.use_fake_user = True
    store.vertices.add(len(co))
    store.vertices.foreach_set("co", co.ravel())
    for c in range(ints.shape[1]):
        attr = store.attributes.new(f"{HALF_PREFIX}{c:02d}", 'INT', 'POINT')
        attr.data.foreach_set("value", np.ascontiguousarray(ints[:, c]))
    return store


def stage(mesh, values, relit, irradiance):
    """Write a bake under staging names: (store mesh, relit image, irradiance image).
    ``values`` (E, k): the transfer, then the suns' weights; ``relit`` None: the
    lightmap goes into a shared atlas (blender/lightmap_atlas.py), no images of its
    own (the two are then None)."""
    check(mesh, values, (relit, irradiance))
    co, ints = pack(values)
    made = []
    try:
        made.append(_new_store(f"{STAGE}store {mesh.name}", co, ints))
        if relit is None:
            return made + [None, None]
        made.append(new_image(f"{STAGE}relit {mesh.name}", relit))
        made.append(new_image(f"{STAGE}irradiance {mesh.name}", irradiance))
    except BaseException:
        discard(made)
        raise
    return made


def discard(staged):
    """Remove what ``stage`` made."""
    import bpy
    for idb in (i for i in staged if i is not None):
        collection = bpy.data.meshes if isinstance(idb, bpy.types.Mesh) else bpy.data.images
        collection.remove(idb)


def _remove_stored(mesh, meta):
    import bpy
    if meta is None:
        return
    store = bpy.data.meshes.get(meta.get("store", ""))
    if store is not None and store is not mesh:
        bpy.data.meshes.remove(store)
    if meta.get("atlas"):           # shared images: lightmap_atlas.release takes the tile out
        return
    for image in images(mesh, meta):
        if image is not None:
            bpy.data.images.remove(image)


def finish(mesh, staged, meta):
    """Swap a staged bake in: the old store and images go, the staged ones take
    their names, the metadata is written.  Staged images None: an atlas member,
    whose ``meta`` names the atlas's images (an old atlas's images are left to
    lightmap_atlas.release)."""
    old = read_meta(mesh)
    store, relit, irradiance = staged
    if relit is None:
        _remove_stored(mesh, old)
        store.name = f".PRT Lightmap {mesh.name}"
        write_meta(mesh, dict(meta, format=FORMAT, store=store.name, display='RELIT'))
        return
    if old is not None and not old.get("atlas"):    # materials wired to the old images show the new ones
        for image, new in zip(images(mesh, old), (relit, irradiance)):
            if image is not None:
                image.user_remap(new)
    _remove_stored(mesh, old)
    store.name = f".PRT Lightmap {mesh.name}"
    relit.name, irradiance.name = image_names(mesh)
    meta = dict(meta, format=FORMAT, store=store.name, relit_image=relit.name,
                irradiance_image=irradiance.name, display='RELIT')
    write_meta(mesh, meta)


def read_values(mesh, meta=None):
    """(E, k) float32: the stored transfer and suns' weights of a baked mesh."""
    import bpy
    meta = read_meta(mesh) if meta is None else meta
    store = bpy.data.meshes.get(meta.get("store", ""))
    k = int(meta["values"])
    if store is None or len(store.vertices) != int(meta["elements"]):
        raise LightmapStoreError(f"Mesh '{mesh.name}': its lightmap's stored transfer is missing or "
                                 f"damaged; bake it again")
    e = len(store.vertices)
    co = np.empty(e * 3, dtype=np.float32)
    store.vertices.foreach_get("co", co)
    m = (max(k - 3, 0) + 1) // 2
    ints = np.empty((m, e), dtype=np.int32)
    for c in range(m):
        attr = store.attributes.get(f"{HALF_PREFIX}{c:02d}")
        if attr is None:
            raise LightmapStoreError(f"Mesh '{mesh.name}': its lightmap's stored transfer is damaged; "
                                     f"bake it again")
        attr.data.foreach_get("value", ints[c])
    return unpack(co.reshape(e, 3), ints.T, k)


def clear(mesh):
    """Remove the lightmap: its store, images and metadata."""
    meta = read_meta(mesh)
    _remove_stored(mesh, meta)
    if META_KEY in mesh:
        del mesh[META_KEY]
