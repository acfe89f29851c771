"""Cross-source point cloud registration (Cross-PCR) with a ROS 2 node.

The core library (:mod:`cross_pcr_ros.core`) never imports ROS; the node lives in
:mod:`cross_pcr_ros.ros`.
"""

__version__ = '0.1.0'
