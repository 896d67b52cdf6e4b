"""``record``: record topics into one MCAP file, as ``ros2 bag record -s mcap`` would.

Node ``bcmhe_recorder``.  For every requested topic it waits until the topic has a publisher
(a timer re-checks the graph, so topics that appear later are picked up), takes the type from
the graph, and subscribes with ``raw=True`` (CDR bytes go to the file untouched) and a QoS
adapted to the publishers' offers as rosbag2 does (``Rosbag2QoS::adapt_request_to_offers``):
reliable only if every publisher is reliable, transient-local only if every publisher offers
it, and keep-all history so a burst is never cut by a queue depth.  The publishers' offered
profiles go into the channel's ``offered_qos_profiles``, for replay.

Times.  With ``use_sim_time`` false (a live robot): ``log_time`` = wall clock
(``time.time_ns()``) when the callback runs, as rosbag2's ``recv_timestamp``.  With
``use_sim_time`` true (``--ros-args -p use_sim_time:=true``, as the main job runs every node):
``log_time`` = the simulated time at reception (what ``ros2 bag record --use-sim-time`` does),
so ``ros2 bag play`` paces the bag like the simulation: the newest /clock this recorder has
received on its own keep-all /clock subscription, which the executor serves in turn with the
other topics (the node's ROS clock, fed by a keep-last-1 subscription, runs ahead of a backlog;
it is used only when /clock is not among the recorded topics).  Messages that arrive before any
/clock are held and written with the first clock time (not 0, which would make a player wait).
``publish_time`` = the DDS source timestamp of the sample (rmw message info, wall clock), as
rosbag2 Jazzy's ``send_timestamp``; it falls back to ``log_time`` where the rmw gives none.

``/tf``: where ``tf2_msgs`` does not import (the PyPI wheels), nobody here can publish it, so the
recorder writes it itself from the poses it records: map -> base_link from ``/bcmhe/pose`` and
map -> base_link_truth from ``/ground_truth/pose``, at the pose's log time (``bag.tf_bag``).
Where it imports, ``/tf`` is recorded from the graph like any topic.

The file is flushed at least every second and closed properly on Ctrl-C, SIGTERM,
``--max-duration`` or ``--stop-after-idle``; a crash loses at most about the last second.
While recording, the data goes to ``PATH.part`` under a lock (``PATH.lock``, holding the pid):
a second recorder of the same PATH exits with status 2 instead of corrupting it; at close the
``.part`` is renamed to PATH. A killed recorder leaves ``PATH.part`` without a footer, which
``run_bag`` and ``replay`` read up to its last complete chunk. An output that cannot be written
(a read-only directory, a directory given as PATH) exits with status 2 and one line.
"""

from __future__ import annotations

import argparse
import functools
import os
import signal
import sys
import time
from typing import Any, Dict, Iterable, List, Optional, Sequence

import rclpy
from rclpy.clock import Clock as RosClock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from rosgraph_msgs.msg import Clock
from rclpy.serialization import deserialize_message

from ..ros import topics
from ..ros.topics import CLOCK, ESTIMATE_POSE, GROUND_TRUTH_POSE, TF
from ..ros.node_main import isolate_dds_defaults
from ..ros.transforms import tf_message_class
from .mcap_io import BagError, McapWriter, check_output_path, get_message_class
from .tf_bag import TF_TYPE, tf_definition, tf_from_pose_msg

DEFAULT_TOPICS = topics.names(topics.TOPICS)
"""The topics recorded when none are named (only names: each type is taken from the graph)."""
DEFAULT_OUTPUT = os.path.join('runs', 'recording.mcap')


def subscription_qos(offered: Sequence[QoSProfile]) -> QoSProfile:
    """The QoS that connects to every offer without losing what the offers allow to keep:
    keep-all; reliable iff all publishers are reliable; transient-local iff all offer it."""
    reliable = bool(offered) and all(
        q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    transient = bool(offered) and all(
        q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL,
        depth=1000,  # ignored with KEEP_ALL; set for rmws that read it anyway
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient
                    else DurabilityPolicy.VOLATILE))


class Recorder(Node):
    """Records ``topics`` into ``writer``.  The owner spins it and closes the writer."""

    def __init__(self, writer: McapWriter, topics: Iterable[str], *,
                 node_name: str = topics.RECORDER_NODE, discovery_period_s: float = 0.1,
                 max_duration_s: Optional[float] = None,
                 stop_after_idle_s: Optional[float] = None, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.writer = writer
        self.topics: List[str] = list(dict.fromkeys(topics))
        self.types: Dict[str, str] = {}
        self.counts: Dict[str, int] = {t: 0 for t in self.topics}
        self.max_duration_s = max_duration_s
        self.stop_after_idle_s = stop_after_idle_s
        self.stop_reason: Optional[str] = None
        self._recording_subs: Dict[str, Any] = {}
        self._warned: set = set()
        self._started = time.monotonic()
        self._first_message: Optional[float] = None
        self._last_message: Optional[float] = None
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        self._latest_clock: Optional[int] = None
        self._held: List[tuple] = []          # (topic, data, publish_time, sequence) before /clock
        tf = TF.name
        self.derive_tf = tf in self.topics and tf_message_class() is None
        if self.derive_tf:
            self.topics.remove(tf)
            self.counts.pop(tf)
            self._pose_classes = {t.name: t.msg_class
                                  for t in (ESTIMATE_POSE, GROUND_TRUTH_POSE)}
        # Wall-clock timer: under use_sim_time a ROS-clock timer would not fire before /clock.
        self._timer = self.create_timer(discovery_period_s, self._on_timer,
                                        clock=RosClock(clock_type=ClockType.STEADY_TIME))
        self._discover()

    # -- state -------------------------------------------------------------------------------
    @property
    def stop_requested(self) -> bool:
        return self.stop_reason is not None

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason

    @property
    def subscribed_topics(self) -> List[str]:
        return list(self._recording_subs)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        parts = ', '.join(f'{t}={n}' for t, n in self.counts.items())
        return f'recorded {self.total} messages to {self.writer.path}: {parts}'

    # -- graph -------------------------------------------------------------------------------
    def _discover(self) -> None:
        pending = [t for t in self.topics if t not in self._recording_subs]
        if not pending:
            return
        graph = dict(self.get_topic_names_and_types())
        for topic in pending:
            types = graph.get(topic)
            if not types:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # only subscribers so far: no offer to adapt to yet
            type_name = publishers[0].topic_type
            if len({p.topic_type for p in publishers}) > 1 and topic not in self._warned:
                self._warned.add(topic)
                self.get_logger().warning(
                    f'{topic} has publishers of several types; recording {type_name}')
            try:
                msg_class = get_message_class(type_name)
            except LookupError as exc:
                if topic not in self._warned:
                    self._warned.add(topic)
                    self.get_logger().error(f'cannot record {topic}: {exc}')
                continue
            offered = [p.qos_profile for p in publishers if p.topic_type == type_name]
            self.writer.add_topic(topic, type_name, offered)
            self.types[topic] = type_name
            self._recording_subs[topic] = self.create_subscription(
                msg_class, topic, functools.partial(self._on_message, topic),
                subscription_qos(offered), raw=True)
            self.get_logger().info(f'recording {topic} [{type_name}]')

    def _clock_ns(self) -> Optional[int]:
        """The recorder's time for log_time (module docstring); None = no /clock yet."""
        if not self.sim_time:
            return time.time_ns()
        if self._latest_clock is not None:
            return self._latest_clock
        now = self.get_clock().now().nanoseconds
        return None if now == 0 else now

    def _on_message(self, topic: str, data: bytes, info: Any) -> None:
        publish_time = None
        sequence = None
        if isinstance(info, dict):
            source = int(info.get('source_timestamp') or 0)
            if source > 0:
                publish_time = source
            seq = info.get('publication_sequence_number')
            if isinstance(seq, int) and 0 < seq < 2**32:
                sequence = seq
        if self.sim_time and topic == CLOCK.name:
            c = deserialize_message(data, Clock).clock
            self._latest_clock = max(self._latest_clock or 0, c.sec * 10**9 + c.nanosec)
        log_time = self._clock_ns()
        if log_time is None:
            self._held.append((topic, data, publish_time, sequence))
            return
        self._write_held(log_time)
        self._write(topic, data, log_time, publish_time, sequence)

    def _write_held(self, log_time: int) -> None:
        held, self._held = self._held, []
        for topic, data, publish_time, sequence in held:
            self._write(topic, data, log_time, publish_time, sequence)

    def _write(self, topic: str, data: bytes, log_time: int, publish_time: Optional[int],
               sequence: Optional[int]) -> None:
        self.writer.write(topic, data, log_time,
                          log_time if publish_time is None else publish_time, sequence=sequence)
        self.counts[topic] += 1
        if self.derive_tf and topic in self._pose_classes:
            stamp_tf = tf_from_pose_msg(topic, deserialize_message(data,
                                                                   self._pose_classes[topic]))
            tf = TF.name
            if not self.writer.has_topic(tf):
                self.writer.add_topic(tf, TF_TYPE, [TF.qos], definition=tf_definition())
                self.counts[tf] = 0
            self.writer.write(tf, stamp_tf[1], log_time, log_time)
            self.counts[tf] += 1
        now = time.monotonic()
        if self._first_message is None:
            self._first_message = now
        self._last_message = now

    def flush_held(self) -> None:
        """Write messages held for want of a /clock (at the clock time, or 0 if none came)."""
        if self._held:
            self._write_held(self._clock_ns() or 0)

    def _on_timer(self) -> None:
        self._discover()
        if self._held and self._clock_ns() is not None:
            self._write_held(self._clock_ns())
        self.writer.maybe_flush()
        now = time.monotonic()
        if self.max_duration_s is not None and now - self._started >= self.max_duration_s:
            self.request_stop(f'max duration {self.max_duration_s:g} s reached')
        if (self.stop_after_idle_s is not None and self._last_message is not None
                and now - self._last_message >= self.stop_after_idle_s):
            self.request_stop(f'no message for {self.stop_after_idle_s:g} s')


def drain(executor: Any, recorder: Recorder, max_s: float = 2.0, quiet_s: float = 0.2) -> None:
    """After a stop request: write what already arrived (queued in the DDS readers) until
    nothing new came for ``quiet_s`` or ``max_s`` passed."""
    if not rclpy.ok(context=recorder.context):
        return
    end = time.monotonic() + max_s
    last_total, last_change = recorder.total, time.monotonic()
    try:
        while time.monotonic() < end and time.monotonic() - last_change < quiet_s:
            executor.spin_once(timeout_sec=0.02)
            if recorder.total != last_total:
                last_total, last_change = recorder.total, time.monotonic()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='record', description='Record ROS 2 topics into an MCAP file (rosbag2 layout).')
    parser.add_argument('topics', nargs='*', metavar='TOPIC',
                        help='topics to record (default: %s)' % ' '.join(DEFAULT_TOPICS))
    parser.add_argument('-o', '--output', default=DEFAULT_OUTPUT, metavar='PATH.mcap',
                        help='output file; its directory is created (default: %(default)s)')
    parser.add_argument('--max-duration', type=float, default=None, metavar='S',
                        help='stop S seconds after the recorder started')
    parser.add_argument('--stop-after-idle', type=float, default=None, metavar='S',
                        help='stop when no message arrived for S seconds after the first one')
    parser.add_argument('--expect-topics', type=int, default=None, metavar='N',
                        help='exit with status 3 if fewer than N topics got a message')
    parser.add_argument('--scenario', default=None,
                        help='stored as MCAP metadata bcmhe_ros/scenario')
    parser.add_argument('--chunk-size', type=int, default=None, metavar='BYTES',
                        help='MCAP chunk size (default: mcap_io.DEFAULT_CHUNK_SIZE)')
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    isolate_dds_defaults()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args(['record'] + argv)[1:])
    topics = args.topics or list(DEFAULT_TOPICS)

    writer_kwargs = {} if args.chunk_size is None else {'chunk_size': args.chunk_size}
    try:
        os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
        check_output_path(args.output)
        writer = McapWriter(args.output, atomic=True, **writer_kwargs)
    except BagError as e:
        print(f'record: {e}', file=sys.stderr)
        return 2
    except OSError as e:
        print(f'record: {args.output}: {e.strerror}', file=sys.stderr)
        return 2
    writer.add_metadata('bcmhe_ros', {
        'recorder': 'bcmhe_ros.bag.record', 'scenario': args.scenario or '',
        'started_unix_ns': str(time.time_ns()), 'ros_distro': writer.ros_distro})

    # rclpy's own handlers would shut the context down under our feet; ours only ask the loop
    # to stop, and the loop wakes at least every 0.1 s to notice.
    rclpy.init(args=['record'] + argv, signal_handler_options=SignalHandlerOptions.NO)
    recorder: Optional[Recorder] = None
    previous = {}

    def on_signal(signum: int, _frame: Any) -> None:
        if recorder is not None:
            recorder.request_stop(signal.Signals(signum).name)
        else:
            raise KeyboardInterrupt

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, on_signal)
    status = 0
    try:
        recorder = Recorder(writer, topics, max_duration_s=args.max_duration,
                            stop_after_idle_s=args.stop_after_idle)
        executor = SingleThreadedExecutor()
        executor.add_node(recorder)
        try:
            while rclpy.ok() and not recorder.stop_requested:
                executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            recorder.request_stop('interrupted')
        drain(executor, recorder)
        recorder.flush_held()
        if args.expect_topics is not None:
            got = sum(1 for t in recorder.topics if recorder.counts[t] > 0)
            if got < args.expect_topics:
                print(f'record: only {got} of the expected {args.expect_topics} topics got '
                      'messages', file=sys.stderr)
                status = 3
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # a signal before the node existed: nothing recorded, the file is still closed
    finally:
        writer.close()
        summary = (recorder.summary() if recorder is not None
                   else f'recorded nothing to {writer.path}')
        reason = recorder.stop_reason if recorder is not None else 'interrupted'
        if recorder is not None:
            recorder.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        print(f'{summary} (stopped: {reason})', flush=True)
    return status


if __name__ == '__main__':
    sys.exit(main())
