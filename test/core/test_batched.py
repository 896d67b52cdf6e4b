"""The GIL-free per-landmark kernels equal numpy's stacked linear algebra, and do not depend on
how a stack is split (what makes the parallel landmark work bit-identical)."""
import numpy as np
import pytest

from bcmhe_ros.core.batched import inv2, inv2_lu, left2, outer2, right, sqrtm_psd2, sym_positive_part2

RNG = np.random.default_rng(11)


def test_kernels_equal_numpy():
    L, n = 300, 23
    X = RNG.normal(size=(L, 2, 2))
    H = X @ np.swapaxes(X, 1, 2) + 0.1 * np.eye(2)        # SPD, as H_ll is
    Y, Z = RNG.normal(size=(L, 2, n)), RNG.normal(size=(L, 2, n))
    P = RNG.normal(size=(n, 5))
    np.testing.assert_allclose(inv2(H), np.linalg.inv(H), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(inv2(H) @ H, np.broadcast_to(np.eye(2), (L, 2, 2)), atol=1e-9)
    np.testing.assert_allclose(left2(X, Y), X @ Y, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(outer2(Y, Z), Y @ np.swapaxes(Z, 1, 2), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(right(Y, P), Y @ P, rtol=1e-12, atol=1e-12)


def test_inv2_lu_is_numpys_inverse_bit_for_bit():
    """Algorithm 1's landmark priors use inv2_lu for np.linalg.inv (6x faster): the same bits,
    zeros' signs included, on covariances, general matrices, ties of the pivot, zeros and
    extreme scales; a singular block raises as numpy does."""
    n = 20000
    M = RNG.normal(size=(n, 2, 2))
    P = M @ np.swapaxes(M, 1, 2) + 1e-3 * np.eye(2)
    Z = M.copy()
    Z[::4, 1, 0], Z[1::4, 0, 1], Z[2::4, 0, 0] = 0.0, -0.0, 0.0
    Z[3::4, 0, 0] = -Z[3::4, 1, 0]                           # |a| = |c|: no row swap
    for A in (P, M, Z, P * 1e-150, P * 1e150, np.diag([2.0, -3.0])[None], M[:0]):
        got, ref = inv2_lu(A), np.linalg.inv(A)
        assert got.shape == ref.shape
        assert np.array_equal(got, ref) and np.array_equal(np.signbit(got), np.signbit(ref))
    for singular in (np.zeros((1, 2, 2)), np.array([[[1.0, 2.0], [2.0, 4.0]]])):
        with pytest.raises(np.linalg.LinAlgError):
            np.linalg.inv(singular)
        with pytest.raises(np.linalg.LinAlgError):
            inv2_lu(singular)


def test_rows_do_not_depend_on_the_split():
    L, n = 257, 17
    X, Y = RNG.normal(size=(L, 2, 2)), RNG.normal(size=(L, 2, n))
    H = X @ np.swapaxes(X, 1, 2) + np.eye(2)
    whole = (inv2(H), left2(X, Y), outer2(Y, Y))
    for cut in (1, 128, 200):
        for full, a, b in zip(whole, (inv2(H[:cut]), left2(X[:cut], Y[:cut]),
                                      outer2(Y[:cut], Y[:cut])),
                              (inv2(H[cut:]), left2(X[cut:], Y[cut:]), outer2(Y[cut:], Y[cut:]))):
            assert np.array_equal(full, np.concatenate([a, b]))


def test_positive_part_and_square_root_equal_the_eigendecomposition():
    """The closed forms against LAPACK's eigh on stacks with every sign pattern of the
    eigenvalues (both positive, one of each, both negative, a zero one) and rank-one and zero
    semidefinite matrices."""
    rng = np.random.default_rng(11)
    A = rng.normal(size=(600, 2, 2))
    M = A + np.swapaxes(A, 1, 2)
    M[:100] = A[:100] @ np.swapaxes(A[:100], 1, 2)             # positive semidefinite
    M[100:200] = -M[:100]                                      # negative
    M[200:210] = np.diag([1.0, 0.0]) * rng.uniform(-1, 1, (10, 1, 1))   # a zero eigenvalue
    w, V = np.linalg.eigh(M)
    pos, top = sym_positive_part2(M)
    np.testing.assert_allclose(pos, (V * np.maximum(w, 0)[:, None, :]) @ np.swapaxes(V, 1, 2),
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(top, w[:, -1], rtol=0, atol=1e-13)
    assert np.array_equal(pos[:100], M[:100]) and not np.any(pos[100:200])
    P = A @ np.swapaxes(A, 1, 2)
    P[:10, 1, :] = P[:10, :, 1] = 0.0                          # rank one
    P[10] = 0.0
    w, V = np.linalg.eigh(P)
    ref = (V * np.sqrt(np.maximum(w, 0))[:, None, :]) @ np.swapaxes(V, 1, 2)
    S = sqrtm_psd2(P)
    np.testing.assert_allclose(S, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(S @ S, P, rtol=0, atol=1e-12)
