"""ROS environment for the tests: Fast DDS with the package's shared-memory profile (as
`make test` sets it: 640 x 480 best-effort clouds do not arrive over UDP alone), loopback-only
discovery, logs in a temp folder.

Set before any test module imports rclpy (``import rclpy`` exits when ``RMW_IMPLEMENTATION``
names an RMW that is not installed). The RMW, the discovery range and the DDS profile are set
whatever the environment says: a robot's shell (a SUBNET range, static peers, a discovery
server, a UDP-only profile) would put the tests' /tf, map and clouds on a live robot's network,
or drop their clouds. A log folder given stays; one made here is removed at the end.
"""

import atexit
import itertools
import os
import shutil
import tempfile
from pathlib import Path

import pytest

os.environ['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
for _name in ('ROS_STATIC_PEERS', 'ROS_DISCOVERY_SERVER', 'ROS_LOCALHOST_ONLY'):
    os.environ.pop(_name, None)
os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(
    Path(__file__).resolve().parents[1] / 'config' / 'fastdds_shm.xml')
if not os.environ.get('ROS_LOG_DIR'):
    _log_dir = tempfile.mkdtemp(prefix='cross_pcr_ros_test_log_')
    os.environ['ROS_LOG_DIR'] = _log_dir
    atexit.register(shutil.rmtree, _log_dir, ignore_errors=True)

# Domain ids for tests that talk DDS: a per-process base so that parallel pytest runs (xdist
# workers, other checkouts) do not hear each other; 1..101 keeps Fast DDS ports below Linux's
# ephemeral range (ROS's advice).
_DOMAIN_IDS = itertools.count(1 + (os.getpid() * 7) % 101)


@pytest.fixture(scope='session')
def new_domain_id():
    """Factory of ROS domain ids: each call returns one no other test of this process uses."""
    return lambda: 1 + (next(_DOMAIN_IDS) - 1) % 101
