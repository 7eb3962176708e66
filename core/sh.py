"""Real orthonormal spherical harmonics, vectorised, stable to high order.

The normalisation is folded into the associated-Legendre recurrence, so no
factorial is ever formed, and the sin(theta)^m factor is carried by
(x + i y)^m instead of by sin/cos of an angle, so nothing is divided by
sin(theta) and the poles and the seam need no special case.
"""
import numpy as np

__all__ = ["num_coeffs", "sh_index", "band_of", "eval_sh", "eval_sh_rows", "MAX_ORDER"]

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
    order = check_order(order)
    d = np.asarray(unit_dirs, dtype=np.float64).reshape(-1, 3)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    n = d.shape[0]
    # Fill coefficient-major (each coefficient one contiguous row): column writes
    # into an (n, L^2) array are strided and several times slower.
    out = np.empty((order * order, n), dtype=np.float64)

    # Q_l^m = Pbar_l^m(z) / sin(theta)^m, Pbar normalised with the CS phase;
    # C_m + i S_m = (x + i y)^m = sin(theta)^m e^{i m phi}.
    sqrt2 = np.sqrt(2.0)
    qmm = np.full(n, np.sqrt(1.0 / (4.0 * np.pi)))
    cm = np.ones(n)
    sm = np.zeros(n)
    for m in range(order):
        if m > 0:
            qmm = -np.sqrt((2.0 * m + 1.0) / (2.0 * m)) * qmm
            cm, sm = x * cm - y * sm, x * sm + y * cm
            sqrt2_cm, sqrt2_sm = sqrt2 * cm, sqrt2 * sm
        q_prev2 = None
        q_prev = qmm
        for l in range(m, order):
            if l == m:
                q = qmm
            elif l == m + 1:
                q = np.sqrt(2.0 * m + 3.0) * z * qmm
            else:
                a = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
                b = np.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
                q = a * (z * q_prev - b * q_prev2)
            if l > m:
                q_prev2, q_prev = q_prev, q
            if m == 0:
                out[sh_index(l, 0)] = q
            else:
                np.multiply(q, sqrt2_cm, out=out[sh_index(l, m)])
                np.multiply(q, sqrt2_sm, out=out[sh_index(l, -m)])
    return out
