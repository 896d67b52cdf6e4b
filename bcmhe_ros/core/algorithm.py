"""Algorithm 1 of the paper: block-coordinate descent in MHE for SLAM.

``Algorithm1.start`` is tick 0 (lines 1-3: the known pose z_0, bearings y_0); ``Algorithm1.step`` one
visual tick k >= 1 from the m wheel-speed samples of [t_{k-1}, t_k), the inertial increment
u_{k-1} and the bearings y_k, as four named steps:

1. ``_admit_new_landmarks``: a landmark seen for the first time is initialised on its first
   ray from z^+_k (the paper's "chosen" l_hat_0, Pi_0; ``core.landmark_init``);
2. ``_block_coordinate_sweeps``: the landmark subproblems (P_k,l,j) of every landmark seen at
   k over the window states (z_hat_{k-N}, ..., z_hat_{k-1}, z^+_k) (lines 9-14 and 17-22),
   then, in the moving phase k >= N, the state subproblem (P_k,z) at l_hat_k, z_hat_k =
   zeta*_k (lines 23-24). In the initialisation phase k < N, z_hat_k = z^+_k (line 8);
3. ``_update_arrival_cost``: "Compute Pi_k" (line 6), the block-diagonal EKF of
   ``core.arrival_cost``. Pi_k is used only as the arrival cost N ticks later, so it is
   computed once the updated l_hat_k that its state correction asks for exists, after the
   landmark subproblems; it does not read the state subproblem's result, so with the C
   layouts its chunks are laid out at the tick's start and some run on a pool thread during
   the state subproblem's serial steps (``_arrival_corrections``);
4. ``_push_window``: the tick's record joins the window (``core.window``).

Landmarks not seen at k are not updated at k (the paper's remark). The estimator sees
measurements only. This module never imports rclpy.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from . import gil_free
from .arrival_cost import ArrivalCost
from .batched import inv2_lu
from .engine import Engine
from .estimate import TickEstimate
from .landmark_init import initialise_landmarks, ranges_of
from .landmark_map import LandmarkMap
from .landmark_subproblem import LandmarkStage
from .layout_kernels import LandmarkSources, frame_row
from .models import Models
from .settings import EstimatorSettings
from .state_subproblem import StateStage
from .worker_pool import WorkerPool
from .window import TickRecord, Window


@dataclass
class _Frame:
    """The bearings y_k of one tick, as map rows."""

    ids: np.ndarray        # (M,) landmark ids
    bearings: np.ndarray   # (M, 2)
    rows: np.ndarray       # (M,) rows in the LandmarkMap
    new: list              # positions (in ids) of the landmarks first seen now
    row: Optional[np.ndarray] = None   # its frame-table row for the C layouts (or None)


class Algorithm1(Engine):
    """The distributed block-coordinate MHE of the paper (Algorithm 1, block-diagonal EKF
    arrival cost), as written; selected by ``method: bcd`` (profiles ``paper``, ``consistent``)."""

    def __init__(self, settings: Optional[EstimatorSettings] = None):
        self.settings = s = settings or EstimatorSettings()
        self._ranges: dict = {}                   # this frame's ranges by id (if any)
        self.models = Models(s.robot, s.dt_odo, s.m, s.compile_functions)
        # one pool of worker threads for every stage's per-landmark / per-bearing work
        self._pool = WorkerPool(s.workers, "bcmhe_tick")
        self.arrival = ArrivalCost(self.models, s.R_vis, s.Q_odo, s.compile_functions, s.workers,
                                   self._pool)
        self.landmark_stage = LandmarkStage(s.landmark_iterations, s.max_landmark_step,
                                            s.chunk_size, s.workers, s.horizon + 1,
                                            s.compile_functions, self._pool)
        self.state_stage = StateStage(s.state_iterations, s.Q_in, s.R_vis, self.models,
                                      s.state_bearing_weight, s.compile_functions, s.workers,
                                      self._pool)
        self._Rinv = np.linalg.inv(s.R_vis)
        self.window = Window(s.horizon)
        self.map = LandmarkMap(s.compile_functions)
        self._smoothed: dict = {}   # tick -> zeta* from the last state subproblem
        self._where = np.full(0, -1, np.int64)    # map row -> row among the seen (scratch)
        self._last: Optional[TickEstimate] = None
        self.k = -1

    GUARD_SCRATCH = ('_where',)
    """Scratch the fault guard need not save (all -1 before and after every tick)."""

    def changed_rows(self, ids) -> np.ndarray:
        """The map rows a tick with the frame ``ids`` can change, for the fault guard (rows it
        appends are dropped on a restore): the landmarks seen now and in the window (a tick
        writes only those seen now; the window's are saved as a margin)."""
        return self.map.union([r.seen for r in self.window] + [self.map.known_rows(ids)])

    # -- public -------------------------------------------------------------------------------
    def start(self, stamp_ns: int, ids, bearings, ranges=None) -> TickEstimate:
        """Tick 0: z_hat_0 = z_0 (known), y_0 initialises and refines the first landmarks."""
        self._check_start()
        s = self.settings
        t0 = time.perf_counter()
        ids, Y = self._checked_frame(ids, bearings, ranges)
        z0 = np.asarray(s.initial_pose, float)
        P0 = np.diag(s.initial_pose_variance)
        timing = {}
        frame, l_before = self._admit_new_landmarks(0, z0, ids, Y)
        timing["bookkeeping"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        if frame.rows.size:      # (P_0,l,j) over the one-state window (z_0)
            self._solve_landmarks(frame, [], z0[None])
        timing["landmarks"] = time.perf_counter() - t1
        timing["state"] = 0.0
        t3 = time.perf_counter()
        self._update_arrival_cost(frame, z0, P0, l_before, fixed_pose_covariance=P0)
        timing["arrival_cost"] = time.perf_counter() - t3
        return self._push_window(0, int(stamp_ns), frame, z0, P0, None, timing, t0)

    def step(self, stamp_ns: int, wheel_speeds, inertial, ids, bearings,
             ranges=None) -> TickEstimate:
        """Visual tick k = previous + 1.

        wheel_speeds: (m, 2) [right, left] rad/s sampled at t_{k-1,i}, i = 0..m-1;
        inertial: (3,) u_{k-1}; ids (M,), bearings (M, 2): y_k in the body frame.
        """
        W, u = self._checked_motion(wheel_speeds, inertial)
        prev = self.window[-1]
        t0 = time.perf_counter()
        self._pool.wake()                 # threads spinning by the first parallel stage
        z_plus, P_plus = self.arrival.predict(prev.z_hat, prev.P_zz, W)
        k = self.k + 1
        ids, Y = self._checked_frame(ids, bearings, ranges)
        timing = {}
        frame, l_before = self._admit_new_landmarks(k, z_plus, ids, Y)
        # Pi_k's corrections read only l_hat_k and the landmarks' Pi_jj, not the state
        # subproblem: laid out now, some of their chunks run on a pool thread while the
        # last state subproblem does its serial steps (StateStage.solve's ``alongside``)
        corrections = self._arrival_corrections(frame, z_plus, P_plus, l_before)
        timing["bookkeeping"] = time.perf_counter() - t0
        z_hat = self._block_coordinate_sweeps(k, frame, z_plus, u, timing, corrections)
        t3 = time.perf_counter()
        P_zz = self._update_arrival_cost(frame, z_plus, P_plus, l_before,
                                         corrections=corrections)
        timing["arrival_cost"] = time.perf_counter() - t3
        return self._push_window(k, int(stamp_ns), frame, z_hat, P_zz, u, timing, t0)

    def _latest_pose(self) -> np.ndarray:
        return self.window[-1].z_hat

    def close(self):
        self.landmark_stage.close()
        self.state_stage.close()
        self.arrival.close()
        self._pool.close()

    # -- the steps of a tick ------------------------------------------------------------------
    def _admit_new_landmarks(self, k, z_plus, ids, Y):
        """Map rows of the frame; landmarks seen for the first time are initialised from their
        bearing at z^+_k. Returns the frame and l_hat of its landmarks before this tick."""
        s = self.settings
        rows, new = self.map.admit(ids, k)
        if new:
            lm, Pm = initialise_landmarks(s, z_plus, Y[new], ranges_of(self._ranges, ids[new]))
            self.map.initialise(rows[new], lm, Pm)
        frame = _Frame(ids, Y, rows, new)
        if self.landmark_stage.lays_out_in_c or self.state_stage.lays_out_in_c:
            frame.rows = rows = np.ascontiguousarray(rows, dtype=np.int64)
            frame.bearings = np.ascontiguousarray(Y, dtype=float)
            frame.row = frame_row(frame.rows, frame.bearings)
        return frame, self.map.means[rows].copy()

    def _block_coordinate_sweeps(self, k, frame, z_plus, u, timing,
                                 corrections=None) -> np.ndarray:
        """(P_k,l,j) for the landmarks seen at k, then (P_k,z) at l_hat_k (moving phase only),
        ``bcd_sweeps`` times; the paper does one sweep, more re-solve both blocks, the
        landmarks at the new window zeta*. The last sweep's (P_k,z) may run chunks of the
        arrival cost's ``corrections`` alongside (then l_hat_k is final). Returns z_hat_k."""
        s = self.settings
        past = self.window.last(s.horizon)          # ticks k-N .. k-1 (fewer while k < N)
        Z = np.vstack([self._window_state(r) for r in past] + [z_plus])
        in_c = self.landmark_stage.lays_out_in_c       # then each share lays out its own
        problem = self._landmark_problem(frame, past) if frame.rows.size and not in_c \
            else None
        moving = k >= s.horizon
        z_hat = z_plus
        timing["landmarks"] = timing["state"] = 0.0
        for sweep in range(s.bcd_sweeps):
            t1 = time.perf_counter()
            if frame.rows.size:
                self._solve_landmarks(frame, past, Z, problem)
            t2 = time.perf_counter()
            timing["landmarks"] += t2 - t1
            if not moving:
                break
            last = sweep == s.bcd_sweeps - 1
            Z = self._solve_states(k, frame, past, Z, u,
                                   corrections.pending if last and corrections else None)
            z_hat = Z[-1]
            timing["state"] += time.perf_counter() - t2
        return z_hat

    def _solve_landmarks(self, frame, past, Z, problem=None):
        """l_hat_k of the frame's landmarks: (P_k,l,j) over the window states Z (W, 3)."""
        if self.landmark_stage.lays_out_in_c:      # the same inputs, laid out by the shares
            rows = frame.rows
            where = self._seen_places(rows)
            try:
                frames = [(r.seen, r.bearings) for r in past] + [(rows, frame.bearings)]
                sources = LandmarkSources(self.map, past[0] if past else None, where, frames,
                                          self._frame_table(past, frame))
                self.landmark_stage.solve_rows(rows, self.map.means, sources, Z.T, self._Rinv)
            finally:
                where[rows] = -1                     # back to all -1 for the next tick
            self.map.touch(rows)
            return
        prior_mean, prior_info, Yw, Aw = problem or self._landmark_problem(frame, past)
        means = self.map.means
        means[frame.rows] = self.landmark_stage.solve(means[frame.rows], prior_mean, prior_info,
                                                      Z.T, Yw, Aw, self._Rinv)
        self.map.touch(frame.rows)

    def _solve_states(self, k, frame, past, Z, u, alongside=None) -> np.ndarray:
        """zeta*_{k-N..k} of (P_k,z) at l_hat_k, warm-started at Z (``alongside``: shares of
        jobs it may run meanwhile, taken off the list; StateStage.solve)."""
        start = past[0]
        U = np.vstack([r.u_in for r in past[1:]] + [u])
        frames = [self._state_frame(r.seen, r.bearings, k) for r in past] + \
            [self._state_frame(frame.rows, frame.bearings, k)]
        # the frames are the records' own when no bearing is gated out: their table is kept
        table = None if self.settings.state_landmark_min_age else self._frame_table(past, frame)
        Z, _ = self.state_stage.solve(Z, start.z_hat, start.P_zz, U, frames, self.map.means,
                                      table, alongside)
        if self.settings.window_states == "smoothed":
            self._smoothed = {start.k + i: Z[i] for i in range(Z.shape[0])}
        return Z

    def _arrival_corrections(self, frame, z_plus, P_plus, l_before):
        """Pi_k's corrections of tick k >= 1 laid out in C (``ArrivalCost.prepare_rows``),
        with ``pending``, the list of their chunks not run yet; None without the C path."""
        if not self.arrival.lays_out_in_c:
            return None
        corrections = self.arrival.prepare_rows(z_plus, P_plus, frame.rows, l_before,
                                                self.map.means, self.map.covariances,
                                                self.settings.arrival_state_correction)
        corrections.pending = list(corrections.chunks)
        return corrections

    def _update_arrival_cost(self, frame, z_plus, P_plus, l_before, fixed_pose_covariance=None,
                             corrections=None):
        """Pi_k: block-diagonal EKF correction at y_k of the seen landmark blocks, then of the
        state block (unless the pose is known, tick 0). Returns Pi_zz,k. ``corrections``:
        ``_arrival_corrections``' (their pending chunks run here)."""
        s = self.settings
        covs = self.map.covariances
        rows = frame.rows
        state = fixed_pose_covariance is None and s.arrival_state_correction
        if corrections is not None:                # laid out, some chunks run already
            corrections.run(len(corrections.chunks) - len(corrections.pending))
            corrections.pending = []
            self.map.touch(rows)
            P_zz = corrections.result()
            return P_zz if state else P_plus
        if self.arrival.lays_out_in_c:             # the same, laid out by the shares in C
            P_zz = self.arrival.correct_rows(z_plus, P_plus, rows, l_before, self.map.means,
                                             covs, state)
            self.map.touch(rows)
            if fixed_pose_covariance is not None:
                return fixed_pose_covariance
            return P_zz if state else P_plus
        if rows.size:
            covs[rows] = self.arrival.correct_landmarks(z_plus, P_plus, l_before, covs[rows])
            self.map.touch(rows)
        if fixed_pose_covariance is not None:
            return fixed_pose_covariance
        if not s.arrival_state_correction:
            return P_plus
        return self.arrival.correct_state(z_plus, P_plus, self.map.means[rows], covs[rows])

    def _push_window(self, k, stamp_ns, frame, z_hat, P_zz, u, timing, t0) -> TickEstimate:
        """Record tick k in the window and hand out its estimate."""
        published = self.map.published()      # l_hat_k, Pi_jj,k: O(changed rows), shared
        self.window.push(TickRecord(k=k, stamp_ns=stamp_ns, z_hat=z_hat, P_zz=P_zz, u_in=u,
                                    seen=frame.rows, bearings=frame.bearings, landmarks=published,
                                    frame_row=frame.row))
        self.k = k
        ids = frame.ids
        self._last = TickEstimate(
            k=k, stamp_ns=stamp_ns, pose=z_hat.copy(), pose_covariance=P_zz.copy(),
            map=published, seen_ids=ids.copy(),
            new_ids=ids[frame.new].copy() if frame.new else np.zeros(0, dtype=np.int64),
            timing=timing)
        timing["total"] = time.perf_counter() - t0
        return self._last

    # -- the subproblems' inputs --------------------------------------------------------------
    def _landmark_problem(self, frame, past):
        """Priors (l_hat_{k-N}, Pi_jj,k-N) and window bearings of (P_k,l,j) for the seen
        landmarks. A landmark first seen after the window start has its initialisation as
        prior."""
        rows = frame.rows
        lm = self.map
        prior_mean = lm.initial_means[rows].copy()
        prior_cov = lm.initial_covariances[rows].copy()
        if past:
            start = past[0]
            old = lm.born[rows] <= start.k
            prior_mean[old], prior_cov[old] = start.landmarks.gather(rows[old])
        frames = [(r.seen, r.bearings) for r in past] + [(rows, frame.bearings)]
        Yw, Aw = self._window_measurements(rows, frames)
        return prior_mean, inv2_lu(prior_cov), Yw, Aw

    def _state_frame(self, rows, bearings, k):
        """(map rows, y, Pi_jj) of the bearings of one window tick that enter (P_k,z): those
        of landmarks tracked for at least ``state_landmark_min_age`` ticks (a parallax gate).
        The state stage reads l_hat of the rows from the map."""
        s = self.settings
        if s.state_landmark_min_age:
            keep = self.map.born[rows] <= k - s.state_landmark_min_age
            rows, bearings = rows[keep], bearings[keep]
        # Pi_jj weighs the bearings only with 'landmark_inflated' (StateStage._weights)
        covs = self.map.covariances[rows] if s.state_bearing_weight == "landmark_inflated" \
            else None
        return rows, bearings, covs

    @staticmethod
    def _frame_table(past, frame) -> np.ndarray:
        """The window's frame table (``layout_kernels.frame_row`` of ticks k-N .. k): the
        rows were made when each tick's frame was, so this is one stack per tick."""
        rows = [r.frame_row for r in past] + [frame.row]
        if any(r is None for r in rows):            # records made without the C layouts
            return None
        return np.stack(rows)

    def _window_state(self, record: TickRecord) -> np.ndarray:
        if self.settings.window_states == "smoothed":
            return self._smoothed.get(record.k, record.z_hat)
        return record.z_hat

    def _seen_places(self, rows) -> np.ndarray:
        """The scratch map row -> place among ``rows`` (-1 elsewhere); the caller sets the
        rows back to -1."""
        if self._where.size < len(self.map):         # grown by doubling: O(seen) per tick
            self._where = np.full(max(2 * self._where.size, len(self.map)), -1, np.int64)
        self._where[rows] = np.arange(rows.size)
        return self._where

    def _window_measurements(self, rows, frames):
        """Bearings Y (L, W, 2) and association A (L, W) of the seen landmarks over the window."""
        L, W = rows.size, len(frames)
        where = self._seen_places(rows)
        Yw = np.zeros((L, W, 2))
        Aw = np.zeros((L, W))
        lib = gil_free.library() if self.settings.compile_functions else None
        try:
            if lib is not None:                      # one C pass (the same copies)
                idx = [np.ascontiguousarray(f[0], dtype=np.int64) for f in frames]
                ys = [np.ascontiguousarray(f[1], dtype=float) for f in frames]
                sizes = np.array([a.size for a in idx], dtype=np.int64)
                if any(y.shape != (a.size, 2) for a, y in zip(idx, ys)):
                    raise ValueError("a window frame's rows and bearings differ in number")
                idx_at = np.array([a.ctypes.data for a in idx], np.int64)   # kept alive
                y_at = np.array([y.ctypes.data for y in ys], np.int64)      # for the call
                bad = lib.window_bearings(where.ctypes.data, where.size, W, sizes.ctypes.data,
                                          idx_at.ctypes.data, y_at.ctypes.data, Yw.ctypes.data,
                                          Aw.ctypes.data)
                if bad:
                    raise ValueError(f"window frame {bad - 1} holds a row outside the map")
                return Yw, Aw
            for w, (idx, y) in enumerate(frames):
                r = where[idx]
                sel = r >= 0
                Yw[r[sel], w] = y[sel]
                Aw[r[sel], w] = 1.0
        finally:
            where[rows] = -1                         # back to all -1 for the next tick
        return Yw, Aw
