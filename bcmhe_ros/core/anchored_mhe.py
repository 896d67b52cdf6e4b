"""The anchored block-coordinate MHE: the default estimator of bcmhe_ros.

The paper's moving-horizon problem over the window of the last N+1 visual ticks, with three
changes that each fix a failure we measured (README, "The method"; ``docs/design.md`` A1-A4):

1. **Arrival cost in conditional form** (``core.conditional_prior``): the window-start pose
   marginal and, per landmark, its distribution conditional on a window pose, instead of the
   block-diagonal EKF whose pose/landmark independence double-counts every bearing.
2. **The state subproblem (P_k,z) with each landmark subproblem (P_k,l,j) eliminated**: every
   landmark's Gauss-Newton block is computed independently (in parallel, compiled:
   ``core.window_landmarks``) and folded into the state subproblem through its 2x2 Schur
   complement, so one sweep solves both blocks jointly (block-coordinate descent converges
   slowly when poses and bearing-only landmarks are this strongly coupled); the landmarks
   then follow by back-substitution, again one independent 2x2 solve each.
3. **Motion links** from the inertial increments (``eq:inertial_meas_1``, as the paper), the
   wheel odometry (z_{l+1} = f_dis(z_l, omega) + d with the G Q_odo G^T the paper's EKF
   prediction propagates, ``eq:odo_meas``), or both (``motion_links``).

Per tick k, from the window k0 = max(0, k-N) .. k:

* new landmarks are initialised on their first ray (``core.landmark_init``) and anchored to
  the pose they were first seen from;
* Gauss-Newton (``window_iterations``, each step halved until the cost decreases, stopped
  early once a step's predicted decrease is below ``window_tolerance``) over the
  window states and every landmark with a bearing in ticks k0+1..k (y_k0 is already in the
  arrival cost; at k0 = 0 the pose is known and y_0 is in the window);
* from the window's covariance: Pi_k (the newest pose's marginal), each window landmark's
  marginal Pi_jj (the map) and its conditional given zeta_k, stored with tick k for the
  arrival cost N ticks later.

Every landmark with a bearing in the window is re-estimated (the window problem is joint).
The estimator sees measurements only. This module never imports rclpy.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.linalg

from .batched import inv2, left2, outer2, right, sqrtm_psd2, sym_positive_part2
from .conditional_prior import Attachments, cross_covariance
from .engine import Engine
from .estimate import TickEstimate
from .landmark_init import initialise_landmarks, ranges_of
from .landmark_map import LandmarkMap
from .models import Models
from .settings import EstimatorSettings
from .window_landmarks import LandmarkBlocks

COV_FLOOR = 1e-12
"""Added to the wheel-link covariance (x I3): G Q_odo G^T is singular when the robot stands
still (no lateral variance without motion), which would give the link infinite information."""
CROSS_SHRINK = 0.95
"""The random-walk cross-covariance of a re-entered landmark's drift and the window-start pose
is shrunk by this factor: at full correlation their joint covariance is singular."""
MAX_DRIFTS = 4
"""At most this many drift states per window (``reentry_drift_gap``): each is one more 3-dof
slot of the window problem."""
STEP_HALVINGS = 3
"""A Gauss-Newton step that raises the window cost is halved up to this many times."""


def _sandwich_sum(A, C, B):
    """sum_l A_l^T C_l B_l for (L, 2, n) A, (L, 2, 2) C, (L, 2, m) B: one GEMM over the stacked
    rows (a three-operand einsum loops in C over every index: 0.65 ms against 0.10 ms at
    L = 1000)."""
    return A.reshape(-1, A.shape[2]).T @ (C @ B).reshape(-1, B.shape[2])


def _sym(P):
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _blocks(H, offset: int = 0):
    """Writable view (n - offset, 3, 3) of the 3x3 blocks (l, l + offset) of H (3n x 3n, C
    order): the block (tri)diagonal, without fancy indexing."""
    n3 = H.shape[0]
    e = H.itemsize
    return np.lib.stride_tricks.as_strided(
        H[:, 3 * offset:] if offset >= 0 else H[-3 * offset:, :],
        shape=(n3 // 3 - abs(offset), 3, 3), strides=(3 * (n3 + 1) * e, n3 * e, e),
        writeable=True)


def drift_groups(ticks: np.ndarray, gap: int) -> np.ndarray:
    """Group index (0 = oldest) of each re-entering landmark from its old anchor's tick: the
    sorted distinct ticks are split where consecutive ones lie more than ``gap`` apart, at the
    MAX_DRIFTS - 1 largest such gaps at most (ties: the older gap first); gap 0 = one group."""
    if gap <= 0 or ticks.size == 0:
        return np.zeros(ticks.size, dtype=np.int64)
    u = np.unique(ticks)
    d = np.diff(u)
    cut = np.flatnonzero(d > gap)
    if cut.size > MAX_DRIFTS - 1:
        order = np.argsort(-d[cut], kind="stable")[:MAX_DRIFTS - 1]
        cut = np.sort(cut[order])
    edges = u[cut + 1]                                  # the first tick of each later group
    return np.searchsorted(edges, ticks, side="right").astype(np.int64)


def chain_covariance(P: list) -> np.ndarray:
    """Joint covariance of poses ordered in time (oldest first) whose errors form a Gauss-Markov
    chain: each consecutive pair has the random-walk cross-covariance CROSS_SHRINK x
    ``cross_covariance``, farther pairs follow through the chain (A_i = C_i P_i^-1), so the
    joint is positive definite whenever each pair's is. With two poses it is the pair's."""
    n = len(P)
    J = np.zeros((3 * n, 3 * n))
    for i, Pi in enumerate(P):
        J[3 * i:3 * i + 3, 3 * i:3 * i + 3] = Pi
    for i in range(n - 1):
        Ci = (CROSS_SHRINK * cross_covariance(P[i], P[i + 1])).T      # Cov(n_i+1, n_i)
        Ai = Ci @ np.linalg.inv(P[i])
        for j in range(i + 1):                                        # Cov(n_i+1, n_j)
            blk = Ci if j == i else Ai @ J[3 * i:3 * i + 3, 3 * j:3 * j + 3]
            J[3 * i + 3:3 * i + 6, 3 * j:3 * j + 3] = blk
            J[3 * j:3 * j + 3, 3 * i + 3:3 * i + 6] = blk.T
    return _sym(J)


def rigid_drift(G, anchors):
    """Re-expresses the conditionals of re-entering landmarks, l = l0 + G (zeta_a - z_hat_a),
    on a drift eta that moves the old map rigidly about the centroid c of their anchors:
    zeta_a - z_hat_a = T_a eta with T_a = [[I, J (x_a - c)], [0, 1]] (J the 90-degree
    rotation), so the loadings become G T_a. In the anchor frame (``prior_residual``) the frame
    point moves to c: R(-eta_theta) (l - c - eta_xy) - (l0 - c) equals the anchor's own form
    under that rigid motion, exactly. Returns (G T, frames) for (n, 2, 3) G, (n, 3) anchors."""
    c = anchors[:, :2].mean(axis=0)
    T = np.broadcast_to(np.eye(3), (len(G), 3, 3)).copy()
    T[:, 0, 2] = -(anchors[:, 1] - c[1])
    T[:, 1, 2] = anchors[:, 0] - c[0]
    frames = anchors.copy()
    frames[:, :2] = c
    return G @ T, frames


def _sqrt_info(cov):
    """Upper factors S with S^T S = cov^-1 (stacks)."""
    info = _sym(np.linalg.inv(cov))
    return np.swapaxes(np.linalg.cholesky(info), -1, -2)


@dataclass
class WindowRecord:
    """What tick k leaves for the windows after it."""

    k: int
    stamp_ns: int
    z: np.ndarray                    # z_hat_k, the filtered estimate (the arrival-cost mean)
    P: Optional[np.ndarray]          # Pi_k, its marginal covariance
    u: Optional[np.ndarray]          # u_{k-1} (None at k = 0 or without inertial data)
    W: Optional[np.ndarray]          # (m, 2) wheel speeds of [t_{k-1}, t_k) (None at k = 0)
    rows: np.ndarray                 # map rows of the landmarks seen at k
    Y: np.ndarray                    # (M, 2) their bearings
    att_rows: np.ndarray = None      # landmarks conditional on zeta_k: rows (sorted),
    att_l: np.ndarray = None         # means (n, 2), G (n, 2, 3), C (n, 2, 2)
    att_G: np.ndarray = None
    att_C: np.ndarray = None         # conditional covariance given zeta_k AND f_k
    att_B: np.ndarray = None         # (n, 2, 3) loadings on f_k, the common factor of tick k


class AnchoredMhe(Engine):
    """The anchored MHE; same API as the paper's ``core.algorithm.Algorithm1``."""

    def __init__(self, settings: Optional[EstimatorSettings] = None):
        self.settings = s = settings or EstimatorSettings()
        self._ranges: dict = {}                   # this frame's ranges by id (if any)
        self.models = Models(s.robot, s.dt_odo, s.m, s.compile_functions)
        self.N = s.horizon
        self.anchor_frame = s.arrival_frame == "anchor"
        # the window's N + 1 states, the common factor f and the drift slots
        drifts = MAX_DRIFTS if s.reentry_drift_gap > 0 else 1
        self.blocks = LandmarkBlocks(self.N + 2 + drifts, s.workers, s.compile_functions,
                                     self.anchor_frame)
        self._landmark_time = 0.0                # per tick: seconds in the per-landmark work
        self.priors_gated = 0                     # conditionals down-weighted (prior_gate)
        self.SV = _sqrt_info(s.R_vis)
        self.Q_in_inv = np.linalg.inv(s.Q_in)
        self.links = s.motion_links
        self.window: deque = deque(maxlen=self.N + 1)
        self.map = LandmarkMap(s.compile_functions)
        self.attachments = Attachments()
        self._birth_pose = np.zeros((0, 3))       # per row: the pose it was initialised from
        self._birth_G = np.zeros((0, 2, 3))       # and d l / d zeta of that initialisation
        self._birth_info = np.zeros((0, 2, 2))    # and the information of its initialisation
        self._warm: dict = {}                     # tick -> latest smoothed state (warm start)
        self._last: Optional[TickEstimate] = None
        self.k = -1

    # -- public -------------------------------------------------------------------------------
    def start(self, stamp_ns: int, ids, bearings, ranges=None) -> TickEstimate:
        """Tick 0: the known pose z_0; y_0 initialises the first landmarks."""
        self._check_start()
        s = self.settings
        t0 = time.perf_counter()
        ids, Y = self._checked_frame(ids, bearings, ranges)
        z0 = np.asarray(s.initial_pose, float)
        return self._tick(0, int(stamp_ns), z0, np.diag(s.initial_pose_variance), None, None,
                          ids, Y, t0)

    def step(self, stamp_ns: int, wheel_speeds, inertial, ids, bearings,
             ranges=None) -> TickEstimate:
        """Visual tick k = previous + 1 (arguments as ``Algorithm1.step``); ``inertial`` may be
        None when ``motion_links`` does not use it."""
        s = self.settings
        W, u = self._checked_motion(wheel_speeds, inertial, inertial_optional=True)
        if u is None and "inertial" in self.links and "wheels" not in self.links:
            raise ValueError("motion_links 'inertial' needs the inertial increment")
        t0 = time.perf_counter()
        self.blocks.wake()                # threads spinning by the first parallel block
        ids, Y = self._checked_frame(ids, bearings, ranges)
        prev = self.window[-1].z
        z_plus = prev + u if (u is not None and "wheels" not in self.links) \
            else self.models.f_dis_np(prev, W)
        gated = np.zeros(0, dtype=np.int64)
        if s.bearing_gate > 0 and ids.size:
            keep = self._gate(z_plus, W, ids, Y)
            gated, ids, Y = ids[~keep], ids[keep], Y[keep]
        return self._tick(self.k + 1, int(stamp_ns), z_plus, None, u, W, ids, Y, t0, gated)

    def _gate(self, z_plus, W, ids, Y) -> np.ndarray:
        """Which bearings of y_k pass the Mahalanobis gate (new landmarks always do): the
        innovation y - h(z^+_k, l_j) against H_z P^+ H_z^T + H_l Pi_jj H_l^T + R_vis, with
        P^+ = Pi_{k-1} plus the motion link's covariance (the wheel link's G Q_odo G^T when
        it is used, else Q_in: the looser of what the prediction z^+ rests on)."""
        s = self.settings
        rows = self.map.lookup(ids)
        known = rows >= 0
        keep = np.ones(ids.size, dtype=bool)
        if not known.any():
            return keep
        prev = self.window[-1]
        if "wheels" in self.links:
            _, _, Sig = self.models.wheel_links(prev.z[None], W[None], s.Q_odo)
            P_plus = prev.P + Sig[0]
        else:
            P_plus = prev.P + s.Q_in
        r = rows[known]
        h, Hz, Hl = self.models.h_jac_batch(z_plus, self.map.means[r])
        S = Hz @ P_plus @ np.swapaxes(Hz, 1, 2) + Hl @ self.map.covariances[r] @ \
            np.swapaxes(Hl, 1, 2) + s.R_vis
        e = Y[known] - h
        d2 = np.einsum("li,li->l", e, np.linalg.solve(S, e[:, :, None])[:, :, 0])
        keep[np.flatnonzero(known)[d2 > s.bearing_gate]] = False
        return keep

    def _latest_pose(self) -> np.ndarray:
        return self.window[-1].z

    def close(self):
        self.blocks.close()

    # -- one tick -----------------------------------------------------------------------------
    def _tick(self, k, stamp_ns, z_plus, P0, u, W, ids, Y, t0, gated=None):
        timing = {}
        self._landmark_time = 0.0
        rows, new = self._admit_new_landmarks(k, z_plus, ids, Y)
        rec = WindowRecord(k, stamp_ns, z_plus.copy(), P0, u, W, rows, Y)
        self.window.append(rec)
        win = list(self.window)
        problem = self._window_problem(win)
        timing["bookkeeping"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        Zx, Lx, lin = self._gauss_newton(win, problem)
        timing["solve"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        self._conditionals(win, problem, Zx, Lx, lin)
        for t, r in enumerate(win):
            self._warm[r.k] = Zx[t]             # (a drift slot, if any, is Zx[len(win)])
        self._warm.pop(win[0].k - 1, None)
        timing["covariance"] = time.perf_counter() - t2
        # of solve + covariance: the per-landmark work spread over the workers
        timing["landmark_blocks"] = self._landmark_time
        self.k = k
        self._last = TickEstimate(
            k=k, stamp_ns=stamp_ns, pose=rec.z.copy(), pose_covariance=rec.P.copy(),
            map=self.map.published(), seen_ids=ids.copy(),
            new_ids=ids[new].copy() if new else np.zeros(0, dtype=np.int64), timing=timing,
            gated_ids=gated if gated is not None else np.zeros(0, dtype=np.int64))
        timing["total"] = time.perf_counter() - t0
        return self._last

    def _admit_new_landmarks(self, k, z_plus, ids, Y):
        """Rows of the frame; a landmark seen for the first time is initialised on its ray
        from z^+_k and anchored to that pose (its prior until it leaves the window start)."""
        s = self.settings
        rows, new = self.map.admit(ids, k)
        n = len(self.map)
        self.attachments.grow(n)
        if n > self._birth_pose.shape[0]:
            cap = max(16, 2 * self._birth_pose.shape[0], n)
            bp, bg = np.zeros((cap, 3)), np.zeros((cap, 2, 3))
            bi = np.zeros((cap, 2, 2))
            bp[:self._birth_pose.shape[0]] = self._birth_pose
            bg[:self._birth_G.shape[0]] = self._birth_G
            bi[:self._birth_info.shape[0]] = self._birth_info
            self._birth_pose, self._birth_G, self._birth_info = bp, bg, bi
        if new:
            lm, Pm = initialise_landmarks(s, z_plus, Y[new], ranges_of(self._ranges, ids[new]))
            r = rows[new]
            self.map.initialise(r, lm, Pm)
            d = lm - z_plus[:2]
            self._birth_pose[r] = z_plus
            self._birth_info[r] = np.linalg.inv(Pm)
            self._birth_G[r] = 0.0
            self._birth_G[r, 0, 0] = self._birth_G[r, 1, 1] = 1.0
            self._birth_G[r, 0, 2], self._birth_G[r, 1, 2] = -d[:, 1], d[:, 0]
        return rows, new

    def _window_problem(self, win):
        """The window's landmarks, their bearings and their arrival-cost priors."""
        s = self.settings
        w, k0 = len(win), win[0].k
        first = 0 if k0 == 0 else 1                      # y_k0 is in the arrival cost
        t_of = np.concatenate([np.full(r.rows.size, t, dtype=np.int64)
                               for t, r in enumerate(win) if t >= first] or [np.zeros(0, int)])
        obs_rows = np.concatenate([r.rows for r in win[first:]] or [np.zeros(0, np.int64)])
        obs_Y = np.concatenate([r.Y for r in win[first:]] or [np.zeros((0, 2))])
        rows = self.map.union([r.rows for r in win[first:]])    # = np.unique(obs_rows)
        L = rows.size
        col = self.map.places(rows, obs_rows)                   # = np.searchsorted
        Yw, Aw = np.zeros((L, w, 2)), np.zeros((L, w))
        Yw[col, t_of], Aw[col, t_of] = obs_Y, 1.0
        # priors: anchor slot a, l0, G, C, z_a; loadings B on the common factor f
        a = np.zeros(L, dtype=np.int64)
        l0 = np.zeros((L, 2))
        G = np.zeros((L, 2, 3))
        C = np.zeros((L, 2, 2))
        za = np.zeros((L, 3))
        p0 = np.zeros((L, 3))                              # the prior's frame (= za but drift)
        B = np.zeros((L, 2, 3))
        attached = np.zeros(L, dtype=bool)
        start = win[0]
        if start.att_rows is not None and start.att_rows.size and L:
            pos = np.searchsorted(start.att_rows, rows)
            pos = np.minimum(pos, start.att_rows.size - 1)
            hit = start.att_rows[pos] == rows
            l0[hit], G[hit], C[hit] = start.att_l[pos[hit]], start.att_G[pos[hit]], \
                start.att_C[pos[hit]]
            B[hit] = start.att_B[pos[hit]]
            za[hit] = start.z
            attached = hit
        factor = bool(attached.any())
        slot_f = w if factor else None
        slot_d = w + factor                                # the first drift's column, if any
        born = self.map.born[rows]
        young = ~attached & (born > k0)                    # anchored to the pose first seen from
        a[young] = born[young] - k0
        l0[young] = self.map.initial_means[rows[young]]
        C[young] = self.map.initial_covariances[rows[young]]
        G[young] = self._birth_G[rows[young]]
        za[young] = self._birth_pose[rows[young]]
        old = ~attached & ~young
        drift = None
        if old.any():
            prior = self.attachments.before(rows[old], k0)
            none = prior["tick"] < 0                       # never conditioned before k0
            idx = np.flatnonzero(old)
            if (~none).any():
                # l = l_a + G_a (zeta_a - z_hat_a) + e; delta = zeta_a - z_hat_a is shared
                keep = idx[~none]
                l0[keep], G[keep], za[keep], a[keep] = prior["l"][~none], prior["G"][~none], \
                    0.0, slot_d
                p0[keep] = prior["z"][~none]                # the old anchor's estimate
                grp = drift_groups(prior["tick"][~none], s.reentry_drift_gap)
                n_d = int(grp.max()) + 1
                slots = slot_d + np.arange(n_d)
                a[keep] = slots[grp]
                if s.reentry_drift == "rigid":
                    for g in range(n_d):
                        sel = keep[grp == g]
                        G[sel], p0[sel] = rigid_drift(G[sel], p0[sel])
                C[keep] = s.reentry_inflation * prior["C"][~none]
                P_g = [_sym(prior["P"][~none][grp == g].mean(axis=0)) for g in range(n_d)]
                # (drifts oldest first, then the window start): one chain of errors
                J = chain_covariance(P_g + [start.P])
                order = np.r_[3 * n_d:3 * n_d + 3, 0:3 * n_d]
                drift = dict(slots=slots, J=J[np.ix_(order, order)])
            if none.any():
                r = rows[old][none]
                ii = idx[none]
                walk = (k0 - self.map.born[r])[:, None, None] * s.Q_in
                Gb = self._birth_G[r]
                l0[ii], G[ii], za[ii] = self.map.initial_means[r], Gb, start.z
                C[ii] = self.map.initial_covariances[r] + Gb @ walk @ np.swapaxes(Gb, 1, 2)
        n_drift = 0 if drift is None else drift["slots"].size
        reentered = a >= slot_d if drift is not None else np.zeros(L, dtype=bool)
        p0[~reentered] = za[~reentered]
        wd = w + factor + n_drift
        Yw = np.concatenate([Yw, np.zeros((L, wd - w, 2))], axis=1)
        Aw = np.concatenate([Aw, np.zeros((L, wd - w))], axis=1)
        E, Fw = np.zeros((L, wd)), np.zeros((L, wd))
        E[np.arange(L), a] = 1.0
        Fw[:, slot_f if factor else 0] = 1.0               # B = 0 where there is no factor
        SC = _sqrt_info(_sym(C))
        # the prior of an attached landmark ties zeta_0 and f together: their Hessian block
        # sum_j G_j^T C_j^-1 B_j is added outside the landmark blocks
        Ci = np.swapaxes(SC, 1, 2) @ SC
        cross = [(0, slot_f, _sandwich_sum(G[attached], Ci[attached], B[attached]))] if factor else []
        return dict(rows=rows, Y=Yw, A=Aw, E=E, l0=l0, G=G, SC=SC, za=za, p0=p0, cross=cross,
                    attached=attached, Ci=Ci,
                    drift=drift, F=Fw, B=B, factors=[slot_f] if factor else [])

    # -- the window problem -------------------------------------------------------------------
    def _motion_terms(self, win, problem) -> dict:
        """What the motion part of the window cost keeps over a tick's iterations: the prior's
        information and mean, the inertial links (linear: their Hessian is fixed) and the wheel
        speeds of the wheel links."""
        w = len(win)
        drift, factors = problem["drift"], problem["factors"]
        nz = w + len(factors) + (0 if drift is None else drift["slots"].size)
        H = np.zeros((3 * nz, 3 * nz))
        start = win[0]
        if drift is None:
            I0 = _sym(np.linalg.inv(start.P))
            sl, m0 = np.arange(3), start.z
        else:
            I0 = _sym(np.linalg.inv(drift["J"]))         # (zeta_0, drifts): joint prior
            sl = np.concatenate([np.arange(3)] + [np.arange(3 * e, 3 * e + 3)
                                                  for e in drift["slots"]])
            m0 = np.concatenate([start.z, np.zeros(3 * drift["slots"].size)])
        H[np.ix_(sl, sl)] += I0
        for i in factors:                                  # f ~ N(0, I), independent
            H[3 * i:3 * i + 3, 3 * i:3 * i + 3] += np.eye(3)
        terms = dict(H=H, I0=I0, sl=sl, m0=m0, factors=factors, U=None, Ws=None)
        if w > 1 and "inertial" in self.links:
            U = np.array([r.u if r.u is not None else np.full(3, np.nan) for r in win[1:]])
            have = np.all(np.isfinite(U), axis=1)
            info = np.where(have[:, None, None], self.Q_in_inv, 0.0)
            diag, upper, lower = _blocks(H), _blocks(H, 1), _blocks(H, -1)
            diag[1:w] += info                              # d_l = zeta_{l+1} - zeta_l - u_l
            diag[:w - 1] += info
            upper[:w - 1] -= info
            lower[:w - 1] -= info
            terms.update(U=np.where(have[:, None], U, 0.0), info_in=info)
        if w > 1 and "wheels" in self.links:
            terms["Ws"] = np.stack([r.W for r in win[1:]])
        return terms

    def _motion(self, terms, Z):
        """Pose prior at the window start (jointly with the drifts eta of re-entered
        landmarks, if any) and the motion links: H, g, cost over Z = (window states, eta)."""
        s = self.settings
        nz = Z.shape[0]
        H, g = terms["H"].copy(), np.zeros(3 * nz)
        z = Z.reshape(-1)
        sl, I0 = terms["sl"], terms["I0"]
        e0 = z[sl] - terms["m0"]
        Ie0 = I0 @ e0
        g[sl] += Ie0
        cost = float(e0 @ Ie0)
        for i in terms["factors"]:
            f = Z[i]
            g[3 * i:3 * i + 3] += f
            cost += float(f @ f)
        U, Ws = terms["U"], terms["Ws"]
        w = U.shape[0] + 1 if U is not None else (Ws.shape[0] + 1 if Ws is not None else 1)
        if U is not None:
            d = Z[1:w] - Z[:w - 1] - U
            Id = np.einsum("lij,lj->li", terms["info_in"], d)
            cost += float(np.einsum("li,li->", d, Id))
            g[3:3 * w] += Id.reshape(-1)
            g[:3 * w - 3] -= Id.reshape(-1)
        if Ws is not None:
            zm, F, Sig = self.models.wheel_links(Z[:w - 1], Ws, s.Q_odo)
            info = _sym(np.linalg.inv(Sig + COV_FLOOR * np.eye(3)))
            d = Z[1:w] - zm
            # residual d_l = zeta_{l+1} - f(zeta_l): d/d zeta_{l+1} = I, d/d zeta_l = -F
            Id = np.einsum("lij,lj->li", info, d)
            cost += float(np.einsum("li,li->", d, Id))
            FtI = np.swapaxes(F, 1, 2) @ info
            diag, upper, lower = _blocks(H), _blocks(H, 1), _blocks(H, -1)
            diag[1:w] += info
            diag[:w - 1] += FtI @ F
            upper[:w - 1] -= FtI
            lower[:w - 1] -= np.swapaxes(FtI, 1, 2)
            g[3:3 * w] += Id.reshape(-1)
            g[:3 * w - 3] -= np.einsum("lij,lj->li", FtI, d).reshape(-1)
        return H, g, cost

    def _linearise(self, win, problem, Z, L):
        p = problem
        t0 = time.perf_counter()
        if "packed" not in p:        # the tick's fixed inputs, laid out once for its iterations
            p["packed"] = self.blocks.pack(p["Y"], p["A"], p["E"], p["l0"], p["G"], p["SC"],
                                           p["za"], self.SV, p["F"], p["B"], p["p0"])
        Hll, gl, Hzl, Hzz, gz, lcost, M, SH, Sg = p["packed"].evaluate(L, Z, reduced=True)
        self._landmark_time += time.perf_counter() - t0
        if "motion" not in p:
            p["motion"] = self._motion_terms(win, p)
        H, g, mcost = self._motion(p["motion"], Z)
        w = Z.shape[0]
        _blocks(H)[:w] += Hzz
        for i, j, Hij in self._cross(p, Z, L):     # attached priors couple zeta_0 and f
            H[3 * i:3 * i + 3, 3 * j:3 * j + 3] += Hij
            H[3 * j:3 * j + 3, 3 * i:3 * i + 3] += Hij.T
        return dict(Hll=Hll, gl=gl, Hzl=Hzl, H=H, g=g + gz, cost=lcost + mcost, M=M,
                    schur_H=SH, schur_g=Sg)

    def _gauss_newton(self, win, problem):
        """Gauss-Newton over (window states, window landmarks), landmarks eliminated by their
        Schur complements; returns the solution and the linearisation at it."""
        s = self.settings
        drift = problem["drift"]
        extra = len(problem["factors"]) + (0 if drift is None else drift["slots"].size)
        Z = np.stack([self._warm.get(r.k, r.z) for r in win[:-1]] + [win[-1].z]
                     + [np.zeros(3)] * extra)               # the drifts' prior mean is 0
        L = self.map.means[problem["rows"]].copy()
        if s.prior_gate > 0 and L.shape[0]:
            self._robust_priors(problem, Z, L, s.prior_gate)
        lin = self._linearise(win, problem, Z, L)
        for _ in range(s.window_iterations):
            dz, dl = self._step(lin)
            if lin["decrease"] < s.window_tolerance:        # converged: keep lin as it is
                break
            norms = np.linalg.norm(dl, axis=1)
            big = norms > s.max_landmark_step
            steps = [(dz, dl)]
            if big.any():
                # each landmark's move capped (the others keep their full step); that changes
                # the step's direction, so if no halving of it lowers the cost, the whole
                # Gauss-Newton step scaled down until no landmark moves more than the cap (a
                # descent direction) is tried too
                clipped = dl.copy()
                clipped[big] *= (s.max_landmark_step / norms[big])[:, None]
                scale = s.max_landmark_step / float(norms.max())
                steps = [(dz, clipped), (scale * dz, scale * dl)]
            accepted = False
            for sz, sl in steps:
                alpha = 1.0
                for _ in range(STEP_HALVINGS + 1):
                    Zc, Lc = Z + alpha * sz, L + alpha * sl
                    cand = self._linearise(win, problem, Zc, Lc)
                    if cand["cost"] <= lin["cost"]:
                        Z, L, lin, accepted = Zc, Lc, cand, True
                        break
                    alpha *= 0.5
                if accepted:
                    break
            if not accepted:
                break
        return Z, L, lin

    def _robust_priors(self, p, Z, L, gate):
        """The robust arrival cost (``prior_gate``): a landmark whose conditional disagrees
        with the warm start (the last solution) by a chi-square c above ``gate`` has its
        conditional's information scaled by gate / c, a Huber-like weight computed once per
        tick, so the tick stays deterministic. The initialisation prior's information is
        kept (``_information_floor``, A6). The statistic uses the conditional's linear form
        in either frame."""
        a, f = p["E"].argmax(1), p["F"].argmax(1)
        r = L - p["l0"] - np.einsum("lij,lj->li", p["G"], Z[a] - p["za"]) \
            - np.einsum("lij,lj->li", p["B"], Z[f])
        chi2 = np.sum(np.einsum("lij,lj->li", p["SC"], r) ** 2, axis=1)
        heavy = chi2 > gate
        if not heavy.any():
            return
        w = gate / chi2[heavy]
        Cw = _information_floor(_sym(np.linalg.inv(p["Ci"][heavy] * w[:, None, None])),
                                self._birth_info[p["rows"][heavy]])
        p["SC"] = p["SC"].copy()
        p["SC"][heavy] = _sqrt_info(Cw)
        p["Ci"] = np.swapaxes(p["SC"], 1, 2) @ p["SC"]
        if p["cross"]:
            att = p["attached"]
            i, j, _ = p["cross"][0]
            p["cross"] = [(i, j, _sandwich_sum(p["G"][att], p["Ci"][att], p["B"][att]))]
        self.priors_gated += int(heavy.sum())

    def _cross(self, p, Z, L):
        """The Hessian block of zeta_0 and f from the attached landmarks' priors: sum_j
        J_a,j^T C_j^-1 B_j with J_a,j = -d r_j / d zeta_0 (``prior_residual``): G_j in the
        map frame; in the anchor frame it follows the landmarks and zeta_0 (a landmark moved
        along its ray turns with the anchor about its new place)."""
        if not p["cross"] or not self.anchor_frame:
            return p["cross"]
        att = p["attached"]
        i, j, _ = p["cross"][0]
        d = Z[0] - p["za"][att]
        c, s_ = np.cos(d[:, 2]), np.sin(d[:, 2])
        rel = L[att] - p["p0"][att, :2] - d[:, :2]                 # l - x_a
        rel0 = p["l0"][att] - p["p0"][att, :2]
        n = att.sum()
        Ja = np.zeros((n, 2, 3))                                  # - d r / d zeta_a
        Ja[:, 0, 0], Ja[:, 0, 1], Ja[:, 1, 0], Ja[:, 1, 1] = c, s_, -s_, c
        Ja[:, 0, 2] = s_ * rel[:, 0] - c * rel[:, 1]
        Ja[:, 1, 2] = c * rel[:, 0] + s_ * rel[:, 1]
        Gr = np.zeros((n, 2, 3))
        Gr[:, 0, 0] = Gr[:, 1, 1] = 1.0
        Gr[:, 0, 2], Gr[:, 1, 2] = -rel0[:, 1], rel0[:, 0]
        Ja += p["G"][att] - Gr
        return [(i, j, _sandwich_sum(Ja, p["Ci"][att], p["B"][att]))]

    @staticmethod
    def _step(lin):
        """The Gauss-Newton step with the landmarks eliminated (reduced state system; the
        landmarks' Schur terms come from ``LandmarkBlocks.evaluate(reduced=True)``)."""
        M = lin["M"]                                         # (L,2,2) H_ll^-1
        S = lin["H"] - lin["schur_H"]
        rhs = lin["g"] - lin["schur_g"]
        dz = -np.linalg.solve(_sym(S), rhs)
        dl = -np.einsum("lij,lj->li", M, lin["gl"] + np.einsum("lai,a->li", lin["Hzl"], dz))
        lin["S"] = S
        # the Gauss-Newton model's decrease of the cost (sum of squares, not halved) along
        # the full step: rhs^T S^-1 rhs, the landmarks' part already eliminated
        lin["decrease"] = -float(rhs @ dz)
        return dz.reshape(-1, 3), dl

    def _conditionals(self, win, problem, Z, L, lin):
        """Pi_k, the landmark marginals (the map) and the conditionals given zeta_k kept with
        tick k, from the window covariance at the solution."""
        s = self.settings
        if "S" not in lin:
            self._step(lin)
        S, M, Hzl = lin["S"], lin["M"], lin["Hzl"]
        w = len(win)
        kk = np.arange(3 * w - 3, 3 * w)                     # the newest pose
        Spp = _sym(np.linalg.inv(_sym(S)))
        Pk = Spp[np.ix_(kk, kk)].copy()
        rec = win[-1]
        if rec.k > 0:
            rec.z, rec.P = Z[w - 1].copy(), _sym(Pk)
        # at k = 0 the known pose and its variance stand: y_0 only initialises landmarks
        # anchored to z_0, which carry no information on it (the solve returns z_0 up to
        # rounding, ~1e-22)
        rows = problem["rows"]
        if rows.size == 0:
            rec.att_rows = rows
            return
        Pk_inv = np.linalg.inv(Pk)
        # Cov(L | zeta_k) = blockdiag(M) + K Sc K^T, K_j = M_j H_lz,j, Sc the states'
        # covariance given zeta_k: what the landmarks share through the other states. Its 3
        # strongest directions (over all landmarks) become the loadings B on the common factor
        # f_k; the rest of it stays in each landmark's own covariance.
        half = _conditional_factor(S, Spp, kk, Pk_inv)      # Sc = half half^T
        n_rows = rows.size
        S_ll, G = np.empty((n_rows, 2, 2)), np.empty((n_rows, 2, 3))
        A = np.empty((n_rows, 2, half.shape[1]))

        def per_landmark(a, b):                              # rows a..b, independent
            Ht = np.ascontiguousarray(np.swapaxes(Hzl[a:b], 1, 2))  # (l,2,n)
            T = right(Ht, Spp)
            Mb = M[a:b]
            S_ll[a:b] = _sym(Mb + left2(left2(Mb, outer2(T, Ht)), Mb))   # marginals
            G[a:b] = right(left2(-Mb, T[:, :, kk]), Pk_inv)  # Cov(l_j, zeta_k) Pi_k^-1
            Ab = A[a:b] = right(left2(Mb, Ht), half)         # (l,2,n)
            flat = Ab.reshape(-1, Ab.shape[2])
            return flat.T @ flat                             # this block's A^T A

        t0 = time.perf_counter()
        gram = None
        for part in self.blocks.map_blocks(per_landmark, n_rows):   # summed in block order
            gram = part if gram is None else gram + part
        n_f = min(3, gram.shape[0])                          # right singular vectors of A
        _, V = scipy.linalg.eigh(_sym(gram), subset_by_index=[gram.shape[0] - n_f,
                                                              gram.shape[0] - 1], driver="evr")
        V3 = np.zeros((gram.shape[0], 3))
        V3[:, :n_f] = V[:, ::-1]                             # (n,3), strongest first
        B = np.empty((n_rows, 2, 3))
        D = np.empty((n_rows, 2, 2))

        def loadings(a, b):
            Bb = B[a:b] = right(A[a:b], V3)                  # (l,2,3)
            R = A[a:b] - right(Bb, np.ascontiguousarray(V3.T))
            D[a:b] = _sym(M[a:b] + outer2(R, R))

        self.blocks.map_blocks(loadings, n_rows)
        self._landmark_time += time.perf_counter() - t0
        self.map.update(rows, L, S_ll)
        beta = s.conditional_inflation
        if s.inflation_landmarks > 0 and n_rows > s.inflation_landmarks:
            beta *= math.sqrt(n_rows / s.inflation_landmarks)
        rec.att_rows, rec.att_l, rec.att_G = rows, L.copy(), G
        # the initialisation prior is counted once and never inflated away: without parallax
        # (a landmark driven straight at) beta would otherwise halve its depth information
        # every N ticks, in C and in the loadings B alike (docs/design.md A6)
        I0 = self._birth_info[rows]
        C = _information_floor(_sym(beta * D), I0)
        Bs = np.sqrt(beta) * B
        Bs = Bs * _loading_scale(C, Bs, I0)[:, None, None]
        rec.att_C, rec.att_B = C, Bs
        # a later re-entry uses l_j | zeta_k with f_k marginalised: C + B B^T
        Cr = _information_floor(_sym(C + Bs @ np.swapaxes(Bs, 1, 2)), I0)
        self.attachments.record(rows, rec.k, L, G, Cr, rec.P, rec.z)


def _information_floor(C, I0):
    """C with its information raised, direction by direction, to at least I0: the inverse of
    C^-1 + pos(I0 - C^-1), pos the positive part of a symmetric matrix (stacks (n,2,2))."""
    Ic = inv2(C)
    pos, top = sym_positive_part2(_sym(I0 - Ic))   # closed forms (``core.batched``)
    bind = top > 0.0                         # elsewhere C stands, bit for bit
    if not np.any(bind):
        return C
    out = C.copy()
    out[bind] = _sym(inv2(_sym(Ic[bind] + pos[bind])))
    return out


def _loading_scale(C, B, I0, tol: float = 1e-9):
    """Per landmark the largest gamma in [0, 1] such that C + gamma^2 B B^T still holds the
    information I0 (C (n,2,2) with C^-1 >= I0, B (n,2,3)): 1 wherever C + B B^T does (the
    loadings on the common factor must not carry the initialisation prior away either).

    In the whitened frame c = I0^1/2 C I0^1/2, k = I0^1/2 B B^T I0^1/2 the condition is
    E - t k >= 0 with E = (1 + tol) I - c and t = gamma^2; its eigenvalues fall with t, so the
    largest t is the first root of the quadratic det(E - t k) = det(k) t^2 - b t + det(E),
    b = tr(adj(E) k), taken in the cancellation-free form 2 det(E) / (b + sqrt(b^2 - 4 det(k)
    det(E))). Closed form, one vectorised pass (test/core/test_landmark_init.py checks it
    against a bisection)."""
    gamma = np.ones(C.shape[0])
    if C.shape[0] == 0:
        return gamma
    Wh = sqrtm_psd2(_sym(I0))                            # I0^1/2
    c = _sym(Wh @ C @ Wh)
    k = _sym(Wh @ (B @ np.swapaxes(B, 1, 2)) @ Wh)
    E = (1.0 + tol) * np.eye(2) - c - k                  # at t = 1
    tr, det = E[:, 0, 0] + E[:, 1, 1], E[:, 0, 0] * E[:, 1, 1] - E[:, 0, 1] * E[:, 1, 0]
    over = (det < 0.0) | (tr < 0.0)                      # E - k not positive semidefinite
    if not np.any(over):
        return gamma
    c, k = c[over], k[over]
    E = (1.0 + tol) * np.eye(2) - c
    dE = np.maximum(E[:, 0, 0] * E[:, 1, 1] - E[:, 0, 1] ** 2, 0.0)
    dk = np.maximum(k[:, 0, 0] * k[:, 1, 1] - k[:, 0, 1] ** 2, 0.0)
    b = E[:, 0, 0] * k[:, 1, 1] + E[:, 1, 1] * k[:, 0, 0] - 2.0 * E[:, 0, 1] * k[:, 0, 1]
    root = np.sqrt(np.maximum(b * b - 4.0 * dk * dE, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(b + root > 0.0, 2.0 * dE / (b + root), 1.0)
    gamma[over] = np.sqrt(np.clip(t, 0.0, 1.0))
    return gamma


def _conditional_factor(S, Spp, kk, Pk_inv):
    """A factor ``half`` (n x r) of the window states' covariance given the newest pose,
    Sc = Spp - Spp[:, kk] Pi_k^-1 Spp[kk, :] = half half^T (zero in the rows kk).

    Sc restricted to the other states is the inverse of their block S_rr of the information
    S: with S_rr = R^T R, half = R^-1 there (a Cholesky factor and a triangular inverse). Only
    half half^T enters the conditionals (the loadings B = A V3 and the rest R do not depend on
    which factor), so where S_rr is not numerically positive definite the symmetric
    eigendecomposition of Sc serves instead."""
    n = S.shape[0]
    rest = np.setdiff1d(np.arange(n), kk)
    if rest.size == 0:                                       # the window is the newest pose
        return np.zeros((n, 1))
    try:
        R = np.linalg.cholesky(_sym(S[np.ix_(rest, rest)])).T
        Rinv, info = scipy.linalg.lapack.dtrtri(R, lower=0)
        if info != 0 or not np.all(np.isfinite(Rinv)):
            raise np.linalg.LinAlgError("singular factor")
        half = np.zeros((n, rest.size))
        half[rest] = Rinv
        return half
    except np.linalg.LinAlgError:
        Sc = Spp - Spp[:, kk] @ Pk_inv @ Spp[kk, :]
        w_, V_ = np.linalg.eigh(_sym(Sc))
        return V_ * np.sqrt(np.maximum(w_, 0.0))
