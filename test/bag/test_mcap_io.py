"""MCAP files in rosbag2's conventions: schemas, QoS metadata, round trips, truncation.

No DDS here: recording and replaying over DDS is test/system/test_record_replay.py.
"""
from __future__ import annotations

import time

import re
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.duration import Duration, Infinite
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy)

from bcmhe_ros.bag import mcap_io
from bcmhe_ros.bag.mcap_io import (
    McapWriter, message_definition, metadata_to_qos, metadata_to_qos_list, qos_to_metadata,
    read_messages, read_metadata, read_qos, topics_and_types)

from sample_messages import (RELIABLE_ALL, assert_same, clock, joint_state, point_cloud, write_sample_file)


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
    meta = read_metadata(path)
    assert meta['bcmhe_ros'] == {'scenario': 'loop', 'seed': '3'}
    assert set(meta) == {'bcmhe_ros', 'rosbag2'}          # rosbag2's own record, at close
    assert 'message_count: 1\n' in meta['rosbag2']['serialized_metadata']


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
    deadline = time.monotonic() + 2.0
    while not w.maybe_flush():
        assert time.monotonic() < deadline, 'maybe_flush never flushed'
        time.sleep(0.02)  # the flush interval is wall time: poll it
    assert [g[2] for g in read_messages(path)] == [clock(0)]  # on disk without close()
    w.close()
