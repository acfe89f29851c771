"""Launch the Cross-PCR registrar node with the shipped parameters and shared-memory transport.

Usage::

    ros2 launch cross_pcr_ros registrar.launch.py cloud:=/camera/depth/points map:=/map
    ros2 launch cross_pcr_ros registrar.launch.py map_file:=maps/office.pcd use_shm:=false
    ros2 launch cross_pcr_ros registrar.launch.py mode:=calibrate map:=/velodyne_points

Arguments: ``params_file`` (default: the installed ``config/registrar.yaml``), ``mode``
(``ros.mode``: ``localize``, or ``calibrate`` with LiDAR scans on ``map``), ``map_file``
(overrides ``ros.map_file``; empty = map from the ``map`` topic), ``cloud`` and ``map`` (topic
remappings), ``use_sim_time``, ``use_shm`` (export ``FASTRTPS_DEFAULT_PROFILES_FILE`` pointing at
``config/fastdds_shm.xml``; every process on the cloud's path needs the same profile), and
``log_level``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    """Build the launch description (see the module docstring for the arguments)."""
    share = get_package_share_directory('cross_pcr_ros')
    default_params = os.path.join(share, 'config', 'registrar.yaml')
    shm_profile = os.path.join(share, 'config', 'fastdds_shm.xml')

    params_file = LaunchConfiguration('params_file')
    map_file = LaunchConfiguration('map_file')
    mode = LaunchConfiguration('mode')
    use_sim_time = LaunchConfiguration('use_sim_time')
    use_shm = LaunchConfiguration('use_shm')

    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='ROS parameter file of the registrar node.'),
        DeclareLaunchArgument('mode', default_value='localize',
                              description='localize, or calibrate (LiDAR scans on map).'),
        DeclareLaunchArgument('map_file', default_value='',
                              description='Map cloud file (.pcd/.ply/.npy); empty = map topic.'),
        DeclareLaunchArgument('cloud', default_value='cloud',
                              description='Input camera cloud topic (sensor_msgs/PointCloud2).'),
        DeclareLaunchArgument('map', default_value='map',
                              description='Map cloud topic (sensor_msgs/PointCloud2).'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='Use /clock (bag replay with --clock).'),
        DeclareLaunchArgument('use_shm', default_value='true',
                              description='Use the shared-memory Fast DDS profile.'),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='Log level of the node.'),
        SetEnvironmentVariable('FASTRTPS_DEFAULT_PROFILES_FILE', shm_profile,
                               condition=IfCondition(use_shm)),
        Node(
            package='cross_pcr_ros',
            executable='registrar',
            name='registrar',
            output='screen',
            emulate_tty=True,
            parameters=[
                params_file,
                {
                    'ros.map_file': ParameterValue(map_file, value_type=str),
                    'ros.mode': ParameterValue(mode, value_type=str),
                    'use_sim_time': ParameterValue(use_sim_time, value_type=bool),
                },
            ],
            remappings=[
                ('cloud', LaunchConfiguration('cloud')),
                ('map', LaunchConfiguration('map')),
            ],
            arguments=['--ros-args', '--log-level', LaunchConfiguration('log_level')],
        ),
    ])
