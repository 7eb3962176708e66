"""Every in-memory cache of the extension, in one place, cleared together.

Caches hold derived data only (projections, sun detections, transfers read from
meshes, albedos); nothing in them is saved with the file.  Each is a bounded
``Cache`` made here by name, oldest entries dropped first, and ``clear_all()``
empties every one of them: on file load (live.py's load_post handler), on
unregister, and in tests between scenes::

    _PROJECTIONS = cache.Cache("world projections", max_entries=8)
    hit = _PROJECTIONS.get(key)
    _PROJECTIONS.put(key, value)

A cache may also be bounded by bytes (``max_bytes`` with ``size=`` on put).
"""

_CACHES = {}


class Cache:
    """A dict with a bound: at most ``max_entries`` entries and ``max_bytes`` bytes
    (as given by each put's ``size``); the oldest entries go first, but the newest
    one always stays."""

    def __init__(self, name, max_entries=None, max_bytes=None):
        if name in _CACHES:
            raise ValueError(f"a cache named {name!r} exists already")
        self.name = name
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self._items = {}
        self._sizes = {}
        _CACHES[name] = self

    def get(self, key, default=None):
        return self._items.get(key, default)

    def __contains__(self, key):
        return key in self._items

    def __len__(self):
        return len(self._items)

    def put(self, key, value, size=0):
        self.pop(key)
        self._items[key] = value
        self._sizes[key] = int(size)
        while len(self._items) > 1 and (
                (self.max_entries is not None and len(self._items) > self.max_entries)
                or (self.max_bytes is not None and sum(self._sizes.values()) > self.max_bytes)):
            self.pop(next(iter(self._items)))
        return value

    def pop(self, key, default=None):
        self._sizes.pop(key, None)
        return self._items.pop(key, default)

    def keys(self):
        return list(self._items)

    def clear(self):
        self._items.clear()
        self._sizes.clear()


def clear_all():
    """Empty every cache of the extension."""
    for c in _CACHES.values():
        c.clear()


def names():
    return sorted(_CACHES)


def sizes():
    """{name: number of entries} of every cache."""
    return {name: len(c) for name, c in sorted(_CACHES.items())}
