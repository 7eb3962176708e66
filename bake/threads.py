"""How many threads cast a bake target's rays (the ray engine's: Embree lets go of
the GIL, the BVHTree does not), and what the casts share, built before the threads
start (lazily built structures must not be built by two threads at once). The
transfer pass (shadowed.py) and the sun pass (suns.py) ask here."""

__all__ = ["engine_threads", "cast_threads"]


def engine_threads(job):
    """The ray engine's threads (1 for the BVHTree, which holds the GIL)."""
    return int(getattr(job.geometry.rays, "threads", 1))


def cast_threads(job, target):
    """How many threads cast ``target``'s rays: the engine's. What the casts share
    and build on first use is built here first."""
    threads = engine_threads(job)
    if threads > 1:
        job.geometry.cull
        target.pressed              # contact rules 3-4 (and the BVH they search)
        target.may_hit_own_faces()
        if job.settings.leave_out:
            job.occluder_cells()
    return threads
