"""Only the rays the error needs: a vertex stops casting once more rays would no
longer change what its transfer is used for (issue 17).

A shadowed bake's error against the exact integral is noise (the rays) plus SH
truncation (the order): noise^2 + truncation^2. Casting on at a vertex whose
noise is already well below the object's truncation changes that sum very
little. But the transfer is made to be relit under *other* worlds, and the
truncation depends on the world: a smooth sky truncates far less than a sunny
one. So the rule here is not tuned to the bake's world alone:

The noise of a vertex after R rays, under world j turned at random (below),
is c(R)^2 v (1 - v) / (R - 1) |L_j|^2 / (4 pi): the world enters only as one
factor, the same for every vertex. A vertex stops after a round when either
bound holds:

The budget bound (``budget_threshold``, issue 25). Its noise is at most
``BUDGET_FACTOR`` times the noise the full budget B leaves at its worst vertex
(v = 1/2): c(R)^2 v (1 - v) / (R - 1) <= BUDGET_FACTOR c(B)^2 (1/4) / (B - 1).
The world factor cancels, so this holds under every world and every rotation:
no stopped vertex is more than sqrt(BUDGET_FACTOR) = 1.41 times as noisy as the
worst vertex the full bake keeps anyway (in expectation over rotations).

The truncation bound (``threshold``, issue 17). For every test world j
and on average over all orientations of that world, its relit noise is at most
``KAPPA`` times the object's relit truncation error under that world:

    noise_j(v)^2 <= KAPPA^2 truncation_j^2       for all j.

Averaged over orientations (an isotropic random rotation of world j), both
sides have closed forms in the transfer's coefficients, band by band:

- noise: the relit noise is (1/R) sum_k (vis_k - v) Y(w_k) . L (core.transfer).
  Under a random rotation E[(Y(w) . L)^2] = |L|^2 / (4 pi) for every direction
  w (the addition theorem: sum_m Y_lm(w)^2 = (2l + 1) / (4 pi)), so
  noise_j^2 = c(R)^2 v (1 - v) / (R - 1) |L_j|^2 / (4 pi), v the vertex's visible
  fraction, c(R) the low-discrepancy calibration (core.adaptive.calibrated_std)
  times the quality of the strided subset (``PREFIX_QUALITY``). This is the
  noise of the transfer coefficients themselves, each band weighted by world
  j's power in it.
- truncation: truncation_j^2 = (1 / pi^2) sum_{l = L}^{H - 1} S_jl E_l, with
  S_jl = P_jl / (2l + 1) world j's power per coefficient of band l and E_l the
  object's mean energy sum_m T_lm^2 of its *shadowed* transfer in band l beyond
  the order L (up to the estimate's reference order H), measured by a pilot of
  two independent randomisations on a fixed set of vertices (bake/early_stop.py:
  their product is unbiased).

So the truncation bound is c(R)^2 v (1 - v) / (R - 1) <= tau_truncation, one
threshold per object, ``KAPPA^2 min_j 4 pi truncation_j^2 / |L_j|^2``
(``threshold``), and a vertex stops when that expression is at most
tau = max(tau_truncation, tau_budget) (bake/early_stop.py).
Where all R rays agree (v = 0 or 1) the noise estimate is 0, but the rays may
have missed an occluder (or a gap) of up to about 1/R of the cosine lobe: such
a vertex stops only when (1/R)^2 <= tau. (The occluders' cone bound of
core.adaptive could let some of those stop sooner; measured, it cost more time
than the rays it saved.)

The test worlds: Blender's eight bundled HDRIs, each as it is and without its
suns (core/reference_spectra.py). The bake's own world plays no part, so the
same rays are cast whatever the world: the transfer is as good for the next
world as for this one, and a bake whose only change is the world is still
skipped as unchanged. The smoothest test world (``sunset`` without its sun,
under which order 5 truncates least) usually sets tau_truncation; at order 5
and 256 rays it is below the budget bound, which then sets tau (at order 3 the
truncation bound is the larger).

The rounds (``rounds``). Each vertex casts subsets of its own budget's ray set
(core.sampling's low-discrepancy set of ``rays`` directions, with the bake's
own seeds): first every s-th ray (s the largest power of two that leaves at
least ``first`` rays), then every s/2-th, ... then all. A vertex that goes to
the budget has cast exactly the fixed bake's rays, and its transfer is the
fixed bake's, bit for bit: stopping costs the vertices that need every ray
nothing (independent rounds pooled together lose 8% of noise at the budget,
README). A strided subset of a Fibonacci lattice is itself a rank-1 lattice,
somewhat less even than a fresh one of the same size (``PREFIX_QUALITY``).

Everything here is per vertex and per object (tau), so a bake split into any
chunks or shares, in any process, is bit-identical. Pure numpy.
"""
import numpy as np

from .adaptive import AdaptiveResult, calibrated_std
from .sampling import directions_at, normalize_normals, vertex_seeds
from .transfer import clamped_cosine_zonal, shadowed_transfer, unshadowed_transfer

__all__ = ["KAPPA", "BUDGET_FACTOR", "PREFIX_QUALITY", "rounds", "useful_rounds", "predicted_rays",
           "first_round", "band_energy",
           "unshadowed_band_energy", "threshold", "budget_threshold", "nested_transfer"]

#: Noise at most this fraction of the truncation, in every test world.
KAPPA = 0.5
#: The budget bound (``budget_threshold``): a stopped vertex's noise variance at
#: most this many times the one the full budget leaves at its worst vertex (v =
#: 1/2), so its standard error at most sqrt(BUDGET_FACTOR) = 1.41 times that.
BUDGET_FACTOR = 2.0
#: RMS transfer error of every s-th ray of an n-ray low-discrepancy set against a
#: fresh set of the same size (n / s rays), by stride s, rounded up: measured on
#: 150 random normals each under its own half-space occluder, order 5, 8 seeds,
#: n = 256, 512 and 1024 (stride 2: 1.11-1.17, 4: 1.22-1.54, 8: 1.42-1.90,
#: 16: 1.22-1.26, 32: 1.08; tests/test_stopping.py measures them again).
PREFIX_QUALITY = {1: 1.0, 2: 1.25, 4: 1.6, 8: 2.0, 16: 1.35, 32: 1.2}
#: For larger strides (budgets over 1024 rays): the worst of the table.
PREFIX_QUALITY_DEFAULT = 2.0


def rounds(rays, first=32):
    """The rounds of a budget: [(stride s, the indices new in it)], strides falling
    by half to 1, the first leaving at least ``first`` rays. One round (stride 1)
    when the budget is below twice ``first``."""
    rays, first = int(rays), max(1, int(first))
    s = 1
    while rays % (2 * s) == 0 and rays // (2 * s) >= first:
        s *= 2
    out, seen = [], np.zeros(rays, dtype=bool)
    while s >= 1:
        idx = np.arange(0, rays, s)
        out.append((s, idx[~seen[idx]]))
        seen[idx] = True
        s //= 2
    return out


def useful_rounds(rays, first, tau, sampler="low_discrepancy"):
    """``rounds`` without the rounds after which no vertex could stop under ``tau``
    (their rays go into the next round): after R rays the smallest estimate is
    c(R)^2 / R^2 (one ray of R disagreeing) or (1/R)^2 (all agreeing). One round
    means the plain fixed bake."""
    plan = rounds(rays, first)
    out, carry = [], []
    for j, (s, new) in enumerate(plan):
        r = len(np.arange(0, int(rays), s))
        c = float(calibrated_std(1.0, r, sampler)) * _quality(s)
        carry.append(new)
        if j + 1 == len(plan) or min(c * c, 1.0) / (r * r) <= tau:
            out.append((s, np.concatenate(carry)))
            carry = []
    return out


def predicted_rays(visible, rays, first, tau, sampler="low_discrepancy"):
    """The rays each vertex of visible fractions ``visible`` (K,) would cast under
    ``tau``, its v taken as what every round sees: the first round whose rule it
    meets (``nested_transfer``), else the budget."""
    v = np.asarray(visible, dtype=np.float64)
    out = np.full(v.shape, float(rays))
    for s, _ in reversed(useful_rounds(rays, first, tau, sampler)[:-1]):
        r = len(np.arange(0, int(rays), s))
        c = float(calibrated_std(1.0, r, sampler)) * _quality(s)
        agree = (v <= 0.0) | (v >= 1.0)
        est = np.where(agree, (1.0 / r) ** 2, c * c * v * (1.0 - v) / (r - 1))
        out[est <= tau] = r
    return out


def unshadowed_band_energy(order):
    """sum_m T_lm^2 of the unshadowed transfer per band l < order (any normal)."""
    a = clamped_cosine_zonal(order)
    return a * a * (2.0 * np.arange(order) + 1.0) / (4.0 * np.pi)


def band_energy(first, second):
    """Per band, the mean over vertices of sum_m T_lm^2, unbiased from two
    independent estimates (K, H^2) of the same transfers: mean of the products."""
    a, b = np.asarray(first, dtype=np.float64), np.asarray(second, dtype=np.float64)
    order = int(round(np.sqrt(a.shape[1])))
    prod = (a * b).mean(axis=0) if len(a) else np.zeros(a.shape[1])
    return np.array([prod[l * l:(l + 1) ** 2].sum() for l in range(order)])


def threshold(energy, order, spectra, kappa=KAPPA):
    """tau (module docstring) and what set it.

    energy (H,): the object's mean band energy of its shadowed transfer (bands
    0..H-1, H > order); spectra: {name: band powers P_l, at least H of them}.
    Returns (tau, {"kappa", "tau", "binding": the world with the smallest tau,
    "truncation": its relative truncation, "worlds": {name: relative truncation}}).
    tau is 0 (no vertex stops) when some world has no truncation at all.
    """
    e = np.asarray(energy, dtype=np.float64)
    H, L = len(e), int(order)
    best, detail = None, {"kappa": float(kappa), "worlds": {}}
    for name, p in spectra.items():
        p = np.asarray(p, dtype=np.float64)[:H]
        if len(p) < H:
            continue
        per = p / (2.0 * np.arange(H) + 1.0) * np.maximum(e, 0.0) / np.pi ** 2
        trunc2, level2, power = per[L:].sum(), per[:L].sum(), p[:L].sum()
        if not power > 0.0:
            continue
        tau = kappa * kappa * 4.0 * np.pi * trunc2 / power
        detail["worlds"][name] = float(np.sqrt(trunc2 / level2)) if level2 > 0 else 0.0
        if best is None or tau < best[0]:
            best = (float(tau), name)
    if best is None:
        best = (0.0, None)
    detail.update(tau=best[0], binding=best[1], truncation=detail["worlds"].get(best[1], 0.0))
    return best[0], detail


def budget_threshold(rays, factor=BUDGET_FACTOR, sampler="low_discrepancy"):
    """The budget bound on c(R)^2 v (1 - v) / (R - 1) (module docstring): ``factor``
    times what the full budget B = ``rays`` leaves at a vertex half in shadow,
    c(B)^2 (1/4) / (B - 1). World-free: under every world and rotation the relit
    noise is this times the same |L|^2 / (4 pi) for every vertex."""
    b = int(rays)
    if b < 2:
        return 0.0
    c = float(calibrated_std(1.0, b, sampler))
    return float(factor) * c * c * 0.25 / (b - 1)


def _quality(stride):
    return PREFIX_QUALITY.get(int(stride), PREFIX_QUALITY_DEFAULT)


def first_round(rays, first_rays=32):
    """Rays of the first round: a quarter of the budget, at least ``first_rays``.
    (Under the threshold of the test worlds a vertex rarely stops sooner: after 32
    of 256 rays it would need v (1 - v) below about 0.005; each round costs a pass.)"""
    return max(int(first_rays), int(rays) // 4)


def nested_transfer(normals, order, rays, occluded_for, vertex_ids, seed, tau, lighting=None, *,
                    first=32, open_mask=None, sampler="low_discrepancy", ray_batch=256):
    """Shadowed transfer of K vertices with early stops (module docstring).

    As core.adaptive.adaptive_transfer (same arguments and result), but the
    rounds are strided subsets of each vertex's own ``rays``-ray set (seeds
    ``vertex_seeds(seed, vertex_ids)``, the fixed bake's), the first of at least
    ``first`` rays, and a vertex stops after a round when its rotation-averaged
    noise (or, where its rays agree, what they may have missed) is within ``tau``
    (``threshold``).
    """
    unit, valid = normalize_normals(normals)
    k = len(unit)
    ids = np.asarray(vertex_ids, dtype=np.int64)
    seeds = vertex_seeds(seed, ids)
    n = int(order) ** 2
    rays = int(rays)
    transfer = unshadowed_transfer(np.asarray(normals, dtype=np.float64), order)
    noise, miss = np.zeros((k, 3)), np.zeros((k, 3))
    per_vertex = np.zeros(k, dtype=np.int64)
    open_ = np.zeros(k, dtype=bool) if open_mask is None else np.asarray(open_mask, dtype=bool) & valid
    active = np.flatnonzero(valid & ~open_)
    if not active.size:
        return AdaptiveResult(transfer=transfer, noise=noise, rays=per_vertex, open=open_,
                              valid=valid, rays_cast=0, miss=miss)
    plan = useful_rounds(rays, first, tau, sampler)
    # Columns in the order the rounds cast them: round j fills [ends[j-1], ends[j]).
    order_cast = np.concatenate([new for _, new in plan])
    ends = np.cumsum([len(new) for _, new in plan])
    occ = np.zeros((active.size, rays), dtype=bool)
    kept = np.empty((active.size, rays, 3))              # the directions, for the sums
    blocked = np.zeros(active.size, dtype=np.int64)
    last = np.full(active.size, len(plan) - 1)           # each vertex's last round
    live = np.arange(active.size)
    for j, (s, new) in enumerate(plan):
        rows = active[live]
        cast = occluded_for(rows)
        everyone = live.size == active.size
        for b0 in range(0, len(new), ray_batch):
            part = new[b0:b0 + ray_batch]
            cols = slice(ends[j] - len(new) + b0, ends[j] - len(new) + b0 + len(part))
            dirs = directions_at(sampler, rays, part, unit[rows], seeds[rows])
            hit = np.asarray(cast(dirs), dtype=bool)
            if everyone:
                kept[:, cols], occ[:, cols] = dirs, hit
            else:
                kept[live, cols], occ[live, cols] = dirs, hit
            blocked[live] += hit.sum(axis=1)
        if j + 1 == len(plan):
            break
        r = int(ends[j])
        v = 1.0 - blocked[live] / r
        c = float(calibrated_std(1.0, r, sampler)) * _quality(s)
        est = c * c * v * (1.0 - v) / (r - 1)
        agree = (blocked[live] == 0) | (blocked[live] == r)
        est[agree] = (1.0 / r) ** 2
        stop = est <= tau
        last[live[stop]] = j
        live = live[~stop]
        if not live.size:
            break
    lig = None if lighting is None else np.asarray(lighting, dtype=np.float64)
    if lig is not None:
        lk = np.zeros((n, 3))
        m = min(n, len(lig))
        lk[:m] = lig[:m]
    for j in np.unique(last):
        group = np.flatnonzero(last == j)
        rows = active[group]
        r = int(ends[j])
        # Back to the set's own order (for the budget: the fixed bake's, bit for bit).
        sort = np.argsort(order_cast[:r], kind="stable")
        cum = order_cast[:r][sort]
        pick = (group[:, None], sort[None, :])          # one gather, not two
        res = shadowed_transfer(np.asarray(normals, dtype=np.float64)[rows],
                                order, rays, None, seeds[rows], lig, sampler=sampler,
                                ray_batch=ray_batch, indices=cum, known=occ[pick],
                                directions=kept[pick])
        s = plan[j][0]
        if lig is not None:         # (``transfer`` still holds these rows' unshadowed transfer)
            mu = np.abs(transfer[rows] @ lk) / np.pi
        transfer[rows] = res.transfer
        per_vertex[rows] = r
        if res.relit_std is not None:
            noise[rows] = calibrated_std(res.relit_std, r, sampler) * _quality(s)
        blocked = np.rint(res.occluded_fraction * r).astype(np.int64)
        if lig is not None:
            agree = (blocked == 0) | (blocked == r)
            miss[rows] = np.where(agree[:, None], mu / r, 0.0)
    return AdaptiveResult(transfer=transfer, noise=noise, rays=per_vertex, open=open_, valid=valid,
                          rays_cast=int(per_vertex.sum()), miss=miss)

