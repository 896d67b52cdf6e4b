"""The landmark subproblems of the anchored window, linearised, and their parallel evaluation.

In the anchored MHE (``core.anchored_mhe``) landmark j enters the window problem with

    ||S_C r_j(l_j, zeta_a, f)||^2 + sum_t a_t ||S_V (y_t - h(zeta_t, l_j))||^2

(its arrival cost, conditional on the window pose zeta_a it is anchored to and on a shared
3-vector f, the common factor of the landmarks' errors: r_j = l_j - l0_j - G_j (zeta_a -
z_hat_a) - B_j f to first order, written in the anchor's frame by ``prior_residual``; and its
bearings ``eq:bearing`` in the window). f is one more column of the state matrix Z (``core.conditional_prior``); so is the
drift delta of a re-entered landmark's old anchor pose, which takes the place of zeta_a. For fixed window states this is the landmark subproblem
(P_k,l,j); it couples landmark j to the states only through its own terms, so each landmark is
linearised independently. ``build_landmark_block`` returns its Gauss-Newton pieces (every
derivative from CasADi's AD): H_ll (2x2), g_l (2), H_zl (3W x 2), and its contribution to the
state subproblem's block-diagonal H_zz and gradient g_z, plus its cost.

``LandmarkBlocks`` evaluates them for all the window's landmarks through ctypes (the GIL is
released, so worker threads run in parallel): each whole block of ``BLOCK`` landmarks in one
compiled call, the last, partial block in chunks of ``CHUNK``. The per-call sums of the H_zz
blocks, g_z and cost are added in a fixed order (by block, then chunk), so the result is
bit-identical whatever the number of workers. With ``reduced=True`` the same workers also
eliminate their landmarks: M_j = H_ll,j^-1 and, summed per fixed block of ``BLOCK`` landmarks
(then over blocks in order), the Schur terms sum_j H_zl,j M_j H_zl,j^T and
sum_j H_zl,j M_j g_l,j that the reduced state system of the Gauss-Newton step needs.
"""
from __future__ import annotations


import casadi as ca
import numpy as np

from .batched import inv2, left2
from .casadi_eval import NativeFunction, built_under_lock
from .models import bearing
from .worker_pool import WorkerPool

CHUNK = 16
"""Landmarks per compiled call (fixed: the reduction order must not depend on the workers)."""
BLOCK_CHUNKS = 8
"""Chunks per unit of work (BLOCK = 128 landmarks): a worker takes whole blocks, and the
landmarks' Schur terms are summed per block (numpy, which releases the GIL), then over blocks in
order, so the sums do not depend on the number of workers."""
BLOCK = BLOCK_CHUNKS * CHUNK
PARALLEL_MIN_BLOCKS = 8
"""Below this many blocks (1024 landmarks) one thread does them all: measured on 2 cores
(``benchmark --dense``, README Speed), 2 workers were 0.84x at 300 seen, 1.10x at 1000."""


def prior_residual(l, zeta_a, l0, G, za, B, f, p0, anchor_frame: bool):
    """The arrival-cost residual of a landmark before whitening by S_C (works on CasADi and
    numpy values alike). d = zeta_a - z_a is the anchor's displacement from its linearisation
    value; the anchor pose itself is p0 + d (p0 = z_a, or for a re-entered landmark its old
    anchor's estimate with z_a = 0: d is then the shared drift).

    ``anchor_frame`` False: l - l0 - G d - B f, linear (the conditional as read off).
    True: R(-d_theta) (l - p0_xy - d_xy) - (l0 - p0_xy) - (G - G_rigid) d - B f, with
    G_rigid = [I, J (l0 - p0_xy)] the displacement of a point rigidly attached to the anchor:
    equal to the linear form to first order in d and in l - l0, but a rigid motion of the
    anchor and the landmark together leaves it unchanged exactly, whatever the linearisation
    point. The linear form charges such a motion as soon as the landmark has moved relative to
    its anchor since it was linearised (a depth corrected by parallax, typically): it then
    claims information on the global heading that no measurement gave, the inconsistency that
    first-estimate Jacobians address in EKF-SLAM (docs/design.md A8)."""
    d = zeta_a - za
    if not anchor_frame:
        return l - l0 - G @ d - B @ f
    sym = isinstance(l, (ca.SX, ca.MX))
    cos, sin = (ca.cos, ca.sin) if sym else (np.cos, np.sin)
    r0x, r0y = l0[0] - p0[0], l0[1] - p0[1]                       # l0 - x_a as linearised
    if sym:
        rel0 = ca.vertcat(r0x, r0y)
        G_rigid = ca.vertcat(ca.horzcat(1.0, 0.0, -r0y), ca.horzcat(0.0, 1.0, r0x))
    else:
        rel0 = np.array([r0x, r0y])
        G_rigid = np.array([[1.0, 0.0, -r0y], [0.0, 1.0, r0x]])
    c, s = cos(d[2]), sin(d[2])
    dx, dy = l[0] - p0[0] - d[0], l[1] - p0[1] - d[1]             # l - x_a now
    seen = ca.vertcat(c * dx + s * dy, -s * dx + c * dy) if sym else \
        np.array([c * dx + s * dy, -s * dx + c * dy])              # R(-d_theta) (l - x_a)
    return seen - rel0 - (G - G_rigid) @ d - B @ f


@built_under_lock
def build_landmark_block(W: int, anchor_frame: bool = True) -> ca.Function:
    """Gauss-Newton terms of one landmark over a window of W states (see module doc).

    Inputs: l (2), Z (3xW), Y (2xW), A (1xW) association, E (1xW) one-hot anchor, l0 (2),
    G (2x3), S_C (2x2) with S_C^T S_C = C^-1, z_a (3) the anchor's linearisation value,
    S_V (2x2) with S_V^T S_V = R_vis^-1, F (1xW) one-hot column of the common factor f,
    B (2x3) the landmark's loadings on it, p0 (3) the frame of the prior (``prior_residual``).
    Outputs: H_ll, g_l, H_zl (3W x 2), H_zz (3 x 3W: the W diagonal 3x3 blocks side by side),
    g_z (3W), cost.
    """
    l = ca.SX.sym("l", 2)
    Z = ca.SX.sym("Z", 3, W)
    Y = ca.SX.sym("Y", 2, W)
    A = ca.SX.sym("A", 1, W)
    E = ca.SX.sym("E", 1, W)
    l0 = ca.SX.sym("l0", 2)
    G = ca.SX.sym("G", 2, 3)
    SC = ca.SX.sym("S_C", 2, 2)
    za = ca.SX.sym("z_a", 3)
    SV = ca.SX.sym("S_V", 2, 2)
    F = ca.SX.sym("F", 1, W)
    B = ca.SX.sym("B", 2, 3)
    p0 = ca.SX.sym("p0", 3)
    residuals = [SC @ prior_residual(l, Z @ E.T, l0, G, za, B, Z @ F.T, p0, anchor_frame)]
    for t in range(W):
        # if_else keeps an unseen slot (padding: a state may coincide with l) out exactly
        residuals.append(ca.if_else(A[0, t] > 0.5, SV @ (Y[:, t] - bearing(Z[:, t], l)),
                                    ca.SX.zeros(2, 1)))
    r = ca.vertcat(*residuals)
    z = ca.vec(Z)
    J_l, J_z = ca.jacobian(r, l), ca.jacobian(r, z)
    H_zz = ca.horzcat(*[J_z[:, 3 * t:3 * t + 3].T @ J_z[:, 3 * t:3 * t + 3] for t in range(W)])
    outs = [J_l.T @ J_l, J_l.T @ r, J_z.T @ J_l, H_zz, J_z.T @ r, r.T @ r]
    return ca.Function("landmark_block", [l, Z, Y, A, E, l0, G, SC, za, SV, F, B, p0],
                       [ca.densify(o) for o in outs],
                       ["l", "Z", "Y", "A", "E", "l0", "G", "S_C", "z_a", "S_V", "F", "B",
                        "p0"],
                       ["H_ll", "g_l", "H_zl", "H_zz", "g_z", "cost"])


class LandmarkBlocks:
    """Evaluates ``build_landmark_block`` for L landmarks over a window of up to W_max states.

    A shorter window is padded with unseen slots (exact zeros) at copies of the last state.
    """

    def __init__(self, W_max: int, workers: int = 1, compile_functions: bool = True,
                 anchor_frame: bool = True):
        self.W = int(W_max)
        self.anchor_frame = bool(anchor_frame)
        single = build_landmark_block(self.W, self.anchor_frame)
        # Z (input 1) and S_V (input 9) are shared by the chunk; H_zz, g_z, cost are summed.
        mapped = single.map(f"landmark_block_chunk_{CHUNK}", "serial", CHUNK, [1, 9], [3, 4, 5])
        # a whole block in one compiled call (the Python between calls holds the GIL: per
        # chunk of 16 it was ~15 us against ~65 us of compiled work)
        whole = single.map(f"landmark_block_{BLOCK}", "serial", BLOCK, [1, 9], [3, 4, 5])
        self._chunk, self._block = NativeFunction.many([mapped, whole], compile_functions)
        self.workers = int(workers)
        self._pool = WorkerPool(self.workers, "bcmhe_window")

    def evaluate(self, Lx, Z, Y, A, E, l0, G, SC, za, SV, F, B, p0=None, reduced: bool = False):
        """Lx (L,2), Z (w,3) window states (w <= W_max), Y (L,w,2), A (L,w), E (L,w), l0 (L,2),
        G (L,2,3), SC (L,2,2), za (L,3), SV (2,2), F (L,w), B (L,2,3), p0 (L,3) (default za).

        Returns H_ll (L,2,2), g_l (L,2), H_zl (L,3w,2), H_zz (w,3,3) and g_z (3w) summed over
        the landmarks, and the summed cost; with ``reduced`` also M (L,2,2) = H_ll^-1 and the
        Schur terms sum H_zl M H_zl^T (3w,3w) and sum H_zl M g_l (3w)."""
        return self.pack(Y, A, E, l0, G, SC, za, SV, F, B, p0).evaluate(Lx, Z, reduced)

    def pack(self, Y, A, E, l0, G, SC, za, SV, F, B, p0=None) -> "PackedLandmarks":
        """The inputs that stay fixed over a tick's Gauss-Newton iterations, laid out once for
        the compiled chunks (arguments as ``evaluate``); ``.evaluate(Lx, Z, reduced)`` then
        writes only the landmarks and the window states."""
        return PackedLandmarks(self, Y, A, E, l0, G, SC, za, SV, F, B,
                               za if p0 is None else p0)

    def map_blocks(self, fn, L: int) -> list:
        """fn(a, b) for the blocks [a, b) of ``BLOCK`` rows of 0..L, over the worker pool (each
        worker a contiguous share of blocks); the results in block order. fn must only read
        shared data and write its own rows, so results do not depend on the workers."""
        n_blocks = max(1, -(-L // BLOCK))
        spans = [(i * BLOCK, min(L, (i + 1) * BLOCK)) for i in range(n_blocks)]
        if not self._pool.parallel or n_blocks < PARALLEL_MIN_BLOCKS:
            return [fn(a, b) for a, b in spans]
        share = -(-n_blocks // self.workers)
        parts = self._pool.run(lambda part: [fn(a, b) for a, b in part],
                               [spans[i:i + share] for i in range(0, n_blocks, share)])
        return [r for part in parts for r in part]

    def wake(self):
        """At a tick's start: the worker pool's threads spinning if the last tick used them."""
        self._pool.wake()

    def close(self):
        self._pool.close()


class PackedLandmarks:
    """A window's landmark inputs laid out for ``LandmarkBlocks`` (see ``LandmarkBlocks.pack``).

    Only the chunks that hold landmarks are evaluated: ceil(L / CHUNK) of them, the last one
    padded. The units of work and of summation are blocks of ``BLOCK_CHUNKS`` chunks, the
    last one possibly short; both depend on L only, never on the number of workers."""

    def __init__(self, blocks: LandmarkBlocks, Y, A, E, l0, G, SC, za, SV, F, B, p0):
        self.blocks = blocks
        W = blocks.W
        self.L = L = Y.shape[0]
        self.w = w = Y.shape[1]
        self.n_chunks = n_chunks = max(1, -(-L // CHUNK))
        self.n_blocks = -(-n_chunks // BLOCK_CHUNKS)
        self.Lp = Lp = n_chunks * CHUNK
        # Landmark-major C-order inputs: each chunk is a row slice whose memory is the
        # column-major layout of the mapped CasADi inputs (as in core.landmark_subproblem).
        self.LX = LX = np.zeros((Lp, 2))
        YY, AA, EE = np.zeros((Lp, W, 2)), np.zeros((Lp, W)), np.zeros((Lp, W))
        L0, GG, SCC, ZA = (np.zeros((Lp, 2)), np.zeros((Lp, 3, 2)), np.zeros((Lp, 2, 2)),
                           np.zeros((Lp, 3)))
        FF, BB, P0 = np.zeros((Lp, W)), np.zeros((Lp, 3, 2)), np.zeros((Lp, 3))
        LX[:, 0] = L0[:, 0] = 1.0        # padding rows: a zero-cost prior on a point, unseen
        SCC[:] = 0.0                     # (zero whitening: nothing, in either frame)
        EE[:, 0] = FF[:, 0] = 1.0
        YY[:L, :w], AA[:L, :w], EE[:L, :w] = Y, A, E
        L0[:L], GG[:L], SCC[:L], ZA[:L] = l0, np.swapaxes(G, 1, 2), np.swapaxes(SC, 1, 2), za
        FF[:L, :w], BB[:L], P0[:L] = F, np.swapaxes(B, 1, 2), p0
        self.Zc = np.empty((W, 3))                       # (W, 3) = column-major 3 x W
        Sv = np.ascontiguousarray(np.asarray(SV, float).T)
        self._keep = (YY, AA, EE, L0, GG, SCC, ZA, FF, BB, Sv, P0)    # the addresses below
        # chunk c's buffers: row slices, i.e. base address + c x (bytes of CHUNK rows); the
        # shared Z and S_V stay put. All arrays above are fresh C-contiguous float64.
        ins = [LX, self.Zc, YY, AA, EE, L0, GG, SCC, ZA, Sv, FF, BB, P0]
        shared = (self.Zc, Sv)
        self.in_base = np.array([a.ctypes.data for a in ins], dtype=np.int64)
        self.in_step = np.array([0 if any(a is b for b in shared) else CHUNK * a[0].nbytes
                                 for a in ins], dtype=np.int64)

    def evaluate(self, Lx, Z, reduced: bool = False):
        """``LandmarkBlocks.evaluate`` at landmarks Lx (L,2) and window states Z (w,3)."""
        L, w, W, Lp, n_chunks, n_blocks = self.L, self.w, self.blocks.W, self.Lp, \
            self.n_chunks, self.n_blocks
        if Z.shape[0] != w or Lx.shape[0] != L:
            raise ValueError(f"packed for {L} landmarks over {w} states, got {Lx.shape[0]} "
                             f"and {Z.shape[0]}")
        self.LX[:L] = Lx
        self.Zc[:w], self.Zc[w:] = Z, Z[-1]
        H_ll, g_l = np.empty((Lp, 2, 2)), np.empty((Lp, 2))
        H_zl = np.empty((Lp, 2, 3 * W))                  # column-major 3W x 2 per landmark
        H_zz = np.empty((n_chunks, 3 * W, 3))            # column-major 3 x 3W per chunk
        g_z, cost = np.empty((n_chunks, 3 * W)), np.empty((n_chunks, 1))
        M = np.empty((L, 2, 2)) if reduced else None
        SH = np.empty((n_blocks, 3 * w, 3 * w)) if reduced else None
        Sg = np.empty((n_blocks, 3 * w)) if reduced else None
        outs = [H_ll, g_l, H_zl, H_zz, g_z, cost]
        in_base, in_step = self.in_base, self.in_step
        out_base = np.array([a.ctypes.data for a in outs], dtype=np.int64)
        out_step = np.array([a[0].nbytes * (CHUNK if a.shape[0] == Lp else 1) for a in outs],
                            dtype=np.int64)
        chunk, whole = self.blocks._chunk, self.blocks._block
        call = getattr(chunk, "call_addresses", None)
        (YY, AA, EE, L0, GG, SCC, ZA, FF, BB, Sv, P0), LX, Zc = self._keep, self.LX, self.Zc
        if call is not None:                    # every chunk's addresses, in one pass
            c_all = np.arange(n_chunks)[:, None]
            ins_at = (in_base + c_all * in_step).tolist()
            outs_at = (out_base + c_all * out_step).tolist()
            call_block = whole.call_addresses
            full = n_chunks // BLOCK_CHUNKS     # blocks of BLOCK_CHUNKS whole chunks
            for blk in range(full):             # a block's sums go to its first chunk's row
                H_zz[blk * BLOCK_CHUNKS + 1:(blk + 1) * BLOCK_CHUNKS] = 0.0
                g_z[blk * BLOCK_CHUNKS + 1:(blk + 1) * BLOCK_CHUNKS] = 0.0
                cost[blk * BLOCK_CHUNKS + 1:(blk + 1) * BLOCK_CHUNKS] = 0.0

        def run(span):
            for blk in span:
                if call is not None and blk < full:
                    c = blk * BLOCK_CHUNKS
                    call_block(ins_at[c], outs_at[c])
                for c in range(blk * BLOCK_CHUNKS, min(n_chunks, (blk + 1) * BLOCK_CHUNKS)):
                    if call is not None:
                        if blk >= full:
                            call(ins_at[c], outs_at[c])
                        continue
                    a, b = c * CHUNK, (c + 1) * CHUNK      # no compiler: CasADi's VM
                    chunk.call_into(
                        [LX[a:b], Zc, YY[a:b], AA[a:b], EE[a:b], L0[a:b], GG[a:b], SCC[a:b],
                         ZA[a:b], Sv, FF[a:b], BB[a:b], P0[a:b]],
                        [H_ll[a:b], g_l[a:b], H_zl[a:b], H_zz[c], g_z[c], cost[c]])
                if reduced:                              # eliminate this block's landmarks
                    a, b = blk * BLOCK, min(L, (blk + 1) * BLOCK)
                    Mb = M[a:b] = inv2(np.swapaxes(H_ll[a:b], 1, 2))
                    Hb = np.ascontiguousarray(H_zl[a:b, :, :3 * w]).reshape(-1, 3 * w)
                    # K_l^T = M_l^T H_zl,l^T; rows l*2+i of Kt and Hb: landmark l, column i
                    Kt = left2(np.swapaxes(Mb, 1, 2), Hb.reshape(b - a, 2, 3 * w))
                    Kt = Kt.reshape(-1, 3 * w)
                    SH[blk] = Kt.T @ Hb                  # sum_l K_l H_zl,l^T (one GEMM)
                    Sg[blk] = Kt.T @ g_l[a:b].reshape(-1)

        pool = self.blocks._pool
        if not pool.parallel or n_blocks < PARALLEL_MIN_BLOCKS:
            run(range(n_blocks))
        else:
            share = -(-n_blocks // self.blocks.workers)
            pool.run(run, [range(s, min(s + share, n_blocks)) for s in range(0, n_blocks, share)])
        Hzz, gz, total = H_zz[0].copy(), g_z[0].copy(), float(cost[0, 0])
        for c in range(1, n_chunks):                     # chunk order, whatever the workers
            Hzz += H_zz[c]
            gz += g_z[c]
            total += float(cost[c, 0])
        # H_zz: column-major 3 x 3W = C-order (3W, 3): block t is rows 3t..3t+2, transposed
        Hzz = Hzz[:3 * w].reshape(w, 3, 3).transpose(0, 2, 1)
        out = (np.swapaxes(H_ll[:L], 1, 2), g_l[:L], np.swapaxes(H_zl[:L, :, :3 * w], 1, 2),
               Hzz, gz[:3 * w], total)
        if not reduced:
            return out
        if L == 0:
            return out + (M, np.zeros((3 * w, 3 * w)), np.zeros(3 * w))
        sh, sg = SH[0].copy(), Sg[0].copy()
        for blk in range(1, n_blocks):                   # block order, whatever the workers
            sh += SH[blk]
            sg += Sg[blk]
        return out + (M, sh, sg)
