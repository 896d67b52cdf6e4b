"""sim_node -> DDS -> estimator_node, in-process, plus start-up and bad-input behaviour.

Each test runs in a fresh rclpy Context; DDS is confined to loopback and a per-run domain
by test/conftest.py. Tests spin until a condition or a deadline, never sleep to sync.
"""
from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState, PointCloud2
from visualization_msgs.msg import Marker, MarkerArray

from bcmhe_ros import conversions as conv
from bcmhe_ros import qos
from bcmhe_ros.estimator_node import NODE_PARAMETERS, EstimatorNode
from bcmhe_ros.evaluation import settings_for_scenario
from bcmhe_ros.measurements import BearingFrame, WheelSpeeds
from bcmhe_ros.settings import EstimatorSettings
from bcmhe_ros.tick_assembler import TickAssembler
from sim_ros import Simulator, load_scenario
from sim_ros.sim_node import SimNode

REPO = Path(__file__).resolve().parents[1]
DURATION = 3.0                    # s of simulated time: 31 ticks, ~0.2 s of estimator work
POSITION_ERROR_BOUND = 0.08
"""[m] Offline, this scenario and seed end 0.031 m from the truth after 3 s (wheel-odometry
dead reckoning: 0.105 m, inertial dead reckoning: 0.030 m). The node's estimate is checked
to be bit-identical to the offline one anyway; the bound, between the estimator's error and
dead reckoning's, leaves room for estimator tuning while catching a mis-assembled stream."""


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def spin_until(executor, condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        executor.spin_once(timeout_sec=0.05)


def settings_parameters(settings) -> list[Parameter]:
    out = []
    for f in dataclasses.fields(settings):
        v = getattr(settings, f.name)
        out.append(Parameter(f.name, value=[float(x) for x in v] if isinstance(v, tuple) else v))
    return out


def stream_records(ticks):
    seq = []
    for t in ticks:
        seq += [('wheel_speeds', w) for w in t.odometry]
        if t.inertial is not None:
            seq.append(('inertial', t.inertial))
        seq.append(('bearings', t.bearings))
    return seq


class Probe:
    """Test-side subscriptions; messages are kept in arrival order."""

    def __init__(self, node: Node):
        self.node = node
        self.poses, self.truth, self.markers, self.diagnostics = [], [], [], []
        many = QoSProfile(depth=1000, reliability=qos.LATEST_STATE.reliability)
        node.create_subscription(PoseWithCovarianceStamped, 'bcmhe/pose', self.poses.append,
                                 qos.ESTIMATE_POSE)
        node.create_subscription(PoseStamped, 'ground_truth/pose', self.truth.append,
                                 qos.GROUND_TRUTH_POSE)
        node.create_subscription(MarkerArray, 'bcmhe/landmarks', self.markers.append, many)
        node.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append,
                                 qos.DIAGNOSTICS)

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


@pytest.mark.parametrize('args, name', [(['-p', 'horizon:=0'], 'horizon'),
                                        (['-p', 'dt_vis:=0.105'], 'dt_vis'),
                                        (['-p', 'wheel_separation:=1'], 'wheel_separation'),
                                        (['-p', 'ellipse_sigma:=-1.0'], 'ellipse_sigma')])
def test_bad_parameter_stops_the_node(args, name):
    result = subprocess.run(
        [sys.executable, '-m', 'bcmhe_ros.estimator_node', '--ros-args', *args],
        cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=60)
    out = result.stdout + result.stderr
    assert result.returncode != 0, out
    fatal = [line for line in out.splitlines() if 'FATAL' in line]
    assert fatal and name in fatal[0], out


def test_params_file_matches_the_settings_defaults():
    """config/estimator.yaml sets every parameter, with the right type and the default value
    of EstimatorSettings (so the YAML, the node and the Python API cannot drift apart)."""
    import yaml
    with open(REPO / 'config' / 'estimator.yaml', encoding='utf-8') as f:
        params = yaml.safe_load(f)['bcmhe_estimator']['ros__parameters']
    names = {f.name for f in dataclasses.fields(EstimatorSettings)}
    assert names <= set(params), f'missing in the YAML: {sorted(names - set(params))}'
    assert set(params) - names == set(NODE_PARAMETERS) | {'use_sim_time'}
    for f in dataclasses.fields(EstimatorSettings):
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        assert params[f.name] == default and type(params[f.name]) is type(default), f.name
    for name, (default, _) in NODE_PARAMETERS.items():
        assert params[name] == default and type(params[name]) is type(default), name


def test_params_file_is_accepted():
    """The node starts with config/estimator.yaml (ROS parses it with its own types)."""
    ctx_args = ['--ros-args', '--params-file', str(REPO / 'config' / 'estimator.yaml')]
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=ctx_args)
    try:
        node = EstimatorNode(context=ctx)
        assert node.settings == EstimatorSettings()
        assert node.settings == settings_for_scenario(load_scenario('circle'))
        declared = {f.name for f in dataclasses.fields(node.settings)}
        assert declared <= set(node._parameters)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_estimator_survives_bad_input(context):
    cfg = load_scenario('circle', {'duration': 1.0})
    settings = settings_for_scenario(cfg)
    ticks = Simulator(cfg).run()
    n = len(ticks)
    est = EstimatorNode(context=context, parameter_overrides=[
        *settings_parameters(settings), Parameter('diagnostics_period', value=0.2)])
    probe = Probe(Node('probe', context=context))
    feeder = Node('feeder', context=context)
    pubs = {'wheel_speeds': feeder.create_publisher(JointState, 'wheel_speeds', qos.MEASUREMENTS),
            'inertial': feeder.create_publisher(PoseWithCovarianceStamped, 'inertial_delta',
                                                qos.MEASUREMENTS),
            'bearings': feeder.create_publisher(PointCloud2, 'bearings', qos.MEASUREMENTS)}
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
