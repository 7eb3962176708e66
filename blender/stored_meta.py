"""A baked mesh's metadata decoded once while it is unchanged (relights read it for
every object, every time; storage.read_meta decodes its JSON on each call), for
vertex bakes and for lightmaps (lightmap_store.read_meta) alike."""
from . import cache, lightmap_store, storage

#: (mesh pointer, key) -> (the stored metadata string, its decoded dict).
_DECODED = cache.Cache("decoded metadata", max_entries=100000)


def _shared(mesh, key, read):
    raw = mesh.get(key) if mesh is not None else None
    if raw is None:
        return None
    found = _DECODED.get((mesh.as_pointer(), key))
    if found is not None and found[0] == raw:
        return found[1]
    return _DECODED.put((mesh.as_pointer(), key), (raw, read(mesh)))[1]


def read_meta_shared(mesh):
    """The stored metadata as storage.read_meta gives it, decoded again only when the
    stored string changes (any write of it, by a bake, a relight, undo or a file
    load, does): the same dict on every call, which callers must not modify."""
    return _shared(mesh, storage.META_KEY, storage.read_meta)


def read_lightmap_meta_shared(mesh):
    """A lightmap's metadata as lightmap_store.read_meta gives it (LightmapStoreError
    when unreadable), decoded again only when its string changes; the same dict on
    every call, which callers must not modify."""
    return _shared(mesh, lightmap_store.META_KEY, lightmap_store.read_meta)
