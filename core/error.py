"""Error measures and the bake's own error estimate.

One definition of error is used everywhere (report, benchmark, tests):
relative RMSE over all vertices and RGB channels,
    rel_rmse(x, ref) = sqrt(mean((x - ref)^2)) / sqrt(mean(ref^2)).
"""
import numpy as np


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


def estimate(relit, noise_std=None, truncated_relit=None, full_relit=None):
    """The bake's predicted rel_rmse against the exact integral, split in parts.

    relit: (V, 3) relit colours of this bake.
    noise_std: (V, 3) per-vertex standard error of the Monte Carlo estimate, or None
        (analytic transfer has no noise).
    truncated_relit, full_relit: (V, 3) the same surface relit with the lighting
        cut at the bake's order and at a higher order; their difference carries the
        lighting energy beyond the order through the transfer.
    Returns {"noise", "truncation", "total"} as relative RMS figures; noise and
    total are None when the noise cannot be estimated (a single ray per vertex).
    """
    level = np.sqrt(np.mean(np.asarray(relit, dtype=np.float64) ** 2))
    level = level if level > 0 else 1.0
    noise = 0.0 if noise_std is None else float(np.sqrt(np.mean(np.asarray(noise_std) ** 2)) / level)
    if not np.isfinite(noise):
        noise = None            # e.g. one ray per vertex: no sample variance
    trunc = 0.0
    if truncated_relit is not None and full_relit is not None:
        diff = np.asarray(full_relit, dtype=np.float64) - np.asarray(truncated_relit, dtype=np.float64)
        trunc = float(np.sqrt(np.mean(diff ** 2)) / level)
    total = None if noise is None else float(np.hypot(noise, trunc))
    return {"noise": noise, "truncation": trunc, "total": total}
