"""The worker threads a tick's per-landmark and per-bearing work is spread over.

``WorkerPool(workers).run(fn, shares)`` evaluates fn on each share and returns the results in
share order: the first share on the calling thread, the others on ``workers - 1`` pool threads.
The caller works instead of sleeping, which saves a thread wake-up per call (on this project's
VM a ThreadPoolExecutor hand-off costs ~50-100 us, as much as a whole share of some stages).
fn must only read shared data and write its own outputs, and the shares must not depend on
the number of workers in any way that changes a sum, so results are bit-identical for any
worker count (docs/design.md S12).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor, wait
from typing import Callable, Optional, Sequence


class WorkerPool:
    def __init__(self, workers: int, name: str):
        self.workers = max(1, int(workers))
        self._pool: Optional[ThreadPoolExecutor] = ThreadPoolExecutor(
            max_workers=self.workers - 1, thread_name_prefix=name) if self.workers > 1 else None

    @property
    def parallel(self) -> bool:
        return self._pool is not None

    def run(self, fn: Callable, shares: Sequence) -> list:
        """[fn(s) for s in shares], the first on this thread, the rest on the pool; every
        share has finished when this returns, also when one raised (then it re-raises)."""
        if self._pool is None or len(shares) <= 1:
            return [fn(s) for s in shares]
        futures = [self._pool.submit(fn, s) for s in shares[1:]]
        try:
            first = fn(shares[0])
        finally:
            wait(futures)                       # none may still write when we return
        return [first] + [f.result() for f in futures]      # re-raises a share's error

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
