<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.1.0</version>
  <description>
    The TFMessage of tf2_msgs alone, generated with the PyPI rosidl toolchain for a Python venv
    that has no ROS install (its type hash is the one of ROS 2 Jazzy, so it talks to a real /tf).
    Built by .ci/build-tf2-msgs only where tf2_msgs cannot be imported.
  </description>
  <maintainer email="maintainers@cross-pcr-ros.invalid">cross_pcr_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
