"""The SLAM nodes' topic names, in one place (remap them with ROS arguments as usual)."""
POSE = "/slam/pose"                    # geometry_msgs/PoseStamped, map frame
ODOMETRY = "/slam/odometry"            # nav_msgs/Odometry, odom -> rig_base
PATH = "/slam/path"                    # nav_msgs/Path, map frame
TF = "/tf"                             # tf2_msgs/TFMessage: map -> odom -> rig_base
TRACKED_FRAME = "/slam/tracked_frame"  # gs_interfaces/TrackedFrame, tracker -> mapper, loop server
MAP_UPDATES = "/map/updates"           # gs_interfaces/MapUpdate, mapper -> replicas
MAP_CLOUD = "/map/cloud"               # sensor_msgs/PointCloud2, transient local
MAP_RESYNC = "/map/resync"             # std_msgs/String: a replica's name, asking for a snapshot
LOOP_PROPOSAL = "/loop/closure"        # gs_interfaces/LoopClosure, loop server -> mapper
LOOP_APPLIED = "/loop/applied"         # gs_interfaces/LoopClosure, mapper -> everyone (final poses)
FRAME_ACK = "/rig/frame_ack"           # gs_interfaces/FrameAck, mapper -> lockstep replay
