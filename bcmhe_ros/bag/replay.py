"""``replay``: publish the messages of an MCAP file again, with their recorded timing.

Node ``bcmhe_replay``.  The estimator's inputs and the clock (``/wheel_speeds``,
``/inertial_delta``, ``/bearings``, ``/clock``: ``topics.REPLAY_DEFAULT``, those the file has)
are published on their topics, in log-time order, as the recorded CDR bytes (no
deserialisation); never a bag's old estimates unless asked: ``--topics`` names the topics,
``--all-topics`` replays everything (the ``Replayer`` class replays every topic when given none).

QoS per topic.  From the channel's ``offered_qos_profiles`` when all recorded publishers agree on
the policies that decide matching (reliability, durability, deadline, liveliness, lease), as
``ros2 bag play`` does; otherwise, or without that metadata, ``ros2 bag play``'s fallback:
reliable, volatile, keep-last 10.  History: keep-all for every reliable topic (a keep-last
writer overwrites samples a slow subscriber has not acknowledged yet: a paced replay lost wheel
samples that way), else the recorded one when known, else keep-last 10 (DDS does not tell a
subscriber a writer's history, so recordings usually say ``unknown``).
Lifespan is dropped (an old sample expiring in the writer would be a loss).

Timing.  ``--rate R`` publishes message ``i`` at ``start + (log_i - log_0) / R`` on the
monotonic clock (1.0 = real time, 2.0 = twice as fast).

``--rate 0`` / ``--fast``: as fast as the subscribers can take it, without loss.  Guarantee:
every subscriber that (a) requests RELIABLE and KEEP_ALL and (b) is matched before the replay
starts (``--wait-for-subscribers N``, default 1 in this mode, waits for N matched subscribers
on each of the ``--wait-topics``) receives every message of the replayed topics, each topic in
recorded order.  How: every publisher is RELIABLE + KEEP_ALL (a reliable writer matches
best-effort readers too).  DDS then never drops a sample a matched reliable reader has not
acknowledged: a keep-all writer whose history is full makes ``publish`` block and then fail
rather than discard, and a failed publish is retried with the same sample (after waiting for
acknowledgements) until it goes through; a keep-all reader never overwrites its history and
refuses (does not acknowledge) samples while it is full, so the writer resends them later.  The
replay therefore runs at the pace of the slowest such subscriber instead of overrunning it.
Before exiting, every reliable publisher waits for its last acknowledgements (all modes;
``finish``; with Fast DDS this takes up to its 3 s heartbeat period).  ``--ack-window K`` (off
by default) additionally waits for acknowledgements every K messages per topic, bounding the
writer's queue, at the price of up to one heartbeat period (3 s with Fast DDS defaults) per
window.  After the subscribers matched on the writer side, the replay waits ``--settle`` s
(0.5) so that the readers' side of the match completes too (a volatile reader ignores samples
sent before it matched the writer); that part is a margin, not a proof.  A recorder with
``--stop-after-idle`` must use a value above the heartbeat period.
Not covered: best-effort or keep-last subscribers that fall behind their depth (they drop by
their own choice), and subscribers that join after the start of a volatile topic.

``/clock``: republished from the file when it has one; otherwise ``--clock [HZ]`` synthesises
``rosgraph_msgs/Clock`` from the log times, one tick every 1/HZ s of recorded time (default 100
Hz), each tick published before the messages at or after it.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import rclpy
from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock

from ..ros import topics
from ..ros.node_main import isolate_dds_defaults
from .mcap_io import (BagError, check_input_bag, get_message_class, read_qos, read_raw_messages,
                      topics_and_types)

MEASUREMENT_TOPICS = topics.names(topics.MEASUREMENTS)
CLOCK_TOPIC = topics.CLOCK.name
DEFAULT_CLOCK_HZ = 100.0
DEFAULT_ACK_WINDOW = 0  # off: see the module docstring
DEFAULT_SETTLE_S = 0.5


def fallback_qos() -> QoSProfile:
    """``ros2 bag play``'s profile for topics without recorded QoS."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def _same_offer(a: QoSProfile, b: QoSProfile) -> bool:
    return (a.reliability == b.reliability and a.durability == b.durability
            and a.deadline == b.deadline and a.liveliness == b.liveliness
            and a.liveliness_lease_duration == b.liveliness_lease_duration)


def replay_qos(offered: Sequence[QoSProfile], fast: bool) -> QoSProfile:
    """The profile to publish a topic with (see the module docstring)."""
    if offered and all(_same_offer(offered[0], q) for q in offered[1:]):
        rec = offered[0]
        if rec.history == HistoryPolicy.KEEP_ALL or rec.reliability == ReliabilityPolicy.RELIABLE:
            history, depth = HistoryPolicy.KEEP_ALL, max(int(rec.depth), 1000)
        elif rec.history == HistoryPolicy.KEEP_LAST and rec.depth > 0:
            history, depth = HistoryPolicy.KEEP_LAST, int(rec.depth)
        else:
            history, depth = HistoryPolicy.KEEP_LAST, 10
        known = (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT)
        qos = QoSProfile(
            history=history, depth=depth,
            reliability=rec.reliability if rec.reliability in known
            else ReliabilityPolicy.RELIABLE,
            durability=rec.durability if rec.durability in (
                DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL)
            else DurabilityPolicy.VOLATILE,
            deadline=rec.deadline, liveliness=rec.liveliness,
            liveliness_lease_duration=rec.liveliness_lease_duration,
            avoid_ros_namespace_conventions=rec.avoid_ros_namespace_conventions)
    else:
        qos = fallback_qos()
    if fast:
        qos.reliability = ReliabilityPolicy.RELIABLE
        qos.history = HistoryPolicy.KEEP_ALL
        qos.depth = max(qos.depth, 1)
    return qos


def _clock_msg(ns: int) -> Clock:
    return Clock(clock=Time(sec=ns // 10**9, nanosec=ns % 10**9))


class Replayer(Node):
    """Publishes the file's messages; :meth:`run` blocks until done (nothing needs spinning)."""

    def __init__(self, path: str, *, topics: Optional[Iterable[str]] = None,
                 rate: float = 1.0, clock_hz: Optional[float] = None,
                 wait_for_subscribers: Optional[int] = None,
                 wait_topics: Optional[Iterable[str]] = None,
                 ack_window: int = DEFAULT_ACK_WINDOW, settle_s: float = DEFAULT_SETTLE_S,
                 node_name: str = topics.REPLAY_NODE,
                 **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        if rate < 0:
            raise ValueError('rate must be >= 0')
        self.path = os.fspath(path)
        self.damage: List[str] = []
        """One line per damaged chunk or message skipped (also printed to stderr)."""
        self.rate = float(rate)
        self.fast = self.rate == 0.0
        self.ack_window = max(int(ack_window), 0)
        self.settle_s = max(float(settle_s), 0.0)
        available = topics_and_types(self.path)
        wanted = list(available) if topics is None else [t for t in topics if t in available]
        missing = [] if topics is None else [t for t in topics if t not in available]
        for topic in missing:
            self.get_logger().warning(f'{topic} is not in {self.path}')
        recorded_qos = read_qos(self.path)
        self.topics: List[str] = wanted
        self.publishers_by_topic: Dict[str, Any] = {}
        self.qos_by_topic: Dict[str, QoSProfile] = {}
        for topic in wanted:
            qos = replay_qos(recorded_qos.get(topic, []), self.fast)
            self.qos_by_topic[topic] = qos
            self.publishers_by_topic[topic] = self.create_publisher(
                get_message_class(available[topic]), topic, qos)
        self.clock_from_file = CLOCK_TOPIC in self.publishers_by_topic
        self.clock_period_ns: Optional[int] = None
        self._clock_pub = None
        if not self.clock_from_file and clock_hz:
            self.clock_period_ns = max(int(round(1e9 / float(clock_hz))), 1)
            self._clock_pub = self.create_publisher(
                Clock, CLOCK_TOPIC, replay_qos([], self.fast))
        if wait_topics is None:
            wait_topics = [t for t in MEASUREMENT_TOPICS if t in self.publishers_by_topic]
            if not wait_topics:
                wait_topics = [t for t in self.publishers_by_topic if t != CLOCK_TOPIC]
        self.wait_topics = [t for t in wait_topics if t in self.publishers_by_topic]
        if wait_for_subscribers is None:
            wait_for_subscribers = 1 if self.fast else 0
        self.wait_for_subscribers_n = int(wait_for_subscribers)
        self.counts: Dict[str, int] = {t: 0 for t in self.topics}
        self.clock_ticks = 0

    # -- matching ----------------------------------------------------------------------------
    def subscribers_matched(self) -> bool:
        return all(self.publishers_by_topic[t].get_subscription_count()
                   >= self.wait_for_subscribers_n for t in self.wait_topics)

    def wait_for_subscribers(self, timeout_s: Optional[float] = None,
                             should_stop: Optional[Callable[[], bool]] = None) -> bool:
        """Block until every wait topic has ``wait_for_subscribers`` matched subscribers."""
        if self.wait_for_subscribers_n <= 0:
            return True
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.subscribers_matched():
            if should_stop is not None and should_stop():
                return False
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.02)  # polling the DDS match count; discovery runs in its own threads
        time.sleep(self.settle_s)  # margin for the reader side of the match (see docstring)
        return True

    # -- publishing --------------------------------------------------------------------------
    def _events(self) -> Iterator[Tuple[int, Optional[str], Any]]:
        """(log_time_ns, topic or None for a synthetic clock tick, payload) in time order."""
        messages = read_raw_messages(self.path, self.topics, damage=self._on_damage,
                                     truncated=self._on_truncated)
        if self.clock_period_ns is None:
            for topic, _type, data, log_time, _pub in messages:
                yield log_time, topic, data
            return
        next_tick: Optional[int] = None
        for topic, _type, data, log_time, _pub in messages:
            if next_tick is None:
                next_tick = log_time
            while next_tick <= log_time:
                yield next_tick, None, _clock_msg(next_tick)
                next_tick += self.clock_period_ns
            yield log_time, topic, data

    def _on_damage(self, line: str):
        self.damage.append(line)
        print(f'replay: {line}', file=sys.stderr, flush=True)

    @staticmethod
    def _on_truncated(line: str):
        print(f'replay: {line}', file=sys.stderr, flush=True)

    def _publish(self, publisher: Any, payload: Any,
                 should_stop: Optional[Callable[[], bool]]) -> bool:
        while True:
            try:
                publisher.publish(payload)
                return True
            except _rclpy.RCLError:
                # A full keep-all writer history (cannot happen with the ack window, kept as a
                # safety net): wait for acknowledgements and retry the same sample.
                if should_stop is not None and should_stop():
                    return False
                publisher.wait_for_all_acked(Duration(seconds=0.1))

    def _wait_acked(self, publisher: Any, should_stop: Optional[Callable[[], bool]]) -> bool:
        while not publisher.wait_for_all_acked(Duration(seconds=0.1)):
            if should_stop is not None and should_stop():
                return False
            if publisher.get_subscription_count() == 0:
                return True
        return True

    def run(self, should_stop: Optional[Callable[[], bool]] = None,
            wait_timeout_s: Optional[float] = None) -> int:
        """Replay the whole file; returns the number of messages published (clock ticks not
        counted).  ``should_stop`` is polled between messages and while waiting."""
        if not self.wait_for_subscribers(wait_timeout_s, should_stop):
            if should_stop is not None and should_stop():
                return 0
            self.get_logger().warning(
                'subscribers did not match within the timeout; replaying anyway')
        since_ack: Dict[Optional[str], int] = {}
        start_wall: Optional[float] = None
        first_log: Optional[int] = None
        published = 0
        for log_time, topic, payload in self._events():
            if should_stop is not None and should_stop():
                break
            if first_log is None:
                first_log, start_wall = log_time, time.monotonic()
            if not self.fast:
                target = start_wall + (log_time - first_log) / 1e9 / self.rate
                while True:
                    remaining = target - time.monotonic()
                    if remaining <= 0:
                        break
                    if should_stop is not None and should_stop():
                        return published
                    time.sleep(min(remaining, 0.05))  # pacing to the recorded timing
            if topic is None:
                publisher, key = self._clock_pub, None
            else:
                publisher, key = self.publishers_by_topic[topic], topic
            if not self._publish(publisher, payload, should_stop):
                break
            if key is None:
                self.clock_ticks += 1
            else:
                published += 1
                self.counts[key] += 1
            if self.fast and self.ack_window > 0:
                since_ack[key] = since_ack.get(key, 0) + 1
                if since_ack[key] >= self.ack_window:
                    since_ack[key] = 0
                    if not self._wait_acked(publisher, should_stop):
                        break
        return published

    def finish(self, timeout_s: float = 10.0) -> bool:
        """Wait until every reliable publisher's messages are acknowledged (or timeout)."""
        deadline = time.monotonic() + timeout_s
        ok = True
        pubs = list(self.publishers_by_topic.values())
        if self._clock_pub is not None:
            pubs.append(self._clock_pub)
        for pub in pubs:
            remaining = max(deadline - time.monotonic(), 0.0)
            ok = pub.wait_for_all_acked(Duration(seconds=remaining)) and ok
        return ok

    def summary(self) -> str:
        parts = ', '.join(f'{t}={self.counts[t]}' for t in self.topics)
        clock = f', synthetic /clock ticks={self.clock_ticks}' if self._clock_pub else ''
        return f'replayed {sum(self.counts.values())} messages from {self.path}: {parts}{clock}'


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='replay',
                                     description='Replay an MCAP file onto ROS 2 topics.')
    parser.add_argument('path', metavar='FILE.mcap')
    parser.add_argument('--topics', nargs='+', default=None, metavar='TOPIC',
                        help='replay these topics (default: %s, those in the file)'
                        % ' '.join(topics.names(topics.REPLAY_DEFAULT)))
    parser.add_argument('--all-topics', action='store_true',
                        help="replay every topic of the file, the bag's estimates included")
    parser.add_argument('--rate', type=float, default=1.0, metavar='R',
                        help='1.0 real time, 2.0 twice as fast, 0 as fast as possible '
                             'without loss (default: %(default)s)')
    parser.add_argument('--fast', action='store_true', help='same as --rate 0')
    parser.add_argument('--clock', nargs='?', type=float, const=DEFAULT_CLOCK_HZ, default=None,
                        metavar='HZ', help='synthesise /clock from log times when the file '
                        'has none (default rate %g Hz)' % DEFAULT_CLOCK_HZ)
    parser.add_argument('--wait-for-subscribers', type=int, default=None, metavar='N',
                        help='before starting, wait for N matched subscribers on each wait '
                             'topic (default: 1 with --rate 0, else 0)')
    parser.add_argument('--wait-topics', nargs='+', default=None, metavar='TOPIC',
                        help='topics --wait-for-subscribers looks at (default: %s present in '
                             'the file, else all but /clock)' % ' '.join(MEASUREMENT_TOPICS))
    parser.add_argument('--wait-timeout', type=float, default=None, metavar='S',
                        help='give up waiting for subscribers after S s and replay anyway')
    parser.add_argument('--ack-window', type=int, default=DEFAULT_ACK_WINDOW, metavar='K',
                        help='--rate 0: also wait for acknowledgements every K messages per '
                             'topic (default: off)')
    parser.add_argument('--settle', type=float, default=DEFAULT_SETTLE_S, metavar='S',
                        help='after the subscribers matched, wait S s before the first message '
                             '(default: %(default)s)')
    return parser


EXIT_DAMAGED = 3
"""Exit status when the file had damaged chunks: the rest was replayed."""


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Exit status: 0 done (also when stopped by SIGINT/SIGTERM), 1 not every message was
    acknowledged, 2 bad arguments or an unusable FILE (one line on stderr), 3 the file had
    damaged chunks (skipped, each named on stderr; the rest was replayed)."""
    isolate_dds_defaults()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args(['replay'] + argv)[1:])
    rate = 0.0 if args.fast else args.rate
    try:
        check_input_bag(args.path)
    except BagError as e:
        print(f'replay: {e}', file=sys.stderr)
        return 2
    # Our own SIGINT/SIGTERM handler: the context stays valid until the node is destroyed
    # (rclpy's handler would invalidate it under a publish: "publisher's context is invalid").
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=['replay'] + argv, signal_handler_options=SignalHandlerOptions.NO)
    node: Optional[Replayer] = None
    status = 0
    try:
        if args.all_topics:
            wanted = None
        elif args.topics:
            wanted = args.topics
        else:
            present = topics_and_types(args.path)
            wanted = [t for t in topics.names(topics.REPLAY_DEFAULT) if t in present]
        node = Replayer(args.path, topics=wanted, rate=rate, clock_hz=args.clock,
                        wait_for_subscribers=args.wait_for_subscribers,
                        wait_topics=args.wait_topics, ack_window=args.ack_window,
                        settle_s=args.settle)
        node.run(should_stop=lambda: stop.is_set() or not rclpy.ok(),
                 wait_timeout_s=args.wait_timeout)
        if not stop.is_set() and rclpy.ok() and not node.finish():
            print('replay: some messages were not acknowledged by every subscriber',
                  file=sys.stderr)
            status = 1
        if node.damage:
            status = EXIT_DAMAGED
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError as e:
        if not stop.is_set():
            print(f'replay: {e}', file=sys.stderr)
            status = 1
    finally:
        if node is not None:
            print(node.summary(), flush=True)
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return status


if __name__ == '__main__':
    sys.exit(main())
