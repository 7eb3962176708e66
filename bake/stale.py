"""Baked objects that need a re-bake before a relight can use their bake, said
in an artist's words, and remembered for the panel.

A relight (relight_job.relight_objects, Live) relights every object whose bake
still fits what the object shows, and skips the others, each with one reason:

* its mesh was edited (vertices, edges or faces added, deleted, merged or
  reordered): the stored values no longer belong to its vertices;
* an evaluated bake (baked through modifiers that change the mesh) whose
  modifiers now give another mesh;
* a bake of the mesh itself, and the object now has modifiers that change the
  mesh (a Subdivision Surface, a Mirror, ...): the stored values are per vertex
  of the mesh without them, and its shadows were cast from it;
* its PRT data is missing or unreadable;
* a lightmap (Bake to Image) whose UV map or faces changed since its bake (the
  UVs' digest differs: UVs moved, faces added or deleted, a modifier that
  changes the mesh), or whose stored transfer or metadata is missing or damaged.

``NeedsRebake`` carries the object and the reason; ``flag`` remembers it under
the mesh and its bake id (so a re-bake clears it), ``reason_for(obj)`` is what
the Object Data panel shows, and ``warning(stale)`` the one sentence a relight
reports.  A lightmap's are kept apart (``flag_lightmap``, ``lightmap_reason_for``,
under the lightmap's own bake id), since an object can have both bakes.
"""
from ..blender import cache, storage, stored_meta, targets
from ..blender.evaluated import MODIFIER
from ..blender.lightmap_store import LightmapStoreError, is_baked as has_lightmap

#: mesh pointer -> (bake id, reason) of the objects the last relights skipped.
_FLAGGED = cache.Cache("stale bakes", max_entries=100000)
#: mesh pointer -> (lightmap bake id, reason) of the lightmaps the last relights skipped.
_FLAGGED_MAPS = cache.Cache("stale lightmaps", max_entries=100000)

EDITED = "its mesh was edited since the bake, with vertices, edges or faces added, deleted or merged"
MODIFIERS_CHANGED = ("its modifiers now give another mesh than the one baked, as a modifier or the mesh "
                     "was edited since")


class NeedsRebake(storage.StorageError):
    """A baked object whose bake no longer fits it; ``reason`` in an artist's words."""

    def __init__(self, name, reason):
        super().__init__(f"'{name}' needs a re-bake: {reason}")
        self.name = name
        self.reason = reason


def changing_modifiers(obj, depsgraph=None):
    """Names of obj's viewport modifiers, when together they give a mesh with other
    vertex or corner counts than obj's own mesh (else [])."""
    mods = [m for m in obj.modifiers if m.name != MODIFIER and m.show_viewport]
    if not mods:
        return []
    mesh = obj.data
    shown = targets.evaluated_mesh(obj, depsgraph)
    if len(shown.vertices) == len(mesh.vertices) and len(shown.loops) == len(mesh.loops):
        return []
    return [m.name for m in mods]


def modifiers_reason(names):
    listed = ", ".join(f"'{n}'" for n in names)
    s = "s" if len(names) > 1 else ""
    return (f"modifier{s} {listed} now change{'' if s else 's'} its mesh, which was baked without "
            f"{'them' if s else 'it'}")


def check_modifiers(obj, meta, depsgraph=None):
    """NeedsRebake when a bake of the mesh itself (not an evaluated bake) meets
    modifiers that now change the mesh."""
    if (meta or {}).get("store") == storage.EVALUATED:
        return
    names = changing_modifiers(obj, depsgraph)
    if names:
        raise NeedsRebake(obj.name, modifiers_reason(names))


def flag(obj, meta, reason):
    _FLAGGED.put(obj.data.as_pointer(), ((meta or {}).get("bake_id"), reason))


def unflag(obj):
    _FLAGGED.pop(obj.data.as_pointer(), None)


def reason_for(obj, meta=None):
    """Why the last relight skipped ``obj`` (the same bake still stored), or None."""
    found = _FLAGGED.get(obj.data.as_pointer())
    if found is None:
        return None
    if meta is None:
        try:
            meta = storage.read_meta(obj.data)
        except storage.StorageError:
            meta = None
    return found[1] if meta is not None and meta.get("bake_id") == found[0] else None


def lightmap_changed(uv_map):
    """Why a lightmap whose UVs' digest no longer matches needs a re-bake."""
    return (f"its UV map '{uv_map}' or its faces changed since its lightmap was baked (UVs moved, "
            f"faces added or deleted, or a modifier changes the mesh)")


def _lightmap_meta(obj):
    try:
        return stored_meta.read_lightmap_meta_shared(obj.data)
    except LightmapStoreError:
        return None


def flag_lightmap(obj, reason):
    """Remember that a relight skipped ``obj``'s lightmap, under its bake id."""
    _FLAGGED_MAPS.put(obj.data.as_pointer(), ((_lightmap_meta(obj) or {}).get("bake_id"), reason))


def unflag_lightmap(obj):
    _FLAGGED_MAPS.pop(obj.data.as_pointer(), None)


def lightmap_reason_for(obj):
    """Why the last relight skipped ``obj``'s lightmap (the same lightmap still
    stored), or None; an unreadable lightmap says so."""
    found = _FLAGGED_MAPS.get(obj.data.as_pointer())
    if found is None or not has_lightmap(obj.data):
        return None
    meta = _lightmap_meta(obj)
    return found[1] if meta is None or meta.get("bake_id") == found[0] else None


def warning(stale):
    """One sentence naming the skipped objects [(name, reason)], or None."""
    if not stale:
        return None
    items = "; ".join(f"'{name}' ({reason})" for name, reason in stale)
    n = len(stale)
    return (f"{n} object{'s' if n > 1 else ''} kept {'their' if n > 1 else 'its'} old colours and "
            f"need{'' if n > 1 else 's'} a re-bake: {items}")
