"""Shared pytest configuration.

At import time (before any test module can call rclpy.init) DDS is confined to this
host and to a domain of its own for this run, so `pytest` run directly is isolated like
`scripts/test.sh`. A value already in the environment (set by the user or by
scripts/test.sh) wins.
"""
import os

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 100 + 1))
os.environ.setdefault('MPLBACKEND', 'Agg')
