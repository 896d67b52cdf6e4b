"""ROS 2 node ``bcmhe_estimator``: the BCD-MHE estimator on live or replayed topics.

A thin layer: messages go through ``MeasurementInput`` (conversion, then the
``TickAssembler``, which owns the ``BcdMhe``), outputs are published after every tick.
Every ``EstimatorSettings`` field is a read-only parameter of the same name and type,
read once at start-up; a bad value stops the node with a FATAL line naming it.

Subscribes (relative names): ``wheel_speeds``, ``inertial_delta``, ``bearings``.
Publishes: ``bcmhe/pose``, ``bcmhe/path``, ``bcmhe/landmarks``, ``/diagnostics``.
Topics: ``ros.topics``; messages: ``ros.conversions``; parameters: ``ros.parameters``.

Run: ``ros2 run bcmhe_ros estimator_node --ros-args --params-file config/estimator.yaml``.
"""
from __future__ import annotations

import argparse
import sys
import time

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from ..core.tick_assembler import TickAssembler
from . import parameters, topics
from .estimate_messages import EstimateOutputs
from .measurement_input import MeasurementInput
from .node_main import run_node

NODE_NAME = topics.ESTIMATOR_NODE


class StartupError(RuntimeError):
    """A parameter problem that prevents the node from starting; str() names the parameter."""


_TYPE_HINT = {ParameterType.PARAMETER_DOUBLE: 'a float (write 1.0, not 1)',
              ParameterType.PARAMETER_INTEGER: 'an integer',
              ParameterType.PARAMETER_STRING: 'a string',
              ParameterType.PARAMETER_DOUBLE_ARRAY: 'a list of floats (write [0.0, 1.0])',
              ParameterType.PARAMETER_BOOL: 'true or false'}


class EstimatorNode(Node):
    """The estimator node; raises StartupError on a bad parameter."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.settings, p = self._read_parameters()
        self.map_frame, self.base_frame = p['map_frame'], p['base_frame']
        self.stall_timeout = p['stall_timeout']
        self._warn_unknown_overrides()

        self.assembler = TickAssembler(self.settings, log=self._log_input_problem)
        self.input = MeasurementInput(self.assembler, self.base_frame, self.map_frame)
        # Output messages and their state (path, DELETEALL, counters), shared with run_bag.
        self.outputs = EstimateOutputs(self.map_frame, p['path_max_length'], p['ellipse_sigma'])
        self.node_counters = self.outputs.counters
        self._last_progress = time.monotonic()
        self._closed = False

        self.pose_pub, self.path_pub, self.markers_pub, self.diagnostics_pub = (
            self.create_publisher(t.msg_class, t.relative, t.qos)
            for t in topics.ESTIMATOR_OUTPUTS)
        for t in topics.MEASUREMENTS:
            self.create_subscription(t.msg_class, t.relative,
                                     lambda msg, stream=t.stream: self._on_measurement(stream, msg),
                                     t.qos)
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
    def _read_parameters(self):
        """Declare the schema's parameters (read-only, described) and resolve them."""
        errors, values = [], {}
        for name, default, doc, constraint in parameters.schema():
            descriptor = ParameterDescriptor(description=doc, read_only=True,
                                             additional_constraints=constraint)
            try:
                values[name] = self.declare_parameter(name, default, descriptor).value
            except (InvalidParameterTypeException, InvalidParameterValueException) as e:
                errors.append(f'parameter {name!r} must be '
                              f'{_TYPE_HINT[descriptor_type(default)]}: {e}')
        if errors:
            raise StartupError('; '.join(errors))
        try:
            return parameters.resolve(values)
        except parameters.ParameterError as e:
            raise StartupError(str(e)) from None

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

    def _on_measurement(self, stream: str, msg):
        self._publish(self.input.add(stream, msg))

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


def descriptor_type(default) -> int:
    """The ParameterType of a parameter default."""
    return {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
            float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING,
            list: ParameterType.PARAMETER_DOUBLE_ARRAY}[type(default)]


def _parser() -> argparse.ArgumentParser:
    lines = [f'  {name} (default {default!r}; {constraint}): {doc}'
             for name, default, doc, constraint in parameters.schema()]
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
