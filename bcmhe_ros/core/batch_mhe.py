"""The paper's batch MHE (section III, problem P_k,ba) with its joint EKF arrival cost.

The problem the block-coordinate method decomposes, solved whole: per visual tick k, over the
window states zeta_{k-N..k} and the landmarks p jointly,

    min  || [zeta_{k-N} - z_hat_{k-N}; p - l_hat_{k-N}] ||^2_{Pi_{k-N}^-1}
         + sum_{l=k-N}^{k-1} ||d_l||^2_{Q_in^-1} + sum_{l=k-N}^{k} ||y_l - A_l h(zeta_l, p)||^2_{R_vis^-1}
    s.t. zeta_{l+1} = zeta_l + u_l + d_l                       (inertial links, as the paper)

with Pi_{k-N} the FULL (3+2n) x (3+2n) covariance of the joint EKF of section III-B (state and
every landmark known at k-N, all correlations kept). Selected by ``method: batch`` (profile
``batch``); same inputs, same ``TickEstimate`` as the other methods (``core.estimator``).

What we chose where the paper is silent (each the same as ``core.algorithm`` unless said):

* solver: ``window_iterations`` Gauss-Newton iterations per tick on the dense normal equations
  of the window (Cholesky), each step scaled so no landmark moves more than
  ``max_landmark_step`` and halved until the cost decreases (at most 6 times, else no step).
  The bearing model and its Jacobians H_z, H_l come from CasADi's automatic differentiation
  (``Models.h_jac_batch``, compiled and batched over all window bearings); the inertial links
  and the arrival cost are linear in the variables and assembled directly. Warm start: the
  previous tick's window solution, z^+_k (wheel prediction) for the new state, l_hat for the
  landmarks.
* landmarks in the variables: those seen in the window. The others appear in the arrival cost
  only, so the problem is solved exactly on the marginal of the prior over (zeta_{k-N}, the
  window's landmarks) (the sub-block of Pi_{k-N}), and each other landmark known at k-N takes
  its conditional mean given that solution, l_hat_{k-N,u} + Pi_{u,a} Pi_{a,a}^-1 (x*_a -
  x_hat_a): the minimiser of the whole problem, at a cost linear in J.
* a landmark first seen after k-N has its initialisation (``core.landmark_init``) as prior,
  independent of the rest; in the EKF it enters Pi with that covariance and no correlation.
* initialisation phase k < N: the window is ticks 0..k (the problem over all data so far);
  tick 0 solves the landmarks over the known pose z_0.
* Pi_k: the joint EKF on the MHE's estimates, as section III-B: prediction from (z_hat_{k-1},
  Pi_{k-1}) through the m odometry sub-steps (``Models.wheel_links``: F = d f_dis / d z, the
  propagated G Q_odo G^T; landmark rows unchanged, cross-covariances F Pi_zl), then the
  correction with the bearings of the landmarks seen at k (T5), linearised at (z^+_k,
  l_hat_{k-1}), in the gain form Pi+ - K S K^T (symmetrised). It is computed at the end of
  tick k and used N ticks later.
* published covariances: the pose block and the 2x2 landmark blocks of Pi_k.

Cost per tick: the window solve grows with the landmarks seen in the window; the EKF
correction with (3+2n)^2 x (landmarks seen at k), n the map size: the price of the joint
covariance the block-coordinate method drops. This module never imports rclpy.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from .engine import Engine
from .estimate import TickEstimate
from .landmark_init import initialise_landmarks, ranges_of
from .landmark_map import LandmarkMap
from .models import Models
from .settings import EstimatorSettings
from .window import TickRecord, Window

MAX_HALVINGS = 6


def _sym(P):
    return 0.5 * (P + P.T)


@dataclass
class BatchRecord(TickRecord):
    """A window record with l_hat_k (n, 2), its blocks Pi_jj,k (n, 2, 2) and the full joint
    covariance Pi_k (3+2n, 3+2n) of that tick (the batch MHE's window is O(n^2) anyway)."""

    l_hat: Optional[np.ndarray] = None
    P_ll: Optional[np.ndarray] = None
    Pi: Optional[np.ndarray] = None


class BatchMhe(Engine):
    """The paper's batch MHE (P_k,ba) with the full joint EKF arrival cost."""

    def __init__(self, settings: Optional[EstimatorSettings] = None):
        self.settings = s = settings or EstimatorSettings(method="batch", horizon=10,
                                                          motion_links="inertial")
        self._ranges: dict = {}                   # this frame's ranges by id (if any)
        self.models = Models(s.robot, s.dt_odo, s.m, s.compile_functions)
        self.window = Window(s.horizon)
        self.map = LandmarkMap(s.compile_functions)
        self._Rinv = np.linalg.inv(s.R_vis)
        self._Qinv = np.linalg.inv(s.Q_in)
        self._Pi = np.zeros((3, 3))        # joint covariance of the last tick
        self._solution: dict = {}          # tick -> zeta* of the last window solve (warm start)
        self._last: Optional[TickEstimate] = None
        self.k = -1

    # -- public ---------------------------------------------------------------------------------
    def start(self, stamp_ns: int, ids, bearings, ranges=None) -> TickEstimate:
        """Tick 0: z_hat_0 = z_0 (known); y_0 initialises the first landmarks, which are then
        solved over the one-state window and corrected in the EKF."""
        self._check_start()
        s = self.settings
        t0 = time.perf_counter()
        ids, Y = self._checked_frame(ids, bearings, ranges)
        z0 = np.asarray(s.initial_pose, float)
        Pi = np.diag(np.asarray(s.initial_pose_variance, float))
        rows, new, Pi = self._admit(0, z0, ids, Y, Pi)
        l_before = self.map.means[rows].copy()
        timing = {"bookkeeping": time.perf_counter() - t0}
        t1 = time.perf_counter()
        self._solve_window(0, [], z0[None], rows, Y, None, fixed_first_pose=True)
        timing["solve"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        Pi = self._correct(Pi, z0, rows, l_before, Y)
        timing["arrival_cost"] = time.perf_counter() - t2
        return self._push(0, int(stamp_ns), z0, Pi, None, rows, ids, Y, new, timing, t0)

    def step(self, stamp_ns: int, wheel_speeds, inertial, ids, bearings,
             ranges=None) -> TickEstimate:
        """Visual tick k = previous + 1: wheel_speeds (m, 2) [right, left] rad/s at t_{k-1,i};
        inertial (3,) u_{k-1} (map frame); ids (M,), bearings (M, 2) y_k (body frame)."""
        s = self.settings
        W, u = self._checked_motion(wheel_speeds, inertial)
        t0 = time.perf_counter()
        prev = self.window[-1]
        z_plus, Pi_plus = self._predict(prev.z_hat, self._Pi, W)
        k = self.k + 1
        ids, Y = self._checked_frame(ids, bearings, ranges)
        rows, new, Pi_plus = self._admit(k, z_plus, ids, Y, Pi_plus)
        l_before = self.map.means[rows].copy()
        timing = {"bookkeeping": time.perf_counter() - t0}
        t1 = time.perf_counter()
        past = self.window.last(s.horizon)             # ticks k-N .. k-1 (fewer while k < N)
        Z0 = np.vstack([self._solution.get(r.k, r.z_hat) for r in past] + [z_plus])
        Z = self._solve_window(k, past, Z0, rows, Y, u)
        timing["solve"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        Pi = self._correct(Pi_plus, z_plus, rows, l_before, Y)
        timing["arrival_cost"] = time.perf_counter() - t2
        return self._push(k, int(stamp_ns), Z[-1], Pi, u, rows, ids, Y, new, timing, t0)

    def _latest_pose(self) -> np.ndarray:
        return self.window[-1].z_hat

    # -- the joint EKF (section III-B) ----------------------------------------------------------
    def _predict(self, z_hat, Pi, W):
        """z^+_k and Pi^+: the state block through f_dis, the cross blocks by F."""
        zm, F, Sigma = self.models.wheel_links(z_hat[None], W[None], self.settings.Q_odo)
        F = F[0]
        out = Pi.copy()
        out[:3, :3] = _sym(F @ Pi[:3, :3] @ F.T + Sigma[0])
        out[:3, 3:] = F @ Pi[:3, 3:]
        out[3:, :3] = out[:3, 3:].T
        return zm[0], out

    def _admit(self, k, z, ids, Y, Pi):
        """Map rows of the frame; new landmarks are initialised on their ray from z and join
        Pi with their initial covariance, uncorrelated."""
        s = self.settings
        rows, new = self.map.admit(ids, k)
        if new:
            lm, Pm = initialise_landmarks(s, z, Y[new], ranges_of(self._ranges, ids[new]))
            self.map.initialise(rows[new], lm, Pm)
            n_old = Pi.shape[0]
            D = 3 + 2 * len(self.map)
            grown = np.zeros((D, D))
            grown[:n_old, :n_old] = Pi
            for r, P in zip(rows[new], Pm):
                i = 3 + 2 * r
                grown[i:i + 2, i:i + 2] = P
            Pi = grown
        return rows, new, Pi

    def _correct(self, Pi, z, rows, L, Y):
        """Pi_k = Pi+ - K S K^T with the bearings of the landmarks seen at k (rows), linearised
        at (z, L)."""
        M = rows.size
        if M == 0:
            return Pi
        D = Pi.shape[0]
        _, Hz, Hl = self.models.h_jac_batch(z, L)
        lidx = (3 + 2 * rows[:, None] + np.arange(2)[None]).reshape(-1)         # (2M,)
        # P H^T (D, M, 2): columns of the pose and of each seen landmark
        PHt = np.einsum("di,mai->dma", Pi[:, :3], Hz) + \
            np.einsum("dmb,mab->dma", Pi[:, lidx].reshape(D, M, 2), Hl)
        S = np.einsum("mai,inc->manc", Hz, PHt[:3]) + \
            np.einsum("mab,mbnc->manc", Hl, PHt[lidx].reshape(M, 2, M, 2))
        S = S.reshape(2 * M, 2 * M)
        S += np.kron(np.eye(M), self.settings.R_vis)
        PHt = PHt.reshape(D, 2 * M)
        K = cho_solve(cho_factor(_sym(S)), PHt.T).T                              # (D, 2M)
        return _sym(Pi - K @ PHt.T)

    # -- the window problem (P_k,ba) -------------------------------------------------------------
    def _solve_window(self, k, past, Z, rows_k, Y_k, u_k, fixed_first_pose=False):
        """Gauss-Newton on P_k,ba from the warm start Z (W, 3); updates the map's means and
        returns zeta* (W, 3)."""
        s = self.settings
        lm = self.map
        frames = [(r.seen, r.bearings) for r in past] + [(rows_k, Y_k)]
        Wn = len(frames)
        S_rows = np.unique(np.concatenate([f[0] for f in frames])) if frames else \
            np.zeros(0, np.int64)
        nS = S_rows.size
        if nS == 0 and Wn == 1:
            return Z
        where = np.full(len(lm), -1, dtype=np.int64)
        where[S_rows] = np.arange(nS)
        ti = np.concatenate([np.full(f[0].size, w, dtype=np.int64) for w, f in enumerate(frames)])
        li = where[np.concatenate([f[0] for f in frames])]
        Yb = np.concatenate([f[1] for f in frames]).reshape(-1, 2)
        U = np.vstack([r.u_in for r in past[1:]] + [u_k]) if Wn > 1 else np.zeros((0, 3))

        # arrival cost: the marginal of Pi_{k-N} over (zeta_{k-N}, old window landmarks)
        if past:
            start = past[0]
            n_start = (start.Pi.shape[0] - 3) // 2
            z_prior, l_prior, Pi_start = start.z_hat, start.l_hat, start.Pi
        else:                       # tick 0: the known pose, landmarks at their initialisation
            n_start = 0
            z_prior, l_prior = Z[0].copy(), lm.means
            Pi_start = np.diag(np.asarray(s.initial_pose_variance, float))
        old = S_rows < n_start
        old_rows = S_rows[old]
        a_idx = np.concatenate([np.arange(3), (3 + 2 * old_rows[:, None]
                                               + np.arange(2)[None]).reshape(-1)])
        Lam_a = np.linalg.inv(_sym(Pi_start[np.ix_(a_idx, a_idx)]))
        Lam_a = _sym(Lam_a)
        xhat_a = np.concatenate([z_prior, l_prior[old_rows].reshape(-1)])
        young = np.flatnonzero(~old)
        young_mean = lm.initial_means[S_rows[young]]
        young_info = np.linalg.inv(lm.initial_covariances[S_rows[young]])

        nz = 3 * Wn
        nx = nz + 2 * nS
        # positions of x_a in x: zeta_0 and the old landmarks
        xa_pos = np.concatenate([np.arange(3), (nz + 2 * np.flatnonzero(old)[:, None]
                                                + np.arange(2)[None]).reshape(-1)])
        Rinv, Qinv = self._Rinv, self._Qinv
        zr = 3 * np.arange(Wn)[:, None, None] + np.arange(3)[None, :, None] + \
            np.zeros((1, 1, 3), np.int64)                     # (W, 3, 3) row indices
        lr = nz + 2 * np.arange(nS)[:, None, None] + np.arange(2)[None, :, None] + \
            np.zeros((1, 1, 2), np.int64)                     # (nS, 2, 2)

        def evaluate(Z, P):
            yhat, Hz, Hl = self.models.h_jac_batch(Z[ti], P[li]) if ti.size else \
                (np.zeros((0, 2)), np.zeros((0, 2, 3)), np.zeros((0, 2, 2)))
            e = yhat - Yb
            da = np.concatenate([Z[0], P[old].reshape(-1)]) - xhat_a
            dy = P[young] - young_mean
            dl = Z[1:] - Z[:-1] - U
            cost = float(np.einsum("ba,ac,bc->", e, Rinv, e) + da @ Lam_a @ da
                         + np.einsum("na,nac,nc->", dy, young_info, dy)
                         + np.einsum("na,ac,nc->", dl, Qinv, dl))
            return cost, (e, Hz, Hl, da, dy, dl)

        P = lm.means[S_rows].copy()
        cost, lin = evaluate(Z, P)
        for _ in range(s.window_iterations):
            e, Hz, Hl, da, dy, dl = lin
            H = np.zeros((nx, nx))
            g = np.zeros(nx)
            # bearings
            HzR = np.einsum("bai,ac->bic", Hz, Rinv)                 # Hz^T Rinv (B, 3, 2)
            HlR = np.einsum("bai,ac->bic", Hl, Rinv)                 # (B, 2, 2)
            zz = np.zeros((Wn, 3, 3))
            np.add.at(zz, ti, HzR @ Hz)
            ll = np.zeros((max(nS, 1), 2, 2))
            np.add.at(ll, li, HlR @ Hl)
            zl = HzR @ Hl                                            # (B, 3, 2)
            gz = np.zeros((Wn, 3))
            np.add.at(gz, ti, np.einsum("bic,bc->bi", HzR, e))
            gl = np.zeros((max(nS, 1), 2))
            np.add.at(gl, li, np.einsum("bic,bc->bi", HlR, e))
            # inertial links zeta_{l+1} - zeta_l - u_l (block tridiagonal, linear)
            if Wn > 1:
                zz[:-1] += Qinv
                zz[1:] += Qinv
                r = dl @ Qinv.T
                gz[:-1] -= r
                gz[1:] += r
                H[zr[:-1], zr[1:].transpose(0, 2, 1)] -= Qinv
                H[zr[1:], zr[:-1].transpose(0, 2, 1)] -= Qinv
            # young landmarks' priors
            if young.size:
                ll[young] += young_info
                gl[young] += np.einsum("nac,nc->na", young_info, dy)
            H[zr, zr.transpose(0, 2, 1)] += zz
            if nS:
                H[lr, lr.transpose(0, 2, 1)] += ll[:nS]
            if ti.size:
                ri = 3 * ti[:, None, None] + np.arange(3)[None, :, None]
                ci = nz + 2 * li[:, None, None] + np.arange(2)[None, None, :]
                ri, ci = np.broadcast_arrays(ri, ci)
                H[ri, ci] += zl
                H[ci, ri] += zl
            g[:nz] = gz.reshape(-1)
            g[nz:] = gl[:nS].reshape(-1)
            # arrival cost
            H[np.ix_(xa_pos, xa_pos)] += Lam_a
            g[xa_pos] += Lam_a @ da
            if fixed_first_pose:             # tick 0: z_0 is known, not a variable
                H[:3, :] = 0.0
                H[:, :3] = 0.0
                H[:3, :3] = np.eye(3)
                g[:3] = 0.0
            dx = -cho_solve(cho_factor(_sym(H)), g)
            dZ = dx[:nz].reshape(Wn, 3)
            dP = dx[nz:].reshape(nS, 2)
            big = float(np.max(np.linalg.norm(dP, axis=1))) if nS else 0.0
            scale = min(1.0, s.max_landmark_step / big) if big > 0 else 1.0
            for _h in range(MAX_HALVINGS + 1):
                Zt, Pt = Z + scale * dZ, P + scale * dP
                ct, lt = evaluate(Zt, Pt)
                if ct < cost:
                    Z, P, cost, lin = Zt, Pt, ct, lt
                    break
                scale *= 0.5
            else:
                break                        # no decrease: keep the iterate
        # the solution: window landmarks, then the others known at k-N by their conditional
        x_a = np.concatenate([Z[0], P[old].reshape(-1)])
        means = lm.means
        means[S_rows] = P
        if past and n_start > 0:
            others = np.setdiff1d(np.arange(n_start), old_rows, assume_unique=True)
            if others.size:
                o_idx = (3 + 2 * others[:, None] + np.arange(2)[None]).reshape(-1)
                shift = Pi_start[np.ix_(o_idx, a_idx)] @ (Lam_a @ (x_a - xhat_a))
                means[others] = l_prior[others] + shift.reshape(-1, 2)
        if past:
            self._solution = {past[0].k + i: Z[i].copy() for i in range(Wn)}
        return Z

    def _push(self, k, stamp_ns, z_hat, Pi, u, rows, ids, Y, new, timing, t0) -> TickEstimate:
        lm = self.map
        self._Pi = Pi
        n = len(lm)
        d = 3 + 2 * np.arange(n)[:, None, None]
        blocks = Pi[d + np.arange(2)[None, :, None], d + np.arange(2)[None, None, :]]
        lm.covariances[:] = blocks
        lm.touch(np.arange(n))                # the joint solve moves every landmark
        P_zz = Pi[:3, :3].copy()
        self.window.push(BatchRecord(k=k, stamp_ns=stamp_ns, z_hat=np.array(z_hat, float),
                                     P_zz=P_zz, u_in=u, seen=rows, bearings=Y, landmarks=None,
                                     l_hat=lm.means.copy(), P_ll=blocks.copy(), Pi=Pi.copy()))
        self.k = k
        self._last = TickEstimate(
            k=k, stamp_ns=stamp_ns, pose=np.array(z_hat, float), pose_covariance=P_zz,
            map=lm.published(), seen_ids=ids.copy(),
            new_ids=ids[new].copy() if new else np.zeros(0, dtype=np.int64), timing=timing)
        timing["total"] = time.perf_counter() - t0
        return self._last
