"""Every topic of the package in one table: name, type, QoS, and the stream it carries.

Nodes create their publishers and subscriptions from this table (``relative`` names, so
namespaces and ``--ros-args -r`` remapping apply; ``/clock`` and ``/diagnostics`` are absolute
by convention, as is ``/tf``); the recorder, the replayer, ``run_bag``, the bag evaluation
and the main job take their topic lists from it. The README's topic table documents the same rows.
Node names of the package's executables are here too: they are part of the graph's interface.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Optional

from rclpy.qos import QoSProfile

from . import qos

ESTIMATOR_NODE = 'bcmhe_estimator'
SIM_NODE = 'bcmhe_sim'
RECORDER_NODE = 'bcmhe_recorder'
REPLAY_NODE = 'bcmhe_replay'


@dataclass(frozen=True)
class Topic:
    """One topic: ``name`` is the absolute name in the root namespace."""

    name: str
    type: str                      # 'pkg/msg/Type'
    qos: QoSProfile
    role: str                      # measurement, clock, ground_truth, estimate or transform
    stream: Optional[str] = None   # the TickAssembler stream a measurement topic feeds

    @property
    def relative(self) -> str:
        """The name a node uses (relative, except the absolute /clock, /diagnostics, /tf)."""
        absolute = ('/clock', '/diagnostics', '/tf')
        return self.name if self.name in absolute else self.name.lstrip('/')

    @property
    def msg_class(self) -> type:
        pkg, ns, name = self.type.split('/')
        return getattr(importlib.import_module(f'{pkg}.{ns}'), name)


WHEEL_SPEEDS = Topic('/wheel_speeds', 'sensor_msgs/msg/JointState', qos.MEASUREMENTS,
                     'measurement', 'wheel_speeds')
INERTIAL_DELTA = Topic('/inertial_delta', 'geometry_msgs/msg/PoseWithCovarianceStamped',
                       qos.MEASUREMENTS, 'measurement', 'inertial')
BEARINGS = Topic('/bearings', 'sensor_msgs/msg/PointCloud2', qos.MEASUREMENTS, 'measurement',
                 'bearings')
CLOCK = Topic('/clock', 'rosgraph_msgs/msg/Clock', qos.CLOCK, 'clock')
GROUND_TRUTH_POSE = Topic('/ground_truth/pose', 'geometry_msgs/msg/PoseStamped',
                          qos.GROUND_TRUTH_POSE, 'ground_truth')
GROUND_TRUTH_LANDMARKS = Topic('/ground_truth/landmarks', 'sensor_msgs/msg/PointCloud2',
                               qos.GROUND_TRUTH_MAP, 'ground_truth')
ESTIMATE_POSE = Topic('/bcmhe/pose', 'geometry_msgs/msg/PoseWithCovarianceStamped',
                      qos.ESTIMATE_POSE, 'estimate')
ESTIMATE_PATH = Topic('/bcmhe/path', 'nav_msgs/msg/Path', qos.LATEST_STATE, 'estimate')
ESTIMATE_LANDMARKS = Topic('/bcmhe/landmarks', 'visualization_msgs/msg/MarkerArray',
                           qos.LATEST_STATE, 'estimate')
DIAGNOSTICS = Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', qos.DIAGNOSTICS,
                    'estimate')
TF = Topic('/tf', 'tf2_msgs/msg/TFMessage', qos.TF, 'transform')
"""map -> base_link (estimate) and map -> base_link_truth (simulator), published only where
tf2_msgs imports (``ros.transforms``); bags get it either way (``bag.tf_bag``)."""

ESTIMATE_CHILD_FRAME = 'base_link'
"""Child frame of the estimator's map -> base_link transform (its ``base_frame``)."""
TRUTH_CHILD_FRAME = 'base_link_truth'
"""Child frame of the simulator's true map -> base_link_truth transform."""

TOPICS = (WHEEL_SPEEDS, INERTIAL_DELTA, BEARINGS, CLOCK, GROUND_TRUTH_POSE,
          GROUND_TRUTH_LANDMARKS, ESTIMATE_POSE, ESTIMATE_PATH, ESTIMATE_LANDMARKS, DIAGNOSTICS,
          TF)
"""Every topic, in the order of the README table."""
MEASUREMENTS = (WHEEL_SPEEDS, INERTIAL_DELTA, BEARINGS)
GROUND_TRUTH = (GROUND_TRUTH_POSE, GROUND_TRUTH_LANDMARKS)
SIM_OUTPUTS = (*MEASUREMENTS, CLOCK, *GROUND_TRUTH)
"""What sim_node publishes (besides /tf where tf2_msgs imports)."""
REPLAY_DEFAULT = (*MEASUREMENTS, CLOCK)
"""What replay republishes unless told otherwise: the estimator's inputs and the clock, never
a bag's old estimates."""
ESTIMATOR_OUTPUTS = (ESTIMATE_POSE, ESTIMATE_PATH, ESTIMATE_LANDMARKS, DIAGNOSTICS)
BY_NAME = {t.name: t for t in TOPICS}


def names(topics) -> tuple:
    return tuple(t.name for t in topics)
