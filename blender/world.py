"""Read the scene's world lighting: the node chain Cycles would render, as data.

What is followed (anything else is refused with a WorldError that names the node)::

    World Output (the one Cycles uses) . Surface
      <- Background (Color, Strength; Strength must not be linked)
           Color <- Environment Texture (EQUIRECTANGULAR or MIRROR_BALL)
                      Vector <- Mapping (any number, POINT/VECTOR/TEXTURE/NORMAL)
                                  Vector <- Texture Coordinate . Generated
    Reroutes are transparent; muted links count as unlinked; a muted Mapping
    passes its vector through (as Blender does); any other muted node is refused.

An unlinked Background Color is a CONSTANT world; a world without a node tree
uses ``world.color`` (strength 1); an unlinked Surface renders black.

Rotation.  The Environment's ``rotation`` R is such that the world direction w
looks the image up at R @ w (FIELD_NOTES "Mapping conventions, checked against
Cycles").  Blender's Mapping node computes, with E = Euler(rotation, 'XYZ'):
POINT ``E (v * s) + t``, VECTOR ``E (v * s)``, NORMAL ``normalize(E (v / s))``
and TEXTURE ``E^T (v - t) / s``; the texture only sees a direction, so R = E,
except TEXTURE where R = E^T, provided the scale is uniform and positive and,
for POINT and TEXTURE, the location is zero (otherwise the looked-up direction
depends on more than a rotation of w, and the node is refused).  Several
Mapping nodes compose (the one nearest the texture is applied last).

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
does the same; the count of texels whose alpha is below 1 is recorded in ``source``.
(Not matched: a non-linear *float* image, e.g. a 16-bit PNG, with Straight or
Premultiplied alpha below 1, where Cycles premultiplies before linearising but
Blender's pixels after.)
"""
import hashlib
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ..core import dering as _dering
from ..core import transfer
from ..core import hdri, projection, rotation, sh
from ..core import sun as _sun
from . import compat

__all__ = [
    "WorldError",
    "Environment",
    "read_environment",
    "world_lighting",
    "clear_projection_cache",
    "exr_reader_available",
    "image_texels",
    "byte_to_scene_linear",
]

PROJECTIONS = ("EQUIRECTANGULAR", "MIRROR_BALL")

# Which reader read the world image is logged (INFO), and a fallback from
# OpenEXR to Blender's loader because OpenEXR cannot be imported is a WARNING
# (once per file; INFO after that).
_log = logging.getLogger(__name__)
#: EXR paths already warned about (the warning is given once per file and session).
_FALLBACK_WARNED = set()

#: Projected image coefficients, keyed by (Environment.key, order).
_PROJECTION_CACHE = {}
#: Entries kept in the module cache (oldest dropped first).
CACHE_MAX_ENTRIES = 8

_EXR_MAGIC = b"\x76\x2f\x31\x01"
# A Mapping's Location must be exactly zero; its scales may differ by round-off.
_SCALE_RTOL = 1e-6


class WorldError(Exception):
    """The world cannot be read as environment lighting; the message says why
    and names the node, image or file involved."""


@dataclass(eq=False)
class Environment:
    """The world's lighting as data.

    kind:       "IMAGE" or "CONSTANT".
    image:      (H, W, 3) float32, rows top-down, scene linear, sanitized; None
                for CONSTANT (and, for IMAGE, until ``load_image`` when read
                with ``load_image=False``).
    projection: "EQUIRECTANGULAR" or "MIRROR_BALL" (how ``image`` maps to
                directions); "EQUIRECTANGULAR" for CONSTANT.
    color:      (3,) float64 radiance before Strength, for CONSTANT; else None.
    rotation:   (3, 3) float64 R: world direction w looks the image up at R @ w.
    strength:   Background Strength (radiance = image or color x strength).
    source:     where it came from (world, node names, image, file, reader,
                colour space, sanitize counts, notes).
    key:        hashable identity of the image data and projection (not of
                rotation or strength), for caching projections; None for
                CONSTANT.
    """
    kind: str
    image: Optional[np.ndarray] = None
    projection: str = "EQUIRECTANGULAR"
    color: Optional[np.ndarray] = None
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    strength: float = 1.0
    source: dict = field(default_factory=dict)
    key: Optional[tuple] = None
    _loader: Optional[Callable] = field(default=None, repr=False)

    def load_image(self):
        """Read the image now if it was deferred; returns it."""
        if self.image is None and self._loader is not None:
            self._loader(self)
            self._loader = None
        return self.image


# --------------------------------------------------------------------------
# Node graph walking

def _describe(node):
    return f"'{node.name}' ({node.bl_idname})"


def _linked_from(socket, owner):
    """(node, from_socket) feeding an input socket, through reroutes, or None.

    Muted links are treated as absent; an invalid link is refused.
    """
    seen = 0
    while True:
        links = [lk for lk in socket.links if not getattr(lk, "is_muted", False)]
        if not links:
            return None
        link = links[0]
        if not link.is_valid:
            raise WorldError(
                f"The link into '{socket.name}' of node '{owner.name}' is invalid "
                f"(from node {_describe(link.from_node)}); fix or remove it")
        node = link.from_node
        if node.bl_idname == "NodeReroute":
            socket, owner = node.inputs[0], node
            seen += 1
            if seen > 1000:
                raise WorldError(f"Reroute loop at node '{node.name}'")
            continue
        return node, link.from_socket


def _unsupported(node, role, world):
    return WorldError(
        f"World '{world.name}': node {_describe(node)} feeds the {role}; PRT Lighting "
        "can only follow World Output <- Background <- Environment Texture <- "
        "Mapping <- Texture Coordinate (Generated). Bake the world to an "
        "equirectangular image, or simplify the node tree")


def _find_output(tree, world):
    """The World Output Cycles renders: target CYCLES preferred over ALL, then
    the active one, then the first (Blender's ntreeShaderOutputNode rule)."""
    best = None
    for node in tree.nodes:
        if node.bl_idname != "ShaderNodeOutputWorld":
            continue
        target = getattr(node, "target", "ALL")
        if target not in ("ALL", "CYCLES"):
            continue
        if best is None:
            best = node
            continue
        btarget = getattr(best, "target", "ALL")
        if target == "CYCLES" and btarget == "ALL":
            best = node
        elif target == btarget and node.is_active_output and not best.is_active_output:
            best = node
    if best is None:
        raise WorldError(
            f"World '{world.name}' has no World Output node for Cycles "
            "(target All or Cycles); add one and connect a Background to it")
    return best


def _check_texture_mapping(node):
    """The Environment Texture's hidden legacy texture mapping must be identity."""
    tm = getattr(node, "texture_mapping", None)
    if tm is None:
        return
    identity = (
        all(abs(x) == 0.0 for x in tm.translation)
        and all(abs(x) == 0.0 for x in tm.rotation)
        and all(x == 1.0 for x in tm.scale)
        and not tm.use_min and not tm.use_max
        and (tm.mapping_x, tm.mapping_y, tm.mapping_z) == ("X", "Y", "Z")
    )
    if not identity:
        raise WorldError(
            f"Environment Texture '{node.name}' has a non-identity built-in texture "
            "mapping; reset it and use a Mapping node instead")


def _input(node, identifier):
    """An input socket by identifier, even when unavailable (``inputs[name]``
    does not find sockets hidden by the node's mode, e.g. a Vector Mapping's
    Location)."""
    for sock in node.inputs:
        if sock.identifier == identifier:
            return sock
    raise WorldError(f"Node {_describe(node)} has no input '{identifier}'")


def _mapping_rotation(node, world):
    """R of one Mapping node (direction w is looked up at R @ w), or a WorldError."""
    socks = {name: _input(node, name) for name in ("Location", "Rotation", "Scale")}
    for name, sock in socks.items():
        if not sock.enabled:
            continue
        src = _linked_from(sock, node)
        if src is not None:
            raise WorldError(
                f"World '{world.name}': the {name} of Mapping node '{node.name}' is linked "
                f"(from {_describe(src[0])}); only constant Mapping values can be followed")
    vtype = node.vector_type

    def value(name, default):
        sock = socks[name]
        return np.array(sock.default_value if sock.enabled else default, dtype=np.float64)
    euler = value("Rotation", (0.0, 0.0, 0.0))
    scale = value("Scale", (1.0, 1.0, 1.0))
    loc = value("Location", (0.0, 0.0, 0.0))
    if not (np.all(np.isfinite(euler)) and np.all(np.isfinite(scale)) and np.all(np.isfinite(loc))):
        raise WorldError(f"Mapping node '{node.name}' has non-finite values")
    if vtype in ("POINT", "TEXTURE") and np.any(loc != 0.0):
        raise WorldError(
            f"Mapping node '{node.name}' ({vtype.title()}) has a non-zero Location "
            f"{tuple(round(float(x), 6) for x in loc)}: a world texture looks up "
            "directions, and a translated direction is not a rotation of the "
            "environment; set Location to 0")
    s0 = float(scale[0])
    if not (s0 > 0.0 and np.all(np.abs(scale - s0) <= _SCALE_RTOL * abs(s0))):
        raise WorldError(
            f"Mapping node '{node.name}' has scale {tuple(round(float(x), 6) for x in scale)}: "
            "only a uniform positive scale leaves directions unchanged (a non-uniform "
            "or negative scale distorts or mirrors the environment); set Scale to 1")
    E = rotation.euler_to_matrix(euler)
    R = E.T if vtype == "TEXTURE" else E
    return R, {"node": node.name, "vector_type": vtype, "rotation_euler": euler.tolist()}


def _follow_vector(env_node, world, source):
    """Compose the Mapping chain feeding the texture's Vector input."""
    R = np.eye(3)
    mappings = []
    sock, owner = _input(env_node, "Vector"), env_node
    while True:
        src = _linked_from(sock, owner)
        if src is None:
            source["texture_coordinate"] = "unlinked (Generated)"
            break
        node, out = src
        if node.bl_idname == "ShaderNodeMapping":
            if node.mute:
                mappings.append({"node": node.name, "muted": True})
            else:
                Rm, desc = _mapping_rotation(node, world)
                R = R @ Rm          # the nearest the texture is applied last
                mappings.append(desc)
            sock, owner = _input(node, "Vector"), node
            continue
        if node.bl_idname == "ShaderNodeTexCoord" and not node.mute:
            if out.identifier != "Generated":
                raise WorldError(
                    f"World '{world.name}': Texture Coordinate '{node.name}' is used through its "
                    f"'{out.name}' output; only Generated (the view direction) can be followed")
            source["texture_coordinate"] = node.name
            break
        if node.mute:
            raise WorldError(f"World '{world.name}': node {_describe(node)} in the texture's "
                             "vector chain is muted; unmute or remove it")
        raise _unsupported(node, f"vector of Environment Texture '{env_node.name}'", world)
    source["mapping"] = mappings
    return R, mappings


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


def _working_space():
    import bpy
    cs = getattr(bpy.data, "colorspace", None)
    return getattr(cs, "working_space", "Linear Rec.709") if cs is not None else "Linear Rec.709"


def _to_scene_linear_matrix(space):
    """3x3 M with scene_linear = M @ rgb_in_space, or None if space is unknown."""
    if space in ("scene_linear", _working_space()):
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


def image_texels(image, decode=True):
    """An image as Cycles stores it for sampling (public: image textures of
    materials read it too): (rgb (H, W, 3) float32 rows top-down, alpha (H, W)
    float32 or None, the count of texels whose alpha is below 1).  The colour
    is premultiplied where Cycles premultiplies it (see _blender_pixels);
    ``decode=False`` keeps an 8-bit image's code values / 255, which Cycles
    interpolates before decoding an sRGB image (then decode the samples with
    ``byte_to_scene_linear``)."""
    alpha = []
    rgb, below = _blender_pixels(image, decode, alpha)
    return rgb, (alpha[0] if alpha else None), below


def byte_to_scene_linear(rgb, image):
    """Code values / 255 of an 8-bit image (any shape (..., 3)) -> scene linear,
    as Cycles converts them; WorldError for a colour space it cannot convert."""
    rgb = np.asarray(rgb, dtype=np.float32)
    return _byte_to_scene_linear(rgb.reshape(-1, 1, 3), image).reshape(rgb.shape)


def _blender_pixels(image, decode=True, alpha_out=None):
    """(H, W, 3) float32 scene linear, rows top-down, through image.pixels, as
    Cycles samples it, and the number of texels whose alpha is below 1
    (``decode``, ``alpha_out``: see image_texels)."""
    w, h = (int(x) for x in image.size)
    n = len(image.pixels)
    if w * h == 0 or n == 0 or not image.has_data:
        where = f"file '{_abspath(image)}'" if image.source == "FILE" else f"source {image.source}"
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
    if alpha_out is not None and has_alpha:
        alpha_out.append(np.array(px[..., -1]))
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
        if decode:
            rgb = _byte_to_scene_linear(rgb, image)
    elif has_alpha and alpha_below and image.alpha_mode == "STRAIGHT" and "STRAIGHT" not in premultiplied:
        # Float pixels are premultiplied scene-linear values, which is what
        # Cycles samples from 5.1 (measured for EXR in every alpha mode); 4.2 to
        # 5.0 render a Straight float image with its stored colour, c = pixel / a
        # (where a is 0 Blender's pixels keep nothing of c; 0 is used).
        a = px[..., -1:]
        rgb = np.where(a > 0.0, rgb / np.where(a > 0.0, a, 1.0), 0.0).astype(np.float32)
    return np.ascontiguousarray(rgb, dtype=np.float32), alpha_below


def _abspath(image):
    import bpy
    return os.path.normpath(bpy.path.abspath(image.filepath, library=image.library))


def _is_exr_file(path):
    try:
        with open(path, "rb") as f:
            return f.read(4) == _EXR_MAGIC
    except OSError:
        return False


def _plan_image(image, node, world):
    """Decide how to read the image: returns (key_part, facts, reader_fn).

    reader_fn() -> (rgb, reader, alpha_below).  Nothing heavy is read here
    unless the data only exists in memory (generated or edited images).
    """
    name, is_data = _colorspace(image)
    facts = {"image": image.name, "colorspace": name, "working_space": _working_space(),
             "image_source": image.source}
    space_key = (name, is_data, facts["working_space"], image.alpha_mode)
    if image.source not in ("FILE", "GENERATED"):
        raise WorldError(
            f"Image '{image.name}' in Environment Texture '{node.name}' is a {image.source} "
            "image; only single still images can be used as world lighting")

    def blender():
        rgb, ab = _blender_pixels(image)
        return rgb, "blender", ab

    if image.source == "GENERATED" or image.is_dirty:
        rgb, reader, ab = blender()
        digest = hashlib.sha1(np.ascontiguousarray(rgb).tobytes()).hexdigest()
        facts["filepath"] = _abspath(image) if image.filepath else None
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
    path = _abspath(image)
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
            _FALLBACK_WARNED.add(path)
            _log.log(level, "OpenEXR cannot be imported: EXR '%s' is read through Blender's "
                     "image loader", path)
            return blender()
        return ident + ("blender",), facts, fallback
    return ident + ("blender",), facts, blender


# --------------------------------------------------------------------------
# Public API

def read_environment(scene, load_image=True):
    """The scene world's lighting as an Environment (see module doc).

    load_image=False defers reading the image (``env.image`` is None until
    ``env.load_image()``), so a cached projection can skip it; the key and
    every node check are computed either way.
    """
    world = scene.world
    if world is None:
        raise WorldError(f"The scene '{scene.name}' has no world: add a World in the "
                         "World properties to light with it")
    source = {"world": world.name}
    tree = world.node_tree
    if tree is None:
        source["note"] = "the world has no node tree: world.color is used (strength 1)"
        return _constant(world.color, 1.0, source)

    out = _find_output(tree, world)
    source["output"] = out.name
    vol = out.inputs.get("Volume")
    if vol is not None and _linked_from(vol, out) is not None:
        source["warning"] = "the world volume is ignored"
    src = _linked_from(out.inputs["Surface"], out)
    if src is None:
        source["note"] = f"the Surface of World Output '{out.name}' is unlinked: black world"
        return _constant((0.0, 0.0, 0.0), 1.0, source)
    bg = src[0]
    if bg.bl_idname != "ShaderNodeBackground":
        raise _unsupported(bg, f"Surface of World Output '{out.name}'", world)
    if bg.mute:
        raise WorldError(f"World '{world.name}': Background '{bg.name}' is muted")
    source["background"] = bg.name
    s_src = _linked_from(bg.inputs["Strength"], bg)
    if s_src is not None:
        raise WorldError(
            f"World '{world.name}': the Strength of Background '{bg.name}' is linked from "
            f"node {_describe(s_src[0])}; only a constant Strength can be followed")
    strength = float(bg.inputs["Strength"].default_value)
    if not math.isfinite(strength):
        raise WorldError(f"Background '{bg.name}' has a non-finite Strength")

    c_src = _linked_from(bg.inputs["Color"], bg)
    if c_src is None:
        return _constant(bg.inputs["Color"].default_value[:3], strength, source)
    tex = c_src[0]
    if tex.bl_idname != "ShaderNodeTexEnvironment":
        raise _unsupported(tex, f"Color of Background '{bg.name}'", world)
    if tex.mute:
        raise WorldError(f"World '{world.name}': Environment Texture '{tex.name}' is muted")
    source["environment"] = tex.name
    if tex.projection not in PROJECTIONS:
        raise WorldError(f"Environment Texture '{tex.name}' has projection {tex.projection}")
    _check_texture_mapping(tex)
    image = tex.image
    if image is None:
        raise WorldError(f"Environment Texture '{tex.name}' has no image")
    R, _ = _follow_vector(tex, world, source)
    R = rotation.check_rotation(R)
    key_part, facts, reader = _plan_image(image, tex, world)
    source.update(facts)
    env = Environment(kind="IMAGE", projection=tex.projection, rotation=R,
                      strength=strength, source=source,
                      key=(key_part, tex.projection), _loader=_make_loader(reader))
    if load_image:
        env.load_image()
    return env


def _make_loader(reader):
    def load(env):
        rgb, name, alpha_below = reader()
        _log.info("World image '%s' (%s) read with %s", env.source.get("image"),
                  env.source.get("filepath") or "no file", name)
        # In place: the reader's array is fresh, and a huge map needs no second copy.
        clean, counts = hdri.sanitize(rgb, copy=False)
        env.image = np.ascontiguousarray(clean, dtype=np.float32)
        env.source["reader"] = name
        env.source["size"] = [int(env.image.shape[1]), int(env.image.shape[0])]
        env.source["sanitized"] = dict(counts)
        env.source["alpha_below_one"] = alpha_below
    return load


def _constant(rgb, strength, source):
    rgb = np.array(rgb, dtype=np.float64).reshape(1, 1, 3)
    clean, counts = hdri.sanitize(rgb)
    source["sanitized"] = dict(counts)
    return Environment(kind="CONSTANT", color=np.asarray(clean, dtype=np.float64).reshape(3),
                       strength=float(strength), source=source)


def clear_projection_cache():
    _PROJECTION_CACHE.clear()
    _DERING_CACHE.clear()
    _SUN_CACHE.clear()


#: Sun detections (core.sun.Detection, with the residual map), keyed by
#: (env.key, sun mode), so the residual is projected at another order without
#: detecting again.  Few entries: each holds a residual image.
_SUN_CACHE = {}
SUN_CACHE_MAX_ENTRIES = 3


def _sun_detection(env, mode, cache):
    """core.sun.detect_suns of the environment image, cached (see _SUN_CACHE)."""
    store = None if cache is False else _SUN_CACHE
    key = (env.key, mode)
    det = store.get(key) if store is not None else None
    if det is None:
        det = _sun.detect_suns(env.load_image(), mode)
        det.residual.setflags(write=False)
        if store is not None:
            while len(store) >= SUN_CACHE_MAX_ENTRIES:
                store.pop(next(iter(store)))
            store[key] = det
    return det


def _cache_store(cache):
    if cache is None or cache is True:
        return _PROJECTION_CACHE
    if cache is False:
        return None
    return cache


def dering_for_diffuse(coeffs, mode):
    """Dering judged where it matters: on the diffuse response, not the radiance.

    Relit values are transfer . lighting, and the transfer is the clamped cosine
    (shadowed or not), so ringing in the radiance itself is harmless as long as
    the diffuse response E_lm = (A_l / pi) L_lm stays non-negative. The window
    is found on E (AUTO windows only when E's minimum is below 0) and the same
    per-band weights are applied to the lighting. A sun makes radiance ring
    strongly (forest: radiance minimum -0.96) where E does not ring at all.
    """
    order = int(round(np.sqrt(coeffs.shape[0])))
    kernel = transfer.clamped_cosine_zonal(order) / np.pi
    response = _dering.apply_window(coeffs, kernel)
    _, info = _dering.dering(response, mode)
    info = dict(info, judged_on="diffuse response")
    if info.get("weights") is None:
        return np.array(coeffs, dtype=np.float64), info
    return _dering.apply_window(coeffs, info["weights"]), info


#: Dering decisions for cached projections, keyed by (projection cache key, mode).
_DERING_CACHE = {}


def _dering_turned(c_img, coeffs, strength, mode, key):
    """dering_for_diffuse of ``coeffs`` = D(R)^T c_img x strength, with the
    decision made once on c_img (unturned, Strength 1) and cached.

    A window scales each band, so it commutes with the SH rotation (block
    diagonal per band) and with a positive Strength, and the minimum of the
    reconstruction is the same for every rotation and scales with Strength: the
    weights found for c_img are the weights for every turn and strength.  So a
    live rotation of the world costs a rotate_coeffs, not a minimum search
    (about 20-50 ms at order 5, measured); the result does not depend on whether
    the projection was cached."""
    dk = (key, str(mode).upper())
    found = _DERING_CACHE.get(dk)
    if found is None:
        _, found = dering_for_diffuse(c_img, mode)
        while len(_DERING_CACHE) >= 4 * CACHE_MAX_ENTRIES:
            _DERING_CACHE.pop(next(iter(_DERING_CACHE)))
        _DERING_CACHE[dk] = found
    info = dict(found, decided_on="the unrotated image coefficients at Strength 1")
    for k in ("min_before", "min_after"):
        if isinstance(info.get(k), float):
            info[k] = info[k] * strength
    if info.get("weights") is None:
        return np.array(coeffs, dtype=np.float64), info
    return _dering.apply_window(coeffs, info["weights"]), info


def world_lighting(scene, order, dering="AUTO", cache=None, suns="OFF"):
    """SH lighting of the scene's world: ((order², 3) float64, info).

    World coefficients = D(R)^T @ c_image x Strength (README), then deringed.
    cache: None/True = the module cache, False = none, or a dict to use.
    The image projection (before rotation and strength) is cached under
    (env.key, order), so turning the Mapping or changing Strength re-uses it.

    suns: "OFF" (default), "AUTO" or a count (core.sun.parse_mode).  Otherwise
    the compact suns of an equirect image are taken out (core.sun.detect_suns):
    the coefficients are those of the residual map, and ``info["suns"]`` lists
    the suns in world space (direction R^T d, power x Strength, radius,
    share), brightest first; ``info["sun_mode"]`` is the mode used.  The
    detection is cached by image and mode, the residual's projection by image,
    order and mode.  Constant and mirror-ball worlds get no suns (a note says
    why for a mirror ball).
    """
    order = sh.check_order(order)
    try:
        sun_mode = _sun.parse_mode(suns)
    except ValueError as exc:
        raise WorldError(str(exc)) from None
    suns_image = []
    sun_note = None
    sun_facts = None
    t0 = time.perf_counter()
    env = read_environment(scene, load_image=False)
    seconds = {"capture": 0.0, "projection": 0.0, "dering": 0.0}
    hit = False
    if env.kind == "CONSTANT":
        seconds["capture"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        coeffs = np.asarray(projection.constant_coefficients(env.color, order),
                            dtype=np.float64) * env.strength
        seconds["projection"] = time.perf_counter() - t1
        bands_used = 1
    else:
        store = _cache_store(cache)
        if sun_mode != "OFF" and env.projection != "EQUIRECTANGULAR":
            sun_note = "sun detection needs an equirectangular map: the sun stays in the SH"
            sun_mode = "OFF"
        ck = (env.key, order) if sun_mode == "OFF" else (env.key, order, "suns", sun_mode)
        entry = store.get(ck) if store is not None else None
        if entry is not None:
            hit = True
            c_img, meta = entry
            suns_image = meta.get("_suns", [])
            sun_facts = meta.get("_sun_facts")
            env.source.update({k: v for k, v in meta.items() if not k.startswith("_")})
            seconds["capture"] = time.perf_counter() - t0
        else:
            env.load_image()
            seconds["capture"] = time.perf_counter() - t0
            image = env.image
            if sun_mode != "OFF":
                t1 = time.perf_counter()
                det = _sun_detection(env, sun_mode, cache)
                image = det.residual
                suns_image = det.suns
                sun_facts = {k: det.info.get(k) for k in ("median", "level", "peak", "note")
                             if det.info.get(k) is not None}
                sun_facts["clusters"] = len(det.info.get("candidates", []))
                seconds["suns"] = time.perf_counter() - t1
            t1 = time.perf_counter()
            if env.projection == "MIRROR_BALL":
                c_img = projection.project_mirror_ball(image, order)
            else:
                c_img = projection.project_equirect(image, order, downsample=False)  # exact and faster (measured)
            c_img = np.asarray(c_img, dtype=np.float64)
            seconds["projection"] = time.perf_counter() - t1
            if store is not None:
                meta = {k: env.source[k] for k in
                        ("reader", "size", "sanitized", "alpha_below_one") if k in env.source}
                if sun_mode != "OFF":
                    meta["_suns"] = list(suns_image)
                    meta["_sun_facts"] = sun_facts
                if store is _PROJECTION_CACHE:
                    while len(store) >= CACHE_MAX_ENTRIES:
                        store.pop(next(iter(store)))
                c_img.setflags(write=False)
                store[ck] = (c_img, meta)
        coeffs = rotation.rotate_coeffs(c_img, env.rotation.T) * env.strength
        bands_used = order
    t2 = time.perf_counter()
    if env.kind == "IMAGE" and store is _PROJECTION_CACHE and env.strength > 0:
        coeffs, dinfo = _dering_turned(c_img, coeffs, env.strength, dering, ck)
    else:
        coeffs, dinfo = dering_for_diffuse(coeffs, dering)
    seconds["dering"] = time.perf_counter() - t2
    coeffs = np.array(coeffs, dtype=np.float64)
    if env.kind == "CONSTANT":
        coeffs[1:] = 0.0            # a constant world has band 0 only, exactly
    if not np.all(np.isfinite(coeffs)):
        raise WorldError("The world lighting has non-finite coefficients")
    src = env.source
    mappings = src.get("mapping") or []
    active = [m for m in mappings if not m.get("muted")]
    info = {
        "kind": env.kind,
        "projection": env.projection if env.kind == "IMAGE" else None,
        "image": src.get("image"),
        "filepath": src.get("filepath"),
        "reader": src.get("reader"),
        "resolution": src.get("size"),
        "order": order,
        "bands_used": bands_used,
        "rotation_euler": active[0]["rotation_euler"] if len(active) == 1 else None,
        "rotation_matrix": env.rotation.tolist(),
        "strength": env.strength,
        "dering": dinfo,
        "sanitized": src.get("sanitized"),
        "cache_hit": hit,
        "seconds": seconds,
        "source": src,
    }
    if env.kind == "CONSTANT":
        info["color"] = env.color.tolist()
    elif env.projection != "MIRROR_BALL":
        # The resolution order L needs (exact from 2L rows on) and the one used: the
        # full map, which was measured faster than downsampling it to the needed
        # size (0.08 s against 0.3 s at 4096 x 2048) and is exact for small lights.
        info["resolution_needed"] = list(projection.required_resolution(order)[::-1])
        info["resolution_projected"] = src.get("size")
    info["sun_mode"] = sun_mode
    info["suns"] = [s.as_dict() for s in _sun.in_world(suns_image, env.rotation, env.strength)]
    if sun_facts:
        info["sun_detection"] = sun_facts
    if sun_note:
        info["sun_note"] = sun_note
    return coeffs, info
