"""The landmark id -> row index: the C hash table answers as a dict does, through growth and
the fault guard's undo (remove_last)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bcmhe_ros.core import id_index
from bcmhe_ros.core.id_index import IdIndex


def test_the_compiler_is_there():
    """On the test machine the compiled table is what the estimators use (the dict is the
    fallback without a C compiler)."""
    assert id_index.library() is not None and IdIndex().compiled


def test_admit_gives_rows_in_order_of_first_appearance_and_lookup_finds_them():
    ix = IdIndex()
    rows, new = ix.admit([7, -3, 7, 2 ** 62, 0])
    assert rows.tolist() == [0, 1, 0, 2, 3] and new.tolist() == [0, 1, 3, 4]
    rows, new = ix.admit([0, 11])
    assert rows.tolist() == [3, 4] and new.tolist() == [1] and len(ix) == 5
    assert ix.lookup([11, 5, -3, 2 ** 62]).tolist() == [4, -1, 1, 2]


def test_ids_that_collide_in_the_table_are_kept_apart():
    """Ids spaced by the table size's multiples land on the same slots of a weak hash; with
    100,000 of them (many growths) every row is found and no absent id is."""
    ix = IdIndex()
    ids = np.arange(100_000, dtype=np.int64) << 20
    rows, new = ix.admit(ids)
    assert np.array_equal(rows, np.arange(ids.size)) and new.size == ids.size
    assert np.array_equal(ix.lookup(ids[::-1]), np.arange(ids.size)[::-1])
    assert np.all(ix.lookup(ids + 1) == -1)


def test_remove_last_gives_back_the_table_before_and_rows_are_reused():
    ix = IdIndex()
    ix.admit(np.arange(40))
    before = (ix._keys.copy(), ix._rows.copy())
    ix.admit(np.arange(40, 45))                   # no growth: the table itself is undone
    ix.remove_last(np.arange(40, 45))
    assert np.array_equal(ix._rows, before[1]) and len(ix) == 40
    ix.admit(np.arange(1000, 1300))                # a growth in between
    ix.remove_last(np.arange(1000, 1300))
    assert np.all(ix.lookup(np.arange(1000, 1300)) == -1)
    assert np.array_equal(ix.lookup(np.arange(40)), np.arange(40))
    rows, new = ix.admit([5, 77])
    assert rows.tolist() == [5, 40] and new.tolist() == [1]
    with pytest.raises(ValueError, match="to remove"):
        ix.remove_last(np.arange(100))


ID = st.integers(min_value=-2 ** 63, max_value=2 ** 63 - 1) | st.integers(-40, 40)
OPS = st.lists(st.tuples(st.sampled_from(["admit", "lookup", "undo"]),
                         st.lists(ID, max_size=60)), max_size=25)


@settings(max_examples=150, deadline=None)
@given(OPS)
def test_the_compiled_table_answers_as_the_dict(ops):
    """Random frames (duplicates, negative and extreme ids, growth) and undos of the last
    frame's additions: the compiled table and the dict give the same rows after each."""
    a, b = IdIndex(compiled=True), IdIndex(compiled=False)
    added = []
    for op, ids in ops:
        ids = np.array(ids, dtype=np.int64)
        if op == "admit":
            (ra, na), (rb, nb) = a.admit(ids), b.admit(ids)
            assert np.array_equal(ra, rb) and np.array_equal(na, nb)
            added.append(ids[na])
        elif op == "lookup":
            assert np.array_equal(a.lookup(ids), b.lookup(ids))
        elif added:
            last = added.pop()
            a.remove_last(last)
            b.remove_last(last)
        assert len(a) == len(b)
    every = np.concatenate(added) if added else np.zeros(0, np.int64)
    assert np.array_equal(a.lookup(every), np.arange(every.size))
    assert np.array_equal(b.lookup(every), np.arange(every.size))
