"""World images as Cycles samples them: colour spaces, alpha and the readers.

Colour.  Lighting is returned in Blender's scene-linear working space
(``bpy.data.colorspace.working_space``, Linear Rec.709 by default), which is
what Cycles renders in.  Measured in bpy 5.3:

* float images (EXR, Radiance .hdr, 16-bit PNG, ...): ``image.pixels`` is
  already scene linear; Blender converts from ``colorspace_settings`` at load
  (a 16-bit sRGB PNG of 0.5 reads 0.214; set an EXR to ACEScg and its pixels
  change).
* byte images (8-bit PNG, JPEG, ...): ``image.pixels`` is the stored code value
  / 255, *not* converted (an sRGB PNG of 128 reads 0.50196, Non-Color or not).
  Cycles converts those to scene linear when it samples, so this module does:
  the sRGB piecewise curve (checked against Blender's own conversion of 16-bit
  PNGs), then the primaries' matrix to the working space.
* EXR files read with OpenEXR give the stored values; they are converted from
  the image's colour space by a 3x3 matrix when it is a known linear space,
  otherwise the image goes through Blender's loader, which converts it.

Alpha (the environment texture has no alpha output), measured against Cycles:
Cycles (5.1 and later) multiplies the colour of a Straight image by alpha (byte
images: the code values, floor(c a / 255), before linearising; EXR: the linear
values) and leaves Premultiplied, Channel Packed and None images as stored;
4.2 to 5.0 differ (``compat.cycles_premultiplied_alpha_modes``).  This module
does the same; the count of texels whose alpha is below 1 is recorded.
(Not matched: a non-linear *float* image, e.g. a 16-bit PNG, with Straight or
Premultiplied alpha below 1, where Cycles premultiplies before linearising but
Blender's pixels after.)

Which reader read an image is logged (INFO) by the world reader; a fallback from
OpenEXR to Blender's loader because OpenEXR cannot be imported is a WARNING here
(once per file and session; INFO after that).

``plan_image`` decides how an image is read without reading it (unless its
pixels only exist in memory) and gives the identity a cache can key on;
``image_identity`` is such an identity alone, for any image texture of a
rendered world (world_tree's fingerprint).
"""
import hashlib
import logging
import os

import numpy as np

from ..core import hdri
from . import cache, compat
from .world_nodes import NeedsRender, WorldError, describe

__all__ = ["plan_image", "image_identity", "exr_reader_available", "abspath", "working_space"]

_log = logging.getLogger(__name__)
#: EXR paths already warned about (the warning is given once per file and session).
_FALLBACK_WARNED = cache.Cache("world EXR fallback warnings")

_EXR_MAGIC = b"\x76\x2f\x31\x01"


# --------------------------------------------------------------------------
# Colour spaces

def _srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4
                    ).astype(np.float32)


# Linear spaces: name -> the mathutils.Color method that takes them to scene linear.
_LINEAR_SPACES = {
    "Linear Rec.709": "from_rec709_linear_to_scene_linear",
    "ACEScg": "from_acescg_to_scene_linear",
    "ACES2065-1": "from_aces_to_scene_linear",
    "Linear Rec.2020": "from_rec2020_linear_to_scene_linear",
    "Linear CIE-XYZ D65": "from_xyz_d65_to_scene_linear",
}
# Encoded spaces: name -> (decoding curve, the linear space it decodes to).
_ENCODED_SPACES = {
    "sRGB": (_srgb_to_linear, "Linear Rec.709"),
    "sRGB Encoded AP1": (_srgb_to_linear, "ACEScg"),
    "Gamma 2.2 Encoded Rec.709": (lambda c: np.maximum(c, 0).astype(np.float32) ** 2.2,
                                  "Linear Rec.709"),
}


def working_space():
    import bpy
    cs = getattr(bpy.data, "colorspace", None)
    return getattr(cs, "working_space", "Linear Rec.709") if cs is not None else "Linear Rec.709"


def _to_scene_linear_matrix(space):
    """3x3 M with scene_linear = M @ rgb_in_space, or None if space is unknown."""
    if space in ("scene_linear", working_space()):
        return np.eye(3)
    fn_name = _LINEAR_SPACES.get(space)
    if fn_name is None:
        return None
    import mathutils
    fn = getattr(mathutils.Color, fn_name, None)
    if fn is None:
        return None
    cols = [np.array(fn(mathutils.Color(e)), dtype=np.float64) for e in np.eye(3)]
    M = np.stack(cols, axis=1)
    if np.allclose(M, np.eye(3), atol=1e-6):
        return np.eye(3)
    return M


def _apply_matrix(rgb, M):
    if M is None or np.array_equal(M, np.eye(3)):
        return rgb
    return np.einsum("ij,hwj->hwi", M.astype(np.float32), rgb).astype(np.float32)


def _colorspace(image):
    cs = image.colorspace_settings
    return cs.name, bool(getattr(cs, "is_data", False))


def _byte_to_scene_linear(rgb, image):
    """Code values / 255 of a byte image -> scene linear, as Cycles samples it."""
    name, is_data = _colorspace(image)
    if is_data or name == "Non-Color":
        return rgb
    M = _to_scene_linear_matrix(name)
    if M is not None:
        return _apply_matrix(rgb, M)
    if name in _ENCODED_SPACES:
        curve, prim = _ENCODED_SPACES[name]
        return _apply_matrix(curve(rgb), _to_scene_linear_matrix(prim))
    raise WorldError(
        f"Image '{image.name}' is an 8-bit image in colour space '{name}', which PRT "
        "Lighting cannot convert; use sRGB, Non-Color or a linear float image (EXR/HDR)")


# --------------------------------------------------------------------------
# Image readers

def exr_reader_available():
    """True when OpenEXR can be imported (otherwise EXRs use Blender's loader)."""
    try:
        import OpenEXR  # noqa: F401
    except ImportError:
        return False
    return True


def _read_exr_openexr(path, image):
    """(H, W, 3) float32 scene linear from an EXR file via core.hdri, or None
    when the image's colour space needs Blender's own conversion."""
    name, is_data = _colorspace(image)
    M = np.eye(3) if (is_data or name == "Non-Color") else _to_scene_linear_matrix(name)
    if M is None:
        return None
    try:
        rgb = hdri.read_exr(path)
    except hdri.HDRIError as exc:
        raise WorldError(f"Cannot read EXR '{path}' (image '{image.name}'): {exc}") from None
    return _apply_matrix(np.asarray(rgb, dtype=np.float32), M)


def _blender_pixels(image):
    """(H, W, 3) float32 scene linear, rows top-down, through image.pixels, as
    Cycles samples it, and the number of texels whose alpha is below 1."""
    w, h = (int(x) for x in image.size)
    n = len(image.pixels)
    if w * h == 0 or n == 0 or not image.has_data:
        where = f"file '{abspath(image)}'" if image.source == "FILE" else f"source {image.source}"
        raise WorldError(f"Blender could not load image '{image.name}' ({where})")
    ch = n // (w * h)
    buf = np.empty(n, dtype=np.float32)
    image.pixels.foreach_get(buf)
    px = buf.reshape(h, w, ch)[::-1]            # Blender rows are bottom-up
    if ch >= 3:
        rgb = np.array(px[..., :3])
    else:
        rgb = np.repeat(px[..., :1], 3, axis=2)
    has_alpha = ch in (2, 4)
    alpha_below = int(np.count_nonzero(px[..., -1] < 1.0)) if has_alpha else 0
    premultiplied = compat.cycles_premultiplied_alpha_modes(image.is_float)
    if not image.is_float:
        # Byte pixels are code values / 255.  Cycles premultiplies the stored
        # codes, floor(c * a / 255), *before* linearising (measured), for the
        # alpha modes compat names (Straight; 4.2 to 5.0 Premultiplied too).
        # Blender's pixels of a Premultiplied image come un-premultiplied
        # (c / a), so that is undone first to get the stored codes back.
        if has_alpha and alpha_below and image.alpha_mode in ("STRAIGHT", "PREMUL"):
            a = px[..., -1:]
            if image.alpha_mode == "PREMUL":
                rgb = np.rint(rgb * a * 255.0).astype(np.float32) / 255.0
            if image.alpha_mode in premultiplied:
                c8 = np.rint(rgb * 255.0).astype(np.int32)
                a8 = np.rint(a * 255.0).astype(np.int32)
                rgb = ((c8 * a8) // 255).astype(np.float32) / 255.0
        rgb = _byte_to_scene_linear(rgb, image)
    elif has_alpha and alpha_below and image.alpha_mode == "STRAIGHT" and "STRAIGHT" not in premultiplied:
        # Float pixels are premultiplied scene-linear values, which is what
        # Cycles samples from 5.1 (measured for EXR in every alpha mode); 4.2 to
        # 5.0 render a Straight float image with its stored colour, c = pixel / a
        # (where a is 0 Blender's pixels keep nothing of c; 0 is used).
        a = px[..., -1:]
        rgb = np.where(a > 0.0, rgb / np.where(a > 0.0, a, 1.0), 0.0).astype(np.float32)
    return np.ascontiguousarray(rgb, dtype=np.float32), alpha_below


def abspath(image):
    import bpy
    return os.path.normpath(bpy.path.abspath(image.filepath, library=image.library))


def _is_exr_file(path):
    try:
        with open(path, "rb") as f:
            return f.read(4) == _EXR_MAGIC
    except OSError:
        return False


def plan_image(image, node):
    """Decide how to read the image: returns (key_part, facts, reader_fn).

    reader_fn() -> (rgb, reader, alpha_below).  Nothing heavy is read here
    unless the data only exists in memory (generated or edited images).
    """
    name, is_data = _colorspace(image)
    facts = {"image": image.name, "colorspace": name, "working_space": working_space(),
             "image_source": image.source}
    space_key = (name, is_data, facts["working_space"], image.alpha_mode)
    if image.source not in ("FILE", "GENERATED"):
        raise NeedsRender(
            f"Image '{image.name}' in Environment Texture '{node.name}' is a {image.source} "
            "image, not a single still image")

    def blender():
        rgb, ab = _blender_pixels(image)
        return rgb, "blender", ab

    if image.source == "GENERATED" or image.is_dirty:
        rgb, reader, ab = blender()
        digest = hashlib.sha1(np.ascontiguousarray(rgb).tobytes()).hexdigest()
        facts["filepath"] = abspath(image) if image.filepath else None
        facts["note"] = ("generated image" if image.source == "GENERATED"
                         else "image edited in Blender (unsaved): its pixels are used")
        return ("pixels", image.name, digest, space_key), facts, (lambda: (rgb, reader, ab))

    if image.packed_file is not None:
        data = image.packed_file.data
        facts["filepath"] = image.filepath or None
        facts["packed"] = True
        digest = hashlib.sha1(data).hexdigest()
        return ("packed", digest, space_key), facts, blender

    if not image.filepath:
        raise WorldError(f"Image '{image.name}' (Environment Texture '{node.name}') has no "
                         "file path and is not packed")
    path = abspath(image)
    facts["filepath"] = path
    if not os.path.isfile(path):
        raise WorldError(
            f"The image file '{path}' of image '{image.name}' (Environment Texture "
            f"'{node.name}') does not exist; fix the path or pack the image")
    st = os.stat(path)
    ident = ("file", os.path.realpath(path), st.st_mtime_ns, st.st_size, space_key)
    # core.hdri.read_exr ignores alpha, which is right for Premultiplied,
    # Channel Packed and None; a Straight EXR is multiplied by alpha by Cycles
    # from 5.1 (compat.cycles_premultiplied_alpha_modes).
    if _is_exr_file(path) and image.alpha_mode not in compat.cycles_premultiplied_alpha_modes(True):
        if exr_reader_available():
            def openexr():
                rgb = _read_exr_openexr(path, image)
                if rgb is None:                      # colour space only Blender converts
                    return blender()
                return rgb, "OpenEXR", 0
            return ident + ("OpenEXR",), facts, openexr

        def fallback():
            level = logging.INFO if path in _FALLBACK_WARNED else logging.WARNING
            _FALLBACK_WARNED.put(path, True)
            _log.log(level, "OpenEXR cannot be imported: EXR '%s' is read through Blender's "
                     "image loader", path)
            return blender()
        return ident + ("blender",), facts, fallback
    return ident + ("blender",), facts, blender


def image_identity(image, node):
    """What an image texture's pixels depend on, without reading a file: the
    file (real path, modification time, size), the packed data's hash, the
    generator's settings, or the pixels' hash of an image edited in Blender;
    with its colour space and alpha mode.  A file that does not exist is a
    WorldError naming the image and the node."""
    name, is_data = _colorspace(image)
    space = (name, is_data, working_space(), image.alpha_mode, image.source)
    if image.is_dirty:
        n = len(image.pixels)
        buf = np.empty(n, dtype=np.float32)
        if n:
            image.pixels.foreach_get(buf)
        return ("pixels", image.name, hashlib.sha1(buf.tobytes()).hexdigest(), space)
    if image.source == "GENERATED":
        return ("generated", image.name, image.generated_type, tuple(image.generated_color),
                tuple(image.size), bool(image.use_generated_float), space)
    if image.packed_file is not None:
        return ("packed", hashlib.sha1(image.packed_file.data).hexdigest(), space)
    if image.source not in ("FILE", "SEQUENCE", "MOVIE", "TILED"):
        return (image.source, image.name, space)
    if not image.filepath:
        raise WorldError(f"Image '{image.name}' ({describe(node)}) has no file path and is not "
                         "packed")
    path = abspath(image)
    if image.source == "TILED":
        return ("tiled", path, space)
    if not os.path.isfile(path):
        raise WorldError(
            f"The image file '{path}' of image '{image.name}' ({describe(node)}) does not "
            "exist; fix the path or pack the image")
    st = os.stat(path)
    return ("file", os.path.realpath(path), st.st_mtime_ns, st.st_size, space)
