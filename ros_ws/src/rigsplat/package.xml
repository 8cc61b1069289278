<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rigsplat</name>
  <version>0.1.0</version>
  <description>Gaussian Splatting SLAM with loop closure for a rotating three-camera RGB-D rig: the nodes rig_driver, gs_tracker, gs_mapper and gs_loop, and the rigsplat command. The Python sources are the repository's src/; this package installs them into a colcon workspace.</description>
  <maintainer email="rigsplat@example.com">rigsplat maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>gs_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- torch, gtsam, rosbags and mcap have no rosdep keys: `make setup` (or pip) installs them. -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
