"""The estimators' input checks on a bearing frame (core.measurements): the fast duplicate
test agrees with np.unique, and the norm test decides as np.linalg.norm does at its edge."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bcmhe_ros.core.measurements import checked_frame, has_duplicates


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(-2 ** 63, 2 ** 63 - 1) | st.integers(-5, 5), max_size=40))
def test_has_duplicates_is_np_unique(ids):
    ids = np.array(ids, dtype=np.int64)
    assert has_duplicates(ids) == (np.unique(ids).size != ids.size)


def test_checked_frame_rejects_what_it_should_and_keeps_the_rest():
    ids, Y = checked_frame([3, 1], [[1.0, 0.0], [0.0, -2.0]])
    assert ids.dtype == np.int64 and Y.shape == (2, 2)
    with pytest.raises(ValueError, match="2 ids but 1 bearings"):
        checked_frame([3, 1], [[1.0, 0.0]])
    with pytest.raises(ValueError, match="duplicate"):
        checked_frame([3, 1, 3], np.ones((3, 2)))
    for bad in (np.nan, np.inf, 0.0):
        with pytest.raises(ValueError, match="finite, non-zero"):
            checked_frame([1, 2], [[1.0, 0.0], [bad, 0.0]])
    assert checked_frame(np.zeros(0), np.zeros((0, 2)))[0].size == 0


def test_the_norm_edge_is_np_linalg_norms():
    """Bearings around norm 1e-9 (and tiny / huge components): accepted exactly where the
    previous check, np.linalg.norm(Y, axis=1) >= 1e-9, accepted them."""
    rng = np.random.default_rng(3)
    ang = rng.uniform(-np.pi, np.pi, 4000)
    r = 1e-9 * (1 + rng.integers(-40, 41, ang.size) * np.finfo(float).eps)
    Y = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
    Y = np.concatenate([Y, [[1e-9, 0.0], [0.0, -1e-9], [1e-300, 1e-300], [1e200, 1e200]]])
    for y in Y:
        with np.errstate(over="ignore"):
            old = bool(np.linalg.norm(y[None], axis=1)[0] >= 1e-9)
        try:
            checked_frame([0], y[None])
            new = True
        except ValueError:
            new = False
        assert new == old, y


@pytest.mark.parametrize("method", ["anchored", "bcd", "batch"])
def test_every_engine_checks_a_ticks_inputs_the_same_way(method):
    """core.engine: the three engines share one set of input checks, raise before anything
    changes, and predict u_{k-1} from the wheels with the same f_dis."""
    from bcmhe_ros.core.estimator import METHODS
    from bcmhe_ros.core.settings import EstimatorSettings

    s = EstimatorSettings(method=method, horizon=5, motion_links="inertial")
    eng = METHODS[method](s)
    with pytest.raises(RuntimeError, match="step before start"):
        eng.step(1, np.ones((s.m, 2)), [0.0, 0.0, 0.0], [], np.zeros((0, 2)))
    assert eng.estimate() is None and not eng.started
    eng.start(0, [1], [[1.0, 0.0]], ranges=[2.0])
    assert eng.started and eng.n_landmarks == 1 and eng.estimate().k == 0
    with pytest.raises(RuntimeError, match="start called twice"):
        eng.start(0, [1], [[1.0, 0.0]])
    W = np.full((s.m, 2), 3.0)
    for bad_W, match in ((W[:3], r"wheel_speeds must be \(10, 2\), got \(3, 2\)"),
                         (np.where(np.eye(s.m, 2) > 0, np.nan, W), "non-finite")):
        with pytest.raises(ValueError, match=match):
            eng.step(1, bad_W, [0.0, 0.0, 0.0], [1], [[1.0, 0.0]])
    for bad_u in ([0.0, 0.0], [0.0, np.inf, 0.0]):
        with pytest.raises(ValueError, match="inertial increment must be 3 finite numbers"):
            eng.step(1, W, bad_u, [1], [[1.0, 0.0]])
    # the anchored MHE takes None where its motion links need no u (the wheels alone)
    with pytest.raises(ValueError, match="needs the inertial increment" if method == "anchored"
                       else "inertial increment must be 3 finite numbers"):
        eng.step(1, W, None, [1], [[1.0, 0.0]])
    assert eng.k == 0 and eng.estimate().k == 0
    du = eng.odometry_increment(W)
    z0 = np.asarray(s.initial_pose, float)
    np.testing.assert_array_equal(du, eng.models.f_dis_np(z0, W) - z0)
    assert du[0] > 0 and abs(du[2]) < 1e-12          # equal wheels: straight ahead
    e = eng.step(100_000_000, W, du, [1], [[1.0, 0.0]])
    assert e.k == 1 and np.all(np.isfinite(e.pose))
    eng.close()
