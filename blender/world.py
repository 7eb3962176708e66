"""Read the scene's world lighting: the node chain Cycles would render, as data,
and its SH lighting (``world_lighting``).

The direct path follows exactly this chain (world_nodes walks it)::

    World Output (the one Cycles uses) . Surface
      <- Background (Color, Strength; Strength must not be linked)
           Color <- Environment Texture (EQUIRECTANGULAR or MIRROR_BALL)
                      Vector <- Mapping (any number, POINT/VECTOR/TEXTURE/NORMAL)
                                  Vector <- Texture Coordinate . Generated
    Reroutes are transparent; muted links count as unlinked; a muted Mapping
    passes its vector through (as Blender does); any other muted node is refused.

An unlinked Background Color is a CONSTANT world; a world without a node tree
uses ``world.color`` (strength 1); an unlinked Surface renders black.  Images
are read as Cycles samples them (world_images: colour spaces, alpha, readers).

Every other tree Cycles can render (a Sky Texture, graded or mixed images,
procedural skies, several Backgrounds, Light Path tricks) is rendered by Cycles
into an equirect map (world_render, world_tree; docs/worlds.md) and read as an
IMAGE Environment whose ``source["path"]`` is "render"; the reason (the node the
direct chain has no place for) is in ``source["reason"]``.  Errors that no
render would mend (an invalid link, a missing image file, no World Output for
Cycles) stay errors that name the node.

Rotation.  The Environment's ``rotation`` R is such that the world direction w
looks the image up at R @ w (FIELD_NOTES "Mapping conventions, checked against
Cycles").  Blender's Mapping node computes, with E = Euler(rotation, 'XYZ'):
POINT ``E (v * s) + t``, VECTOR ``E (v * s)``, NORMAL ``normalize(E (v / s))``
and TEXTURE ``E^T (v - t) / s``; the texture only sees a direction, so R = E,
except TEXTURE where R = E^T, provided the scale is uniform and positive and,
for POINT and TEXTURE, the location is zero (otherwise the looked-up direction
depends on more than a rotation of w, and the node is refused).  Several
Mapping nodes compose (the one nearest the texture is applied last).

Caches (blender/cache.py): the image projection per (image, order), the
deringing decision per projection, and the sun detection per (image, sun mode),
so a turn or a new Strength costs one ``rotate_coeffs``.
"""
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ..core import dering as _dering
from ..core import hdri, projection, rotation, sh
from ..core import sun as _sun
from . import cache as _cache
from . import world_render
from .world_images import exr_reader_available, plan_image
from .world_nodes import (NeedsRender, WorldError, describe, find_output, follow_vector,
                          linked_from, unsupported)

__all__ = [
    "WorldError",
    "Environment",
    "read_environment",
    "world_lighting",
    "exr_reader_available",
]

PROJECTIONS = ("EQUIRECTANGULAR", "MIRROR_BALL")

# Which reader read the world image is logged (INFO).
_log = logging.getLogger(__name__)

#: Entries kept in the projection cache (oldest dropped first).
CACHE_MAX_ENTRIES = 8
#: Projected image coefficients, keyed by (Environment.key, order).
_PROJECTION_CACHE = _cache.Cache("world projections", max_entries=CACHE_MAX_ENTRIES)
#: Dering decisions for cached projections, keyed by (projection cache key, mode).
_DERING_CACHE = _cache.Cache("world dering decisions", max_entries=4 * CACHE_MAX_ENTRIES)
#: Sun detections (core.sun.Detection, with the residual map), keyed by
#: (env.key, sun mode), so the residual is projected at another order without
#: detecting again.  Few entries: each holds a residual image.
SUN_CACHE_MAX_ENTRIES = 3
_SUN_CACHE = _cache.Cache("world sun detections", max_entries=SUN_CACHE_MAX_ENTRIES)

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
# The direct chain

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
        raise NeedsRender(
            f"Environment Texture '{node.name}' has a non-identity built-in texture mapping")


# --------------------------------------------------------------------------
# Public API

def read_environment(scene, load_image=True, order=None):
    """The scene world's lighting as an Environment (see module doc).

    load_image=False defers reading the image (``env.image`` is None until
    ``env.load_image()``), so a cached projection can skip it; the key and
    every node check are computed either way.

    A world that is not the direct chain is rendered by Cycles
    (world_render): its Environment is an equirect IMAGE with
    ``source["path"] == "render"`` and ``source["reason"]`` naming the node
    the direct chain has no place for; ``order`` sets the render's resolution
    (None: enough for orders up to 16).  A stand-in scene (live.py) may carry
    ``frame_current`` and ``prt_world_quality`` ("PREVIEW": a coarse, quick
    render while the user drags a value).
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

    out = find_output(tree, world)
    source["output"] = out.name
    try:
        env = _direct(world, out, source)
    except NeedsRender as why:
        env = _rendered(scene, world, out, str(why), order)
    if load_image:
        env.load_image()
    return env


def _direct(world, out, source):
    """The Environment of the direct chain (module doc), image not read yet;
    NeedsRender (naming the node) when the tree is not that chain."""
    vol = out.inputs.get("Volume")
    if vol is not None and linked_from(vol, out) is not None:
        source["warning"] = "the world volume is ignored"
    src = linked_from(out.inputs["Surface"], out)
    if src is None:
        source["note"] = f"the Surface of World Output '{out.name}' is unlinked: black world"
        return _constant((0.0, 0.0, 0.0), 1.0, source)
    bg = src[0]
    if bg.bl_idname != "ShaderNodeBackground":
        raise unsupported(bg, f"Surface of World Output '{out.name}'", world)
    if bg.mute:
        raise NeedsRender(f"World '{world.name}': Background '{bg.name}' is muted")
    source["background"] = bg.name
    s_src = linked_from(bg.inputs["Strength"], bg)
    if s_src is not None:
        raise NeedsRender(
            f"World '{world.name}': the Strength of Background '{bg.name}' is linked from "
            f"node {describe(s_src[0])}")
    strength = float(bg.inputs["Strength"].default_value)
    if not math.isfinite(strength):
        raise WorldError(f"Background '{bg.name}' has a non-finite Strength")

    c_src = linked_from(bg.inputs["Color"], bg)
    if c_src is None:
        return _constant(bg.inputs["Color"].default_value[:3], strength, source)
    tex = c_src[0]
    if tex.bl_idname != "ShaderNodeTexEnvironment":
        raise unsupported(tex, f"Color of Background '{bg.name}'", world)
    if tex.mute:
        raise NeedsRender(f"World '{world.name}': Environment Texture '{tex.name}' is muted")
    source["environment"] = tex.name
    if tex.projection not in PROJECTIONS:
        raise WorldError(f"Environment Texture '{tex.name}' has projection {tex.projection}")
    _check_texture_mapping(tex)
    image = tex.image
    if image is None:
        raise WorldError(f"Environment Texture '{tex.name}' has no image")
    R, _ = follow_vector(tex, world, source, f"vector of Environment Texture '{tex.name}'")
    R = rotation.check_rotation(R)
    key_part, facts, reader = plan_image(image, tex)
    source.update(facts)
    return Environment(kind="IMAGE", projection=tex.projection, rotation=R,
                       strength=strength, source=source,
                       key=(key_part, tex.projection), _loader=_make_loader(reader))


def _rendered(scene, world, out, reason, order):
    """The Environment of a world rendered by Cycles (world_render), not rendered yet."""
    quality = getattr(scene, "prt_world_quality", "FULL")
    plan = world_render.plan(world, out, order=order, quality=quality,
                             frame=getattr(scene, "frame_current", None))
    source = {"world": world.name, "output": out.name, "path": "render", "reason": reason,
              "render": plan.facts(), "warnings": list(plan.capture.warnings)}
    turn = plan.capture.rotation_source
    if turn and turn.get("what") == "mapping rotation":
        source["mapping"] = [{k: turn[k] for k in ("node", "vector_type", "rotation_euler")}]
    return Environment(kind="IMAGE", projection="EQUIRECTANGULAR", rotation=plan.rotation,
                       strength=1.0, source=source, key=plan.key, _loader=_render_loader(plan))


def _render_loader(plan):
    def load(env):
        rgb, facts = plan.load()
        _log.info("World '%s' rendered by Cycles at %dx%d (%s)", env.source.get("world"),
                  rgb.shape[1], rgb.shape[0], "cached" if facts.get("cache_hit") else
                  f"{facts.get('seconds', 0.0):.2f} s")
        clean, counts = hdri.sanitize(rgb)          # a copy: the cached map stays as rendered
        env.image = np.ascontiguousarray(clean, dtype=np.float32)
        env.source["reader"] = "Cycles render"
        env.source["size"] = [int(env.image.shape[1]), int(env.image.shape[0])]
        env.source["sanitized"] = dict(counts)
        env.source["render"] = facts
    return load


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


def _sun_detection(env, mode, cache):
    """core.sun.detect_suns of the environment image, cached (see _SUN_CACHE)."""
    store = None if cache is False else _SUN_CACHE
    key = (env.key, mode)
    det = store.get(key) if store is not None else None
    if det is None:
        det = _sun.detect_suns(env.load_image(), mode)
        det.residual.setflags(write=False)
        if store is not None:
            store.put(key, det)
    return det


def _cache_store(cache):
    if cache is None or cache is True:
        return _PROJECTION_CACHE
    if cache is False:
        return None
    return cache


def _dering_turned(c_img, coeffs, strength, mode, key):
    """core.dering.dering_for_diffuse of ``coeffs`` = D(R)^T c_img x strength,
    with the decision made once on c_img (unturned, Strength 1) and cached
    (core.dering.apply_decision says why that is exact); the result does not
    depend on whether the projection was cached."""
    dk = (key, str(mode).upper())
    found = _DERING_CACHE.get(dk)
    if found is None:
        _, found = _dering.dering_for_diffuse(c_img, mode)
        _DERING_CACHE.put(dk, found)
    return _dering.apply_decision(found, coeffs, strength)


def world_lighting(scene, order, dering="AUTO", cache=None, suns="OFF"):
    """SH lighting of the scene's world: ((order², 3) float64, info).

    World coefficients = D(R)^T @ c_image x Strength (README), then deringed.
    cache: None/True = the module cache, False = none, or a dict to use.
    ``info["path"]`` is "direct" (the Environment Texture chain, read as data)
    or "render" (Cycles rendered the world: ``info["render"]`` has its
    resolution, samples, refined crops, seconds and cache_hit; ``info["reason"]``
    why; ``info["warnings"]`` what it could not evaluate for diffuse rays);
    ``info["seconds"]["render"]`` is the time this call spent rendering.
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
    env = read_environment(scene, load_image=False, order=order)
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
            if "render" in meta:
                env.source["render"] = dict(meta["render"], cache_hit=True)
            seconds["capture"] = time.perf_counter() - t0
        else:
            env.load_image()
            seconds["capture"] = time.perf_counter() - t0
            rendered = env.source.get("render")
            if rendered is not None and not rendered.get("cache_hit"):
                seconds["render"] = float(rendered.get("seconds", 0.0))
                seconds["capture"] = max(0.0, seconds["capture"] - seconds["render"])
            image = env.image
            if sun_mode != "OFF":
                t1 = time.perf_counter()
                det = _sun_detection(env, sun_mode, cache)
                image = det.residual
                suns_image = det.suns
                sun_facts = det.facts()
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
                        ("reader", "size", "sanitized", "alpha_below_one", "render") if k in env.source}
                if sun_mode != "OFF":
                    meta["_suns"] = list(suns_image)
                    meta["_sun_facts"] = sun_facts
                c_img.setflags(write=False)
                if store is _PROJECTION_CACHE:
                    store.put(ck, (c_img, meta))
                else:
                    store[ck] = (c_img, meta)
        coeffs = rotation.rotate_coeffs(c_img, env.rotation.T) * env.strength
        bands_used = order
    t2 = time.perf_counter()
    if env.kind == "IMAGE" and store is _PROJECTION_CACHE and env.strength > 0:
        coeffs, dinfo = _dering_turned(c_img, coeffs, env.strength, dering, ck)
    else:
        coeffs, dinfo = _dering.dering_for_diffuse(coeffs, dering)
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
        "path": src.get("path", "direct"),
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
    if info["path"] == "render":
        info["reason"] = src.get("reason")
        info["render"] = src.get("render")
        info["warnings"] = list(src.get("warnings") or [])
    return coeffs, info
