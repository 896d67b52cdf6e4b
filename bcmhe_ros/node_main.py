"""The ``main()`` of every long-running node: parse --help, init, spin, shut down cleanly.

STYLE.md 9 (ros2/demos, jazzy): ``try: spin except (KeyboardInterrupt,
ExternalShutdownException) finally: destroy_node(); rclpy.try_shutdown()``. A node whose
constructor raises ``startup_error`` (a bad parameter) logs it as FATAL and exits 1.
"""
from __future__ import annotations

import argparse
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
