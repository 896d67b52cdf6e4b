"""Bags end to end: live run -> recording -> run_bag / replay, and the main job.

One live run of the main job (sim_node, estimator_node and record as separate processes, DDS
on loopback in this run's domain, set by test/conftest.py) on a 3 s circle is shared by the
tests of this module. Every wait polls a condition until a deadline; temp dirs are per test.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from mcap.reader import make_reader
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import serialize_message
from visualization_msgs.msg import Marker

from bcmhe_ros.bag import run_bag
from bcmhe_ros.bag.evaluate import evaluate_bag, format_summary
from bcmhe_ros.bag.mcap_io import (live_path, read_messages, read_qos, read_raw_messages,
                                   topics_and_types)
from bcmhe_ros.bag.replay import Replayer
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.ros import topics
from bcmhe_ros.ros.estimator_node import EstimatorNode
from sim_ros import load_scenario
from support import (REPO, child_env, last_message, poll_until, raw_by_stamp,
                     settings_parameters, stamp_ns)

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
MEASUREMENTS = topics.names(topics.MEASUREMENTS)
PROCESS_TIMEOUT_S = 180


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    """``python -m bcmhe_ros.eval.main_job`` on a 3 s circle: (bag, stdout, stderr, status)."""
    out = tmp_path_factory.mktemp('main_job')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'bcmhe_ros.eval.main_job', '--duration', str(DURATION),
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


# --- the main job -------------------------------------------------------------------------
def test_main_job_end_to_end(live_run):
    bag, stdout, stderr, status = live_run
    assert status == 0, f'{stdout}\n{stderr}'
    assert 'Traceback' not in stderr, stderr
    assert 'Failed to publish log message to rosout' not in stderr, stderr
    result = evaluate_bag(bag)
    assert format_summary(result) in stdout
    assert f'bag: {bag}' in stdout and 'bcmhe_ros.bag.run_bag' in stdout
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
    assert {stamp_ns(m) for m in markers} == {last_stamp}
    first = next(iter(read_messages(out, ['/bcmhe/landmarks'])))[2]
    assert first.markers[0].action == Marker.DELETEALL

    # Same types and offered QoS as the live node; times are sim time; truth copied in.
    live_types, out_types = topics_and_types(bag), topics_and_types(out)
    for t in topics.ESTIMATOR_OUTPUTS:
        topic = t.name
        assert out_types[topic] == live_types[topic] == t.type
        (offer,) = read_qos(out)[topic]
        for policy in ('reliability', 'durability', 'history', 'depth'):
            assert getattr(offer, policy) == getattr(t.qos, policy), (topic, policy)
        (recorded,) = read_qos(bag)[topic]
        assert (recorded.reliability, recorded.durability) == \
            (offer.reliability, offer.durability)
    for _t, _ty, msg, log_time, publish_time in read_messages(out, ['/bcmhe/pose']):
        assert log_time == publish_time == stamp_ns(msg)
    assert raw_by_stamp(out, '/ground_truth/pose') == raw_by_stamp(bag, '/ground_truth/pose')


# --- replay -> estimator_node ---------------------------------------------------------------
def test_replay_to_estimator_matches_run_bag(live_run, context, tmp_path):
    bag = live_run[0]
    out = tmp_path / 'offline.mcap'
    assert run_bag.main([str(bag), '-o', str(out)]) == 0
    expected = raw_by_stamp(out, '/bcmhe/pose')

    settings = settings_for_scenario(load_scenario('circle'))
    est = EstimatorNode(context=context, parameter_overrides=settings_parameters(settings))
    probe = Node('probe', context=context)
    got = []
    t = topics.ESTIMATE_POSE
    probe.create_subscription(t.msg_class, t.relative, got.append, t.qos)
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
        assert stamp_ns(msg) == stamp
        assert serialize_message(msg) == data, f'/bcmhe/pose at {stamp} ns differs'


# --- the console scripts as processes ---------------------------------------------------------
def test_console_scripts_exchange_and_exit_cleanly_on_sigint(tmp_path):
    bag = tmp_path / 'scripts.mcap'
    py, env = sys.executable, child_env(PYTHONFAULTHANDLER='1')
    argv = {
        'estimator': [py, '-m', 'bcmhe_ros.ros.estimator_node', '--ros-args', '--params-file',
                      str(REPO / 'config' / 'estimator.yaml')],
        'record': [py, '-m', 'bcmhe_ros.bag.record', '-o', str(bag)],
        'sim': [py, '-m', 'sim_ros.sim_node', '--ros-args', '-p', 'duration:=30.0',
                '-p', 'rate:=1.0', '-p', 'wait_for_subscribers:=2'],
    }
    procs = {name: subprocess.Popen(a, cwd=str(tmp_path), env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, a in argv.items()}

    def poses_on_disk() -> int:          # the recorder flushes at least every second, to bag.part until it closes
        try:
            return sum(1 for _ in read_raw_messages(live_path(bag), ['/bcmhe/pose']))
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
        assert 'Failed to publish log message to rosout' not in stderr, f'{name}:\n{stderr}'
    with open(bag, 'rb') as f:
        assert make_reader(f).get_summary() is not None
    counts = {t: 0 for t in (*MEASUREMENTS, '/bcmhe/pose', '/ground_truth/pose')}
    for topic, *_ in read_raw_messages(bag, list(counts)):
        counts[topic] += 1
    assert counts['/bcmhe/pose'] >= 5 and all(counts.values()), counts
    assert 'stopped: SIGINT' in outputs['record'][0]
    assert 'stopping after' in outputs['estimator'][1]


# --- what a ROS user gets from the main job's bag ---------------------------------------------
DT_VIS_NS = 100_000_000           # one tick
_DECODED_STAMP = {'/clock': lambda m: m.clock, '/tf': lambda m: m.transforms[0].header.stamp,
                  '/bcmhe/landmarks': lambda m: m.markers[-1].header.stamp}


def _decoded(bag):
    """topic -> [(log_time, stamp)] of every message, decoded by mcap_ros2 from the schemas."""
    from mcap_ros2.decoder import DecoderFactory
    out = {}
    with open(bag, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, channel, message, msg in reader.iter_decoded_messages():
            t = _DECODED_STAMP.get(channel.topic, lambda m: m.header.stamp)(msg)
            out.setdefault(channel.topic, []).append(
                (message.log_time, t.sec * 10**9 + t.nanosec))
    return out


def _published(stdout: str) -> dict:
    (line,) = [x for x in stdout.splitlines() if x.startswith('published: ')]
    return {t: int(n) for t, n in (kv.split('=') for kv in line[len('published: '):].split(', '))}


def test_every_published_message_is_recorded(live_run):
    bag, stdout, _stderr, status = live_run
    assert status == 0
    published = _published(stdout)
    counts = {}
    for topic, *_ in read_raw_messages(bag):
        counts[topic] = counts.get(topic, 0) + 1
    expected_topics = topics.names((*topics.SIM_OUTPUTS, *topics.ESTIMATOR_OUTPUTS))
    assert set(expected_topics) <= set(published), published
    for topic, n in published.items():
        assert counts.get(topic) == n, (topic, counts.get(topic), n)
    # The numbers themselves: 3 s at 100 Hz / 10 Hz, a clock per odometry stamp, one map.
    assert published['/wheel_speeds'] == 300 and published['/bearings'] == N_TICKS
    assert published['/clock'] == 301 and published['/ground_truth/landmarks'] == 1
    assert published['/bcmhe/pose'] == published['/bcmhe/landmarks'] == N_TICKS
    # /tf written by the recorder from the poses (tf2_msgs is not installed here).
    assert counts['/tf'] == 2 * N_TICKS


def test_log_time_spans_equal_sim_time_spans(live_run):
    bag = live_run[0]
    decoded = _decoded(bag)
    assert set(topics.names((*topics.SIM_OUTPUTS, *topics.ESTIMATOR_OUTPUTS, topics.TF))) \
        <= set(decoded)
    for topic, rows in decoded.items():
        logs, stamps = [r[0] for r in rows], [r[1] for r in rows]
        log_span, sim_span = max(logs) - min(logs), max(stamps) - min(stamps)
        assert abs(log_span - sim_span) <= DT_VIS_NS, (topic, log_span, sim_span)
        # ... and no message is logged far from its own stamp (a wall-clock recorder of the
        # as-fast-as-possible sim compressed 76 s into 3 s; under load the recorder's /clock
        # lags its other topics by up to ~0.3 s, measured on the 76 s run).
        assert max(abs(a - b) for a, b in rows) <= 10 * DT_VIS_NS, topic
    assert max(s for _l, s in decoded['/bcmhe/pose']) == (N_TICKS - 1) * DT_VIS_NS


def test_bag_tf_decodes_with_rosbags(live_run):
    from rosbags.typesys import Stores, get_typestore
    typestore = get_typestore(Stores.ROS2_JAZZY)
    bag = live_run[0]
    poses = {stamp_ns(m): m.pose.pose.position for _t, _ty, m, _l, _p in
             read_messages(bag, ['/bcmhe/pose'])}
    frames = {}
    for _topic, type_name, data, _log, _pub in read_raw_messages(bag, ['/tf']):
        assert type_name == 'tf2_msgs/msg/TFMessage'
        (t,) = typestore.deserialize_cdr(data, type_name).transforms
        frames[t.child_frame_id] = frames.get(t.child_frame_id, 0) + 1
        if t.child_frame_id == 'base_link':
            stamp = t.header.stamp.sec * 10**9 + t.header.stamp.nanosec
            assert t.transform.translation.x == poses[stamp].x
    assert frames == {'base_link': N_TICKS, 'base_link_truth': N_TICKS}


def test_bag_has_rosbag2_metadata_and_tum_files(live_run):
    import yaml
    from bcmhe_ros.bag.mcap_io import read_metadata
    from bcmhe_ros.bag.tum import read_tum
    bag, stdout, _stderr, _status = live_run
    meta = yaml.safe_load(read_metadata(bag)['rosbag2']['serialized_metadata'])
    counts = {}
    logs = []
    for topic, _ty, _d, log, _p in read_raw_messages(bag):
        counts[topic] = counts.get(topic, 0) + 1
        logs.append(log)
    assert meta['ros_distro'] == 'jazzy' and meta['message_count'] == sum(counts.values())
    assert {t['topic_metadata']['name']: t['message_count']
            for t in meta['topics_with_message_count']} == counts
    assert meta['duration']['nanoseconds'] == max(logs) - min(logs) >= (N_TICKS - 1) * DT_VIS_NS
    tum = bag.parent / 'circle_tum'
    assert str(tum / 'estimate.tum') in stdout
    rows = read_tum(tum / 'estimate.tum')
    msgs = [m for _t, _ty, m, _l, _p in read_messages(bag, ['/bcmhe/pose'])]
    assert [(r[0], r[1], r[2]) for r in rows] == \
        [(stamp_ns(m), m.pose.pose.position.x, m.pose.pose.position.y) for m in msgs]
    assert len(read_tum(tum / 'ground_truth.tum')) == N_TICKS
    # The printed live-replay command replays measurements and /clock only (replay's default).
    (line,) = [x for x in stdout.splitlines() if x.startswith('replay live:')]
    assert '--topics' not in line and 'use_sim_time:=true' in line


def test_replay_at_rate_1_loses_no_sample(live_run, context):
    """``replay`` paced by the bag's (simulated) log times into estimator_node: every sample
    arrives, no odometry gap, every tick estimated."""
    bag = live_run[0]
    settings = settings_for_scenario(load_scenario('circle'))
    est = EstimatorNode(context=context, parameter_overrides=settings_parameters(settings))
    replayer = Replayer(str(bag), topics=list(topics.names(topics.REPLAY_DEFAULT)), rate=1.0,
                        wait_for_subscribers=1, context=context)
    assert set(replayer.topics) == set(topics.names(topics.REPLAY_DEFAULT))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(est)
    elapsed = []

    def play():
        t0 = time.monotonic()
        replayer.run()
        replayer.finish()
        elapsed.append(time.monotonic() - t0)

    thread = threading.Thread(target=play, daemon=True)
    try:
        thread.start()
        deadline = time.monotonic() + 60
        while thread.is_alive() or est.assembler.counters['ticks'] < N_TICKS:
            assert time.monotonic() < deadline, est.assembler.counters
            executor.spin_once(timeout_sec=0.05)
    finally:
        thread.join(timeout=30)
        executor.shutdown()
        for node in (replayer, est):
            node.destroy_node()
    c = est.assembler.counters
    print(f'replay --rate 1.0: {elapsed} s, counters {c}')
    assert replayer.counts['/wheel_speeds'] == 300 and replayer.counts['/clock'] == 301
    assert c['wheel_speeds_received'] == 300 and c['bearings_received'] == N_TICKS
    assert c['inertial_received'] == N_TICKS - 1
    assert c['ticks'] == N_TICKS and c['odometry_gaps'] == 0
    assert dict(est.assembler.problems()) == {}
    assert 2.9 <= elapsed[0] - replayer.settle_s <= 3.0 + 3.5   # paced: 3 s of sim time
