cmake_minimum_required(VERSION 3.16)
project(gs_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/RigCamera.msg"
  "msg/RigFrame.msg"
  "msg/FrameAck.msg"
  "msg/GaussianBlock.msg"
  "msg/MapUpdate.msg"
  "msg/TrackedFrame.msg"
  "msg/LoopClosure.msg"
  "srv/MapFile.srv"
  "srv/RenderView.srv"
  "srv/SetPose.srv"
  "srv/RegisterStation.srv"
  "action/GlobalOptimise.action"
  DEPENDENCIES std_msgs sensor_msgs geometry_msgs builtin_interfaces action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
