"""The early-stop threshold of one object, or of a batch of small objects
(bake/batches.py: one pilot and threshold for the batch) (core.stopping): the band
energy beyond the order from a pilot of its own rays on fixed vertices, against
the test worlds (core/reference_spectra.py).

The pilot: ``PILOT_VERTICES`` vertices evenly spaced by index over the object's
vertices with a normal (a batch's: over its objects' taken in order; so every
share of a chunked bake picks the same ones and finds the same threshold), each estimated twice at the truncation reference
order H with the budget's rays and two independent randomisations; the mean of
the products of the two is an unbiased estimate of the band energy. Vertices the
exact bound test finds open have the analytic energy and cast nothing. The
pilot's rays are reported apart (``early_stop.pilot_rays``)."""
import time

import numpy as np

from ..core import sampling, stopping, transfer
from ..core.error import truncation_order
from ..core.reference_spectra import SPECTRA

PILOT_VERTICES = 32
#: The early stop runs only where the pilot predicts it saves at least this share of
#: the traced rays: its rounds cost more casts, copies and sums, and the rays it
#: saves are the cheap ones (of nearly open vertices, mostly culled, and of nearly
#: closed ones). Measured (process CPU time of the object's bake, early stop
#: against every ray, docs/speed.md): the seed paper's ground, 47% fewer rays,
#: 0.79x; its Suzanne, 9% fewer, 1.20x (at BUDGET_FACTOR 4: 21-23% fewer, 1.08-1.10x;
#: 56-61% fewer, 0.88x). Break-even about 40%.
MIN_SAVING = 0.4
#: Seeds of the pilot's two randomisations, apart from the bake's and the estimate's.
PILOT_SALT = 0x57_0B_5EED
#: Orders the test spectra reach: H = truncation_order(order) must be at most their bands.
MAX_ORDER = 16


def applies(settings):
    """Whether a bake with these settings stops early: SHADOWED (not INTERREFLECTED,
    whose bounces carry a vertex's direct noise to the vertices that see it, which
    the rule does not bound), no noise target of the user's (that is the adaptive
    rounds' rule), the early stop on, a budget of at least two rounds and an order
    the test spectra cover."""
    return (bool(settings.early_stop) and settings.mode == 'SHADOWED'
            and float(settings.noise_target) == 0.0 and not isinstance(settings.order, str)
            and int(settings.order) <= MAX_ORDER
            and len(stopping.rounds(settings.rays,
                                    stopping.first_round(settings.rays, settings.first_rays))) > 1)


def _pilot(target, pick, settings, cells, high):
    """(band energy (len(pick), high), visible fraction of the traced ones, rays cast)
    of the pilot vertices ``pick`` of ``target``."""
    open_ = np.zeros(pick.size, dtype=bool)
    if cells is not None:
        open_ = cells.open_hemisphere(target.positions[pick], target.normals[pick], target.offsets[pick])
    energy = np.zeros((pick.size, high))
    energy[open_] = stopping.unshadowed_band_energy(high)
    traced = pick[~open_]
    cast = 0
    visible = np.ones(0)
    if traced.size:
        reps = []
        for r in range(2):
            seeds = sampling.vertex_seeds((int(settings.seed) ^ PILOT_SALT) + r, traced)
            res = transfer.shadowed_transfer(target.normals[traced], high, int(settings.rays),
                                             target.occlusion(traced, cull=settings.leave_out), seeds,
                                             ray_batch=int(settings.ray_batch))
            reps.append(res.transfer)
            cast += res.rays_cast
            if r == 0:
                visible = 1.0 - res.occluded_fraction
        prod = reps[0] * reps[1]
        energy[~open_] = np.stack([prod[:, l * l:(l + 1) ** 2].sum(axis=1) for l in range(high)], axis=1)
    return energy, visible, cast


def threshold(targets, settings, cells=None):
    """(tau, detail) of ``targets`` (a geometry.BakeTarget, or the list of a batch
    of small objects, bake/batches.py: one pilot and threshold for all of them)
    for these settings; cells: the job's OccluderCells (the exact open test), or None.
    The pilot vertices are evenly spaced over the valid vertices of the targets
    taken in order (one target: over its own, as ever)."""
    t0 = time.perf_counter()
    targets = list(targets) if isinstance(targets, (list, tuple)) else [targets]
    order = int(settings.order)
    high = truncation_order(order)
    cands = [np.flatnonzero(sampling.normalize_normals(t.normals)[1]) for t in targets]
    sizes = np.array([c.size for c in cands], dtype=np.int64)
    total = int(sizes.sum())
    detail = {"kappa": stopping.KAPPA, "pilot_vertices": 0, "pilot_rays": 0}
    if len(targets) > 1:
        detail["batch_objects"] = len(targets)
    if not total:
        return 0.0, dict(detail, tau=0.0)
    flat = np.unique(np.linspace(0, total - 1, min(PILOT_VERTICES, total)).round().astype(np.int64))
    ends = np.cumsum(sizes)
    energies, visibles, cast, picked = [], [], 0, 0
    for k, (t, cand) in enumerate(zip(targets, cands)):
        mine = flat[(flat >= ends[k] - sizes[k]) & (flat < ends[k])] - (ends[k] - sizes[k])
        if not mine.size:
            continue
        pick = np.unique(cand[mine])
        e, v, c = _pilot(t, pick, settings, cells, high)
        energies.append(e)
        visibles.append(v)
        cast += c
        picked += pick.size
    energy = np.concatenate(energies)
    visible = np.concatenate(visibles)
    tau_trunc, found = stopping.threshold(energy.mean(axis=0), order, SPECTRA)
    # Either bound lets a vertex stop (core.stopping): the larger threshold.
    tau_budget = stopping.budget_threshold(settings.rays)
    tau = max(tau_trunc, tau_budget)
    found = dict(found, tau=tau, tau_truncation=tau_trunc, tau_budget=tau_budget,
                 budget_factor=stopping.BUDGET_FACTOR)
    if tau_budget > tau_trunc:
        found["binding"] = "budget"
    first = stopping.first_round(settings.rays, settings.first_rays)
    saving = 0.0
    if visible.size:
        saving = 1.0 - float(stopping.predicted_rays(visible, settings.rays, first, tau).mean()) / settings.rays
    detail.update({k: v for k, v in found.items() if k != "worlds"}, pilot_vertices=int(picked),
                  pilot_rays=int(cast), predicted_saving=round(saving, 4),
                  seconds=round(time.perf_counter() - t0, 6))
    if saving < MIN_SAVING:
        detail["used"] = False
        detail["reason"] = (f"the pilot predicts {saving:.0%} fewer rays, below {MIN_SAVING:.0%}: "
                            f"every ray is cast (the rounds would cost more)")
        return 0.0, detail
    detail["used"] = True
    return tau, detail
