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
