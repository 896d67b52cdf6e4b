"""record and replay over DDS: every message recorded, replayed in order, clean signals.

Launch-free: nodes live in this process on executors of a private rclpy Context (or, for the
console script, in a child process); every wait spins or polls until a condition or a deadline.
"""
from __future__ import annotations


import signal
import subprocess
import sys
import threading
import time
import uuid
from typing import Callable, Dict

import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from mcap.reader import make_reader
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    ReliabilityPolicy)
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2

from bcmhe_ros.bag.mcap_io import (
    McapWriter, read_messages, read_metadata, read_qos)
from bcmhe_ros.bag.record import Recorder
from bcmhe_ros.bag.replay import Replayer

from sample_messages import RELIABLE_ALL, clock, joint_state, point_cloud, pose_cov
from support import child_env


def unique(name: str) -> str:
    return f'/t{uuid.uuid4().hex[:10]}/{name}'


def spin_until(executor, condition: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        executor.spin_once(timeout_sec=0.05)
    return condition()


def poll_until(condition: Callable[[], bool], timeout_s: float, period_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(period_s)  # polling only: the condition is what we wait for
    return condition()


class SpinThread:
    """Spins an executor in the background until stopped."""

    def __init__(self, executor):
        self.executor = executor
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5.0)


# ------------------------------------------------------------------------------------------
# recorder node, in process
# ------------------------------------------------------------------------------------------

def test_recorder_node_records_everything(context, tmp_path):
    k = 200
    t_js, t_pose = unique('wheel_speeds'), unique('pose')
    path = tmp_path / 'rec.mcap'
    writer = McapWriter(path)
    pub_node = Node('test_publisher', context=context)
    pub_js = pub_node.create_publisher(JointState, t_js, RELIABLE_ALL)
    pub_pose = pub_node.create_publisher(PoseWithCovarianceStamped, t_pose, RELIABLE_ALL)
    recorder = Recorder(writer, [t_js, t_pose], context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(pub_node)
    executor.add_node(recorder)
    try:
        assert spin_until(executor, lambda: set(recorder.subscribed_topics) == {t_js, t_pose}
                          and pub_js.get_subscription_count() >= 1
                          and pub_pose.get_subscription_count() >= 1, 15.0)
        for i in range(k):
            pub_js.publish(joint_state(i))
            pub_pose.publish(pose_cov(i))
        assert spin_until(executor, lambda: recorder.counts[t_js] >= k
                          and recorder.counts[t_pose] >= k, 20.0), recorder.counts
        assert recorder.types == {t_js: 'sensor_msgs/msg/JointState',
                                  t_pose: 'geometry_msgs/msg/PoseWithCovarianceStamped'}
    finally:
        executor.shutdown()
        recorder.destroy_node()
        pub_node.destroy_node()
        writer.close()

    got = list(read_messages(path))
    by_topic: Dict[str, list] = {t_js: [], t_pose: []}
    for topic, _type, msg, log_t, pub_t in got:
        by_topic[topic].append(msg)
        assert 0 < pub_t <= log_t + 10**9  # source timestamp, same wall-clock epoch
    assert by_topic[t_js] == [joint_state(i) for i in range(k)]
    assert by_topic[t_pose] == [pose_cov(i) for i in range(k)]
    log_times = [g[3] for g in got]
    assert log_times == sorted(log_times)
    qos = read_qos(path)[t_js]
    assert qos and all(q.reliability == ReliabilityPolicy.RELIABLE for q in qos)


# ------------------------------------------------------------------------------------------
# replay, in process
# ------------------------------------------------------------------------------------------

def _replay_into_subscriber(context, path, topics_types, rate, expected_counts,
                            clock_hz=None, timeout_s=60.0, work_s=0.0):
    sub_node = Node('test_subscriber', context=context)
    received: Dict[str, list] = {t: [] for t in topics_types}

    def make_callback(store):
        def callback(msg):
            store.append(msg)
            end = time.perf_counter() + work_s
            while time.perf_counter() < end:  # a consumer slower than the replay
                pass
        return callback

    for topic, cls in topics_types.items():
        sub_node.create_subscription(cls, topic, make_callback(received[topic]), RELIABLE_ALL)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sub_node)
    replayer = Replayer(str(path), topics=[t for t in topics_types if t != '/clock']
                        if clock_hz else None, rate=rate, clock_hz=clock_hz,
                        wait_for_subscribers=1, wait_topics=[t for t in topics_types
                                                             if t != '/clock'],
                        context=context)
    try:
        with SpinThread(executor):
            if clock_hz:  # make sure the /clock subscriber matched too
                assert poll_until(lambda: replayer._clock_pub.get_subscription_count() >= 1,
                                  15.0)
            t0 = time.monotonic()
            published = replayer.run(wait_timeout_s=20.0)
            elapsed = time.monotonic() - t0
            assert replayer.finish(timeout_s=20.0)
            assert poll_until(lambda: all(len(received[t]) >= n
                                          for t, n in expected_counts.items()), timeout_s)
    finally:
        replayer.destroy_node()
        sub_node.destroy_node()
        executor.shutdown()
    return received, published, elapsed, replayer


@pytest.mark.parametrize('rate', [0.0, 2.0])
def test_replay_delivers_everything_in_order(context, tmp_path, rate):
    k = 1500 if rate == 0.0 else 60
    t_js, t_pc = unique('wheel_speeds'), unique('bearings')
    path = tmp_path / 'bag.mcap'
    step_ns = 10_000_000  # 10 ms of recorded time between messages
    with McapWriter(path) as w:
        w.add_topic(t_js, 'sensor_msgs/msg/JointState', RELIABLE_ALL)
        w.add_topic(t_pc, 'sensor_msgs/msg/PointCloud2', RELIABLE_ALL)
        for i in range(k):
            w.write(t_js, joint_state(i), 10**18 + 2 * i * step_ns)
            w.write(t_pc, point_cloud(i), 10**18 + (2 * i + 1) * step_ns)
    received, published, elapsed, _ = _replay_into_subscriber(
        context, path, {t_js: JointState, t_pc: PointCloud2}, rate, {t_js: k, t_pc: k})
    assert published == 2 * k
    assert received[t_js] == [joint_state(i) for i in range(k)]
    assert received[t_pc] == [point_cloud(i) for i in range(k)]
    if rate > 0:
        span = (2 * k - 1) * step_ns / 1e9 / rate
        assert span * 0.95 <= elapsed <= span + 2.0, (elapsed, span)


def test_replay_fast_keeps_up_with_a_slow_subscriber(context, tmp_path):
    k = 400
    t_pc = unique('bearings')
    path = tmp_path / 'slow.mcap'
    with McapWriter(path) as w:
        w.add_topic(t_pc, 'sensor_msgs/msg/PointCloud2', RELIABLE_ALL)
        for i in range(k):
            w.write(t_pc, point_cloud(i), 10**18 + i)
    received, published, elapsed, _ = _replay_into_subscriber(
        context, path, {t_pc: PointCloud2}, 0.0, {t_pc: k}, work_s=0.002)
    assert published == k
    assert received[t_pc] == [point_cloud(i) for i in range(k)]


def test_replay_synthesises_clock(context, tmp_path):
    t_js = unique('wheel_speeds')
    path = tmp_path / 'noclock.mcap'
    with McapWriter(path) as w:
        w.add_topic(t_js, 'sensor_msgs/msg/JointState', RELIABLE_ALL)
        for i in range(21):
            w.write(t_js, joint_state(i), 10**18 + i * 10_000_000)  # 0.2 s of record time
    received, _, _, replayer = _replay_into_subscriber(
        context, path, {t_js: JointState, '/clock': Clock}, 0.0, {t_js: 21, '/clock': 21},
        clock_hz=100.0)
    assert not replayer.clock_from_file
    ticks = [c.clock.sec * 10**9 + c.clock.nanosec for c in received['/clock']]
    assert ticks == [10**18 + i * 10_000_000 for i in range(21)]
    assert received[t_js] == [joint_state(i) for i in range(21)]


def test_replay_republishes_recorded_clock(context, tmp_path):
    path = tmp_path / 'withclock.mcap'
    with McapWriter(path) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock', RELIABLE_ALL)
        for i in range(30):
            w.write('/clock', clock(i), 10**18 + i * 1_000_000)
    received, published, _, replayer = _replay_into_subscriber(
        context, path, {'/clock': Clock}, 0.0, {'/clock': 30}, clock_hz=None)
    assert replayer.clock_from_file and published == 30
    assert received['/clock'] == [clock(i) for i in range(30)]


# ------------------------------------------------------------------------------------------
# console script in a child process
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_record_script_exits_cleanly_on_signal(context, tmp_path, sig):
    k = 40
    t_js, t_pose = unique('wheel_speeds'), unique('pose')
    out = tmp_path / 'sub' / 'run.mcap'
    env = child_env()
    proc = subprocess.Popen(
        [sys.executable, '-m', 'bcmhe_ros.bag.record', '-o', str(out), t_js, t_pose],
        cwd=str(tmp_path), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    node = Node('test_script_publisher', context=context)
    try:
        pub_js = node.create_publisher(JointState, t_js, RELIABLE_ALL)
        pub_pose = node.create_publisher(PoseWithCovarianceStamped, t_pose, RELIABLE_ALL)
        matched = poll_until(lambda: proc.poll() is None
                             and pub_js.get_subscription_count() >= 1
                             and pub_pose.get_subscription_count() >= 1, 30.0)
        assert matched, proc.communicate(timeout=10) if proc.poll() is not None else 'no match'
        for i in range(k):
            pub_js.publish(joint_state(i))
            pub_pose.publish(pose_cov(i))
        # acknowledged = in the recorder's reader: the recorder must write it before exiting
        assert pub_js.wait_for_all_acked(Duration(seconds=10))
        assert pub_pose.wait_for_all_acked(Duration(seconds=10))
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        node.destroy_node()
    assert proc.returncode == 0, stderr
    assert f'{t_js}={k}' in stdout and f'{t_pose}={k}' in stdout, stdout
    with open(out, 'rb') as f:  # a complete file, with its summary
        assert make_reader(f).get_summary() is not None
    got = list(read_messages(out))
    assert [m for t, _, m, _, _ in got if t == t_js] == [joint_state(i) for i in range(k)]
    assert [m for t, _, m, _, _ in got if t == t_pose] == [pose_cov(i) for i in range(k)]
    assert read_metadata(out)['bcmhe_ros']['recorder'] == 'bcmhe_ros.bag.record'
