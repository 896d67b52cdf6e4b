"""ROS 2 node ``bcmhe_sim``: publishes a simulated scenario on the bcmhe_ros topics, then exits.

A thin layer over the ROS-free ``Simulator``: for each visual tick k it publishes, in time
order, the m wheel-speed samples of [t_{k-1}, t_k) (each at its stamp), the inertial
increment u_{k-1} and the bearing frame y_k (both at t_k), the true pose at t_k, and /clock
at every stamp, before the messages of that stamp. The true landmark map is published once
(transient_local). Truth appears only on ``ground_truth/*``.

Start-up: it publishes nothing until ``wait_for_subscribers`` subscribers (default 1: the
estimator) matched on each measurement topic, or ``wait_timeout`` s passed (then it warns and
starts), so an estimator started by hand next to it loses nothing.

Pacing (parameter ``rate``): 1.0 = real time, r = r x real time, 0.0 = as fast as the
subscribers take it (reliable keep_all, so nothing is lost). With ``lockstep`` (rate 0.0 only)
it publishes tick k+1 only once the estimator's ``bcmhe/pose`` of tick k arrived (or
``lockstep_timeout`` s passed): every node's /clock then stays within a tick of the data it
works on, so a recorder on simulated time stamps the estimates and the measurements alike
(the main job runs it so). When the scenario ends, it waits until every message is
acknowledged, logs a summary (messages published per topic) and exits with status 0.

``/tf``: where tf2_msgs imports, the true pose as map -> base_link_truth with every truth pose;
otherwise one INFO line says TF is off.

Run: ``ros2 run bcmhe_ros sim_node --ros-args -p scenario:=circle -p rate:=0.0``.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros import topics
from bcmhe_ros.ros.node_main import run_node
from bcmhe_ros.ros.transforms import TfBroadcaster, planar_transform
from sim_ros.scenario import load_scenario
from sim_ros.simulator import Simulator

NODE_NAME = topics.SIM_NODE
ACK_TIMEOUT_S = 30.0
"""How long the node waits at the end for subscribers to acknowledge the last messages."""
WAIT_LOG_PERIOD_S = 5.0

PARAMETERS = {
    'scenario': ('circle', "Scenario: a name in the package's config/ ('circle', 'straight', "
                           "'snake') or a path to a scenario YAML."),
    'seed': (-1, 'Measurement-noise seed; -1 = the seed of the scenario YAML.'),
    'duration': (0.0, 'Simulated time [s]; 0.0 = the duration of the scenario YAML.'),
    'rate': (1.0, 'Pacing: 1.0 = real time, r = r times real time, 0.0 = as fast as possible.'),
    'wait_for_subscribers': (1, 'Wait until this many subscribers matched on each of '
                                'wheel_speeds, inertial_delta and bearings before publishing '
                                '(1: the estimator; 0: do not wait).'),
    'wait_timeout': (30.0, 'Give up waiting for subscribers after this long [s, wall] and '
                           'publish anyway (0.0 = wait forever).'),
    'lockstep': (False, 'With rate 0.0: publish tick k+1 only after the estimator published '
                        'bcmhe/pose for tick k (every node then runs within a tick of /clock).'),
    'lockstep_timeout': (5.0, 'With lockstep: go on without the pose of a tick after this long '
                              '[s, wall].'),
    'publish_clock': (True, 'Publish /clock (simulation time) with the stamps.'),
    'publish_ground_truth': (True, 'Publish ground_truth/pose and ground_truth/landmarks.'),
    'map_frame': ('map', 'Frame of the inertial increments and the ground truth (REP-105).'),
    'base_frame': ('base_link', 'Frame of the wheel speeds and bearings (REP-103).'),
}


class StartupError(RuntimeError):
    """A bad parameter or scenario; str() names it."""


class SimNode(Node):
    """Publishers and scenario are set up here; :meth:`run` publishes the whole scenario."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        p, errors = {}, []
        for name, (default, doc) in PARAMETERS.items():
            try:
                p[name] = self.declare_parameter(
                    name, default, ParameterDescriptor(description=doc, read_only=True)).value
            except (InvalidParameterTypeException, InvalidParameterValueException) as e:
                errors.append(f'parameter {name!r}: {e}')
        if errors:
            raise StartupError('; '.join(errors))
        for name, ok, why in (('rate', math.isfinite(p['rate']) and p['rate'] >= 0, '>= 0'),
                              ('wait_timeout', p['wait_timeout'] >= 0, '>= 0'),
                              ('lockstep_timeout', p['lockstep_timeout'] > 0, '> 0'),
                              ('duration', math.isfinite(p['duration']) and p['duration'] >= 0,
                               '>= 0'),
                              ('wait_for_subscribers', p['wait_for_subscribers'] >= 0, '>= 0'),
                              ('seed', p['seed'] >= -1, '>= -1')):
            if not ok:
                raise StartupError(f'parameter {name!r} must be {why}, got {p[name]!r}')
        self.params = p
        overrides = {'duration': p['duration']} if p['duration'] > 0 else None
        try:
            self.cfg = load_scenario(p['scenario'], overrides)
            self.sim = Simulator(self.cfg, seed=None if p['seed'] < 0 else p['seed'])
        except (ValueError, FileNotFoundError) as e:
            raise StartupError(f'parameter scenario={p["scenario"]!r}: {e}') from None

        def publisher(t: topics.Topic):
            return self.create_publisher(t.msg_class, t.relative, t.qos)

        self.measurement_pubs = tuple(publisher(t) for t in topics.MEASUREMENTS)
        self.wheel_pub, self.inertial_pub, self.bearings_pub = self.measurement_pubs
        self.clock_pub = publisher(topics.CLOCK) if p['publish_clock'] else None
        self.truth_pub = self.truth_map_pub = None
        if p['publish_ground_truth']:
            self.truth_pub = publisher(topics.GROUND_TRUTH_POSE)
            self.truth_map_pub = publisher(topics.GROUND_TRUTH_LANDMARKS)
        self.published = {t.name: 0 for t in topics.SIM_OUTPUTS}
        self._last_clock_ns = None
        self.tf = TfBroadcaster(self, f'{p["map_frame"]} -> {topics.TRUTH_CHILD_FRAME} '
                                      f'(the true pose)')
        if self.tf.enabled:
            self.published[topics.TF.name] = 0
        self.lockstep = p['lockstep'] and p['rate'] == 0.0
        self._estimated_ns = None             # newest bcmhe/pose stamp seen (lockstep)
        if self.lockstep:
            t = topics.ESTIMATE_POSE
            self.create_subscription(t.msg_class, t.relative, self._on_estimate, t.qos)
        cfg = self.cfg
        self.get_logger().info(
            f'scenario {cfg.name!r}: {cfg.n_ticks + 1} ticks over {cfg.duration} s, '
            f'dt_vis={cfg.dt_vis} s, m={cfg.m}, seed={self.sim.seed}, rate={p["rate"]}')

    # -- pacing -------------------------------------------------------------------------
    def _wait_until(self, executor, deadline: float):
        """Service the node until the monotonic deadline (an interruptible sleep)."""
        while rclpy.ok(context=self.context):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            executor.spin_once(timeout_sec=remaining)

    def _on_estimate(self, msg):
        stamp = conv.time_to_ns(msg.header.stamp)
        self._estimated_ns = stamp if self._estimated_ns is None else max(self._estimated_ns,
                                                                          stamp)

    def _wait_for_estimate(self, executor, stamp_ns: int) -> bool:
        """Lockstep: spin until bcmhe/pose stamped >= stamp_ns arrived (False on timeout)."""
        deadline = time.monotonic() + self.params['lockstep_timeout']
        while rclpy.ok(context=self.context):
            if self._estimated_ns is not None and self._estimated_ns >= stamp_ns:
                return True
            if time.monotonic() > deadline:
                self.get_logger().warning(
                    f'lockstep: no bcmhe/pose for {stamp_ns} ns within '
                    f'{self.params["lockstep_timeout"]} s; going on', once=True)
                return False
            executor.spin_once(timeout_sec=0.01)
        return False

    def wait_for_subscribers(self, executor) -> bool:
        n = self.params['wait_for_subscribers']
        if n <= 0:
            return True
        pubs = self.measurement_pubs
        timeout = self.params['wait_timeout']
        deadline = time.monotonic() + timeout if timeout > 0 else math.inf
        next_log = time.monotonic() + WAIT_LOG_PERIOD_S
        while rclpy.ok(context=self.context):
            if all(pub.get_subscription_count() >= n for pub in pubs):
                return True
            if time.monotonic() > deadline:
                self.get_logger().warning(
                    f'{n} subscriber(s) on every measurement topic did not match within '
                    f'{timeout} s; publishing anyway')
                return True
            if time.monotonic() >= next_log:
                self.get_logger().info(f'waiting for {n} subscriber(s) on '
                                       f'{", ".join(pub.topic_name for pub in pubs)}')
                next_log += WAIT_LOG_PERIOD_S
            executor.spin_once(timeout_sec=0.02)
        return False

    def _wait_acked(self, pubs, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        for pub in pubs:
            while rclpy.ok(context=self.context):
                if pub.wait_for_all_acked(Duration(seconds=0.1)):
                    break
                if time.monotonic() > deadline:
                    return False
        return True

    # -- publishing ---------------------------------------------------------------------
    def _publish_clock(self, stamp_ns: int):
        if self.clock_pub is not None and stamp_ns != self._last_clock_ns:
            msg = Clock()
            msg.clock = conv.stamp_to_time(stamp_ns)
            self.clock_pub.publish(msg)
            self.published[topics.CLOCK.name] += 1
        self._last_clock_ns = stamp_ns

    def run(self, executor) -> dict:
        """Publish the scenario; returns a summary. Stops early if the context shuts down."""
        cfg, p = self.cfg, self.params
        base, mapf = p['base_frame'], p['map_frame']
        if not self.wait_for_subscribers(executor):
            return {'ticks': 0, 'completed': False}
        self._publish_clock(cfg.t0_ns)
        if self.truth_map_pub is not None:
            self.truth_map_pub.publish(conv.landmarks_to_cloud(
                cfg.t0_ns, self.sim.landmark_ids, self.sim.landmarks, mapf))
            self.published[topics.GROUND_TRUTH_LANDMARKS.name] += 1
        rate = p['rate']
        all_pubs = [pub for pub in (*self.measurement_pubs, self.truth_pub, self.clock_pub)
                    if pub is not None]
        wall0 = time.monotonic()
        ticks = 0
        previous_stamp = None
        for tick in self.sim.ticks():
            if not rclpy.ok(context=self.context):
                break
            if self.lockstep and previous_stamp is not None:
                self._wait_for_estimate(executor, previous_stamp)
            for w in tick.odometry:
                if rate > 0:
                    self._wait_until(executor, wall0 + (w.stamp_ns - cfg.t0_ns) * 1e-9 / rate)
                self._publish_clock(w.stamp_ns)
                self.wheel_pub.publish(conv.wheel_speeds_to_msg(w, base))
                self.published[topics.WHEEL_SPEEDS.name] += 1
            stamp = tick.bearings.stamp_ns
            if rate > 0:
                self._wait_until(executor, wall0 + (stamp - cfg.t0_ns) * 1e-9 / rate)
            self._publish_clock(stamp)
            if tick.inertial is not None:
                self.inertial_pub.publish(conv.inertial_to_msg(tick.inertial, mapf))
                self.published[topics.INERTIAL_DELTA.name] += 1
            self.bearings_pub.publish(conv.bearings_to_msg(tick.bearings, base))
            self.published[topics.BEARINGS.name] += 1
            if self.truth_pub is not None:
                self.truth_pub.publish(conv.truth_to_msg(tick.truth, mapf))
                self.published[topics.GROUND_TRUTH_POSE.name] += 1
            if self.tf.enabled:
                x, y, theta = (float(v) for v in tick.truth.pose)
                self.tf.send(planar_transform(stamp, mapf, topics.TRUTH_CHILD_FRAME, x, y, theta))
                self.published[topics.TF.name] += 1
            previous_stamp = stamp
            ticks += 1
        completed = ticks == cfg.n_ticks + 1
        acked = self._wait_acked(all_pubs, ACK_TIMEOUT_S) if rclpy.ok(context=self.context) \
            else False
        wall = time.monotonic() - wall0
        sim_s = ticks * cfg.dt_vis
        summary = {'ticks': ticks, 'completed': completed, 'all_acknowledged': acked,
                   'wall_s': round(wall, 3), 'sim_s': round(sim_s, 3),
                   'real_time_factor': round(sim_s / wall, 2) if wall > 0 else math.inf,
                   **self.published}
        self.get_logger().info('scenario finished: ' + ', '.join(f'{k}={v}'
                                                                 for k, v in summary.items()))
        return summary


def _parser() -> argparse.ArgumentParser:
    lines = [f'  {n} (default {d!r}): {doc}' for n, (d, doc) in PARAMETERS.items()]
    return argparse.ArgumentParser(
        prog='sim_node', formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Simulator node (bcmhe_sim): publishes wheel_speeds, inertial_delta, '
                    'bearings, /clock and ground_truth/* for one scenario, then exits.',
        epilog='ROS arguments follow --ros-args, e.g.\n'
               '  sim_node --ros-args -p scenario:=circle -p rate:=0.0 '
               '-p wait_for_subscribers:=1\n\nparameters:\n' + '\n'.join(lines))


def main(argv=None) -> int:
    return run_node(argv, _parser(), SimNode, StartupError, NODE_NAME,
                    spin=lambda node, executor: node.run(executor))

if __name__ == '__main__':
    sys.exit(main())
