"""Algorithm 1 (``Algorithm1``, method ``bcd``) wired as the paper says: what each stage of a tick receives.

Spies wrap the stages of one estimator and record their inputs; every input is checked
against the window records and the stages' own outputs, so a window one state short, a prior
from the wrong tick, a correction fed stale blocks or a missing sweep shows up exactly.
"""
from __future__ import annotations

import numpy as np
import pytest

from bcmhe_ros.core.algorithm import Algorithm1
from bcmhe_ros.core.estimator import BcdMhe
from bcmhe_ros.core.settings import EstimatorSettings, profile
from bcmhe_ros.eval.evaluation import settings_for_scenario
from sim_ros import Simulator, load_scenario

N = 4


class Spy:
    """Wraps ``owner.name``; ``calls`` holds (deep-copied args, result) of every call."""

    def __init__(self, owner, name):
        self.calls = []
        original = getattr(owner, name)

        def spy(*args):
            copies = [np.array(a, copy=True) if isinstance(a, np.ndarray) else
                      [tuple(np.array(x, copy=True) for x in f) for f in a] if isinstance(a, list)
                      else a for a in args]
            result = original(*args)
            self.calls.append((copies, result))
            return result

        setattr(owner, name, spy)


def spied_run(settings, n_ticks=3 * N, seed=2):
    cfg = load_scenario('circle', {'duration': 10.0})
    ticks = Simulator(cfg, seed=seed).run()[:n_ticks]
    est = Algorithm1(settings)
    # the landmark stage's and the arrival cost's inputs as numpy lays them out
    # (LandmarkStage.solve, ArrivalCost.correct_*), spied on here; the C layouts of the same
    # inputs are tested equal in test_layout_kernels.py
    est.landmark_stage._kernels = None
    est.arrival._kernels = None
    spies = {name: Spy(est.landmark_stage, 'solve') if name == 'landmarks' else
             Spy(est.state_stage, 'solve') if name == 'states' else Spy(est.arrival, name)
             for name in ('landmarks', 'states', 'predict', 'correct_landmarks',
                          'correct_state')}
    records, estimates = [], []
    for t in ticks:
        y = t.bearings
        calls_before = {n: len(s.calls) for n, s in spies.items()}
        if t.k == 0:
            e = est.start(y.stamp_ns, y.ids, y.bearings)
        else:
            e = est.step(y.stamp_ns, np.stack([w.omega for w in t.odometry]), t.inertial.delta,
                         y.ids, y.bearings)
        calls = {n: s.calls[calls_before[n]:] for n, s in spies.items()}
        records.append(dict(tick=t, est=e, calls=calls, window=list(est.window),
                            u=None if t.inertial is None else t.inertial.delta))
        estimates.append(e)
    est.close()
    return records


@pytest.fixture(scope='module')
def paper_run():
    cfg = load_scenario('circle', {'duration': 10.0})
    return spied_run(settings_for_scenario(cfg, 'paper', horizon=N))


def test_moving_phase_window_has_n_plus_1_states_from_z_hat_k_minus_n(paper_run):
    for k in range(N, len(paper_run)):
        r = paper_run[k]
        (args, _), = r['calls']['landmarks']
        Z = args[3]                                   # (3, W)
        previous = paper_run[k - 1]['window']
        assert Z.shape == (3, N + 1), k
        past = previous[-N:]
        assert [p.k for p in past] == list(range(k - N, k))
        np.testing.assert_array_equal(Z[:, :N].T, np.stack([p.z_hat for p in past]))
        (pred_args, (z_plus, _)), = r['calls']['predict']
        np.testing.assert_array_equal(Z[:, N], z_plus)
        np.testing.assert_array_equal(pred_args[0], previous[-1].z_hat)


def test_initialisation_phase_uses_the_growing_window(paper_run):
    for k in range(1, N):
        (args, _), = paper_run[k]['calls']['landmarks']
        assert args[3].shape == (3, k + 1)
        assert paper_run[k]['calls']['states'] == []          # no (P_k,z) while k < N
        (_, (z_plus, _)), = paper_run[k]['calls']['predict']
        np.testing.assert_array_equal(paper_run[k]['est'].pose, z_plus)   # z_hat_k = z^+_k


def test_landmark_priors_are_the_k_minus_n_snapshot_or_the_initialisation(paper_run):
    """Born at or before k-N: (l_hat, Pi_jj) as they were at k-N; born later: initialisation.
    The boundary (born exactly at k-N) is checked explicitly."""
    boundary_checked = 0
    for k in range(N, len(paper_run)):
        r = paper_run[k]
        (args, _), = r['calls']['landmarks']
        prior_mean, prior_info = args[1], args[2]
        start = paper_run[k - 1]['window'][-N]             # the record of tick k-N
        assert start.k == k - N
        est = r['est']
        row = {int(j): i for i, j in enumerate(est.landmark_ids)}
        born = {int(j): b for b in range(k + 1) for j in paper_run[b]['est'].new_ids}
        for n, j in enumerate(est.seen_ids.tolist()):
            i = row[j]
            if born[j] <= k - N:
                np.testing.assert_array_equal(prior_mean[n], start.landmarks.means[i])
                np.testing.assert_allclose(prior_info[n], np.linalg.inv(start.landmarks.covariances[i]),
                                           rtol=1e-12)
                boundary_checked += born[j] == k - N
            else:
                first = paper_run[born[j]]['calls']['correct_landmarks'][0][0]
                # the initialisation is what entered the first landmark correction
                pos = list(paper_run[born[j]]['est'].seen_ids).index(j)
                np.testing.assert_array_equal(prior_mean[n], first[2][pos])
    assert boundary_checked > 0, 'no landmark first seen exactly at k-N was exercised'


def test_state_subproblem_gets_the_k_minus_n_prior_and_the_window_increments(paper_run):
    for k in range(N, len(paper_run)):
        r = paper_run[k]
        (args, (Z, _)), = r['calls']['states']
        Z0, z_prior, P_prior, U = args[0], args[1], args[2], args[3]
        start = paper_run[k - 1]['window'][-N]
        np.testing.assert_array_equal(z_prior, start.z_hat)
        np.testing.assert_array_equal(P_prior, start.P_zz)
        expected_U = np.stack([paper_run[i]['u'] for i in range(k - N + 1, k + 1)])
        np.testing.assert_array_equal(U, expected_U)
        assert Z0.shape == (N + 1, 3)
        np.testing.assert_array_equal(r['est'].pose, Z[-1])          # z_hat_k = zeta*_k


def test_arrival_cost_corrections_get_the_right_blocks(paper_run):
    """Landmark correction: the blocks and l_hat from before this tick; state correction: the
    landmark blocks just corrected and l_hat_k just solved."""
    for k in range(1, len(paper_run)):
        r = paper_run[k]
        est = r['est']
        seen = [list(est.landmark_ids).index(j) for j in est.seen_ids]
        (cl_args, cl_out), = r['calls']['correct_landmarks']
        (cs_args, cs_out), = r['calls']['correct_state']
        (_, (z_plus, P_plus)), = r['calls']['predict']
        np.testing.assert_array_equal(cl_args[0], z_plus)
        np.testing.assert_array_equal(cl_args[1], P_plus)
        prev = paper_run[k - 1]['est']
        prev_row = {int(j): i for i, j in enumerate(prev.landmark_ids)}
        for n, j in enumerate(est.seen_ids.tolist()):
            if j in prev_row:
                np.testing.assert_array_equal(cl_args[2][n], prev.landmarks[prev_row[j]])
                np.testing.assert_array_equal(cl_args[3][n], prev.landmark_covariances[prev_row[j]])
        np.testing.assert_array_equal(cs_args[2], est.landmarks[seen])        # solved l_hat_k
        np.testing.assert_array_equal(cs_args[3], cl_out)                     # corrected blocks
        np.testing.assert_array_equal(est.landmark_covariances[seen], cl_out)
        np.testing.assert_array_equal(est.pose_covariance, cs_out)


def test_tick_zero_keeps_the_known_pose():
    s = EstimatorSettings(horizon=N)
    with BcdMhe(s) as est:
        e = est.start(0, [1, 2], [[1.0, 0.1], [0.2, 1.0]])
    np.testing.assert_array_equal(e.pose, np.asarray(s.initial_pose))
    np.testing.assert_array_equal(e.pose_covariance, np.diag(s.initial_pose_variance))
    assert list(e.new_ids) == [1, 2] and e.k == 0


def test_more_sweeps_solve_the_landmarks_again_at_the_new_window():
    cfg = load_scenario('circle', {'duration': 10.0})
    run = spied_run(settings_for_scenario(cfg, 'paper', horizon=N, bcd_sweeps=3), n_ticks=N + 3)
    for k in range(N, N + 3):
        calls = run[k]['calls']
        assert len(calls['landmarks']) == 3 and len(calls['states']) == 3
        for sweep in (1, 2):
            Z_used = calls['landmarks'][sweep][0][3]
            Z_solved = calls['states'][sweep - 1][1][0]
            np.testing.assert_array_equal(Z_used, Z_solved.T)


def test_window_holds_ticks_k_minus_n_to_k(paper_run):
    for k, r in enumerate(paper_run):
        assert [w.k for w in r['window']] == list(range(max(0, k - N), k + 1))


def test_estimator_rejects_malformed_input_without_changing_state():
    est = BcdMhe(EstimatorSettings())
    est.start(0, [1, 2], [[1.0, 0.0], [0.0, 1.0]])
    W = np.full((10, 2), 3.0)
    with pytest.raises(ValueError, match="duplicate"):
        est.step(100_000_000, W, [0.01, 0, 0], [3, 3], [[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="finite"):
        est.step(100_000_000, W, [0.01, 0, 0], [3], [[np.nan, 0.0]])
    with pytest.raises(ValueError, match="wheel_speeds"):
        est.step(100_000_000, W[:5], [0.01, 0, 0], [3], [[1.0, 0.0]])
    assert est.k == 0
    e = est.step(100_000_000, W, [0.01, 0, 0], [1, 3], [[1.0, 0.0], [0.0, 1.0]])
    assert e.k == 1 and np.all(np.isfinite(e.pose)) and set(e.landmark_ids) == {1, 2, 3}


def test_settings_errors_name_the_field():
    with pytest.raises(ValueError, match="horizon"):
        EstimatorSettings(horizon=0)
    with pytest.raises(ValueError, match="dt_vis"):
        EstimatorSettings(dt_vis=0.105)
    with pytest.raises(ValueError, match="r_vis"):
        EstimatorSettings(r_vis=(0.001,))
    with pytest.raises(ValueError, match="q_odo"):
        EstimatorSettings(q_odo=(0.009, -1.0))
    with pytest.raises(ValueError, match="window_states"):
        EstimatorSettings(window_states="future")
    with pytest.raises(ValueError, match="unknown"):
        EstimatorSettings.from_mapping({"horizn": 3})
    with pytest.raises(ValueError, match="profile"):
        profile("fast")
    assert EstimatorSettings(q_odo=(0.0, 0.0)).q_odo == (0.0, 0.0)      # >= 0 is allowed


def test_estimate_is_none_before_start():
    assert BcdMhe(EstimatorSettings()).estimate() is None


def test_odometry_increment_is_f_dis_from_the_latest_estimate():
    s = EstimatorSettings()
    with BcdMhe(s) as est:
        est.start(0, [], np.zeros((0, 2)))
        e = est.step(100_000_000, np.full((10, 2), 2.0), [0.02, 0.0, 0.0], [], np.zeros((0, 2)))
        W = np.full((10, 2), [3.0, 2.5])
        np.testing.assert_array_equal(est.odometry_increment(W),
                                      est.models.f_dis_np(e.pose, W) - e.pose)


def test_uncompiled_run_equals_the_compiled_one():
    """``compile_functions: false`` (no C compiler): CasADi evaluates the same chunk functions
    of the landmark and state subproblems and of the arrival cost; a 5-s run of ``paper``
    gives the compiled run's poses and covariances to rounding."""
    from bcmhe_ros.eval.feed import feed_ticks
    cfg = load_scenario('circle', {'duration': 5.0})
    ticks = Simulator(cfg, seed=1).run()
    runs = [[(e.pose, e.pose_covariance) for _, e in feed_ticks(
        ticks, settings_for_scenario(cfg, 'paper', compile_functions=flag))]
        for flag in (True, False)]
    assert len(runs[0]) == len(ticks) == len(runs[1])
    for (p1, c1), (p2, c2) in zip(*runs):
        np.testing.assert_allclose(p2, p1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(c2, c1, rtol=1e-7, atol=1e-15)


def test_window_bearings_in_c_equal_the_numpy_layout():
    """Algorithm 1's window bearings of the landmarks seen now (``gil_free.window_bearings``)
    equal numpy's fancy-index layout bit for bit: rows not seen now skipped, empty frames,
    frames that miss landmarks; a row outside the map is refused, the scratch left clean."""
    from bcmhe_ros.core import gil_free
    assert gil_free.library() is not None
    rng = np.random.default_rng(11)
    engines = [Algorithm1(profile("paper", compile_functions=c)) for c in (True, False)]
    n_map = 700
    for e in engines:
        e.map.admit(np.arange(n_map) + 1000, k=0)
    rows = np.sort(rng.choice(n_map, 300, replace=False))
    frames = []
    for w in range(11):
        m = 0 if w == 3 else int(rng.integers(50, 400))
        r = np.sort(rng.choice(n_map, m, replace=False)).astype(np.int64)
        frames.append((r, rng.normal(size=(m, 2))))
    frames.append((rows, rng.normal(size=(rows.size, 2))))
    (Yc, Ac), (Yn, An) = (e._window_measurements(rows, frames) for e in engines)
    np.testing.assert_array_equal(Yc, Yn)
    np.testing.assert_array_equal(Ac, An)
    assert Ac.sum() > rows.size and Ac[:, -1].all() and not Ac[:, 3].any()
    bad = frames[:1] + [(np.array([5, 10 ** 7], np.int64), np.ones((2, 2)))]
    with pytest.raises(ValueError, match="window frame 1 holds a row outside the map"):
        engines[0]._window_measurements(rows, bad)
    assert np.all(engines[0]._where == -1)
    for e in engines:
        e.close()
