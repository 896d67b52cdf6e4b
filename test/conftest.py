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


def pytest_sessionstart(session):
    """Compile the estimator's CasADi functions for the default settings and both profiles
    once, before any test starts a node in a subprocess that would otherwise compile them
    during its start-up (they are cached in ~/.cache/bcmhe_ros or $BCMHE_CACHE_DIR)."""
    from bcmhe_ros.algorithm import BcdMhe
    from bcmhe_ros.settings import PROFILES, profile

    for name in PROFILES:
        BcdMhe(profile(name)).close()
