"""Launch the Cross-PCR registrar node with the shipped parameters and shared-memory transport.

Usage::

    ros2 launch cross_pcr_ros registrar.launch.py cloud:=/camera/depth/points map:=/map
    ros2 launch cross_pcr_ros registrar.launch.py map_file:=maps/office.pcd use_shm:=false
    ros2 launch cross_pcr_ros registrar.launch.py \\
        dds_profile:=<share>/cross_pcr_ros/config/fastdds_shm_network.xml
    ros2 launch cross_pcr_ros registrar.launch.py mode:=calibrate map:=/velodyne_points \\
        map_frame:=velodyne map_durability:=volatile map_reliability:=best_effort \\
        calibration_guess:="0.1,0,-0.1,-0.5,0.5,-0.5,0.5" calibration_file:=extrinsic.yaml

Arguments: ``params_file`` (default: the installed ``config/registrar.yaml``, whose section
``/**`` reaches the node in any namespace); ``namespace`` (the node's, e.g. ``robot1``: its
relative topics and services move with it); ``mode``
(``ros.mode``: ``localize``, or ``calibrate`` with LiDAR scans on ``map``), ``map_file``
(``ros.map_file``: a map cloud file instead of the ``map`` topic), ``map_frame``,
``map_durability`` and ``map_reliability`` (``ros.map_*``: a live LiDAR driver publishes
volatile, best-effort scans in its own frame), ``calibration_guess`` and ``calibration_file``
(``ros.calibration_*``: the designed extrinsic ``x,y,z,qx,qy,qz,qw`` the registrations start
from, and where the extrinsic is written) and ``use_sim_time``: each overrides the
parameter file only when given (``map_frame:=`` too: the map message's own frame), so a
``params_file`` of one's own keeps its values; ``cloud``
and ``map`` (topic remappings); ``use_shm`` (give this node ``FASTRTPS_DEFAULT_PROFILES_FILE``
pointing at ``dds_profile``, in its own environment only: the nodes of a launch file that
includes this one keep theirs; every process on the cloud's path needs the same profile);
``dds_profile`` (default: the ``FASTRTPS_DEFAULT_PROFILES_FILE`` already exported, else the
installed ``config/fastdds_shm.xml``: shared memory, and UDP on the loopback interface only,
so that no other machine sees the node; ``config/fastdds_shm_network.xml`` opens UDP on every
interface for RViz or drivers on other computers); and ``log_level``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

#: Launch arguments that override a node parameter when given: argument, parameter, type.
OVERRIDES = (('mode', 'ros.mode', str), ('map_file', 'ros.map_file', str),
             ('map_frame', 'ros.map_frame', str),
             ('map_durability', 'ros.map_durability', str),
             ('map_reliability', 'ros.map_reliability', str),
             ('calibration_guess', 'ros.calibration_guess', str),
             ('calibration_file', 'ros.calibration_file', str),
             ('use_sim_time', 'use_sim_time', bool))


#: Default of ``map_frame``: not given. Given empty (``map_frame:=``) it is a value, "the map
#: message's own frame"; the other arguments count as given only when not empty, so that a
#: launch file of one's own may forward its own empty defaults.
UNSET = '<unset>'
EMPTY_IS_A_VALUE = ('map_frame',)


TRUE_WORDS = ('true', '1', 'yes', 'on')
FALSE_WORDS = ('false', '0', 'no', 'off')


def _flag(argument: str, value: str) -> bool:
    """A boolean launch argument; anything but the words of true and false is refused (a typo
    would otherwise mean false without a word)."""
    word = value.strip().lower()
    if word not in TRUE_WORDS + FALSE_WORDS:
        raise ValueError(f'launch argument {argument}:={value!r} is neither true nor false '
                         f'(one of {", ".join(TRUE_WORDS + FALSE_WORDS)})')
    return word in TRUE_WORDS


def _overrides(context) -> dict:
    """The parameters the launch arguments set: only those given."""
    out = {}
    for argument, parameter, kind in OVERRIDES:
        value = LaunchConfiguration(argument).perform(context)
        if value == UNSET:
            continue
        value = value.strip()
        if value or argument in EMPTY_IS_A_VALUE:
            # A string parameter as the string given: launch_ros would read a bare value as
            # YAML (calibration_file:=2024 an int, map_frame:=no a bool), which the node
            # refuses for its string parameter.
            out[parameter] = (_flag(argument, value) if kind is bool
                              else ParameterValue(value, value_type=str))
    return out


def _environment(context) -> dict:
    """The Fast DDS profile of this node's process (``use_shm``): ``dds_profile``, else the
    one already exported, else the installed shared-memory profile. Set on the node alone (an
    environment action would reach every later node of a launch file that includes this one)."""
    use = LaunchConfiguration('use_shm').perform(context)
    # Given empty (a launch file of one's own forwarding its empty default): the default, on.
    if use.strip() and not _flag('use_shm', use):
        return {}
    profile = (LaunchConfiguration('dds_profile').perform(context).strip()
               or os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', '')
               or os.path.join(get_package_share_directory('cross_pcr_ros'), 'config',
                               'fastdds_shm.xml'))
    return {'FASTRTPS_DEFAULT_PROFILES_FILE': profile}


def _node(context) -> list:
    overrides = _overrides(context)
    parameters = [LaunchConfiguration('params_file')] + ([overrides] if overrides else [])
    environment = _environment(context)
    return [Node(
        package='cross_pcr_ros',
        executable='registrar',
        name='registrar',
        namespace=LaunchConfiguration('namespace'),
        output='screen',
        emulate_tty=True,
        parameters=parameters,
        remappings=[
            ('cloud', LaunchConfiguration('cloud')),
            ('map', LaunchConfiguration('map')),
        ],
        arguments=['--ros-args', '--log-level', LaunchConfiguration('log_level')],
        additional_env=environment or None,
    )]


def generate_launch_description() -> LaunchDescription:
    """Build the launch description (see the module docstring for the arguments)."""
    share = get_package_share_directory('cross_pcr_ros')
    default_params = os.path.join(share, 'config', 'registrar.yaml')
    unset = " (default: the parameter file's)"
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='ROS parameter file of the registrar node.'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='Namespace of the node (its topics and services '
                                          'follow it; the shipped parameter file reaches it '
                                          'in any namespace).'),
        DeclareLaunchArgument('mode', default_value='',
                              description='localize, or calibrate (LiDAR scans on map)' + unset),
        DeclareLaunchArgument('map_file', default_value='',
                              description='Map cloud file (.pcd/.ply/.npy) instead of the map '
                                          'topic' + unset),
        DeclareLaunchArgument('map_frame', default_value=UNSET,
                              description='Frame of the map or of the LiDAR scans' + unset),
        DeclareLaunchArgument('map_durability', default_value='',
                              description='transient_local or volatile' + unset),
        DeclareLaunchArgument('map_reliability', default_value='',
                              description='reliable or best_effort' + unset),
        DeclareLaunchArgument('calibration_guess', default_value='',
                              description='Calibrating: the designed extrinsic x,y,z,qx,qy,qz,qw '
                                          'of the camera in the LiDAR frame' + unset),
        DeclareLaunchArgument('calibration_file', default_value='',
                              description='Calibrating: the extrinsic YAML file to write'
                                          + unset),
        DeclareLaunchArgument('cloud', default_value='cloud',
                              description='Input camera cloud topic (sensor_msgs/PointCloud2).'),
        DeclareLaunchArgument('map', default_value='map',
                              description='Map cloud topic (sensor_msgs/PointCloud2).'),
        DeclareLaunchArgument('use_sim_time', default_value='',
                              description='true to use /clock (bag replay with --clock)' + unset),
        DeclareLaunchArgument('use_shm', default_value='true',
                              description='Use the shared-memory Fast DDS profile.'),
        DeclareLaunchArgument('dds_profile', default_value='',
                              description='Fast DDS profile of the node with use_shm (default: '
                                          'the exported FASTRTPS_DEFAULT_PROFILES_FILE, else '
                                          'config/fastdds_shm.xml, which reaches processes on '
                                          'this host only; config/fastdds_shm_network.xml '
                                          'other machines too).'),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='Log level of the node.'),
        OpaqueFunction(function=_node),
    ])
