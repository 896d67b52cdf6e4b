"""Subproblem solvers and the arrival cost against independent computations."""
import numpy as np
import pytest
from scipy.optimize import least_squares

from bcmhe_ros.core.arrival_cost import ArrivalCost
from bcmhe_ros.eval.synthetic import synthetic_landmark_tick
from bcmhe_ros.core.landmark_subproblem import LandmarkStage
from bcmhe_ros.core.models import Models
from bcmhe_ros.core.robot import RobotParams
from bcmhe_ros.core.state_subproblem import StateStage

MODELS = Models(RobotParams(), 0.01, 10)


def np_bearing(z, l):
    d = l - z[:2]
    c, s = np.cos(z[2]), np.sin(z[2])
    b = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    return b / np.linalg.norm(d)


def test_landmark_subproblem_reaches_the_scipy_optimum():
    """(P_k,l,j) by our unrolled monotone Gauss-Newton reaches scipy's least-squares optimum.

    Some synthetic landmarks have little parallax (a 0.5 rad arc), so we give it 60 iterations;
    the estimator runs 3 per tick, warm-started at the previous tick's estimate."""
    p0, prior_mean, prior_info, Z, Y, A, Rinv = synthetic_landmark_tick(20, 11, seed=3)
    A[::3, ::2] = 0.0                                  # some landmarks unseen at some ticks
    stage = LandmarkStage(iterations=60, max_step=1.0, chunk=8, workers=1, window=11)
    p = stage.solve(p0, prior_mean, prior_info, Z, Y, A, Rinv)
    Sr = np.linalg.cholesky(Rinv).T
    for i in range(20):
        Sp = np.linalg.cholesky(prior_info[i]).T

        def res(q):
            r = [Sp @ (q - prior_mean[i])]
            r += [Sr @ (Y[i, w] - np_bearing(Z[:, w], q)) for w in range(Z.shape[1]) if A[i, w]]
            return np.concatenate(r)

        ref = least_squares(res, p0[i], xtol=1e-14, ftol=1e-14, gtol=1e-14).x
        np.testing.assert_allclose(p[i], ref, atol=1e-7)


def test_landmark_stage_identical_for_any_worker_count_and_chunk_padding():
    # 603 > PARALLEL_MIN, so the pool really splits the work (and the padding differs)
    args = synthetic_landmark_tick(603, 11, seed=1)
    outs = []
    for workers, chunk in ((1, 256), (2, 256), (3, 8), (2, 24), (2, 64)):
        stage = LandmarkStage(3, 1.0, chunk=chunk, workers=workers, window=11)
        outs.append(stage.solve(*args))
        stage.close()
    for other in outs[1:]:
        assert np.array_equal(outs[0], other)
    # a landmark's result does not depend on which other landmarks share its chunk
    stage = LandmarkStage(3, 1.0, chunk=8, workers=1, window=11)
    sub = [a[5:17] if a.ndim and a.shape[0] == 603 else a for a in args]
    assert np.array_equal(stage.solve(*sub), outs[0][5:17])


def test_compiled_solver_equals_the_casadi_virtual_machine_bit_for_bit():
    args = synthetic_landmark_tick(50, 11, seed=2)
    vm = LandmarkStage(3, 1.0, chunk=16, workers=1, window=11, compile_functions=False)
    cc = LandmarkStage(3, 1.0, chunk=16, workers=1, window=11, compile_functions=True)
    assert np.array_equal(vm.solve(*args), cc.solve(*args))


def test_short_window_is_padded_without_changing_the_result():
    """While k < N the window is shorter: padding with unseen slots adds exact zeros."""
    p0, pm, pi, Z, Y, A, R = synthetic_landmark_tick(20, 4, seed=6)
    short = LandmarkStage(3, 1.0, chunk=8, workers=1, window=4).solve(p0, pm, pi, Z, Y, A, R)
    padded = LandmarkStage(3, 1.0, chunk=8, workers=1, window=11).solve(p0, pm, pi, Z, Y, A, R)
    assert np.array_equal(short, padded)


def test_state_subproblem_reaches_the_scipy_optimum():
    """(P_k,z) by our Gauss-Newton equals scipy's optimum of the same cost."""
    rng = np.random.default_rng(5)
    W = 11
    truth = np.cumsum(np.vstack([[0, 0, 0.2], rng.normal([0.05, 0.01, 0.02], 0.01, (W - 1, 3))]), axis=0)
    U = np.diff(truth, axis=0) + rng.normal(0, 0.003, (W - 1, 3))
    L = rng.uniform(-2, 2, (15, 2)) + truth[-1, :2]
    frames = []
    for l in range(W):
        idx = rng.choice(15, size=9, replace=False)
        y = np.array([np_bearing(truth[l], L[j]) for j in idx]) + rng.normal(0, 0.03, (9, 2))
        frames.append((L[idx], y, np.zeros((9, 2, 2))))
    Q_in, R_vis = np.eye(3) * 1e-5, np.eye(2) * 1e-3
    P_prior = np.diag([1e-4, 1e-4, 1e-4])
    z_prior = truth[0] + [0.01, -0.01, 0.005]
    Z0 = truth + rng.normal(0, 0.02, truth.shape)
    stage = StateStage(iterations=6, Q_in=Q_in, R_vis=R_vis)
    Z, _ = stage.solve(Z0, z_prior, P_prior, U, frames)

    Sp = np.linalg.cholesky(np.linalg.inv(P_prior)).T
    Si = np.linalg.cholesky(np.linalg.inv(Q_in)).T
    Sv = np.linalg.cholesky(np.linalg.inv(R_vis)).T

    def res(x):
        X = x.reshape(W, 3)
        r = [Sp @ (X[0] - z_prior)]
        r += [Si @ (X[l + 1] - X[l] - U[l]) for l in range(W - 1)]
        r += [Sv @ (y - np_bearing(X[l], lm)) for l, (Ls, Ys, _) in enumerate(frames) for lm, y in zip(Ls, Ys)]
        return np.concatenate(r)

    ref = least_squares(res, Z0.ravel(), xtol=1e-15, ftol=1e-15, gtol=1e-15).x.reshape(W, 3)
    np.testing.assert_allclose(Z, ref, atol=1e-8)


def test_state_subproblem_chunks_are_bit_identical_over_workers_and_match_casadi():
    """A window of 11 states with 700 bearings each (a big chunk and a small one per state:
    over the workers) and one with none: 1, 2 and 3 workers give the same zeta* bit for bit; CasADi's own evaluation
    of the same chunk function (no compiler) agrees to rounding."""
    from bcmhe_ros.core import state_subproblem as ss
    rng = np.random.default_rng(8)
    W, M = 11, 700
    truth = np.cumsum(np.vstack([[0, 0, 0.2], rng.normal([0.05, 0.01, 0.02], 0.01, (W - 1, 3))]), axis=0)
    U = np.diff(truth, axis=0) + rng.normal(0, 0.003, (W - 1, 3))
    frames = []
    for l in range(W):
        m = 0 if l == 4 else M
        L = truth[l, :2] + rng.uniform(-3, 3, (m, 2))
        y = np.array([np_bearing(truth[l], lm) for lm in L]).reshape(m, 2) + rng.normal(0, 0.03, (m, 2))
        frames.append((L, y, np.zeros((m, 2, 2))))
    assert M >= ss.BIG_MIN and (W - 1) * M >= ss.PARALLEL_MIN_ROWS
    Z0 = truth + rng.normal(0, 0.02, truth.shape)
    args = (Z0, truth[0], np.eye(3) * 1e-4, U, frames)
    out = {}
    for key in ((True, 1), (True, 2), (True, 3), (False, 1)):
        stage = StateStage(3, np.eye(3) * 1e-5, np.eye(2) * 1e-3, compile_functions=key[0],
                           workers=key[1])
        out[key] = stage.solve(*args)
        stage.close()
    for key in ((True, 2), (True, 3)):
        assert np.array_equal(out[key][0], out[True, 1][0]) and out[key][1] == out[True, 1][1]
    np.testing.assert_allclose(out[False, 1][0], out[True, 1][0], rtol=0, atol=1e-12)
    assert np.abs(out[True, 1][0] - truth).max() < 0.01      # and it solved the window
    # the landmarks as map rows (Algorithm 1's call): the same zeta*, bit for bit
    means = rng.permutation(np.concatenate([f[0] for f in frames]))
    where = {tuple(p): i for i, p in enumerate(means.tolist())}
    by_rows = [(np.array([where[tuple(p)] for p in f[0].tolist()], np.int64), f[1], f[2])
               for f in frames]
    for compiled in (True, False):
        stage = StateStage(3, np.eye(3) * 1e-5, np.eye(2) * 1e-3, compile_functions=compiled,
                           workers=2)
        got = stage.solve(Z0, truth[0], np.eye(3) * 1e-4, U, by_rows, means)
        stage.close()
        assert np.array_equal(got[0], out[compiled, 1][0]) and got[1] == out[compiled, 1][1]


# n = 6: one padded chunk; 700: two chunks of 512, the last one padded (with 2 workers: over
# the workers, from PARALLEL_MIN_CHUNKS = 2). compile False: CasADi's own evaluation of the
# same functions.
ARRIVAL_CASES = [(6, True, 1), (700, True, 2), (700, False, 1)]


def test_arrival_cost_runs_two_chunks_over_the_workers():
    from bcmhe_ros.core import arrival_cost
    assert arrival_cost.PARALLEL_MIN_CHUNKS <= -(-700 // arrival_cost.CHUNK)


@pytest.mark.parametrize("n, compiled, workers", ARRIVAL_CASES)
def test_arrival_cost_state_correction_equals_paper_gain_form(n, compiled, workers):
    """Information form == Pi+ - K_z H_z Pi+ with K_z = Pi+ H^T (H Pi+ H^T + R + H_l Pi_ll H_l^T)^-1."""
    rng = np.random.default_rng(2)
    ac = ArrivalCost(MODELS, np.eye(2) * 1e-3, np.eye(2) * 0.009, compiled, workers)
    z = np.array([0.3, 0.1, 0.4])
    A = rng.normal(size=(3, 3))
    P_plus = A @ A.T * 1e-3 + np.eye(3) * 1e-4
    L = z[:2] + rng.uniform(-2, 2, (n, 2))
    B = rng.normal(size=(n, 2, 2))
    P_ll = B @ np.swapaxes(B, 1, 2) * 1e-2 + np.eye(2) * 1e-3
    got = ac.correct_state(z, P_plus, L, P_ll)
    ac.close()
    _, Hz, Hl = MODELS.h_jac_batch(z, L)
    H = Hz.reshape(2 * n, 3)
    Rb = np.zeros((2 * n, 2 * n))
    for j in range(n):
        Rb[2 * j:2 * j + 2, 2 * j:2 * j + 2] = 1e-3 * np.eye(2) + Hl[j] @ P_ll[j] @ Hl[j].T
    K = P_plus @ H.T @ np.linalg.inv(H @ P_plus @ H.T + Rb)
    # atol: the reference inverts a 2n x 2n matrix (1400 x 1400: 4e-15 of rounding)
    np.testing.assert_allclose(got, P_plus - K @ H @ P_plus, rtol=1e-9,
                               atol=1e-10 * np.abs(P_plus).max())


@pytest.mark.parametrize("n, compiled, workers", ARRIVAL_CASES)
def test_arrival_cost_landmark_correction_equals_paper_gain_form(n, compiled, workers):
    """Joseph form == Pi_jj - K_j H_j Pi_jj with the paper's (typo-resolved) S_j."""
    rng = np.random.default_rng(4)
    R = np.eye(2) * 1e-3
    ac = ArrivalCost(MODELS, R, np.eye(2) * 0.009, compiled, workers)
    z = np.array([0.0, 0.2, -0.3])
    P_plus = np.diag([1e-3, 2e-3, 1e-3])
    L = z[:2] + rng.uniform(-2, 2, (n, 2))
    P_ll = np.stack([np.diag(rng.uniform(0.01, 0.5, 2)) for _ in range(n)])
    got = ac.correct_landmarks(z, P_plus, L, P_ll)
    ac.close()
    _, Hz, Hl = MODELS.h_jac_batch(z, L)
    for j in range(n):
        S = Hl[j] @ P_ll[j] @ Hl[j].T + R + Hz[j] @ P_plus @ Hz[j].T
        K = P_ll[j] @ Hl[j].T @ np.linalg.inv(S)
        np.testing.assert_allclose(got[j], P_ll[j] - K @ Hl[j] @ P_ll[j], rtol=1e-9, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(got[j]) > 0)
