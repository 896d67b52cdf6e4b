"""The main job: simulate a scenario, estimate it live over DDS, record everything, score it.

    python -m bcmhe_ros.eval.main_job [--scenario circle] [--profile anchored] [--rate 0]
                                      [--out runs/] [--duration S] [--seed N] [--timeout S]

Three steps, ``plan`` -> ``run`` -> ``report``:

* ``plan``: the settings of the scenario and profile (``eval.evaluation.settings_for_scenario``:
  robot, clocks, noise model, landmark initialisation, profile changes) and the three command
  lines, as a deployment would run them:

  1. ``estimator_node`` with ``config/estimator.yaml`` plus, as ``-p`` overrides, the settings
     that differ from it (``ros.parameters``);
  2. ``record -o <out>/<scenario>.mcap`` (every topic of ``ros.topics``);
  3. ``sim_node`` with ``wait_for_subscribers:=3``: it starts publishing when the estimator,
     the recorder and this job's start gate matched its measurement topics; at rate 0 with
     ``lockstep:=true``: tick k+1 only after the estimate of tick k.

  All three run with ``use_sim_time:=true``: the recorder's log times are then the simulated
  time at reception (``bag.record``), and with the lockstep every topic's log-time span is its
  sim-time span, so ``ros2 bag play`` plays the bag in simulated real time.

* ``run``: starts the three processes and watches them through a ``Monitor`` (this job's own
  node: the ROS graph and the estimator's ``/diagnostics``; it publishes nothing).
  ``Monitor.open_gate_when_ready`` opens the start gate once the graph shows the estimator
  subscribed to its inputs and the recorder to every sim topic (ground truth included) and to
  the estimator's outputs. At rate 0 the sim then publishes as fast as the estimator and the
  recorder take it, without loss (reliable keep_all). When the sim has exited (it waits until
  every message was acknowledged), ``Monitor.drain`` waits until the estimator's
  ``/diagnostics`` report every tick done and the recording on disk holds every published
  ``/bcmhe/pose`` (the recorder flushes at least every second). Then the estimator is stopped
  with SIGINT; the job reads what the sim and the estimator say they published per topic
  (their last log lines) and waits until the recording on disk holds exactly that many
  messages of every topic before it stops the recorder with SIGINT. A child that does not exit
  in time is killed (its PID only) and reported.

* ``report``: scores the bag (``bag.evaluate``), writes its trajectories in the TUM format
  (``<bag without .mcap>_tum/estimate.tum``, ``ground_truth.tum``: ``bag.tum``), prints the
  published and recorded counts per topic, the summary, the bag's path and how to replay it.
  Exit status 0 only if every child exited with 0, every published message was recorded and
  the bag holds estimates.

DDS stays on loopback in a domain of its own (``ROS_AUTOMATIC_DISCOVERY_RANGE``,
``ROS_DOMAIN_ID``: set if not already set; the children inherit them).
"""
from __future__ import annotations

import argparse
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from sim_ros.scenario import config_file, load_scenario

from ..bag.evaluate import evaluate_bag, format_summary
from ..bag.mcap_io import BagError, PathLock, check_output_path, live_path, read_raw_messages
from ..bag.tum import write_tum
from ..core.settings import DEFAULT_PROFILE, PROFILES, EstimatorSettings, profile
from ..ros import conversions as conv
from ..ros import topics
from ..ros.node_main import isolate_dds_defaults
from ..ros.parameters import build_settings, changed_settings, overrides_args, ros_literal
from .evaluation import settings_for_scenario

PACKAGE = 'bcmhe_ros'
GATE_SETTLE_S = 0.5
"""Between seeing the recorder subscribed (graph) to every sim topic and opening the gate: a
margin for the sim's side of those matches (the sim waits for matches on its measurement
topics only, so without the gate the first ground-truth poses could go unrecorded)."""
RECORDER_IDLE_S = 30.0
"""Recorder safety net (it stops by itself if this job dies); must exceed the 3 s Fast DDS
heartbeat (see replay/record)."""
STARTUP_TIMEOUT_S = 60.0
DRAIN_STALL_S = 10.0
"""After the sim ended: give up waiting for the estimator after this long without a new tick
(its own stall_timeout, 2 s, flushes ticks whose data was lost, so this is a last resort)."""
RECORDING_TIMEOUT_S = 10.0
EXIT_TIMEOUT_S = 20.0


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


class JobFailed(RuntimeError):
    pass


def _count(path: Path, topic: str) -> int:
    try:
        return sum(1 for _ in read_raw_messages(live_path(path), [topic]))
    except (OSError, ValueError):
        return 0


def count_topics(path: Path) -> dict:
    """{topic: messages} of a bag (also of one still being written: up to its last chunk)."""
    counts: dict = {}
    try:
        for topic, *_ in read_raw_messages(live_path(path)):
            counts[topic] = counts.get(topic, 0) + 1
    except (OSError, ValueError):
        pass
    return counts


_COUNT = re.compile(r'(/[\w/]+)=(\d+)')


def published_counts(log: str, marker: str) -> dict:
    """{topic: n} from the last log line containing ``marker`` ('/topic=n' pairs)."""
    lines = [line for line in log.splitlines() if marker in line]
    return {t: int(n) for t, n in _COUNT.findall(lines[-1])} if lines else {}


class Monitor:
    """This job's node: the ROS graph, the estimator's /diagnostics, the start gate and the
    drain (it publishes nothing).

    The gate: the sim is started with ``wait_for_subscribers:=3`` and this node is the third
    subscriber of its measurement topics, subscribed only once the recorder has subscribed to
    every sim topic. Best effort and depth 1, so it never slows the sim down; dropped again
    when the first message arrives."""

    def __init__(self, children: dict, deadline: float):
        self.children, self.deadline = children, deadline
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node('bcmhe_main_job', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.status: dict = {}
        d = topics.DIAGNOSTICS
        self.node.create_subscription(d.msg_class, d.name, self._on_diagnostics, d.qos)
        self._gate: list = []
        self.gate_passed = False

    # -- waiting ----------------------------------------------------------------------------
    def spin(self, timeout_s: float = 0.1):
        self.executor.spin_once(timeout_sec=timeout_s)

    def wait_for(self, condition, timeout_s: float, what: str,
                 watch=('estimator', 'recorder')):
        """Spin until ``condition()``; JobFailed if a watched child dies or on timeout."""
        end = min(time.monotonic() + timeout_s, self.deadline)
        while not condition():
            for name in watch:
                child = self.children.get(name)
                if child is not None and not child.alive:
                    raise JobFailed(f'{name} exited with status {child.proc.returncode} while '
                                    f'waiting for {what}')
            if time.monotonic() > end:
                raise JobFailed(f'timed out waiting for {what}')
            self.spin(0.1)

    def subscribed(self, topic: str, node_name: str) -> bool:
        return any(i.node_name == node_name
                   for i in self.node.get_subscriptions_info_by_topic(topic))

    def ticks(self) -> int:
        try:
            return int(self.status.get('ticks', 0))
        except ValueError:
            return 0

    def _on_diagnostics(self, msg):
        values = conv.diagnostics_values(msg, topics.ESTIMATOR_NODE)
        if values:
            self.status = values

    # -- the start gate ---------------------------------------------------------------------
    def open_gate_when_ready(self):
        """Wait for every subscription the run needs, then let the sim start."""
        estimator_in = topics.names(topics.MEASUREMENTS)
        recorded = topics.names((*topics.ESTIMATOR_OUTPUTS, *topics.SIM_OUTPUTS))
        self.wait_for(lambda: all(self.subscribed(t, topics.ESTIMATOR_NODE) for t in estimator_in)
                      and all(self.subscribed(t, topics.RECORDER_NODE) for t in recorded),
                      STARTUP_TIMEOUT_S, 'the estimator and the recorder to subscribe',
                      watch=('estimator', 'recorder', 'sim'))
        settle = time.monotonic() + GATE_SETTLE_S
        self.wait_for(lambda: time.monotonic() > settle, GATE_SETTLE_S + 1.0, 'the settle time')
        best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        self._gate = [self.node.create_subscription(t.msg_class, t.name, self._on_gate,
                                                    best_effort, raw=True)
                      for t in topics.MEASUREMENTS]
        sim = self.children['sim']
        self.wait_for(lambda: self.gate_passed or not sim.alive, STARTUP_TIMEOUT_S,
                      'the sim to start publishing')
        for sub in self._gate:
            self.node.destroy_subscription(sub)
        self._gate = []

    def _on_gate(self, _data):
        self.gate_passed = True

    # -- the drain --------------------------------------------------------------------------
    def drain(self, n_ticks: int, bag: Path) -> list:
        """After the sim ended: every tick done (diagnostics), or no new tick for
        DRAIN_STALL_S; then every published estimate on disk. Returns the problems seen."""
        problems = []
        last_ticks, last_change = self.ticks(), time.monotonic()
        while self.ticks() < n_ticks or self.status.get('pending_bearings') != '0':
            if not self.children['estimator'].alive:
                raise JobFailed('the estimator exited before it had processed every tick')
            if self.ticks() != last_ticks:
                last_ticks, last_change = self.ticks(), time.monotonic()
            if time.monotonic() - last_change > DRAIN_STALL_S or time.monotonic() > self.deadline:
                problems.append(f'the estimator reported {self.ticks()} of {n_ticks} ticks')
                break
            self.spin(0.2)
        published = int(self.status.get('estimates_published', 0) or 0)
        pose = topics.ESTIMATE_POSE.name
        end = time.monotonic() + RECORDING_TIMEOUT_S
        while _count(bag, pose) < published:     # proof on disk, not a margin
            if time.monotonic() > end or not self.children['recorder'].alive:
                problems.append(f'the recording holds {_count(bag, pose)} of the '
                                f'{published} published estimates')
                break
            self.spin(0.5)
        return problems

    def wait_recorded(self, expected: dict, bag: Path) -> list:
        """Until the recording on disk holds ``expected`` messages per topic (the recorder
        flushes at least every second); returns the shortfalls after RECORDING_TIMEOUT_S."""
        end = time.monotonic() + RECORDING_TIMEOUT_S
        while True:
            got = count_topics(bag)
            short = {t: (got.get(t, 0), n) for t, n in expected.items() if got.get(t, 0) < n}
            if not short:
                return []
            if time.monotonic() > end or not self.children['recorder'].alive:
                return [f'the recording holds {g} of the {n} messages published on {t}'
                        for t, (g, n) in short.items()]
            self.spin(0.5)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


# --- plan -----------------------------------------------------------------------------------
@dataclass
class Plan:
    """What one main job runs: the scenario, the settings and the three command lines."""

    scenario: str
    name: str
    profile: str
    n_ticks: int
    duration: float
    rate: float
    settings: EstimatorSettings
    params_file: Path
    yaml_settings: EstimatorSettings
    bag: Path
    argv: dict = field(default_factory=dict)       # child name -> command line


def _output(out: str, name: str) -> Path:
    """The bag of this job: ``--out FILE.mcap`` as given; ``--out DIR``: ``DIR/<name>.mcap``,
    or ``DIR/<name>-2.mcap``, ``-3``, ... while another main job is writing the name before
    (each job holds a lock on its name, ``<bag>.job.lock``, for its whole run). BagError (one
    line) if the place cannot be written."""
    target = Path(out)
    if target.suffix == '.mcap':
        candidates = [target]
    else:
        try:
            target.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BagError(f'--out {out}: cannot create the directory: {e.strerror}') from None
        candidates = [target / f'{name}.mcap'] + [target / f'{name}-{i}.mcap'
                                                  for i in range(2, 100)]
    for bag in candidates:
        check_output_path(bag)
        try:
            _JOB_LOCKS.append(PathLock(str(bag) + '.job', 'running a main job on'))
            return bag
        except BagError:
            if len(candidates) == 1:
                raise
    raise BagError(f'--out {out}: 99 main jobs are writing there')


_JOB_LOCKS: list = []
"""Locks of this process's job outputs (released when the process exits)."""


def plan(args) -> Plan:
    """The job's settings and command lines; ValueError / FileNotFoundError on bad input."""
    cfg = load_scenario(args.scenario, {'duration': args.duration} if args.duration else None)
    settings = settings_for_scenario(cfg, args.profile)
    params_file = Path(args.params_file) if args.params_file else config_file('estimator.yaml')
    yaml_settings = build_settings(str(params_file))[0]
    p = Plan(scenario=args.scenario, name=cfg.name, profile=args.profile,
             n_ticks=cfg.n_ticks + 1, duration=cfg.duration, rate=args.rate,
             settings=settings, params_file=params_file, yaml_settings=yaml_settings,
             bag=_output(args.out, cfg.name))
    py = sys.executable
    sim_time = ['-p', 'use_sim_time:=true']
    p.argv['estimator'] = [py, '-m', 'bcmhe_ros.ros.estimator_node', '--ros-args',
                           '--params-file', str(params_file), *sim_time,
                           *overrides_args(changed_settings(settings, yaml_settings))]
    p.argv['recorder'] = [py, '-m', 'bcmhe_ros.bag.record', '-o', str(p.bag),
                          '--stop-after-idle', str(RECORDER_IDLE_S), '--scenario', cfg.name,
                          '--ros-args', *sim_time]
    sim = [py, '-m', 'sim_ros.sim_node', '--ros-args', '-p', f'scenario:={args.scenario}',
           '-p', f'rate:={ros_literal(args.rate)}', '-p', 'wait_for_subscribers:=3',
           *sim_time]
    if args.rate == 0.0:
        sim += ['-p', 'lockstep:=true']
    if args.duration:
        sim += ['-p', f'duration:={ros_literal(float(args.duration))}']
    if args.seed is not None:
        sim += ['-p', f'seed:={args.seed}']
    p.argv['sim'] = sim
    return p


# --- run ------------------------------------------------------------------------------------
@dataclass
class Outcome:
    children: dict
    problems: list
    published: dict                              # topic -> messages the sim/estimator sent
    interrupted: bool
    wall_s: float
    marks: dict                                  # phase -> seconds after the start


def _on_sigterm(_signum, _frame):
    raise KeyboardInterrupt


def run(p: Plan, timeout_s: float) -> Outcome:
    """Start the three processes, gate the sim, wait for the sim and the drain, stop them."""
    isolate_dds_defaults()
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env['PYTHONPATH'] = os.pathsep.join(x for x in (root, env.get('PYTHONPATH')) if x)
    p.bag.parent.mkdir(parents=True, exist_ok=True)
    print(f'main_job: scenario {p.name!r} ({p.n_ticks} ticks, {p.duration} s simulated), '
          f'profile {p.profile!r}, rate {p.rate}, ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]}',
          flush=True)
    previous_sigterm = signal.signal(signal.SIGTERM, _on_sigterm)
    wall0 = time.monotonic()
    children: dict[str, Child] = {}
    monitor: Optional[Monitor] = None
    problems: list[str] = []
    published: dict = {}
    marks = {'started': math.nan, 'sim done': math.nan, 'drained': math.nan}
    interrupted = False
    try:
        monitor = Monitor(children, wall0 + timeout_s)
        for name in ('estimator', 'recorder', 'sim'):   # discovery then runs in parallel
            children[name] = Child(name, p.argv[name], env)
        monitor.open_gate_when_ready()
        marks['started'] = time.monotonic() - wall0
        monitor.wait_for(lambda: not children['sim'].alive, monitor.deadline - time.monotonic(),
                         'the sim to finish')
        marks['sim done'] = time.monotonic() - wall0
        if children['sim'].proc.returncode != 0:
            problems.append(f'sim exited with status {children["sim"].proc.returncode}')
        problems += monitor.drain(p.n_ticks, p.bag)
        children['estimator'].stop()
        published = {**published_counts(children['sim'].stderr(), 'scenario finished:'),
                     **published_counts(children['estimator'].stderr(), 'published:')}
        problems += monitor.wait_recorded(published, p.bag)
        marks['drained'] = time.monotonic() - wall0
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
    return Outcome(children, problems, published, interrupted, time.monotonic() - wall0, marks)


# --- report ---------------------------------------------------------------------------------
def report(p: Plan, o: Outcome) -> int:
    """Print the children's failures, the bag's scores and the replay commands; exit status."""
    children, problems = o.children, list(o.problems)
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
    result = evaluate_bag(p.bag) if p.bag.is_file() else None
    if p.bag.is_file():
        recorded = count_topics(p.bag)
        print('published: ' + ', '.join(f'{t}={n}' for t, n in o.published.items()))
        print('recorded:  ' + ', '.join(f'{t}={n}' for t, n in recorded.items()))
        lost = {t: (recorded.get(t, 0), n) for t, n in o.published.items()
                if recorded.get(t, 0) != n}
        problems += [f'{t}: recorded {g} of {n} published' for t, (g, n) in lost.items()]
        if not o.published:
            problems.append('no published counts in the sim and estimator logs')
    if result is not None:
        print(format_summary(result))
        tum = write_tum(p.bag, p.bag.parent / f'{p.bag.stem}_tum')
        print('trajectories (TUM): ' + ', '.join(str(x) for x in tum.values()))
    if result is None or result['ticks'] == 0:
        problems.append(f'{p.bag} holds no estimates')
    m = o.marks
    print(f'wall time: {o.wall_s:.1f} s (after the start: all subscribed {m["started"]:.1f} s, '
          f'sim done {m["sim done"]:.1f} s, estimator drained and recorded {m["drained"]:.1f} s)')
    print(f'bag: {p.bag}')
    hint = overrides_args(changed_settings(p.settings, profile(p.profile)))
    offline = shlex.join(['python', '-m', 'bcmhe_ros.bag.run_bag', str(p.bag)]
                         + (['--profile', p.profile] if p.profile != DEFAULT_PROFILE else []) + hint)
    live = shlex.join(['ros2', 'run', PACKAGE, 'estimator_node', '--ros-args',
                       '--params-file', 'config/estimator.yaml', '-p', 'use_sim_time:=true',
                       *overrides_args(changed_settings(p.settings, p.yaml_settings))])
    print(f'replay offline: {offline}')
    print(f'replay live:    ros2 run {PACKAGE} replay {p.bag} --fast  (with: {live})')
    for line in problems:
        print(f'main_job: {line}', file=sys.stderr)
    if o.interrupted:
        return 130
    return 1 if problems or failed else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='main_job', description='Simulate a scenario, run the estimator on it live over '
        'DDS (sim_node, estimator_node and record as separate processes), record everything '
        'to an MCAP bag and score the estimates against the ground truth.')
    parser.add_argument('--scenario', default='circle',
                        help="'circle', 'straight', 'snake' or a scenario YAML "
                             "(default: %(default)s)")
    parser.add_argument('--profile', default=DEFAULT_PROFILE, choices=sorted(PROFILES),
                        help='estimator settings profile (default: %(default)s)')
    parser.add_argument('--rate', type=float, default=0.0,
                        help='sim pacing: 1.0 real time, 0 as fast as possible without loss '
                             '(default: %(default)s)')
    parser.add_argument('--out', default='runs', metavar='DIR',
                        help='the bag goes to DIR/<scenario>.mcap, or DIR/<scenario>-2.mcap, '
                             '... while another main job writes that one; a path ending in '
                             '.mcap is used as it is (default: %(default)s)')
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


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.rate < 0 or (args.duration is not None and args.duration <= 0):
        print('main_job: --rate must be >= 0 and --duration > 0', file=sys.stderr)
        return 2
    try:
        job = plan(args)
    except (ValueError, FileNotFoundError) as e:      # BagError is a ValueError
        print(f'main_job: {e}', file=sys.stderr)
        return 2
    return report(job, run(job, args.timeout))


if __name__ == '__main__':
    sys.exit(main())
