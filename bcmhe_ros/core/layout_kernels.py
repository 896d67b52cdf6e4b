"""Per-share C kernels that lay out Algorithm 1's landmark subproblems (P_k,l,j) and write
their results back, and lay out the state subproblem's (P_k,z) bearing rows and the arrival
cost's corrections, run by the worker pool as jobs next to the compiled chunks.

Why: at 1,000 landmarks seen, laying out the landmark stage's inputs in numpy (the priors
l_hat_{k-N}, Pi_jj,k-N^-1 read from the window-start snapshot, the window's bearings, the
padded chunk arrays) took ~0.35 ms of the tick, serial, against ~1.3 ms for the compiled
solves it feeds (``README.md``, Speed). Here each share lays out its own landmarks in C,
with the GIL released, on the thread that then solves them, and writes their l_hat back into
the map: the layout runs in parallel like the solves.

A kernel has CasADi's calling convention (``int f(const double **arg, double **res, void *iw,
double *w, int mem)``), so ``WorkerPool.run_jobs`` runs it like a compiled chunk; its
arguments are addresses of int64 and double arrays (layouts in the C below). What changes
from tick to tick (the seen rows, the window's frames as a frame table of ``frame_row``s, the
window-start snapshot, the map's arrays) is read through a small head array, so the stages'
address tables stay the same from tick to tick and are kept (``LandmarkStage.solve_rows``,
``StateStage``). The values are
those of the numpy layout in ``core.algorithm`` / ``core.landmark_subproblem``, bit for bit
(the 2x2 inverse is ``batched.inv2_lu``'s, with no fused multiply-add): tested, and the
estimates are unchanged. Without a C compiler :func:`kernels` returns None and the numpy
layout runs. This module never imports rclpy.
"""
from __future__ import annotations

import ctypes
import threading
from types import SimpleNamespace
from typing import Optional

import numpy as np

from . import gil_free
from .c_compiler import load_once
from .landmark_map import CHUNK

SOURCE = r"""
#include <stdint.h>
#include <math.h>

/* numpy's / LAPACK's inverse of the row-major 2x2 m (see core.batched.inv2_lu), written as
   column-major (the transpose). Returns 1 if a pivot is zero. */
static int inv2_lu_t(const double *m, double *out) {
    double a = m[0], b = m[1], c = m[2], d = m[3];
    int swap = fabs(c) > fabs(a);
    double p = swap ? c : a, q = swap ? d : b, s = swap ? a : c, t = swap ? b : d;
    if (p == 0.0)
        return 1;
    double l = s * (1.0 / p);
    double u = t - l * q;
    if (u == 0.0)
        return 1;
    double rp = 1.0 / p, ru = 1.0 / u, minus_l = 0.0 - l, one = swap ? 1.0 : 0.0;
    double x2 = (swap ? 1.0 : minus_l) * ru;              /* column 0 of the inverse */
    double x1 = ((1.0 - one) - q * x2) * rp;
    out[0] = x1;                                          /* inv[0][0] */
    out[1] = x2;                                          /* inv[1][0] */
    x2 = (swap ? minus_l : 1.0) * ru;                     /* column 1 */
    x1 = (one - q * x2) * rp;
    out[2] = x1;                                          /* inv[0][1] */
    out[3] = x2;                                          /* inv[1][1] */
    return 0;
}

enum { H_ROWS, H_L_HAT, H_INIT_M, H_INIT_P, H_BORN, H_SNAP, H_WHERE, H_FRAMES, H_N_FRAMES,
       H_USE_START, H_START_K, H_N_MAP, H_N_SNAP, H_SHIFT, N_HEAD };
enum { FIRST, COUNT, PADDED, WINDOW, N_PAR };
enum { F_COUNT, F_ROWS, F_Y, F_WORDS };

/* The inputs of one share's landmark subproblems: landmarks first .. first+count-1 of the
   seen (map rows rows[]), into padded rows 0 .. padded-1 of the share's arrays.
   arg: 0 head (int64, N_HEAD: what the tick's shares read, see H_*): the seen rows (int64),
        l_hat (n_map x 2), the initial means and covariances (n_map x 4), born (int64), the
        window-start snapshot's chunk addresses (n_snap chunks x 2: means, covariances),
        where (int64 n_map: map row -> place among the seen, -1), the window's frames
        (N_FRAMES <= W rows of F_WORDS: count, rows address, bearings address), their
        number, whether the priors come from the snapshot, its tick, n_map, n_snap, and
        log2 of the snapshot's chunk rows;
        1 par (int64, N_PAR): this share's first, count, padded and the window W.
   res: 0 p0 (padded x 2), 1 prior mean, 2 prior information (column-major 2x2 blocks),
        3 Y (padded x W x 2), 4 A (padded x W).
   Returns 0; 1 a seen row outside the map; 2 a singular prior covariance; 3 a landmark older
   than the window start beyond the snapshot; 4 + f a row of window frame f outside the map
   (nothing is read out of bounds; the share's later jobs, its write-back, do not run). */
int bcmhe_landmark_inputs(const double **arg, double **res, void *iw, double *w, int mem) {
    const int64_t *head = (const int64_t *) arg[0], *par = (const int64_t *) arg[1];
    const int64_t *rows = (const int64_t *) (intptr_t) head[H_ROWS];
    const double *l_hat = (const double *) (intptr_t) head[H_L_HAT];
    const double *init_m = (const double *) (intptr_t) head[H_INIT_M];
    const double *init_P = (const double *) (intptr_t) head[H_INIT_P];
    const int64_t *born = (const int64_t *) (intptr_t) head[H_BORN];
    const int64_t *snap = (const int64_t *) (intptr_t) head[H_SNAP];
    const int64_t *where = (const int64_t *) (intptr_t) head[H_WHERE];
    const int64_t *frames = (const int64_t *) (intptr_t) head[H_FRAMES];
    double *p0 = res[0], *pm = res[1], *pi = res[2], *Y = res[3], *A = res[4];
    int64_t first = par[FIRST], n = par[COUNT], padded = par[PADDED], W = par[WINDOW];
    int64_t n_map = head[H_N_MAP], shift = head[H_SHIFT];
    for (int64_t i = 0; i < padded; i++) {
        for (int64_t j = 0; j < 2 * W; j++)
            Y[i * 2 * W + j] = 0.0;
        for (int64_t j = 0; j < W; j++)
            A[i * W + j] = 0.0;
        if (i >= n) {                       /* padding: a unit prior, no measurement */
            p0[2 * i] = p0[2 * i + 1] = pm[2 * i] = pm[2 * i + 1] = 0.0;
            pi[4 * i] = pi[4 * i + 3] = 1.0;
            pi[4 * i + 1] = pi[4 * i + 2] = 0.0;
            continue;
        }
        int64_t r = rows[first + i];
        if (r < 0 || r >= n_map)
            return 1;
        p0[2 * i] = l_hat[2 * r];
        p0[2 * i + 1] = l_hat[2 * r + 1];
        const double *m = init_m + 2 * r, *P = init_P + 4 * r;
        if (head[H_USE_START] && born[r] <= head[H_START_K]) {   /* l_hat, Pi_jj at k - N */
            if (r >= head[H_N_SNAP])
                return 3;
            int64_t c = r >> shift, o = r & (((int64_t) 1 << shift) - 1);
            m = (const double *) (intptr_t) snap[2 * c] + 2 * o;
            P = (const double *) (intptr_t) snap[2 * c + 1] + 4 * o;
        }
        pm[2 * i] = m[0];
        pm[2 * i + 1] = m[1];
        if (inv2_lu_t(P, pi + 4 * i))
            return 2;
    }
    for (int64_t f = 0; f < head[H_N_FRAMES]; f++) {   /* the window's bearings of these */
        const int64_t *fr = frames + F_WORDS * f;
        const int64_t *idx = (const int64_t *) (intptr_t) fr[F_ROWS];
        const double *y = (const double *) (intptr_t) fr[F_Y];
        for (int64_t i = 0; i < fr[F_COUNT]; i++) {
            if (idx[i] < 0 || idx[i] >= n_map)
                return 4 + f;
            int64_t place = where[idx[i]] - first;
            if (place >= 0 && place < n) {
                Y[2 * (place * W + f)] = y[2 * i];
                Y[2 * (place * W + f) + 1] = y[2 * i + 1];
                A[place * W + f] = 1.0;
            }
        }
    }
    return 0;
}

/* One chunk of the state subproblem's bearing rows (P_k,z): rows j0 .. j0+size-1 of window
   frame t: l_hat of their map rows, their bearings and association 1 (zeros past the frame's
   end: padding).
   arg: 0 head (int64: the frames' table (rows of F_WORDS: count, rows address, bearings
        address), their number, the address of l_hat (n_map x 2), n_map),
        1 par (int64: t, j0, size);
   res: 0 L (size x 2), 1 Y (size x 2), 2 A (size). Returns 0, or 2 a row outside the map or
   a chunk outside the frames. */
int bcmhe_state_rows(const double **arg, double **res, void *iw, double *w, int mem) {
    const int64_t *head = (const int64_t *) arg[0], *par = (const int64_t *) arg[1];
    int64_t t = par[0], j0 = par[1], size = par[2], n_map = head[3];
    if (t < 0 || t >= head[1] || j0 < 0)
        return 2;
    const int64_t *fr = (const int64_t *) (intptr_t) head[0] + F_WORDS * t;
    const int64_t *rows = (const int64_t *) (intptr_t) fr[F_ROWS] + j0;
    const double *y = (const double *) (intptr_t) fr[F_Y] + 2 * j0;
    const double *l_hat = (const double *) (intptr_t) head[2];
    int64_t n = fr[F_COUNT] - j0 < size ? fr[F_COUNT] - j0 : size;
    double *L = res[0], *Y = res[1], *A = res[2];
    for (int64_t i = 0; i < size; i++) {
        if (i < n) {
            int64_t r = rows[i];
            if (r < 0 || r >= n_map)
                return 2;
            L[2 * i] = l_hat[2 * r];
            L[2 * i + 1] = l_hat[2 * r + 1];
            Y[2 * i] = y[2 * i];
            Y[2 * i + 1] = y[2 * i + 1];
            A[i] = 1.0;
        } else {
            L[2 * i] = L[2 * i + 1] = Y[2 * i] = Y[2 * i + 1] = A[i] = 0.0;
        }
    }
    return 0;
}

/* One chunk of the arrival cost's corrections (section IV-C): the landmark positions, from
   l[i] (by_row 0: the seen landmarks' own array) or from l[rows[i]] (by_row 1: the map's
   l_hat), and, if P is given, Pi_jj of map rows rows[i] as column-major blocks; padding up
   to size: a unit block at (1e6, 1e6).
   arg: 0 rows (int64), 1 par (int64: count, size, n_map, by_row), 2 l, 3 P (n_map x 4) or 0;
   res: 0 L (size x 2), 1 P^T (size x 4, when P). Returns 0, or 2 a row outside the map. */
int bcmhe_arrival_rows(const double **arg, double **res, void *iw, double *w, int mem) {
    const int64_t *rows = (const int64_t *) arg[0], *par = (const int64_t *) arg[1];
    const double *l = arg[2], *P = arg[3];
    double *L = res[0], *Pt = res[1];
    int64_t n = par[0], size = par[1], n_map = par[2], by_row = par[3];
    for (int64_t i = 0; i < size; i++) {
        if (i >= n) {
            L[2 * i] = L[2 * i + 1] = 1e6;
            if (P) {
                Pt[4 * i] = Pt[4 * i + 3] = 1.0;
                Pt[4 * i + 1] = Pt[4 * i + 2] = 0.0;
            }
            continue;
        }
        int64_t r = rows[i];
        if (r < 0 || r >= n_map)
            return 2;
        const double *li = by_row ? l + 2 * r : l + 2 * i;
        L[2 * i] = li[0];
        L[2 * i + 1] = li[1];
        if (P) {
            const double *Pr = P + 4 * r;
            Pt[4 * i] = Pr[0];
            Pt[4 * i + 1] = Pr[2];
            Pt[4 * i + 2] = Pr[1];
            Pt[4 * i + 3] = Pr[3];
        }
    }
    return 0;
}

/* dst[rows[first + i]] = src[i] for i < count, rows of `width` doubles.
   arg: 0 rows (int64), 1 par (int64: first, count, width), 2 src; res: 0 dst. */
int bcmhe_scatter_rows(const double **arg, double **res, void *iw, double *w, int mem) {
    const int64_t *rows = (const int64_t *) arg[0], *par = (const int64_t *) arg[1];
    const double *src = arg[2];
    double *dst = res[0];
    int64_t first = par[0], n = par[1], width = par[2];
    for (int64_t i = 0; i < n; i++)
        for (int64_t j = 0; j < width; j++)
            dst[rows[first + i] * width + j] = src[i * width + j];
    return 0;
}
"""

CHUNK_SHIFT = int(CHUNK).bit_length() - 1
if 1 << CHUNK_SHIFT != CHUNK:
    raise ImportError(f"landmark_map.CHUNK = {CHUNK} is not a power of two")


F_WORDS = 3
"""Words of a window frame's row in a frame table: its count, the address of its map rows
(int64) and of its bearings ((count, 2) doubles)."""
N_HEAD = 14


def frame_row(rows: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The frame-table row of one window frame: (count, rows address, bearings address).
    The arrays must be C-contiguous (int64 rows, (count, 2) float bearings) and stay alive
    while a kernel may read them (a window record keeps them)."""
    if not (rows.dtype == np.int64 and rows.ndim == 1 and rows.flags.c_contiguous):
        raise ValueError("a window frame's rows must be a C-contiguous int64 vector")
    if y.shape != (rows.size, 2):
        raise ValueError("a window frame's rows and bearings differ in number")
    if not (y.dtype == np.float64 and y.flags.c_contiguous):
        raise ValueError("a window frame's bearings must be a C-contiguous float array")
    return np.array([rows.size, rows.ctypes.data, y.ctypes.data], np.int64)


def frame_table(frames) -> tuple:
    """(table (F, F_WORDS) int64, the arrays it points to) of window frames (rows, y),
    made C-contiguous; keep the arrays alive while the table is read."""
    keep = [(np.ascontiguousarray(r, dtype=np.int64).reshape(-1),
             np.ascontiguousarray(y, dtype=float)) for r, y in frames]
    table = np.array([frame_row(r, y) for r, y in keep], np.int64).reshape(-1, F_WORDS)
    return table, keep


class LandmarkSources:
    """What the layout of (P_k,l,j) reads, as the kernel's head (argument 0): the seen rows,
    the map (l_hat, initialisations, birth ticks), the window-start snapshot (None at tick 0:
    the priors are then the initialisations), ``where`` (map row -> place among the seen) and
    the window's frames (rows, bearings), or their frame table (``frame_row`` of each) if
    ``table`` is given. Keeps every array alive while jobs may read it."""

    def __init__(self, lmap, start, where: np.ndarray, frames, table=None):
        if table is None:                  # the frames' own table (arrays kept alive here)
            table, kept = frame_table(frames)
        else:
            kept = frames
        table = np.ascontiguousarray(table, dtype=np.int64)
        if where.dtype != np.int64 or not where.flags.c_contiguous or where.size < len(lmap):
            raise ValueError("where must be a C-contiguous int64 array over the map's rows")
        maps = [np.ascontiguousarray(a, dtype=t) for a, t in (
            (lmap.means, float), (lmap.initial_means, float), (lmap.initial_covariances, float),
            (lmap.born, np.int64))]
        snap = np.ascontiguousarray(start.landmarks.chunk_addresses, dtype=np.int64) \
            if start is not None else np.zeros((1, 2), np.int64)
        self._keep = [maps, snap, where, table, kept]
        self.n_frames = table.shape[0]
        self.head = np.array([0] + [a.ctypes.data for a in maps]
                             + [snap.ctypes.data, where.ctypes.data, table.ctypes.data,
                                self.n_frames, 1 if start is not None else 0,
                                start.k if start is not None else 0, len(lmap),
                                start.landmarks.n if start is not None else 0, CHUNK_SHIFT],
                             dtype=np.int64)

    def with_rows(self, rows: np.ndarray) -> np.ndarray:
        """The head, reading the seen rows from ``rows`` (C-contiguous int64, alive while
        the jobs run)."""
        self.head[0] = rows.ctypes.data
        return self.head


class Kernel:
    """A C kernel with CasADi's calling convention, run like a compiled CasADi function by
    ``WorkerPool.run_jobs`` (``call_many`` on the calling thread, ``job`` for a pool thread)."""

    def __init__(self, cdll, name: str, n_in: int, n_out: int):
        self.name, self.n_in, self.n_out = name, n_in, n_out
        self._address = ctypes.cast(getattr(cdll, name), ctypes.c_void_p).value
        self._local = threading.local()
        self._slots: dict = {}

    def _arrays(self):
        return ((ctypes.c_void_p * self.n_in)(), (ctypes.c_void_p * self.n_out)(),
                (ctypes.c_int64 * 1)(), (ctypes.c_double * 1)())

    def call_many(self, in_table: np.ndarray, out_table: np.ndarray):
        """Run once per row of the int64 address tables, on this thread (GIL released)."""
        if in_table.shape[0] == 0:
            return
        raw = getattr(self._local, "raw", None)
        if raw is None:
            raw = self._local.raw = self._arrays()
        code = gil_free.library().call_many(self._address, in_table.shape[0], self.n_in,
                                            self.n_out, in_table.ctypes.data,
                                            out_table.ctypes.data, *raw)
        if code != 0:
            raise RuntimeError(f"{self.name}: failed (code {code})")

    def job(self, in_table: np.ndarray, out_table: np.ndarray, slot: int) -> tuple:
        """The words of a ``gil_free`` job running this kernel on pool thread ``slot``."""
        arrays = self._slots.get(slot)
        if arrays is None:
            arrays = self._slots[slot] = self._arrays()
        return (self._address, in_table.shape[0], self.n_in, self.n_out,
                in_table.ctypes.data, out_table.ctypes.data,
                *(ctypes.addressof(a) for a in arrays))


def _bind(lib) -> SimpleNamespace:
    return SimpleNamespace(landmark_inputs=Kernel(lib, "bcmhe_landmark_inputs", 2, 5),
                           scatter_rows=Kernel(lib, "bcmhe_scatter_rows", 3, 1),
                           state_rows=Kernel(lib, "bcmhe_state_rows", 2, 3),
                           arrival_rows=Kernel(lib, "bcmhe_arrival_rows", 4, 2), lib=lib)


def kernels() -> Optional[SimpleNamespace]:
    """``landmark_inputs``, ``scatter_rows``, ``state_rows``, ``arrival_rows``
    (:class:`Kernel`), or None without a C compiler (or without ``gil_free``'s helpers, which
    run them). Built once per process."""
    if gil_free.library() is None:
        return None
    return load_once("bcmhe_layout_kernels", SOURCE, _bind)
