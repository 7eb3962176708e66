"""Rotation of real spherical-harmonic coefficients, to any order.

Convention (README, binding): ``D = sh_rotation_matrix(R, order)`` satisfies

    eval_sh(dirs @ R.T, order) == eval_sh(dirs, order) @ D.T      (Y(R d) = D Y(d))

so the coefficients of the turned function ``w -> f(R^T w)`` are ``D @ c``.
D is block diagonal, one orthogonal (2l+1)x(2l+1) block per band l.

Method: the Ivanic-Ruedenberg recurrence (J. Phys. Chem. 100, 6342 (1996),
with the erratum J. Phys. Chem. A 102, 9099 (1998)), which builds the band-l
block from the band-1 block and the band-(l-1) block using only products and
sums of bounded numbers, so it stays orthogonal to round-off at high order.

Sign convention.  The recurrence is stated for real harmonics *without* the
Condon-Shortley phase, whose band 1 is proportional to (y, z, x).  Our basis
(core.sh) carries the phase: Y_l^m(CS) = (-1)^m Y_l^m(plain) for every m
(the sign sits on the associated Legendre function, shared by the cos and the
sin member).  So the block is computed in the plain basis and conjugated with
S_l = diag((-1)^m), m = -l..l:  D_l(CS) = S_l D_l(plain) S_l.

Band 1 check: Y_1(d) = c (-y, z, -x) = c S P d with P the (y, z, x) row
permutation and S = diag(-1, 1, -1); then Y_1(R d) = (S P R P^T S) Y_1(d), so
D_1[i, j] = s_i s_j R[p_i, p_j] with p = (1, 2, 0).  The tests check this
against eval_sh rather than trusting the derivation.

Pure numpy: never imports bpy or mathutils.
"""
import functools
import math

import numpy as np

from .sh import check_order

__all__ = [
    "sh_rotation_blocks",
    "sh_rotation_matrix",
    "rotate_coeffs",
    "euler_to_matrix",
    "check_rotation",
]

#: Tolerance on |R R^T - I| (max abs entry) and on |det R - 1| for input rotations.
ROTATION_TOL = 1e-6

# Row permutation taking (x, y, z) to (y, z, x): band-1 order m = -1, 0, 1.
_PERM = np.array([1, 2, 0])


def check_rotation(R):
    """Validate a 3x3 rotation matrix and return it as float64 (3, 3).

    Raises ValueError unless R is 3x3, finite, orthogonal and has det +1,
    both within ROTATION_TOL.  A matrix with det -1 is a reflection (or a
    rotation combined with one), which is not a rotation and has no SH
    rotation block of this kind.
    """
    try:
        R = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"rotation must be a 3x3 array of numbers: {exc}") from None
    if R.shape != (3, 3):
        raise ValueError(f"rotation must be a 3x3 matrix, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError("rotation matrix has non-finite entries")
    orth_err = float(np.max(np.abs(R @ R.T - np.eye(3))))
    if orth_err > ROTATION_TOL:
        raise ValueError(
            f"rotation matrix is not orthogonal: max |R R^T - I| = {orth_err:.3g} "
            f"> {ROTATION_TOL:g} (scaled or sheared matrices are not rotations)")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > ROTATION_TOL:
        if det < 0:
            raise ValueError(
                f"matrix has determinant {det:.6g}: it is a reflection, not a rotation "
                "(reflections flip handedness and cannot be applied as an SH rotation)")
        raise ValueError(f"rotation matrix determinant {det:.6g} is not +1")
    return R


def _nearest_rotation(R):
    """Polar projection of an (almost) orthogonal matrix onto SO(3).

    An input accepted by check_rotation may be off by up to 1e-6; the
    recurrence would carry that error into every block.  Projecting first
    keeps D orthogonal to round-off.  For an exact rotation this is a no-op
    to ~1e-16.
    """
    u, _, vt = np.linalg.svd(R)
    q = u @ vt
    if np.linalg.det(q) < 0:  # cannot happen after check_rotation; be safe
        u[:, -1] = -u[:, -1]
        q = u @ vt
    return q


def _band1_plain(R):
    """Band-1 block in the plain (no Condon-Shortley) basis, order (y, z, x)."""
    return R[np.ix_(_PERM, _PERM)]


def _next_block(r1, prev, l):
    """Ivanic-Ruedenberg step: band-l block from band 1 (r1) and band l-1 (prev).

    Both blocks are in the plain real basis and indexed with offsets
    (r1[i+1, j+1] = R^1_{ij}; prev[mu+l-1, n+l-1] = R^{l-1}_{mu n}).
    Vectorised over m' for each of the three families; loops only over m.
    """
    n_prev = 2 * l - 1
    n = 2 * l + 1
    mp = np.arange(-l, l + 1)          # m' (column) values

    # P^i_{mu, m'} for i in (-1, 0, 1), every mu of band l-1 and m' of band l,
    # stored with one zero row of padding at both ends so that mu = +-l reads 0
    # (those terms always carry a zero coefficient).
    P = np.zeros((3, n_prev + 2, n))
    inner = slice(1, 1 + n_prev)
    first = prev[:, 0]                  # R^{l-1}_{mu, -l+1}
    last = prev[:, n_prev - 1]          # R^{l-1}_{mu,  l-1}
    for i in range(3):
        a0 = r1[i, 1]                   # R_{i,0}
        ap = r1[i, 2]                   # R_{i,1}
        am = r1[i, 0]                   # R_{i,-1}
        P[i, inner, 1:n - 1] = a0 * prev
        P[i, inner, n - 1] = ap * last - am * first     # m' = l
        P[i, inner, 0] = ap * first + am * last         # m' = -l
    Pm1, P0, P1 = P[0], P[1], P[2]

    def row(Pi, mu):
        # padded row index of mu in band l-1 (mu may be +-l, giving zeros)
        return Pi[mu + l]

    # denominators depend on m' only
    absmp = np.abs(mp)
    denom = np.where(absmp < l, (l + mp) * (l - mp), (2 * l) * (2 * l - 1)).astype(np.float64)

    out = np.empty((n, n))
    for m in range(-l, l + 1):
        am_ = abs(m)
        d0 = 1.0 if m == 0 else 0.0
        u = np.sqrt((l + m) * (l - m) / denom)
        v = 0.5 * np.sqrt((1.0 + d0) * (l + am_ - 1) * (l + am_) / denom) * (1.0 - 2.0 * d0)
        w = -0.5 * np.sqrt((l - am_ - 1) * (l - am_) / denom) * (1.0 - d0)

        acc = u * row(P0, m) if am_ < l else np.zeros(n)

        if m == 0:
            V = row(P1, 1) + row(Pm1, -1)
        elif m > 0:
            V = row(P1, m - 1) * (math.sqrt(2.0) if m == 1 else 1.0)
            if m != 1:
                V = V - row(Pm1, -m + 1)
        else:
            V = row(Pm1, -m - 1) * (math.sqrt(2.0) if m == -1 else 1.0)
            if m != -1:
                V = V + row(P1, m + 1)
        acc = acc + v * V

        if m != 0 and am_ < l - 1:
            if m > 0:
                W = row(P1, m + 1) + row(Pm1, -m - 1)
            else:
                W = row(P1, m - 1) - row(Pm1, -m + 1)
            acc = acc + w * W
        out[m + l] = acc
    return out


def sh_rotation_blocks(R, order):
    """Per-band SH rotation blocks for a 3x3 rotation matrix R.

    Returns a list of `order` float64 arrays; entry l has shape (2l+1, 2l+1)
    and maps the band-l coefficients (index m = -l..l) so that
    Y_l(R d) = D_l Y_l(d).  Each block is orthogonal.
    Raises ValueError for a non-rotation R or an invalid order.
    """
    order = check_order(order)
    R = check_rotation(R)
    # A relight under an unchanged world asks for the same blocks again: kept.
    return [b.copy() for b in _blocks_of(np.ascontiguousarray(R, dtype=np.float64).tobytes(), order)]


@functools.lru_cache(maxsize=16)
def _blocks_of(r_bytes, order):
    R = _nearest_rotation(np.frombuffer(r_bytes, dtype=np.float64).reshape(3, 3))
    blocks = [np.ones((1, 1))]
    if order == 1:
        return tuple(blocks)
    r1 = _band1_plain(R)
    plain = r1
    s1 = np.array([-1.0, 1.0, -1.0])
    blocks.append(r1 * np.outer(s1, s1))
    for l in range(2, order):
        plain = _next_block(r1, plain, l)
        s = np.where(np.arange(-l, l + 1) % 2 == 0, 1.0, -1.0)
        blocks.append(plain * np.outer(s, s))
    return tuple(blocks)


def sh_rotation_matrix(R, order):
    """Dense block-diagonal (order², order²) float64 SH rotation matrix D.

    eval_sh(dirs @ R.T, order) == eval_sh(dirs, order) @ D.T, and the
    coefficients of the turned function w -> f(R^T w) are D @ c.
    """
    blocks = sh_rotation_blocks(R, order)
    n = len(blocks) ** 2
    D = np.zeros((n, n))
    for l, b in enumerate(blocks):
        s = slice(l * l, (l + 1) * (l + 1))
        D[s, s] = b
    return D


def rotate_coeffs(coeffs, R):
    """Coefficients of the function turned by R: returns D(R) @ coeffs.

    coeffs: shape (n,) or (n, k) with n = order² a perfect square (e.g. the
    (L², 3) RGB lighting).  Applied band by band; the dense matrix is never
    formed.  Returns float64 of the same shape.
    """
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim not in (1, 2):
        raise ValueError(f"coeffs must have shape (n,) or (n, k), got shape {c.shape}")
    n = c.shape[0]
    order = math.isqrt(n)
    if n == 0 or order * order != n:
        raise ValueError(f"coefficient count {n} is not a positive perfect square (order²)")
    blocks = sh_rotation_blocks(R, order)
    out = np.empty_like(c)
    for l, b in enumerate(blocks):
        s = slice(l * l, (l + 1) * (l + 1))
        out[s] = b @ c[s]
    return out


def euler_to_matrix(euler_xyz):
    """Rotation matrix of Blender Euler angles in 'XYZ' order (radians).

    Same as mathutils.Euler((x, y, z), 'XYZ').to_matrix() and the Mapping
    node's Rotation: R = Rz(z) @ Ry(y) @ Rx(x), i.e. X is applied first.
    """
    e = np.asarray(euler_xyz, dtype=np.float64)
    if e.shape != (3,):
        raise ValueError(f"euler_xyz must be 3 angles (x, y, z), got shape {e.shape}")
    if not np.all(np.isfinite(e)):
        raise ValueError("euler angles must be finite")
    cx, cy, cz = np.cos(e)
    sx, sy, sz = np.sin(e)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx
