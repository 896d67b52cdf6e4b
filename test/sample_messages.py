"""Sample messages of every type the package records, for the MCAP tests (imported as
``sample_messages``: test/conftest.py puts this folder on sys.path)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, List

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2, PointField
from visualization_msgs.msg import Marker, MarkerArray

from bcmhe_ros.bag.mcap_io import McapWriter

RELIABLE_ALL = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=1000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)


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
