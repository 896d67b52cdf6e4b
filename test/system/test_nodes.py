"""sim_node -> DDS -> estimator_node, in-process, plus start-up and bad-input behaviour.

Each test runs in a fresh rclpy Context; DDS is confined to loopback and a per-run domain
by test/conftest.py. Tests spin until a condition or a deadline, never sleep to sync.
Parameter handling of the node without DDS traffic: test/ros/test_estimator_node.py.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker

from bcmhe_ros.core.measurements import BearingFrame, WheelSpeeds
from bcmhe_ros.core.tick_assembler import TickAssembler
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros import topics
from bcmhe_ros.ros.estimator_node import EstimatorNode
from sim_ros import Simulator, load_scenario
from sim_ros.sim_node import SimNode
from support import settings_parameters, spin_until, stream_records

DURATION = 3.0                    # s of simulated time: 31 ticks, ~0.2 s of estimator work
POSITION_ERROR_BOUND = 0.08
"""[m] Offline, this scenario and seed end 0.031 m from the truth after 3 s (wheel-odometry
dead reckoning: 0.105 m, inertial dead reckoning: 0.030 m). The node's estimate is checked
to be bit-identical to the offline one anyway; the bound, between the estimator's error and
dead reckoning's, leaves room for estimator tuning while catching a mis-assembled stream."""


class Probe:
    """Test-side subscriptions; messages are kept in arrival order."""

    def __init__(self, node: Node):
        self.node = node
        self.poses, self.truth, self.markers, self.diagnostics = [], [], [], []
        many = QoSProfile(depth=1000, reliability=topics.ESTIMATE_LANDMARKS.qos.reliability)
        for t, into, profile in ((topics.ESTIMATE_POSE, self.poses, None),
                                 (topics.GROUND_TRUTH_POSE, self.truth, None),
                                 (topics.ESTIMATE_LANDMARKS, self.markers, many),
                                 (topics.DIAGNOSTICS, self.diagnostics, None)):
            node.create_subscription(t.msg_class, t.relative, into.append, profile or t.qos)

    def last_diagnostics(self) -> dict:
        return conv.diagnostics_values(self.diagnostics[-1], 'bcmhe_estimator') \
            if self.diagnostics else {}


def test_sim_to_estimator_over_dds(context):
    cfg = load_scenario('circle', {'duration': DURATION})
    settings = settings_for_scenario(cfg)
    n = cfg.n_ticks + 1
    est = EstimatorNode(context=context, parameter_overrides=settings_parameters(settings))
    probe = Probe(Node('probe', context=context))
    sim = SimNode(context=context, parameter_overrides=[
        Parameter('duration', value=DURATION), Parameter('rate', value=0.0),
        Parameter('wait_for_subscribers', value=1)])
    executor = SingleThreadedExecutor(context=context)
    sim_executor = SingleThreadedExecutor(context=context)
    executor.add_node(est)
    executor.add_node(probe.node)
    sim_executor.add_node(sim)
    summary = {}
    thread = threading.Thread(target=lambda: summary.update(sim.run(sim_executor)), daemon=True)
    try:
        t0 = time.monotonic()
        spin_until(executor, lambda: est.pose_pub.get_subscription_count() >= 1
                   and est.markers_pub.get_subscription_count() >= 1
                   and sim.truth_pub.get_subscription_count() >= 1, 20.0, 'discovery')
        discovery_s = time.monotonic() - t0
        thread.start()
        spin_until(executor, lambda: len(probe.poses) >= n and len(probe.truth) >= n
                   and not thread.is_alive(), 60.0, f'{n} poses and the end of the sim')
        spin_until(executor, lambda: probe.markers and probe.markers[-1].markers[-1].header.stamp
                   == probe.poses[-1].header.stamp, 10.0, 'the last marker array')
    finally:
        thread.join(timeout=30.0)
        sim_executor.shutdown()
        executor.shutdown()
        for node in (sim, probe.node, est):
            node.destroy_node()
    print(f'discovery {discovery_s:.2f} s; sim summary {summary}')
    assert summary['completed'] and summary['all_acknowledged']
    assert len(probe.poses) == n and len(probe.truth) == n

    # Offline: the same sim ticks through a TickAssembler, no DDS.
    ticks = Simulator(cfg).run()
    with TickAssembler(settings) as a:
        offline = []
        for stream, rec in stream_records(ticks):
            offline += getattr(a, 'add_' + stream)(rec)
    assert len(offline) == n
    for msg, e in zip(probe.poses, offline):
        assert serialize_message(msg) == serialize_message(conv.estimate_to_pose_msg(e, 'map')), \
            f'tick {e.k}: /bcmhe/pose differs from the offline estimate'

    # Accuracy against the truth topic (stamps pair the messages).
    truth = {conv.time_to_ns(m.header.stamp): conv.truth_from_msg(m).pose for m in probe.truth}
    stamp, pose = conv.pose_from_msg(probe.poses[-1])
    err = float(np.linalg.norm(pose[:2] - truth[stamp][:2]))
    offline_err = float(np.linalg.norm(offline[-1].pose[:2] - ticks[-1].truth.pose[:2]))
    print(f'final position error {err:.4f} m (offline {offline_err:.4f} m)')
    assert err == pytest.approx(offline_err, abs=1e-12) and err < POSITION_ERROR_BOUND

    # Markers: a sphere per landmark known, id == landmark id; ids never vanish.
    last = probe.markers[-1].markers
    spheres = {m.id for m in last if m.ns == conv.LANDMARK_NS and m.type == Marker.SPHERE}
    assert spheres == set(offline[-1].landmark_ids.tolist())
    assert spheres >= set(np.concatenate([e.seen_ids for e in offline]).tolist())
    if conv.time_to_ns(probe.markers[0].markers[0].header.stamp) == offline[0].stamp_ns:
        assert probe.markers[0].markers[0].action == Marker.DELETEALL
    keys = [{(m.ns, m.id) for m in arr.markers if m.action == Marker.ADD}
            for arr in probe.markers]
    assert all(a <= b for a, b in zip(keys, keys[1:]))
    assert all(m.action != Marker.DELETEALL for arr in probe.markers[1:] for m in arr.markers)


def test_estimator_survives_bad_input(context):
    cfg = load_scenario('circle', {'duration': 1.0})
    settings = settings_for_scenario(cfg)
    ticks = Simulator(cfg).run()
    n = len(ticks)
    est = EstimatorNode(context=context, parameter_overrides=[
        *settings_parameters(settings), Parameter('diagnostics_period', value=0.2)])
    probe = Probe(Node('probe', context=context))
    feeder = Node('feeder', context=context)
    pubs = {t.stream: feeder.create_publisher(t.msg_class, t.relative, t.qos)
            for t in topics.MEASUREMENTS}
    to_msg = {'wheel_speeds': conv.wheel_speeds_to_msg, 'inertial': conv.inertial_to_msg,
              'bearings': conv.bearings_to_msg}
    executor = SingleThreadedExecutor(context=context)
    for node in (est, probe.node, feeder):
        executor.add_node(node)
    try:
        spin_until(executor, lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                   and est.pose_pub.get_subscription_count() >= 1
                   and est.diagnostics_pub.get_subscription_count() >= 1, 20.0, 'discovery')
        bad_cloud = conv.bearings_to_msg(ticks[1].bearings)
        bad_cloud.point_step = 24
        no_names = JointState(velocity=[1.0, 2.0])
        tilted = conv.inertial_to_msg(ticks[1].inertial)
        tilted.pose.pose.orientation.x = 0.5
        for stream, msg in (('bearings', bad_cloud), ('wheel_speeds', no_names),
                            ('inertial', tilted)):
            pubs[stream].publish(msg)
        for t in ticks:
            for w in t.odometry:
                if t.k == 3 and w is t.odometry[4]:
                    w = WheelSpeeds(w.stamp_ns, np.array([np.nan, 1.0]))
                pubs['wheel_speeds'].publish(to_msg['wheel_speeds'](w))
            if t.k == 5:
                pubs['wheel_speeds'].publish(to_msg['wheel_speeds'](ticks[2].odometry[0]))
            if t.inertial is not None:
                u = t.inertial
                if t.k == 6:
                    u = dataclasses.replace(u, delta=np.array([np.inf, 0.0, 0.0]))
                pubs['inertial'].publish(to_msg['inertial'](u))
            y = t.bearings
            if t.k == 4:
                Y = y.bearings.copy()
                Y[0] = np.nan
                y = BearingFrame(y.stamp_ns, y.ids, Y)
            pubs['bearings'].publish(to_msg['bearings'](y))
        spin_until(executor, lambda: len(probe.poses) >= n
                   and probe.last_diagnostics().get('ticks') == str(n), 20.0,
                   f'{n} poses and diagnostics of {n} ticks')
        assert est.context.ok()
    finally:
        executor.shutdown()
        for node in (feeder, probe.node, est):
            node.destroy_node()
    for msg in probe.poses:
        p = msg.pose.pose
        values = [p.position.x, p.position.y, p.orientation.z, p.orientation.w,
                  *msg.pose.covariance]
        assert all(math.isfinite(v) for v in values)
    d = probe.last_diagnostics()
    expected = {'bearings_malformed': 1, 'wheel_speeds_malformed': 1, 'inertial_malformed': 1,
                'wheel_speeds_nonfinite': 1, 'odometry_gaps': 1, 'points_nonfinite': 1,
                'points_dropped': 1, 'wheel_speeds_backwards': 1, 'stamp_backwards': 1,
                'inertial_nonfinite': 1, 'inertial_missing': 1, 'estimates_nonfinite': 0}
    assert {k: int(d[k]) for k in expected} == expected
    status = probe.diagnostics[-1].status[0]
    assert status.level == conv.LEVELS['WARN'] and status.name.startswith('bcmhe_estimator: ')
    for key in ('tick_latency_last_ms', 'tick_latency_p50_ms', 'tick_latency_max_ms',
                'landmarks_seen', 'landmarks_known', 'wheel_speeds_received'):
        assert key in d


def test_sim_waits_for_a_late_estimator_and_the_map_is_latched(context):
    """sim_node with its default parameters waits for the estimator started after it (nothing
    is lost at start-up), and a transient-local subscriber created after the run gets the last
    map and path (latched, like nav2's /map)."""
    from rclpy.qos import DurabilityPolicy

    cfg = load_scenario('circle', {'duration': 1.0})
    n = cfg.n_ticks + 1
    sim = SimNode(context=context, parameter_overrides=[
        Parameter('duration', value=1.0), Parameter('rate', value=0.0)])  # default wait: 1
    assert sim.params['wait_for_subscribers'] == 1
    sim_executor = SingleThreadedExecutor(context=context)
    sim_executor.add_node(sim)
    summary = {}
    thread = threading.Thread(target=lambda: summary.update(sim.run(sim_executor)), daemon=True)
    thread.start()
    time.sleep(0.5)          # the user starts the estimator a moment after the simulator
    assert sim.published['/wheel_speeds'] == 0, 'published before anyone subscribed'
    est = EstimatorNode(context=context, parameter_overrides=settings_parameters(
        settings_for_scenario(cfg)))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(est)
    late = Node('late_viewer', context=context)
    got = {'markers': [], 'path': []}
    try:
        spin_until(executor, lambda: not thread.is_alive()
                   and est.assembler.counters['ticks'] == n, 60.0, f'{n} ticks')
        # a busy node holds its newest map back (visualization_budget) and draws it a moment
        # later: the viewer joins after that, so the latched copy is the only one it gets
        spin_until(executor, lambda: est._visual_pending is None, 10.0, 'the last map drawn')
        executor.add_node(late)
        for t, key in ((topics.ESTIMATE_LANDMARKS, 'markers'), (topics.ESTIMATE_PATH, 'path')):
            assert t.qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
            late.create_subscription(t.msg_class, t.relative, got[key].append, t.qos)
        spin_until(executor, lambda: got['markers'] and got['path'], 10.0, 'the latched map')
        counters = dict(est.assembler.counters)
        last_pose_stamp = est.outputs.path[-1].header.stamp
    finally:
        thread.join(timeout=30.0)
        sim_executor.shutdown()
        executor.shutdown()
        for node in (sim, late, est):
            node.destroy_node()
    assert summary['completed'] and summary['/wheel_speeds'] == 100
    assert counters['wheel_speeds_received'] == 100 and counters['bearings_received'] == n
    assert counters['inertial_received'] == n - 1
    assert dict((k, v) for k, v in counters.items() if k.endswith('before_start')) == \
        {k: 0 for k in counters if k.endswith('before_start')}
    assert len(got['markers']) == len(got['path']) == 1          # the last one only
    assert got['markers'][0].markers[-1].header.stamp == last_pose_stamp
    assert len(got['path'][0].poses) == n and got['path'][0].header.stamp == last_pose_stamp
