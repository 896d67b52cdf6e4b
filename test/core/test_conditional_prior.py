"""The anchored arrival cost's algebra: cross-covariance, re-entry, the attachment slots."""
import numpy as np
import pytest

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
        if problem['eta'] is not None and not found:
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
    back = p1['E'][:, p1['eta']] == 1.0                  # anchored to the re-entry drift
    assert 0 < back.sum() < back.size
    np.testing.assert_allclose(p3['Ci'][back], p1['Ci'][back] / 3.0, rtol=1e-9)
    np.testing.assert_array_equal(p3['Ci'][~back], p1['Ci'][~back])
