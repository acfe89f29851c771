"""ROS 2 side of the package: the only code that imports rclpy or message packages.

- :mod:`~cross_pcr_ros.ros.pointcloud2`: ``sensor_msgs/PointCloud2`` <-> numpy codec.
- :mod:`~cross_pcr_ros.ros.params`: parameter declaration, descriptors and validation.
- :mod:`~cross_pcr_ros.ros.covariance`: pose covariance of a registration result.
- :mod:`~cross_pcr_ros.ros.node`: the ``registrar`` node and its ``main()``.

Nothing is imported here, so ``import cross_pcr_ros.ros.pointcloud2`` does not load the node.
"""
