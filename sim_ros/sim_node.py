"""ROS 2 node ``bcmhe_sim``: publishes a simulated scenario on the bcmhe_ros topics, then exits.

A thin layer over the ROS-free ``Simulator``: for each visual tick k it publishes, in time
order, the m wheel-speed samples of [t_{k-1}, t_k) (each at its stamp), the inertial
increment u_{k-1} and the bearing frame y_k (both at t_k), the true pose at t_k, and /clock
at every stamp, before the messages of that stamp. The true landmark map is published once
(transient_local). Truth appears only on ``ground_truth/*``.

Pacing (parameter ``rate``): 1.0 = real time, r = r x real time, 0.0 = as fast as the
subscribers take it (reliable keep_all: the node waits for every tick to be acknowledged, so
nothing is lost and nothing piles up). When the scenario ends, it waits until every message
is acknowledged, logs a summary and exits with status 0.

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
    'wait_for_subscribers': (0, 'Wait until this many subscribers matched on bearings (with '
                                'rate 0.0: on wheel_speeds, inertial_delta and bearings) '
                                'before publishing.'),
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
        self.published = {'wheel_speeds': 0, 'inertial_delta': 0, 'bearings': 0,
                          'ground_truth_pose': 0, 'clock': 0}
        self._last_clock_ns = None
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

    def wait_for_subscribers(self, executor) -> bool:
        n = self.params['wait_for_subscribers']
        if n <= 0:
            return True
        pubs = self.measurement_pubs if self.params['rate'] == 0.0 else (self.bearings_pub,)
        next_log = time.monotonic() + WAIT_LOG_PERIOD_S
        while rclpy.ok(context=self.context):
            if all(pub.get_subscription_count() >= n for pub in pubs):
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
            self.published['clock'] += 1
        self._last_clock_ns = stamp_ns

    def run(self, executor) -> dict:
        """Publish the scenario; returns a summary. Stops early if the context shuts down."""
        cfg, p = self.cfg, self.params
        base, mapf = p['base_frame'], p['map_frame']
        if self.truth_map_pub is not None:
            self.truth_map_pub.publish(conv.landmarks_to_cloud(
                cfg.t0_ns, self.sim.landmark_ids, self.sim.landmarks, mapf))
        if not self.wait_for_subscribers(executor):
            return {'ticks': 0, 'completed': False}
        rate = p['rate']
        all_pubs = [pub for pub in (*self.measurement_pubs, self.truth_pub, self.clock_pub)
                    if pub is not None]
        wall0 = time.monotonic()
        ticks = 0
        for tick in self.sim.ticks():
            if not rclpy.ok(context=self.context):
                break
            for w in tick.odometry:
                if rate > 0:
                    self._wait_until(executor, wall0 + (w.stamp_ns - cfg.t0_ns) * 1e-9 / rate)
                self._publish_clock(w.stamp_ns)
                self.wheel_pub.publish(conv.wheel_speeds_to_msg(w, base))
                self.published['wheel_speeds'] += 1
            stamp = tick.bearings.stamp_ns
            if rate > 0:
                self._wait_until(executor, wall0 + (stamp - cfg.t0_ns) * 1e-9 / rate)
            self._publish_clock(stamp)
            if tick.inertial is not None:
                self.inertial_pub.publish(conv.inertial_to_msg(tick.inertial, mapf))
                self.published['inertial_delta'] += 1
            self.bearings_pub.publish(conv.bearings_to_msg(tick.bearings, base))
            self.published['bearings'] += 1
            if self.truth_pub is not None:
                self.truth_pub.publish(conv.truth_to_msg(tick.truth, mapf))
                self.published['ground_truth_pose'] += 1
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
