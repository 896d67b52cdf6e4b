"""The ``main()`` of every long-running node: parse --help, init, spin, shut down cleanly.

``docs/design.md`` S9 (as ros2/demos' jazzy nodes do): ``try: spin except (KeyboardInterrupt,
ExternalShutdownException) finally: destroy_node(); rclpy.try_shutdown()``. A node whose
constructor raises ``startup_error`` (a bad parameter) logs it as FATAL and exits 2, as does
a ROS argument rcl cannot parse (a ``--params-file`` that does not exist), in one line.
SIGINT and SIGTERM do not shut the context down under the node (rclpy's own handler would,
and the node's last log lines then fail with "publisher's context is invalid"): they stop the
spin, the node is destroyed with its context still valid (final diagnostics and logs go out),
then the context is shut down.
``isolate_dds_defaults`` keeps DDS discovery on this host unless the caller chose otherwise.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import Callable, Optional, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

RCLInvalidROSArgsError = _rclpy.RCLInvalidROSArgsError
SPIN_PERIOD_S = 0.1
"""The default spin wakes at least this often to notice a stop signal."""


def run_node(argv: Optional[Sequence[str]], parser: argparse.ArgumentParser, node_factory: Callable,
             startup_error: type, node_name: str, spin: Optional[Callable] = None) -> int:
    """Run one node on a single-threaded executor; ``spin(node, executor)`` defaults to
    ``executor.spin()``. Returns the process exit code."""
    argv = list(sys.argv if argv is None else argv)
    try:
        parser.parse_args(remove_ros_args(argv)[1:])  # --help and typos, before rclpy.init
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except RCLInvalidROSArgsError as e:               # e.g. --params-file of a missing file
        print(f'{parser.prog}: bad ROS arguments: {str(e).split(", at ")[0]}', file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(_signum, _frame):
        stop.set()
        if spin is not None:           # a custom spin loop stops at the exception
            raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            node = node_factory()
        except startup_error as e:
            rclpy.logging.get_logger(node_name).fatal(str(e))
            rclpy.try_shutdown()
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            if spin is None:
                while rclpy.ok() and not stop.is_set():
                    executor.spin_once(timeout_sec=SPIN_PERIOD_S)
            else:
                spin(node, executor)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown()
            node.destroy_node()
            rclpy.try_shutdown()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def isolate_dds_defaults() -> None:
    """Discovery on loopback and a domain of this process's own, unless already set (a user on
    a real robot exports ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID). Call before init."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
