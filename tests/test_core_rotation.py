"""Tests of core.rotation: SH rotation matrices.

References used here are independent of the recurrence: the basis itself
(core.sh.eval_sh at rotated directions), hand-derived band-1 and z-rotation
blocks, a Gauss-Legendre x uniform-phi quadrature projection of a rotated
smooth function, scipy's rotations, and (when bpy is present) mathutils.
"""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from core.rotation import (
    check_rotation,
    euler_to_matrix,
    rotate_coeffs,
    sh_rotation_blocks,
    sh_rotation_matrix,
)
from core.sh import eval_sh

C1 = np.sqrt(3.0 / (4.0 * np.pi))


def random_dirs(n, seed):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def identity_error(R, order, dirs):
    """max |Y(R d) - D Y(d)| over dirs (rows)."""
    D = sh_rotation_matrix(R, order)
    return np.max(np.abs(eval_sh(dirs @ R.T, order) - eval_sh(dirs, order) @ D.T))


def orth_error(D):
    return np.max(np.abs(D @ D.T - np.eye(D.shape[0])))


R_GENERIC = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()


# ---------------------------------------------------------------- sign convention

def test_basis_band1_is_condon_shortley():
    """The basis we rotate really is Y_1 = c (-y, z, -x) (guards the derivation below)."""
    d = random_dirs(20, 1)
    Y = eval_sh(d, 2)
    np.testing.assert_allclose(Y[:, 1:4], C1 * np.stack([-d[:, 1], d[:, 2], -d[:, 0]], 1),
                               atol=1e-14)


def test_band1_quarter_turn_about_z_by_hand():
    # Rz(90): R d = (-y, x, z).  Y_1^-1(Rd) = -c x = Y_1^1(d); Y_1^0 unchanged;
    # Y_1^1(Rd) = -c(-y) = c y = -Y_1^-1(d).
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    expected = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float)
    np.testing.assert_allclose(sh_rotation_blocks(R, 2)[1], expected, atol=1e-15)


def test_band1_quarter_turn_about_x_by_hand():
    # Rx(90): R d = (x, -z, y).  Y_1^-1(Rd) = -c(-z) = Y_1^0(d);
    # Y_1^0(Rd) = c y = -Y_1^-1(d); Y_1^1(Rd) = -c x = Y_1^1(d).
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    expected = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], dtype=float)
    np.testing.assert_allclose(sh_rotation_blocks(R, 2)[1], expected, atol=1e-15)


def test_band1_is_signed_permutation_of_R():
    """D_1[i, j] = s_i s_j R[p_i, p_j], p = (y, z, x), s = (-1, 1, -1)."""
    p = [1, 2, 0]
    s = np.array([-1.0, 1.0, -1.0])
    D1 = sh_rotation_blocks(R_GENERIC, 2)[1]
    np.testing.assert_allclose(D1, np.outer(s, s) * R_GENERIC[np.ix_(p, p)], atol=1e-15)
    # ... and not the unsigned permutation (which would be the no-CS basis)
    assert np.max(np.abs(D1 - R_GENERIC[np.ix_(p, p)])) > 0.1


@pytest.mark.parametrize("order", [6, 15])
def test_rotation_about_z_analytic(order):
    """Rz(a) shifts phi by a: band l has cos(m a) on the diagonal, -/+ sin(m a)
    coupling m and -m (the CS phase is the same for +-m and cancels)."""
    a = 0.83
    R = Rotation.from_rotvec([0, 0, a]).as_matrix()
    for l, B in enumerate(sh_rotation_blocks(R, order)):
        E = np.zeros((2 * l + 1, 2 * l + 1))
        E[l, l] = 1.0
        for m in range(1, l + 1):
            E[l + m, l + m] = E[l - m, l - m] = np.cos(m * a)
            E[l + m, l - m] = -np.sin(m * a)
            E[l - m, l + m] = np.sin(m * a)
        np.testing.assert_allclose(B, E, atol=1e-13, err_msg=f"band {l}")


# ---------------------------------------------------------------- defining identity

@pytest.mark.parametrize("order", [1, 2, 3, 5, 8, 12, 20])
def test_defining_identity_against_basis(order):
    dirs = random_dirs(400, order)
    for seed in range(3):
        R = Rotation.random(random_state=100 + seed).as_matrix()
        assert identity_error(R, order, dirs) < 1e-10


def test_wrong_convention_is_detected():
    """The identity test can fail: the transposed (inverse) rotation is far off."""
    dirs = random_dirs(200, 7)
    D = sh_rotation_matrix(R_GENERIC, 6)
    wrong = np.max(np.abs(eval_sh(dirs @ R_GENERIC.T, 6) - eval_sh(dirs, 6) @ D))
    assert wrong > 0.1


@pytest.mark.parametrize("order", [1, 5, 20, 30])
def test_orthogonality(order):
    for seed in range(3):
        D = sh_rotation_matrix(Rotation.random(random_state=seed).as_matrix(), order)
        assert orth_error(D) < 1e-10


def test_orthogonality_order_40_blocks():
    R = Rotation.random(random_state=11).as_matrix()
    for l, B in enumerate(sh_rotation_blocks(R, 40)):
        assert np.all(np.isfinite(B))
        assert np.max(np.abs(B @ B.T - np.eye(2 * l + 1))) < 1e-10, l


def test_blocks_shapes_and_dense_layout():
    blocks = sh_rotation_blocks(R_GENERIC, 7)
    assert [b.shape for b in blocks] == [(2 * l + 1, 2 * l + 1) for l in range(7)]
    assert all(b.dtype == np.float64 for b in blocks)
    D = sh_rotation_matrix(R_GENERIC, 7)
    assert D.shape == (49, 49)
    for l, b in enumerate(blocks):
        np.testing.assert_array_equal(D[l * l:(l + 1) ** 2, l * l:(l + 1) ** 2], b)
    band = np.repeat(np.arange(7), 2 * np.arange(7) + 1)
    assert np.all(D[band[:, None] != band[None, :]] == 0)  # nothing across bands
    # a lower order is the leading part of a higher one
    np.testing.assert_allclose(sh_rotation_matrix(R_GENERIC, 4), D[:16, :16], atol=0)


# ---------------------------------------------------------------- group properties

def test_identity_rotation_gives_identity():
    D = sh_rotation_matrix(np.eye(3), 20)
    np.testing.assert_allclose(D, np.eye(400), atol=1e-14)


def test_composition():
    R1 = Rotation.random(random_state=5).as_matrix()
    R2 = Rotation.random(random_state=6).as_matrix()
    for order in (3, 12):
        np.testing.assert_allclose(
            sh_rotation_matrix(R1 @ R2, order),
            sh_rotation_matrix(R1, order) @ sh_rotation_matrix(R2, order), atol=1e-11)


def test_inverse_is_transpose():
    D = sh_rotation_matrix(R_GENERIC, 10)
    np.testing.assert_allclose(sh_rotation_matrix(R_GENERIC.T, 10), D.T, atol=1e-12)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 0, 1], [0.2, -0.5, 0.8]])
def test_full_turn_is_identity(axis):
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(2 * np.pi * n).as_matrix()
    np.testing.assert_allclose(sh_rotation_matrix(R, 15), np.eye(225), atol=1e-11)
    # built up from 7 steps of 2pi/7
    step = sh_rotation_matrix(Rotation.from_rotvec(2 * np.pi / 7 * n).as_matrix(), 10)
    np.testing.assert_allclose(np.linalg.matrix_power(step, 7), np.eye(100), atol=1e-11)


# ---------------------------------------------------------------- edge cases

@pytest.mark.parametrize("angle", [1e-12, 1e-9, 1e-6])
def test_near_identity(angle):
    R = Rotation.from_rotvec(angle * np.array([0.6, 0.0, 0.8])).as_matrix()
    D = sh_rotation_matrix(R, 12)
    assert orth_error(D) < 1e-12
    assert identity_error(R, 12, random_dirs(300, 3)) < 1e-10
    # first-order: D - I is small, proportional to the angle
    assert np.max(np.abs(D - np.eye(144))) < 20 * angle + 1e-13


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -2, 0.5]])
def test_half_turn(axis):
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.pi * n).as_matrix()
    D = sh_rotation_matrix(R, 12)
    assert orth_error(D) < 1e-12
    assert identity_error(R, 12, random_dirs(300, 4)) < 1e-10
    np.testing.assert_allclose(D @ D, np.eye(144), atol=1e-11)  # involution


def test_gimbal_lock_euler():
    # Euler y = +-90 degrees: x and z rotations act about the same axis
    for e in [(0.4, np.pi / 2, -0.3), (1.0, -np.pi / 2, 2.0), (np.pi, 0.0, np.pi)]:
        R = euler_to_matrix(e)
        assert identity_error(R, 10, random_dirs(300, 5)) < 1e-10


# ---------------------------------------------------------------- re-projection

def _gauss_grid(n_theta, n_phi):
    """Gauss-Legendre in cos(theta) x uniform phi: exact for band < min(2 n_theta, n_phi/..)."""
    z, wz = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    s = np.sqrt(1 - zz ** 2)
    dirs = np.stack([s * np.cos(pp), s * np.sin(pp), zz], -1).reshape(-1, 3)
    w = (wz[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None, :]).reshape(-1)
    return dirs, w


def test_agrees_with_reprojection_of_rotated_function():
    """Project f and f(R^T .) with a quadrature; the rotated projection is D @ c."""
    order = 10
    a = np.array([0.3, 0.5, -0.8]); a /= np.linalg.norm(a)
    b = np.array([-0.7, 0.1, 0.2]); b /= np.linalg.norm(b)

    def f(w):  # smooth, not band-limited: coefficients decay like 2^l / l!
        return np.exp(2.0 * (w @ a)) + 0.5 * (w @ b) ** 3 - np.cos(3.0 * w[:, 2])

    dirs, wq = _gauss_grid(48, 97)
    Y = eval_sh(dirs, order)
    assert np.max(np.abs((Y * wq[:, None]).T @ Y - np.eye(order ** 2))) < 1e-12
    R = Rotation.random(random_state=42).as_matrix()
    c = Y.T @ (wq * f(dirs))
    c_turned = Y.T @ (wq * f(dirs @ R))           # f(R^T w), rows w
    np.testing.assert_allclose(sh_rotation_matrix(R, order) @ c, c_turned, atol=1e-11)
    np.testing.assert_allclose(rotate_coeffs(c, R), c_turned, atol=1e-11)
    assert np.max(np.abs(sh_rotation_matrix(R.T, order) @ c - c_turned)) > 1e-2


def test_agrees_with_least_squares_fit():
    """Band-limited polynomial, fitted by least squares on random directions."""
    order = 5
    R = Rotation.random(random_state=9).as_matrix()
    a, b, e = random_dirs(3, 10)

    def f(w):  # degree 4 polynomial -> bands 0..4 exactly
        return (w @ a) ** 4 - 2 * (w @ b) ** 2 * (w @ e) + 0.3 * (w @ e)

    dirs = random_dirs(3000, 11)
    Y = eval_sh(dirs, order)
    c = np.linalg.lstsq(Y, f(dirs), rcond=None)[0]
    c_turned = np.linalg.lstsq(Y, f(dirs @ R), rcond=None)[0]
    np.testing.assert_allclose(rotate_coeffs(c, R), c_turned, atol=1e-11)


# ---------------------------------------------------------------- property tests

@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), order=st.integers(1, 12))
def test_property_random_rotations(seed, order):
    R = Rotation.random(random_state=seed).as_matrix()
    D = sh_rotation_matrix(R, order)
    assert np.all(np.isfinite(D))
    assert orth_error(D) < 1e-10
    dirs = random_dirs(40, seed)
    assert np.max(np.abs(eval_sh(dirs @ R.T, order) - eval_sh(dirs, order) @ D.T)) < 1e-10


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), order=st.integers(1, 9), k=st.integers(1, 4))
def test_property_rotate_coeffs_matches_dense(seed, order, k):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    c = rng.normal(size=(order ** 2, k))
    out = rotate_coeffs(c, R)
    np.testing.assert_allclose(out, sh_rotation_matrix(R, order) @ c, atol=1e-12)
    # rotation preserves the energy of every band
    for l in range(order):
        s = slice(l * l, (l + 1) ** 2)
        np.testing.assert_allclose(np.sum(out[s] ** 2, 0), np.sum(c[s] ** 2, 0),
                                   rtol=1e-11, atol=1e-14)


# ---------------------------------------------------------------- rotate_coeffs

def test_rotate_coeffs_shapes():
    c1 = np.arange(25, dtype=float)
    c3 = np.random.default_rng(0).normal(size=(25, 3))
    D = sh_rotation_matrix(R_GENERIC, 5)
    np.testing.assert_allclose(rotate_coeffs(c1, R_GENERIC), D @ c1, atol=1e-13)
    out = rotate_coeffs(c3, R_GENERIC)
    assert out.shape == (25, 3) and out.dtype == np.float64
    np.testing.assert_allclose(out, D @ c3, atol=1e-13)
    before = c3.copy()
    rotate_coeffs(c3, R_GENERIC)
    np.testing.assert_array_equal(c3, before)  # input untouched
    assert rotate_coeffs(np.array([2.5]), R_GENERIC).tolist() == [2.5]  # band 0 invariant
    np.testing.assert_allclose(rotate_coeffs(c3.astype(np.float32), R_GENERIC), D @ c3,
                               atol=1e-5)


@pytest.mark.parametrize("shape", [(0,), (24,), (26, 3), (9, 3, 1), ()])
def test_rotate_coeffs_rejects_bad_shapes(shape):
    with pytest.raises(ValueError):
        rotate_coeffs(np.zeros(shape), R_GENERIC)


# ---------------------------------------------------------------- validation

def test_rejects_reflection_with_clear_message():
    for M in (np.diag([1.0, 1.0, -1.0]), -np.eye(3), -R_GENERIC):
        with pytest.raises(ValueError, match="reflection"):
            sh_rotation_matrix(M, 3)
        with pytest.raises(ValueError, match="reflection"):
            rotate_coeffs(np.zeros(9), M)


@pytest.mark.parametrize("M", [
    np.eye(2), np.eye(4), np.ones(3), 2.0 * np.eye(3),
    np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # shear
    np.full((3, 3), np.nan), np.zeros((3, 3)),
])
def test_rejects_non_rotations(M):
    with pytest.raises(ValueError):
        sh_rotation_blocks(M, 3)


def test_tolerance_and_cleanup():
    # within 1e-6: accepted, and D is still orthogonal to round-off
    noisy = R_GENERIC + 2e-7 * np.random.default_rng(1).normal(size=(3, 3))
    check_rotation(noisy)
    assert orth_error(sh_rotation_matrix(noisy, 20)) < 1e-12
    with pytest.raises(ValueError, match="not orthogonal"):
        check_rotation(R_GENERIC + 1e-4)
    # lists work
    np.testing.assert_allclose(check_rotation(np.eye(3).tolist()), np.eye(3))


@pytest.mark.parametrize("order", [0, -1, 2.5, True, 1000])
def test_rejects_bad_order(order):
    with pytest.raises(ValueError):
        sh_rotation_blocks(R_GENERIC, order)


# ---------------------------------------------------------------- Euler

def test_euler_single_axes_by_hand():
    np.testing.assert_allclose(euler_to_matrix((0, 0, np.pi / 2)) @ [1, 0, 0], [0, 1, 0],
                               atol=1e-15)  # z turns x to y
    np.testing.assert_allclose(euler_to_matrix((np.pi / 2, 0, 0)) @ [0, 1, 0], [0, 0, 1],
                               atol=1e-15)  # x turns y to z
    np.testing.assert_allclose(euler_to_matrix((0, np.pi / 2, 0)) @ [0, 0, 1], [1, 0, 0],
                               atol=1e-15)  # y turns z to x


def test_euler_order_is_x_then_y_then_z():
    e = (0.1, 0.2, 0.3)
    R = euler_to_matrix(e)
    # scipy lowercase 'xyz' = extrinsic: about fixed x, then y, then z -> Rz Ry Rx
    np.testing.assert_allclose(R, Rotation.from_euler("xyz", e).as_matrix(), atol=1e-15)
    rx, ry, rz = (euler_to_matrix(v) for v in ((0.1, 0, 0), (0, 0.2, 0), (0, 0, 0.3)))
    np.testing.assert_allclose(R, rz @ ry @ rx, atol=1e-15)
    assert np.max(np.abs(R - rx @ ry @ rz)) > 1e-3  # the order matters here


def test_euler_rejects_bad_input():
    for bad in [(0.1, 0.2), (0.1, 0.2, 0.3, 0.4), (0.0, np.inf, 0.0)]:
        with pytest.raises(ValueError):
            euler_to_matrix(bad)


def test_euler_matches_mathutils():
    pytest.importorskip("bpy")
    import mathutils
    rng = np.random.default_rng(3)
    for e in list(rng.uniform(-7, 7, size=(20, 3))) + [(0.1, 0.2, 0.3), (0, np.pi / 2, 0)]:
        ref = np.array(mathutils.Euler(tuple(float(v) for v in e), "XYZ").to_matrix())
        np.testing.assert_allclose(euler_to_matrix(e), ref, atol=1e-6)  # mathutils is float32
