"""run_bag offline on bags written without DDS: cut bags, bad parameters, the error summary.

The live-recording comparison (run_bag reproduces estimator_node byte for byte) is in
test/system/test_main_job.py.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

from bcmhe_ros.bag import run_bag
from bcmhe_ros.bag.evaluate import evaluate_bag
from bcmhe_ros.bag.mcap_io import read_messages
from bcmhe_ros.eval.evaluation import run_scenario, settings_for_scenario
from bcmhe_ros.ros.parameters import build_settings
from sim_ros import load_scenario
from support import child_env, raw_by_stamp, stamp_ns, write_sim_bag

N_TICKS = 31                      # 3 s at dt_vis 0.1 s, ticks 0..30


def test_run_bag_estimates_equal_the_in_process_run(sim_bag, tmp_path, capsys):
    """The bag path (messages -> conversions -> assembler) gives the in-process estimates."""
    out = tmp_path / 'out.mcap'
    assert run_bag.main([str(sim_bag), '-o', str(out)]) == 0
    printed = capsys.readouterr().out
    assert 'input problems (rejected, dropped, replaced): none' in printed
    poses = [(stamp_ns(m), m) for _t, _ty, m, _l, _p in read_messages(out, ['/bcmhe/pose'])]
    assert len(poses) == N_TICKS
    ref = run_scenario('circle', seed=0, overrides={'duration': 3.0},
                       settings=build_settings()[0])
    for (stamp, msg), pose, truth_stamp in zip(poses, ref.estimated_poses, ref.stamps_ns):
        assert stamp == truth_stamp
        p = msg.pose.pose.position
        assert (p.x, p.y) == (pose[0], pose[1])
    result = evaluate_bag(out)
    assert result['paired_ticks'] == N_TICKS
    assert result['final_position_error_m'] == pytest.approx(
        float(ref.position_error[-1]), abs=1e-12)


def test_run_bag_on_a_truncated_bag(tmp_path):
    # 8 KiB chunks so that a cut in the middle of the file leaves complete chunks before it.
    copy = write_sim_bag(tmp_path / 'copy.mcap', chunk_size=8 * 1024)
    data = copy.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) // 2])

    settings, node, _ = build_settings()
    full = run_bag.run(str(copy), str(tmp_path / 'full.out.mcap'), settings, node)
    part = run_bag.run(str(cut), str(tmp_path / 'cut.out.mcap'), settings, node)
    n_full, n_cut = full['written']['/bcmhe/pose'], part['written']['/bcmhe/pose']
    print(f'truncated: {n_cut} of {n_full} estimates; received {part["received"]}')
    assert n_full == N_TICKS and 0 < n_cut < n_full
    assert part['counters']['ticks'] == n_cut
    # Ticks whose data was all in the cut file are the full run's; ticks that the final
    # flush forced through (data cut off) may differ.
    exact = n_cut - part['counters']['forced_ticks']
    a = list(raw_by_stamp(tmp_path / 'full.out.mcap', '/bcmhe/pose').items())[:exact]
    b = list(raw_by_stamp(tmp_path / 'cut.out.mcap', '/bcmhe/pose').items())[:exact]
    assert exact > 0 and a == b
    assert run_bag.main([str(cut), '-o', str(tmp_path / 'cli.mcap')]) == 0


@pytest.mark.parametrize('args, name', [(['-p', 'horizon:=0'], 'horizon'),
                                        (['-p', 'wheel_separation:=1'], 'wheel_separation'),
                                        (['-p', 'path_max_length:=-1'], 'path_max_length')])
def test_run_bag_bad_parameter_exits_nonzero_naming_it(sim_bag, tmp_path, args, name):
    result = subprocess.run(
        [sys.executable, '-m', 'bcmhe_ros.bag.run_bag', str(sim_bag),
         '-o', str(tmp_path / 'x.mcap'), *args], cwd=str(tmp_path), env=child_env(),
        capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert name in result.stderr and 'Traceback' not in result.stderr, result.stderr
    assert not (tmp_path / 'x.mcap').exists()


def test_settings_for_scenario_round_trip_through_profiles():
    s = settings_for_scenario(load_scenario('straight'), 'consistent')
    assert s.landmark_init_depth == pytest.approx(0.95 * 3.6)
    assert s.state_bearing_weight == 'landmark_inflated'


def test_visualization_period_throttles_path_and_markers_in_stamp_time(sim_bag, tmp_path):
    """visualization_period 0.7: /bcmhe/path and /bcmhe/landmarks at most once per 0.7 s of
    stamp time, plus the last estimate at the end of the data, whose path holds every pose;
    the poses are those of the unthrottled run."""
    settings, node, _ = build_settings(None, None, ['visualization_period:=0.7'])
    _s, every, _u = build_settings()
    throttled = run_bag.run(str(sim_bag), str(tmp_path / 'thr.mcap'), settings, node)
    full = run_bag.run(str(sim_bag), str(tmp_path / 'full.mcap'), settings, every)
    assert full['written']['/bcmhe/path'] == N_TICKS
    paths = [m for _t, _ty, m, _l, _p in read_messages(tmp_path / 'thr.mcap', ['/bcmhe/path'])]
    poses = [m for _t, _ty, m, _l, _p in read_messages(tmp_path / 'thr.mcap', ['/bcmhe/pose'])]
    ref = [m for _t, _ty, m, _l, _p in read_messages(tmp_path / 'full.mcap', ['/bcmhe/pose'])]
    stamps = [stamp_ns(m) for m in paths]
    t0 = stamp_ns(poses[0])
    # ticks 0, 7, 14, 21, 28, then tick 30 (the last) at the end of the data
    assert [round((t - t0) / 1e8) for t in stamps] == [0, 7, 14, 21, 28, 30]
    assert throttled['written']['/bcmhe/path'] == throttled['written']['/bcmhe/landmarks'] == 6
    assert len(poses) == len(ref) == N_TICKS and stamps[-1] == stamp_ns(poses[-1])
    assert [p.pose.pose for p in poses] == [p.pose.pose for p in ref]
    assert [len(p.poses) for p in paths] == [1, 8, 15, 22, 29, 31]
    assert [p.pose for p in paths[-1].poses] == [p.pose.pose for p in ref]
