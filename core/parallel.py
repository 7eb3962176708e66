"""Work items in a few threads, results in order: ``ordered_map``.

The bake's chunks of vertices are independent (every per-vertex result depends
only on that vertex and on object-wide values), and most of their time is spent
where the GIL is released: Embree's ray casts and numpy's array arithmetic. So
chunks run in a small thread pool, ``workers`` at a time and a few ahead, and
come back in the order given: the results are the same as one thread's, bit for
bit. ``in_worker()`` tells code that would start threads of its own (the Embree
engine's pieces) that it already runs in one of these. Pure Python.
"""
import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["ordered_map", "in_worker"]

_local = threading.local()


def in_worker():
    """True in a worker thread of ``ordered_map`` (its items already share the cores)."""
    return getattr(_local, "worker", False)


def _as_worker(fn, item):
    _local.worker = True
    return fn(item)


def ordered_map(fn, items, workers=1, ahead=None):
    """Generator of fn(item) for each item, in order, computed by ``workers``
    threads (one: in this thread), at most ``ahead`` (default 2 x workers) items
    in flight. Closing the generator early (a cancelled bake) waits for the items
    under way and starts no others; an exception in fn is raised here, in order."""
    items = list(items)
    workers = max(1, int(workers))
    if workers == 1 or len(items) < 2:
        for item in items:
            yield fn(item)
        return
    ahead = max(workers, int(ahead or 2 * workers))
    pool = ThreadPoolExecutor(workers, thread_name_prefix="prt-bake")
    pending = []
    try:
        pending = [pool.submit(_as_worker, fn, item) for item in items[:ahead]]
        nxt = len(pending)
        while pending:
            result = pending.pop(0).result()
            if nxt < len(items):
                pending.append(pool.submit(_as_worker, fn, items[nxt]))
                nxt += 1
            yield result
    finally:
        for f in pending:
            f.cancel()
        pool.shutdown(wait=True)
