"""rig_driver's parameters (see rig_driver.node)."""
from __future__ import annotations

from gs_conversions.names import FRAME_ACK_TOPIC, HEAD_FRAME, MOTOR_JOINT, NODE_PREFIX
from gs_core.rig import DEFAULT_CAMERA_NAMES
from gs_core.sim.choices import NOISE_NAMES, SCENE_NAMES
from gs_node.parameters import (FRAME_PARAMETERS, PAUSE_PARAMETERS, Param, input_qos_parameters,
                                 output_qos_parameters)

SOURCES = ("live", "sim", "dataset", "bag")
PARAMETERS = {
    "source": Param("sim", "live: the rig's camera topics; sim: the simulator; dataset: a sequence folder; "
                    "bag: a rosbag2 bag", choices=SOURCES),
    "path": Param("", "the dataset folder or bag (sources dataset, bag)"),
    "station_paths": Param("", "dataset, bag: a survey's later stations, ';'-separated folders or bags of one "
                           "rig, each replayed after the one before as the next station (RigFrame.station 1, 2, "
                           "...; frames numbered on)"),
    "station_head_deg": Param(120.0, "lockstep: a later station's first frames over this much of its turn go out "
                              "without waiting for acknowledgements (gs_tracker holds them for the station's "
                              "registration; the launcher passes stations.register_span_deg)", (0.0, 3600.0)),
    "station_from_odometry": Param(False, "live: the base's motion on /tf (odom_frame -> base_frame, the robot's "
                                   "odometry: set gs_tracker publish_odom_tf false) beyond station_move_m or "
                                   "station_move_deg starts a new station once the base has been still for "
                                   "station_settle_s; the frames taken while it moves are dropped "
                                   "(dropped_base_moving). Either way ~/new_station starts one"),
    "station_move_m": Param(0.1, "live: a base motion beyond this starts a new station (m)", (0.0, None)),
    "station_move_deg": Param(5.0, "live: a base turn beyond this starts a new station (degrees)", (0.0, 180.0)),
    "station_settle_s": Param(1.0, "live: the base is at rest at its new station after this long without "
                              "motion (s)", (0.0, None)),
    "calibration": Param("", "rig.yaml with the extrinsics and the motor axis (live; bag: for a bag without them; "
                         "live and empty: from /tf_static, else refused)"),
    "topic_map": Param("", "live, bag: a file saying which topic is which camera (camera_names, camera_namespaces, "
                       "color_transport, depth_transport, motor_topic, motor_joint; see gs_conversions.topic_map; "
                       "empty: rigsplat's layout, or realsense2_camera's where the ROS graph shows it, see "
                       "discovery_timeout_s)"),
    "discovery_timeout_s": Param(10.0, "live without topic_map: while nothing arrives on rigsplat's layout, look "
                                 "this long on the ROS graph for realsense2_camera's layout of every camera, and "
                                 "listen there once it shows (s)", (0.0, None)),
    "extrinsics_timeout_s": Param(10.0, "live without calibration: stop with an error when /tf_static has not "
                                  "given every camera's extrinsics this long after the first camera_info (s)",
                                  (0.0, None)),
    "topic_prefix": Param(NODE_PREFIX, "prefix of the output topics (<prefix>/frame, <prefix>/calibration; "
                          "relative: in the node's namespace)"),
    "rate": Param(1.0, "replay speed (1: real time; 0: as fast as possible)", (0.0, None)),
    "lockstep": Param(False, "wait for a FrameAck of each frame before the next"),
    **PAUSE_PARAMETERS,
    "ack_topic": Param(FRAME_ACK_TOPIC, "lockstep: where the FrameAcks arrive"),
    "ack_timeout_s": Param(30.0, "lockstep: go on without an ack after this long (s)", (0.0, None)),
    "loop": Param(False, "replay: start again at the end (at `rate`; the stamps and /clock start again too)"),
    "publish_clock": Param(True, "sim, dataset, bag: publish the frames' stamps on /clock (for use_sim_time)"),
    "base_frame": FRAME_PARAMETERS["base_frame"],
    "odom_frame": FRAME_PARAMETERS["odom_frame"],
    "head_frame": Param(HEAD_FRAME, "TF frame of the rotating head (child of base_frame through the motor "
                        "joint; the camera frames' parent)"),
    "map_frame": FRAME_PARAMETERS["map_frame"],
    "motor_joint": Param(MOTOR_JOINT, "the motor's joint name (joint_states out; live: the joint read from the "
                         "motor's JointState)"),
    "publish_camera_topics": Param(True, "sim, dataset, bag: also publish the per-camera topics a rig's "
                                   "drivers would"),
    **output_qos_parameters("the RigFrames and the per-camera topics"),
    "camera_names": Param(list(DEFAULT_CAMERA_NAMES), "live: the cameras, as named in their topics"),
    **input_qos_parameters("live: the camera and motor subscriptions"),
    "sync_tolerance_s": Param(0.0, "live: a frame takes each camera's image nearest the middle camera's colour "
                                   "stamp within this (s); 0: half the frame period, for free-running cameras",
                              (0.0, None)),
    "wait_for_subscribers": Param(0, "replay: hold the first frame until wait_for_topic has this many "
                                  "subscribers", (0, None)),
    "wait_for_topic": Param("", "replay: the topic wait_for_subscribers counts on (empty: the frame topic)"),
    "wait_for_calibration_subscribers": Param(0, "replay: and until this many have matched the calibration "
                                              "(the launcher: 3)",
                                              (0, None)),
    "wait_timeout_s": Param(30.0, "replay: start anyway after waiting this long (s)", (0.0, None)),
    "sim_scene": Param("room", "sim: the scene", choices=SCENE_NAMES),
    "sim_deg": Param(3.0, "sim: motor turn per frame (degrees)"),
    "sim_noise": Param("", "sim: noise model (empty: none)", choices=("", *NOISE_NAMES)),
    "sim_frames": Param(0, "sim: frame count (0: enough to turn a little more than 360 degrees)", (0, None)),
    "sim_width": Param(320, "sim: image width (pixels)", (1, None)),
    "sim_height": Param(240, "sim: image height (pixels)", (1, None)),
    "sim_seed": Param(0, "sim: random seed of the noise", (0, None)),
}
