"""Real orthonormal spherical harmonics, vectorised, stable to high order.

The normalisation is folded into the associated-Legendre recurrence, so no
factorial is ever formed, and the sin(theta)^m factor is carried by
(x + i y)^m instead of by sin/cos of an angle, so nothing is divided by
sin(theta) and the poles and the seam need no special case.
"""
import numpy as np

__all__ = ["num_coeffs", "sh_index", "band_of", "eval_sh", "eval_sh_rows", "eval_sh_components",
           "MAX_ORDER"]

#: Largest order accepted anywhere (bands 0..MAX_ORDER-1).  The evaluation is
#: accurate beyond it; the cap bounds memory (a (N, L*L) float64 matrix).
MAX_ORDER = 64


def num_coeffs(order):
    """Number of coefficients for bands 0..order-1."""
    return int(order) * int(order)


def sh_index(l, m):
    """Flat coefficient index of band l, degree m (-l <= m <= l)."""
    return l * (l + 1) + m


def band_of(order):
    """Band l of every coefficient index, as an int array of length order*order."""
    return np.repeat(np.arange(order), 2 * np.arange(order) + 1)


def check_order(order):
    """Validate an order and return it as int; raises ValueError with a clear message."""
    if isinstance(order, bool) or int(order) != order:
        raise ValueError(f"SH order must be a whole number, got {order!r}")
    order = int(order)
    if order < 1:
        raise ValueError(f"SH order must be at least 1, got {order}")
    if order > MAX_ORDER:
        raise ValueError(f"SH order {order} is above the maximum {MAX_ORDER}")
    return order


def eval_sh(dirs, order):
    """Evaluate the real SH basis at directions.

    dirs: array (..., 3) of directions; they are normalised here.  A zero
    vector gives Y_0^0 in coefficient 0 and zeros elsewhere.
    Returns float64 (..., order*order) with index l*(l+1)+m.
    """
    order = check_order(order)
    d = np.asarray(dirs, dtype=np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have a last axis of 3, got shape {d.shape}")
    lead = d.shape[:-1]
    d = d.reshape(-1, 3)
    norm = np.sqrt(np.einsum("ij,ij->i", d, d))
    safe = np.where(norm > 0, norm, 1.0)
    out = eval_sh_rows(d / safe[:, None], order)
    zero = norm == 0
    if zero.any():
        out[1:, zero] = 0.0
    return np.ascontiguousarray(out.T).reshape(lead + (order * order,))


def eval_sh_rows(unit_dirs, order):
    """The basis coefficient-major: (order*order, N) float64 at N directions
    (N, 3) that are already unit length (not checked, not normalised).

    Row i is coefficient i at every direction, which is the layout sums over
    directions want; it skips eval_sh's normalisation and final transpose
    (measured about 3x faster at order 5).  Each column depends only on its own
    direction, whatever N.
    """
    d = np.asarray(unit_dirs, dtype=np.float64).reshape(-1, 3)
    return eval_sh_components(d[:, 0], d[:, 1], d[:, 2], order)


def eval_sh_components(x, y, z, order, out=None):
    """``eval_sh_rows`` of the directions with components x, y, z (each (N,),
    unit length together), into ``out`` ((order*order, N) float64) if given.

    Contiguous components (the ray directions' component-major storage,
    core.sampling) are read without a copy, and every step writes into a few
    reused buffers; the arithmetic, operation for operation, is that of the
    recurrence below, so the values are the same bit for bit whatever the layout.
    """
    order = check_order(order)
    x, y, z = (np.asarray(c, dtype=np.float64).reshape(-1) for c in (x, y, z))
    n = x.shape[0]
    if out is None:
        # Fill coefficient-major (each coefficient one contiguous row): column
        # writes into an (n, L^2) array are strided and several times slower.
        out = np.empty((order * order, n), dtype=np.float64)

    # Q_l^m = Pbar_l^m(z) / sin(theta)^m, Pbar normalised with the CS phase;
    # C_m + i S_m = (x + i y)^m = sin(theta)^m e^{i m phi}.  Q_m^m is the same
    # number at every direction, so it is a scalar here.
    sqrt2 = np.sqrt(2.0)
    qmm = np.sqrt(1.0 / (4.0 * np.pi))
    out[0] = qmm
    if order == 1:
        return out
    buf = np.empty((10, n))
    cm, sm, cm_next, sm_next, c2, s2, tmp = buf[:7]
    spare = [buf[7], buf[8], buf[9]]
    cm[:] = 1.0
    sm[:] = 0.0
    for m in range(order):
        if m > 0:
            qmm = -np.sqrt((2.0 * m + 1.0) / (2.0 * m)) * qmm
            # cm, sm = x cm - y sm, x sm + y cm
            np.multiply(x, cm, out=cm_next)
            np.multiply(y, sm, out=tmp)
            cm_next -= tmp
            np.multiply(x, sm, out=sm_next)
            np.multiply(y, cm, out=tmp)
            sm_next += tmp
            cm, sm, cm_next, sm_next = cm_next, sm_next, cm, sm
            np.multiply(sqrt2, cm, out=c2)          # sqrt(2) C_m, sqrt(2) S_m
            np.multiply(sqrt2, sm, out=s2)
            np.multiply(qmm, c2, out=out[sh_index(m, m)])
            np.multiply(qmm, s2, out=out[sh_index(m, -m)])
        if m + 1 >= order:
            break
        # l = m + 1: the q of band l lives in out's row (m = 0) or in a spare row.
        q_prev2 = qmm
        q_prev = out[sh_index(m + 1, 0)] if m == 0 else spare[0]
        np.multiply(np.sqrt(2.0 * m + 3.0), z, out=q_prev)
        q_prev *= qmm
        rows = [q_prev] if m == 0 else spare
        for l in range(m + 1, order):
            if l > m + 1:
                a = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
                b = np.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
                q = out[sh_index(l, 0)] if m == 0 else rows[(l - m - 1) % 3]
                np.multiply(z, q_prev, out=q)
                np.multiply(b, q_prev2, out=tmp)
                q -= tmp
                q *= a
                q_prev2, q_prev = q_prev, q
            if m > 0:
                np.multiply(q_prev, c2, out=out[sh_index(l, m)])
                np.multiply(q_prev, s2, out=out[sh_index(l, -m)])
    return out
