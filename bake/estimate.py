"""The bake's error estimate (issue 5): its predicted error against the exact
integral, per object, from replicates of the bake's own estimator on a random
vertex subset (core.error.replicate_error / combine)."""
import time

import numpy as np

from ..core import error as core_error
from ..core import parallel, sampling, transfer


#: Vertices per object in the error estimate's random subset, and the number of
#: independent randomisations of the bake's estimator cast there (so the
#: estimate costs about ESTIMATE_VERTICES * ESTIMATE_REPLICATES * rays rays per
#: object, reported apart from the bake's own).
ESTIMATE_VERTICES = 64
ESTIMATE_REPLICATES = 4
#: Vertices (a random sample) for the analytic, unshadowed part of the truncation.
ESTIMATE_ANALYTIC_VERTICES = 20000
#: Share of the uniform draw in the subset's sampling probability (the rest is
#: proportional to the bake's own per-vertex variance).
ESTIMATE_UNIFORM_SHARE = 0.3


def _estimate_seed(seed, replicate):
    """A 64-bit seed of replicate r, independent of the bake's own seed streams."""
    return int(sampling.vertex_seeds(int(seed) ^ 0x5EED0E57, np.array([1 << 40 | int(replicate)]))[0])


def draw_replicates(estimator, normals, albedo, noise_std, noisy, seed, rng, scope, count,
                    order_full, replicates=ESTIMATE_REPLICATES, workers=1):
    """The replicate part of the estimate for the vertices ``scope`` (global ids):
    ``count`` of them drawn (with replacement) with probability ESTIMATE_UNIFORM_SHARE
    / len + (1 - it) x (the vertex's share of the bake's own variance, only where its
    rays disagreed, ``noisy``), then ``replicates`` randomisations of the bake's
    estimator there (see ``estimate_error``).

    A bake draws once over all valid vertices of an object; a share of a parallel or
    chunked bake draws over its own (a stratum), and ``estimate_error`` joins the
    draws of all shares.  Returns {"ids" (S,), "weights" (S,): 1 / (count x
    probability), an estimate of the stratum's total, or 1 where every vertex is
    taken once; "reps" (K, S, order_full^2); "noises" (K, S, 3) or None; "rays"}.
    The replicates run in ``workers`` threads (core.parallel: the same results).
    """
    scope = np.asarray(scope, dtype=np.int64)
    std_all = None if noise_std is None else np.nan_to_num(
        np.asarray(noise_std, dtype=np.float64), posinf=0.0)
    q = np.zeros(len(scope))
    if std_all is not None:
        q = (std_all[scope] ** 2).mean(axis=1)
        if noisy is not None:           # vertices whose rays agreed: the uniform share only
            q[~np.asarray(noisy, dtype=bool)[scope]] = 0.0
    uniform = np.full(len(scope), 1.0 / max(len(scope), 1))
    prob = uniform if q.sum() <= 0 else (ESTIMATE_UNIFORM_SHARE * uniform
                                         + (1.0 - ESTIMATE_UNIFORM_SHARE) * q / q.sum())
    if len(scope) <= int(count):
        rows_sel, weights = np.arange(len(scope)), np.ones(len(scope))
    else:
        rows_sel = np.sort(rng.choice(len(scope), size=int(count), replace=True, p=prob))
        weights = 1.0 / (int(count) * prob[rows_sel])
    sub_ids = scope[rows_sel]
    albedo = np.broadcast_to(np.asarray(albedo, dtype=np.float64), (len(normals), 3))
    reps, noises, rays = [], [], 0
    for t, nz, cast in parallel.ordered_map(
            lambda r: estimator(sub_ids, order_full, _estimate_seed(seed, r)), range(int(replicates)), workers):
        reps.append(np.asarray(t, dtype=np.float64))
        noises.append(None if nz is None else np.asarray(nz, dtype=np.float64) * albedo[sub_ids])
        rays += int(cast)
    have = std_all is not None and all(nz is not None for nz in noises)
    n_full = order_full * order_full
    return {"ids": sub_ids, "weights": weights,
            "reps": np.stack(reps) if reps else np.zeros((0, 0, n_full)),
            "noises": np.stack(noises) if have else None, "rays": int(rays)}


def share_count(valid, scope, vertices=ESTIMATE_VERTICES):
    """Vertices a share with the vertex ids ``scope`` draws, of an object whose valid
    vertices are ``valid`` (V,) bool: its part of ``vertices``, at least 1."""
    v_all = int(np.count_nonzero(valid))
    v_share = int(np.count_nonzero(np.asarray(valid)[scope]))
    return 0 if not v_share else max(1, int(round(vertices * v_share / max(v_all, 1))))


def estimate_error(estimator, normals, albedo, relit, lighting, lighting_full, noise_std=None,
                   seed=0, vertices=ESTIMATE_VERTICES, replicates=ESTIMATE_REPLICATES,
                   analytic_vertices=ESTIMATE_ANALYTIC_VERTICES, noisy=None, draws=None, workers=1):
    """The bake's predicted error against the exact integral, for one object.

    estimator(ids, order, seed) -> (transfer (len(ids), order^2), noise (len(ids), 3)
        white relit standard error or None, rays cast): the bake's own estimator
        (rays, sampler, adaptive rule, leave-out) for the global vertex ids, at any
        order, with its per-vertex randomisation drawn from ``seed``; None for an
        analytic (UNSHADOWED) bake.
    normals (V, 3), albedo (V, 3), relit (V, 3): the object's bake as stored.
    lighting: the bake's (order^2, 3) lighting (deringed); lighting_full: the same
        world at the reference order H (core.error.truncation_order), not deringed.
    noise_std: (V, 3) the bake's own per-vertex standard errors (with albedo), or None.
    noisy: (V,) bool, the vertices whose rays disagreed; only those draw the subset
        by their variance (default: wherever noise_std > 0).
    draws: the replicate draws already made (``draw_replicates``, one per share of a
        parallel or chunked bake, each over its own vertices): then no ray is cast
        here, and the estimate is stratified by share.
    workers: threads for the replicates (``draw_replicates``).

    Method (core.error.replicate_error / combine): ``replicates`` independent
    randomisations of the bake's estimator on ``vertices`` random vertices, at
    order H; the spread gives the noise, the mean the truncation carried through
    the shadowed transfer; the analytic transfer over all vertices is the
    control variate of the truncation, the bake's standard errors the ratio
    estimator of the noise.  The subset is drawn (with replacement) with
    probability 0.3 / V + 0.7 x (the vertex's share of the bake's own variance;
    only where its rays disagreed, ``noisy``) and weighted by 1 / probability.
    Measured (tests/test_error_estimate.py, 6 estimate seeds on Suzanne over a
    plane under forest, sunrise and a constant world, orders 3-8, 16-256 rays):
    estimate / error against the exact reference 0.65-1.30.  Returns (estimate {"noise", "truncation", "total"},
    detail {"method", "level", "reference_order", "vertices", "replicates",
    "rays_cast", "seconds"}).
    """
    t0 = time.perf_counter()
    unit, valid = sampling.normalize_normals(normals)
    ids_valid = np.flatnonzero(valid)
    order_full = int(round(np.sqrt(np.asarray(lighting_full).shape[0])))
    albedo = np.broadcast_to(np.asarray(albedo, dtype=np.float64), (len(unit), 3))
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5EED])
    detail = {"method": "analytic", "reference_order": order_full, "vertices": 0,
              "replicates": 0, "rays_cast": 0}
    if not len(ids_valid):
        detail.update(level=0.0, seconds=time.perf_counter() - t0)
        return {"noise": 0.0, "truncation": 0.0, "total": 0.0}, detail
    relit_v = np.asarray(relit, dtype=np.float64)[ids_valid]
    bake_ms = float(np.mean(relit_v ** 2))
    pick = ids_valid
    if len(pick) > analytic_vertices:
        pick = np.sort(rng.choice(ids_valid, size=analytic_vertices, replace=False))
    control_ms = core_error.unshadowed_truncation_ms(unit[pick], lighting, lighting_full, albedo[pick])
    if estimator is None and draws is None:
        # Analytic bake: the truncation over (a sample of) every vertex is the estimate.
        from ..core.relight import relight
        tu = transfer.unshadowed_transfer(unit[pick], order_full)
        ref_ms = float(np.mean(relight(tu, lighting_full, albedo[pick]).astype(np.float64) ** 2))
        b_ms = float(np.mean(np.maximum(relight(tu[:, :len(lighting)], lighting, albedo[pick]), 0.0)
                             .astype(np.float64) ** 2))
        sub = {"noise": 0.0, "truncation": control_ms, "reference": ref_ms, "bake": b_ms}
        est = core_error.combine(sub, bake_ms)
        detail["vertices"] = int(len(pick))
    else:
        # The subset is drawn with probability growing with the bake's own per-vertex
        # standard error (a defensive mixture with the uniform draw), and weighted by
        # 1 / probability: the vertices that carry the error (shadow edges) are
        # sampled more often, and every vertex keeps a chance.
        if draws is None:
            draws = [draw_replicates(estimator, normals, albedo, noise_std, noisy, seed, rng,
                                     ids_valid, vertices, order_full, replicates, workers)]
        draws = [d for d in draws if len(d["ids"])]
        sub_ids = np.concatenate([d["ids"] for d in draws]).astype(np.int64)
        weights = np.concatenate([d["weights"] for d in draws])
        have_std = noise_std is not None and all(d["noises"] is not None for d in draws)
        sub = core_error.replicate_error(
            np.concatenate([d["reps"] for d in draws], axis=1), lighting, lighting_full, albedo[sub_ids],
            control=transfer.unshadowed_transfer(unit[sub_ids], order_full),
            noise_std=np.concatenate([d["noises"] for d in draws], axis=1) if have_std else None,
            weights=weights)
        std_ms = None
        if have_std:
            std_all = np.nan_to_num(np.asarray(noise_std, dtype=np.float64), posinf=0.0)
            std_ms = float(np.mean(std_all[ids_valid] ** 2))
        est = core_error.combine(sub, bake_ms, control_ms, std_ms)
        detail.update(method="replicates", vertices=int(len(sub_ids)),
                      distinct_vertices=int(len(np.unique(sub_ids))),
                      replicates=int(draws[0]["reps"].shape[0]) if draws else 0,
                      rays_cast=int(sum(d["rays"] for d in draws)))
        if len(draws) > 1:
            detail["strata"] = len(draws)
    level = est.pop("level")
    detail.update(level=level, seconds=time.perf_counter() - t0)
    return est, detail
