"""The landmark map: rows in first-seen order, initialisation kept, growth keeps the rows."""
import numpy as np
import pytest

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


def test_published_snapshots_share_unchanged_chunks_and_never_change():
    """A snapshot is what the map was when published, however the map changes after it; the
    next snapshot rebuilds only the chunks of the rows changed (``fresh``)."""
    from bcmhe_ros.core.landmark_map import CHUNK
    m = LandmarkMap()
    n = 3 * CHUNK + 5
    rows, _ = m.admit(np.arange(100, 100 + n), k=0)
    m.initialise(rows, np.arange(2 * n, dtype=float).reshape(n, 2),
                 np.broadcast_to(np.eye(2), (n, 2, 2)))
    first = m.published()
    assert first.fresh.tolist() == list(range(n))
    kept = first.means.copy()
    m.update(np.array([CHUNK + 1]), np.array([[-1.0, -2.0]]), np.array([3 * np.eye(2)]))
    rows2, _ = m.admit(np.array([7]), k=1)
    m.initialise(rows2, np.array([[5.0, 5.0]]), np.array([np.eye(2)]))
    second = m.published()
    np.testing.assert_array_equal(first.means, kept)               # unchanged by the update
    assert not first.means.flags.writeable
    assert second.fresh.tolist() == list(range(CHUNK, 2 * CHUNK)) + list(range(3 * CHUNK, n + 1))
    np.testing.assert_array_equal(second.means, m.means)
    np.testing.assert_array_equal(second.covariances, m.covariances)
    np.testing.assert_array_equal(second.ids, m.ids)
    assert second._chunks[0] is first._chunks[0] and second._chunks[2] is first._chunks[2]
    g_means, g_covs = second.gather(np.array([CHUNK + 1, 0, n]))
    np.testing.assert_array_equal(g_means, [[-1.0, -2.0], [0.0, 1.0], [5.0, 5.0]])
    np.testing.assert_array_equal(g_covs[0], 3 * np.eye(2))
    snap = m.snapshot(np.array([0]))                               # the guard's undo
    m.update(np.array([0]), np.array([[np.nan, 0.0]]), np.array([np.eye(2)]))
    rows3, _ = m.admit(np.array([8]), k=2)
    m.published()
    m.restore(snap)
    third = m.published()
    assert len(third) == n + 1
    np.testing.assert_array_equal(third.means, m.means)



def test_gather_reads_any_rows_of_the_chunks_as_the_whole_map_does():
    """Rows in any order, repeated, from the short last chunk too: the same as indexing the
    assembled map."""
    from bcmhe_ros.core.landmark_map import CHUNK, MapSnapshot
    rng = np.random.default_rng(3)
    n = 7 * CHUNK + 11
    snap = MapSnapshot.of_arrays(np.arange(n), rng.normal(size=(n, 2)), rng.normal(size=(n, 2, 2)))
    whole = MapSnapshot.of_arrays(snap.ids, snap.means, snap.covariances)
    for rows in (rng.integers(0, n, 300), np.array([n - 1, 0, n - 1, 5 * CHUNK]),
                 np.arange(6 * CHUNK, n), np.zeros(0, np.int64)):
        means, covs = snap.gather(rows)
        np.testing.assert_array_equal(means, whole.means[rows])
        np.testing.assert_array_equal(covs, whole.covariances[rows])
        assert means.shape == (rows.size, 2) and covs.shape == (rows.size, 2, 2)
    with pytest.raises(IndexError):
        snap.gather(np.array([n]))


def test_union_and_places_are_np_unique_and_searchsorted_and_leave_the_scratch_clean():
    """union: the sorted distinct rows of its parts; places: each row's position among them
    (the default's window problem uses both instead of np.unique / np.searchsorted)."""
    rng = np.random.default_rng(4)
    m = LandmarkMap()
    m.admit(np.arange(500), k=0)
    for _ in range(20):
        parts = [rng.integers(0, 500, rng.integers(0, 300)) for _ in range(rng.integers(1, 22))]
        rows, query = m.union(parts), np.concatenate(parts)
        np.testing.assert_array_equal(rows, np.unique(query))
        np.testing.assert_array_equal(m.places(rows, query), np.searchsorted(rows, query))
        assert np.all(m._stamp == -1)
    assert m.union([]).size == 0 and m.union([np.zeros(0, np.int64)]).size == 0
    with pytest.raises(ValueError, match="not among"):
        m.places(np.array([1, 5]), np.array([5, 2]))
    assert np.all(m._stamp == -1) and m.places(np.array([3]), np.zeros(0)).size == 0
    m.admit(np.arange(500, 3000), k=1)               # the scratch grows with the map
    np.testing.assert_array_equal(m.union([np.array([2999, 3, 2999])]), [3, 2999])
    np.testing.assert_array_equal(m.places([3, 2999], [2999, 3, 2999]), [1, 0, 1])


@pytest.mark.parametrize("profile_name", ["anchored", "paper", "batch"])
def test_every_estimate_hands_out_the_map_as_it_was_at_its_tick(profile_name):
    """Over a run of each method the published map equals the engine's live map after every
    tick, and an estimate kept from an early tick still holds that tick's map at the end."""
    from bcmhe_ros.core.estimator import BcdMhe
    from bcmhe_ros.eval.evaluation import settings_for_scenario
    from sim_ros import Simulator, load_scenario
    cfg = load_scenario("circle", {"duration": 4.0})
    ticks = Simulator(cfg, seed=1).run()
    with BcdMhe(settings_for_scenario(cfg, profile_name)) as est:
        y = ticks[0].bearings
        early = est.start(y.stamp_ns, y.ids, y.bearings)
        early_means = early.landmarks.copy()
        for t in ticks[1:]:
            W = np.stack([w.omega for w in t.odometry])
            e = est.step(t.bearings.stamp_ns, W, t.inertial.delta, t.bearings.ids,
                         t.bearings.bearings)
            live = est.engine.map
            np.testing.assert_array_equal(e.landmark_ids, live.ids)
            np.testing.assert_array_equal(e.landmarks, live.means)
            np.testing.assert_array_equal(e.landmark_covariances, live.covariances)
        np.testing.assert_array_equal(early.landmarks, early_means)
        assert len(early.map) < len(e.map)
