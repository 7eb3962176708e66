"""Small objects baked as batches (issue 24): the per-object fixed work once per
batch.

A bake of many small objects (props, debris, foliage cards) used to pay, per
object, an early-stop pilot of 32 vertices and an error estimate of 64 vertices
x 4 replicates at the reference order: for a 162-vertex icosphere more rays than
its own bake.  Here consecutive small objects (fewer than ``SMALL_OBJECT``
vertices each, in the job's order) form batches of at most ``BATCH_VERTICES``
vertices, and a batch does that work once, as one object of its size would:

* the pilot (bake/early_stop.py) picks its vertices evenly spaced over the
  batch's valid vertices taken in order, and the batch's objects share its
  threshold;
* the error estimate's vertices (estimate.ESTIMATE_VERTICES) are shared out
  among the batch's objects by their vertex counts, at least
  ``MIN_ESTIMATE_VERTICES`` each, so every object's estimate is still its own,
  from its own vertices and replicates.

Batches depend only on the objects and their vertex counts, in the job's order,
so every share of a chunked bake (parts.py) forms the same ones and picks the
same vertices.  An object alone in its batch (a large one, or a small one
between large ones) is baked exactly as before.
"""
import numpy as np

#: Objects with fewer vertices than this are batched.
SMALL_OBJECT = 4096
#: A batch holds at most this many vertices (about one mid-sized object).
BATCH_VERTICES = 16384
#: Estimate vertices of each object of a batch, at least.
MIN_ESTIMATE_VERTICES = 2


def group(names, counts, small=None, limit=None):
    """Batches of object names (lists, in order): runs of consecutive small
    objects (fewer than ``small`` vertices, default SMALL_OBJECT) cut before they
    would pass ``limit`` vertices (BATCH_VERTICES); every other object alone."""
    small = SMALL_OBJECT if small is None else small
    limit = BATCH_VERTICES if limit is None else limit
    out, run, total = [], [], 0
    for name, n in zip(names, counts):
        n = int(n)
        if n >= small:
            if run:
                out.append(run)
                run, total = [], 0
            out.append([name])
            continue
        if run and total + n > limit:
            out.append(run)
            run, total = [], 0
        run.append(name)
        total += n
    if run:
        out.append(run)
    return out


def estimate_vertices(counts, vertices, least=MIN_ESTIMATE_VERTICES):
    """Estimate vertices of each object of a batch ((k,) counts, valid vertices):
    ``vertices`` shared out by count (largest remainders), at least ``least``
    each (none for an object without a valid vertex); one object gets ``vertices``."""
    counts = np.asarray(counts, dtype=np.int64)
    if len(counts) == 1:
        return [int(vertices)]
    total = int(counts.sum())
    if total == 0:
        return [0] * len(counts)
    share = vertices * counts / total
    base = np.floor(share).astype(np.int64)
    rest = int(vertices) - int(base.sum())
    order = np.argsort(-(share - base), kind="stable")
    base[order[:rest]] += 1
    out = np.where(counts > 0, np.maximum(base, least), 0)
    return [int(v) for v in out]


class Batches:
    """The batches of a job's targets (geometry.BakeTarget, in the job's order)."""

    def __init__(self, targets, small=None, limit=None):
        self.by_name = {t.object_name: t for t in targets}
        names = [t.object_name for t in targets]
        self.groups = group(names, [t.vertex_count for t in targets], small, limit)
        self.of = {name: g for g in self.groups for name in g}

    def members(self, name):
        """The targets of the batch of object ``name`` (itself alone when unbatched)."""
        return [self.by_name[n] for n in self.of.get(name, [name])]

    def estimate_vertices(self, name, valid_counts, vertices):
        """Estimate vertices of object ``name``; ``valid_counts``: name -> its valid vertices."""
        names = self.of.get(name, [name])
        counts = [valid_counts(n) for n in names]
        return estimate_vertices(counts, vertices)[names.index(name)]
