"""The C layout of Algorithm 1's landmark subproblems (core.layout_kernels): the same padded
inputs as the numpy layout, bit for bit, on every tick of a dense run for 1, 2 and 3 workers;
the 2x2 inverse is LAPACK's; bad rows stop the tick with an error, nothing read out of
bounds."""
import numpy as np
import pytest

from bcmhe_ros.core import algorithm, layout_kernels
from bcmhe_ros.core.batched import inv2_lu
from bcmhe_ros.core.landmark_map import LandmarkMap
from bcmhe_ros.core.landmark_subproblem import LandmarkStage
from bcmhe_ros.core.layout_kernels import LandmarkSources
from bcmhe_ros.eval import benchmark
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.eval.feed import feed_ticks

NAMES = ("p0", "prior mean", "prior information", "bearings", "association")


def test_the_kernels_are_built():
    assert layout_kernels.kernels() is not None


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_c_layout_equals_the_numpy_layout_on_every_tick(monkeypatch, workers):
    """A dense map (~300 seen, some born in the window, some older), N = 10 ticks of window
    growing then full: at each tick, before the solve, both layouts of the same inputs."""
    checked, differ = [], []
    solve = algorithm.Algorithm1._solve_landmarks

    def compare(self, frame, past, Z, problem=None):
        stage = self.landmark_stage
        assert stage.lays_out_in_c
        numpy_layout = stage.laid_out(self.map.means[frame.rows],
                                      *self._landmark_problem(frame, past))
        where = self._seen_places(frame.rows)
        try:
            frames = [(r.seen, r.bearings) for r in past] + [(frame.rows, frame.bearings)]
            c_layout = stage.solve_rows(frame.rows, self.map.means,
                                        LandmarkSources(self.map, past[0] if past else None,
                                                        where, frames),
                                        Z.T, self._Rinv, layout_only=True)
        finally:
            where[frame.rows] = -1
        assert c_layout[0] == numpy_layout[0]                       # the same chunks
        for name, a, b in zip(NAMES, numpy_layout[1:], c_layout[1:]):
            if not np.array_equal(a, b):
                differ.append((self.k + 1, name))
        old = self.map.born[frame.rows] <= past[0].k if past else np.zeros(0, bool)
        checked.append((frame.rows.size, int(old.sum())))
        return solve(self, frame, past, Z, problem)

    monkeypatch.setattr(algorithm.Algorithm1, "_solve_landmarks", compare)
    cfg, ticks = benchmark.dense_ticks(300, 2.0)
    settings = settings_for_scenario(cfg, "paper", workers=workers, max_frame_points=10 ** 6,
                                     horizon=10)
    assert len(list(feed_ticks(ticks, settings))) == len(ticks)
    assert differ == []
    assert len(checked) == len(ticks) and min(n for n, _ in checked) > 250
    assert max(old for _, old in checked) > 250        # priors read from the snapshot too


def _stage_and_map(covs, workers=2):
    n = covs.shape[0]
    lmap = LandmarkMap()
    rows, _ = lmap.admit(np.arange(n) + 100, k=0)
    lmap.initialise(rows, np.random.default_rng(0).normal(size=(n, 2)), covs)
    stage = LandmarkStage(3, 1.0, chunk=256, workers=workers, window=3)
    return stage, lmap, rows


def _sources(lmap, rows, frames):
    where = np.full(len(lmap), -1, np.int64)
    where[rows] = np.arange(rows.size)
    return LandmarkSources(lmap, None, where, frames)


def test_prior_information_is_lapacks_inverse_on_awkward_blocks():
    """Initial covariances with pivot ties, zeros, signed zeros and extreme scales (and
    non-symmetric ones): the kernel's blocks are inv2_lu's, i.e. np.linalg.inv's, transposed."""
    rng = np.random.default_rng(5)
    M = rng.normal(size=(600, 2, 2))
    M[::5, 1, 0], M[1::5, 0, 1], M[2::5, 0, 0] = 0.0, -0.0, 0.0
    M[3::5, 0, 0] = -M[3::5, 1, 0]
    M[4::5] *= 10.0 ** rng.integers(-150, 150, (M[4::5].shape[0], 1, 1))
    stage, lmap, rows = _stage_and_map(M)
    Y = np.tile([1.0, 0.0], (rows.size, 1))
    out = stage.solve_rows(rows, lmap.means, _sources(lmap, rows, [(rows, Y)]),
                           np.zeros((3, 1)), np.eye(2), layout_only=True)
    groups, PI = out[0], out[3]
    place = np.concatenate([np.arange(g[0][0], g[0][0] + sum(c[3] for c in g)) for g in groups])
    assert np.array_equal(PI[place], np.swapaxes(inv2_lu(M), 1, 2))
    assert np.array_equal(np.signbit(PI[place]), np.signbit(np.swapaxes(np.linalg.inv(M), 1, 2)))
    stage.close()


def test_bad_rows_and_singular_priors_stop_with_an_error():
    covs = np.broadcast_to(np.eye(2), (200, 2, 2)).copy()
    stage, lmap, rows = _stage_and_map(covs)
    Y = np.tile([1.0, 0.0], (rows.size, 1))
    outside = rows.copy()
    outside[150] = len(lmap) + 7                     # a window frame's row beyond the map
    with pytest.raises(RuntimeError, match=r"code 5\)"):
        stage.solve_rows(rows, lmap.means, _sources(lmap, rows, [(rows, Y), (outside, Y)]),
                         np.zeros((3, 2)), np.eye(2))
    seen = rows.copy()
    seen[190] = -4                                   # a seen row outside the map
    with pytest.raises(RuntimeError, match=r"code 1\)"):
        stage.solve_rows(seen, lmap.means, _sources(lmap, rows, [(rows, Y)]),
                         np.zeros((3, 1)), np.eye(2))
    lmap.initial_covariances[170] = 0.0              # singular: no prior information
    with pytest.raises(RuntimeError, match=r"code 2\)"):
        stage.solve_rows(rows, lmap.means, _sources(lmap, rows, [(rows, Y)]),
                         np.zeros((3, 1)), np.eye(2))
    with pytest.raises(ValueError, match="differ in number"):
        _sources(lmap, rows, [(rows, Y[:5])])
    stage.close()


@pytest.mark.parametrize("n", [1, 300, 512, 1300])
@pytest.mark.parametrize("workers", [1, 2, 3])
def test_arrival_correct_rows_equals_the_numpy_corrections(n, workers):
    """The arrival cost's corrections laid out in C (correct_rows: map rows, in place) against
    correct_landmarks then correct_state on gathered copies: the same blocks and Pi_zz, bit
    for bit, whatever the rows' order and the workers; without the state correction too."""
    from bcmhe_ros.core.arrival_cost import ArrivalCost
    from bcmhe_ros.core.models import Models
    from bcmhe_ros.core.settings import EstimatorSettings
    s = EstimatorSettings()
    models = Models(s.robot, s.dt_odo, s.m)
    rng = np.random.default_rng(n)
    n_map = n + 200
    means = rng.uniform(-3, 3, (n_map, 2))
    B = rng.normal(size=(n_map, 2, 2))
    covs = B @ np.swapaxes(B, 1, 2) * 1e-2 + np.eye(2) * 1e-3
    rows = rng.permutation(n_map)[:n]
    l_before = means[rows] + rng.normal(0, 0.01, (n, 2))
    z = np.array([0.3, 0.1, 0.4])
    A = rng.normal(size=(3, 3))
    P_plus = A @ A.T * 1e-3 + np.eye(3) * 1e-4
    ac = ArrivalCost(models, np.eye(2) * 1e-3, np.eye(2) * 0.009, True, workers)
    assert ac.lays_out_in_c
    ref_covs = covs.copy()
    ref_covs[rows] = ac.correct_landmarks(z, P_plus, l_before, covs[rows])
    ref_P = ac.correct_state(z, P_plus, means[rows], ref_covs[rows])
    for state in (True, False):
        got_covs = covs.copy()
        got_P = ac.correct_rows(z, P_plus, rows, l_before, means, got_covs, state)
        assert np.array_equal(got_covs, ref_covs)
        assert (np.array_equal(got_P, ref_P) if state else got_P is None)
    bad = rows.copy()
    bad[-1] = n_map + 3
    with pytest.raises(RuntimeError, match=r"code 2\)"):
        ac.correct_rows(z, P_plus, bad, l_before, means, covs.copy())
    ac.close()
