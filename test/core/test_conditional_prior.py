"""The anchored arrival cost's algebra: cross-covariance, re-entry, the attachment slots."""
import numpy as np
import pytest

from bcmhe_ros.core.anchored_mhe import CROSS_SHRINK, MAX_DRIFTS, chain_covariance, drift_groups
from bcmhe_ros.core.conditional_prior import Attachments, cross_covariance

RNG = np.random.default_rng(11)


def spd(n=3, scale=1.0):
    A = RNG.normal(size=(n, n))
    return scale * (A @ A.T + 0.3 * np.eye(n))


def test_cross_covariance_is_the_smaller_of_two_ordered_covariances():
    Pa = spd()
    D = spd(scale=0.5)
    np.testing.assert_allclose(cross_covariance(Pa, Pa + D), Pa, atol=1e-12)   # random walk
    np.testing.assert_allclose(cross_covariance(Pa + D, Pa), Pa, atol=1e-12)   # then corrected


@pytest.mark.parametrize("trial", range(20))
def test_cross_covariance_always_gives_a_valid_joint(trial):
    Pa, Pb = spd(), spd()
    X = cross_covariance(Pa, Pb)
    joint = np.block([[Pa, X], [X.T, Pb]])
    assert np.linalg.eigvalsh(0.5 * (joint + joint.T)).min() > -1e-10


def test_attachments_keep_the_conditional_before_the_current_visit():
    a = Attachments()
    a.grow(3)
    rows = np.array([0, 2])
    for k in (5, 6, 7):                        # one visit, ticks 5..7
        a.record(rows, k, np.full((2, 2), k), np.zeros((2, 2, 3)), np.eye(2)[None].repeat(2, 0),
                 np.eye(3))
    got = a.before(rows, 10)
    assert got["tick"].tolist() == [7, 7] and got["l"][0, 0] == 7
    a.record(rows[:1], 30, np.full((1, 2), 30.0), np.zeros((1, 2, 3)), np.eye(2)[None], np.eye(3))
    got = a.before(np.array([0, 1, 2]), 25)   # row 0's current visit began after 25
    assert got["tick"].tolist() == [7, -1, 7] and got["l"][0, 0] == 7
    got = a.before(np.array([0]), 31)
    assert got["tick"].tolist() == [30]


def _first_reentry(scenario, reentry_inflation):
    """The window problem of the first tick at which a landmark re-enters the window (the
    paper's circle, seed 0), and its tick."""
    from bcmhe_ros.core.tick_assembler import TickAssembler
    from bcmhe_ros.eval.evaluation import settings_for_scenario
    from bcmhe_ros.eval.feed import feed_ticks
    from sim_ros import Simulator, load_scenario

    cfg = load_scenario(scenario)
    assembler = TickAssembler(settings_for_scenario(cfg, 'anchored',
                                                    reentry_inflation=reentry_inflation))
    engine = assembler.estimator.engine
    window_problem, found = engine._window_problem, {}

    def spy(win):
        problem = window_problem(win)
        if problem['drift'] is not None and not found:
            found.update(k=win[-1].k, problem=problem)
        return problem

    engine._window_problem = spy
    try:
        for _ in feed_ticks(Simulator(cfg, seed=0).ticks(), assembler=assembler):
            if found:
                break
    finally:
        assembler.close()
    assert found, 'no landmark re-entered the window'
    return found['k'], found['problem']


def test_a_reentering_landmark_has_its_conditional_widened_by_reentry_inflation_only():
    """Up to the first re-entry the runs are the same; there the re-entering landmarks'
    arrival-cost information is 1 / reentry_inflation of what it is with 1, and every other
    landmark's is unchanged (method item 8)."""
    k1, p1 = _first_reentry('circle', 1.0)
    k3, p3 = _first_reentry('circle', 3.0)
    assert k1 == k3 and np.array_equal(p1['rows'], p3['rows'])
    back = p1['E'][:, p1['drift']['slots']].sum(axis=1) == 1.0   # anchored to a drift
    assert 0 < back.sum() < back.size
    np.testing.assert_allclose(p3['Ci'][back], p1['Ci'][back] / 3.0, rtol=1e-9)
    np.testing.assert_array_equal(p3['Ci'][~back], p1['Ci'][~back])


def test_drift_groups_split_the_old_anchors_at_their_largest_gaps_in_time():
    ticks = np.array([102, 5, 300, 7, 5, 100])
    assert drift_groups(ticks, 0).tolist() == [0] * 6            # one shared drift
    assert drift_groups(ticks, 50).tolist() == [1, 0, 2, 0, 0, 1]
    assert drift_groups(ticks, 500).tolist() == [0] * 6
    assert drift_groups(np.zeros(0, np.int64), 50).size == 0
    many = np.array([0, 100, 150, 400, 1000, 1010, 2000])        # gaps 100 50 250 600 10 990
    got = drift_groups(many, 20)
    assert got.max() == MAX_DRIFTS - 1                            # capped: the 3 largest gaps
    assert got.tolist() == [0, 0, 0, 1, 2, 2, 3]


def test_chain_covariance_is_a_valid_random_walk_through_time():
    Q = spd(scale=0.01)
    P = [t * Q for t in (1.0, 3.0, 4.0, 9.0)]                      # a random walk, oldest first
    J = chain_covariance(P)
    assert np.linalg.eigvalsh(J).min() > 0
    for i in range(4):
        np.testing.assert_allclose(J[3 * i:3 * i + 3, 3 * i:3 * i + 3], P[i], atol=1e-15)
        for j in range(i):                 # Cov(e_i, e_j) = shrink^(i - j) P_j (min: the older)
            np.testing.assert_allclose(J[3 * i:3 * i + 3, 3 * j:3 * j + 3],
                                       CROSS_SHRINK ** (i - j) * P[j], rtol=1e-9, atol=1e-15)
    pair = chain_covariance(P[:2])
    X = CROSS_SHRINK * cross_covariance(P[0], P[1])
    np.testing.assert_array_equal(pair[3:, :3], X.T)              # the one-drift joint, as it was
    for trial in range(20):                                       # any covariances: still valid
        J = chain_covariance([spd() for _ in range(5)])
        assert np.linalg.eigvalsh(J).min() > 0


def test_old_anchors_far_apart_in_time_get_separate_correlated_drifts():
    """circle3, seed 0, reentry_drift_gap 10 ticks: the first window with two drifts holds
    re-entering landmarks of anchors more than 10 ticks apart, each anchored to the drift of
    its group, and its joint prior (window start, drifts) is the chain's: positive definite,
    the drifts correlated with the start and with each other (heading: 0.34-0.64 here), the
    newer one more with the start."""
    from bcmhe_ros.core.tick_assembler import TickAssembler
    from bcmhe_ros.eval.evaluation import settings_for_scenario
    from bcmhe_ros.eval.feed import feed_ticks
    from sim_ros import Simulator, load_scenario

    from bcmhe_ros.eval.suite import resolve_scenario
    cfg = load_scenario(resolve_scenario('circle3'))
    assembler = TickAssembler(settings_for_scenario(cfg, 'anchored', reentry_drift_gap=10))
    engine = assembler.estimator.engine
    window_problem, found = engine._window_problem, {}

    def spy(win):
        problem = window_problem(win)
        if problem['drift'] is not None and problem['drift']['slots'].size > 1 and not found:
            ticks = engine.attachments.before(problem['rows'], win[0].k)['tick']
            found.update(problem=problem, ticks=ticks)
        return problem

    engine._window_problem = spy
    after, errors = 0, []
    try:
        for tick, est in feed_ticks(Simulator(cfg, seed=0).ticks(), assembler=assembler):
            if found:
                errors.append(np.linalg.norm(est.pose[:2] - tick.truth.pose[:2]))
                after += 1
                if after == 50:                   # solved with the extra drift slots, and on
                    break
        problems = assembler.problems()
    finally:
        assembler.close()
    assert found, 'no window had two drifts'
    assert after == 50 and problems == {}, problems
    assert max(errors) < 0.1, max(errors)                         # still on the track
    p, ticks = found['problem'], found['ticks']
    slots = p['drift']['slots']
    a = p['E'].argmax(axis=1)
    groups = [ticks[a == e] for e in slots]
    assert all(g.size for g in groups)
    for older, newer in zip(groups, groups[1:]):
        assert newer.min() - older.max() > 10                     # split where they lie apart
    J = p['drift']['J']
    assert J.shape == (3 + 3 * slots.size,) * 2 and np.linalg.eigvalsh(J).min() > 0
    sd = np.sqrt(np.diag(J))
    corr = J / np.outer(sd, sd)
    head = corr[2::3, 2::3]                                       # heading correlations
    off = head[~np.eye(head.shape[0], dtype=bool)]
    assert off.min() > 0.2 and off.max() < 0.99                   # correlated, not one drift
    assert np.all(np.diff(head[0, 1:]) > 0)       # the newer the drift, the closer to the start
