"""TF for the nodes: map -> base_link from a planar pose, broadcast where ``tf2_msgs`` imports.

``tf2_msgs`` is part of every ROS 2 install but not of the PyPI wheels this repository's venv
uses. :class:`TfBroadcaster` publishes ``/tf`` (``topics.TF``) when the package imports and
otherwise logs one INFO line saying TF is off; the rest of the node is the same either way.
Bags get ``/tf`` in both cases (``bag.tf_bag`` writes it without a Python type).
"""
from __future__ import annotations

import importlib
import math
from typing import Optional

from geometry_msgs.msg import TransformStamped

from . import conversions as conv
from . import topics


def tf_message_class() -> Optional[type]:
    """``tf2_msgs.msg.TFMessage``, or None where tf2_msgs is not installed."""
    try:
        return getattr(importlib.import_module('tf2_msgs.msg'), 'TFMessage')
    except (ImportError, AttributeError):
        return None


def planar_transform(stamp_ns: int, parent: str, child: str, x: float, y: float,
                     theta: float) -> TransformStamped:
    """parent -> child for the planar pose (x, y, theta): translation (x, y, 0), yaw theta."""
    t = TransformStamped()
    t.header.stamp = conv.stamp_to_time(int(stamp_ns))
    t.header.frame_id = parent
    t.child_frame_id = child
    t.transform.translation.x = float(x)
    t.transform.translation.y = float(y)
    t.transform.rotation.z = math.sin(theta / 2.0)
    t.transform.rotation.w = math.cos(theta / 2.0)
    return t


class TfBroadcaster:
    """``/tf`` of one node, or nothing (one INFO line) without tf2_msgs."""

    def __init__(self, node, what: str):
        self._cls = tf_message_class()
        self.published = 0
        self._pub = None
        if self._cls is None:
            node.get_logger().info(f'TF is off: tf2_msgs is not installed, so {what} is not '
                                   f'broadcast on /tf (bags written by record and run_bag '
                                   f'still carry it)')
            return
        self._pub = node.create_publisher(self._cls, topics.TF.relative, topics.TF.qos)

    @property
    def enabled(self) -> bool:
        return self._pub is not None

    def send(self, transform: TransformStamped) -> None:
        if self._pub is None:
            return
        self._pub.publish(self._cls(transforms=[transform]))
        self.published += 1
