"""One and two iterations of each subproblem solver against an independent numpy step.

The scipy-optimum tests (test_subproblems.py) check where the solvers converge; these check
each iteration exactly (to rounding), so an iteration too few, a wrong weight or a step rule
that differs from the documented one is caught even where many iterations would hide it.
Bearing Jacobians here are written by hand in numpy and checked against CasADi's AD first.
"""
from __future__ import annotations

import numpy as np
import pytest

from bcmhe_ros.core.landmark_subproblem import LandmarkStage
from bcmhe_ros.core.models import Models
from bcmhe_ros.core.robot import RobotParams
from bcmhe_ros.core.state_subproblem import StateStage, sqrt_information
from bcmhe_ros.eval.synthetic import synthetic_landmark_tick

MODELS = Models(RobotParams(), 0.01, 10)


def h(z, l):
    d = l - z[:2]
    c, s = np.cos(z[2]), np.sin(z[2])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) / np.linalg.norm(d)


def dh_dl(z, l):
    d = l - z[:2]
    n = np.linalg.norm(d)
    c, s = np.cos(z[2]), np.sin(z[2])
    Rt = np.array([[c, s], [-s, c]])
    return Rt @ (np.eye(2) / n - np.outer(d, d) / n ** 3)


def dh_dz(z, l):
    d = l - z[:2]
    n = np.linalg.norm(d)
    c, s = np.cos(z[2]), np.sin(z[2])
    dRt = np.array([[-s, c], [-c, -s]])
    return np.hstack([-dh_dl(z, l), (dRt @ d / n)[:, None]])


def test_hand_jacobians_equal_casadi_ad():
    rng = np.random.default_rng(0)
    Z = rng.normal(size=(20, 3))
    L = Z[:, :2] + rng.uniform(0.5, 3.0, (20, 1)) * np.stack(
        [np.cos(a := rng.uniform(0, 6.3, 20)), np.sin(a)], axis=1)
    y, Hz, Hl = MODELS.h_jac_batch(Z, L)
    for i in range(20):
        np.testing.assert_allclose(y[i], h(Z[i], L[i]), atol=1e-14)
        np.testing.assert_allclose(Hl[i], dh_dl(Z[i], L[i]), atol=1e-12)
        np.testing.assert_allclose(Hz[i], dh_dz(Z[i], L[i]), atol=1e-12)


def landmark_step(p, pm, Pinv, Z, Y, A, Rinv, max_step):
    """One monotone Gauss-Newton iteration of (P_k,l,j): of p + {1/2, 1} dp (dp capped at
    max_step) take the one of least cost, or stay if neither lowers it."""
    def cost(q):
        c = (q - pm) @ Pinv @ (q - pm)
        for w in range(Z.shape[1]):
            if A[w]:
                r = Y[w] - h(Z[:, w], q)
                c += r @ Rinv @ r
        return c

    H, g = Pinv.copy(), Pinv @ (p - pm)
    for w in range(Z.shape[1]):
        if A[w]:
            J = dh_dl(Z[:, w], p)
            H += J.T @ Rinv @ J
            g -= J.T @ Rinv @ (Y[w] - h(Z[:, w], p))
    dp = -np.linalg.solve(H, g)
    dp *= min(1.0, max_step / (np.linalg.norm(dp) + 1e-300))
    best, best_c = p, cost(p)
    for alpha in (0.5, 1.0):
        c = cost(p + alpha * dp)
        if c < best_c:
            best, best_c = p + alpha * dp, c
    return best


@pytest.mark.parametrize('iterations', [1, 2])
@pytest.mark.parametrize('max_step', [1.0, 0.05])
def test_landmark_iterations_equal_numpy_steps(iterations, max_step):
    p0, pm, pinfo, Z, Y, A, Rinv = synthetic_landmark_tick(24, 6, seed=4)
    A[::4, ::3] = 0.0
    stage = LandmarkStage(iterations, max_step, chunk=8, workers=1, window=6)
    got = stage.solve(p0, pm, pinfo, Z, Y, A, Rinv)
    moved = 0
    for i in range(24):
        p = p0[i]
        for _ in range(iterations):
            p = landmark_step(p, pm[i], pinfo[i], Z, Y[i], A[i], Rinv, max_step)
        np.testing.assert_allclose(got[i], p, atol=1e-11)
        moved += not np.array_equal(p, p0[i])
    assert moved > 12                       # the step is taken, not only "stay"


def state_step(Z, z_prior, P_prior, U, frames, Q_in, R_vis):
    """One Gauss-Newton step of (P_k,z) on the stacked, whitened residual vector."""
    W = Z.shape[0]
    S0, Sin, Sv = sqrt_information(P_prior), sqrt_information(Q_in), sqrt_information(R_vis)
    rows, res = [], []
    J = np.zeros((3, 3 * W))
    J[:, :3] = S0
    rows.append(J)
    res.append(S0 @ (Z[0] - z_prior))
    for l in range(W - 1):
        J = np.zeros((3, 3 * W))
        J[:, 3 * l:3 * l + 3] = -Sin
        J[:, 3 * l + 3:3 * l + 6] = Sin
        rows.append(J)
        res.append(Sin @ (Z[l + 1] - Z[l] - U[l]))
    for t, (L, Y, _) in enumerate(frames):
        for lm, y in zip(L, Y):
            J = np.zeros((2, 3 * W))
            J[:, 3 * t:3 * t + 3] = -Sv @ dh_dz(Z[t], lm)
            rows.append(J)
            res.append(Sv @ (y - h(Z[t], lm)))
    Jm, r = np.vstack(rows), np.concatenate(res)
    return Z - np.linalg.solve(Jm.T @ Jm, Jm.T @ r).reshape(W, 3)


@pytest.mark.parametrize('iterations', [1, 2])
def test_state_iterations_equal_numpy_steps(iterations):
    rng = np.random.default_rng(5)
    W = 5
    Z = np.cumsum(np.vstack([[0.0, 0.0, 0.2], np.tile([0.05, 0.02, 0.03], (W - 1, 1))]), 0)
    truth = Z + rng.normal(0, 0.02, Z.shape)
    U = np.diff(truth, axis=0) + rng.normal(0, 3e-3, (W - 1, 3))
    frames = []
    for t in range(W):
        L = truth[t, :2] + rng.uniform(-2, 2, (4 + t, 2))
        Y = np.stack([h(truth[t], lm) for lm in L]) + rng.normal(0, 0.03, (L.shape[0], 2))
        frames.append((L, Y, np.zeros((L.shape[0], 2, 2))))
    Q_in, R_vis = np.diag([1e-5, 1e-5, 1e-5]), np.diag([1e-3, 1e-3])
    P_prior = np.diag([1e-4, 2e-4, 1e-4])
    z_prior = truth[0] + 0.01
    stage = StateStage(iterations, Q_in, R_vis, MODELS)
    got, _ = stage.solve(Z, z_prior, P_prior, U, frames)
    ref = Z
    for _ in range(iterations):
        ref = state_step(ref, z_prior, P_prior, U, frames, Q_in, R_vis)
    np.testing.assert_allclose(got, ref, atol=1e-10)
    assert np.abs(got - Z).max() > 1e-3                  # it really moved
