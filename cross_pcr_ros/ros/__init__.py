"""ROS 2 side of the package: the only code that imports rclpy or message packages.

- :mod:`~cross_pcr_ros.ros.pointcloud2`: ``sensor_msgs/PointCloud2`` <-> numpy codec.
- :mod:`~cross_pcr_ros.ros.params`: parameter declaration, descriptors and validation.
- :mod:`~cross_pcr_ros.ros.covariance`: pose covariance of a registration result.
- :mod:`~cross_pcr_ros.ros.node`: the ``registrar`` node and its ``main()``.

Nothing is imported here, so ``import cross_pcr_ros.ros.pointcloud2`` does not load the node.
"""

import os

#: Largest ROS domain id whose Fast DDS ports stay below Linux's ephemeral port range for up
#: to about 50 processes (ROS's advice: 0-101; a domain's ports start at 7400 + 250 per id, and
#: a higher id's can meet ports the kernel hands out).
MAX_SAFE_DOMAIN_ID = 101


def process_domain_id() -> int:
    """A domain id for the node and client of a demo or benchmark run, from this process's id:
    1..:data:`MAX_SAFE_DOMAIN_ID` (not 0, the default domain of a running system)."""
    return 1 + os.getpid() % MAX_SAFE_DOMAIN_ID
