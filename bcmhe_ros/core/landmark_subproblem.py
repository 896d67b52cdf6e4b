"""The per-landmark subproblem (P_k,l,j) of section IV-A and its parallel dispatch.

    min_p ||p - l_hat_{k-N}||^2_{Pi_jj,k-N^-1} + sum_l a_l ||y_l - h(z_hat_l, p)||^2_{R_vis^-1}

is solved with a fixed number of Gauss-Newton iterations (Algorithm 1: "a fixed number of
iterations"), warm-started at the latest estimate. The iterations are unrolled into one
CasADi SX function whose Jacobian dh/dl comes from CasADi's AD; it is mapped over a fixed
batch of ``chunk`` landmarks. The work split is planned by ``plan_chunks`` (pure); the
inputs are laid out once, and each worker's chunks are compiled C run in one loop without
the GIL (``WorkerPool.run_jobs``), so the shares really run in parallel. Every landmark is
computed by the same scalar code whatever chunk it lands in, so results are bit-identical
for any number of workers.
"""
from __future__ import annotations


import casadi as ca
import numpy as np

from . import layout_kernels
from .casadi_eval import NativeFunction, built_under_lock
from .models import bearing
from .worker_pool import JobList, WorkerPool, kept_too_large


@built_under_lock
def build_landmark_solver(window: int, iterations: int, max_step: float) -> ca.Function:
    """One landmark's unrolled, monotone Gauss-Newton solve of (P_k,l,j) for a window of W states.

    Inputs: p0 (2) warm start, prior mean (2), prior information Pi^-1 (2x2),
    Z (3xW) window states, Y (2xW) bearings, A (1xW) data association a_l, R_vis^-1 (2x2).
    Output: p* (2) after the fixed number of iterations.
    """
    p0 = ca.SX.sym("p0", 2)
    pm = ca.SX.sym("prior_mean", 2)
    Pinv = ca.SX.sym("prior_info", 2, 2)
    Z = ca.SX.sym("Z", 3, window)
    Y = ca.SX.sym("Y", 2, window)
    A = ca.SX.sym("A", 1, window)
    Rinv = ca.SX.sym("Rinv", 2, 2)

    ps = ca.SX.sym("p", 2)
    H = Pinv
    g = Pinv @ (ps - pm)
    cost = (ps - pm).T @ Pinv @ (ps - pm)
    for w in range(window):
        hw = bearing(Z[:, w], ps)
        Jw = ca.jacobian(hw, ps)          # dh/dl by CasADi AD
        rw = Y[:, w] - hw
        seen = A[0, w] > 0.5
        # if_else keeps an unseen slot (padding, or p on top of the robot) out of the sum.
        H = H + ca.if_else(seen, Jw.T @ Rinv @ Jw, ca.SX.zeros(2, 2))
        g = g - ca.if_else(seen, Jw.T @ Rinv @ rw, ca.SX.zeros(2, 1))
        cost = cost + ca.if_else(seen, rw.T @ Rinv @ rw, 0)
    terms = ca.Function("gauss_newton_terms", [ps, pm, Pinv, Z, Y, A, Rinv], [H, g, cost])

    cost_only = ca.Function("cost", [ps, pm, Pinv, Z, Y, A, Rinv], [cost])

    # Gauss-Newton with a monotone step choice: of the steps {1, 1/2} x dp (dp capped at
    # max_step) take the one of least cost, or stay if neither decreases it. Plain GN can
    # oscillate on these large-residual problems; this keeps every iteration a descent.
    p = p0
    for _ in range(iterations):
        H, g, c0 = terms(p, pm, Pinv, Z, Y, A, Rinv)
        dp = -ca.solve(H, g)
        dp = dp * ca.fmin(1.0, max_step / (ca.norm_2(dp) + 1e-300))
        best_p, best_c = p, c0
        for alpha in (0.5, 1.0):
            cand = p + alpha * dp
            c = cost_only(cand, pm, Pinv, Z, Y, A, Rinv)
            better = c < best_c
            best_p = ca.if_else(better, cand, best_p)
            best_c = ca.if_else(better, c, best_c)
        p = best_p
    return ca.Function("landmark_subproblem", [p0, pm, Pinv, Z, Y, A, Rinv], [p],
                       ["p0", "prior_mean", "prior_info", "Z", "Y", "A", "Rinv"], ["p"])


CHUNK_SIZES = (8, 16, 32, 64, 128, 256)
"""Compiled batch sizes (a serial map compiles to a loop: the code size does not grow with
them). Each worker's share of a tick's landmarks is cut into chunks of the largest size, the
rest goes to the smallest size that holds it (padded with trivial problems)."""


PARALLEL_MIN = 128
"""Below this many landmarks in a tick one thread does them all: handing work to the pool
costs more than it saves. Measured with the pool threads running their shares in C
(``WorkerPool.run_jobs``), 300 solves of one synthetic tick, 1 / 2 workers: 64 landmarks
0.128 / 0.127 ms, 128: 0.219 / 0.189, 192: 0.389 / 0.308, 256: 0.445 / 0.388 ms."""


def plan_chunks(L: int, workers: int, sizes=CHUNK_SIZES, parallel_min: int = None):
    """How the landmark stage splits L landmark subproblems: one contiguous share per worker
    (one share below ``parallel_min``),
    each cut into chunks of the largest compiled size, the rest of a share in the smallest
    size that holds it (padded).

    Returns (groups, Lp): one list per share of chunks (row in the padded arrays, padded size,
    first landmark, landmarks in it), and the padded total. Pure: no arrays, no threads.
    """
    parallel_min = PARALLEL_MIN if parallel_min is None else parallel_min
    chunk = max(sizes)
    share = L if L < parallel_min else -(-L // workers)
    groups, Lp = [], 0
    for first in range(0, L, share):
        n, group = min(share, L - first), []
        while n > 0:
            size = chunk if n >= chunk else min(c for c in sizes if c >= n)
            k = min(n, size)
            group.append((Lp, size, first, k))
            Lp, first, n = Lp + size, first + k, n - k
        groups.append(group)
    return groups, Lp


class LandmarkStage:
    """Solves (P_k,l,j) for every landmark seen at tick k, chunk by chunk over a thread pool.

    One solver is built for the full window of N+1 states (compiled to C when possible); a
    shorter window (k < N) is padded with unseen slots, which add exact zeros, so the result
    equals that of a solver built for the shorter window, bit for bit.
    """

    def __init__(self, iterations: int, max_step: float, chunk: int, workers: int,
                 window: int, compile_functions: bool = True,
                 pool: "WorkerPool | None" = None):
        self.iterations, self.max_step = int(iterations), float(max_step)
        self.sizes = tuple(n for n in CHUNK_SIZES if n <= max(int(chunk), CHUNK_SIZES[0]))
        self.workers, self.window = int(workers), int(window)
        single = build_landmark_solver(self.window, self.iterations, self.max_step)
        # Z (input 3) and Rinv (input 6) are shared by the whole chunk. Each chunk size is one
        # compiled function, called through ctypes so worker threads run in parallel.
        maps = [single.map(f"landmark_chunk_{n}", "serial", n, [3, 6], []) for n in self.sizes]
        self._mapped = dict(zip(self.sizes, NativeFunction.many(maps, compile_functions)))
        self._own_pool = pool is None           # a shared pool is closed by its owner
        self._pool = WorkerPool(self.workers, "bcmhe_landmark") if pool is None else pool
        native = isinstance(self._mapped[self.sizes[0]], NativeFunction)
        self._kernels = layout_kernels.kernels() if native else None
        # solve_rows: the chunk arrays, rows, window states, R^-1 and head, kept between ticks
        self._buffers = None
        self._rows = np.zeros(0, np.int64)
        self._Zc = np.empty((self.window, 3))
        self._Rc = np.empty((2, 2))
        self._head = np.zeros(layout_kernels.N_HEAD, np.int64)
        self._cache: dict = {}

    def solve(self, p0, prior_mean, prior_info, Z, Y, A, Rinv):
        """Solve L independent landmark subproblems over a window of W <= N+1 states.

        p0, prior_mean: (L, 2); prior_info: (L, 2, 2); Z: (3, W); Y: (L, W, 2); A: (L, W).
        Returns p* (L, 2).
        """
        L = p0.shape[0]
        if L == 0:
            return np.zeros((0, 2))
        Z, (groups, P0, PM, PI, YY, AA) = self._window(Z), self.laid_out(p0, prior_mean,
                                                                         prior_info, Y, A)
        Zc = np.ascontiguousarray(np.asarray(Z, dtype=float).T)   # (W, 3): column-major 3xW
        Rc = np.ascontiguousarray(np.asarray(Rinv, dtype=float).T)
        out = np.empty((P0.shape[0], 2))
        chunks = [c for group in groups for c in group]
        shares = [(g[0][0], g[0][2], sum(c[3] for c in g)) for g in groups]
        if not isinstance(self._mapped[self.sizes[0]], NativeFunction):
            for row, size, first, k in chunks:             # no compiler: CasADi's own call
                b = slice(row, row + size)
                self._mapped[size].call_into([P0[b], PM[b], PI[b], Zc, YY[b], AA[b], Rc],
                                             [out[b]])
        else:
            self._pool.run_jobs([self._jobs(group, P0, PM, PI, Zc, YY, AA, Rc, out)
                                 for group in groups])
        if len(shares) == 1 and shares[0][0] == 0:
            return out[:L]
        return np.concatenate([out[row:row + k] for row, _, k in shares])

    def _window(self, Z):
        """Z (3, w) padded to the solver's window: unseen slots at a copy of the last state."""
        W, w = self.window, Z.shape[1]
        if w > W:
            raise ValueError(f"window of {w} states, the solver was built for {W}")
        return Z if w == W else np.hstack([Z, np.repeat(Z[:, -1:], W - w, axis=1)])

    def laid_out(self, p0, prior_mean, prior_info, Y, A):
        """The padded chunk arrays of :meth:`solve`'s inputs (numpy): (groups, P0, PM, PI,
        YY, AA). Landmark-major C-order arrays: their memory is the column-major layout of
        the mapped inputs, so a chunk is a row slice handed to the compiled code without a
        copy. Padding rows: a unit prior and no measurement (trivial)."""
        L, W = p0.shape[0], self.window
        if Y.shape[1] < W:                 # window slots not seen (k < N)
            Y = np.concatenate([Y, np.zeros((L, W - Y.shape[1], 2))], axis=1)
            A = np.concatenate([A, np.zeros((L, W - A.shape[1]))], axis=1)
        # chunk = (row in the padded arrays, padded size, first landmark, landmarks in it)
        groups, Lp = plan_chunks(L, self.workers, self.sizes)
        P0 = np.zeros((Lp, 2))
        PM = np.zeros((Lp, 2))
        PI = np.empty((Lp, 2, 2))
        PI[:] = np.eye(2)
        YY = np.zeros((Lp, W, 2))
        AA = np.zeros((Lp, W))
        # a share's landmarks are contiguous in the padded arrays (only its last chunk is
        # padded): one copy per share and array
        for g in groups:
            a, first = g[0][0], g[0][2]
            k = sum(c[3] for c in g)
            e, f = a + k, first + k
            P0[a:e], PM[a:e] = p0[first:f], prior_mean[first:f]
            PI[a:e] = np.swapaxes(prior_info[first:f], 1, 2)       # column-major blocks
            YY[a:e], AA[a:e] = Y[first:f], A[first:f]
        return groups, P0, PM, PI, YY, AA

    @property
    def lays_out_in_c(self) -> bool:
        """Whether :meth:`solve_rows` can run (compiled chunks and ``layout_kernels``)."""
        return self._kernels is not None

    def solve_rows(self, rows, means, sources, Z, Rinv, layout_only: bool = False):
        """(P_k,l,j) of the landmarks at map rows ``rows`` (L,), each share laid out and
        written back into ``means`` (the map's l_hat, updated in place) by its own thread in
        C (``core.layout_kernels``): the same inputs and results as :meth:`solve`, bit for
        bit. ``sources``: what the layout reads (``LandmarkSources``); Z: (3, w) window
        states, w <= the solver's window. ``layout_only``: lay out, do not solve, and return
        :meth:`laid_out`'s arrays (for tests).

        The chunk arrays and the jobs' address tables are kept from tick to tick (the tables
        per number of landmarks: they depend on it and on the arrays' addresses only), so a
        tick writes the rows, the window states and the head, and runs the jobs."""
        L = rows.shape[0]
        if L == 0:
            return
        if not (means.flags.c_contiguous and means.dtype == np.float64
                and means.shape[1:] == (2,)):
            raise ValueError("means must be a C-contiguous (n, 2) float array")
        W, Z = self.window, self._window(Z)
        if W < sources.n_frames:
            raise ValueError(f"{sources.n_frames} window frames for a window of {W}")
        tables = self._tables_for(L, means, layout_only)
        self._rows[:L] = rows
        self._Zc[:] = np.asarray(Z, dtype=float).T
        self._Rc[:] = np.asarray(Rinv, dtype=float).T
        self._head[:] = sources.with_rows(self._rows)
        self._pool.run_jobs(tables[1])
        if layout_only:
            Lp = tables[0][1]
            return (tables[0][0],) + tuple(a[:Lp].copy() for a in self._buffers[:5])

    def _tables_for(self, L: int, means, layout_only: bool):
        """((groups, Lp), per share its jobs) for L landmarks: cached per (L, l_hat's
        address), rebuilt when the chunk arrays grow."""
        key = (L, means.ctypes.data, layout_only)
        got = self._cache.get(key)
        if got is not None:
            return got
        groups, Lp = plan_chunks(L, self.workers, self.sizes)
        W = self.window
        have = 0 if self._buffers is None else self._buffers[0].shape[0]
        if have < Lp or self._rows.size < L or kept_too_large(have, Lp):
            cap = max(Lp, min(2 * have, 4 * Lp))
            self._buffers = (np.empty((cap, 2)), np.empty((cap, 2)), np.empty((cap, 2, 2)),
                             np.empty((cap, W, 2)), np.empty((cap, W)), np.empty((cap, 2)))
            self._rows = np.zeros(cap, np.int64)
            self._cache.clear()
        if len(self._cache) >= 64:
            self._cache.clear()
        P0, PM, PI, YY, AA, out = self._buffers
        kn, keep, shares = self._kernels, [], []
        for group in groups:
            row, first = group[0][0], group[0][2]
            k = sum(c[3] for c in group)
            padded = sum(c[1] for c in group)
            par = np.array([first, k, padded, W], dtype=np.int64)
            back = np.array([first, k, 2], dtype=np.int64)
            at = [x.ctypes.data + x.strides[0] * row for x in (P0, PM, PI, YY, AA, out)]
            lay_in = np.array([[self._head.ctypes.data, par.ctypes.data]], dtype=np.int64)
            lay_out = np.array([at[:5]], dtype=np.int64)
            wb_in = np.array([[self._rows.ctypes.data, back.ctypes.data, at[5]]], np.int64)
            wb_out = np.array([[means.ctypes.data]], dtype=np.int64)
            keep += [par, back]
            shares.append(JobList([(kn.landmark_inputs, lay_in, lay_out)] + (
                [] if layout_only else
                self._jobs(group, P0, PM, PI, self._Zc, YY, AA, self._Rc, out)
                + [(kn.scatter_rows, wb_in, wb_out)])))
        got = self._cache[key] = ((groups, Lp), shares, keep)
        return got

    def _jobs(self, group, P0, PM, PI, Zc, YY, AA, Rc, out) -> list:
        """The compiled calls of one share: its runs of chunks of one size, each run one job
        (``WorkerPool.run_jobs``) with the input / output addresses of its chunks."""
        rows = np.array([c[0] for c in group], dtype=np.int64)
        sizes = [c[1] for c in group]
        per_row = [(x.ctypes.data, x.strides[0]) for x in (P0, PM, PI)]
        ins = np.stack([b + s * rows for b, s in per_row]
                       + [np.full(rows.size, Zc.ctypes.data, np.int64)]
                       + [b + s * rows for b, s in ((YY.ctypes.data, YY.strides[0]),
                                                    (AA.ctypes.data, AA.strides[0]))]
                       + [np.full(rows.size, Rc.ctypes.data, np.int64)], 1)
        outs = (out.ctypes.data + out.strides[0] * rows)[:, None]
        jobs, a = [], 0
        while a < len(group):
            b = a + 1
            while b < len(group) and sizes[b] == sizes[a]:
                b += 1
            jobs.append((self._mapped[sizes[a]], ins[a:b], np.ascontiguousarray(outs[a:b])))
            a = b
        return jobs

    def close(self):
        if self._own_pool:
            self._pool.close()
