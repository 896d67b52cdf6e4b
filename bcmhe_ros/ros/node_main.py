"""The ``main()`` of every long-running node: parse --help, init, spin, shut down cleanly.

``docs/design.md`` S9 (as ros2/demos' jazzy nodes do): ``try: spin except (KeyboardInterrupt,
ExternalShutdownException) finally: destroy_node(); rclpy.try_shutdown()``. A node whose
constructor raises ``startup_error`` (a bad parameter) logs it as FATAL and exits 1.
``isolate_dds_defaults`` keeps DDS discovery on this host unless the caller chose otherwise.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, Optional, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.utilities import remove_ros_args


def run_node(argv: Optional[Sequence[str]], parser: argparse.ArgumentParser, node_factory: Callable,
             startup_error: type, node_name: str, spin: Optional[Callable] = None) -> int:
    """Run one node on a single-threaded executor; ``spin(node, executor)`` defaults to
    ``executor.spin()``. Returns the process exit code."""
    argv = list(sys.argv if argv is None else argv)
    parser.parse_args(remove_ros_args(argv)[1:])      # --help and typos, before rclpy.init
    rclpy.init(args=argv)
    try:
        node = node_factory()
    except startup_error as e:
        rclpy.logging.get_logger(node_name).fatal(str(e))
        rclpy.try_shutdown()
        return 1
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        if spin is None:
            executor.spin()
        else:
            spin(node, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def isolate_dds_defaults() -> None:
    """Discovery on loopback and a domain of this process's own, unless already set (a user on
    a real robot exports ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID). Call before init."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
