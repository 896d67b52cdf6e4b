"""ROS 2 node ``bcmhe_estimator``: the BCD-MHE estimator on live or replayed topics.

A thin layer: messages go through ``MeasurementInput`` (conversion, then the
``TickAssembler``, which owns the ``BcdMhe``), outputs are published after every tick.
Every ``EstimatorSettings`` field is a read-only parameter of the same name and type,
read once at start-up; a bad value stops the node with a FATAL line naming it.

Subscribes (relative names): ``wheel_speeds``, ``inertial_delta``, ``bearings``.
Publishes: ``bcmhe/pose``, ``bcmhe/path``, ``bcmhe/landmarks`` (latched), ``/diagnostics``, and
``/tf`` map -> base_link where tf2_msgs imports (``ros.transforms``; else one INFO line).
``/diagnostics`` is stamped with the node clock (simulated time under ``use_sim_time``; none is
published before the first /clock, which would be stamped 0). On stop it logs what it
published per topic (``published: /bcmhe/pose=N, ...``).
Topics: ``ros.topics``; messages: ``ros.conversions``; parameters: ``ros.parameters``.

Run: ``ros2 run bcmhe_ros estimator_node --ros-args --params-file config/estimator.yaml``.
"""
from __future__ import annotations

import argparse
import collections
import sys
import time

import numpy as np

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from ..core.tick_assembler import TickAssembler
from . import conversions as conv
from . import parameters, topics
from .estimate_messages import EstimateOutputs
from .measurement_input import MeasurementInput
from .node_main import run_node
from .transforms import TfBroadcaster, planar_transform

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
        self.visualization_budget = p['visualization_budget']
        self._warn_unknown_overrides()

        self.assembler = TickAssembler(self.settings, log=self._log_input_problem)
        self.input = MeasurementInput(self.assembler, self.base_frame, self.map_frame)
        # Output messages and their state (path, DELETEALL, counters), shared with run_bag.
        self.outputs = EstimateOutputs(self.map_frame, p['path_max_length'], p['ellipse_sigma'])
        self.node_counters = self.outputs.counters
        self._last_progress = time.monotonic()
        self._arrival = {t.stream: time.monotonic() for t in topics.MEASUREMENTS}
        self._stall_suspect: float | None = None     # first timer that saw the stall
        self._vis_allowed_at = 0.0                   # budget: next visualization when behind
        self._behind = False
        self._dt_vis_ns = self.assembler.dt_vis_ns
        self.node_counters['callback_errors'] = 0
        self._latency = EndToEndLatency()
        self.outputs.extra_values = self._latency.values
        self._closed = False

        self.pose_pub, self.path_pub, self.markers_pub, self.diagnostics_pub = (
            self.create_publisher(t.msg_class, t.relative, t.qos)
            for t in topics.ESTIMATOR_OUTPUTS)
        self.published = {t.name: 0 for t in topics.ESTIMATOR_OUTPUTS}
        self.tf = TfBroadcaster(self, f'{self.map_frame} -> {self.base_frame} (the estimate)')
        for t in topics.MEASUREMENTS:
            self.create_subscription(t.msg_class, t.relative,
                                     lambda msg, info, stream=t.stream:
                                     self._on_measurement(stream, msg, info), t.qos)
        self._wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(p['diagnostics_period'], self._on_timer, clock=self._wall)
        self._visual_pending = None           # newest estimate not yet drawn
        if p['visualization_period'] > 0:
            self.create_timer(p['visualization_period'], self._publish_visualization,
                              clock=self._wall)
        else:                                 # the estimate held back by the budget
            self.create_timer(VISUALIZATION_RETRY_S, self._retry_visualization,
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

    def _on_measurement(self, stream: str, msg, info=None):
        """Convert, assemble, estimate, publish. Nothing raised here leaves the callback: an
        unexpected error is counted (``callback_errors``), logged once, and the message is lost
        (the estimator itself never raises: ``core.guard``)."""
        taken_ns = time.time_ns()
        received_ns = _received_ns(info) or taken_ns
        self._arrival[stream] = time.monotonic()
        queue_ns = max(0, taken_ns - received_ns)
        self._latency.queue(queue_ns)
        try:
            estimates = self.input.add(stream, msg)
            # behind: this message waited longer than a visual period, or complete-looking
            # work is still queued (bearing frames received but not run after this input)
            self._behind = queue_ns > self._dt_vis_ns or self.assembler.backlog_ticks() > 1
            self._publish(estimates, received_ns)
        except Exception as e:  # noqa: BLE001 - a callback must not kill the node
            self.node_counters['callback_errors'] += 1
            self.get_logger().error(f'{stream}: {type(e).__name__}: {e}; message dropped '
                                    f'(counted as callback_errors; not logged again)', once=True)

    # -- outputs ------------------------------------------------------------------------
    def _publish(self, estimates, received_ns: int | None = None):
        if not estimates:
            return
        self._last_progress = time.monotonic()
        poses, last = self.outputs.add(estimates, on_nonfinite=self._log_nonfinite)
        for msg in poses:
            self.pose_pub.publish(msg)
            self.published[topics.ESTIMATE_POSE.name] += 1
            if self.tf.enabled:
                p = msg.pose.pose
                self.tf.send(planar_transform(
                    conv.time_to_ns(msg.header.stamp), self.map_frame, self.base_frame,
                    p.position.x, p.position.y, conv.quaternion_to_yaw(p.orientation)))
        if received_ns is not None and poses:
            self._latency.publish(time.time_ns() - received_ns, len(poses))
        if last is None:
            return
        self._visual_pending = last
        if not self._throttle_visualization and (not self._behind
                                                 or time.monotonic() >= self._vis_allowed_at):
            self._publish_visualization()

    def _retry_visualization(self):
        if self._visual_pending is not None and time.monotonic() >= self._vis_allowed_at:
            self._publish_visualization()

    def _log_nonfinite(self, est):
        self.get_logger().error(f'tick {est.k}: the estimate is not finite; not published',
                                once=True)

    def _publish_visualization(self):
        last, self._visual_pending = self._visual_pending, None
        if last is None:
            return
        t0 = time.monotonic()
        path, markers = self.outputs.visualization(last)
        self.path_pub.publish(path)
        self.markers_pub.publish(markers)
        self.published[topics.ESTIMATE_PATH.name] += 1
        self.published[topics.ESTIMATE_LANDMARKS.name] += 1
        cost = time.monotonic() - t0
        self._vis_allowed_at = t0 + cost / self.visualization_budget
        self._latency.visualization(cost)

    def _on_timer(self):
        try:
            self._check_stall()
        except Exception as e:  # noqa: BLE001 - a callback must not kill the node
            self.node_counters['callback_errors'] += 1
            self.get_logger().error(f'stall check: {type(e).__name__}: {e}', once=True)
        self.publish_diagnostics()

    def _stalled(self, now: float) -> list:
        """The silent streams that hold back waiting bearing frames (empty: no stall)."""
        if self.stall_timeout <= 0 or self.assembler.pending()['bearings'] == 0 \
                or now - self._last_progress <= self.stall_timeout:
            return []
        blocking = self.assembler.blocking_streams()
        silent = [s for s in blocking if now - self._arrival[s] > self.stall_timeout]
        return silent if silent and len(silent) == len(blocking) else []

    def _check_stall(self):
        """Flush only when a stall seen at one timer is still there at the next, with nothing
        arrived on the silent streams in between: messages that were queued while the node was
        busy are taken first and never dropped as late."""
        now = time.monotonic()
        silent = self._stalled(now)
        if not silent:
            self._stall_suspect = None
            return
        if self._stall_suspect is None:
            self._stall_suspect = now
            return
        if any(self._arrival[s] >= self._stall_suspect for s in silent):
            self._stall_suspect = None
            return
        self._stall_suspect = None
        self.get_logger().warning(
            f'no tick for {self.stall_timeout} s while bearing frames wait and '
            f'{", ".join(silent)} delivered nothing: running them with the data that arrived '
            f'(missing data is held/substituted and counted)')
        self._publish(self.assembler.flush())
        self._last_progress = time.monotonic()

    def diagnostics(self) -> tuple[str, str, dict]:
        """(level, message, key/values) of the estimator's status."""
        return self.outputs.status(self.assembler)

    def publish_diagnostics(self):
        stamp = self.get_clock().now().nanoseconds
        if stamp == 0 and self.get_clock().ros_time_is_active:
            return                      # use_sim_time and no /clock yet: no time to stamp it
        self.diagnostics_pub.publish(self.outputs.diagnostics(
            self.assembler, stamp, self.get_name(),
            hardware_id=self.get_fully_qualified_name()))
        self.published[topics.DIAGNOSTICS.name] += 1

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
        counts = {**self.published, **({topics.TF.name: self.tf.published}
                                       if self.tf.enabled else {})}
        self.get_logger().info('published: ' + ', '.join(f'{t}={n}' for t, n in counts.items()))
        self.assembler.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


VISUALIZATION_RETRY_S = 0.05
"""How often an estimate held back by ``visualization_budget`` is retried [s, wall]."""


def _received_ns(info) -> int:
    """The middleware's reception time of a message [ns, system clock] (0 if unknown)."""
    if info is None:
        return 0
    try:
        return int(info['received_timestamp'])
    except (KeyError, TypeError, ValueError):
        return 0


class EndToEndLatency:
    """What /diagnostics says about the node's own delays (wall time), beyond the estimator's
    compute time: reception -> publication of the pose (queueing, conversion, the tick,
    publishing), how long a message waited in the queue before its callback ran, and the
    cost of the last marker/path publication."""

    def __init__(self, window: int = 10000):
        self._publish = collections.deque(maxlen=window)
        self._queue_last = self._queue_max = 0
        self._vis_last = 0.0

    def queue(self, ns: int):
        self._queue_last = ns
        self._queue_max = max(self._queue_max, ns)

    def publish(self, ns: int, n: int):
        self._publish.extend([ns] * n)

    def visualization(self, seconds: float):
        self._vis_last = seconds

    def values(self) -> dict:
        lat = np.array(self._publish, dtype=float) * 1e-6
        out = {'receive_to_publish_last_ms': f'{lat[-1]:.3f}' if lat.size else 'nan',
               'receive_to_publish_p50_ms': f'{np.percentile(lat, 50):.3f}' if lat.size
               else 'nan',
               'receive_to_publish_max_ms': f'{lat.max():.3f}' if lat.size else 'nan',
               'queue_delay_last_ms': f'{self._queue_last * 1e-6:.3f}',
               'queue_delay_max_ms': f'{self._queue_max * 1e-6:.3f}',
               'visualization_last_ms': f'{self._vis_last * 1e3:.3f}'}
        return out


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
