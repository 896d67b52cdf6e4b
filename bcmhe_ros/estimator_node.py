"""ROS 2 node ``bcmhe_estimator``: the BCD-MHE estimator on live or replayed topics.

A thin layer: messages are converted by ``conversions``, ticks are assembled by
``TickAssembler`` (which owns the ``BcdMhe``), outputs are published after every tick.
Every ``EstimatorSettings`` field is a read-only parameter of the same name and type,
read once at start-up; a bad value stops the node with a FATAL line naming it.

Subscribes (relative names): ``wheel_speeds``, ``inertial_delta``, ``bearings``.
Publishes: ``bcmhe/pose``, ``bcmhe/path``, ``bcmhe/landmarks``, ``/diagnostics``.
Topic contract: ``bcmhe_ros.conversions``; QoS: ``bcmhe_ros.qos``.

Run: ``ros2 run bcmhe_ros estimator_node --ros-args --params-file config/estimator.yaml``.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from sensor_msgs.msg import JointState, PointCloud2
from visualization_msgs.msg import MarkerArray

from . import conversions as conv
from . import qos
from .estimate_messages import EstimateOutputs
from .node_main import run_node
from .settings import EstimatorSettings, field_docs
from .tick_assembler import TickAssembler

NODE_NAME = 'bcmhe_estimator'

# Node parameters besides the EstimatorSettings fields: name -> (default, description).
NODE_PARAMETERS = {
    'map_frame': ('map', 'Frame of the estimates (the known initial pose, REP-105).'),
    'base_frame': ('base_link', 'Body frame expected on wheel_speeds and bearings (REP-103).'),
    'path_max_length': (0, 'Poses kept in bcmhe/path (0 = all).'),
    'ellipse_sigma': (2.0, 'k of the k-sigma landmark ellipses in bcmhe/landmarks; in 2D the '
                           'k-sigma ellipse holds 1 - exp(-k^2/2) of the mass (2.0: 86.5%).'),
    'visualization_period': (0.0, 'bcmhe/path and bcmhe/landmarks: 0.0 = after every tick; '
                                  'T > 0 = at most every T s (wall time), which keeps a node '
                                  'fed faster than real time from spending its time on markers.'),
    'diagnostics_period': (1.0, 'Period of /diagnostics [s, wall time].'),
    'stall_timeout': (2.0, 'If no tick completes for this long [s, wall] while bearing frames '
                           'wait, the missing data is given up for lost and the waiting ticks '
                           'run (TickAssembler.flush); 0 = wait forever.'),
}


class StartupError(RuntimeError):
    """A parameter problem that prevents the node from starting; str() names the parameter."""


def _ros_default(value):
    """The parameter default for a dataclass default (tuples become float arrays)."""
    if isinstance(value, tuple):
        return [float(v) for v in value]
    return value


_TYPE_HINT = {ParameterType.PARAMETER_DOUBLE: 'a float (write 1.0, not 1)',
              ParameterType.PARAMETER_INTEGER: 'an integer',
              ParameterType.PARAMETER_STRING: 'a string',
              ParameterType.PARAMETER_DOUBLE_ARRAY: 'a list of floats (write [0.0, 1.0])',
              ParameterType.PARAMETER_BOOL: 'true or false'}


class EstimatorNode(Node):
    """The estimator node; raises StartupError on a bad parameter."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.settings = self._read_settings()
        p = self._read_node_parameters()
        self.map_frame, self.base_frame = p['map_frame'], p['base_frame']
        self.path_max_length = p['path_max_length']
        self.ellipse_sigma = p['ellipse_sigma']
        self.stall_timeout = p['stall_timeout']
        self._warn_unknown_overrides()

        self.assembler = TickAssembler(self.settings, log=self._log_input_problem)
        # Output messages and their state (path, DELETEALL, counters), shared with run_bag.
        self.outputs = EstimateOutputs(self.map_frame, self.path_max_length, self.ellipse_sigma)
        self.node_counters = self.outputs.counters
        self._last_progress = time.monotonic()
        self._closed = False

        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, 'bcmhe/pose',
                                              qos.ESTIMATE_POSE)
        self.path_pub = self.create_publisher(Path, 'bcmhe/path', qos.LATEST_STATE)
        self.markers_pub = self.create_publisher(MarkerArray, 'bcmhe/landmarks',
                                                 qos.LATEST_STATE)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                     qos.DIAGNOSTICS)
        self.create_subscription(JointState, 'wheel_speeds', self._on_wheel_speeds,
                                 qos.MEASUREMENTS)
        self.create_subscription(PoseWithCovarianceStamped, 'inertial_delta', self._on_inertial,
                                 qos.MEASUREMENTS)
        self.create_subscription(PointCloud2, 'bearings', self._on_bearings, qos.MEASUREMENTS)
        self._wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(p['diagnostics_period'], self._on_timer, clock=self._wall)
        self._visual_pending = None           # newest estimate not yet drawn
        if p['visualization_period'] > 0:
            self.create_timer(p['visualization_period'], self._publish_visualization,
                              clock=self._wall)
        self._throttle_visualization = p['visualization_period'] > 0
        s = self.settings
        self.get_logger().info(
            f'started: horizon N={s.horizon}, dt_vis={s.dt_vis} s, m={s.m}, '
            f'workers={s.workers}; waiting for wheel_speeds, inertial_delta, bearings')

    # -- parameters ---------------------------------------------------------------------
    def _declare(self, name, default, description, errors):
        descriptor = ParameterDescriptor(description=description, read_only=True)
        try:
            return self.declare_parameter(name, default, descriptor).value
        except (InvalidParameterTypeException, InvalidParameterValueException) as e:
            expected = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
                        float: ParameterType.PARAMETER_DOUBLE,
                        str: ParameterType.PARAMETER_STRING,
                        list: ParameterType.PARAMETER_DOUBLE_ARRAY}[type(default)]
            errors.append(f'parameter {name!r} must be {_TYPE_HINT[expected]}: {e}')
            return default

    def _read_settings(self) -> EstimatorSettings:
        docs = field_docs()
        errors, values = [], {}
        for f in dataclasses.fields(EstimatorSettings):
            values[f.name] = self._declare(f.name, _ros_default(f.default),
                                           docs.get(f.name, f.name), errors)
        if errors:
            raise StartupError('; '.join(errors))
        try:
            return EstimatorSettings.from_mapping(values)
        except ValueError as e:
            raise StartupError(f'bad parameter: {e}') from None

    def _read_node_parameters(self) -> dict:
        errors = []
        p = {name: self._declare(name, default, doc, errors)
             for name, (default, doc) in NODE_PARAMETERS.items()}
        if not errors:
            checks = (('map_frame', bool(p['map_frame']), 'must not be empty'),
                      ('base_frame', bool(p['base_frame']), 'must not be empty'),
                      ('path_max_length', p['path_max_length'] >= 0, 'must be >= 0'),
                      ('ellipse_sigma', math.isfinite(p['ellipse_sigma'])
                       and p['ellipse_sigma'] > 0, 'must be > 0'),
                      ('visualization_period', math.isfinite(p['visualization_period'])
                       and p['visualization_period'] >= 0, 'must be >= 0'),
                      ('diagnostics_period', math.isfinite(p['diagnostics_period'])
                       and p['diagnostics_period'] > 0, 'must be > 0'),
                      ('stall_timeout', math.isfinite(p['stall_timeout'])
                       and p['stall_timeout'] >= 0, 'must be >= 0'))
            errors = [f'parameter {name!r} {why}, got {p[name]!r}' for name, ok, why in checks
                      if not ok]
        if errors:
            raise StartupError('; '.join(errors))
        return p

    def _warn_unknown_overrides(self):
        # rclpy ignores overrides that are never declared: say so, a typo is otherwise silent.
        overrides = getattr(self, '_parameter_overrides', {})
        unknown = sorted(n for n in overrides
                         if not self.has_parameter(n) and not n.startswith('qos_overrides.'))
        if unknown:
            self.get_logger().warning(f'ignoring unknown parameter(s): {", ".join(unknown)}')

    # -- inputs -------------------------------------------------------------------------
    def _log_input_problem(self, reason: str):
        self.get_logger().warning(reason)

    def _on_wheel_speeds(self, msg: JointState):
        try:
            rec = conv.wheel_speeds_from_msg(msg, self.base_frame)
        except conv.MalformedMessage as e:
            self.assembler.note_malformed('wheel_speeds', str(e))
            return
        self._publish(self.assembler.add_wheel_speeds(rec))

    def _on_inertial(self, msg: PoseWithCovarianceStamped):
        try:
            rec = conv.inertial_from_msg(msg, self.assembler.dt_vis_ns, self.map_frame)
        except conv.MalformedMessage as e:
            self.assembler.note_malformed('inertial', str(e))
            return
        self._publish(self.assembler.add_inertial(rec))

    def _on_bearings(self, msg: PointCloud2):
        try:
            rec = conv.bearings_from_msg(msg, self.base_frame)
        except conv.MalformedMessage as e:
            self.assembler.note_malformed('bearings', str(e))
            return
        self._publish(self.assembler.add_bearings(rec))

    # -- outputs ------------------------------------------------------------------------
    def _publish(self, estimates):
        if not estimates:
            return
        self._last_progress = time.monotonic()
        poses, last = self.outputs.add(estimates, on_nonfinite=self._log_nonfinite)
        for msg in poses:
            self.pose_pub.publish(msg)
        if last is None:
            return
        self._visual_pending = last
        if not self._throttle_visualization:
            self._publish_visualization()

    def _log_nonfinite(self, est):
        self.get_logger().error(f'tick {est.k}: the estimate is not finite; not published',
                                once=True)

    def _publish_visualization(self):
        last, self._visual_pending = self._visual_pending, None
        if last is None:
            return
        path, markers = self.outputs.visualization(last)
        self.path_pub.publish(path)
        self.markers_pub.publish(markers)

    def _on_timer(self):
        waiting = self.assembler.pending()['bearings'] > 0
        if (self.stall_timeout > 0 and waiting
                and time.monotonic() - self._last_progress > self.stall_timeout):
            self.get_logger().warning(
                f'no tick for {self.stall_timeout} s while bearing frames wait: running them '
                f'with the data that arrived (missing data is held/substituted and counted)')
            self._publish(self.assembler.flush())
            self._last_progress = time.monotonic()
        self.publish_diagnostics()

    def diagnostics(self) -> tuple[str, str, dict]:
        """(level, message, key/values) of the estimator's status."""
        return self.outputs.status(self.assembler)

    def publish_diagnostics(self):
        self.diagnostics_pub.publish(self.outputs.diagnostics(
            self.assembler, self.get_clock().now().nanoseconds, self.get_name(),
            hardware_id=self.get_fully_qualified_name()))

    def close(self):
        """Final diagnostics (if the context is still up) and the estimator's thread pool."""
        if self._closed:
            return
        self._closed = True
        if self.context.ok():
            try:
                self._publish_visualization()
                self.publish_diagnostics()
            except Exception as e:  # noqa: BLE001 - shutting down; report, do not mask
                self.get_logger().warning(f'final diagnostics not published: {e}')
        level, message, values = self.diagnostics()
        self.get_logger().info(f'stopping after {values["ticks"]} ticks: {message}')
        self.assembler.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def _parser() -> argparse.ArgumentParser:
    docs = field_docs()
    lines = [f'  {f.name} (default {_ros_default(f.default)!r}): {docs.get(f.name, "")}'
             for f in dataclasses.fields(EstimatorSettings)]
    lines += [f'  {n} (default {d!r}): {doc}' for n, (d, doc) in NODE_PARAMETERS.items()]
    return argparse.ArgumentParser(
        prog='estimator_node', formatter_class=argparse.RawDescriptionHelpFormatter,
        description='BCD-MHE estimator node (bcmhe_estimator): subscribes to wheel_speeds, '
                    'inertial_delta and bearings, publishes bcmhe/pose, bcmhe/path, '
                    'bcmhe/landmarks and /diagnostics.',
        epilog='ROS arguments follow --ros-args, e.g.\n'
               '  estimator_node --ros-args --params-file config/estimator.yaml '
               '-p horizon:=5\n\nparameters:\n' + '\n'.join(lines))


def main(argv=None) -> int:
    return run_node(argv, _parser(), EstimatorNode, StartupError, NODE_NAME)

if __name__ == '__main__':
    sys.exit(main())
