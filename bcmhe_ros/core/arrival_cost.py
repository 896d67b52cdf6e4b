"""The distributed block-diagonal EKF that gives the arrival-cost weights (section IV-C).

Pi is kept block diagonal: one 3x3 state block Pi_zz and one 2x2 block Pi_jj per landmark.
One call advances it from tick k-1 to tick k:

1. block-coordinate prediction of Pi_zz through the m odometry sub-steps (landmark blocks
   unchanged), Models.predict (docs/design.md T1-T2);
2. landmark correction ``eq:dist_param_update_1``-``eq:dist_param_update_2`` of every
   landmark seen at k, with S_j = H_j Pi_jj H_j^T + R_vis + H_z Pi+_zz H_z^T (T3);
3. state correction with the landmarks just corrected, over the landmarks seen at k only
   (T4-T5). S is block diagonal, so the update is written in information form
   Pi_zz = (Pi+^-1 + sum_j H_z,j^T S_j^-1 H_z,j)^-1, algebraically equal to the paper's
   Pi+ - K_z H_z Pi+ but O(M) instead of a 2M x 2M inverse.

Landmark covariances use the Joseph form (I-KH) P (I-KH)^T + K R' K^T: equal to the
paper's P - K H P for the optimal gain and it keeps every block symmetric positive definite.

Steps 2 and 3 are per landmark: each is one compiled CasADi function (H_z, H_l by AD) over
chunks of ``CHUNK`` landmarks, called through ctypes (the GIL is released) and spread over a
thread pool; the state correction's information terms are summed per chunk, then over the
chunks in order, so the result does not depend on the number of workers.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import layout_kernels
from .casadi_eval import NativeFunction, built_under_lock
from .models import Models, bearing
from .worker_pool import JobList, WorkerPool, kept_too_large

CHUNK = 512
"""Landmarks per compiled call (fixed: the reduction order must not depend on the workers)."""
PARALLEL_MIN_CHUNKS = 2
"""Below this many chunks one thread does them all. With the pool threads running their
chunks in C (``WorkerPool.run_jobs``), both corrections of 1,000 landmarks (2 chunks) took
0.295 ms on one worker and 0.254 ms on two, 3,000: 0.493 / 0.361 ms (300 calls each). With
the Python hand-off before, 2 workers were slower at 1,000 seen (0.26 -> 0.33 ms)."""


def _sym(P):
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _inv2(S):
    """Inverse of a 2x2 CasADi matrix (adjugate over determinant)."""
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    return ca.vertcat(ca.horzcat(S[1, 1], -S[0, 1]), ca.horzcat(-S[1, 0], S[0, 0])) / det


@built_under_lock
def build_corrections():
    """The two per-landmark corrections as CasADi functions (H_z, H_l from AD of eq:bearing):

    ``landmark_correction(z, P+, R, l, P_ll) -> P_jj`` (eq:dist_param_update_2, Joseph form);
    ``state_information(z, R, l, P_ll, a) -> H_z^T (R + H_l P_ll H_l^T)^-1 H_z`` (a = 0: zero).
    """
    z, l = ca.SX.sym("z", 3), ca.SX.sym("l", 2)
    Pp, R, P = ca.SX.sym("Pp", 3, 3), ca.SX.sym("R", 2, 2), ca.SX.sym("P", 2, 2)
    a = ca.SX.sym("a", 1)
    h = bearing(z, l)
    Hz, Hl = ca.jacobian(h, z), ca.jacobian(h, l)
    Rp = R + Hz @ Pp @ Hz.T
    K = P @ Hl.T @ _inv2(Hl @ P @ Hl.T + Rp)
    IKH = ca.SX.eye(2) - K @ Hl
    Pn = IKH @ P @ IKH.T + K @ Rp @ K.T
    Pn = 0.5 * (Pn + Pn.T)
    info = Hz.T @ _inv2(R + Hl @ P @ Hl.T) @ Hz
    return (ca.Function("landmark_correction", [z, Pp, R, l, P], [Pn]),
            ca.Function("state_information", [z, R, l, P, a],
                        [ca.if_else(a > 0.5, info, ca.SX.zeros(3, 3))]))


class ArrivalCost:
    """The block-diagonal EKF covariance recursion (means come from the MHE, not the EKF)."""

    def __init__(self, models: Models, R_vis: np.ndarray, Q_odo: np.ndarray,
                 compile_functions: bool = True, workers: int = 1,
                 pool: "WorkerPool | None" = None):
        self.models = models
        self.R_vis = np.asarray(R_vis, float)
        self.Q_odo = np.asarray(Q_odo, float)
        landmark, state = build_corrections()
        # z, P+ and R shared by a chunk; the state information summed over it
        self._landmark, self._state = NativeFunction.many(
            [landmark.map(f"landmark_correction_{CHUNK}", "serial", CHUNK, [0, 1, 2], []),
             state.map(f"state_information_{CHUNK}", "serial", CHUNK, [0, 1], [0])],
            compile_functions)
        self._native = isinstance(self._landmark, NativeFunction)
        self._kernels = layout_kernels.kernels() if self._native else None
        self.workers = int(workers)
        self._own_pool = pool is None           # a shared pool is closed by its owner
        self._pool = WorkerPool(self.workers, "bcmhe_arrival") if pool is None else pool
        # correct_rows: chunk arrays, z^+, Pi^+ (column-major), R (column-major) kept between
        # ticks, and its job tables per number of rows (``_tables_for``)
        self._buffers = None
        self._z, self._Pp = np.empty(3), np.empty((3, 3))
        self._R = np.ascontiguousarray(self.R_vis.T)
        self._cache: dict = {}

    def close(self):
        if self._own_pool:
            self._pool.close()

    def _chunks(self, f, shared, rows_in, outs):
        """Evaluate f chunk by chunk: shared inputs (C-contiguous, column-major layout),
        per-landmark inputs (n_pad, ...) and outputs (n_chunks or n_pad, ...) row-sliced."""
        n_chunks = rows_in[0].shape[0] // CHUNK
        if not self._native:
            for c in range(n_chunks):
                r = slice(c * CHUNK, (c + 1) * CHUNK)
                res = f(*(x.ravel() for x in shared), *(x[r].ravel() for x in rows_in))
                for o, v in zip(outs, res):
                    step = o.shape[0] // n_chunks
                    o[c * step:(c + 1) * step] = v.ravel(order="F").reshape(o[:step].shape)
            return
        c = np.arange(n_chunks, dtype=np.int64)
        # per chunk, the addresses of its inputs and outputs (shared inputs: the same)
        ins = np.stack([np.full(n_chunks, x.ctypes.data, np.int64) for x in shared]
                       + [x.ctypes.data + x.strides[0] * CHUNK * c for x in rows_in], 1)
        outs = np.stack([o.ctypes.data + o.strides[0] * (o.shape[0] // n_chunks) * c
                         for o in outs], 1)
        if not self._pool.parallel or n_chunks < PARALLEL_MIN_CHUNKS:
            f.call_many(ins, outs)
        else:
            step = -(-n_chunks // self.workers)
            self._pool.run_jobs([[(f, ins[a:a + step], outs[a:a + step])]
                                 for a in range(0, n_chunks, step)])

    @staticmethod
    def _padded(L, P_ll):
        """Rows padded to a multiple of CHUNK (a unit block far from any pose: finite, and
        masked out where it would be summed); P_ll as column-major 2x2 blocks (= P_ll^T)."""
        n = L.shape[0]
        n_pad = -(-n // CHUNK) * CHUNK
        Lp = np.zeros((n_pad, 2))
        Lp[:n] = L
        Lp[n:] = 1e6
        Pt = np.empty((n_pad, 2, 2))
        Pt[:n] = np.swapaxes(P_ll, 1, 2)
        Pt[n:] = np.eye(2)
        return Lp, Pt

    @property
    def lays_out_in_c(self) -> bool:
        """Whether :meth:`correct_rows` can run (compiled corrections, ``layout_kernels``)."""
        return self._kernels is not None

    def correct_rows(self, z_plus, P_plus, rows, l_before, means, covs, state: bool = True):
        """Steps 2 and 3 for the landmarks at map rows ``rows`` (n,), as
        :meth:`correct_landmarks` then :meth:`correct_state` (at their corrected blocks and
        ``means[rows]``) give them, bit for bit; each share of chunks lays out its rows,
        corrects them and writes its Pi_jj,k into ``covs`` (the map's, updated in place) in C
        (``core.layout_kernels``). Returns Pi_zz,k, or None without ``state``."""
        corrections = self.prepare_rows(z_plus, P_plus, rows, l_before, means, covs, state)
        corrections.run()
        return corrections.result()

    def prepare_rows(self, z_plus, P_plus, rows, l_before, means, covs,
                     state: bool = True) -> "Corrections":
        """:meth:`correct_rows` laid out, not run: its chunks' jobs, to run now or some of
        them earlier, alongside other work (``Corrections``). Reads z_plus, P_plus, rows and
        l_before now; means and covs when the jobs run."""
        n = rows.shape[0]
        if n == 0:
            return Corrections(self, None, P_plus, state)
        for a, shape in ((means, (2,)), (covs, (2, 2))):
            if not (a.dtype == np.float64 and a.flags.c_contiguous and a.shape[1:] == shape):
                raise ValueError("means and covs must be the map's C-contiguous float arrays")
        entry = self._tables_for(n, means, covs, state)
        par, rows_b, lb_b, A, z, Pp = entry["keep"][:6]
        par[:, 2] = par[:, 6] = covs.shape[0]         # n_map, for the kernels' row checks
        rows_b[:n] = rows
        lb_b[:n] = l_before
        A[:n], A[n:] = 1.0, 0.0
        z[:] = z_plus
        Pp[:] = np.asarray(P_plus, float).T
        return Corrections(self, entry, P_plus, state)

    def _rest(self, entry, first: int) -> list:
        """The shares of chunks first .. over the workers (cached in the entry)."""
        got = entry["rest"].get(first)
        if got is None:
            n_chunks = len(entry["chunks"])
            left = n_chunks - first
            if not self._pool.parallel or left < PARALLEL_MIN_CHUNKS:
                cuts = [first, n_chunks]
            else:
                step = -(-left // self.workers)
                cuts = list(range(first, n_chunks, step)) + [n_chunks]
            got = entry["rest"][first] = [
                JobList([job for c in range(a, b) for job in entry["chunks"][c]])
                for a, b in zip(cuts[:-1], cuts[1:])]
        return got

    def _tables_for(self, n: int, means, covs, state: bool) -> tuple:
        """{chunks: per chunk its jobs, rest: shares of the chunks from a first one, sums: the
        chunks' state sums, keep: what the jobs read} of :meth:`correct_rows` for n rows:
        cached per (n, the map arrays' addresses, state), with the chunk arrays kept (grown
        by doubling, which drops the cache)."""
        key = (n, means.ctypes.data, covs.ctypes.data, state)
        got = self._cache.get(key)
        if got is not None:
            return got
        n_chunks = -(-n // CHUNK)
        n_pad = n_chunks * CHUNK
        have = 0 if self._buffers is None else self._buffers[0].shape[0]
        if have < n_pad or kept_too_large(have, n_pad):
            cap = max(n_pad, min(2 * have, 4 * n_pad))
            self._buffers = (np.empty((cap, 2)), np.empty((cap, 2, 2)), np.empty((cap, 2, 2)),
                             np.empty((cap, 2)), np.zeros(cap), np.empty((cap // CHUNK, 3, 3)),
                             np.zeros(cap, np.int64), np.empty((cap, 2)))
            self._cache.clear()
        if len(self._cache) >= 64:
            self._cache.clear()
        Lp, Pt, out, L2, A, sums, rows, l_before = self._buffers
        A, sums = A[:n_pad], sums[:n_chunks]
        z, Pp, R = self._z, self._Pp, self._R
        kn = self._kernels
        # per chunk: the kernels' parameters (arrival_rows from l_before, from the map's
        # l_hat; scatter_rows; n_map is written per call), then the address tables of its
        # five calls
        par = np.array([[min(CHUNK, n - CHUNK * c), CHUNK, 0, 0,
                         min(CHUNK, n - CHUNK * c), CHUNK, 0, 1,
                         CHUNK * c, min(CHUNK, n - CHUNK * c), 4] for c in range(n_chunks)],
                       dtype=np.int64)
        ad = [x.ctypes.data for x in (rows, l_before, covs, means, Lp, Pt, out, L2, A, sums,
                                      z, Pp, R, par)]
        rows_a, lb_a, covs_a, means_a, Lp_a, Pt_a, out_a, L2_a, A_a, sums_a, z_a, Pp_a, R_a, \
            par_a = ad
        tables = [[] for _ in range(10)]
        for c in range(n_chunks):
            o2, o4, pc = 16 * CHUNK * c, 32 * CHUNK * c, par_a + 88 * c
            for t, row in zip(tables, (
                    [rows_a + 8 * CHUNK * c, pc, lb_a + o2, covs_a], [Lp_a + o2, Pt_a + o4],
                    [z_a, Pp_a, R_a, Lp_a + o2, Pt_a + o4], [out_a + o4],
                    [rows_a, pc + 64, out_a + o4], [covs_a],
                    [rows_a + 8 * CHUNK * c, pc + 32, means_a, 0], [L2_a + o2, 0],
                    [z_a, R_a, L2_a + o2, out_a + o4, A_a + 8 * CHUNK * c],
                    [sums_a + 72 * c])):
                t.append(row)
        kernels = [kn.arrival_rows, self._landmark, kn.scatter_rows]
        if state:
            # the state correction reads each chunk's corrected blocks (``out``: symmetric,
            # so its column-major layout is itself; its padding rows are masked by A = 0)
            # and l_hat_k of the rows from the map
            kernels += [kn.arrival_rows, self._state]
        tables = [np.array(t, dtype=np.int64) for t in tables[:2 * len(kernels)]]
        parts = [(f, tables[2 * i], tables[2 * i + 1]) for i, f in enumerate(kernels)]
        # per chunk its five calls, in order (a chunk's calls read what the ones before wrote)
        chunks = [JobList([(f, i[c:c + 1], o[c:c + 1]) for f, i, o in parts])
                  for c in range(n_chunks)]
        got = self._cache[key] = {"chunks": chunks, "rest": {}, "sums": sums,
                                  "keep": (par, rows, l_before, A, z, Pp, tables)}
        return got

    def predict(self, z_hat, P_zz, W):
        """z^+_k and Pi^+_zz,k from z_hat_{k-1}, Pi_zz,k-1 and the m wheel-speed samples W (m,2)."""
        z_plus, P_plus = self.models.predict_np(z_hat, P_zz, W, self.Q_odo)
        return z_plus, _sym(P_plus)

    def correct_landmarks(self, z_plus, P_plus, L, P_ll):
        """Corrected landmark blocks Pi_jj,k for the seen landmarks at L (n,2) with blocks P_ll."""
        n = L.shape[0]
        if n == 0:
            return P_ll.copy()
        Lp, Pt = self._padded(np.asarray(L, float), np.asarray(P_ll, float))
        out = np.empty_like(Pt)                  # symmetric: column-major = row-major
        self._chunks(self._landmark, [np.ascontiguousarray(z_plus, float),
                                      np.ascontiguousarray(np.asarray(P_plus, float).T),
                                      np.ascontiguousarray(self.R_vis.T)], [Lp, Pt], [out])
        return out[:n]

    def correct_state(self, z_plus, P_plus, L, P_ll):
        """Corrected Pi_zz,k from Pi^+_zz with the seen landmarks at L (n,2), blocks P_ll."""
        n = L.shape[0]
        if n == 0:
            return P_plus.copy()
        Lp, Pt = self._padded(np.asarray(L, float), np.asarray(P_ll, float))
        A = np.zeros(Lp.shape[0])
        A[:n] = 1.0
        sums = np.empty((Lp.shape[0] // CHUNK, 3, 3))
        self._chunks(self._state, [np.ascontiguousarray(z_plus, float),
                                   np.ascontiguousarray(self.R_vis.T)], [Lp, Pt, A], [sums])
        info = np.linalg.inv(P_plus) + sums.sum(axis=0).T     # column-major blocks
        return _sym(np.linalg.inv(_sym(info)))


class Corrections:
    """One tick's arrival-cost corrections laid out by :meth:`ArrivalCost.prepare_rows`:
    ``chunks`` (a share of jobs per chunk of ``CHUNK`` rows, to run in order within a chunk,
    any chunk on any thread), ``run(first)`` runs chunks first .. over the workers, and
    ``result()`` after every chunk has run is Pi_zz,k (None without the state correction).
    Which thread ran a chunk changes nothing: each writes only its own rows and sums."""

    def __init__(self, cost: ArrivalCost, entry, P_plus, state: bool):
        self._cost, self._entry, self._P_plus, self._state = cost, entry, P_plus, state

    @property
    def chunks(self) -> list:
        return [] if self._entry is None else self._entry["chunks"]

    def run(self, first: int = 0):
        if self._entry is not None and first < len(self._entry["chunks"]):
            self._cost._pool.run_jobs(self._cost._rest(self._entry, first))

    def result(self):
        if not self._state:
            return None
        if self._entry is None:
            return self._P_plus.copy()
        info = np.linalg.inv(self._P_plus) + self._entry["sums"].sum(axis=0).T   # column-major
        return _sym(np.linalg.inv(_sym(info)))
