"""rigsplat's ROS side without a ROS runtime: the ROS names (names), the messages built and
parsed with rosbags (rosmsg: standard types and the rig frame; rosmsg_map: the SLAM's own),
rosbag2 bags of rig sequences (bagio, bag_repair) and opening a sequence from a path
(sources). gs_core, the SLAM, imports none of it."""
