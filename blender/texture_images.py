"""Image Texture nodes of materials, read as Cycles samples them.

The image is read once per bake through the world images' reader
``world_images.image_texels`` (``image.pixels``, alpha premultiplied where Cycles
premultiplies it, colour spaces converted to scene linear), kept in a bounded
cache keyed by the image's name and contents, and sampled per point with
``core.textures.sample``.

Order of interpolation and decoding, as Cycles does it (measured: a Cycles
DIFFUSE COLOR bake of a colour-grid texture matches interpolate-then-decode to
3e-4 on average, decode-then-interpolate is 0.007 off): an 8-bit sRGB image is
interpolated in its code values and the samples are decoded; every other image
(float images, which ``image.pixels`` holds in scene linear, and 8-bit images in
other colour spaces, which Cycles converts when it loads them) is decoded first.

Alpha: with the node's Alpha output unlinked the Color output is the
premultiplied colour; with it linked, Cycles un-premultiplies the sample
(colour / alpha) unless the image is Non-Color, Channel Packed or None.
"""
import hashlib
import os

import numpy as np

from ..core import textures
from . import cache as caches
from . import compat, world_images
from .world_nodes import WorldError

__all__ = ["ImageUnreadable", "read", "sample"]

_CACHE = caches.Cache("texture_images", max_entries=8, max_bytes=1 << 30)


class ImageUnreadable(Exception):
    """The image of an Image Texture node cannot be read (the message says why)."""


class Texels:
    """One image, ready to sample: texels (H, W, 4) float32 rows bottom-up (RGB,
    alpha), and whether samples still need decoding (8-bit sRGB)."""

    def __init__(self, rgba, decode_after):
        self.rgba = rgba
        self.decode_after = decode_after

    @property
    def nbytes(self):
        return self.rgba.nbytes


def _key(image):
    h = hashlib.sha1()
    for part in (image.name, image.source, image.filepath, image.colorspace_settings.name,
                 image.alpha_mode, tuple(image.size), image.is_dirty, image.generated_type,
                 tuple(image.generated_color), image.generated_width, image.generated_height,
                 compat.version()):
        h.update(repr(part).encode())
    if image.packed_file is not None:
        h.update(hashlib.sha1(image.packed_file.data).digest())
    elif image.source == "FILE":
        import bpy
        try:
            st = os.stat(bpy.path.abspath(image.filepath, library=image.library))
            h.update(repr((st.st_mtime_ns, st.st_size)).encode())
        except OSError:
            pass
    return h.hexdigest()


def _srgb_interpolated(image):
    """True where Cycles keeps the 8-bit image sRGB-encoded and decodes after
    interpolating (sRGB into the default Linear Rec.709 working space)."""
    cs = image.colorspace_settings
    return (not image.is_float and cs.name == "sRGB" and not getattr(cs, "is_data", False)
            and world_images.working_space() == "Linear Rec.709")


def read(image):
    """The image's Texels (cached); ImageUnreadable names what is wrong."""
    if image.source not in ("FILE", "GENERATED"):
        raise ImageUnreadable(f"image '{image.name}' is a {image.source} image (only single still "
                              f"images are read)")
    key = None if image.is_dirty else _key(image)
    if key is not None:
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
    decode_after = _srgb_interpolated(image)
    try:
        rgb, alpha, _ = world_images.image_texels(image, decode=not decode_after)
    except WorldError as exc:
        raise ImageUnreadable(str(exc)) from None
    h, w = rgb.shape[:2]
    rgba = np.empty((h, w, 4), dtype=np.float32)
    rgba[..., :3] = rgb[::-1]
    rgba[..., 3] = 1.0 if alpha is None or image.alpha_mode == "NONE" else alpha[::-1]   # None: ignored
    out = Texels(rgba, decode_after)
    if key is not None:
        _CACHE.put(key, out, out.nbytes)
    return out


def sample(node, texels, uv, alpha_linked):
    """(colour (N, 3) scene linear, alpha (N,)) of Image Texture ``node`` at uv (N, 2)."""
    interpolation = node.interpolation.upper()          # Blender's enum: 'Linear', 'Closest', ...
    interpolation = interpolation if interpolation in textures.INTERPOLATIONS else 'LINEAR'
    extension = node.extension if node.extension in textures.EXTENSIONS else 'REPEAT'
    s = textures.sample(texels.rgba, uv, interpolation, extension)
    rgb, alpha = s[:, :3], s[:, 3]
    image = node.image
    if alpha_linked and image.alpha_mode not in ("CHANNEL_PACKED", "NONE") and \
            not getattr(image.colorspace_settings, "is_data", False):
        rgb = np.where((alpha > 0.0)[:, None], rgb / np.where(alpha > 0.0, alpha, 1.0)[:, None], rgb)
    if texels.decode_after:
        rgb = world_images.byte_to_scene_linear(np.clip(rgb, 0.0, 1.0), image).astype(np.float64)
    return rgb, alpha
