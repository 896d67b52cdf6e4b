"""WorkerPool: results in share order, the first share on the calling thread, and every
share finished before it returns, also when one raises."""
import threading
import time

import pytest

from bcmhe_ros.core.worker_pool import WorkerPool


def test_results_in_order_first_share_on_the_caller():
    pool = WorkerPool(3, "test_pool")
    try:
        out = pool.run(lambda s: (s, threading.current_thread().name), [0, 1, 2, 3])
    finally:
        pool.close()
    assert [s for s, _ in out] == [0, 1, 2, 3]
    assert out[0][1] == threading.current_thread().name
    assert all(name.startswith("test_pool") for _, name in out[1:])


def test_one_worker_runs_everything_here():
    pool = WorkerPool(1, "test_pool")
    assert not pool.parallel
    names = pool.run(lambda s: threading.current_thread().name, [0, 1])
    assert names == [threading.current_thread().name] * 2


def test_an_error_is_raised_after_every_share_has_finished():
    done = []

    def fn(s):
        if s == 0:
            raise ValueError("share 0")
        time.sleep(0.05)
        done.append(s)
        return s

    pool = WorkerPool(2, "test_pool")
    try:
        with pytest.raises(ValueError, match="share 0"):
            pool.run(fn, [0, 1])
        assert done == [1]                  # the pool's share had finished writing
        with pytest.raises(RuntimeError, match="share 1"):
            pool.run(lambda s: (_ for _ in ()).throw(RuntimeError(f"share {s}")) if s else s,
                     [0, 1])
    finally:
        pool.close()
