"""Live relighting: baked objects follow the world as it turns, brightens or changes.

With the scene's "Live" setting on (``scene.prt_lighting.live``), two
application handlers relight every baked mesh of the scene whenever its world
lighting changes:

* ``depsgraph_update_post``: after an edit that touches a World, a node tree,
  an Image or the Scene (the Mapping rotation, the Background Strength, another
  image, another world), and after a Material edit or an edit of an image a
  baked mesh's material samples (painted or reloaded: a new albedo).
* ``frame_change_post``: every frame, from the *evaluated* world of the
  depsgraph it is given, so keyframes (or drivers) on the Mapping rotation or
  the Strength relight each frame, in the viewport and in an animation render
  (whose depsgraph is not the viewport's and whose original data keep the
  un-animated values: measured in bpy 5.3).  Blender evaluates a frame again
  when a frame_change_post handler tags data, so the render sees the new colours.

What a change costs.  The world is read without its pixels
(``world.read_environment(load_image=False)``) and compared with what was
last applied: nothing happens unless the rotation, strength, colour, image or
SH order differ.  world.py caches the image projection per (image, order) and
applies the rotation ``D(R)^T`` and the strength afterwards, so a rotation or a
strength change costs one ``rotate_coeffs`` (no re-projection); a new image is
projected once, and every later turn of it is again a rotation.  Each baked
mesh keeps its transfer in memory (relight_job.load: read from its attributes
once, checked against its bake id and corner signature on every use, its
metadata decoded once while unchanged), and a relight is one pass over the
scene (relight_job.relight_loaded): the world and suns read once, one matrix
product for the small objects together, a clamp and one write per mesh
(benchmarks/bench_live.py and bench_scale.py measure it).  An object whose bake
no longer fits it (bake/stale.py) is skipped, named in the event's ``stale`` and
``warning``, and flagged in its panel; the others are relit.

Worlds rendered by Cycles (blender/world_render.py: any world that is not the
direct Environment Texture chain) are read the same way: the rendered map is
cached under the tree's fingerprint, so only a change that changes the render
renders again.  A turn of the one Mapping every direction goes through (or of
a Sky Texture's sun rotation) is taken out of the render and applied to the
SH, so it costs what the turn of an HDRI costs.  Any other edit (a sun's
elevation, a colour, a ramp, an image) renders the map again: in the UI a
PREVIEW render (a 64 x 32 coarse pass, its suns refined at 128 rows) relights
at once and the full render follows FULL_RENDER_DELAY seconds after the last
change (``schedule_full_render``, a timer); in background mode, where timers
never run, the full render is made at once.  docs/worlds.md has what each
costs.  No world can be rendered while Blender renders: a rendered world whose
other values are animated keeps its last map during an animation render (the
event says why).

The handlers never raise: a world PRT cannot read, or a stale bake, is skipped
and noted in ``last_event()``.  Our own writes only tag meshes, which these
handlers ignore, so there is no update loop.  Sun-aware bakes relight with
their suns (relight_job.SunRelight: the stored sun visibility, cast again when a
sun moved, as prt.relight does).  ``register()`` / ``unregister()``
(called from the add-on's register/unregister) add and remove exactly these
handlers, also copies left by an earlier load of this module.
"""
import logging
import time

import bpy
import numpy as np

from .core.errors import PRTError
from .bake import lightmap_relight, relight_job, stale
from .blender import (cache, lightmap_store, materials, storage, targets, world, world_nodes, world_render,
                      world_tree)

_log = logging.getLogger(__name__)

#: object session_uid -> its materials.Albedo
_ALBEDO = cache.Cache("live albedos")
#: scene session_uid -> signature of the lighting last applied
_APPLIED = cache.Cache("live lighting applied")
_STATE = {"busy": False, "last": None, "relights": 0}

_WATCHED = ('WORLD', 'NODETREE', 'IMAGE', 'SCENE')


def _uid(idblock):
    uid = getattr(idblock, "session_uid", None)
    return uid if uid is not None else idblock.as_pointer()


def albedo(obj, meta=None):
    """The object's materials.Albedo, kept until a material changes (``meta``: its
    bake's metadata, when read)."""
    key = _uid(obj)
    found = _ALBEDO.get(key)
    mesh = targets.albedo_mesh(obj, meta)
    if found is not None and found.point.shape[0] == len(mesh.vertices) and \
            found.corner.shape[0] == len(mesh.loops):
        return found
    return _ALBEDO.put(key, materials.mesh_albedo(obj, mesh))


def baked_objects(scene):
    return [o for o in scene.objects if o.type == 'MESH' and storage.is_baked(o.data)]


def _signature(env, order, dering):
    """What the relit colours depend on in the world, without reading pixels."""
    color = None if env.color is None else np.asarray(env.color, dtype=np.float64).tobytes()
    return (env.kind, env.key, np.asarray(env.rotation, dtype=np.float64).round(12).tobytes(),
            float(env.strength), color, int(order), str(dering))


class _WorldSource:
    """A stand-in scene for world.read_environment: a name, a (possibly
    evaluated) world, the frame, and the quality of a rendered world's map
    ("PREVIEW" while the user drags, see relight_scene)."""
    __slots__ = ("name", "world", "frame_current", "prt_world_quality")

    def __init__(self, name, world_, frame=None, quality="FULL"):
        self.name = name
        self.world = world_
        self.frame_current = frame
        self.prt_world_quality = quality


#: Seconds after the last change of a rendered world before its full-resolution
#: render (the UI shows a PREVIEW render meanwhile).
FULL_RENDER_DELAY = 0.5


def use_preview():
    """Whether a rendered world that is not cached is first relit from a
    PREVIEW render, the full one following on a timer: in the UI only (in
    background mode timers never run, so the full render is made at once)."""
    return not bpy.app.background


def schedule_full_render(scene_name):
    """Relight ``scene_name`` with the full-resolution render FULL_RENDER_DELAY
    seconds after the last call (each call restarts the wait)."""
    _STATE["full_for"] = scene_name
    if bpy.app.timers.is_registered(finish_preview):
        bpy.app.timers.unregister(finish_preview)
    bpy.app.timers.register(finish_preview, first_interval=FULL_RENDER_DELAY)


def finish_preview():
    """The timer's work: relight the scene that was shown a PREVIEW render with
    the full one (renders it now).  Returns None (a one-shot timer)."""
    scene = bpy.data.scenes.get(_STATE.pop("full_for", None) or "")
    if scene is not None and _live(scene):
        _guarded(scene, reason="full render", preview=False)
    return None


def relight_scene(scene, force=False, source=None, reason="manual", preview=True):
    """Relight the scene's baked meshes if the world lighting changed since the
    last live relight (always with ``force``).  ``source``: where the world is
    read (default the scene; the frame handler passes the evaluated world).
    A world rendered by Cycles whose map is not cached is, with ``preview`` and
    in the UI (``use_preview``), first relit from a PREVIEW render, and the
    full render follows on a timer (``schedule_full_render``).
    Returns the event dict (also ``last_event()``), or None when nothing was to do."""
    objs = baked_objects(scene)
    maps = lightmap_relight.baked(scene.objects)       # lightmaps: their images follow too
    if not objs and not maps:
        return None
    t_start = time.perf_counter()
    loaded = relight_job.load_objects(objs, maps=False)     # the lightmaps once the world changed
    if not loaded.entries and not maps:
        return _no_valid_bake(reason, loaded)
    settings = getattr(scene, "prt_lighting", None)
    dering = settings.dering if settings is not None else 'AUTO'
    order = max(([loaded.order] if loaded.entries else []) + lightmap_relight.orders(maps))
    src = source if source is not None else scene
    env = world.read_environment(src, load_image=False, order=order)
    sig = _signature(env, order, dering)
    key = _uid(scene)
    if not force and _APPLIED.get(key) == sig:
        return None
    if (preview and env.source.get("path") == "render" and not world_render.is_cached(env.key)
            and use_preview()):
        # Responsive: a coarse render now, the full one when the user stops.
        src = _WorldSource(scene.name, src.world, getattr(src, "frame_current", None), "PREVIEW")
        sig = _signature(world.read_environment(src, load_image=False, order=order), order, dering)
        schedule_full_render(scene.name)
    # One pass over the scene (relight_job.relight_loaded): the world and the suns
    # read once, the small objects' products as one, one write per object; the
    # lightmaps' images written unpacked (packed when the file is saved: save_pre).
    relight_job.load_maps(loaded, maps, fresh_albedo=False)
    if not loaded.entries and not loaded.maps:
        return _no_valid_bake(reason, loaded)
    rep, info = relight_job.relight_loaded(src, loaded, dering, albedo_of=albedo, fresh_albedo=False,
                                            pack=False)
    _APPLIED.put(key, sig)
    _STATE["relights"] += 1
    render = info.get("render") or {}
    seconds = dict(rep["seconds"], total=time.perf_counter() - t_start)
    return _event(reason, objects=[o["name"] for o in rep["objects"]], skipped=_skipped(loaded),
                  stale=list(loaded.stale), warning=stale.warning(loaded.stale),
                  clamped=sum(o["clamped_values"] for o in rep["objects"]),
                  cache_hit=bool(info.get("cache_hit")), kind=info.get("kind"), path=info.get("path"),
                  render={k: render.get(k) for k in ("quality", "resolution", "seconds", "cache_hit")}
                  if render else None,
                  rotation_matrix=info.get("rotation_matrix"), strength=info.get("strength"),
                  seconds=seconds)


def _skipped(loaded):
    """The event's ``skipped`` lines: each stale object of ``loaded`` and why."""
    return [f"{name}: needs a re-bake: {why}" for name, why in loaded.stale]


def _no_valid_bake(reason, loaded):
    return _event(reason, skipped=_skipped(loaded), stale=list(loaded.stale), error="no valid bake",
                  warning=stale.warning(loaded.stale))


def _event(reason, **fields):
    ev = dict(reason=reason, **fields)
    _STATE["last"] = ev
    return ev


def last_event():
    """What the last live relight did (or why it did nothing useful), or None."""
    return _STATE["last"]


def relight_count():
    """How many live relights have written colours since the add-on was loaded."""
    return _STATE["relights"]


def _live(scene):
    settings = getattr(scene, "prt_lighting", None)
    return settings is not None and settings.live


def _guarded(scene, **kwargs):
    if _STATE["busy"]:
        return None
    _STATE["busy"] = True
    try:
        return relight_scene(scene, **kwargs)
    except PRTError as exc:                       # a world PRT cannot read, a stale bake
        return _event(kwargs.get("reason", ""), error=str(exc))
    except Exception as exc:                      # a handler must never raise
        _log.exception("PRT live relight failed")
        return _event(kwargs.get("reason", ""), error=f"{type(exc).__name__}: {exc}")
    finally:
        _STATE["busy"] = False


# --------------------------------------------------------------------------
# handlers

def _texture_updated(scene, depsgraph):
    """Whether an image that a baked mesh's material samples (an Image Texture node,
    also inside node groups) is among the depsgraph's updates: painted, reloaded or
    replaced on its own, which need not tag the material."""
    if not depsgraph.id_type_updated('IMAGE'):
        return False
    updated = {_uid(getattr(u.id, "original", None) or u.id) for u in depsgraph.updates
               if isinstance(u.id, bpy.types.Image)}
    trees, seen = [], set()
    for obj in baked_objects(scene):
        trees += [s.material.node_tree for s in obj.material_slots
                  if s.material is not None and s.material.node_tree is not None]
    while trees:
        tree = trees.pop()
        if _uid(tree) in seen:
            continue
        seen.add(_uid(tree))
        for node in tree.nodes:
            if node.bl_idname == "ShaderNodeTexImage" and node.image is not None and _uid(node.image) in updated:
                return True
            if getattr(node, "node_tree", None) is not None:
                trees.append(node.node_tree)
    return False


@bpy.app.handlers.persistent
def on_depsgraph_update(scene, depsgraph=None):
    if not _live(scene) or depsgraph is None:
        return
    albedo_changed = depsgraph.id_type_updated('MATERIAL') or _texture_updated(scene, depsgraph)
    if albedo_changed:
        _ALBEDO.clear()
    if albedo_changed or any(depsgraph.id_type_updated(t) for t in _WATCHED):
        _guarded(scene, force=albedo_changed, reason="depsgraph")


@bpy.app.handlers.persistent
def on_frame_change(scene, depsgraph=None):
    if not _live(scene):
        return
    source = None
    if depsgraph is not None and scene.world is not None:
        # The evaluated world carries this frame's animated values, also in a
        # render, where the original data are not updated.
        source = _WorldSource(scene.name, scene.world.evaluated_get(depsgraph), scene.frame_current)
    _guarded(scene, source=source, reason="frame")


@bpy.app.handlers.persistent
def on_load(*_args):
    cache.clear_all()       # a new file: every cache of the extension (blender/cache.py)


@bpy.app.handlers.persistent
def on_save_pre(*_args):
    lightmap_store.pack_images(bpy.data.meshes)     # live relights write lightmaps unpacked


_HANDLERS = (("depsgraph_update_post", on_depsgraph_update),
             ("frame_change_post", on_frame_change),
             ("load_post", on_load),
             ("save_pre", on_save_pre))


def _ours(fn, name):
    return getattr(fn, "__module__", None) == __name__ and getattr(fn, "__name__", None) == name


def handlers_installed():
    """{handler list name: number of this module's handlers in it}."""
    return {lst: sum(1 for f in getattr(bpy.app.handlers, lst) if _ours(f, fn.__name__))
            for lst, fn in _HANDLERS}


def register():
    unregister()
    for lst, fn in _HANDLERS:
        getattr(bpy.app.handlers, lst).append(fn)


def unregister():
    if bpy.app.timers.is_registered(finish_preview):
        bpy.app.timers.unregister(finish_preview)
    for lst, fn in _HANDLERS:
        handlers = getattr(bpy.app.handlers, lst)
        for f in [f for f in handlers if _ours(f, fn.__name__)]:
            handlers.remove(f)
    _STATE.update(busy=False, last=None)


def set_live(scene, on):
    """The Live toggle's effect: when switched on, relight once right away."""
    _APPLIED.pop(_uid(scene), None)
    if on:
        return _guarded(scene, force=True, reason="live on")
    return None


# --------------------------------------------------------------------------
# the "Rotate lighting" control

def environment_texture(world_):
    """The Environment Texture node feeding the world's Background, or None."""
    if world_ is None or world_.node_tree is None:
        return None
    try:
        out = world_nodes.find_output(world_.node_tree, world_)
        src = world_nodes.linked_from(out.inputs["Surface"], out)
        if src is None or src[0].bl_idname != "ShaderNodeBackground":
            return None
        src = world_nodes.linked_from(src[0].inputs["Color"], src[0])
    except world_nodes.WorldError:
        return None
    if src is not None and src[0].bl_idname == "ShaderNodeTexEnvironment":
        return src[0]
    return None


def rotation_mapping(world_):
    """The Mapping node nearest the world's Environment Texture (the one the
    "Rotate lighting" control turns), or, for a world rendered by Cycles, the
    Mapping whose turn its render leaves out (world_tree.turning_mapping);
    None when there is none."""
    tex = environment_texture(world_)
    if tex is None:
        return world_tree.turning_mapping(world_)
    try:
        src = world_nodes.linked_from(world_nodes.input_socket(tex, "Vector"), tex)
    except world_nodes.WorldError:
        return None
    if src is not None and src[0].bl_idname == "ShaderNodeMapping":
        return src[0]
    return None


def add_rotation_mapping(world_):
    """Put Texture Coordinate (Generated) > Mapping in front of the world's
    Environment Texture when it has no Mapping; returns the Mapping node.
    Whatever fed the texture's Vector before feeds the Mapping now."""
    found = rotation_mapping(world_)
    if found is not None:
        return found
    tex = environment_texture(world_)
    if tex is None:
        raise world_nodes.WorldError("The world has no Environment Texture feeding its Background to rotate")
    tree = world_.node_tree
    vec = world_nodes.input_socket(tex, "Vector")
    mapping = tree.nodes.new("ShaderNodeMapping")
    mapping.name = mapping.label = "PRT Rotation"
    mapping.location = (tex.location.x - 200.0, tex.location.y)
    prior = [lk.from_socket for lk in vec.links]
    for lk in list(vec.links):
        tree.links.remove(lk)
    if prior:
        tree.links.new(prior[0], mapping.inputs["Vector"])
    else:
        coord = tree.nodes.new("ShaderNodeTexCoord")
        coord.location = (mapping.location.x - 200.0, mapping.location.y)
        tree.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    tree.links.new(mapping.outputs["Vector"], vec)
    return mapping
