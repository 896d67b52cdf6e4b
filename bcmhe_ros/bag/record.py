"""``record``: record topics into one MCAP file, as ``ros2 bag record -s mcap`` would.

Node ``bcmhe_recorder``.  For every requested topic it waits until the topic has a publisher
(a timer re-checks the graph, so topics that appear later are picked up), takes the type from
the graph, and subscribes with ``raw=True`` (CDR bytes go to the file untouched) and a QoS
adapted to the publishers' offers as rosbag2 does (``Rosbag2QoS::adapt_request_to_offers``):
reliable only if every publisher is reliable, transient-local only if every publisher offers
it, and keep-all history so a burst is never cut by a queue depth.  The publishers' offered
profiles go into the channel's ``offered_qos_profiles``, for replay.

Times: ``log_time`` = wall clock (``time.time_ns()``) when the callback runs, as rosbag2's
``recv_timestamp`` (node clock, system time when use_sim_time is false).  ``publish_time`` =
the DDS source timestamp of the sample (rmw message info), as rosbag2 Jazzy's
``send_timestamp``: it is on the same wall-clock epoch as ``log_time``, so ``log - publish`` is
the transport latency.  The header stamp is not used: it is in simulated time (another epoch)
and in the message anyway.  ``publish_time`` falls back to ``log_time`` where the rmw gives no
source timestamp.

The file is flushed at least every second and closed properly on Ctrl-C, SIGTERM,
``--max-duration`` or ``--stop-after-idle``; a crash loses at most about the last second.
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
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from ..ros import topics
from ..ros.node_main import isolate_dds_defaults
from .mcap_io import McapWriter, get_message_class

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
        self._timer = self.create_timer(discovery_period_s, self._on_timer)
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
        parts = ', '.join(f'{t}={self.counts[t]}' for t in self.topics)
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

    def _on_message(self, topic: str, data: bytes, info: Any) -> None:
        log_time = time.time_ns()
        publish_time = log_time
        sequence = None
        if isinstance(info, dict):
            source = int(info.get('source_timestamp') or 0)
            if source > 0:
                publish_time = source
            seq = info.get('publication_sequence_number')
            if isinstance(seq, int) and 0 < seq < 2**32:
                sequence = seq
        self.writer.write(topic, data, log_time, publish_time, sequence=sequence)
        self.counts[topic] += 1
        now = time.monotonic()
        if self._first_message is None:
            self._first_message = now
        self._last_message = now

    def _on_timer(self) -> None:
        self._discover()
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
    writer = McapWriter(args.output, **writer_kwargs)
    writer.add_metadata('bcmhe_ros', {
        'recorder': 'bcmhe_ros.bag.record', 'scenario': args.scenario or '',
        'started_unix_ns': str(time.time_ns()), 'ros_distro': os.environ.get('ROS_DISTRO', '')})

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
