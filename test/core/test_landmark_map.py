"""The landmark map: rows in first-seen order, initialisation kept, growth keeps the rows."""
import numpy as np

from bcmhe_ros.core.landmark_map import LandmarkMap


def test_admit_adds_unknown_ids_in_first_seen_order():
    m = LandmarkMap()
    rows, new = m.admit(np.array([7, 3]), k=0)
    assert rows.tolist() == [0, 1] and new == [0, 1]
    rows, new = m.admit(np.array([3, 9, 7]), k=4)
    assert rows.tolist() == [1, 2, 0] and new == [1]
    assert m.ids.tolist() == [7, 3, 9] and m.born.tolist() == [0, 0, 4] and len(m) == 3


def test_initialise_sets_estimate_and_initialisation_and_updates_stay_apart():
    m = LandmarkMap()
    rows, _ = m.admit(np.array([1, 2]), k=0)
    means = np.array([[1.0, 2.0], [3.0, 4.0]])
    covs = np.stack([np.eye(2), 2 * np.eye(2)])
    m.initialise(rows, means, covs)
    m.means[rows[0]] = [9.0, 9.0]                 # the estimator updates in place
    m.covariances[rows[0]] *= 0.5
    np.testing.assert_array_equal(m.initial_means, means)
    np.testing.assert_array_equal(m.initial_covariances, covs)
    np.testing.assert_array_equal(m.means, [[9.0, 9.0], [3.0, 4.0]])
    np.testing.assert_array_equal(m.covariances[0], 0.5 * np.eye(2))


def test_growth_beyond_the_first_capacity_keeps_every_row():
    m = LandmarkMap()
    for k in range(5):
        ids = np.arange(10 * k, 10 * k + 10)
        rows, new = m.admit(ids, k)
        assert new == list(range(10))
        m.initialise(rows, np.stack([ids, -ids], 1).astype(float),
                     np.broadcast_to(np.eye(2) * (k + 1), (10, 2, 2)))
    assert len(m) == 50
    np.testing.assert_array_equal(m.ids, np.arange(50))
    np.testing.assert_array_equal(m.means[:, 0], np.arange(50))
    np.testing.assert_array_equal(m.born, np.repeat(np.arange(5), 10))
    np.testing.assert_array_equal(m.covariances[:, 0, 0], np.repeat(np.arange(1, 6), 10))
