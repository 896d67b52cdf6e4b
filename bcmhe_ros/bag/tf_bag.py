"""``/tf`` in bags, without a Python ``tf2_msgs`` type.

``record`` and ``run_bag`` write ``/tf`` (``tf2_msgs/msg/TFMessage``) so RViz and Foxglove can
place the robot, and the bearings published in ``base_link``, in the map: map -> base_link
from every ``/bcmhe/pose`` and map -> base_link_truth from every ``/ground_truth/pose``. The
schema is :data:`TF_DEFINITION` (TFMessage's one-line definition, written here, followed by the
installed geometry_msgs/TransformStamped definition in rosbag2's layout); the CDR bytes come
from mcap_ros2's dynamic serializer for that definition. Where ``tf2_msgs`` imports and a node
publishes ``/tf`` itself, the recorder records that instead (``record`` docstring).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Optional

from mcap_ros2._dynamic import serialize_dynamic

from ..ros import conversions as conv
from ..ros import topics
from .mcap_io import message_definition

TF_TYPE = 'tf2_msgs/msg/TFMessage'
_TFMESSAGE_MSG = 'geometry_msgs/TransformStamped[] transforms\n'
"""tf2_msgs/msg/TFMessage.msg of ROS 2 (geometry2), the whole file."""


@lru_cache(maxsize=1)
def tf_definition() -> str:
    """The ros2msg schema text of tf2_msgs/msg/TFMessage, as rosbag2 stores it."""
    return (_TFMESSAGE_MSG + '\n' + '=' * 80 + '\nMSG: geometry_msgs/TransformStamped\n'
            + message_definition('geometry_msgs/msg/TransformStamped'))


@lru_cache(maxsize=1)
def _encoder():
    return serialize_dynamic(TF_TYPE, tf_definition())[TF_TYPE]


def _stamp(stamp_ns: int) -> dict:
    return {'sec': int(stamp_ns) // 10**9, 'nanosec': int(stamp_ns) % 10**9}


def encode_tf(stamp_ns: int, parent: str, child: str, position, orientation) -> bytes:
    """CDR bytes of a TFMessage with one transform parent -> child (position x, y, z;
    orientation x, y, z, w)."""
    px, py, pz = (float(v) for v in position)
    qx, qy, qz, qw = (float(v) for v in orientation)
    return _encoder()({'transforms': [{
        'header': {'stamp': _stamp(stamp_ns), 'frame_id': parent},
        'child_frame_id': child,
        'transform': {'translation': {'x': px, 'y': py, 'z': pz},
                      'rotation': {'x': qx, 'y': qy, 'z': qz, 'w': qw}}}]})


def child_frame(topic: str) -> Optional[str]:
    """The child frame whose transform a pose topic gives, or None."""
    return {topics.ESTIMATE_POSE.name: topics.ESTIMATE_CHILD_FRAME,
            topics.GROUND_TRUTH_POSE.name: topics.TRUTH_CHILD_FRAME}.get(topic)


def tf_from_pose_msg(topic: str, msg) -> Optional[tuple[int, bytes]]:
    """(stamp, TFMessage bytes) for a /bcmhe/pose or /ground_truth/pose message, else None."""
    child = child_frame(topic)
    if child is None:
        return None
    pose = msg.pose.pose if hasattr(msg.pose, 'pose') else msg.pose
    p, q = pose.position, pose.orientation
    stamp = conv.time_to_ns(msg.header.stamp)
    return stamp, encode_tf(stamp, msg.header.frame_id, child, (p.x, p.y, p.z),
                            (q.x, q.y, q.z, q.w))
