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
