"""Shared pytest configuration and fixtures.

At import time (before any test module can call rclpy.init) DDS is confined to this host and
to a domain of its own for this run, so `pytest` run directly is isolated like
`scripts/test.sh`. A value already in the environment (set by the user or by scripts/test.sh)
wins. Tests under test/system (DDS, the main job, colcon) are marked ``system``:
``-m "not system"`` runs the fast tier alone. Helpers are in ``support.py``.
"""
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 100 + 1))
os.environ.setdefault('MPLBACKEND', 'Agg')
sys.path.insert(0, str(Path(__file__).resolve().parent))      # `import support`

SYSTEM = Path(__file__).resolve().parent / 'system'


def pytest_sessionstart(session):
    """Compile the estimator's CasADi functions for the default settings and every profile
    once, before any test starts a node in a subprocess that would otherwise compile them
    during its start-up (they are cached in ~/.cache/bcmhe_ros or $BCMHE_CACHE_DIR)."""
    from bcmhe_ros.core.estimator import BcdMhe
    from bcmhe_ros.core.settings import PROFILES, profile

    for name in PROFILES:
        BcdMhe(profile(name)).close()


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SYSTEM in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.system)


@pytest.fixture
def context():
    """A fresh rclpy Context, shut down after the test."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope='session')
def sim_bag(tmp_path_factory):
    """A 3 s circle's measurements and ground truth as an MCAP (seed 0), written offline."""
    import support

    return support.write_sim_bag(tmp_path_factory.mktemp('sim_bag') / 'circle.mcap')
