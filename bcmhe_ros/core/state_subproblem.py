"""The state subproblem (P_k,z) of section IV-B, for landmarks fixed at l_hat_k.

    min ||zeta_{k-N} - z_hat_{k-N}||^2_{Pi_zz,k-N^-1} + sum_l ||d_l||^2_{Q_in^-1}
        + sum_l sum_j a_l^j ||y_l^j - h(zeta_l, l_hat_k^j)||^2_{R_vis^-1},
    with d_l = zeta_{l+1} - zeta_l - u_l eliminated.

Solved by a fixed number of Gauss-Newton iterations. One CasADi function per window shape
(W states, at most M bearings per state, M rounded up to a bucket) returns the Gauss-Newton
system J^T J, J^T r and the cost, with J from CasADi's AD; numpy solves the 3W x 3W system.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .casadi_eval import BufferedFunction, compiled
from .models import bearing

BUCKET = 64
"""The number of window bearings is rounded up to a multiple of this, to reuse built maps."""


def build_bearing_block() -> ca.Function:
    """Gauss-Newton contribution of one bearing to (P_k,z), with Jacobian by CasADi AD.

    Inputs: z (3) the state it was taken at, l (2) the landmark (fixed at l_hat_k), y (2),
    a (1) association (0 for padding), S (2x2) with S^T S = the bearing's weight.
    Outputs: the 3x3 block J^T J, J^T r (3) and r^T r for r = S (y - h(z, l)).
    """
    z = ca.SX.sym("z", 3)
    l = ca.SX.sym("l", 2)
    y = ca.SX.sym("y", 2)
    a = ca.SX.sym("a", 1)
    S = ca.SX.sym("S", 2, 2)
    r = S @ (y - bearing(z, l))
    J = ca.jacobian(r, z)
    seen = a > 0.5
    zero3 = ca.SX.zeros(3, 3)
    return ca.Function("bearing_block", [z, l, y, a, S],
                       [ca.if_else(seen, J.T @ J, zero3), ca.if_else(seen, J.T @ r, ca.SX.zeros(3, 1)),
                        ca.if_else(seen, r.T @ r, 0)],
                       ["z", "l", "y", "a", "S"], ["JtJ", "Jtr", "cost"])


def sqrt_information(cov: np.ndarray) -> np.ndarray:
    """S with S^T S = cov^-1 (upper Cholesky factor of the inverse)."""
    info = np.linalg.inv(cov)
    info = 0.5 * (info + info.T)
    return np.linalg.cholesky(info).T


class StateStage:
    """Solves (P_k,z) with `iterations` Gauss-Newton steps.

    The bearing blocks come from one CasADi function mapped over all the window's bearings
    (built once per bucketed count); the prior and inertial terms are linear in zeta, so
    their part of the Gauss-Newton system is assembled in numpy. The normal matrix is block
    tridiagonal, 3W x 3W, solved densely (W is small).

    ``bearing_weight='paper'`` weighs every bearing by R_vis^-1 as (P_k,z) is written;
    ``'landmark_inflated'`` by (R_vis + H_l Pi_jj H_l^T)^-1, the covariance the paper's own
    state correction assigns to a bearing of an uncertain landmark (linearised at the warm start).
    """

    def __init__(self, iterations: int, Q_in: np.ndarray, R_vis: np.ndarray, models=None,
                 bearing_weight: str = "paper", compile_functions: bool = True):
        self.iterations = int(iterations)
        self.R_vis = np.asarray(R_vis, float)
        self.S_in = sqrt_information(Q_in)
        self.I_in = self.S_in.T @ self.S_in
        self.S_vis = sqrt_information(R_vis)
        self.models = models
        self.bearing_weight = bearing_weight
        self._block = compiled(build_bearing_block(), compile_functions)
        self._maps = {}
        self._inertial_H = {}

    def mapped(self, n: int) -> BufferedFunction:
        f = self._maps.get(n)
        if f is None:
            f = self._maps[n] = BufferedFunction(self._block.map(n, "serial"))
        return f

    def _weights(self, Zb, Lb, P_ll):
        """(n,2,2) square-root weights of the window's bearings."""
        n = Lb.shape[0]
        if self.bearing_weight != "landmark_inflated":
            return np.broadcast_to(self.S_vis, (n, 2, 2))
        _, _, Hl = self.models.h_jac_batch(Zb, Lb)
        info = np.linalg.inv(self.R_vis + Hl @ P_ll @ np.swapaxes(Hl, 1, 2))
        return np.swapaxes(np.linalg.cholesky(0.5 * (info + np.swapaxes(info, 1, 2))), 1, 2)

    def _inertial_hessian(self, W: int) -> np.ndarray:
        """The constant normal-matrix part of the inertial links d_l (cached per W)."""
        H = self._inertial_H.get(W)
        if H is None:
            H = np.zeros((3 * W, 3 * W))
            for l in range(W - 1):
                a, b = slice(3 * l, 3 * l + 3), slice(3 * l + 3, 3 * l + 6)
                H[a, a] += self.I_in
                H[b, b] += self.I_in
                H[a, b] -= self.I_in
                H[b, a] -= self.I_in
            self._inertial_H[W] = H
        return H

    def solve(self, Z0, z_prior, P_prior, U, frames):
        """Z0: (W, 3) warm start; U: (W-1, 3); frames: per state (Lm (n,2), Y (n,2), P_ll (n,2,2)).

        Returns zeta* as (W, 3) and the cost at the last linearisation point.
        """
        W = Z0.shape[0]
        U = np.asarray(U, float).reshape(-1, 3)
        counts = np.array([len(f[0]) for f in frames], dtype=np.int64)
        t_of = np.repeat(np.arange(W), counts)
        n = t_of.size
        cap = max(BUCKET, -(-n // BUCKET) * BUCKET)
        Lb = np.zeros((cap, 2))
        Yb = np.zeros((cap, 2))
        Ab = np.zeros((1, cap))
        if n:
            Lb[:n] = np.concatenate([f[0] for f in frames])
            Yb[:n] = np.concatenate([f[1] for f in frames])
        Ab[0, :n] = 1.0
        Sb = np.zeros((cap, 2, 2))
        Sb[n:] = np.eye(2)
        if n:
            Sb[:n] = self._weights(Z0[t_of], Lb[:n], np.concatenate([f[2] for f in frames]))
        S_cols = Sb.transpose(1, 0, 2).reshape(2, -1)
        # seg sums the per-bearing Gauss-Newton blocks of each window state (padding: none).
        seg = np.zeros((W, cap))
        seg[t_of, np.arange(n)] = 1.0
        t_pad = np.concatenate([t_of, np.zeros(cap - n, dtype=np.int64)])
        f = self.mapped(cap)
        I_prior = np.linalg.inv(P_prior)
        I_prior = 0.5 * (I_prior + I_prior.T)
        H0 = self._inertial_hessian(W).copy()
        H0[:3, :3] += I_prior
        diag = np.arange(W)
        Z = np.array(Z0, dtype=float)
        cost = np.nan
        for _ in range(self.iterations):
            JtJ, Jtr, c = f(Z[t_pad].T, Lb.T, Yb.T, Ab, S_cols)
            blocks = seg @ JtJ.reshape(3, cap, 3).transpose(1, 0, 2).reshape(cap, 9)
            g = seg @ Jtr.T
            H = H0.copy()
            H.reshape(W, 3, W, 3)[diag, :, diag, :] += blocks.reshape(W, 3, 3)
            # prior and inertial residuals: gradient J^T r in the same sign convention
            e0 = Z[0] - z_prior
            g[0] += I_prior @ e0
            d = Z[1:] - Z[:-1] - U
            gd = d @ self.I_in.T
            g[1:] += gd
            g[:-1] -= gd
            cost = float(np.sum(c)) + float(e0 @ I_prior @ e0) + float(np.sum(gd * d))
            Z = Z + np.linalg.solve(H, -g.reshape(-1)).reshape(W, 3)
        return Z, cost
