"""Work that runs without the GIL: compiled CasADi chunks called in a C loop, and the worker
pool's hand-off, in a few lines of C compiled once per machine (``core.c_compiler``).

Why: on this project's 2-core VM a thread that waits in the kernel (``threading.Event``, a
queue, or the GIL itself when another thread holds it) takes ~50-250 us to run again, as long
as a share of a stage. Measured on Algorithm 1's state subproblem at 1,000 landmarks seen, two
workers: the pool thread started its share 50-80 us late and the caller's share, whose end
waited for the GIL the pool thread held, took 311-488 us against 320 us alone. So:

- ``call_many`` evaluates a compiled function on a table of input/output addresses, one row
  per chunk, in one ctypes call (the GIL is released for the whole share, not taken back
  between chunks);
- ``run_jobs`` runs a list of such jobs (a share) in one call: the caller's share;
- ``worker`` is a pool thread's loop: it spins on its control block's ``posted`` counter and
  runs the posted jobs (``call_many`` calls) itself, so its share never needs the GIL; it
  returns to Python only to run a Python task, to stop, or after ``spin`` seconds without
  work (the thread then sleeps on an event);
- ``wait_while`` is the caller's wait for a pool thread's ``done`` counter, GIL released;
- ``store`` writes a counter with release order, so a job's words are visible before it;
- ``window_bearings`` lays out the window's bearings of the landmarks seen now for Algorithm
  1's landmark subproblems: one pass over the window's ~11,000 bearings at 1,000 seen, where
  numpy took five calls per window state (0.28 ms).

A control block is an int64 array of ``CONTROL_WORDS`` (layout in the C below). Without a C
compiler :func:`library` returns None (the pool then uses a ThreadPoolExecutor and the stages
their uncompiled paths). This module never imports rclpy.
"""
from __future__ import annotations

import ctypes
from types import SimpleNamespace
from typing import Optional

from .c_compiler import load_once

POSTED, DONE, KIND, N_JOBS, CODE, JOBS = range(6)
"""Words of a control block: tasks posted (caller), tasks finished (pool thread), the kind of
the last task, its number of jobs, the first non-zero code a job returned, the address of its
jobs (an int64 array of N_JOBS x JOB_WORDS)."""
JOBS_TASK, PYTHON_TASK, STOP_TASK = 0, 1, 2
CONTROL_WORDS = 8
JOB_WORDS = 10
"""A job: function address, calls, inputs and outputs per call, the address tables (calls x
inputs, calls x outputs, int64), and the function's arg, res, iw, w work arrays."""

SOURCE = r"""
#include <stdint.h>
#include <time.h>

typedef int (*casadi_fn)(const double **arg, double **res, void *iw, double *w, int mem);

/* f once per row of in_addr (n_calls x n_in) and out_addr (n_calls x n_out): the addresses
   of each call's inputs and outputs. arg, res, iw, w: the function's own work arrays (it may
   use arg and res beyond n_in and n_out). Returns the first non-zero code, else 0. */
int bcmhe_call_many(void *f, int64_t n_calls, int64_t n_in, int64_t n_out,
                    const int64_t *in_addr, const int64_t *out_addr,
                    const double **arg, double **res, void *iw, double *w) {
    casadi_fn fn = (casadi_fn) f;
    for (int64_t c = 0; c < n_calls; c++) {
        for (int64_t i = 0; i < n_in; i++)
            arg[i] = (const double *) (intptr_t) in_addr[c * n_in + i];
        for (int64_t i = 0; i < n_out; i++)
            res[i] = (double *) (intptr_t) out_addr[c * n_out + i];
        int code = fn(arg, res, iw, w, 0);
        if (code)
            return code;
    }
    return 0;
}

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t) t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* Read *counter until it differs from value or timeout_ns pass; return the last value read. */
int64_t bcmhe_wait_while(volatile int64_t *counter, int64_t value, int64_t timeout_ns) {
    int64_t t0 = now_ns();
    for (;;) {
        for (int i = 0; i < 64; i++) {
            int64_t v = __atomic_load_n(counter, __ATOMIC_ACQUIRE);
            if (v != value)
                return v;
#if defined(__x86_64__) || defined(__i386__)
            __builtin_ia32_pause();
#elif defined(__aarch64__)
            __asm__ __volatile__("yield");
#endif
        }
        if (now_ns() - t0 >= timeout_ns)
            return value;
    }
}

void bcmhe_store(int64_t *word, int64_t value) {
    __atomic_store_n(word, value, __ATOMIC_RELEASE);
}

enum { POSTED, DONE, KIND, N_JOBS, CODE, JOBS, JOB_WORDS = 10 };

/* The window's bearings of the landmarks seen now (Algorithm 1's (P_k,l,j) inputs): frame w
   holds sizes[w] bearings, of map rows idx_addr[w] (int64) with bearings y_addr[w] (n x 2);
   where[row] (n_where rows) is the row's place among the landmarks seen now, -1 if not seen
   now. Writes Y[place, w] = y and A[place, w] = 1 into Y (L x W x 2) and A (L x W), zero on
   entry. Returns 0, or 1 + the frame of a row outside where[] (nothing read out of it). */
int64_t bcmhe_window_bearings(const int64_t *where, int64_t n_where, int64_t W,
                              const int64_t *sizes, const int64_t *idx_addr,
                              const int64_t *y_addr, double *Y, double *A) {
    for (int64_t w = 0; w < W; w++) {
        const int64_t *idx = (const int64_t *) (intptr_t) idx_addr[w];
        const double *y = (const double *) (intptr_t) y_addr[w];
        for (int64_t i = 0; i < sizes[w]; i++) {
            if (idx[i] < 0 || idx[i] >= n_where)
                return 1 + w;
            int64_t r = where[idx[i]];
            if (r >= 0) {
                Y[2 * (r * W + w)] = y[2 * i];
                Y[2 * (r * W + w) + 1] = y[2 * i + 1];
                A[r * W + w] = 1.0;
            }
        }
    }
    return 0;
}

/* Run n_jobs jobs (rows of JOB_WORDS) in order; stop at the first non-zero code, returned. */
int64_t bcmhe_run_jobs(const int64_t *jobs, int64_t n_jobs) {
    int64_t code = 0;
    for (int64_t j = 0; j < n_jobs && code == 0; j++) {
        const int64_t *b = jobs + JOB_WORDS * j;
        code = bcmhe_call_many((void *) (intptr_t) b[0], b[1], b[2], b[3],
                               (const int64_t *) (intptr_t) b[4],
                               (const int64_t *) (intptr_t) b[5],
                               (const double **) (intptr_t) b[6],
                               (double **) (intptr_t) b[7],
                               (void *) (intptr_t) b[8], (double *) (intptr_t) b[9]);
    }
    return code;
}

/* A pool thread: run the job tasks posted to ctl, starting after task `seen`. Returns the
   count of the first task that is not jobs (Python, stop: >= 1), or -1 - the count of the
   last task run after spin_ns without a new one. */
int64_t bcmhe_worker(int64_t *ctl, int64_t seen, int64_t spin_ns) {
    for (;;) {
        int64_t posted = bcmhe_wait_while(&ctl[POSTED], seen, spin_ns);
        if (posted == seen)
            return -1 - seen;
        if (ctl[KIND] != 0)
            return posted;
        int64_t code = bcmhe_run_jobs((const int64_t *) (intptr_t) ctl[JOBS], ctl[N_JOBS]);
        ctl[CODE] = code;
        seen = posted;
        bcmhe_store(&ctl[DONE], seen);
    }
}
"""

def _bind(c) -> SimpleNamespace:
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    spec = {"bcmhe_call_many": (ctypes.c_int, [ptr, i64, i64, i64] + [ptr] * 6),
            "bcmhe_wait_while": (i64, [ptr, i64, i64]),
            "bcmhe_store": (None, [ptr, i64]),
            "bcmhe_worker": (i64, [ptr, i64, i64]),
            "bcmhe_run_jobs": (i64, [ptr, i64]),
            "bcmhe_window_bearings": (i64, [ptr, i64, i64] + [ptr] * 5)}
    fns = {}
    for name, (restype, argtypes) in spec.items():
        f = fns[name[len("bcmhe_"):]] = getattr(c, name)
        f.restype, f.argtypes = restype, argtypes
    return SimpleNamespace(**fns)


def library() -> Optional[SimpleNamespace]:
    """The compiled helpers (``call_many``, ``run_jobs``, ``wait_while``, ``store``, ``worker``,
    ``window_bearings``: ctypes functions taking addresses as ints), or None when no C
    compiler works. Built and loaded once per process."""
    return load_once("bcmhe_gil_free", SOURCE, _bind)
