"""rigsplat's ROS names in one place: TF frames, message / service / action types (`*_TYPE`)
and topics (`*_TOPIC`; a rig's own topics under its prefix are `RigTopics`). Remap topics
with ROS arguments as usual.

Topics are relative: a node resolves them in its namespace (`-r __ns:=/robot1` puts
`slam/pose` on /robot1/slam/pose), except /tf, /tf_static, /clock and /diagnostics, which
are global by convention. TF frame ids are prefixed with a node's `frame_prefix`."""
from __future__ import annotations

from dataclasses import dataclass

# --- TF frames and joints -------------------------------------------------------------------
# REP-105: map -> odom -> rig_mount (base_frame: the fixed mount) -> rig_base (the rotating
# head, child of the mount through the motor joint) -> cam_<name> (optical frames). The head
# keeps the name rig_base that recorded bags use in /tf_static (rig_base -> cam_<name>).
WORLD_FRAME = "map"
ODOM_FRAME = "odom"
MOUNT_FRAME = "rig_mount"
RIG_FRAME = "rig_base"
HEAD_FRAME = RIG_FRAME
MOTOR_JOINT = "rig_motor"


def camera_frame(name: str) -> str:
    """TF frame of a camera's optical frame (x right, y down, z forward)."""
    return f"cam_{name}"


# --- message types --------------------------------------------------------------------------
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
POINT_CLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
POINT_FIELD_TYPE = "sensor_msgs/msg/PointField"
TF_MESSAGE_TYPE = "tf2_msgs/msg/TFMessage"
POSE_TYPE = "geometry_msgs/msg/Pose"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
OCCUPANCY_GRID_TYPE = "nav_msgs/msg/OccupancyGrid"
MAP_METADATA_TYPE = "nav_msgs/msg/MapMetaData"
PATH_TYPE = "nav_msgs/msg/Path"
STRING_TYPE = "std_msgs/msg/String"
DIAGNOSTIC_ARRAY_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
RIG_FRAME_TYPE = "gs_interfaces/msg/RigFrame"
RIG_CAMERA_TYPE = "gs_interfaces/msg/RigCamera"
FRAME_ACK_TYPE = "gs_interfaces/msg/FrameAck"
MAP_UPDATE_TYPE = "gs_interfaces/msg/MapUpdate"
GAUSSIAN_BLOCK_TYPE = "gs_interfaces/msg/GaussianBlock"
TRACKED_FRAME_TYPE = "gs_interfaces/msg/TrackedFrame"
LOOP_CLOSURE_TYPE = "gs_interfaces/msg/LoopClosure"
# services and actions
MAP_FILE_TYPE = "gs_interfaces/srv/MapFile"
RENDER_VIEW_TYPE = "gs_interfaces/srv/RenderView"
TRIGGER_TYPE = "std_srvs/srv/Trigger"
SET_BOOL_TYPE = "std_srvs/srv/SetBool"              # ~/pause of rig_driver and gs_tracker
SET_POSE_TYPE = "gs_interfaces/srv/SetPose"         # gs_tracker's ~/set_pose
REGISTER_STATION_TYPE = "gs_interfaces/srv/RegisterStation"   # gs_mapper's ~/register_station
CHANGE_STATE_TYPE = "lifecycle_msgs/srv/ChangeState"   # a lifecycle node's ~/change_state
GET_STATE_TYPE = "lifecycle_msgs/srv/GetState"         # and ~/get_state
GLOBAL_OPTIMISE_TYPE = "gs_interfaces/action/GlobalOptimise"

# --- topics ---------------------------------------------------------------------------------
# Global by convention:
TF_TOPIC = "/tf"                             # TFMessage: map -> odom -> rig_mount (gs_tracker), rig_mount -> rig_base
TF_STATIC_TOPIC = "/tf_static"               # TFMessage: rig_base -> cam_<name>
CLOCK_TOPIC = "/clock"                       # Clock: replay time (rig_driver's replays, bag play --clock)
DIAGNOSTICS_TOPIC = "/diagnostics"           # DiagnosticArray: every node's counts
# Relative to the node's namespace:
POSE_TOPIC = "slam/pose"                     # PoseStamped: the mount (base_frame) in the map frame
ODOMETRY_TOPIC = "slam/odometry"             # Odometry, odom -> rig_mount
PATH_TOPIC = "slam/path"                     # Path, map frame
JOINT_STATES_TOPIC = "joint_states"          # JointState: the motor joint (rig_driver)
TRACKED_FRAME_TOPIC = "slam/tracked_frame"   # TrackedFrame, tracker -> mapper, loop server
MAP_UPDATES_TOPIC = "map/updates"            # MapUpdate, mapper -> replicas
MAP_CLOUD_TOPIC = "map/cloud"                # PointCloud2, transient local
MAP_GRID_TOPIC = "map/grid"                  # OccupancyGrid, transient local (nav2 map_server QoS)
MAP_RENDER_TOPIC = "map/render/image"        # Image: the map seen from the latest tracked pose
MAP_RESYNC_TOPIC = "map/resync"              # String: a replica's name, asking for a snapshot
LOOP_PROPOSAL_TOPIC = "loop/closure"         # LoopClosure, loop server -> mapper
LOOP_APPLIED_TOPIC = "loop/applied"          # LoopClosure, mapper -> everyone (final poses)
FRAME_ACK_TOPIC = "rig/frame_ack"            # FrameAck, mapper -> lockstep replay
NODE_PREFIX = "rig"                          # rig_driver's topic_prefix: relative, in its namespace
DEFAULT_PREFIX = "/rig"                      # the same in the root namespace: how bags record it


@dataclass(frozen=True)
class RigTopics:
    """A rig's topics under its prefix: what its drivers publish, and rig_driver's outputs.
    The default prefix is absolute, as a bag records the topics; the nodes use NODE_PREFIX."""
    prefix: str = DEFAULT_PREFIX

    def color(self, camera: str) -> str:
        return f"{self.prefix}/{camera}/color/image_raw"

    def depth(self, camera: str) -> str:
        return f"{self.prefix}/{camera}/depth/image_rect_raw"

    def info(self, camera: str) -> str:
        return f"{self.prefix}/{camera}/color/camera_info"

    @property
    def motor(self) -> str:
        return f"{self.prefix}/motor/joint_states"

    @property
    def calibration(self) -> str:
        return f"{self.prefix}/calibration"

    @property
    def ground_truth(self) -> str:
        return f"{self.prefix}/ground_truth"

    @property
    def frame(self) -> str:
        return f"{self.prefix}/frame"
