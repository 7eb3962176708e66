"""Denoising the shadowed transfer across the surface (issue 25).

Neighbouring elements (vertices, corners, texels) see almost the same sky, so the
Monte Carlo noise of few rays can be averaged away over the mesh graph, as a
renderer denoises few samples.  What is averaged is the *occluded part* of each
element's transfer, ``D = T - Tu`` (``Tu`` the analytic unshadowed transfer of
its own normal): it is exactly zero where nothing occludes and varies with the
occluders, not with the cosine lobe, so mixing neighbours of slightly different
normals does not smear the lobe.  One pass replaces each noisy element's ``D_i``
by a weighted mean of itself (weight 1) and its graph neighbours ``j``:

    w_ij = [n_i . n_j >= MIN_NORMAL_COS]                       creases stop it
           * exp(-l_ij^2 / (2 (DISTANCE * h)^2))                 distance
           * exp(-|D_i - D_j|^2 / (2 RANGE^2 (s_i^2 + s_j^2)))   visibility edges

with ``l_ij`` the edge's length, ``h`` the object's median edge length and
``s_i^2`` the element's own expected squared transfer noise: ``transfer_variance``
(from its visible fraction and ray count alone, by the addition theorem) times a
calibration measured on the bake's own rays (``measured_calibration``: replicates
of a few elements, in coefficient space).  The last factor is the edge stop: where
two neighbours differ by more than their noise can explain (a shadow edge, a
contact shadow), they do not mix.  Elements that were not traced or whose rays all
agreed (``s_i = 0``) keep their value; elements marked ``keep`` (faces pressed on
another surface) neither change nor lend their value.

Whether it pays (``gate``): the filter trades noise for bias, and where the mesh is
coarse for its shadows (neighbours that truly differ by about the noise) the bias
wins.  ``gate`` predicts, band by band and for every test world of the early stop
(core/reference_spectra.py) and a constant one, the filtered transfer's mean
square error (the noise it keeps, from simulated noise pushed through its passes,
plus the change it made beyond the noise it removed) against the noise of the full
budget without it; the bake casts every ray where it fails.

The filter acts on transfer vectors only, never on the world: its weights depend
on the rays (visible fractions, ray counts) and the geometry, so the filtered
transfer is the same for every world it is relit with.

``apply`` repeats the same linear passes on any other per-element values (the
error estimate pushes simulated noise through it).  Pure numpy.
"""
import numpy as np

from .adaptive import calibrated_std
from .reference_spectra import SPECTRA

__all__ = ["MIN_NORMAL_COS", "RANGE", "DISTANCE", "PASSES", "element_edges", "transfer_variance",
           "visible_fraction", "Filter", "denoise", "apply", "kept_share", "gate"]

#: Neighbours whose normals differ by more than about 25 degrees do not mix.
MIN_NORMAL_COS = float(np.cos(np.radians(25.0)))
#: The edge stop: neighbours mix fully when their difference is well within
#: RANGE times the noise both carry, and hardly at all beyond about 2 RANGE
#: (measured against 4096-ray transfers, half the rays then the filter: 2 left the
#: least error on Suzanne subdivided twice, its grounds and a 31k-vertex scan; 1
#: stopped too much, 3 and 5 smeared).
RANGE = 2.0
#: Neighbours further apart than a few median edges of the object hardly mix.
DISTANCE = 2.0
#: Passes over the one-ring (a second one adds more bias than it removes noise: measured).
PASSES = 1
#: Where no calibration is measured (``measured_calibration``), the noise of real
#: shadows over the model (``transfer_variance``, whose low-discrepancy factor was
#: measured on half-space occluders): against 4096-ray transfers of Suzanne over a
#: ground, 1.3-1.4 on Suzanne and 2.0-2.8 on the ground at 32-256 rays.  (A median of
#: neighbour differences, tried first, grew with the ray count, 2.6 to 16, as the
#: true differences took over: more bias.)
NOISE_FACTOR = 2.0
#: The gate keeps the filter only where its predicted mean square error is at most
#: this share of the full budget's noise under every test world: its bias estimate is
#: itself noisy (the demo's 289-vertex ground under a constant world, 32 rays: 0.97
#: predicted, 2.8x measured), and the filtered grounds that did pay came at 0.44-0.69.
GATE_LIMIT = 0.75
#: Directed edges handled at once (memory: about 8 x order^2 bytes each).
_EDGE_BLOCK = 200_000


def element_edges(triangles, count=None):
    """The undirected edges (E, 2) int64, i < j, of triangles (T, 3) over element ids."""
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if not len(t):
        return np.zeros((0, 2), dtype=np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(axis=1)
    e = e[e[:, 0] != e[:, 1]]
    n = int(count) if count is not None else int(t.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def visible_fraction(transfer):
    """Each element's visible fraction from its shadowed transfer: the estimator
    (core.transfer) gives T_00 = v A_0 Y_00 = v sqrt(pi) / 2 exactly."""
    return np.clip(np.asarray(transfer, dtype=np.float64)[:, 0] * 2.0 / np.sqrt(np.pi), 0.0, 1.0)


def transfer_variance(visible, rays, order, sampler="low_discrepancy"):
    """(K,) the expected squared norm of an element's transfer noise, over its
    order^2 coefficients: by the addition theorem sum_m Y_lm^2 = (2l + 1) / (4 pi),
    so for R iid rays it is at most pi^2 v (1 - v) order^2 / (4 pi (R - 1)); times
    the low-discrepancy calibration c(R)^2 (core.adaptive.calibrated_std).  Zero
    where every ray agreed (v = 0 or 1) and where no ray was cast (rays 0)."""
    v = np.clip(np.asarray(visible, dtype=np.float64), 0.0, 1.0)
    r = np.broadcast_to(np.asarray(rays, dtype=np.float64), v.shape)
    out = np.zeros(v.shape)
    ok = r > 1
    if ok.any():
        c = np.array([float(calibrated_std(1.0, int(x), sampler)) for x in np.unique(r[ok])])
        cr = c[np.searchsorted(np.unique(r[ok]), r[ok])]
        out[ok] = cr * cr * np.pi * v[ok] * (1.0 - v[ok]) * int(order) ** 2 / (4.0 * (r[ok] - 1.0))
    return out


class Filter:
    """The passes one ``denoise`` made: per pass the directed edges (dst, src) and
    their weights, the elements it changed and their normalisers; ``apply``
    repeats them on other values.  ``reduction``: each element's predicted noise
    variance after the passes over before (1 where it was not changed)."""

    def __init__(self, count):
        self.count = int(count)
        self.passes = []            # (dst, src, w, changed (K,) bool, den (K,))
        self.reduction = np.ones(self.count)
        self.edges = 0
        self.calibration = 1.0

    def summary(self):
        """A report's view: passes, edges kept, elements changed, the predicted noise."""
        changed = np.zeros(self.count, dtype=bool)
        for p in self.passes:
            changed |= p[3]
        red = self.reduction[changed]
        return {"passes": len(self.passes), "edges": int(self.edges), "calibration": round(self.calibration, 4),
                "elements_changed": int(changed.sum()),
                "mean_variance_ratio": float(red.mean()) if red.size else 1.0}


def _neighbour_sums(values, dst, src, w, count):
    """sum_j w_ij values_j per destination i, (count, ...); ``dst`` sorted.  Blocked
    over edges (each block one reduceat over its runs of equal destinations)."""
    out = np.zeros((count,) + values.shape[1:])
    for a in range(0, len(dst), _EDGE_BLOCK):
        d = dst[a:a + _EDGE_BLOCK]
        ww = w[a:a + _EDGE_BLOCK]
        starts = np.flatnonzero(np.concatenate([[True], d[1:] != d[:-1]]))
        contrib = values[src[a:a + _EDGE_BLOCK]] * (ww if values.ndim == 1 else ww[:, None])
        out[d[starts]] += np.add.reduceat(contrib, starts, axis=0)
    return out


def denoise(transfer, unshadowed, variance, edges, positions, normals, keep=None, passes=None,
            strength=None, distance=None, min_cos=None, calibration=None):
    """(filtered transfer (K, n), Filter) of the shadowed transfer (K, n).

    unshadowed (K, n): each element's analytic transfer; variance (K,): its
    ``transfer_variance`` (0: keep it as it is); edges (E, 2): the element graph
    (``element_edges``); positions, normals (K, 3); keep (K,) bool: elements that
    neither change nor lend their value (pressed faces).  passes, strength,
    distance, min_cos: PASSES, RANGE, DISTANCE, MIN_NORMAL_COS by default;
    calibration: the real noise over the model's (``measured_calibration``;
    NOISE_FACTOR by default)."""
    passes = PASSES if passes is None else passes
    strength = RANGE if strength is None else strength
    distance = DISTANCE if distance is None else distance
    min_cos = MIN_NORMAL_COS if min_cos is None else min_cos
    t = np.asarray(transfer, dtype=np.float64)
    tu = np.asarray(unshadowed, dtype=np.float64)
    k = len(t)
    var = np.asarray(variance, dtype=np.float64).copy()
    var[~np.isfinite(var)] = 0.0
    filt = Filter(k)
    keep = np.zeros(k, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if not len(e) or not (var > 0).any():
        return t.copy(), filt
    i, j = e[:, 0], e[:, 1]
    nrm = np.asarray(normals, dtype=np.float64)
    pos = np.asarray(positions, dtype=np.float64)
    ok = ((nrm[i] * nrm[j]).sum(axis=1) >= min_cos) & ~keep[i] & ~keep[j]
    length = np.linalg.norm(pos[i] - pos[j], axis=1)
    ok &= np.isfinite(length)
    i, j, length = i[ok], j[ok], length[ok]
    if not len(i):
        return t.copy(), filt
    h = float(np.median(length)) or 1.0
    geo = np.exp(-0.5 * (length / (distance * h)) ** 2)
    # Directed, sorted by destination: every edge lends both ways.
    dst, src = np.concatenate([i, j]), np.concatenate([j, i])
    by_dst = np.argsort(dst, kind="stable")
    dst, src, geo = dst[by_dst], src[by_dst], np.concatenate([geo, geo])[by_dst]
    filt.edges = len(i)
    d = t - tu
    filt.calibration = float(NOISE_FACTOR if calibration is None else calibration)
    var *= filt.calibration
    for _ in range(int(passes)):
        changed = (var > 0) & ~keep
        s2 = var[dst] + var[src]
        diff2 = np.zeros(len(i))
        for a in range(0, len(i), _EDGE_BLOCK):
            sl = slice(a, a + _EDGE_BLOCK)
            diff2[sl] = ((d[i[sl]] - d[j[sl]]) ** 2).sum(axis=1)
        diff2 = np.concatenate([diff2, diff2])[by_dst]
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(s2 > 0, geo * np.exp(-0.5 * diff2 / (strength * strength * s2)), 0.0)
        w[~changed[dst]] = 0.0
        den = 1.0 + np.bincount(dst, w, minlength=k)
        new = (d + _neighbour_sums(d, dst, src, w, k)) / den[:, None]
        new_var = (var + _neighbour_sums(var, dst, src, w * w, k)) / (den * den)
        d = np.where(changed[:, None], new, d)
        filt.reduction = np.where(changed, filt.reduction * np.divide(new_var, var, out=np.ones(k),
                                                                       where=var > 0), filt.reduction)
        var = np.where(changed, new_var, var)
        filt.passes.append((dst, src, w, changed, den))
    touched = np.zeros(k, dtype=bool)
    for p in filt.passes:
        touched |= p[3]
    return np.where(touched[:, None], tu + d, t), filt


def apply(filt, values):
    """The same linear passes as ``filt`` on other per-element values (K, ...)."""
    x = np.asarray(values, dtype=np.float64)
    for dst, src, w, changed, den in filt.passes:
        new = (x + _neighbour_sums(x, dst, src, w, filt.count)) / (den if x.ndim == 1 else den[:, None])
        x = np.where(changed if x.ndim == 1 else changed[:, None], new, x)
    return x


def measured_calibration(replicates, rays, order, lo=0.5, hi=16.0, by_band=False):
    """The real transfer noise over the model's (``transfer_variance``), from
    independent randomisations (M, S, n) of the same S elements (M >= 2): the
    unbiased spread of the replicates, against the model at their mean visible
    fraction, clipped to [lo, hi]; ``by_band``: one figure per band l against the
    band's share (2l + 1) / order^2 of the model (low-discrepancy rays do not
    spread their noise over the bands as iid rays do).  In coefficient space: no
    world enters.  None without two replicates or any noise in the model."""
    r = np.asarray(replicates, dtype=np.float64)
    if r.ndim != 3 or r.shape[0] < 2 or not r.shape[1]:
        return None
    dev = (r - r.mean(axis=0)) ** 2 / (r.shape[0] - 1)
    model = transfer_variance(visible_fraction(r.mean(axis=0)), rays, order).sum()
    if not model > 0:
        return None
    if not by_band:
        return float(np.clip(dev.sum() / model, lo, hi))
    share = (2.0 * np.arange(order) + 1.0) / float(order * order)
    bands = np.array([dev[:, :, l * l:(l + 1) ** 2].sum() for l in range(order)])
    return np.clip(bands / (model * share), lo, hi)


def _band_sums(x, order):
    """(order,) the mean over elements of sum_m x_lm^2, band by band."""
    sq = np.asarray(x, dtype=np.float64) ** 2
    return np.array([sq[:, l * l:(l + 1) ** 2].sum(axis=1).mean() if len(sq) else 0.0 for l in range(order)])


def kept_share(filt, replicates, unshadowed, rows):
    """The share of the noise the filter's passes keep, measured: the spread over
    independent replicates (M, K, n) of the same elements, each pushed through the
    same passes, at ``rows``, over their spread before.  None without two replicates
    or any spread."""
    r = np.asarray(replicates, dtype=np.float64)
    if r.ndim != 3 or r.shape[0] < 2:
        return None
    d = r - np.asarray(unshadowed, dtype=np.float64)[None]
    f = np.stack([apply(filt, x) for x in d])[:, rows]
    d = d[:, rows]
    before = float(((d - d.mean(axis=0)) ** 2).sum())
    return float(((f - f.mean(axis=0)) ** 2).sum()) / before if before > 0 else None


def gate(before, after, filt, variance, variance_full, order, seed=0, draws=4, spectra=None,
         band_calibration=None, rows=None, kept_floor=None, limit=None):
    """Whether the filtered transfer of fewer rays is predicted to be at least as
    good as the unfiltered transfer of the full budget under every test world
    (core/reference_spectra.py, and a constant world), averaged over orientations.
    (ok, detail).

    before, after (K, n): the transfer before and after ``denoise``; variance (K,):
    each element's transfer variance for the rays cast, variance_full for the full
    budget (``transfer_variance``, both calibrated as ``filt.calibration``);
    band_calibration (order,): ``measured_calibration(..., by_band=True)``; rows:
    judge only these elements (the centres of a patch whose rings were filtered
    too), default all; kept_floor: the noise share kept measured on replicates
    (``kept_share``), used where it is larger than the simulated one; limit: the
    largest ratio that passes (GATE_LIMIT by default).
    Per band l (the addition theorem gives each its share (2l + 1) / order^2 of the
    noise, times the band's measured calibration): noise kept = the filter's passes
    on simulated noise of each element's own size (``draws`` draws); bias = the
    change the filter made less the noise it removed.  Under world j, a rotation-averaged relit mean square is
    sum_l P_jl / (2l + 1) E_l / pi^2, so the rule is
    sum_l S_jl (kept N_l + bias_l) <= GATE_LIMIT sum_l S_jl N_full_l for every j."""
    var = np.asarray(variance, dtype=np.float64) * filt.calibration
    var_full = np.asarray(variance_full, dtype=np.float64) * filt.calibration
    share = (2.0 * np.arange(order) + 1.0) / float(order * order)
    if band_calibration is not None:        # the measured split over the bands
        share = share * np.asarray(band_calibration, dtype=np.float64) / filt.calibration
    sel = np.arange(len(var)) if rows is None else np.asarray(rows, dtype=np.int64)
    noise = var[sel].mean() * share
    noise_full = var_full[sel].mean() * share
    eps = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x6A7E]).standard_normal((len(var), draws))
    eps *= np.sqrt(var)[:, None]
    out = apply(filt, eps)[sel]
    eps = eps[sel]
    e2 = float((eps ** 2).sum())
    kept = float((out ** 2).sum()) / e2 if e2 > 0 else 1.0
    removed = float(((out - eps) ** 2).sum()) / e2 if e2 > 0 else 0.0
    if kept_floor is not None:          # measured on replicates (``kept_share``): the larger
        kept = max(kept, float(kept_floor))
    change = _band_sums((np.asarray(after) - np.asarray(before))[sel], order)
    bias = np.maximum(change - removed * noise, 0.0)
    worlds = dict(spectra if spectra is not None else SPECTRA)
    worlds["constant"] = (1.0,) + (0.0,) * (order - 1)
    ratios = {}
    for name, p in worlds.items():
        p = np.asarray(p, dtype=np.float64)[:order]
        if len(p) < order:
            continue
        w = p / (2.0 * np.arange(order) + 1.0)
        full = float((w * noise_full).sum())
        ratios[name] = float((w * (kept * noise + bias)).sum()) / full if full > 0 else np.inf
    worst = max(ratios, key=ratios.get) if ratios else None
    ok = bool(ratios) and ratios[worst] <= (GATE_LIMIT if limit is None else limit)
    return ok, {"noise_kept": round(kept, 6), "worst_world": worst,
                "worst_ratio": round(ratios[worst], 4) if worst else None,
                "bias_share": round(float(bias.sum() / max((kept * noise + bias).sum(), 1e-300)), 4)}
