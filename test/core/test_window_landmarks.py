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
    p0 = za.copy()
    p0[::3] = za[::3] + rng.normal(0, 0.3, (len(p0[::3]), 3))   # frames away from z_a too
    return Lx, Z, Y, A, E, l0, G, SC, za, SV, F, B, p0


def rot(theta):
    return np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])


def prior(l, zeta_a, l0, G, za, B, f, p0, anchor_frame):
    """Written apart from core.window_landmarks.prior_residual: the anchor x_a = p0 + d, the
    landmark seen from it, rotated back by the anchor's turn d_theta, against where it was."""
    d = zeta_a - za
    if not anchor_frame:
        return l - l0 - G @ d - B @ f
    x_a = p0[:2] + d[:2]
    rel0 = l0 - p0[:2]
    G_rigid = np.array([[1.0, 0.0, -rel0[1]], [0.0, 1.0, rel0[0]]])
    return rot(d[2]).T @ (l - x_a) - rel0 - (G - G_rigid) @ d - B @ f


def residuals(l, Z, Y, A, e, l0, G, SC, za, SV, f, B, p0, anchor_frame):
    r = [SC @ prior(l, Z[e], l0, G, za, B, Z[f], p0, anchor_frame)]
    for t in range(Z.shape[0]):
        r.append(SV @ (Y[t] - h(Z[t], l)) if A[t] else np.zeros(2))
    return np.concatenate(r)


def numeric_terms(args, anchor_frame=True):
    Lx, Z, Y, A, E, l0, G, SC, za, SV, F, B, p0 = args
    L, w = Lx.shape[0], Z.shape[0]
    out = []
    for j in range(L):
        e, f = int(E[j].argmax()), int(F[j].argmax())

        def r_of(l, Zf):
            return residuals(l, Zf.reshape(w, 3), Y[j], A[j], e, l0[j], G[j], SC[j], za[j], SV,
                             f, B[j], p0[j], anchor_frame)

        r0 = r_of(Lx[j], Z.ravel())
        eps = 1e-7
        Jl = np.stack([(r_of(Lx[j] + eps * d, Z.ravel()) - r_of(Lx[j] - eps * d, Z.ravel()))
                       / (2 * eps) for d in np.eye(2)], 1)
        Jz = np.stack([(r_of(Lx[j], Z.ravel() + eps * d) - r_of(Lx[j], Z.ravel() - eps * d))
                       / (2 * eps) for d in np.eye(3 * w)], 1)
        out.append((Jl.T @ Jl, Jl.T @ r0, Jz.T @ Jl, Jz.T @ Jz, Jz.T @ r0, r0 @ r0))
    return out


@pytest.mark.parametrize("anchor_frame", [True, False])
def test_terms_equal_numerically_differentiated_residuals(anchor_frame):
    args = problem(L=5, w=6)
    blocks = LandmarkBlocks(W_max=6, workers=1, anchor_frame=anchor_frame)
    Hll, gl, Hzl, Hzz, gz, cost = blocks.evaluate(*args)
    ref = numeric_terms(args, anchor_frame)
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


def test_anchor_frame_prior_ignores_a_rigid_motion_of_anchor_and_landmark():
    """A rigid conditional (G = [I, J (l0 - x_a)], B = 0, as at a landmark's birth) turned and
    shifted with its anchor costs nothing in the anchor frame, away from the linearisation
    point too; the map-frame (linear) form charges the same motion. Both agree with each other
    to first order: same value and same Jacobian in zeta_a at d = 0."""
    from bcmhe_ros.core.window_landmarks import prior_residual
    rng = np.random.default_rng(8)
    za = np.array([1.0, -0.5, 0.4])
    l0 = np.array([3.0, 1.0])
    rel0 = l0 - za[:2]
    G = np.array([[1.0, 0.0, -rel0[1]], [0.0, 1.0, rel0[0]]])
    B, f = np.zeros((2, 3)), np.zeros(3)
    # the current estimate: the landmark 0.6 m further along, the anchor moved
    zeta = za + np.array([0.2, -0.1, 0.05])
    l = l0 + 0.6 * rel0 / np.linalg.norm(rel0) + np.array([0.2, -0.1])
    phi, shift = 0.3, np.array([0.7, -1.2])
    zeta2 = np.r_[rot(phi) @ zeta[:2] + shift, zeta[2] + phi]
    l2 = rot(phi) @ l + shift
    r1 = prior_residual(l, zeta, l0, G, za, B, f, za, True)
    r2 = prior_residual(l2, zeta2, l0, G, za, B, f, za, True)
    np.testing.assert_allclose(r2, r1, atol=1e-12)
    np.testing.assert_allclose(r1, prior(l, zeta, l0, G, za, B, f, za, True), atol=1e-12)
    lin1 = prior_residual(l, zeta, l0, G, za, B, f, za, False)
    lin2 = prior_residual(l2, zeta2, l0, G, za, B, f, za, False)
    assert np.linalg.norm(lin2 - lin1) > 0.1        # charged in the map frame (0.22 m here)
    G = G + rng.normal(0, 0.3, (2, 3))                             # any conditional
    l = l0 + rng.normal(0, 0.5, 2)
    for frame in (True, False):
        assert np.allclose(prior_residual(l, za, l0, G, za, B, f, za, frame), l - l0)
    eps = 1e-6
    Ja = [np.stack([(prior_residual(l0, za + eps * e, l0, G, za, B, f, za, frame)
                     - prior_residual(l0, za - eps * e, l0, G, za, B, f, za, frame)) / (2 * eps)
                    for e in np.eye(3)], 1) for frame in (True, False)]
    np.testing.assert_allclose(Ja[0], -G, atol=1e-8)
    np.testing.assert_allclose(Ja[1], -G, atol=1e-8)


def test_rigid_drift_is_the_old_maps_exact_rigid_motion_in_the_anchor_frame():
    """``reentry_drift: rigid``: re-entering landmarks of anchors spread over 4 m, one drift eta
    (turn and shift of the old map about the anchors' centroid c). Each re-expressed
    conditional equals, in the anchor frame and exactly (not only to first order), its own
    anchor-frame residual with that anchor moved rigidly with the map, x_a' = c + R(eta_theta)
    (x_a - c) + eta_xy; in the map frame it is linear with loadings G T_a. The shared drift
    moves every anchor by eta itself, which a far anchor's true motion is not."""
    from bcmhe_ros.core.anchored_mhe import rigid_drift
    from bcmhe_ros.core.window_landmarks import prior_residual
    rng = np.random.default_rng(11)
    anchors = np.column_stack([rng.uniform(-2, 2, 5), rng.uniform(-2, 2, 5),
                               rng.uniform(-3, 3, 5)])
    l0 = anchors[:, :2] + rng.uniform(-2, 2, (5, 2))
    G = rng.normal(0, 0.5, (5, 2, 3))
    B, f = rng.normal(0, 0.05, (5, 2, 3)), rng.normal(0, 1.0, 3)
    GT, frames = rigid_drift(G, anchors)
    c = anchors[:, :2].mean(axis=0)
    np.testing.assert_allclose(frames[:, :2], np.broadcast_to(c, (5, 2)), atol=0)
    np.testing.assert_array_equal(frames[:, 2], anchors[:, 2])
    eta = np.array([0.15, -0.2, 0.25])                     # far from linear: 0.25 rad
    zero = np.zeros(3)
    for j in range(5):
        l = l0[j] + rng.normal(0, 0.4, 2)
        moved = c + rot(eta[2]) @ (anchors[j, :2] - c) + eta[:2]
        T = np.eye(3)
        T[0, 2], T[1, 2] = -(anchors[j, 1] - c[1]), anchors[j, 0] - c[0]
        np.testing.assert_allclose(GT[j], G[j] @ T, atol=1e-15)
        # the anchor's own anchor-frame residual, the anchor moved rigidly with the map
        Gr = np.array([[1, 0, -(l0[j, 1] - anchors[j, 1])], [0, 1, l0[j, 0] - anchors[j, 0]]])
        own = rot(-eta[2]) @ (l - moved) - (l0[j] - anchors[j, :2]) - (G[j] - Gr) @ (T @ eta) \
            - B[j] @ f
        new = prior_residual(l, eta, l0[j], GT[j], zero, B[j], f, frames[j], True)
        np.testing.assert_allclose(new, own, atol=1e-12)
        lin = prior_residual(l, eta, l0[j], GT[j], zero, B[j], f, frames[j], False)
        np.testing.assert_allclose(lin, l - l0[j] - G[j] @ T @ eta - B[j] @ f, atol=1e-12)
        if np.linalg.norm(anchors[j, :2] - c) > 0.5:        # the shared drift differs there
            shared = prior_residual(l, eta, l0[j], G[j], zero, B[j], f, anchors[j], True)
            assert np.linalg.norm(shared - own) > 1e-3
