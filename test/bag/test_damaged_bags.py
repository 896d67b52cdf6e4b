"""Damaged and unfinished bags: every chunk's CRC is checked, a damaged chunk is skipped with
one line naming its byte offset and the messages lost, the rest is processed, and the exit
status says the file was damaged (3); a footer-less file (a killed recorder) is read to its
last complete chunk by run_bag and replay alike; a second writer of a path is refused."""
from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest

from bcmhe_ros.bag import run_bag
from bcmhe_ros.bag.mcap_io import (BagError, McapWriter, partial_path, read_messages,
                                   read_raw_messages)
from bcmhe_ros.ros import conversions as conv
from support import REPO, child_env, write_sim_bag

DAMAGE = re.compile(r'damaged chunk at byte offset (\d+) .*: skipped, (\d+) message\(s\) lost')


def _chunk_offsets(path):
    from mcap.reader import SeekingReader

    with open(path, 'rb') as f:
        return [(c.chunk_start_offset, c.chunk_length)
                for c in SeekingReader(f).get_summary().chunk_indexes]


def _flip(path, out, chunk_numbers, n_bytes=20):
    data = bytearray(path.read_bytes())
    chunks = _chunk_offsets(path)
    for c in chunk_numbers:
        start, length = chunks[c]
        for i in np.linspace(start + 200, start + length - 50, n_bytes).astype(int):
            data[i] ^= 0xFF
    out.write_bytes(bytes(data))
    return [chunks[c][0] for c in chunk_numbers]


@pytest.fixture(scope='module')
def small_chunk_bag(tmp_path_factory):
    return write_sim_bag(tmp_path_factory.mktemp('damaged') / 'bag.mcap', duration=3.0,
                         chunk_size=8 * 1024)


@pytest.mark.parametrize('footer', [True, False], ids=['with_summary', 'footerless'])
def test_flipped_bytes_skip_the_chunk_name_it_and_keep_the_rest(small_chunk_bag, tmp_path,
                                                                footer):
    full = list(read_raw_messages(small_chunk_bag))
    bad = tmp_path / 'bad.mcap'
    offsets = _flip(small_chunk_bag, bad, [3, 7])
    if not footer:                                   # cut the summary: the linear reader
        data = bad.read_bytes()
        bad.write_bytes(data[:_chunk_offsets(small_chunk_bag)[-1][0]])
    lines = []
    got = list(read_raw_messages(bad, damage=lines.append))
    found = [tuple(map(int, DAMAGE.search(line).groups())) for line in lines]
    assert [o for o, _ in found] == offsets, lines
    lost = sum(n for _, n in found)
    expected_total = len(full) if footer else None
    if expected_total is not None:
        assert len(got) + lost == expected_total
    assert lost > 0 and all(n > 0 for _, n in found)
    kept = {(t, log, bytes(d)) for t, _, d, log, _ in full}
    assert all((t, log, bytes(d)) in kept for t, _, d, log, _ in got)   # nothing garbled


def test_run_bag_on_a_damaged_bag_exits_3_with_finite_estimates(small_chunk_bag, tmp_path,
                                                               capsys):
    bad = tmp_path / 'bad.mcap'
    offsets = _flip(small_chunk_bag, bad, [4])
    out = tmp_path / 'out.mcap'
    assert run_bag.main([str(bad), '-o', str(out)]) == run_bag.EXIT_DAMAGED
    err = capsys.readouterr().err
    assert f'byte offset {offsets[0]}' in err and 'Traceback' not in err
    poses = [m for t, _, m, _, _ in read_messages(out, ['/bcmhe/pose'])]
    assert len(poses) > 20
    for msg in poses:
        assert np.all(np.isfinite(conv.pose_covariance_from_msg(msg)))
        np.linalg.cholesky(conv.pose_covariance_from_msg(msg))


def _replay(path, *extra):
    return subprocess.run([sys.executable, '-m', 'bcmhe_ros.bag.replay', str(path), '--fast',
                           '--wait-for-subscribers', '0', '--settle', '0', *extra],
                          cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=120)


def test_replay_on_a_damaged_bag_exits_3_and_replays_the_rest(small_chunk_bag, tmp_path):
    bad = tmp_path / 'bad.mcap'
    offsets = _flip(small_chunk_bag, bad, [2])
    result = _replay(bad, '--all-topics')
    assert result.returncode == 3, result.stderr
    assert f'byte offset {offsets[0]}' in result.stderr and 'Traceback' not in result.stderr
    n_lost = int(DAMAGE.search(result.stderr).group(2))
    n = int(re.search(r'replayed (\d+) messages', result.stdout).group(1))
    assert n + n_lost == sum(1 for _ in read_raw_messages(small_chunk_bag))


def test_footerless_part_file_is_read_by_run_bag_and_replay_alike(tmp_path, small_chunk_bag):
    """The state a SIGKILLed recorder leaves: PATH.part, chunks flushed, no summary/footer."""
    path = tmp_path / 'rec.mcap'
    w = McapWriter(path, chunk_size=8 * 1024, atomic=True, flush_interval_s=None)
    with pytest.raises(BagError, match=r'another process \(pid \d+\) is recording to it'):
        McapWriter(path, atomic=True)
    msgs = list(read_raw_messages(small_chunk_bag))
    types = {}
    for topic, type_name, data, log, pub in msgs:
        if topic not in types:
            w.add_topic(topic, type_name)
            types[topic] = type_name
        w.write(topic, data, log, pub)
    w.flush()
    part = tmp_path / 'crash.mcap'
    part.write_bytes(open(partial_path(path), 'rb').read())     # a copy of the unfinished file
    assert not path.exists()
    w.close()
    assert path.exists() and not os.path.exists(partial_path(path))
    readable = sum(1 for _ in read_raw_messages(part))
    assert readable == len(msgs)
    result = _replay(part, '--all-topics')
    assert result.returncode == 0, result.stderr
    assert f'replayed {readable} messages' in result.stdout
    out = tmp_path / 'out.mcap'
    assert run_bag.main([str(part), '-o', str(out)]) == 0
    assert sum(1 for _ in read_raw_messages(out, ['/bcmhe/pose'])) == 31
