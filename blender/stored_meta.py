"""A baked mesh's metadata decoded once while it is unchanged (relights read it for
every object, every time; storage.read_meta decodes its JSON on each call)."""
from . import cache, storage

#: mesh pointer -> (the stored metadata string, its decoded dict).
_DECODED = cache.Cache("decoded metadata", max_entries=100000)


def read_meta_shared(mesh):
    """The stored metadata as storage.read_meta gives it, decoded again only when the
    stored string changes (any write of it, by a bake, a relight, undo or a file
    load, does): the same dict on every call, which callers must not modify."""
    raw = mesh.get(storage.META_KEY)
    if raw is None:
        return None
    key = mesh.as_pointer()
    found = _DECODED.get(key)
    if found is not None and found[0] == raw:
        return found[1]
    return _DECODED.put(key, (raw, storage.read_meta(mesh)))[1]
