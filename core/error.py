"""Error measures and the bake's own error estimate.

One definition of error is used everywhere (report, benchmark, tests):
relative RMSE over all vertices and RGB channels,
    rel_rmse(x, ref) = sqrt(mean((x - ref)^2)) / sqrt(mean(ref^2)).
"""
import numpy as np

from .sh import MAX_ORDER


def rel_rmse(values, reference):
    values = np.asarray(values, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    denom = np.sqrt(np.mean(reference ** 2))
    if denom == 0.0:
        return float(np.sqrt(np.mean(values ** 2)))
    return float(np.sqrt(np.mean((values - reference) ** 2)) / denom)


def max_rel_err(values, reference):
    """Largest per-vertex colour error, relative to the reference's RMS level."""
    values = np.asarray(values, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    denom = np.sqrt(np.mean(reference ** 2))
    err = np.abs(values - reference).max(initial=0.0)
    return float(err / denom) if denom > 0 else float(err)


def replicate_error(replicates, lighting, lighting_full, albedo=1.0, clamp=True,
                    control=None, noise_std=None, weights=None):
    """Mean squares of a bake's error on a vertex subset, from independent randomisations.

    replicates: (K, S, n_full) transfer of S vertices (a random subset of the
        mesh), estimated K >= 2 times with the bake's own estimator (same rays
        per vertex, same sampler, same adaptive rule) but each time with an
        independent per-vertex randomisation (another seed), at the reference
        order H, n_full = H^2 >= n.
    lighting: (n, 3) the bake's lighting (its order, deringed as baked).
    lighting_full: (n_full, 3) the reference lighting: the same world projected
        at order H with no deringing.
    albedo: scalar, (3,) or (S, 3).
    clamp: the bake stores max(relit, 0) (core.relight.clamp_negative), so b is
        clamped too; it matters where low orders ring under a sun.
    control: optional (S, n_full) analytic unshadowed transfer of the subset (the
        control variate of the truncation, see ``combine``).
    noise_std: optional (K, S, 3) the estimator's own standard error of each
        replicate's relit colour (the ratio estimator of the noise in ``combine``).
    weights: optional (S,) weights of the subset's vertices in every mean (they
        need not sum to 1: each mean is sum w_s x_s / sum w_s); an unequal-
        probability subset passes 1 / (its probability) here.  Default: equal.

    Per replicate j and vertex s, b_js = max(relit(T_js[:n], lighting), 0) is
    what the bake would store, f_js = relit(T_js, lighting_full) an unbiased
    estimate of the exact value (up to what lies beyond order H), and
    d_js = f_js - b_js the part that the band limit, the deringing and the clamp
    take off, carried through the *shadowed* transfer (not an unshadowed proxy).

    Returns a dict of mean squares per vertex and channel (absolute units):
    "noise": var_j(b_js) (ddof 1) averaged over the subset, an unbiased estimate
    of the estimator's own variance whatever its convergence rate (randomised
    QMC or iid); "truncation": the subset mean of (E_j d_js)^2, each estimated
    without bias as mean_j(d)^2 - var_j(d) / K; "reference" (of f, the same way)
    and "bake" (of b); with control, "control" (the subset mean of d_u^2, d_u
    the truncation of the analytic transfer) and with noise_std, "noise_std"
    (mean of noise_std^2).  The bake's expected squared error is noise +
    truncation: the cross term vanishes as the estimator is unbiased.
    """
    from .relight import relight
    t = np.asarray(replicates, dtype=np.float64)
    if t.ndim != 3 or t.shape[0] < 2:
        raise ValueError(f"replicates must have shape (K >= 2, S, n), got {t.shape}")
    k, s, nf = t.shape
    lig = np.asarray(lighting, dtype=np.float64)
    full = np.asarray(lighting_full, dtype=np.float64)
    if full.shape[0] != nf or lig.shape[0] > nf:
        raise ValueError(f"lighting_full must match the replicates' {nf} coefficients "
                         f"and lighting ({lig.shape[0]}) must not exceed them")
    out = {"noise": 0.0, "truncation": 0.0, "reference": 0.0, "bake": 0.0}
    if control is not None:
        out["control"] = 0.0
    if noise_std is not None:
        out["noise_std"] = 0.0
    if s == 0:
        return out
    n = lig.shape[0]
    alb = np.asarray(albedo, dtype=np.float64)

    def cut_and_full(tr, albedo_rows):
        b = relight(tr[:, :n], lig, albedo_rows).astype(np.float64)
        if clamp:
            b = np.maximum(b, 0.0)
        return b, relight(tr, full, albedo_rows).astype(np.float64)

    b, f = cut_and_full(t.reshape(k * s, nf), np.tile(alb, (k, 1)) if alb.ndim == 2 else alb)
    b, f = b.reshape(k, s, 3), f.reshape(k, s, 3)

    w = np.ones(s) if weights is None else np.asarray(weights, dtype=np.float64).reshape(s)
    w = w / w.sum()

    def vmean(x):                   # (S, 3) -> the weighted mean over vertices and channels
        return float(w @ np.asarray(x).mean(axis=-1))

    def mean_square_of_mean(x):     # unbiased E_j[x]^2, averaged over vertices
        return vmean(x.mean(axis=0) ** 2) - vmean(x.var(axis=0, ddof=1)) / k

    out.update(noise=vmean(b.var(axis=0, ddof=1)),
               truncation=max(mean_square_of_mean(f - b), 0.0),
               reference=max(mean_square_of_mean(f), 0.0),
               bake=vmean((b ** 2).mean(axis=0)))
    if control is not None:
        bu, fu = cut_and_full(np.asarray(control, dtype=np.float64), alb)
        out["control"] = vmean((fu - bu) ** 2)
    if noise_std is not None:
        out["noise_std"] = vmean((np.asarray(noise_std, dtype=np.float64) ** 2).mean(axis=0))
    return out


def unshadowed_truncation_ms(normals, lighting, lighting_full, albedo=1.0, clamp=True):
    """Mean square (per vertex and channel) of the truncation of the analytic
    unshadowed transfer: relit at order H (lighting_full) minus the clamped relit
    at the bake's order; exact for every vertex nothing occludes."""
    from .relight import relight
    from .transfer import unshadowed_transfer
    nrm = np.asarray(normals, dtype=np.float64)
    if not len(nrm):
        return 0.0
    order_full = int(round(np.sqrt(np.asarray(lighting_full).shape[0])))
    n = np.asarray(lighting).shape[0]
    tu = unshadowed_transfer(nrm, order_full)
    b = relight(tu[:, :n], lighting, albedo).astype(np.float64)
    if clamp:
        b = np.maximum(b, 0.0)
    f = relight(tu, lighting_full, albedo).astype(np.float64)
    return float(np.mean((f - b) ** 2))


def combine(subset, bake_ms, control_ms=None, noise_std_ms=None):
    """The relative estimate of a whole object from ``replicate_error`` on a subset.

    bake_ms: mean square of the bake's relit colours over all vertices;
    control_ms: ``unshadowed_truncation_ms`` over all vertices (or a large
    sample); noise_std_ms: mean square of the bake's own per-vertex standard
    errors over all vertices.

    - truncation: control_ms + (subset truncation - subset control), a
      control variate: exact where nothing occludes, so the random subset only
      has to sample the shadowed difference;
    - noise: noise_std_ms x (subset noise / subset noise_std), a ratio
      estimator that takes *where* the noise is from every vertex and *how big*
      it is (the calibration) from the replicates; without the bake's standard
      errors (or when the subset saw no noisy vertex) the subset noise alone,
      or the bake's own figure;
    - level: the RMS of the exact value, sqrt(bake_ms + subset reference -
      subset bake), which is what rel_rmse divides by.

    Returns {"noise", "truncation", "total", "level"}: relative RMS figures,
    level absolute.
    """
    trunc = subset["truncation"]
    if control_ms is not None and "control" in subset:
        trunc = max(control_ms + subset["truncation"] - subset["control"], 0.0)
    noise = subset["noise"]
    if noise_std_ms is not None and np.isfinite(noise_std_ms):
        if subset.get("noise_std", 0.0) > 0.0:
            noise = noise_std_ms * subset["noise"] / subset["noise_std"]
        elif noise_std_ms > 0.0:
            noise = noise_std_ms
    level_ms = bake_ms + subset["reference"] - subset["bake"]
    if not level_ms > 0.0:
        level_ms = bake_ms
    level = float(np.sqrt(max(level_ms, 0.0)))
    return dict(from_mean_squares(level, noise, trunc), level=level)


def from_mean_squares(level, noise_ms, truncation_ms):
    """{"noise", "truncation", "total"} relative to an RMS level."""
    level = float(level) if level and level > 0 else 1.0
    noise = float(np.sqrt(max(noise_ms, 0.0))) / level
    trunc = float(np.sqrt(max(truncation_ms, 0.0))) / level
    return {"noise": noise, "truncation": trunc, "total": float(np.hypot(noise, trunc))}


def pool(estimates, weights):
    """One relative estimate over several objects, as rel_rmse over their
    concatenated vertices would be: estimates are dicts with "noise",
    "truncation" and "level" (the RMS reference value); weights are vertex counts."""
    w = np.asarray(weights, dtype=np.float64)
    if not len(estimates) or w.sum() <= 0:
        return {"noise": 0.0, "truncation": 0.0, "total": 0.0, "level": 0.0}
    lv = np.array([e.get("level") or 0.0 for e in estimates])
    ms = {k: float(np.sum(w * (lv * np.array([e.get(k) or 0.0 for e in estimates])) ** 2) / w.sum())
          for k in ("noise", "truncation")}
    level = float(np.sqrt(np.sum(w * lv ** 2) / w.sum()))
    return dict(from_mean_squares(level, ms["noise"], ms["truncation"]), level=level)



def truncation_order(order):
    """Order of the reference projection used to estimate SH truncation."""
    return min(MAX_ORDER, max(2 * order, order + 4))
