"""What a finished object's bake keeps in memory until the commit (issue 24).

A bake holds every object's results until ``BakeJob.commit`` writes them all in
one transaction (blender/storage.py stages and swaps them in, so Esc or an error
leaves every mesh as it was).  Held in float64, a scene's transfer alone is
200 bytes per vertex at order 5 while the next objects are baked.  So as soon as
an object's passes end its arrays are cut to what storage keeps of them: the
transfer and the sun visibility in float32 (storage writes them as float32 RGBA,
converting the same values the same way, so the stored bake is bit for bit the
one it was) and the relit colours in float32 (only reports and tools read them;
the stored colours are made from the irradiance, kept in float64 so that they
too are unchanged).

The sun normals too are cut to float32 (storage writes them as float32), but not
in Bake to Image, whose texel weights are made from them at the commit.

The bake targets (blender/bake_target.py: normals, offsets, adjacency, contact
state) are let go as soon as no later pass reads them (``let_go``): those of a
batch once its last object is done, so the next objects' passes do not hold
them (53 MB for a 489k-vertex sphere); and once every pass is done the
job lets go of the scene's geometry and ray tree before the commit
(``BakeJob.release_scene``).

Kept as they are: a share of a chunked bake (its part file holds the float64
transfer that the merge relights), an INTERREFLECTED bake (the bounce pass works
on every object's float64 transfer), an unchanged object (only relit), and a
transfer storage would refuse (non-finite, beyond float32), so that the commit
still names the problem in its own words.
"""
import numpy as np

_BIG = float(np.finfo(np.float32).max)


def storable(values):
    """True when ``values`` convert to float32 unchanged in kind: finite and within range."""
    if values.size == 0:
        return True
    top = float(np.abs(values).max())
    return np.isfinite(top) and top <= _BIG


def _as_float32(values):
    values = np.asarray(values)
    return values if values.dtype == np.float32 else values.astype(np.float32)


def keep_for_commit(job, res):
    """Cut ``res`` (a finished results.ObjectResult) to what the commit needs, in place."""
    if res.share is not None or res.skipped or job.settings.mode == 'INTERREFLECTED':
        return res
    if res.transfer is not None and storable(res.transfer):
        res.transfer = _as_float32(res.transfer)
    if res.relit is not None and storable(res.relit):
        res.relit = _as_float32(res.relit)
    if res.sun is not None:
        vis, normals = res.sun
        vis = np.asarray(vis)
        if storable(vis):
            vis = _as_float32(vis)
        if normals is not None and job.texel_targets is None and storable(np.asarray(normals)):
            normals = _as_float32(normals)
        res.sun = (vis, normals)
    return res


def let_go(job, targets, k):
    """After the passes of object ``k`` (of ``job.objects``): drop the bake targets no
    later pass reads, in ``targets`` (the job's list, in place) and ``job.batches``:
    those of ``k``'s batch once ``k`` is its last object (a batch's next objects
    read its earlier members' normals).  Every target is kept for an INTERREFLECTED
    bake (the bounce pass reads them all) and for Bake to Image (its commit reads
    the texel targets)."""
    if job.settings.mode == 'INTERREFLECTED' or job.texel_targets is not None:
        return
    name = targets[k].object_name
    batches = job.batches
    group = batches.of.get(name, [name]) if batches is not None else [name]
    if name != group[-1]:
        return
    for i in range(k + 1):
        if targets[i] is not None and targets[i].object_name in group:
            targets[i] = None
    if batches is not None:
        for n in group:
            batches.by_name.pop(n, None)
