"""Algorithm 1 of the paper: block-coordinate descent in MHE for SLAM.

``BcdMhe.start`` handles tick 0 (known pose z_0, bearings y_0); ``BcdMhe.step`` runs one
visual tick k >= 1 from the m wheel-speed samples of [t_{k-1}, t_k), the inertial increment
u_{k-1} and the bearings y_k:

- initialisation phase k < N: z_hat_k = f_dis(z_hat_{k-1}, omega) (line 8), then the
  landmark subproblem (P_k,l,j) over ticks 0..k for each landmark seen at k (lines 9-14);
- moving phase k >= N: z^+_k = f_dis(z_hat_{k-1}, omega) (line 16), (P_k,l,j) over the
  states (z_hat_{k-N}, ..., z_hat_{k-1}, z^+_k) for each landmark seen at k (lines 17-22),
  then (P_k,z) at l_hat_k, z_hat_k = zeta*_k (lines 23-24);
- "Compute Pi_k" (line 6): the block-diagonal EKF of ``arrival_cost``. Pi_k is used only as
  the arrival cost N ticks later, so it is computed at the end of the tick, when the updated
  landmarks l_hat_k that its state correction asks for exist.

Landmarks not seen at k are not updated at k (the paper's remark). The estimator sees
measurements only. This module never imports rclpy.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .arrival_cost import ArrivalCost
from .landmark_init import initialise_from_bearings
from .landmark_subproblem import LandmarkStage
from .models import Models
from .settings import EstimatorSettings
from .state_subproblem import StateStage
from .window import TickRecord, Window


@dataclass(frozen=True)
class TickEstimate:
    """What the estimator knows after visual tick k."""

    k: int
    stamp_ns: int
    pose: np.ndarray                 # (3,) z_hat_k [m, m, rad], map frame, theta unwrapped
    pose_covariance: np.ndarray      # (3,3) Pi_zz,k
    landmark_ids: np.ndarray         # (n,) ids of every known landmark, in first-seen order
    landmarks: np.ndarray            # (n,2) l_hat_k [m]
    landmark_covariances: np.ndarray  # (n,2,2) Pi_jj,k
    seen_ids: np.ndarray             # (M,) ids seen at k
    new_ids: np.ndarray              # ids first seen at k
    timing: dict = field(default_factory=dict)  # seconds per stage of this tick


class BcdMhe:
    """The distributed block-coordinate MHE (Algorithm 1) over known-association bearings."""

    def __init__(self, settings: Optional[EstimatorSettings] = None):
        self.settings = s = settings or EstimatorSettings()
        self.models = Models(s.robot, s.dt_odo, s.m, s.compile_functions)
        self.arrival = ArrivalCost(self.models, s.R_vis, s.Q_odo)
        self.landmark_stage = LandmarkStage(s.landmark_iterations, s.max_landmark_step,
                                            s.chunk_size, s.workers, s.horizon + 1,
                                            s.compile_functions)
        self.state_stage = StateStage(s.state_iterations, s.Q_in, s.R_vis, self.models,
                                      s.state_bearing_weight, s.compile_functions)
        self._Rinv = np.linalg.inv(s.R_vis)
        self.window = Window(s.horizon)
        # The landmark map, indexed in first-seen order (arrays grow by doubling).
        self._index: dict = {}
        self._ids = np.zeros(0, dtype=np.int64)
        self._l = np.zeros((0, 2))
        self._P = np.zeros((0, 2, 2))
        self._l_init = np.zeros((0, 2))
        self._P_init = np.zeros((0, 2, 2))
        self._born = np.zeros(0, dtype=np.int64)
        self._n = 0
        self._smoothed: dict = {}   # tick -> zeta* from the last state subproblem
        self._last: Optional[TickEstimate] = None
        self.k = -1

    # -- public -------------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self.k >= 0

    @property
    def n_landmarks(self) -> int:
        return self._n

    def start(self, stamp_ns: int, ids, bearings) -> TickEstimate:
        """Tick 0: z_hat_0 = z_0 (known), y_0 initialises and refines the first landmarks."""
        if self.started:
            raise RuntimeError("BcdMhe.start called twice")
        s = self.settings
        z0 = np.asarray(s.initial_pose, float)
        P0 = np.diag(s.initial_pose_variance)
        return self._tick(0, int(stamp_ns), z0, P0, None, z0, P0, ids, bearings, moving=False)

    def step(self, stamp_ns: int, wheel_speeds, inertial, ids, bearings) -> TickEstimate:
        """Visual tick k = previous + 1.

        wheel_speeds: (m, 2) [right, left] rad/s sampled at t_{k-1,i}, i = 0..m-1;
        inertial: (3,) u_{k-1}; ids (M,), bearings (M, 2): y_k in the body frame.
        """
        if not self.started:
            raise RuntimeError("BcdMhe.step before BcdMhe.start")
        W = np.asarray(wheel_speeds, float)
        if W.shape != (self.settings.m, 2):
            raise ValueError(f"wheel_speeds must be ({self.settings.m}, 2), got {W.shape}")
        u = np.asarray(inertial, float).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"inertial increment must be 3 finite numbers, got {inertial!r}")
        if not np.all(np.isfinite(W)):
            raise ValueError("wheel_speeds contain non-finite values")
        prev = self.window[-1]
        t0 = time.perf_counter()
        z_plus, P_plus = self.arrival.predict(prev.z_hat, prev.P_zz, W)
        k = self.k + 1
        return self._tick(k, int(stamp_ns), z_plus, P_plus, u, None, None, ids, bearings,
                          moving=k >= self.settings.horizon, t_start=t0)

    def estimate(self) -> Optional[TickEstimate]:
        """The estimate of the last tick (None before ``start``)."""
        return self._last

    def close(self):
        self.landmark_stage.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- internals ----------------------------------------------------------------------------
    def _tick(self, k, stamp_ns, z_plus, P_plus, u, z_fixed, P_fixed, ids, bearings, moving,
              t_start=None):
        s = self.settings
        timing = {}
        t0 = t_start if t_start is not None else time.perf_counter()
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        Y = np.asarray(bearings, float).reshape(-1, 2)
        if Y.shape[0] != ids.shape[0]:
            raise ValueError(f"{ids.shape[0]} ids but {Y.shape[0]} bearings")
        if np.unique(ids).size != ids.size:
            raise ValueError("duplicate landmark ids in one bearing frame")
        norms = np.linalg.norm(Y, axis=1) if Y.size else np.zeros(0)
        if not np.all(np.isfinite(Y)) or np.any(norms < 1e-9):
            raise ValueError("bearings must be finite, non-zero vectors")

        # Landmarks seen for the first time: initialised from this bearing (from z^+_k).
        seen = np.empty(ids.size, dtype=np.int64)
        new = []
        for n, j in enumerate(ids.tolist()):
            i = self._index.get(j)
            if i is None:
                new.append(n)
                i = self._add_landmark(j, k)
            seen[n] = i
        if new:
            lm, Pm = initialise_from_bearings(z_plus, Y[new], s.landmark_init_depth,
                                              s.landmark_init_sigma_along, s.landmark_init_sigma_across)
            idx = seen[new]
            self._l[idx], self._P[idx] = lm, Pm
            self._l_init[idx], self._P_init[idx] = lm, Pm
        l_before = self._l[seen].copy()
        timing["bookkeeping"] = time.perf_counter() - t0

        # Block-coordinate descent: landmark subproblems (P_k,l,j) for the landmarks seen at
        # k, then the state subproblem (P_k,z) at l_hat_k (moving phase only). The paper does
        # one sweep; more sweeps re-solve both blocks, the landmarks at the new window zeta*.
        past = self.window.last(s.horizon)          # ticks k-N .. k-1 (fewer while k < N)
        Z = np.vstack([self._window_state(r) for r in past] + [z_plus]) if past else z_plus[None]
        landmark_problem = self._landmark_problem(seen, Y, past) if seen.size else None
        z_hat = z_fixed if z_fixed is not None else z_plus
        timing["landmarks"] = timing["state"] = 0.0
        for _ in range(s.bcd_sweeps):
            t1 = time.perf_counter()
            if landmark_problem is not None:
                prior_mean, prior_info, Yw, Aw = landmark_problem
                self._l[seen] = self.landmark_stage.solve(self._l[seen], prior_mean, prior_info,
                                                          Z.T, Yw, Aw, self._Rinv)
            t2 = time.perf_counter()
            timing["landmarks"] += t2 - t1
            if not moving or z_fixed is not None:
                break
            start = past[0]
            U = np.vstack([r.u_in for r in past[1:]] + [u])
            frames = [self._state_frame(r.seen, r.bearings, k) for r in past] + \
                [self._state_frame(seen, Y, k)]
            Z, _ = self.state_stage.solve(Z, start.z_hat, start.P_zz, U, frames)
            z_hat = Z[-1]
            if s.window_states == "smoothed":
                self._smoothed = {start.k + i: Z[i] for i in range(Z.shape[0])}
            timing["state"] += time.perf_counter() - t2

        # Arrival cost Pi_k (block-diagonal EKF correction at y_k).
        t3 = time.perf_counter()
        if seen.size:
            self._P[seen] = self.arrival.correct_landmarks(z_plus, P_plus, l_before, self._P[seen])
        if P_fixed is not None:
            P_zz = P_fixed
        elif not s.arrival_state_correction:
            P_zz = P_plus
        else:
            P_zz = self.arrival.correct_state(z_plus, P_plus, self._l[seen], self._P[seen])
        timing["arrival_cost"] = time.perf_counter() - t3

        n = self._n
        self.window.push(TickRecord(k=k, stamp_ns=stamp_ns, z_hat=z_hat, P_zz=P_zz, u_in=u,
                                    seen=seen, bearings=Y, l_hat=self._l[:n].copy(),
                                    P_ll=self._P[:n].copy()))
        self.k = k
        timing["total"] = time.perf_counter() - t0
        self._last = TickEstimate(
            k=k, stamp_ns=stamp_ns, pose=z_hat.copy(), pose_covariance=P_zz.copy(),
            landmark_ids=self._ids[:n].copy(), landmarks=self._l[:n].copy(),
            landmark_covariances=self._P[:n].copy(), seen_ids=ids.copy(),
            new_ids=ids[new].copy() if new else np.zeros(0, dtype=np.int64), timing=timing)
        return self._last

    def _landmark_problem(self, seen, Y, past):
        """Priors (l_hat_{k-N}, Pi_jj,k-N) and window bearings of (P_k,l,j) for the seen landmarks.

        A landmark first seen after the window start has its initialisation as prior.
        """
        start = past[0] if past else None
        prior_mean = self._l_init[seen].copy()
        prior_cov = self._P_init[seen].copy()
        if start is not None:
            old = self._born[seen] <= start.k
            prior_mean[old] = start.l_hat[seen[old]]
            prior_cov[old] = start.P_ll[seen[old]]
        frames = [(r.seen, r.bearings) for r in past] + [(seen, Y)]
        Yw, Aw = self._window_measurements(seen, frames)
        return prior_mean, np.linalg.inv(prior_cov), Yw, Aw

    def _state_frame(self, idx, bearings, k):
        """(l_hat, y, Pi_jj) of the bearings of one window tick that enter (P_k,z): those of
        landmarks tracked for at least ``state_landmark_min_age`` ticks (a parallax gate)."""
        age = self.settings.state_landmark_min_age
        if age:
            keep = self._born[idx] <= k - age
            idx, bearings = idx[keep], bearings[keep]
        return self._l[idx], bearings, self._P[idx]

    def _window_state(self, record: TickRecord) -> np.ndarray:
        if self.settings.window_states == "smoothed":
            return self._smoothed.get(record.k, record.z_hat)
        return record.z_hat

    def _window_measurements(self, seen, frames):
        """Bearings Y (L, W, 2) and association A (L, W) of the seen landmarks over the window."""
        L, W = seen.size, len(frames)
        row = np.full(self._n, -1, dtype=np.int64)
        row[seen] = np.arange(L)
        Yw = np.zeros((L, W, 2))
        Aw = np.zeros((L, W))
        for w, (idx, y) in enumerate(frames):
            r = row[idx]
            sel = r >= 0
            Yw[r[sel], w] = y[sel]
            Aw[r[sel], w] = 1.0
        return Yw, Aw

    def _add_landmark(self, landmark_id: int, k: int) -> int:
        i = self._n
        if i == self._ids.shape[0]:
            cap = max(16, 2 * i)

            def grow(a, fill=0.0):
                out = np.full((cap,) + a.shape[1:], fill, dtype=a.dtype)
                out[:i] = a[:i]
                return out

            self._ids, self._born = grow(self._ids, 0), grow(self._born, 0)
            self._l, self._l_init = grow(self._l), grow(self._l_init)
            self._P, self._P_init = grow(self._P), grow(self._P_init)
        self._ids[i] = landmark_id
        self._born[i] = k
        self._index[landmark_id] = i
        self._n = i + 1
        return i
