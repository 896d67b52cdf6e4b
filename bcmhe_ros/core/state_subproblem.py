"""The state subproblem (P_k,z) of section IV-B, for landmarks fixed at l_hat_k.

    min ||zeta_{k-N} - z_hat_{k-N}||^2_{Pi_zz,k-N^-1} + sum_l ||d_l||^2_{Q_in^-1}
        + sum_l sum_j a_l^j ||y_l^j - h(zeta_l, l_hat_k^j)||^2_{R_vis^-1},
    with d_l = zeta_{l+1} - zeta_l - u_l eliminated.

Solved by a fixed number of Gauss-Newton iterations. The bearings' part of the Gauss-Newton
system (J^T J, J^T r and the cost, J from CasADi's AD) is summed per window state by one
compiled function over chunks of ``CHUNK`` bearings of one state, called through ctypes (the
GIL is released) and spread over a thread pool; numpy solves the 3W x 3W system.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import layout_kernels
from .casadi_eval import NativeFunction, built_under_lock
from .models import bearing
from .worker_pool import JobList, WorkerPool, kept_too_large

CHUNK = 128
BIG_CHUNK = 1024
"""Bearings of one window state per compiled call: a state's bearings are cut into chunks of
BIG_CHUNK while at least BIG_MIN of them are left, the rest into chunks of CHUNK (the last
chunk padded with unseen slots, which add exact zeros). The cut depends on the counts only, so
every per-state sum is the same whatever the number of workers: each call sums its chunk in
order, and the chunks' sums are added by one matrix product that does not depend on who
evaluated them. A worker's chunks run in one compiled loop (``WorkerPool.run_jobs``)."""
BIG_MIN = 640
PARALLEL_MIN_ROWS = 5000
"""Below this many bearing rows in a window (chunks padded; ~400 seen per state over N = 10)
one thread evaluates them all. Measured (N = 10, 3 iterations, 200 solves, 1 / 2 workers):
300 seen per state (4,224 rows) 0.837 / 0.860 ms, 400 (5,632 rows) 1.046 / 0.776 ms, 600
(7,040 rows) 2.072 / 1.269 ms."""


def plan_state_chunks(counts) -> list:
    """(state, first row, size) of every chunk; each state's rows start where the previous
    state's padded chunks end. Pure: depends on the per-state bearing counts only."""
    out, row = [], 0
    for t, n in enumerate(int(c) for c in counts):
        while n > 0:
            size = BIG_CHUNK if n >= BIG_MIN else CHUNK
            out.append((t, row, size))
            row, n = row + size, n - min(n, size)
    return out


@built_under_lock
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
                 bearing_weight: str = "paper", compile_functions: bool = True,
                 workers: int = 1, pool: "WorkerPool | None" = None):
        self.iterations = int(iterations)
        self.R_vis = np.asarray(R_vis, float)
        self.S_in = sqrt_information(Q_in)
        self.I_in = self.S_in.T @ self.S_in
        self.S_vis = sqrt_information(R_vis)
        self.models = models
        self.bearing_weight = bearing_weight
        # z (input 0) is shared by the chunk (one window state); all three outputs are summed.
        # With a constant bearing weight S (input 4) is shared too: read once per chunk, not
        # per bearing (the same values, so the same sums, with 4 doubles less per bearing to
        # stream)
        block = build_bearing_block()
        sizes = (CHUNK, BIG_CHUNK)
        maps = NativeFunction.many(
            [block.map(f"state_bearings_{n}", "serial", n, [0], [0, 1, 2]) for n in sizes]
            + [block.map(f"state_bearings_const_{n}", "serial", n, [0, 4], [0, 1, 2])
               for n in sizes], compile_functions)
        self._chunk = dict(zip(sizes, maps[:2]))
        self._chunk_const = dict(zip(sizes, maps[2:]))
        self._native = isinstance(self._chunk[CHUNK], NativeFunction)
        self._S_const = np.ascontiguousarray(sqrt_information(R_vis).T)   # column-major S
        self.workers = int(workers)
        self._own_pool = pool is None           # a shared pool is closed by its owner
        self._pool = WorkerPool(self.workers, "bcmhe_state") if pool is None else pool
        self._inertial_H = {}
        self._kernels = layout_kernels.kernels() if self._native else None
        # S^T of a constant bearing weight, for the largest chunk: every chunk reads it
        self._St_const = np.empty((BIG_CHUNK, 2, 2))
        self._St_const[:] = self.S_vis.T
        # the C layout's chunk arrays, sums, linearisation point, frame table and head, kept
        # between solves, and its job tables per chunk plan (``_tables_for``)
        self._rows_cap = 0
        self._buffers = None
        self._sums = (np.empty((0, 9)), np.empty((0, 3)), np.empty(0))
        self._Zc = np.empty((0, 3))
        self._frames = np.zeros((0, layout_kernels.F_WORDS), np.int64)
        self._head = np.zeros(4, np.int64)
        self._cache: dict = {}

    def close(self):
        if self._own_pool:
            self._pool.close()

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

    @property
    def lays_out_in_c(self) -> bool:
        """Whether :meth:`solve` with ``means`` lays out the chunks in C on the pool threads
        (compiled chunks, ``layout_kernels``, the constant bearing weight)."""
        return self._kernels is not None and self.bearing_weight != "landmark_inflated"

    def solve(self, Z0, z_prior, P_prior, U, frames, means=None, frame_table=None,
              alongside=None):
        """Z0: (W, 3) warm start; U: (W-1, 3); frames: per state (Lm (n,2), Y (n,2), P_ll
        (n,2,2)); P_ll is read only with ``bearing_weight='landmark_inflated'`` (else None).
        With ``means`` (the map's l_hat, (n_map, 2)) each frame's Lm is instead the map rows
        of its landmarks, read straight into the chunks' layout; ``frame_table``: the frames'
        ``layout_kernels.frame_row``s, if the caller has them. ``alongside``: a list of
        shares of jobs that do not depend on this solve (the arrival cost's chunks); while
        this thread does a Gauss-Newton step's serial part, the pool thread that just
        evaluated its share runs the next of them, taken off the front of the list (only
        when the evaluation itself runs over the workers); the caller runs what is left.

        Returns zeta* as (W, 3) and the cost at the last linearisation point.
        """
        W = Z0.shape[0]
        U = np.asarray(U, float).reshape(-1, 3)
        counts = [len(f[0]) for f in frames]
        plan = plan_state_chunks(counts)
        if means is not None and self.lays_out_in_c and plan:
            return self._solve_laid_out_in_c(Z0, z_prior, P_prior, U, frames, means,
                                             frame_table, plan, alongside)
        n_chunks = len(plan)
        state_of = np.array([c[0] for c in plan], dtype=np.int64)
        first = [next((r for t, r, _ in plan if t == s), 0) for s in range(W)]
        cap = plan[-1][1] + plan[-1][2] if plan else 0
        Lb, Yb, Ab = np.zeros((cap, 2)), np.zeros((cap, 2)), np.zeros(cap)
        for (Lm, Y, _P), a, c in zip(frames, first, counts):
            if means is None:
                Lb[a:a + c] = Lm
            else:
                np.take(means, Lm, axis=0, out=Lb[a:a + c])
            Yb[a:a + c], Ab[a:a + c] = Y, 1.0
        if self.bearing_weight != "landmark_inflated":
            St = None                       # every chunk reads the one constant S^T block
        else:
            St = np.empty((cap, 2, 2))                     # S^T: column-major 2x2 blocks
            St[:] = np.eye(2)
        if St is not None and sum(counts):
            rows = np.concatenate([a + np.arange(c) for a, c in zip(first, counts)])
            t_of = np.repeat(np.arange(W), counts)
            St[rows] = np.swapaxes(self._weights(Z0[t_of], Lb[rows],
                                                 np.concatenate([f[2] for f in frames])), 1, 2)
        # seg sums the chunks' Gauss-Newton blocks into their window states.
        seg = np.zeros((W, n_chunks))
        seg[state_of, np.arange(n_chunks)] = 1.0
        JtJ = np.empty((n_chunks, 9))
        Jtr = np.empty((n_chunks, 3))
        cost_c = np.empty(n_chunks)
        Zc = np.empty((W, 3))                   # the linearisation point the chunks read
        shares = self._shares(plan)
        jobs = self._jobs(shares, plan, Zc, Lb, Yb, Ab, St, JtJ, Jtr, cost_c)
        return self._gauss_newton(Z0, z_prior, P_prior, U, seg, Zc, JtJ, Jtr, cost_c,
                                  lambda it: self._evaluate(jobs, plan, Zc, Lb, Yb, Ab, St, JtJ,
                                                            Jtr, cost_c))

    def _gauss_newton(self, Z0, z_prior, P_prior, U, seg, Zc, JtJ, Jtr, cost_c, evaluate):
        """``iterations`` Gauss-Newton steps of (P_k,z): ``evaluate(it)`` writes the chunks'
        J^T J, J^T r and cost at the point in Zc; seg (W, chunks) sums them per state."""
        W = Z0.shape[0]
        I_prior = np.linalg.inv(P_prior)
        I_prior = 0.5 * (I_prior + I_prior.T)
        H0 = self._inertial_hessian(W).copy()
        H0[:3, :3] += I_prior
        diag = np.arange(W)
        Z = np.array(Z0, dtype=float)
        cost = np.nan
        for it in range(self.iterations):
            Zc[:] = Z
            evaluate(it)
            # column-major 3x3 per chunk -> row-major per state
            blocks = (seg @ JtJ).reshape(W, 3, 3).transpose(0, 2, 1)
            g = seg @ Jtr
            H = H0.copy()
            H.reshape(W, 3, W, 3)[diag, :, diag, :] += blocks
            # prior and inertial residuals: gradient J^T r in the same sign convention
            e0 = Z[0] - z_prior
            g[0] += I_prior @ e0
            d = Z[1:] - Z[:-1] - U
            gd = d @ self.I_in.T
            g[1:] += gd
            g[:-1] -= gd
            cost = float(np.sum(cost_c)) + float(e0 @ I_prior @ e0) + float(np.sum(gd * d))
            Z = Z + np.linalg.solve(H, -g.reshape(-1)).reshape(W, 3)
        return Z, cost

    def _solve_laid_out_in_c(self, Z0, z_prior, P_prior, U, frames, means, frame_table, plan,
                             alongside=None):
        """:meth:`solve` with each share laying out its chunks in C (``state_rows``) before
        its first evaluation, into chunk arrays and with job tables kept between solves (per
        chunk plan): a solve writes the frame table and the head, then iterates."""
        if not (means.dtype == np.float64 and means.flags.c_contiguous
                and means.shape[1:] == (2,)):
            raise ValueError("means must be a C-contiguous float array")
        keep = None
        if frame_table is None:
            frame_table, keep = layout_kernels.frame_table([(f[0], f[1]) for f in frames])
        W = Z0.shape[0]
        tables = self._tables_for(W, plan)
        self._frames[:W] = frame_table
        self._head[:] = (self._frames.ctypes.data, W, means.ctypes.data, means.shape[0])
        seg, first_jobs, jobs, n_chunks, _alive = tables
        JtJ, Jtr, cost_c = (x[:n_chunks] for x in self._sums)
        Zc = self._Zc[:W]

        gaps = alongside if alongside is not None and len(jobs) > 1 else []

        def evaluate(it):
            self._pool.run_jobs(first_jobs if it == 0 else jobs)
            if gaps and self._pool.start_jobs(gaps[0]):   # runs during this step's numpy
                del gaps[0]

        try:
            out = self._gauss_newton(Z0, z_prior, P_prior, U, seg, Zc, JtJ, Jtr, cost_c,
                                     evaluate)
        finally:
            self._pool.finish_jobs()       # nothing of it still runs when this returns
        del keep                            # the frames' arrays were read (run_jobs returned)
        return out

    def _tables_for(self, W: int, plan) -> tuple:
        """(seg, the first iteration's jobs (layout and evaluation), the other iterations'
        jobs, chunks) of a chunk plan, cached per (W, plan); the chunk arrays they address
        are kept (grown by doubling, which drops the cache)."""
        key = (W, tuple(plan))
        got = self._cache.get(key)
        if got is not None:
            return got
        n_chunks = len(plan)
        cap = plan[-1][1] + plan[-1][2]
        if self._rows_cap < cap or self._sums[0].shape[0] < n_chunks or self._Zc.shape[0] < W \
                or kept_too_large(self._rows_cap, cap):
            self._rows_cap = max(cap, min(2 * self._rows_cap, 4 * cap))
            self._buffers = (np.empty((self._rows_cap, 2)), np.empty((self._rows_cap, 2)),
                             np.empty(self._rows_cap))
            n = max(n_chunks, 2 * self._sums[0].shape[0])
            self._sums = (np.empty((n, 9)), np.empty((n, 3)), np.empty(n))
            w = max(W, 2 * self._Zc.shape[0])
            self._Zc, self._frames = np.empty((w, 3)), np.zeros((w, layout_kernels.F_WORDS),
                                                                 np.int64)
            self._cache.clear()
        if len(self._cache) >= 64:
            self._cache.clear()
        Lb, Yb, Ab = self._buffers
        JtJ, Jtr, cost_c = (x[:n_chunks] for x in self._sums)
        seg = np.zeros((W, n_chunks))
        seg[[c[0] for c in plan], np.arange(n_chunks)] = 1.0
        shares = self._shares(plan)
        jobs = self._jobs(shares, plan, self._Zc, Lb, Yb, Ab, None, JtJ, Jtr, cost_c)
        # per chunk (state t, first row within its frame, size): a state's chunks follow
        # each other, so the first row is where its first chunk starts
        starts = {}
        par = np.array([(t, r - starts.setdefault(t, r), size) for t, r, size in plan],
                       dtype=np.int64)
        r = np.array([c[1] for c in plan], dtype=np.int64)
        ins = np.stack([np.full(n_chunks, self._head.ctypes.data, np.int64),
                        par.ctypes.data + 24 * np.arange(n_chunks)], 1)
        outs = np.stack([Lb.ctypes.data + 16 * r, Yb.ctypes.data + 16 * r,
                         Ab.ctypes.data + 8 * r], 1)
        layout = [[(self._kernels.state_rows, ins[sh.start:sh.stop], outs[sh.start:sh.stop])]
                  for sh in shares]
        first_jobs = [JobList(lay + run) for lay, run in zip(layout, jobs)]
        jobs = [JobList(run) for run in jobs]
        got = self._cache[key] = (seg, first_jobs, jobs, n_chunks, (par, ins, outs))
        return got

    def _shares(self, plan) -> list:
        """Contiguous runs of chunk indices, one per worker, balanced by rows (one run below
        PARALLEL_MIN_ROWS rows)."""
        n = len(plan)
        total = plan[-1][1] + plan[-1][2] if plan else 0
        if not self._pool.parallel or total < PARALLEL_MIN_ROWS:
            return [range(n)]
        cuts = [0]
        for w in range(1, self.workers):
            target = total * w / self.workers
            cuts.append(next((i for i, c in enumerate(plan) if c[1] >= target), n))
        cuts.append(n)
        return [range(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]

    def _jobs(self, shares, plan, Zc, Lb, Yb, Ab, St, JtJ, Jtr, cost_c):
        """Per share, the compiled calls of its chunks (``WorkerPool.run_jobs``): runs of one
        chunk size, each one compiled loop over the chunks' input / output addresses. Built
        once per solve: every iteration reads the same arrays (None without a compiler)."""
        if not self._native or not plan:
            return None
        z0, l0, y0, a0 = (x.ctypes.data for x in (Zc, Lb, Yb, Ab))
        o0, o1, o2 = (x.ctypes.data for x in (JtJ, Jtr, cost_c))
        t, r, sizes = np.array(plan, dtype=np.int64).T       # per chunk: state, row, size
        c = np.arange(len(plan), dtype=np.int64)
        # addresses of each chunk's inputs and outputs (8-byte doubles, C order)
        s_at = np.full(len(plan), self._S_const.ctypes.data, np.int64) if St is None \
            else St.ctypes.data + 32 * r
        chunk = self._chunk_const if St is None else self._chunk
        ins = np.stack([z0 + 24 * t, l0 + 16 * r, y0 + 16 * r, a0 + 8 * r, s_at], 1)
        outs = np.stack([o0 + 72 * c, o1 + 24 * c, o2 + 8 * c], 1)
        size = sizes.tolist()

        def runs(share):
            out, a, end = [], share.start, share.stop
            while a < end:
                b = a + 1
                while b < end and size[b] == size[a]:
                    b += 1
                out.append((chunk[size[a]], ins[a:b], outs[a:b]))
                a = b
            return out

        return [runs(share) for share in shares]

    def _evaluate(self, jobs, plan, Zc, Lb, Yb, Ab, St, JtJ, Jtr, cost_c):
        """Each chunk's summed J^T J, J^T r and cost into row c of JtJ, Jtr, cost_c."""
        if not self._native:                              # no compiler: CasADi's own call
            for c, (t, r, size) in enumerate(plan):
                rows = slice(r, r + size)
                # C-order rows are the column-major layout of the mapped inputs
                S = self._St_const[:size] if St is None else St[rows]
                a, b, e = self._chunk[size](Zc[t], Lb[rows].ravel(), Yb[rows].ravel(),
                                            Ab[rows], S.ravel())
                JtJ[c], Jtr[c], cost_c[c] = a.ravel(order="F"), b.ravel(), e.item()
            return
        if jobs:
            self._pool.run_jobs(jobs)
