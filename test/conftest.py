"""ROS environment for the tests: Fast DDS with the package's shared-memory profile (as
`make test` sets it: 640 x 480 best-effort clouds do not arrive over UDP alone), loopback-only
discovery, logs in a temp folder.

Set before any test module imports rclpy (``import rclpy`` exits when ``RMW_IMPLEMENTATION``
names an RMW that is not installed). Values already in the environment win.
"""

import itertools
import os
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='cross_pcr_ros_test_log_'))
os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE',
                      str(Path(__file__).resolve().parents[1] / 'config' / 'fastdds_shm.xml'))

# Domain ids for tests that talk DDS: a per-process base so that parallel pytest runs (xdist
# workers, other checkouts) do not hear each other; 1..101 keeps Fast DDS ports below Linux's
# ephemeral range (ROS's advice).
_DOMAIN_IDS = itertools.count(1 + (os.getpid() * 7) % 101)


@pytest.fixture(scope='session')
def new_domain_id():
    """Factory of ROS domain ids: each call returns one no other test of this process uses."""
    return lambda: 1 + (next(_DOMAIN_IDS) - 1) % 101
