"""The landmark stage's work split: every landmark in exactly one chunk, shares contiguous."""
import pytest

from bcmhe_ros.core.landmark_subproblem import CHUNK_SIZES, PARALLEL_MIN, plan_chunks


def covered(groups):
    out = []
    for group in groups:
        for row, size, first, k in group:
            assert 0 < k <= size and size in CHUNK_SIZES
            out += list(range(first, first + k))
    return out


@pytest.mark.parametrize('L', [1, 7, 8, 9, 100, 255, 256, 257, 603, 1000, 3001])
@pytest.mark.parametrize('workers', [1, 2, 3])
def test_every_landmark_once_in_order_and_padding_adds_up(L, workers):
    groups, Lp = plan_chunks(L, workers)
    assert covered(groups) == list(range(L))
    chunks = [c for g in groups for c in g]
    rows = [row for row, *_ in chunks]
    assert rows == sorted(rows) and rows[0] == 0
    assert Lp == sum(size for _, size, _, _ in chunks)
    for (row, size, _, _), (nxt, *_) in zip(chunks, chunks[1:]):
        assert nxt == row + size                  # padded rows are contiguous, no overlap
    for g in groups:                              # only a share's last chunk is padded, so
        assert all(k == size for _, size, _, k in g[:-1])   # a share is one slice (solve)


def test_one_share_below_the_parallel_threshold_else_one_per_worker():
    assert len(plan_chunks(PARALLEL_MIN - 1, 2)[0]) == 1
    groups, _ = plan_chunks(1000, 2)
    assert len(groups) == 2
    assert [sum(k for *_, k in g) for g in groups] == [500, 500]
    groups, _ = plan_chunks(1000, 3)
    assert [sum(k for *_, k in g) for g in groups] == [334, 334, 332]


def test_chunk_sizes_full_then_the_smallest_that_holds_the_rest():
    groups, Lp = plan_chunks(600, 1, sizes=(8, 16, 32, 64, 128, 256), parallel_min=10 ** 9)
    assert [(size, k) for _, size, _, k in groups[0]] == [(256, 256), (256, 256), (128, 88)]
    assert Lp == 640
    groups, _ = plan_chunks(20, 1, sizes=(8,))
    assert [(size, k) for _, size, _, k in groups[0]] == [(8, 8), (8, 8), (8, 4)]
