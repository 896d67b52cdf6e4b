"""MCAP recording layer: schemas, QoS metadata, round trips, truncation, record and replay.

Launch-free: nodes live in this process on executors of a private rclpy Context (or, for the
console script, in a child process); every wait spins or polls until a condition or a deadline.
"""
from __future__ import annotations

import os

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))

import re  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import uuid  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable, Dict, List  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import rclpy  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.duration import Duration, Infinite  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import (  # noqa: E402
    DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy)
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2, PointField  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from bcmhe_ros import mcap_io  # noqa: E402
from bcmhe_ros.mcap_io import (  # noqa: E402
    McapWriter, message_definition, metadata_to_qos, metadata_to_qos_list, qos_to_metadata,
    read_messages, read_metadata, read_qos, topics_and_types)
from bcmhe_ros.record import Recorder  # noqa: E402
from bcmhe_ros.replay import Replayer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RELIABLE_ALL = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=1000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------

@pytest.fixture
def context():
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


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


def stamp(ns: int) -> Time:
    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


def joint_state(i: int) -> JointState:
    m = JointState()
    m.header.stamp = stamp(1_000_000_000 + i * 10_000_000)
    m.header.frame_id = 'base_link'
    m.name = ['wheel_left', 'wheel_right']
    m.position = [0.1 * i, -0.2 * i]
    m.velocity = [1.5 + i, -2.25 - i]
    m.effort = []
    return m


POINT_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('bearing', '<f8'),
                        ('id', '<u4')])


def point_cloud(i: int) -> PointCloud2:
    n = 3 + i % 4
    pts = np.zeros(n, dtype=POINT_DTYPE)
    pts['x'] = np.arange(n) + 0.25 * i
    pts['y'] = -np.arange(n) * 0.5
    pts['z'] = 1.0
    pts['bearing'] = np.linspace(-1.0, 1.0, n) + 1e-9 * i
    pts['id'] = np.arange(n) + 100 * i
    m = PointCloud2()
    m.header.stamp = stamp(2_000_000_000 + i)
    m.header.frame_id = 'camera'
    m.height = 1
    m.width = n
    m.fields = [PointField(name='x', offset=0, datatype=PointField.FLOAT32, count=1),
                PointField(name='y', offset=4, datatype=PointField.FLOAT32, count=1),
                PointField(name='z', offset=8, datatype=PointField.FLOAT32, count=1),
                PointField(name='bearing', offset=12, datatype=PointField.FLOAT64, count=1),
                PointField(name='id', offset=20, datatype=PointField.UINT32, count=1)]
    m.is_bigendian = False
    m.point_step = POINT_DTYPE.itemsize
    m.row_step = m.point_step * n
    m.data = pts.tobytes()
    m.is_dense = True
    return m


def marker_array(i: int) -> MarkerArray:
    arr = MarkerArray()
    clear = Marker()
    clear.action = Marker.DELETEALL
    arr.markers.append(clear)
    for k in range(3):
        mk = Marker()
        mk.header.frame_id = 'map'
        mk.header.stamp = stamp(3_000_000_000 + i)
        mk.ns = 'landmarks'
        mk.id = k
        mk.type = Marker.CYLINDER
        mk.action = Marker.ADD
        mk.pose.position.x = float(k) + i
        mk.pose.position.y = -float(k)
        mk.pose.orientation.z = 0.6
        mk.pose.orientation.w = 0.8
        mk.scale.x, mk.scale.y, mk.scale.z = 0.3, 0.2 + k, 0.01
        mk.color.r, mk.color.g, mk.color.b, mk.color.a = 1.0, 0.5, 0.0, 0.75
        mk.lifetime = Duration(seconds=2, nanoseconds=5).to_msg()
        mk.frame_locked = bool(k % 2)
        mk.text = f'L{k}'
        arr.markers.append(mk)
    return arr


def pose_cov(i: int) -> PoseWithCovarianceStamped:
    m = PoseWithCovarianceStamped()
    m.header.stamp = stamp(4_000_000_000 + i)
    m.header.frame_id = 'map'
    m.pose.pose.position.x = 1.0 + i
    m.pose.pose.position.y = 2.0 - i
    m.pose.pose.orientation.z = 0.28
    m.pose.pose.orientation.w = 0.96
    m.pose.covariance = [float(k) * 0.01 + i for k in range(36)]
    return m


def clock(i: int) -> Clock:
    return Clock(clock=stamp(5_000_000_000 + i * 1_000_000))


MAKERS = {
    'sensor_msgs/msg/JointState': joint_state,
    'sensor_msgs/msg/PointCloud2': point_cloud,
    'visualization_msgs/msg/MarkerArray': marker_array,
    'geometry_msgs/msg/PoseWithCovarianceStamped': pose_cov,
    'rosgraph_msgs/msg/Clock': clock,
}


def _plain(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return list(bytes(value))
    if isinstance(value, np.ndarray):
        return value.tolist()
    if hasattr(value, 'tolist'):  # array.array
        return value.tolist()
    return value


def assert_same(ros_msg: Any, other: Any, where: str = 'msg') -> None:
    """Compare every field of an rclpy message with another object (rclpy or mcap_ros2's)."""
    for field, ftype in ros_msg.get_fields_and_field_types().items():
        a = getattr(ros_msg, field)
        b = getattr(other, field)
        path = f'{where}.{field}'
        if hasattr(a, 'get_fields_and_field_types'):
            assert_same(a, b, path)
        elif (isinstance(a, (list, tuple)) and a
              and hasattr(a[0], 'get_fields_and_field_types')):
            assert len(a) == len(b), path
            for k, (x, y) in enumerate(zip(a, b)):
                assert_same(x, y, f'{path}[{k}]')
        else:
            pa, pb = _plain(a), _plain(b)
            if isinstance(pa, (list, tuple)) or isinstance(pb, (list, tuple)):
                assert list(pa) == list(pb), (path, ftype)
            else:
                assert pa == pb, (path, ftype, pa, pb)


def write_sample_file(path: Path, per_type: int = 4) -> List[tuple]:
    """A file with per_type messages of each type in MAKERS; returns what was written."""
    written = []
    topics = {t: '/' + t.split('/')[-1].lower() for t in MAKERS}
    topics['rosgraph_msgs/msg/Clock'] = '/clock'
    with McapWriter(path) as w:
        for type_name, topic in topics.items():
            w.add_topic(topic, type_name, RELIABLE_ALL)
        t = 1_700_000_000_000_000_000
        for i in range(per_type):
            for type_name, topic in topics.items():
                msg = MAKERS[type_name](i)
                t += 1_000_000
                w.write(topic, msg, t, t - 500)
                written.append((topic, type_name, msg, t, t - 500))
    return written


# ------------------------------------------------------------------------------------------
# schema text
# ------------------------------------------------------------------------------------------

def _deps_by_introspection(type_name: str) -> set:
    """Every message type reachable from type_name, from the rclpy classes (independent of the
    .msg parsing under test)."""
    out = set()
    stack = [mcap_io.get_message_class(type_name)]
    while stack:
        cls = stack.pop()
        for ftype in cls.get_fields_and_field_types().values():
            m = re.search(r'([a-zA-Z0-9_]+)/([a-zA-Z0-9_]+)', ftype)
            if not m:
                continue
            dep = f'{m.group(1)}/{m.group(2)}'
            if dep not in out:
                out.add(dep)
                stack.append(mcap_io.get_message_class(dep))
    return out


@pytest.mark.parametrize('type_name', ['sensor_msgs/msg/PointCloud2',
                                       'visualization_msgs/msg/MarkerArray',
                                       'geometry_msgs/msg/PoseWithCovarianceStamped'])
def test_schema_text(type_name):
    text = message_definition(type_name)
    pkg, _, name = type_name.split('/')
    top = (Path(mcap_io._share_dir(pkg)) / 'msg' / f'{name}.msg').read_text()
    assert text.startswith(top)
    sep = '\n' + '=' * 80 + '\nMSG: '
    blocks = text.split(sep)
    assert blocks[0] == top
    names = [b.split('\n', 1)[0] for b in blocks[1:]]
    assert len(names) == len(set(names)), names
    assert set(names) == _deps_by_introspection(type_name)
    for block in blocks[1:]:
        dep, body = block.split('\n', 1)
        dpkg, dname = dep.split('/')
        assert body == (Path(mcap_io._share_dir(dpkg)) / 'msg' / f'{dname}.msg').read_text()
    # every MSG: line follows a line of exactly 80 '=' and nothing else looks like one
    lines = text.split('\n')
    for k, line in enumerate(lines):
        if line.startswith('MSG:'):
            assert re.fullmatch(r'MSG: [a-z0-9_]+/[A-Za-z0-9_]+', line)
            assert lines[k - 1] == '=' * 80
    # accepts the short form too
    assert message_definition(f'{pkg}/{name}') == text


def test_schema_dependency_order_is_rosbag2s():
    # depth first, children sorted: PoseWithCovarianceStamped -> PoseWithCovariance -> Pose ->
    # Point, Quaternion; then std_msgs/Header -> builtin_interfaces/Time
    text = message_definition('geometry_msgs/msg/PoseWithCovarianceStamped')
    assert re.findall(r'^MSG: (\S+)$', text, re.M) == [
        'geometry_msgs/PoseWithCovariance', 'geometry_msgs/Pose', 'geometry_msgs/Point',
        'geometry_msgs/Quaternion', 'std_msgs/Header', 'builtin_interfaces/Time']


# ------------------------------------------------------------------------------------------
# round trip
# ------------------------------------------------------------------------------------------

def test_round_trip_mcap_ros2_and_read_messages(tmp_path):
    path = tmp_path / 'rt.mcap'
    written = write_sample_file(path, per_type=4)

    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == 'ros2' and 'bcmhe_ros' in header.library
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert all(ci.message_index_length > 0 for ci in summary.chunk_indexes)
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg'
            assert schema.data.decode() == message_definition(schema.name)
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
        decoded = list(reader.iter_decoded_messages(log_time_order=True))
    assert len(decoded) == len(written)
    for (topic, type_name, msg, log_t, pub_t), (schema, channel, message, dec) in zip(
            written, decoded):
        assert channel.topic == topic and schema.name == type_name
        assert message.log_time == log_t and message.publish_time == pub_t
        assert_same(msg, dec, topic)

    got = list(read_messages(path))
    assert len(got) == len(written)
    for w, g in zip(written, got):
        assert g[0] == w[0] and g[1] == w[1] and g[3] == w[3] and g[4] == w[4]
        assert type(g[2]) is type(w[2])
        assert g[2] == w[2]
        assert_same(w[2], g[2], w[0])

    # topic subset, helpers
    subset = list(read_messages(path, topics=['/clock']))
    assert [m[2] for m in subset] == [w[2] for w in written if w[0] == '/clock']
    assert topics_and_types(path) == {w[0]: w[1] for w in written}


def test_offered_qos_profiles_metadata(tmp_path):
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=7,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL,
                     deadline=Duration(seconds=0, nanoseconds=500_000_000),
                     lifespan=Duration(seconds=2, nanoseconds=3),
                     liveliness=LivelinessPolicy.MANUAL_BY_TOPIC,
                     liveliness_lease_duration=Duration(seconds=3),
                     avoid_ros_namespace_conventions=True)
    expected_text = (
        '- history: keep_all\n  depth: 7\n  reliability: reliable\n'
        '  durability: transient_local\n  deadline:\n    sec: 0\n    nsec: 500000000\n'
        '  lifespan:\n    sec: 2\n    nsec: 3\n  liveliness: manual_by_topic\n'
        '  liveliness_lease_duration:\n    sec: 3\n    nsec: 0\n'
        '  avoid_ros_namespace_conventions: true')
    assert qos_to_metadata(qos) == expected_text
    assert qos_to_metadata([qos]) == expected_text

    path = tmp_path / 'qos.mcap'
    with McapWriter(path) as w:
        w.add_topic('/a', 'rosgraph_msgs/msg/Clock', qos)
        w.add_topic('/b', 'rosgraph_msgs/msg/Clock', None)
        w.write('/a', clock(1), 10, 10)
    with open(path, 'rb') as f:
        channels = {c.topic: c for c in make_reader(f).get_summary().channels.values()}
    meta = channels['/a'].metadata
    assert meta['offered_qos_profiles'] == expected_text
    assert meta['topic_type_hash'].startswith('RIHS01_')
    assert metadata_to_qos(meta['offered_qos_profiles']) == qos
    assert read_qos(path) == {'/a': [qos], '/b': []}

    # infinite durations (what Fast DDS reports for defaults) and the rmw 'unknown' history
    pub_like = QoSProfile(history=HistoryPolicy.UNKNOWN, depth=0,
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE, deadline=Infinite,
                          lifespan=Infinite, liveliness=LivelinessPolicy.AUTOMATIC,
                          liveliness_lease_duration=Infinite)
    text = qos_to_metadata([pub_like, qos])
    assert '  deadline:\n    sec: 9223372036\n    nsec: 854775807\n' in text
    assert text.startswith('- history: unknown\n  depth: 0\n  reliability: best_effort\n')
    assert metadata_to_qos_list(text) == [pub_like, qos]
    # metadata versions <= 8 stored the rmw enum numbers; Foxy stored another "infinity"
    legacy = ('- history: 1\n  depth: 5\n  reliability: 2\n  durability: 1\n'
              '  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n'
              '  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n'
              '  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n'
              '  avoid_ros_namespace_conventions: false')
    q = metadata_to_qos(legacy)
    assert (q.history, q.depth, q.reliability, q.durability, q.liveliness) == (
        HistoryPolicy.KEEP_LAST, 5, ReliabilityPolicy.BEST_EFFORT,
        DurabilityPolicy.TRANSIENT_LOCAL, LivelinessPolicy.AUTOMATIC)
    assert q.deadline == Infinite


def test_metadata_record_and_close_idempotent(tmp_path):
    path = tmp_path / 'meta.mcap'
    w = McapWriter(path)
    w.add_metadata('bcmhe_ros', {'scenario': 'loop', 'seed': 3})
    w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
    w.write('/clock', clock(0).__class__(), 5)
    w.close()
    w.close()
    with pytest.raises(ValueError):
        w.write('/clock', clock(0), 6)
    assert read_metadata(path) == {'bcmhe_ros': {'scenario': 'loop', 'seed': '3'}}


# ------------------------------------------------------------------------------------------
# truncation
# ------------------------------------------------------------------------------------------

def test_truncated_file_reads_a_prefix(tmp_path):
    path = tmp_path / 'full.mcap'
    n = 3000
    written = []
    with McapWriter(path, chunk_size=8 * 1024) as w:
        w.add_topic('/wheel_speeds', 'sensor_msgs/msg/JointState', RELIABLE_ALL)
        w.add_topic('/bearings', 'sensor_msgs/msg/PointCloud2', RELIABLE_ALL)
        for i in range(n):
            topic, msg = (('/wheel_speeds', joint_state(i)) if i % 3
                          else ('/bearings', point_cloud(i)))
            w.write(topic, msg, 1000 + i, 999 + i)
            written.append((topic, msg, 1000 + i))
    data = path.read_bytes()
    for fraction in (0.6, 0.3, 0.97):
        cut = tmp_path / f'cut{fraction}.mcap'
        cut.write_bytes(data[:int(len(data) * fraction)])
        got = list(read_messages(cut))
        # all intact, in order, a prefix; at most one chunk (< 8 KiB + one message) missing
        assert len(got) >= int(n * fraction * 0.8), (fraction, len(got))
        assert len(got) < n if fraction <= 0.6 else len(got) <= n  # 0.97: may be in summary
        for (topic, _type, msg, log_t, _pub), (w_topic, w_msg, w_log) in zip(got, written):
            assert (topic, log_t) == (w_topic, w_log)
            assert msg == w_msg
        assert set(topics_and_types(cut)) == {'/wheel_speeds', '/bearings'}
        assert read_qos(cut)['/bearings'] == [RELIABLE_ALL]
    # cut inside the header/first records: nothing, no exception
    tiny = tmp_path / 'tiny.mcap'
    tiny.write_bytes(data[:20])
    assert list(read_messages(tiny)) == []


def test_unclosed_writer_file_is_readable_after_flush(tmp_path):
    # the state a SIGKILLed recorder leaves: flushed chunks, no summary, no footer
    path = tmp_path / 'open.mcap'
    w = McapWriter(path, flush_interval_s=None)
    w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
    for i in range(50):
        w.write('/clock', clock(i), 100 + i)
    w.flush()
    for i in range(50, 60):  # still in the open chunk: lost in a crash
        w.write('/clock', clock(i), 100 + i)
    snapshot = tmp_path / 'crash.mcap'
    snapshot.write_bytes(path.read_bytes())
    w.close()
    got = list(read_messages(snapshot))
    assert [g[2] for g in got] == [clock(i) for i in range(50)]


def test_time_based_flush_bounds_the_loss(tmp_path):
    path = tmp_path / 'timed.mcap'
    w = McapWriter(path, chunk_size=1 << 30, flush_interval_s=0.05)
    w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
    w.write('/clock', clock(0), 1)
    # maybe_flush is what the recorder's timer calls; it must flush once the interval passed
    assert poll_until(w.maybe_flush, timeout_s=2.0)
    assert [g[2] for g in read_messages(path)] == [clock(0)]  # on disk without close()
    w.close()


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
    env = dict(os.environ)
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'bcmhe_ros.record', '-o', str(out), t_js, t_pose],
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
    assert read_metadata(out)['bcmhe_ros']['recorder'] == 'bcmhe_ros.record'
