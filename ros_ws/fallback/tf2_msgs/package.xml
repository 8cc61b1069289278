<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>Stand-in for the standard tf2_msgs (TFMessage only), built only where the environment lacks tf2_msgs (the PyPI ROS wheels), so /tf carries the standard type. A sourced ROS 2 install has the real package; colcon ignores this folder (COLCON_IGNORE).</description>
  <maintainer email="rigsplat@example.com">rigsplat maintainers</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
