"""Windowing SH lighting against ringing (negative lobes around bright, small lights).

A window multiplies every coefficient of band l by a weight h_l with h_0 = 1,
so the mean (DC) of the lighting is kept and only the higher bands are damped.
As in Sloan's "Deringing Spherical Harmonics" (2017) and Filament's cmgen, the
AUTO mode windows only when the reconstruction goes negative, and then finds by
bisection on the cut-off the weakest window of its family that makes the
minimum non-negative.

Windows, with cut-off w in bands (h_l = 0 for l >= w):
  SINC4    h_l = sinc(l / w)^4, sinc(x) = sin(pi x) / (pi x)   (Filament's choice)
  LANCZOS  h_l = sinc(l / w)
  HANNING  h_l = (1 + cos(pi l / w)) / 2
Larger w is a weaker window (w -> infinity gives h_l -> 1); w <= 1 keeps band
0 only, the strongest possible window, whose reconstruction is the constant
c_0 / sqrt(4 pi).

The minimum of a reconstruction is searched on an equirect grid of
max(32, 8 L) x 2 max(32, 8 L) pixel centres (at least 16 samples per
wavelength of band L-1 in theta, more in phi), evaluated separably, then refined
from the six lowest grid points by a local pattern search on the sphere (step
halved down to 1e-8 rad), so the dip it finds is located to ~1e-11 of the
function's scale (an analytic dipole test checks this), not a grid value; a
separate, deeper dip missed by the grid would need to fall between samples
16 per wavelength apart.
Colour channels are treated separately (per-channel minima); one window (one
cut-off) is applied to all channels, the strongest any channel needs, so the
colour balance of each band is kept.
"""
import math

import numpy as np

from .projection import order_of, reconstruct_equirect
from .sh import band_of, eval_sh
from .transfer import clamped_cosine_zonal

__all__ = ["WINDOWS", "MODES", "window_weights", "apply_window", "reconstruction_minimum", "dering",
           "dering_for_diffuse", "apply_decision"]

WINDOWS = ("SINC4", "LANCZOS", "HANNING")
MODES = ("NONE", "AUTO", "HANNING", "LANCZOS")

_BISECT_STEPS = 32          # log-cut-off range ~ln(1000 L) / 2^32: ~1e-9 relative
_REFINE_STARTS = 6
_REFINE_STEPS = 80


def _sinc(x):
    return np.sinc(x)  # numpy's sinc is sin(pi x) / (pi x)


def window_weights(window, cutoff, order):
    """Per-band weights h_l, l = 0..order-1, of a window with cut-off w (bands)."""
    window = str(window).upper()
    l = np.arange(int(order), dtype=np.float64)
    w = float(cutoff)
    if not w > 0:
        raise ValueError(f"window cut-off must be positive, got {cutoff!r}")
    x = l / w
    if window == "SINC4":
        h = _sinc(x) ** 4
    elif window == "LANCZOS":
        h = _sinc(x)
    elif window == "HANNING":
        h = 0.5 * (1.0 + np.cos(np.pi * x))
    else:
        raise ValueError(f"unknown window {window!r}; expected one of {WINDOWS}")
    h = np.where(l < w, h, 0.0)
    h[0] = 1.0
    return h


def apply_window(coeffs, weights):
    """Multiply each coefficient by its band's weight; coeffs (n,) or (n, C)."""
    c = np.asarray(coeffs, dtype=np.float64)
    order = order_of(c.shape[0])
    per = np.asarray(weights, dtype=np.float64)[band_of(order)]
    return c * (per if c.ndim == 1 else per[:, None])


# ---------------------------------------------------------------------------
# Minimum of a reconstruction
# ---------------------------------------------------------------------------

def _grid_size(order):
    H = max(32, 8 * order)
    return H, 2 * H


def _tangent_frame(d):
    """Two unit tangents per unit direction d (N, 3)."""
    a = np.where(np.abs(d[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    t1 = np.cross(d, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(d, t1)
    return t1, t2


def _channel_minima(c2, order, refine=True, seeds=None, n_starts=_REFINE_STARTS):
    """Per-channel minimum of the expansion c2 (n, C).

    Returns (minima (C,), where (C, 3) unit directions of those minima).  The
    pattern search starts from the n_starts lowest grid points of each channel,
    plus seeds (C, 3) if given (e.g. the previous minima, for a warm start).
    """
    H, W = _grid_size(order)
    from .projection import equirect_directions

    vals = reconstruct_equirect(c2, H, W).reshape(H * W, -1)       # (HW, C)
    C = c2.shape[1]
    grid_arg = vals.argmin(axis=0)
    best = vals[grid_arg, np.arange(C)]
    grid = equirect_directions(H, W).reshape(-1, 3)
    where = grid[grid_arg]
    if not refine or order == 1:
        return best, where
    k = min(n_starts, vals.shape[0])
    if k > 0:
        starts = np.argpartition(vals, k - 1, axis=0)[:k]          # (k, C)
        d = grid[starts.T.reshape(-1)]                              # (C*k, 3)
        chan = np.repeat(np.arange(C), k)
        f = vals[starts.T.reshape(-1), chan]
    else:
        d, chan, f = np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty(0)
    step = np.full(d.shape[0], np.pi / H)
    if seeds is not None:
        # warm starts: a dip found before moves little, so start with small steps
        seeds = np.asarray(seeds, dtype=np.float64).reshape(C, 3)
        d = np.concatenate([d, seeds])
        chan = np.concatenate([chan, np.arange(C)])
        f = np.concatenate([f, np.einsum("ci,ic->c", eval_sh(seeds, order), c2)])
        step = np.concatenate([step, np.full(C, np.pi / H / 64)])
    if d.shape[0] == 0:
        return best, where
    # one pattern search per (start, channel), all advanced together
    offsets = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
    offsets[4:] *= math.sqrt(0.5)
    for _ in range(_REFINE_STEPS):
        t1, t2 = _tangent_frame(d)
        cand = (d[:, None, :]
                + step[:, None, None] * (offsets[None, :, 0:1] * t1[:, None, :] + offsets[None, :, 1:2] * t2[:, None, :]))
        cand /= np.linalg.norm(cand, axis=2, keepdims=True)
        Y = eval_sh(cand.reshape(-1, 3), order).reshape(cand.shape[0], 8, -1)
        fc = np.einsum("pqi,ip->pq", Y, c2[:, chan])
        j = fc.argmin(axis=1)
        fbest = fc[np.arange(fc.shape[0]), j]
        move = fbest < f
        d = np.where(move[:, None], cand[np.arange(cand.shape[0]), j], d)
        f = np.where(move, fbest, f)
        step = np.where(move, step, 0.5 * step)
        if step.max() < 1e-8:
            break
    for ch in range(C):
        sel = np.flatnonzero(chan == ch)
        i = sel[np.argmin(f[sel])]
        if f[i] < best[ch]:
            best[ch] = f[i]
            where[ch] = d[i]
    return best, where


def reconstruction_minimum(coeffs, refine=True):
    """Minimum over the sphere of the SH reconstruction, per channel.

    coeffs (n,) -> float; (n, C) -> float64 array (C,).  Grid and refinement as
    in the module docstring (refine=False returns the plain grid minimum).
    """
    c = np.asarray(coeffs, dtype=np.float64)
    squeeze = c.ndim == 1
    c2 = c[:, None] if squeeze else c
    if c2.ndim != 2:
        raise ValueError(f"coefficients must be (n,) or (n, C), got shape {c.shape}")
    order = order_of(c2.shape[0])
    m = _channel_minima(c2, order, refine)[0]
    return float(m[0]) if squeeze else m


# ---------------------------------------------------------------------------
# Deringing
# ---------------------------------------------------------------------------

def _tolerance(c2):
    """Negative values this small (relative to each channel's mean) count as 0."""
    mean = np.abs(c2[0]) / math.sqrt(4.0 * math.pi)
    scale = np.maximum(mean, np.abs(c2).max(axis=0) * 1e-3)
    return 1e-12 * scale


def dering(coeffs, mode="AUTO", window="SINC4", max_cutoff=None):
    """Window SH lighting against ringing.  Returns (new_coeffs float64, info).

    coeffs: (n,) or (n, C), n = order^2.  Modes:
      "NONE"     unchanged;
      "AUTO"     unchanged (bit for bit) if the reconstruction's minimum is >= 0;
                 otherwise the weakest window of family `window` ("SINC4",
                 "LANCZOS" or "HANNING") whose result is non-negative, found by
                 bisection on the cut-off in log scale between 1 (band 0 only)
                 and max_cutoff (default 1000 * order, weights within 1e-5 of 1);
      "HANNING", "LANCZOS"  that fixed window with cut-off = order.
    Band 0 always has weight 1, so coefficient 0 is returned unchanged.

    info = {"mode", "window" (None if nothing was applied), "cutoff" (float or
    None), "min_before", "min_after" (floats: the minimum over all channels),
    "clamped" (bool), "weights" (per-band weights applied, or None)}.
    "clamped" is True when the returned coefficients still reconstruct to
    negative values (beyond a 1e-12 relative tolerance), i.e. windowing alone
    could not fix them (a negative coefficient 0, or a fixed window or NONE
    on ringing lighting): the caller must clamp the relit or reconstructed
    values at 0 as the last resort.
    """
    mode = str(mode).upper()
    if mode not in MODES:
        raise ValueError(f"unknown dering mode {mode!r}; expected one of {MODES}")
    c = np.array(coeffs, dtype=np.float64)          # a copy; the input is never changed
    c2 = c[:, None] if c.ndim == 1 else c
    if c2.ndim != 2:
        raise ValueError(f"coefficients must be (n,) or (n, C), got shape {c.shape}")
    order = order_of(c2.shape[0])
    if not np.isfinite(c2).all():
        raise ValueError("coefficients hold NaN or Inf")
    tol = _tolerance(c2)

    before, where = _channel_minima(c2, order, refine=True)
    info = {"mode": mode, "window": None, "cutoff": None, "min_before": float(before.min()),
            "min_after": float(before.min()), "clamped": False, "weights": None}

    def result(cc, m_after, win, cutoff, weights):
        info.update(window=win, cutoff=None if cutoff is None else float(cutoff),
                    min_after=float(m_after.min()), clamped=bool((m_after < -tol).any()),
                    weights=None if weights is None else [float(x) for x in weights])
        return (cc[:, 0] if c.ndim == 1 else cc), info

    if mode == "NONE" or (mode == "AUTO" and (before >= -tol).all()):
        return result(c2, before, None, None, None)

    if mode in ("HANNING", "LANCZOS"):
        h = window_weights(mode, order, order)
        out = apply_window(c2, h)
        return result(out, _channel_minima(out, order)[0], mode, order, h)

    # AUTO with ringing: bisection on log(cutoff); the invariant keeps `lo` safe.
    window = str(window).upper()
    if window not in WINDOWS:
        raise ValueError(f"unknown window {window!r}; expected one of {WINDOWS}")
    hi = float(max_cutoff) if max_cutoff is not None else 1000.0 * order
    lo = 1.0

    def trial(w, refine, seeds=None, n_starts=_REFINE_STARTS):
        h = window_weights(window, w, order)
        out = apply_window(c2, h)
        m, at = _channel_minima(out, order, refine, seeds, n_starts)
        return out, h, m, at

    out_lo, h_lo, m_lo, _ = trial(lo, True)
    if (m_lo < -tol).any():             # even band 0 alone is negative: nothing helps
        return result(out_lo, m_lo, window, lo, h_lo)
    out_hi, h_hi, m_hi, _ = trial(hi, True, where)
    if (m_hi >= -tol).all():
        return result(out_hi, m_hi, window, hi, h_hi)

    # coarse pass on the grid minimum, then confirm with the refined minimum
    glo, ghi = math.log(lo), math.log(hi)
    for _ in range(_BISECT_STEPS):
        mid = 0.5 * (glo + ghi)
        if (trial(math.exp(mid), False)[2] >= -tol).all():
            glo = mid
        else:
            ghi = mid
    out, h, m, at = trial(math.exp(glo), True, where)
    if (m >= -tol).all():
        return result(out, m, window, math.exp(glo), h)
    # the grid minimum sits a little above the true one: bisect on the refined
    # minimum (warm-started at the dips just found) between a safe point and w
    ghi = glo
    glo = math.log(lo)
    for back in (1e-3, 1e-2, 1e-1, 0.3):
        g = ghi + math.log1p(-back)
        if g <= math.log(lo):
            break
        o, hh, mm, at2 = trial(math.exp(g), True, at, 0)
        if (mm >= -tol).all():
            glo, at = g, at2
            break
        ghi = g
    for _ in range(12):                 # the interval is usually 1e-3 wide: 2.4e-7 relative
        mid = 0.5 * (glo + ghi)
        o, hh, mm, at2 = trial(math.exp(mid), True, at, 0)
        if (mm >= -tol).all():
            glo, at = mid, at2
        else:
            ghi = mid
    # final answer, checked with the full (cold) search; should it find a dip
    # the warm one missed, step to stronger windows until it is clean
    g = glo
    for back in (0.0, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 0.6):
        g = glo + math.log1p(-back)
        if g <= math.log(lo):
            break
        out, h, m, _ = trial(math.exp(g), True, at)
        if (m >= -tol).all():
            return result(out, m, window, math.exp(g), h)
    return result(out_lo, m_lo, window, lo, h_lo)


def dering_for_diffuse(coeffs, mode):
    """Dering judged where it matters: on the diffuse response, not the radiance.

    Relit values are transfer . lighting, and the transfer is the clamped cosine
    (shadowed or not), so ringing in the radiance itself is harmless as long as
    the diffuse response E_lm = (A_l / pi) L_lm stays non-negative. The window
    is found on E (AUTO windows only when E's minimum is below 0) and the same
    per-band weights are applied to the lighting. A sun makes radiance ring
    strongly (forest: radiance minimum -0.96) where E does not ring at all.
    Returns (lighting float64, info) as ``dering`` does, with
    ``info["judged_on"] = "diffuse response"``.
    """
    order = int(round(np.sqrt(coeffs.shape[0])))
    kernel = clamped_cosine_zonal(order) / np.pi
    response = apply_window(coeffs, kernel)
    _, info = dering(response, mode)
    info = dict(info, judged_on="diffuse response")
    if info.get("weights") is None:
        return np.array(coeffs, dtype=np.float64), info
    return apply_window(coeffs, info["weights"]), info


def apply_decision(decision, coeffs, strength):
    """A ``dering_for_diffuse`` decision made on image coefficients c_img
    (unturned, Strength 1), applied to ``coeffs`` = D(R)^T c_img x strength.

    A window scales each band, so it commutes with the SH rotation (block
    diagonal per band) and with a positive Strength, and the minimum of the
    reconstruction is the same for every rotation and scales with Strength: the
    weights found for c_img are the weights for every turn and strength.  So a
    turned world costs a rotate_coeffs, not a minimum search (about 20-50 ms at
    order 5, measured).  Returns (lighting float64, info): the decision's info
    with its minima scaled by ``strength``."""
    info = dict(decision, decided_on="the unrotated image coefficients at Strength 1")
    for k in ("min_before", "min_after"):
        if isinstance(info.get(k), float):
            info[k] = info[k] * strength
    if info.get("weights") is None:
        return np.array(coeffs, dtype=np.float64), info
    return apply_window(coeffs, info["weights"]), info
