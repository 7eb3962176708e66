"""Chunks of the ray loop shared by small objects (issue 24).

The shadowed loop casts an object's vertices in chunks of ``step`` vertices in
the engine's threads (core.parallel).  A small object (a 162-vertex prop) is one
chunk, so it kept one core busy and the other idle, object after object.  Here
the first object of a run of small objects of one batch (bake/batches.py) casts
its own chunks together with those of the batch's next objects, up to about
``GROUP_CHUNKS`` chunks per thread, in one ordered_map; the others' results are
kept on the job and taken by their own transfer pass.  Each chunk is the same
call on the same vertices as before (shadowed.adaptive_chunk), so the transfer
is the same bit for bit; only which thread casts it changes.

Left to cast their own: an object with a stored bake the skip-unchanged test may
keep (its pass decides), a share's merge and the analytic bake (no rays).  The
others' rays are cast, and timed, in the first object's pass.
"""
import numpy as np

from ..blender import storage
from ..core import adaptive, parallel
from .settings import RAY_MODES

#: Chunks per thread a group casts at once (a group is cast between two yields).
GROUP_CHUNKS = 2


def tolerance(job, target):
    """The noise tolerance of ``target``'s adaptive rounds (as shadowed.transfer_pass)."""
    s = job.settings
    if s.mode not in RAY_MODES:
        return 0.0
    return float(s.noise_target) * adaptive.relit_level(target.normals, s.order, job.lighting)


def _ahead(job):
    if not hasattr(job, "chunks_ahead"):
        job.chunks_ahead = {}
    return job.chunks_ahead


def culled_before(job, target):
    """The target's culled-ray count before its chunks were cast (shadowed.transfer_pass)."""
    got = _ahead(job).get(target.object_name)
    return target.culled_count if got is None else got[1]


def _castable(job, obj):
    return not (job.settings.skip_unchanged and storage.is_baked(obj.data))


def chunks(job, target, ids_all, step, tol, cast, threads, prepare):
    """The results of ``cast(target, ids, tol)`` for ``target``'s chunks
    ``ids_all[a:a + step]`` in order (a list, or an iterator when unshared);
    ``threads``: the engine's (shadowed.chunk_threads, already called for
    ``target``); ``prepare(obj, target)``: the vertex ids of this job's share of
    another object of the batch, with what its chunks build on first use built."""
    name = target.object_name
    got = _ahead(job).pop(name, None)
    if got is not None:
        return got[0]
    starts = range(0, len(ids_all), step)
    own = [(target, ids_all[a:a + step], tol) for a in starts]
    group = _group(job, target, step, threads, len(own), prepare)
    if not group:
        return parallel.ordered_map(lambda item: cast(*item), own, threads)
    items = list(own)
    spans = []
    for t, ids in group:
        tol_t = tolerance(job, t)
        first = len(items)
        items.extend((t, ids[a:a + step], tol_t) for a in range(0, len(ids), step))
        spans.append((t, first, len(items), t.culled_count))
    results = list(parallel.ordered_map(lambda item: cast(*item), items, threads))
    for t, a, b, culled0 in spans:
        _ahead(job)[t.object_name] = (results[a:b], culled0)
    return results[:len(own)]


def _group(job, target, step, threads, own_chunks, prepare):
    """[(target, its vertex ids)] of the batch's next objects cast with ``target``'s chunks."""
    batches = getattr(job, "batches", None)
    if threads < 2 or batches is None or job.parts is not None or job.settings.mode not in RAY_MODES:
        return []
    names = batches.of.get(target.object_name, [target.object_name])
    room = GROUP_CHUNKS * threads - own_chunks
    by_name = {o.name: o for o in job.objects}
    out = []
    for name in names[names.index(target.object_name) + 1:]:
        if room <= 0:
            break
        obj, t = by_name.get(name), batches.by_name[name]
        if obj is None or name in _ahead(job) or name in job.results or not _castable(job, obj):
            break
        ids = np.asarray(prepare(obj, t))
        if not len(ids):
            continue
        out.append((t, ids))
        room -= -(-len(ids) // step)
    return out
