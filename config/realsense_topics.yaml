# Which topic is which camera (a topic map): rig_driver's `topic_map` parameter,
# `rigsplat run/bag convert/bag info/launch --topics`. This one says explicitly what the
# realsense layout of config/realsense_rig.yaml is; change it for a rig recorded otherwise.
rig_driver:
  ros__parameters:
    camera_names: [up, mid, down]                     # as in rig.yaml
    camera_namespaces: [/cam_up, /cam_mid, /cam_down] # realsense2_camera's topics under each
    color_transport: compressed                       # raw: <ns>/color/image_raw; compressed: .../compressed
    depth_transport: compressedDepth                  # raw: <ns>/aligned_depth_to_color/image_raw; or .../compressedDepth
    motor_topic: /motor_controller/joint_states       # the motor controller's JointState
    motor_joint: rig_motor                            # the joint in it that turns the head
    # Per camera instead of namespaces (same order as camera_names):
    # color_topics: [...]
    # depth_topics: [...]
    # info_topics: [...]
