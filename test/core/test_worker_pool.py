"""WorkerPool: results in share order, the first share on the calling thread, and every
share finished before it returns, also when one raises."""
import threading
import time

import pytest

from bcmhe_ros.core.worker_pool import JobList, WorkerPool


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


def test_the_first_error_in_share_order_is_raised_and_the_others_still_ran():
    ran = []

    def fn(s):
        ran.append(s)
        if s in (2, 3):
            raise ValueError(f"share {s}")
        return s

    pool = WorkerPool(3, "test_pool")
    try:
        with pytest.raises(ValueError, match="share 2"):
            pool.run(fn, [0, 1, 2, 3, 4])
        assert sorted(ran) == [0, 1, 2, 3, 4]
        assert pool.run(lambda s: s * s, list(range(7))) == [s * s for s in range(7)]
    finally:
        pool.close()


def test_the_hand_off_spins_in_c_and_sleeps_after_its_window(monkeypatch):
    """With a C compiler (the test command installs the tools) the pool threads wait spinning;
    after SPIN_SECONDS without work they sleep, wake() or the next run gets them going, and
    thousands of short runs with sleeps in between never lose or mix a share."""
    from bcmhe_ros.core import worker_pool
    monkeypatch.setattr(worker_pool, "SPIN_SECONDS", 0.001)
    pool = WorkerPool(3, "test_pool")
    try:
        assert pool.spinning
        pool.run(lambda s: s, [0, 1, 2])
        time.sleep(0.05)
        assert all(t._sleeping for t in pool._threads)
        monkeypatch.setattr(worker_pool, "SPIN_SECONDS", 0.3)   # awake long enough to see
        pool.wake()                                # the last tick used the pool: they wake
        awake, deadline = set(), time.monotonic() + 5.0
        while len(awake) < 2 and time.monotonic() < deadline:
            awake |= {i for i, t in enumerate(pool._threads) if not t._sleeping}
            time.sleep(0.001)
        assert awake == {0, 1}
        monkeypatch.setattr(worker_pool, "SPIN_SECONDS", 0.001)
        time.sleep(0.6)
        assert all(t._sleeping for t in pool._threads)
        pool.wake()                                # no work since the last wake: they sleep on
        time.sleep(0.05)
        assert all(t._sleeping for t in pool._threads)
        for i in range(2000):
            if i % 100 == 0:
                time.sleep(0.003)                  # long enough for the threads to sleep
            shares = list(range(i % 5 + 1))
            assert pool.run(lambda s, i=i: (i, s), shares) == [(i, s) for s in shares]
        threads = [t._thread for t in pool._threads]
    finally:
        pool.close()
    assert not any(t.is_alive() for t in threads)


def test_without_a_c_compiler_the_pool_is_a_thread_pool_executor(monkeypatch):
    from bcmhe_ros.core import gil_free
    monkeypatch.setattr(gil_free, "library", lambda: None)
    pool = WorkerPool(2, "test_pool")
    try:
        assert pool.parallel and not pool.spinning
        out = pool.run(lambda s: (s, threading.current_thread().name), [0, 1, 2])
    finally:
        pool.close()
    assert [s for s, _ in out] == [0, 1, 2] and out[2][1].startswith("test_pool")


def test_wait_while_returns_when_the_counter_changes_or_at_its_timeout():
    import numpy as np

    from bcmhe_ros.core import gil_free
    lib = gil_free.library()
    counter = np.zeros(1, np.int64)
    t0 = time.perf_counter()
    assert lib.wait_while(counter.ctypes.data, 0, 20_000_000) == 0
    assert 0.02 <= time.perf_counter() - t0 < 0.5
    counter[0] = 5
    assert lib.wait_while(counter.ctypes.data, 0, 10 ** 10) == 5     # at once
    threading.Timer(0.05, lambda: counter.__setitem__(0, 6)).start()
    t0 = time.perf_counter()
    assert lib.wait_while(counter.ctypes.data, 5, 10 ** 10) == 6     # the GIL is free meanwhile
    assert time.perf_counter() - t0 < 5.0


def test_run_jobs_evaluates_compiled_chunks_in_c_on_the_pool_threads():
    """Jobs (a compiled function on tables of input/output addresses) give the same numbers on
    1, 2 and 3 workers as CasADi's own evaluation; empty jobs are skipped, more shares than
    workers are refused."""
    import casadi as ca
    import numpy as np

    from bcmhe_ros.core.casadi_eval import NativeFunction
    x = ca.SX.sym("x", 3)
    y = ca.SX.sym("y", 2)
    f = ca.Function("pool_test_f", [x, y], [ca.vertcat(ca.sin(x[0]) * y[1], x[1] * x[2] + y[0])])
    chunk = f.map("pool_test_f_8", "serial", 8, [], [])
    native = NativeFunction(chunk)
    assert isinstance(native, NativeFunction)
    rng = np.random.default_rng(5)
    n_chunks = 13
    X = rng.normal(size=(n_chunks * 8, 3))              # C order rows = column-major 3 x 8
    Y = rng.normal(size=(n_chunks * 8, 2))
    want = np.concatenate([np.array(chunk(X[8 * c:8 * c + 8].T, Y[8 * c:8 * c + 8].T)).T
                           for c in range(n_chunks)])
    c = np.arange(n_chunks, dtype=np.int64)
    for workers in (1, 2, 3):
        out = np.full((n_chunks * 8, 2), np.nan)
        ins = np.stack([X.ctypes.data + 8 * 24 * c, Y.ctypes.data + 8 * 16 * c], 1)
        outs = (out.ctypes.data + 8 * 16 * c)[:, None].copy()
        pool = WorkerPool(workers, "test_jobs")
        try:
            cuts = np.linspace(0, n_chunks, workers + 1).astype(int)
            shares = [[(native, ins[a:b], outs[a:b]), (native, ins[:0], outs[:0])]
                      for a, b in zip(cuts[:-1], cuts[1:])]
            pool.run_jobs(shares)
            np.testing.assert_array_equal(out, want)
            out[:] = np.nan                              # one job per chunk: 13 in a share
            pool.run_jobs([[(native, ins[i:i + 1], outs[i:i + 1]) for i in range(a, b)]
                           for a, b in zip(cuts[:-1], cuts[1:])])
            np.testing.assert_array_equal(out, want)
            kept = [JobList(share) for share in shares]       # job words made once, kept
            for _ in range(2):
                out[:] = np.nan
                pool.run_jobs(kept)
                np.testing.assert_array_equal(out, want)
            assert all(len(share.words) == 1 for share in kept)   # one thread each
            first = [next(iter(share.words.values())) for share in kept]
            pool.run_jobs(kept)
            assert all(next(iter(s.words.values())) is w for s, w in zip(kept, first))
            if workers > 1:
                with pytest.raises(ValueError, match="shares of jobs"):
                    pool.run_jobs(shares + shares)
        finally:
            pool.close()


def test_a_forked_child_gets_pool_threads_of_its_own():
    """A child forked after the pool started has none of its threads: the pool starts new
    ones instead of waiting for threads that do not exist there."""
    import os
    pool = WorkerPool(2, "test_fork")
    try:
        assert pool.run(lambda s: s + 1, [0, 1]) == [1, 2]
        pid = os.fork()
        if pid == 0:                                   # the child: must not hang
            try:
                ok = pool.run(lambda s: (s, threading.current_thread().name), [0, 1])
                os._exit(0 if ok[1][0] == 1 and ok[1][1].startswith("test_fork") else 3)
            except BaseException:
                os._exit(4)
        deadline = time.time() + 30
        while time.time() < deadline:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            time.sleep(0.01)
        else:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            pytest.fail("the forked child's pool hung")
        assert os.waitstatus_to_exitcode(status) == 0
        assert pool.run(lambda s: s * 2, [1, 2]) == [2, 4]   # the parent's pool still works
    finally:
        pool.close()


def test_an_interrupted_wait_does_not_let_the_next_task_overwrite_a_running_one():
    """If the caller's wait is interrupted (a KeyboardInterrupt in ``collect``; here: a task
    posted and never collected), the next task is posted only after the running one ended."""
    pool = WorkerPool(2, "test_interrupt")
    try:
        t = pool._threads[0]
        started = threading.Event()

        def slow(s):
            started.set()
            time.sleep(0.2)
            return s

        t.post_python(slow, [7])
        started.wait(5)
        t2 = time.perf_counter()
        assert pool.run(lambda s: s, [0, 1]) == [0, 1]     # posts after the slow task ended
        assert time.perf_counter() - t2 > 0.1
        assert t.results() == [(True, 1)]
    finally:
        pool.close()


def test_start_jobs_runs_a_share_while_the_caller_works_and_reports_its_failure():
    import numpy as np

    from bcmhe_ros.core import layout_kernels
    kn = layout_kernels.kernels()
    head = np.zeros(4, np.int64)                       # no frames: any chunk is outside them
    par = np.array([0, 0, 4], np.int64)
    L, Y, A = np.zeros((4, 2)), np.zeros((4, 2)), np.zeros(4)
    ins = np.array([[head.ctypes.data, par.ctypes.data]], np.int64)
    outs = np.array([[L.ctypes.data, Y.ctypes.data, A.ctypes.data]], np.int64)
    bad = JobList([(kn.state_rows, ins, outs)])
    assert WorkerPool(1, "test_async").start_jobs(bad) is False   # no pool thread: nothing
    pool = WorkerPool(2, "test_async")
    try:
        assert pool.start_jobs(bad)
        with pytest.raises(RuntimeError, match=r"code 2\)"):
            pool.finish_jobs()
        pool.finish_jobs()                                 # nothing pending any more
        assert pool.start_jobs(bad)
        with pytest.raises(RuntimeError, match=r"code 2\)"):
            pool.run_jobs([[], []])                        # finishes the pending share first
        frames = np.zeros((1, 3), np.int64)               # one frame of 2 rows (map row 0)
        keep = (np.zeros(2, np.int64), np.full((2, 2), 7.0), np.ones((1, 2)))
        frames[0] = (2, keep[0].ctypes.data, keep[1].ctypes.data)
        head[:] = (frames.ctypes.data, 1, keep[2].ctypes.data, 1)
        assert pool.start_jobs(JobList([(kn.state_rows, ins, outs)]))
        pool.finish_jobs()
        np.testing.assert_array_equal(Y, [[7, 7], [7, 7], [0, 0], [0, 0]])  # ran, padded
        np.testing.assert_array_equal(L, [[1, 1], [1, 1], [0, 0], [0, 0]])
        np.testing.assert_array_equal(A, [1, 1, 0, 0])
    finally:
        pool.close()
