"""The main job: simulate a scenario, estimate it live over DDS, record everything, score it.

    python -m bcmhe_ros.main_job [--scenario circle] [--profile paper] [--rate 0] [--out runs/]
                                 [--duration S] [--seed N] [--timeout S]

Three OS processes, as a deployment would run them:

1. ``estimator_node`` with ``config/estimator.yaml`` plus, as ``-p`` overrides, the settings
   that differ from it for this scenario and profile (``evaluation.settings_for_scenario``:
   robot, clocks, noise model, landmark initialisation, profile changes);
2. ``record -o <out>/<scenario>.mcap --stop-after-idle 5`` (all default topics);
3. ``sim_node`` with ``wait_for_subscribers:=3``: it starts publishing when the estimator,
   the recorder and this job's start gate (see ``Monitor``) matched its measurement topics.
   The gate opens once this job has seen (ROS graph) the estimator subscribed to its inputs
   and the recorder subscribed to every sim topic (ground truth included) and to the
   estimator's outputs. At rate 0 the sim then publishes as fast as the estimator and the
   recorder take it, without loss (reliable keep_all).

When the sim has exited (it waits until every message was acknowledged), the job waits until
the estimator's ``/diagnostics`` report every tick done and the recording on disk holds every
published ``/bcmhe/pose`` (the recorder flushes at least every second), then stops the
estimator and the recorder with SIGINT, in that order, and waits for their clean exit; a child
that does not exit in time is killed (its PID only) and reported. This job's own node only
watches the graph and ``/diagnostics``; it publishes nothing.

Finally it scores the bag (``bag_evaluation``) and prints the summary, the bag's path and how
to replay it. Exit status 0 only if every child exited with 0 and the bag holds estimates.
DDS stays on loopback in a domain of its own (``ROS_AUTOMATIC_DISCOVERY_RANGE``,
``ROS_DOMAIN_ID``: set if not already set; the children inherit them).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState, PointCloud2

from sim_ros.scenario import load_scenario

from . import conversions as conv
from . import qos
from .bag_evaluation import evaluate_bag, format_summary
from .evaluation import settings_for_scenario
from .mcap_io import read_raw_messages
from .run_bag import build_settings
from .settings import PROFILES, profile

PACKAGE = 'bcmhe_ros'
ESTIMATOR_NODE, RECORDER_NODE = 'bcmhe_estimator', 'bcmhe_recorder'
ESTIMATOR_OUTPUTS = ('/bcmhe/pose', '/bcmhe/path', '/bcmhe/landmarks', '/diagnostics')
MEASUREMENT_TOPICS = ('/wheel_speeds', '/inertial_delta', '/bearings')
SIM_TOPICS = (*MEASUREMENT_TOPICS, '/clock', '/ground_truth/pose', '/ground_truth/landmarks')
GATE_SETTLE_S = 0.5
"""Between seeing the recorder subscribed (graph) to every sim topic and opening the gate: a
margin for the sim's side of those matches (the sim waits for matches on its measurement
topics only, so without the gate the first ground-truth poses could go unrecorded)."""
REPLAY_TOPICS = ('/wheel_speeds', '/inertial_delta', '/bearings', '/clock',
                 '/ground_truth/pose', '/ground_truth/landmarks')
RECORDER_IDLE_S = 30.0
"""Recorder safety net (it stops by itself if this job dies); must exceed the 3 s Fast DDS
heartbeat (see replay/record)."""
STARTUP_TIMEOUT_S = 60.0
DRAIN_STALL_S = 10.0
"""After the sim ended: give up waiting for the estimator after this long without a new tick
(its own stall_timeout, 2 s, flushes ticks whose data was lost, so this is a last resort)."""
RECORDING_TIMEOUT_S = 10.0
EXIT_TIMEOUT_S = 20.0


# --- parameters on the command line ---------------------------------------------------------
def ros_literal(value) -> str:
    """A ``-p name:=value`` value that ROS parses back to exactly ``value``, with its type:
    floats always carry a '.' (``1.0e-05``, not ``1e-05``: YAML 1.1 readers would see a
    string), float lists are ``[a,b]``."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        text = repr(value)
        if 'e' in text and '.' not in text.split('e')[0]:
            mantissa, exponent = text.split('e')
            text = f'{mantissa}.0e{exponent}'
        elif text.isdigit() or (text[0] == '-' and text[1:].isdigit()):
            text += '.0'
        return text
    if isinstance(value, (tuple, list)):
        return '[' + ','.join(ros_literal(float(v)) for v in value) + ']'
    return str(value)


def changed_settings(settings, base) -> dict:
    """The EstimatorSettings fields of ``settings`` whose value differs from ``base``."""
    return {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)
            if getattr(settings, f.name) != getattr(base, f.name)}


def overrides_args(changes: dict) -> list[str]:
    args = []
    for name, value in changes.items():
        args += ['-p', f'{name}:={ros_literal(value)}']
    return args


def config_file(name: str) -> Path:
    """``config/<name>``: the installed share directory first, then this repository."""
    try:
        from ament_index_python.packages import get_package_share_directory
        candidate = Path(get_package_share_directory(PACKAGE)) / 'config' / name
        if candidate.is_file():
            return candidate
    except (ImportError, LookupError, ValueError, OSError):
        pass
    return Path(__file__).resolve().parent.parent / 'config' / name


# --- children -------------------------------------------------------------------------------
class Child:
    """One child process; stdout and stderr go to temporary files (no pipe can fill up)."""

    def __init__(self, name: str, argv: list[str], env: dict):
        self.name, self.argv = name, argv
        self._out = tempfile.TemporaryFile(mode='w+', encoding='utf-8', errors='replace')
        self._err = tempfile.TemporaryFile(mode='w+', encoding='utf-8', errors='replace')
        self.proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._out, stderr=self._err)
        self.killed = False

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = EXIT_TIMEOUT_S) -> Optional[int]:
        """SIGINT, wait for the exit; SIGKILL (this PID only) after ``timeout_s``."""
        if self.alive:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.killed = True
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def _read(self, f) -> str:
        f.flush()
        f.seek(0)
        return f.read()

    def stdout(self) -> str:
        return self._read(self._out)

    def stderr(self) -> str:
        return self._read(self._err)

    @property
    def failed(self) -> bool:
        return self.killed or self.proc.returncode != 0 or 'Traceback' in self.stderr()

    def report(self) -> str:
        state = 'killed after not exiting on SIGINT' if self.killed else \
            f'exit status {self.proc.returncode}'
        return (f'--- {self.name} ({state}): {shlex.join(self.argv)}\n'
                f'--- {self.name} stderr:\n{self.stderr().rstrip()}')


class Monitor:
    """This job's node: the ROS graph, the estimator's /diagnostics and the start gate (it
    publishes nothing).

    The gate: the sim is started with ``wait_for_subscribers:=3`` and this node is the third
    subscriber of its measurement topics, subscribed only once the recorder has subscribed to
    every sim topic. Best effort and depth 1, so it never slows the sim down; dropped again
    when the first message arrives."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node('bcmhe_main_job', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.status: dict = {}
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      qos.DIAGNOSTICS)
        self._gate: list = []
        self.gate_passed = False

    def open_gate(self):
        best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        types = {'/wheel_speeds': JointState, '/inertial_delta': PoseWithCovarianceStamped,
                 '/bearings': PointCloud2}
        self._gate = [self.node.create_subscription(types[t], t, self._on_gate, best_effort,
                                                    raw=True) for t in MEASUREMENT_TOPICS]

    def _on_gate(self, _data):
        self.gate_passed = True

    def close_gate(self):
        for sub in self._gate:
            self.node.destroy_subscription(sub)
        self._gate = []

    def _on_diagnostics(self, msg: DiagnosticArray):
        values = conv.diagnostics_values(msg, ESTIMATOR_NODE)
        if values:
            self.status = values

    def spin(self, timeout_s: float = 0.1):
        self.executor.spin_once(timeout_sec=timeout_s)

    def subscribed(self, topic: str, node_name: str) -> bool:
        return any(i.node_name == node_name
                   for i in self.node.get_subscriptions_info_by_topic(topic))

    def ticks(self) -> int:
        try:
            return int(self.status.get('ticks', 0))
        except ValueError:
            return 0

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _count(path: Path, topic: str) -> int:
    try:
        return sum(1 for _ in read_raw_messages(path, [topic]))
    except (OSError, ValueError):
        return 0


# --- the job --------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='main_job', description='Simulate a scenario, run the estimator on it live over '
        'DDS (sim_node, estimator_node and record as separate processes), record everything '
        'to an MCAP bag and score the estimates against the ground truth.')
    parser.add_argument('--scenario', default='circle',
                        help="'circle', 'straight', 'snake' or a scenario YAML "
                             "(default: %(default)s)")
    parser.add_argument('--profile', default='paper', choices=sorted(PROFILES),
                        help='estimator settings profile (default: %(default)s)')
    parser.add_argument('--rate', type=float, default=0.0,
                        help='sim pacing: 1.0 real time, 0 as fast as possible without loss '
                             '(default: %(default)s)')
    parser.add_argument('--out', default='runs', metavar='DIR',
                        help='the bag goes to DIR/<scenario>.mcap (default: %(default)s)')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='simulated time [s] (default: the scenario\'s)')
    parser.add_argument('--seed', type=int, default=None,
                        help='measurement-noise seed (default: the scenario\'s)')
    parser.add_argument('--params-file', default=None, metavar='YAML',
                        help='estimator params file (default: config/estimator.yaml)')
    parser.add_argument('--timeout', type=float, default=1800.0, metavar='S',
                        help='give up (stop everything, exit 1) after S s wall time '
                             '(default: %(default)s)')
    return parser


def _set_dds_isolation_defaults():
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))


def _on_sigterm(_signum, _frame):
    raise KeyboardInterrupt


class JobFailed(RuntimeError):
    pass


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.rate < 0 or (args.duration is not None and args.duration <= 0):
        print('main_job: --rate must be >= 0 and --duration > 0', file=sys.stderr)
        return 2
    try:
        cfg = load_scenario(args.scenario,
                            {'duration': args.duration} if args.duration else None)
        settings = settings_for_scenario(cfg, args.profile)
        params_file = Path(args.params_file) if args.params_file else \
            config_file('estimator.yaml')
        yaml_settings = build_settings(str(params_file))[0]
    except (ValueError, FileNotFoundError) as e:
        print(f'main_job: {e}', file=sys.stderr)
        return 2
    _set_dds_isolation_defaults()
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (root, env.get('PYTHONPATH')) if p)
    bag = Path(args.out) / f'{cfg.name}.mcap'
    bag.parent.mkdir(parents=True, exist_ok=True)
    n_ticks = cfg.n_ticks + 1
    py = sys.executable

    estimator_argv = [py, '-m', 'bcmhe_ros.estimator_node', '--ros-args',
                      '--params-file', str(params_file),
                      *overrides_args(changed_settings(settings, yaml_settings))]
    recorder_argv = [py, '-m', 'bcmhe_ros.record', '-o', str(bag),
                     '--stop-after-idle', str(RECORDER_IDLE_S), '--scenario', cfg.name]
    sim_argv = [py, '-m', 'sim_ros.sim_node', '--ros-args',
                '-p', f'scenario:={args.scenario}', '-p', f'rate:={ros_literal(args.rate)}',
                '-p', 'wait_for_subscribers:=3']
    if args.duration:
        sim_argv += ['-p', f'duration:={ros_literal(float(args.duration))}']
    if args.seed is not None:
        sim_argv += ['-p', f'seed:={args.seed}']

    print(f'main_job: scenario {cfg.name!r} ({n_ticks} ticks, {cfg.duration} s simulated), '
          f'profile {args.profile!r}, rate {args.rate}, ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]}',
          flush=True)
    previous_sigterm = signal.signal(signal.SIGTERM, _on_sigterm)
    wall0 = time.monotonic()
    deadline = wall0 + args.timeout
    children: dict[str, Child] = {}
    monitor: Optional[Monitor] = None
    problems: list[str] = []
    interrupted = False
    started_s = sim_s = drained_s = math.nan

    def wait_for(condition, timeout_s: float, what: str, watch=('estimator', 'recorder')):
        end = min(time.monotonic() + timeout_s, deadline)
        while not condition():
            for name in watch:
                if name in children and not children[name].alive:
                    raise JobFailed(f'{name} exited with status '
                                    f'{children[name].proc.returncode} while waiting for {what}')
            if time.monotonic() > end:
                raise JobFailed(f'timed out waiting for {what}')
            monitor.spin(0.1)

    try:
        monitor = Monitor()
        # All three start at once (discovery then runs in parallel); the gate holds the sim.
        children['estimator'] = Child('estimator', estimator_argv, env)
        children['recorder'] = Child('recorder', recorder_argv, env)
        children['sim'] = Child('sim', sim_argv, env)
        wait_for(lambda: all(monitor.subscribed(t, ESTIMATOR_NODE) for t in MEASUREMENT_TOPICS)
                 and all(monitor.subscribed(t, RECORDER_NODE)
                         for t in (*ESTIMATOR_OUTPUTS, *SIM_TOPICS)),
                 STARTUP_TIMEOUT_S, 'the estimator and the recorder to subscribe',
                 watch=('estimator', 'recorder', 'sim'))
        settle = time.monotonic() + GATE_SETTLE_S
        wait_for(lambda: time.monotonic() > settle, GATE_SETTLE_S + 1.0, 'the settle time')
        monitor.open_gate()
        started_s = time.monotonic() - wall0
        wait_for(lambda: monitor.gate_passed or not children['sim'].alive, STARTUP_TIMEOUT_S,
                 'the sim to start publishing')
        monitor.close_gate()
        wait_for(lambda: not children['sim'].alive, deadline - time.monotonic(),
                 'the sim to finish')
        sim_s = time.monotonic() - wall0
        if children['sim'].proc.returncode != 0:
            problems.append(f'sim exited with status {children["sim"].proc.returncode}')

        # Drain: every tick done (diagnostics), or no new tick for DRAIN_STALL_S.
        last_ticks, last_change = monitor.ticks(), time.monotonic()
        while monitor.ticks() < n_ticks or monitor.status.get('pending_bearings') != '0':
            if not children['estimator'].alive:
                raise JobFailed('the estimator exited before it had processed every tick')
            if monitor.ticks() != last_ticks:
                last_ticks, last_change = monitor.ticks(), time.monotonic()
            if time.monotonic() - last_change > DRAIN_STALL_S or time.monotonic() > deadline:
                problems.append(f'the estimator reported {monitor.ticks()} of {n_ticks} ticks')
                break
            monitor.spin(0.2)
        published = int(monitor.status.get('estimates_published', 0) or 0)
        # The recorder has written what the estimator published (proof on disk, not a margin).
        end = time.monotonic() + RECORDING_TIMEOUT_S
        while _count(bag, '/bcmhe/pose') < published:
            if time.monotonic() > end or not children['recorder'].alive:
                problems.append(f'the recording holds {_count(bag, "/bcmhe/pose")} of the '
                                f'{published} published estimates')
                break
            monitor.spin(0.5)
        drained_s = time.monotonic() - wall0
    except JobFailed as e:
        problems.append(str(e))
    except KeyboardInterrupt:
        interrupted = True
        problems.append('interrupted')
    finally:
        for name in ('sim', 'estimator', 'recorder'):
            if name in children:
                children[name].stop()
        if monitor is not None:
            monitor.close()
        signal.signal(signal.SIGTERM, previous_sigterm)
    wall = time.monotonic() - wall0

    failed = [c for c in children.values() if c.failed]
    for c in failed:
        print(c.report(), file=sys.stderr)
    for line in children['sim'].stderr().splitlines() if 'sim' in children else []:
        if 'scenario finished' in line:
            print('sim: ' + line.split('scenario finished: ', 1)[-1])
    recorder_lines = children['recorder'].stdout().strip().splitlines() \
        if 'recorder' in children else []
    if recorder_lines:
        print('recorder: ' + recorder_lines[-1])

    result = evaluate_bag(bag) if bag.is_file() else None
    if result is not None:
        print(format_summary(result))
    if result is None or result['ticks'] == 0:
        problems.append(f'{bag} holds no estimates')
    print(f'wall time: {wall:.1f} s (after the start: all subscribed {started_s:.1f} s, sim '
          f'done {sim_s:.1f} s, estimator drained and recorded {drained_s:.1f} s)')
    print(f'bag: {bag}')
    hint = overrides_args(changed_settings(settings, profile(args.profile)))
    offline = shlex.join(['python', '-m', 'bcmhe_ros.run_bag', str(bag)]
                         + (['--profile', args.profile] if args.profile != 'paper' else [])
                         + hint)
    live = shlex.join(['ros2', 'run', PACKAGE, 'estimator_node', '--ros-args',
                       '--params-file', 'config/estimator.yaml',
                       *overrides_args(changed_settings(settings, yaml_settings))])
    print(f'replay offline: {offline}')
    print(f'replay live:    ros2 run {PACKAGE} replay {bag} --fast --topics '
          f'{" ".join(REPLAY_TOPICS)}  (with: {live})')
    for p in problems:
        print(f'main_job: {p}', file=sys.stderr)
    if interrupted:
        return 130
    return 1 if problems or failed else 0


if __name__ == '__main__':
    sys.exit(main())
