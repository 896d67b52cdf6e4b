"""The landmark subproblems of the anchored window: Gauss-Newton terms against an independent
numpy computation, padding, and bit-identity for any number of workers."""
import numpy as np
import pytest

from bcmhe_ros.core.window_landmarks import BLOCK, PARALLEL_MIN_BLOCKS, LandmarkBlocks

RNG = np.random.default_rng(5)


def h(z, l):
    d = l - z[:2]
    c, s = np.cos(z[2]), np.sin(z[2])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) / np.linalg.norm(d)


def problem(L, w, seed=0):
    rng = np.random.default_rng(seed)
    Z = np.cumsum(np.vstack([[0.0, 0.0, 0.1], rng.normal([0.05, 0.02, 0.02], 0.01, (w - 1, 3))]), 0)
    Lx = Z[-1, :2] + rng.uniform(-2.0, 2.0, (L, 2))
    Y = np.array([[h(Z[t], Lx[j]) + rng.normal(0, 0.03, 2) for t in range(w)] for j in range(L)])
    A = (rng.uniform(size=(L, w)) < 0.8).astype(float)
    E = np.zeros((L, w))
    E[np.arange(L), rng.integers(0, w, L)] = 1.0
    F = np.zeros((L, w))
    F[:, w - 1] = 1.0                      # the last column plays the common factor
    l0 = Lx + rng.normal(0, 0.1, (L, 2))
    G = rng.normal(0, 0.5, (L, 2, 3))
    B = rng.normal(0, 0.05, (L, 2, 3))
    SC = np.linalg.cholesky(np.linalg.inv(np.eye(2) * 0.04 + 0.01 * np.eye(2)))[None].repeat(L, 0)
    SC = np.swapaxes(SC, 1, 2)
    za = Z[E.argmax(1)] + rng.normal(0, 0.01, (L, 3))
    SV = np.linalg.cholesky(np.linalg.inv(np.eye(2) * 1e-3)).T
    return Lx, Z, Y, A, E, l0, G, SC, za, SV, F, B


def residuals(l, Z, Y, A, e, l0, G, SC, za, SV, f, B):
    r = [SC @ (l - l0 - G @ (Z[e] - za) - B @ Z[f])]
    for t in range(Z.shape[0]):
        r.append(SV @ (Y[t] - h(Z[t], l)) if A[t] else np.zeros(2))
    return np.concatenate(r)


def numeric_terms(args):
    Lx, Z, Y, A, E, l0, G, SC, za, SV, F, B = args
    L, w = Lx.shape[0], Z.shape[0]
    out = []
    for j in range(L):
        e, f = int(E[j].argmax()), int(F[j].argmax())

        def r_of(l, Zf):
            return residuals(l, Zf.reshape(w, 3), Y[j], A[j], e, l0[j], G[j], SC[j], za[j], SV,
                             f, B[j])

        r0 = r_of(Lx[j], Z.ravel())
        eps = 1e-7
        Jl = np.stack([(r_of(Lx[j] + eps * d, Z.ravel()) - r_of(Lx[j] - eps * d, Z.ravel()))
                       / (2 * eps) for d in np.eye(2)], 1)
        Jz = np.stack([(r_of(Lx[j], Z.ravel() + eps * d) - r_of(Lx[j], Z.ravel() - eps * d))
                       / (2 * eps) for d in np.eye(3 * w)], 1)
        out.append((Jl.T @ Jl, Jl.T @ r0, Jz.T @ Jl, Jz.T @ Jz, Jz.T @ r0, r0 @ r0))
    return out


def test_terms_equal_numerically_differentiated_residuals():
    args = problem(L=5, w=6)
    blocks = LandmarkBlocks(W_max=6, workers=1)
    Hll, gl, Hzl, Hzz, gz, cost = blocks.evaluate(*args)
    ref = numeric_terms(args)
    w = 6
    Hzz_ref = sum(r[3] for r in ref)
    for j, (hll, g, hzl, _, _, _) in enumerate(ref):
        np.testing.assert_allclose(Hll[j], hll, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(gl[j], g, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(Hzl[j], hzl, rtol=1e-6, atol=1e-6)
    for t in range(w):        # only the diagonal blocks: cross blocks come from the linear prior
        np.testing.assert_allclose(Hzz[t], Hzz_ref[3 * t:3 * t + 3, 3 * t:3 * t + 3],
                                   rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(gz, sum(r[4] for r in ref), rtol=1e-6, atol=1e-6)
    assert cost == pytest.approx(sum(r[5] for r in ref), rel=1e-12)


def test_a_short_window_is_padded_exactly():
    args = problem(L=7, w=4, seed=3)
    short = LandmarkBlocks(W_max=4).evaluate(*args)
    padded = LandmarkBlocks(W_max=9).evaluate(*args)
    for a, b in zip(short, padded):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_schur_terms_equal_a_direct_elimination():
    """reduced=True: M = H_ll^-1 and the summed Schur terms against numpy on the returned
    per-landmark blocks (three blocks of BLOCK landmarks, the last one partial)."""
    args = problem(L=2 * BLOCK + 37, w=7, seed=6)
    out = LandmarkBlocks(W_max=9, workers=2).evaluate(*args, reduced=True)
    Hll, gl, Hzl, M, SH, Sg = out[0], out[1], out[2], out[6], out[7], out[8]
    np.testing.assert_allclose(M, np.linalg.inv(Hll), rtol=1e-12, atol=0)
    K = Hzl @ M
    np.testing.assert_allclose(SH, np.einsum("lai,lbi->ab", K, Hzl), rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(Sg, np.einsum("lai,li->a", K, gl), rtol=1e-11, atol=1e-9)
    assert np.abs(SH).max() > 1.0 and SH.shape == (21, 21)      # real numbers, not zeros
    plain = LandmarkBlocks(W_max=9, workers=1).evaluate(*args)
    for a, b in zip(plain, out[:6]):                  # the reduction changes nothing else
        assert np.array_equal(a, b)


def test_bit_identical_for_any_worker_count():
    L = BLOCK * (PARALLEL_MIN_BLOCKS + 3) + 5        # parallel, uneven shares for 2 and 3
    args = problem(L=L, w=8, seed=4)
    outs, mapped = [], []
    for workers in (1, 2, 3):
        blocks = LandmarkBlocks(W_max=8, workers=workers)
        outs.append(blocks.evaluate(*args, reduced=True))
        mapped.append(blocks.map_blocks(lambda a, b: (a, b, args[0][a:b].sum(0)), L))
        blocks.close()
    for other in outs[1:]:
        for a, b in zip(outs[0], other):
            assert np.array_equal(a, b)
    assert [(a, b) for a, b, _ in mapped[0]] == [(i * BLOCK, min(L, (i + 1) * BLOCK))
                                                 for i in range(PARALLEL_MIN_BLOCKS + 4)]
    for other in mapped[1:]:                          # the same blocks, in block order
        assert [(a, b) for a, b, _ in other] == [(a, b) for a, b, _ in mapped[0]]
        assert all(np.array_equal(x[2], y[2]) for x, y in zip(other, mapped[0]))
