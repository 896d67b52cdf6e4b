"""The chunk arrays and job tables the stages keep from tick to tick (per chunk plan, per
number of landmarks): a stage that solves problem after problem of changing sizes, growing
and shrinking, returns what a fresh computation returns, bit for bit, and a whole run with the
C layouts equals the run with the numpy layouts."""
import numpy as np
import pytest

from bcmhe_ros.core.arrival_cost import ArrivalCost
from bcmhe_ros.core.landmark_subproblem import LandmarkStage
from bcmhe_ros.core.models import Models
from bcmhe_ros.core.settings import EstimatorSettings
from bcmhe_ros.core.state_subproblem import StateStage
from bcmhe_ros.eval import benchmark
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.eval.feed import feed_ticks

# bearings per window state of successive solves: one chunk plan, another, the first again
# (its kept tables), larger ones (the arrays grow), a small one
STATE_COUNTS = [[90] * 11, [700, 50, 1100] + [300] * 8, [90] * 11, [1500] * 11,
                [0, 5] + [40] * 9, [700, 50, 1100] + [300] * 8]


def _bearings(z, L):
    """Body-frame unit bearings of landmarks L (m, 2) from pose z."""
    d = L - z[:2]
    c, s = np.cos(z[2]), np.sin(z[2])
    b = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def _state_problem(rng, counts):
    W = len(counts)
    truth = np.cumsum(np.tile([0.05, 0.01, 0.002], (W, 1)), axis=0)
    U = np.diff(truth, axis=0) + rng.normal(0, 1e-3, (W - 1, 3))
    means, frames = [], []
    for t, m in enumerate(counts):
        L = truth[t, :2] + rng.uniform(-3, 3, (m, 2))
        y = _bearings(truth[t], L)
        frames.append((L, y + rng.normal(0, 0.03, (m, 2)), None))
        means.append(L)
    means = np.concatenate(means)
    order = rng.permutation(means.shape[0])          # map rows in another order
    rows_of = np.empty_like(order)
    rows_of[order] = np.arange(order.size)
    at, by_rows = 0, []
    for L, y, _ in frames:
        by_rows.append((rows_of[at:at + L.shape[0]].astype(np.int64), y, None))
        at += L.shape[0]
    Z0 = truth + rng.normal(0, 0.02, truth.shape)
    return (Z0, truth[0], np.eye(3) * 1e-4, U), frames, by_rows, np.ascontiguousarray(means[order])


@pytest.mark.parametrize("workers", [1, 2])
def test_the_state_stage_keeps_its_tables_between_solves(workers):
    rng = np.random.default_rng(7)
    kept = StateStage(2, np.eye(3) * 1e-5, np.eye(2) * 1e-3, workers=workers)
    assert kept.lays_out_in_c
    for counts in STATE_COUNTS:
        args, frames, by_rows, means = _state_problem(rng, counts)
        fresh = StateStage(2, np.eye(3) * 1e-5, np.eye(2) * 1e-3, workers=workers)
        want = fresh.solve(*args, frames)                # the numpy layout, new arrays
        fresh.close()
        got = kept.solve(*args, by_rows, means)
        assert np.array_equal(got[0], want[0]) and got[1] == want[1]
        assert np.abs(got[0] - args[0]).max() < 0.1
    assert len(kept._cache) >= 3                       # plans kept, and reused
    kept.close()


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_the_arrival_cost_keeps_its_tables_between_ticks(workers):
    s = EstimatorSettings()
    ac = ArrivalCost(Models(s.robot, s.dt_odo, s.m), np.eye(2) * 1e-3, np.eye(2) * 0.009,
                     True, workers)
    assert ac.lays_out_in_c
    rng = np.random.default_rng(3)
    n_map = 2000
    means = rng.uniform(-3, 3, (n_map, 2))
    B = rng.normal(size=(n_map, 2, 2))
    covs = B @ np.swapaxes(B, 1, 2) * 1e-2 + np.eye(2) * 1e-3
    for n in (300, 1300, 300, 5, 1800, 300):
        rows = rng.permutation(n_map)[:n]
        l_before = means[rows] + rng.normal(0, 0.01, (n, 2))
        z = rng.normal(size=3)
        A = rng.normal(size=(3, 3))
        P_plus = A @ A.T * 1e-3 + np.eye(3) * 1e-4
        want_covs = covs.copy()
        want_covs[rows] = ac.correct_landmarks(z, P_plus, l_before, covs[rows])
        want_P = ac.correct_state(z, P_plus, means[rows], want_covs[rows])
        got_P = ac.correct_rows(z, P_plus, rows, l_before, means, covs, True)
        assert np.array_equal(covs, want_covs) and np.array_equal(got_P, want_P)
    ac.close()


def _estimates(settings, ticks):
    return [(e.pose, e.pose_covariance, np.asarray(e.map.means), np.asarray(e.map.covariances))
            for _, e in feed_ticks(ticks, settings)]


def test_a_run_with_the_c_layouts_equals_the_run_with_the_numpy_layouts(monkeypatch):
    """~300 landmarks seen, their number changing tick by tick, two workers: every pose,
    covariance and map, bit for bit."""
    cfg, ticks = benchmark.dense_ticks(300, 2.0)
    settings = settings_for_scenario(cfg, "paper", workers=2, max_frame_points=10 ** 6,
                                     horizon=10)
    in_c = _estimates(settings, ticks)
    for cls in (LandmarkStage, StateStage, ArrivalCost):
        monkeypatch.setattr(cls, "lays_out_in_c", property(lambda self: False))
    in_numpy = _estimates(settings, ticks)
    assert len(in_c) == len(in_numpy) == len(ticks)
    for a, b in zip(in_c, in_numpy):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    seen = [t.bearings.ids.size for t in ticks]
    assert min(seen) > 250 and len(set(seen)) > 5        # the number seen changes


def test_kept_arrays_shrink_after_one_huge_tick():
    """A first frame that sees the whole map (a bag's first frame, the map-size benchmark)
    does not leave arrays of its size held for the rest of the run."""
    s = EstimatorSettings()
    ac = ArrivalCost(Models(s.robot, s.dt_odo, s.m), np.eye(2) * 1e-3, np.eye(2) * 0.009,
                     True, 2)
    rng = np.random.default_rng(4)
    n_map = 30000
    means = rng.uniform(-3, 3, (n_map, 2))
    covs = np.tile(np.eye(2) * 1e-2, (n_map, 1, 1))
    z, P_plus = np.zeros(3), np.eye(3) * 1e-3
    for n in (n_map, 300):
        rows = rng.permutation(n_map)[:n]
        want = ac.correct_state(z, P_plus, means[rows],
                                ac.correct_landmarks(z, P_plus, means[rows], covs[rows]))
        got = ac.correct_rows(z, P_plus, rows, means[rows], means, covs, True)
        assert np.array_equal(got, want)
        held = ac._buffers[0].shape[0]
    assert held <= 4 * 512                     # the arrays of one 300-row tick, not 30,000
    ac.close()


@pytest.mark.parametrize("workers", [1, 2])
def test_the_state_subproblem_runs_the_arrival_cost_in_its_serial_gaps(workers):
    """StateStage.solve(alongside=): with two workers each Gauss-Newton step's serial part
    lets the pool thread run one chunk of the arrival cost's corrections; the solve and the
    corrections are those of running them one after the other, bit for bit."""
    rng = np.random.default_rng(11)
    args, frames, by_rows, means = _state_problem(rng, [1100] * 11)
    stage = StateStage(2, np.eye(3) * 1e-5, np.eye(2) * 1e-3, workers=workers)
    s = EstimatorSettings()
    ac = ArrivalCost(Models(s.robot, s.dt_odo, s.m), np.eye(2) * 1e-3, np.eye(2) * 0.009,
                     True, workers)
    n = 1000
    rows = rng.permutation(means.shape[0])[:n]
    covs = np.tile(np.eye(2) * 1e-2, (means.shape[0], 1, 1))
    z, P_plus = np.array([0.1, 0.2, 0.3]), np.eye(3) * 1e-3
    l_before = means[rows] + rng.normal(0, 0.01, (n, 2))
    want_covs = covs.copy()
    want_P = ac.correct_rows(z, P_plus, rows, l_before, means, want_covs)
    want_Z = stage.solve(*args, by_rows, means)
    corrections = ac.prepare_rows(z, P_plus, rows, l_before, means, covs)
    pending = list(corrections.chunks)
    assert len(pending) == 2
    got_Z = stage.solve(*args, by_rows, means, None, pending)
    taken = len(corrections.chunks) - len(pending)
    assert taken == (2 if workers == 2 else 0)        # one chunk per Gauss-Newton step
    if taken:
        assert np.array_equal(covs[rows], want_covs[rows])     # ran, before the rest
    corrections.run(taken)
    assert np.array_equal(got_Z[0], want_Z[0]) and got_Z[1] == want_Z[1]
    assert np.array_equal(covs, want_covs) and np.array_equal(corrections.result(), want_P)
    stage.close()
    ac.close()


def test_two_estimators_stepping_at_once_in_two_threads_give_their_own_estimates():
    """Two Algorithm 1 estimators with two workers each, run side by side in two threads on
    a dense map: each gets exactly the estimates of a run alone (their pool threads never
    share a work array of the layout kernels, which are one per process)."""
    import threading
    cfg, ticks = benchmark.dense_ticks(300, 1.5)
    settings = settings_for_scenario(cfg, "paper", workers=2, max_frame_points=10 ** 6,
                                     horizon=10)
    alone = _estimates(settings, ticks)
    out = [None, None]

    def run(i):
        out[i] = _estimates(settings, ticks)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for got in out:
        assert got is not None and len(got) == len(alone)
        for a, b in zip(got, alone):
            assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_casadi_expressions_are_built_under_the_symbolic_lock(monkeypatch):
    """CasADi can release the GIL inside its calls and shares cached constant nodes between
    graphs, so two estimators built at once in two threads once crashed the process. Every
    ca.jacobian / ca.Function made while building an estimator (any method) or one of the
    stages' functions is made with ``SYMBOLIC_LOCK`` held by the building thread."""
    import casadi as ca

    from bcmhe_ros.core import arrival_cost, landmark_subproblem, state_subproblem
    from bcmhe_ros.core import window_landmarks
    from bcmhe_ros.core.casadi_eval import SYMBOLIC_LOCK
    from bcmhe_ros.core.estimator import BcdMhe
    from bcmhe_ros.core.settings import profile

    held = []
    for name in ("jacobian", "Function"):
        original = getattr(ca, name)

        def spy(*args, _original=original, **kwargs):
            held.append(SYMBOLIC_LOCK._is_owned())
            return _original(*args, **kwargs)
        monkeypatch.setattr(ca, name, spy)
    for name in ("anchored", "paper", "batch"):
        BcdMhe(profile(name)).close()
    landmark_subproblem.build_landmark_solver(5, 2, 1.0)
    arrival_cost.build_corrections()
    window_landmarks.build_landmark_block(5)
    state_subproblem.build_bearing_block()
    assert len(held) > 20 and all(held), (len(held), held.count(False))
