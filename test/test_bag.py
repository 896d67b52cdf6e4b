"""Bags end to end: live run -> recording -> run_bag / replay, and the main job.

One live run of the main job (sim_node, estimator_node and record as separate processes, DDS
on loopback in this run's domain, set by test/conftest.py) on a 3 s circle is shared by the
tests of this module. Every wait polls a condition until a deadline; temp dirs are per test.
"""
from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from mcap.reader import make_reader
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from visualization_msgs.msg import Marker

from bcmhe_ros import qos, run_bag
from bcmhe_ros.bag_evaluation import evaluate_bag, format_summary
from bcmhe_ros.estimate_messages import OUTPUT_TOPICS
from bcmhe_ros.estimator_node import EstimatorNode
from bcmhe_ros.evaluation import settings_for_scenario
from bcmhe_ros.main_job import changed_settings, ros_literal
from bcmhe_ros.mcap_io import (McapWriter, read_messages, read_qos, read_raw_messages,
                               topics_and_types)
from bcmhe_ros.replay import Replayer
from bcmhe_ros.settings import PROFILES, EstimatorSettings, profile
from sim_ros import load_scenario

REPO = Path(__file__).resolve().parents[1]
DURATION = 3.0
N_TICKS = 31                      # 3 s at dt_vis 0.1 s, ticks 0..30
POSITION_ERROR_BOUND = 0.08
"""[m] Offline, this scenario and seed end 0.031 m from the truth after 3 s; wheel-odometry
dead reckoning ends 0.100 m off. The bound lies between the two (as in test_nodes): it
catches a mis-assembled or mis-recorded stream while leaving room for estimator tuning."""
HEADING_ERROR_BOUND = 0.09
"""[rad] Offline 0.054 rad after 3 s; wheel-odometry dead reckoning 0.099 rad."""
LANDMARK_ERROR_BOUND = 0.3
"""[m] Offline 0.135 m over the 42 landmarks mapped after 3 s. A new landmark enters at 1.9 m
along its first ray with a 0.5 m std-dev along it, so an unfused map would be off by the
order of 0.5 m; 0.3 m says the bearings were fused."""
MEASUREMENTS = ('/wheel_speeds', '/inertial_delta', '/bearings')
PROCESS_TIMEOUT_S = 180


def child_env() -> dict:
    env = dict(os.environ)      # DDS isolation from conftest.py
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(REPO), env.get('PYTHONPATH')) if p)
    return env


def poll_until(condition, timeout_s: float, what: str, step_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        time.sleep(step_s)  # polling another process's progress (files, exit codes)


def raw_by_stamp(path, topic) -> dict:
    """stamp (= header stamp, read back) -> CDR bytes of ``topic``."""
    out = {}
    for (_t, _ty, msg, _l, _p), (_t2, _ty2, data, _l2, _p2) in zip(
            read_messages(path, [topic]), read_raw_messages(path, [topic])):
        out[msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec] = data
    return out


def last_message(path, topic):
    msgs = [m for _t, _ty, m, _l, _p in read_messages(path, [topic])]
    return msgs[-1] if msgs else None


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    """``python -m bcmhe_ros.main_job`` on a 3 s circle: (bag, stdout, stderr, status)."""
    out = tmp_path_factory.mktemp('main_job')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'bcmhe_ros.main_job', '--duration', str(DURATION),
         '--out', str(out)], cwd=str(out), env=child_env(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True)
    t0 = time.monotonic()
    try:
        stdout, stderr = proc.communicate(timeout=PROCESS_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)       # main_job and its own children only
        stdout, stderr = proc.communicate()
        pytest.fail(f'main_job did not stop by itself\n{stdout}\n{stderr}')
    print(f'main_job took {time.monotonic() - t0:.1f} s\n{stdout}')
    return out / 'circle.mcap', stdout, stderr, proc.returncode


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


# --- the main job -------------------------------------------------------------------------
def test_main_job_end_to_end(live_run):
    bag, stdout, stderr, status = live_run
    assert status == 0, f'{stdout}\n{stderr}'
    assert 'Traceback' not in stderr, stderr
    result = evaluate_bag(bag)
    assert format_summary(result) in stdout
    assert f'bag: {bag}' in stdout and 'bcmhe_ros.run_bag' in stdout
    assert result['ticks'] == result['paired_ticks'] == N_TICKS
    assert result['diagnostics_ticks'] == N_TICKS
    assert 0 <= result['final_position_error_m'] < POSITION_ERROR_BOUND
    assert result['max_position_error_m'] < POSITION_ERROR_BOUND
    assert 0 <= result['final_heading_error_rad'] < HEADING_ERROR_BOUND
    assert 0 <= result['final_landmark_error_m'] < LANDMARK_ERROR_BOUND
    assert result['landmarks_scored'] == result['landmarks_known'] > 0
    assert math.isfinite(result['latency_p50_ms']) and 0 < result['latency_p50_ms'] <= \
        result['latency_max_ms']
    with open(bag, 'rb') as f:                      # closed properly by the recorder
        assert make_reader(f).get_summary() is not None


# --- run_bag ------------------------------------------------------------------------------
def test_run_bag_reproduces_the_live_estimates(live_run, tmp_path, capsys):
    bag = live_run[0]
    out = tmp_path / 'offline.mcap'
    assert run_bag.main([str(bag), '-o', str(out)]) == 0
    printed = capsys.readouterr().out
    assert 'input problems (rejected, dropped, replaced): none' in printed
    assert format_summary(evaluate_bag(out)).splitlines()[1] in printed

    # /bcmhe/pose: same stamps, same count, the same CDR bytes as the live node sent.
    live, offline = raw_by_stamp(bag, '/bcmhe/pose'), raw_by_stamp(out, '/bcmhe/pose')
    assert len(live) == len(offline) == N_TICKS
    assert list(live) == list(offline)
    for stamp, data in live.items():
        assert offline[stamp] == data, f'/bcmhe/pose at {stamp} ns differs'
    # Markers and path of the last tick: equal field for field. (Not compared as bytes: the
    # CDR serializer leaves alignment padding in Marker/Path uninitialised.)
    last_stamp = max(live)
    for topic in ('/bcmhe/landmarks', '/bcmhe/path'):
        a, b = last_message(bag, topic), last_message(out, topic)
        assert a == b, f'{topic}: last message differs'
    markers = last_message(out, '/bcmhe/landmarks').markers
    assert {m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in markers} \
        == {last_stamp}
    first = next(iter(read_messages(out, ['/bcmhe/landmarks'])))[2]
    assert first.markers[0].action == Marker.DELETEALL

    # Same types and offered QoS as the live node; times are sim time; truth copied in.
    live_types, out_types = topics_and_types(bag), topics_and_types(out)
    for topic, (type_name, profile_) in OUTPUT_TOPICS.items():
        assert out_types[topic] == live_types[topic] == type_name
        (offer,) = read_qos(out)[topic]
        for policy in ('reliability', 'durability', 'history', 'depth'):
            assert getattr(offer, policy) == getattr(profile_, policy), (topic, policy)
        (recorded,) = read_qos(bag)[topic]
        assert (recorded.reliability, recorded.durability) == \
            (offer.reliability, offer.durability)
    for _t, _ty, msg, log_time, publish_time in read_messages(out, ['/bcmhe/pose']):
        assert log_time == publish_time == \
            msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
    assert raw_by_stamp(out, '/ground_truth/pose') == raw_by_stamp(bag, '/ground_truth/pose')


def test_run_bag_on_a_truncated_bag(live_run, tmp_path):
    bag = live_run[0]
    # A copy of the inputs in 8 KiB chunks (the recorder's are 128 KiB, and most of its bytes
    # are the live outputs), cut in the middle of the file.
    copy = tmp_path / 'copy.mcap'
    types, offers = topics_and_types(bag), read_qos(bag)
    with McapWriter(copy, chunk_size=8 * 1024, flush_interval_s=None) as w:
        for topic, _type, data, log_time, publish_time in read_raw_messages(
                bag, [*MEASUREMENTS, '/ground_truth/pose', '/ground_truth/landmarks']):
            if not w.has_topic(topic):
                w.add_topic(topic, types[topic], offers[topic])
            w.write(topic, data, log_time, publish_time)
    data = copy.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) // 2])

    settings, node, _ = run_bag.build_settings()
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
def test_run_bag_bad_parameter_exits_nonzero_naming_it(live_run, tmp_path, args, name):
    result = subprocess.run(
        [sys.executable, '-m', 'bcmhe_ros.run_bag', str(live_run[0]),
         '-o', str(tmp_path / 'x.mcap'), *args], cwd=str(tmp_path), env=child_env(),
        capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert name in result.stderr and 'Traceback' not in result.stderr, result.stderr
    assert not (tmp_path / 'x.mcap').exists()


def test_run_bag_reads_the_params_file_and_profiles(tmp_path):
    params = REPO / 'config' / 'estimator.yaml'
    settings, node, unknown = run_bag.build_settings(str(params))
    assert settings == EstimatorSettings() and unknown == []
    assert node['map_frame'] == 'map' and node['path_max_length'] == 0
    consistent, _, _ = run_bag.build_settings(str(params), 'consistent', ['horizon:=5'])
    assert consistent == profile('consistent', horizon=5)
    bad = tmp_path / 'bad.yaml'
    bad.write_text(params.read_text().replace('dt_vis: 0.1 ', 'dt_vis: 1 '))
    with pytest.raises(run_bag.ParameterError, match='dt_vis'):
        run_bag.build_settings(str(bad))


def test_ros_literals_round_trip():
    """main_job passes settings as -p values; ROS (and run_bag) must read them back exactly."""
    for scenario in ('circle', 'straight', 'snake'):
        for name in PROFILES:
            s = settings_for_scenario(load_scenario(scenario), name)
            for f in dataclasses.fields(s):
                value = getattr(s, f.name)
                back = run_bag.ros_value(ros_literal(value))
                expected = list(value) if isinstance(value, tuple) else value
                assert back == expected and type(back) is type(expected), (f.name, value)
    assert ros_literal(1e-5) == '1.0e-05' and ros_literal(2.0) == '2.0'
    assert changed_settings(profile('paper'), EstimatorSettings()) == {}


# --- replay -> estimator_node ---------------------------------------------------------------
def test_replay_to_estimator_matches_run_bag(live_run, context, tmp_path):
    bag = live_run[0]
    out = tmp_path / 'offline.mcap'
    assert run_bag.main([str(bag), '-o', str(out)]) == 0
    expected = raw_by_stamp(out, '/bcmhe/pose')

    settings = settings_for_scenario(load_scenario('circle'))
    est = EstimatorNode(context=context, parameter_overrides=[
        Parameter(f.name, value=[float(x) for x in v] if isinstance(v, tuple) else v)
        for f in dataclasses.fields(settings) for v in [getattr(settings, f.name)]])
    probe = Node('probe', context=context)
    got = []
    probe.create_subscription(PoseWithCovarianceStamped, 'bcmhe/pose', got.append,
                              qos.ESTIMATE_POSE)
    replayer = Replayer(str(bag), topics=list(MEASUREMENTS), rate=0.0, wait_for_subscribers=1,
                        context=context)
    executor = SingleThreadedExecutor(context=context)
    for node in (est, probe):
        executor.add_node(node)
    thread = threading.Thread(target=lambda: (replayer.run(), replayer.finish()), daemon=True)
    try:
        deadline = time.monotonic() + 30
        while probe.count_publishers('bcmhe/pose') < 1 or \
                est.pose_pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline, 'discovery'
            executor.spin_once(timeout_sec=0.05)
        thread.start()
        deadline = time.monotonic() + 60
        while len(got) < len(expected) or thread.is_alive():
            assert time.monotonic() < deadline, f'{len(got)} of {len(expected)} poses'
            executor.spin_once(timeout_sec=0.05)
    finally:
        thread.join(timeout=30)
        executor.shutdown()
        for node in (replayer, probe, est):
            node.destroy_node()
    assert len(got) == len(expected) == N_TICKS
    for msg, (stamp, data) in zip(got, expected.items()):
        assert msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec == stamp
        assert serialize_message(msg) == data, f'/bcmhe/pose at {stamp} ns differs'


# --- the console scripts as processes ---------------------------------------------------------
def test_console_scripts_exchange_and_exit_cleanly_on_sigint(tmp_path):
    bag = tmp_path / 'scripts.mcap'
    py, env = sys.executable, {**child_env(), 'PYTHONFAULTHANDLER': '1'}
    argv = {
        'estimator': [py, '-m', 'bcmhe_ros.estimator_node', '--ros-args', '--params-file',
                      str(REPO / 'config' / 'estimator.yaml')],
        'record': [py, '-m', 'bcmhe_ros.record', '-o', str(bag)],
        'sim': [py, '-m', 'sim_ros.sim_node', '--ros-args', '-p', 'duration:=30.0',
                '-p', 'rate:=1.0', '-p', 'wait_for_subscribers:=2'],
    }
    procs = {name: subprocess.Popen(a, cwd=str(tmp_path), env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, a in argv.items()}

    def poses_on_disk() -> int:          # the recorder flushes at least every second
        try:
            return sum(1 for _ in read_raw_messages(bag, ['/bcmhe/pose']))
        except (OSError, ValueError):
            return 0

    outputs = {}
    try:
        poll_until(lambda: poses_on_disk() >= 5 or any(p.poll() is not None
                                                       for p in procs.values()),
                   60, '5 estimates in the recording', step_s=0.5)
        for name, proc in procs.items():
            assert proc.poll() is None, f'{name} exited early: {proc.communicate()}'
        for name in ('sim', 'estimator', 'record'):
            procs[name].send_signal(signal.SIGINT)
        for name, proc in procs.items():
            try:
                outputs[name] = proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGABRT)       # faulthandler: every thread's stack
                pytest.fail(f'{name} did not exit on SIGINT:\n{proc.communicate()[1]}')
    finally:
        for proc in procs.values():
            if proc.poll() is None:           # only the PIDs started here
                proc.kill()
                proc.communicate()
    for name, proc in procs.items():
        stdout, stderr = outputs[name]
        assert proc.returncode == 0, f'{name}: {proc.returncode}\n{stderr}'
        assert 'Traceback' not in stderr, f'{name}:\n{stderr}'
    with open(bag, 'rb') as f:
        assert make_reader(f).get_summary() is not None
    counts = {t: 0 for t in (*MEASUREMENTS, '/bcmhe/pose', '/ground_truth/pose')}
    for topic, *_ in read_raw_messages(bag, list(counts)):
        counts[topic] += 1
    assert counts['/bcmhe/pose'] >= 5 and all(counts.values()), counts
    assert 'stopped: SIGINT' in outputs['record'][0]
    assert 'stopping after' in outputs['estimator'][1]
