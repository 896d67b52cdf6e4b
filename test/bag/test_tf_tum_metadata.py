"""What run_bag and McapWriter write for other tools, without DDS: /tf as tf2_msgs/msg/TFMessage
(decoded by rosbags and mcap_ros2, though tf2_msgs is not installed here), the TUM trajectory
files (round trip against the bag), and rosbag2's metadata record."""
from __future__ import annotations

import math

import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bcmhe_ros.bag import run_bag
from bcmhe_ros.bag.mcap_io import McapWriter, read_messages, read_metadata
from bcmhe_ros.bag.tf_bag import TF_TYPE, tf_definition
from bcmhe_ros.bag.tum import read_tum
from bcmhe_ros.ros import conversions as conv
from sample_messages import RELIABLE_ALL, joint_state
from support import stamp_ns

N_TICKS = 31                      # the 3 s sim_bag: ticks 0..30


def _tf_messages(path):
    """(schema, log_time, raw bytes, mcap_ros2-decoded message) of every /tf message."""
    out = []
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, _channel, message, decoded in reader.iter_decoded_messages(topics=['/tf']):
            out.append((schema, message.log_time, bytes(message.data), decoded))
    return out


def test_run_bag_writes_tf_that_rosbags_and_mcap_ros2_decode(sim_bag, tmp_path):
    out = tmp_path / 'out.mcap'
    assert run_bag.main([str(sim_bag), '-o', str(out)]) == 0
    poses = {stamp_ns(m): m for _t, _ty, m, _l, _p in read_messages(out, ['/bcmhe/pose'])}
    truth = {stamp_ns(m): m for _t, _ty, m, _l, _p in read_messages(out, ['/ground_truth/pose'])}
    assert len(poses) == len(truth) == N_TICKS

    tf = _tf_messages(out)
    assert len(tf) == 2 * N_TICKS                 # one per estimate, one per truth pose
    schema = tf[0][0]
    assert schema.name == TF_TYPE and schema.encoding == 'ros2msg'
    assert schema.data.decode() == tf_definition()
    # rosbags: its own Jazzy tf2_msgs type, and the types parsed from our schema text.
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    assert get_types_from_msg(tf_definition().split('\n' + '=' * 80)[0], TF_TYPE)
    seen = {'base_link': 0, 'base_link_truth': 0}
    for _schema, log_time, data, decoded in tf:
        (t,) = decoded.transforms
        by_rosbags = jazzy.deserialize_cdr(data, TF_TYPE).transforms[0]
        stamp = t.header.stamp.sec * 10**9 + t.header.stamp.nanosec
        assert log_time == stamp
        assert by_rosbags.child_frame_id == t.child_frame_id
        assert by_rosbags.transform.translation.x == t.transform.translation.x
        assert t.header.frame_id == 'map'
        source = (poses[stamp].pose.pose if t.child_frame_id == 'base_link'
                  else truth[stamp].pose)
        seen[t.child_frame_id] += 1
        assert (t.transform.translation.x, t.transform.translation.y) == \
            (source.position.x, source.position.y)
        assert (t.transform.rotation.z, t.transform.rotation.w) == \
            (source.orientation.z, source.orientation.w)
    assert seen == {'base_link': N_TICKS, 'base_link_truth': N_TICKS}


def test_run_bag_tum_files_round_trip_against_the_bag(sim_bag, tmp_path):
    out, tum = tmp_path / 'out.mcap', tmp_path / 'tum'
    assert run_bag.main([str(sim_bag), '-o', str(out), '--tum-out', str(tum)]) == 0
    for name, topic in (('estimate.tum', '/bcmhe/pose'),
                        ('ground_truth.tum', '/ground_truth/pose')):
        rows = read_tum(tum / name)
        msgs = [m for _t, _ty, m, _l, _p in read_messages(out, [topic])]
        assert len(rows) == len(msgs) == N_TICKS
        for row, m in zip(rows, msgs):
            pose = m.pose.pose if topic == '/bcmhe/pose' else m.pose
            p, q = pose.position, pose.orientation
            assert row == (stamp_ns(m), p.x, p.y, p.z, q.x, q.y, q.z, q.w)   # exact
        first = (tum / name).read_text().splitlines()[0].split()
        assert len(first) == 8 and first[0] == '0.000000000'
    # The estimate's heading survives the quaternion: yaw from the TUM row = the message's.
    row = read_tum(tum / 'estimate.tum')[-1]
    last = [m for _t, _ty, m, _l, _p in read_messages(out, ['/bcmhe/pose'])][-1]
    assert math.isclose(2 * math.atan2(row[6], row[7]),
                        conv.quaternion_to_yaw(last.pose.pose.orientation), abs_tol=1e-12)


def test_writer_stores_rosbag2_metadata_at_close(tmp_path):
    path = tmp_path / 'm.mcap'
    with McapWriter(path) as w:
        w.add_topic('/a', 'sensor_msgs/msg/JointState', RELIABLE_ALL)
        w.add_topic('/b', 'sensor_msgs/msg/JointState', RELIABLE_ALL)
        for i in range(7):
            w.write('/a', joint_state(i), 5_000_000_000 + i * 10_000_000)
        w.write('/b', joint_state(0), 5_100_000_000)
    meta = yaml.safe_load(read_metadata(path)['rosbag2']['serialized_metadata'])
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['ros_distro'] == 'jazzy'
    assert meta['message_count'] == 8
    assert meta['starting_time'] == {'nanoseconds_since_epoch': 5_000_000_000}
    assert meta['duration'] == {'nanoseconds': 100_000_000}
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert counts == {'/a': 7, '/b': 1}
    a = meta['topics_with_message_count'][0]['topic_metadata']
    assert a['type'] == 'sensor_msgs/msg/JointState' and a['serialization_format'] == 'cdr'
    assert a['type_description_hash'].startswith('RIHS01_')
    assert 'reliability: reliable' in a['offered_qos_profiles']
    assert meta['files'][0]['message_count'] == 8 and meta['relative_file_paths'] == ['m.mcap']
