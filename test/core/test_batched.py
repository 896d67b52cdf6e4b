"""The GIL-free per-landmark kernels equal numpy's stacked linear algebra, and do not depend on
how a stack is split (what makes the parallel landmark work bit-identical)."""
import numpy as np

from bcmhe_ros.core.batched import inv2, left2, outer2, right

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
