"""The worker threads a tick's per-landmark and per-bearing work is spread over.

Two kinds of work, both returned in share order, the first share on the calling thread (which
works instead of sleeping), share i on pool thread (i - 1) mod (workers - 1):

- ``run(fn, shares)``: fn(share), Python, for work that mixes numpy with compiled calls;
- ``run_jobs(shares)``: each share a list of ``(NativeFunction, in_table, out_table)``, that
  function evaluated on each row of the address tables (``NativeFunction.call_many``). A pool
  thread runs its jobs inside one C loop (``core.gil_free.worker``) and never takes the GIL.

On this project's VM a thread that waits in the kernel takes ~50-250 us to run again, as much
as a share of some stages, and a pool thread that needs the GIL while the caller holds it
waits there too. So the pool threads wait spinning in C with the GIL released, for up to
``SPIN_SECONDS`` after their last task, before they sleep on an event; the caller waits for
them the same way. ``wake()`` at the start of a tick gets sleeping threads spinning before the
first parallel stage. Without a C compiler the pool is a ``ThreadPoolExecutor``.

fn must only read shared data and write its own outputs, and the shares must not depend on
the number of workers in any way that changes a sum, so results are bit-identical for any
worker count (docs/design.md S12).
"""
from __future__ import annotations

import itertools
import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Callable, Optional, Sequence

import numpy as np

from . import gil_free as gf

SPIN_SECONDS = 0.002
"""How long a pool thread spins for the next task before it sleeps (the CPU a dense tick
costs on the pool threads: its gaps between parallel stages plus at most this; 0 sleeps at
once)."""
WAIT_SLICE = 0.01
"""The caller's wait for a pool thread re-enters its spin every this many seconds."""


_SLOTS = itertools.count()
"""Each pool thread of the process gets its own slot: the key of its work arrays in the
functions and kernels it runs (``job``), which the stages' functions share within a pool and
the layout kernels across every pool, so two estimators stepping at once in two threads never
share a work array."""

KEPT_MIN_ROWS = 4096
"""Chunk arrays a stage keeps between ticks are re-made smaller when a tick needs less than
a sixteenth of them (and they hold more than this many rows): a tick that saw the whole map
once (a bag's first frame) does not leave its arrays held for the rest of the run."""


def kept_too_large(have: int, need: int) -> bool:
    """Whether kept chunk arrays of ``have`` rows are too large for ``need`` rows."""
    return have > KEPT_MIN_ROWS and have > 16 * need


class JobList(list):
    """A share of jobs (``(function, in_table, out_table)``) that is run again and again (a
    stage's cached tables): the job words each thread runs it with are made once and kept."""

    def __init__(self, jobs=()):
        super().__init__(jobs)
        self.words: dict = {}


def _words(jobs, slot) -> np.ndarray:
    """The ``gil_free`` job words of a share for thread ``slot`` (kept on a JobList)."""
    cache = getattr(jobs, "words", None)
    words = cache.get(slot) if cache is not None else None
    if words is None:
        words = np.array([f.job(ins, outs, slot) for f, ins, outs in jobs if ins.shape[0]],
                         dtype=np.int64).reshape(-1, gf.JOB_WORDS)
        if cache is not None:
            cache[slot] = words
    return words


class _PoolThread:
    """One pool thread and its control block (``core.gil_free``): the caller writes POSTED,
    KIND, N_JOBS and the jobs; the thread writes DONE and CODE."""

    def __init__(self, name: str, lib, slot: int):
        self.slot = slot
        self._lib = lib
        self.ctl = np.zeros(gf.CONTROL_WORDS, np.int64)
        self._at = self.ctl.ctypes.data
        self._task = None
        self._results: list = []
        self._keep = None
        self._sleeping = False
        self._event = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def _post(self, kind: int):
        self.ctl[gf.KIND] = kind
        self._lib.store(self._at + 8 * gf.POSTED, int(self.ctl[gf.POSTED]) + 1)
        if self._sleeping:                  # read after counting: no wake-up is lost
            self._event.set()

    def post_python(self, fn, shares):
        self.collect()                      # the last task is done (also after an interrupt)
        self._task = (fn, shares)
        self._post(gf.PYTHON_TASK)

    def post_jobs(self, jobs):
        """jobs: [(NativeFunction, in_table, out_table)], run in order."""
        self.collect()                      # the last task is done (also after an interrupt)
        words = _words(jobs, self.slot)
        self.ctl[gf.N_JOBS] = words.shape[0]
        self.ctl[gf.JOBS] = words.ctypes.data
        self._keep = (jobs, words)          # alive until collected
        self._post(gf.JOBS_TASK)

    def wake(self):
        if self._sleeping:
            self._event.set()

    def collect(self):
        """Wait (GIL released) for the last task posted to finish."""
        posted = int(self.ctl[gf.POSTED])
        while int(self.ctl[gf.DONE]) != posted:
            self._lib.wait_while(self._at + 8 * gf.DONE, posted - 1, int(WAIT_SLICE * 1e9))
        self._keep = None

    def results(self) -> list:
        return self._results

    def code(self) -> int:
        return int(self.ctl[gf.CODE])

    def close(self):
        self.collect()
        self._post(gf.STOP_TASK)
        self._event.set()
        self._thread.join()

    def _loop(self):
        seen, at = 0, self._at
        while True:
            posted = self._lib.worker(at, seen, int(SPIN_SECONDS * 1e9))   # GIL released
            if posted < 0:                               # no task for SPIN_SECONDS: sleep
                seen = -1 - posted                       # (job tasks were run in C)
                self._event.clear()
                self._sleeping = True
                if int(self.ctl[gf.POSTED]) == seen:
                    self._event.wait()
                self._sleeping = False
                continue
            seen = posted
            if int(self.ctl[gf.KIND]) == gf.STOP_TASK:
                return
            fn, shares = self._task
            results = []
            for share in shares:
                try:
                    results.append((True, fn(share)))
                except BaseException as e:              # re-raised by the caller
                    results.append((False, e))
            self._results = results
            self._lib.store(at + 8 * gf.DONE, seen)


class WorkerPool:
    def __init__(self, workers: int, name: str):
        self.workers = max(1, int(workers))
        self._name = name
        self._threads: list = []
        self._pool: Optional[ThreadPoolExecutor] = None
        self._used = False
        self._start()

    def _start(self):
        """Start the pool threads (again in a forked child, which has none of its parent's)."""
        self._pid = os.getpid()
        self._threads, self._pool = [], None
        self._pending = False                   # a start_jobs share not yet finished
        if self.workers > 1:
            lib = gf.library()
            if lib is not None:
                self._threads = [_PoolThread(f"{self._name}_{i}", lib, next(_SLOTS))
                                 for i in range(self.workers - 1)]
            else:
                self._pool = ThreadPoolExecutor(max_workers=self.workers - 1,
                                                thread_name_prefix=self._name)

    def _alive(self):
        if self._pid != os.getpid() and self.parallel:
            self._start()

    @property
    def parallel(self) -> bool:
        return bool(self._threads) or self._pool is not None

    @property
    def spinning(self) -> bool:
        """True when the pool threads wait spinning in C (``core.gil_free`` compiled), False
        with the ThreadPoolExecutor fallback or one worker."""
        return bool(self._threads)

    def wake(self):
        """At the start of a tick: get sleeping pool threads spinning if the pool ran work in
        parallel since the last ``wake`` (a tick like the last will), so the first stage's
        hand-off does not wait for a thread to wake. Nothing when it did not (small maps: no
        spinning for nothing)."""
        if self._used:
            for t in self._threads:
                t.wake()
        self._used = False

    def run(self, fn: Callable, shares: Sequence) -> list:
        """[fn(s) for s in shares], the first on this thread, the rest on the pool; every
        share has finished when this returns, also when one raised (then it re-raises the
        first error in share order)."""
        self.finish_jobs()
        if not self.parallel or len(shares) <= 1:
            return [fn(s) for s in shares]
        self._alive()
        if self._pool is not None:
            futures = [self._pool.submit(fn, s) for s in shares[1:]]
            try:
                first = fn(shares[0])
            finally:
                wait(futures)                   # none may still write when we return
            return [first] + [f.result() for f in futures]     # re-raises a share's error
        self._used = True
        rest = shares[1:]
        used = self._threads[:len(rest)]
        for i, t in enumerate(used):
            t.post_python(fn, rest[i::len(used)])
        try:
            first = fn(shares[0])
        finally:
            for t in used:                      # none may still write when we return
                t.collect()
        out = [first]
        for p in range(len(rest)):              # share 1 + p ran on thread p mod len(used)
            ok, value = used[p % len(used)].results()[p // len(used)]
            if not ok:
                raise value
            out.append(value)
        return out

    def run_jobs(self, shares: Sequence):
        """Each share: [(NativeFunction, in_table, out_table)], evaluated row by row
        (``call_many``); share 0 on this thread, the others on the pool threads, each share
        in one C loop (``gil_free.run_jobs``; a :class:`JobList` keeps its job words). Raises
        RuntimeError if an evaluation failed, after every share has finished."""
        lib = gf.library()

        def here(share):                    # this thread's share: one C call, GIL released
            if lib is None:
                for f, ins, outs in share:
                    f.call_many(ins, outs)
                return
            words = _words(share, ("caller", threading.get_ident()))
            code = lib.run_jobs(words.ctypes.data, words.shape[0]) if words.shape[0] else 0
            if code != 0:
                raise RuntimeError(f"a compiled evaluation failed (code {code})")

        self._alive()
        self.finish_jobs()
        if not self._threads or len(shares) <= 1:
            self.run(here, shares)
            return
        if len(shares) > len(self._threads) + 1:
            raise ValueError(f"{len(shares)} shares of jobs for {self.workers} workers")
        self._used = True
        used = self._threads[:len(shares) - 1]
        for t, share in zip(used, shares[1:]):
            t.post_jobs(share)
        try:
            here(shares[0])
        finally:
            for t in used:
                t.collect()
        failed = [t.code() for t in used if t.code() != 0]
        if failed:
            raise RuntimeError(f"a compiled evaluation on a pool thread failed (code {failed[0]})")

    def start_jobs(self, jobs) -> bool:
        """Post one share of jobs (as for ``run_jobs``) to the first pool thread and return at
        once, so it runs while this thread does other work (a stage's serial step): True, or
        False (nothing posted) without a spinning pool thread. ``finish_jobs`` waits for it
        and raises its error; ``run`` and ``run_jobs`` finish it first. Until then the jobs'
        arrays must stay alive and nothing else may write what they read or write."""
        self._alive()
        if not self._threads:
            return False
        self.finish_jobs()
        self._used = True
        self._threads[0].post_jobs(jobs)
        self._pending = True
        return True

    def finish_jobs(self):
        """Wait for the share ``start_jobs`` posted (nothing if none is pending); raises
        RuntimeError if one of its evaluations failed."""
        if not self._pending:
            return
        self._pending = False
        t = self._threads[0]
        t.collect()
        if t.code() != 0:
            raise RuntimeError(f"a compiled evaluation on a pool thread failed (code {t.code()})")

    def close(self):
        self._pending = False
        for t in self._threads:
            t.close()
        self._threads = []
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
