# Three realsense2_camera nodes (librealsense ROS 2 wrapper 4.5x, ROS 2 Jazzy) for the rig's
# cameras up / mid / down. Each node is named after its camera, so its topics sit under a
# per-camera namespace (/cam_up/color/image_raw, /cam_up/aligned_depth_to_color/image_raw,
# /cam_up/color/camera_info, ...) and its frames are cam_up_link ... cam_up_color_optical_frame:
#
#   ros2 run realsense2_camera realsense2_camera_node --ros-args -r __node:=cam_up   --params-file config/realsense_rig.yaml
#   ros2 run realsense2_camera realsense2_camera_node --ros-args -r __node:=cam_mid  --params-file config/realsense_rig.yaml
#   ros2 run realsense2_camera realsense2_camera_node --ros-args -r __node:=cam_down --params-file config/realsense_rig.yaml
#
# rig_driver / `rigsplat run` find this layout by themselves (see config/realsense_topics.yaml
# for saying it explicitly). Depth must be the aligned stream (align_depth.enable): realsense's
# depth/image_rect_raw is in the depth imager's frame, not registered to colour, and is refused.
#
# Hardware sync: with a sync cable between the cameras, one is the master
# (depth_module.inter_cam_sync_mode: 1) and the others slaves (2), so the depth imagers expose
# together; the RGB sensor of a D435 is not on that trigger and lags by up to a few ms. The
# stamps come from the host clock (global_time_enabled), and rig_driver groups images whose
# stamps lie within sync_tolerance_s (default 5 ms). Without the cable (mode 0, free running)
# raise sync_tolerance_s to about half a frame period (16 ms at 30 Hz) and expect the cameras'
# images of one frame to be up to that far apart while the rig turns.
/**:
  ros__parameters:
    enable_color: true
    enable_depth: true
    enable_infra1: false
    enable_infra2: false
    enable_gyro: false
    enable_accel: false
    align_depth.enable: true                  # aligned_depth_to_color/image_raw: depth in colour's pixels
    rgb_camera.color_profile: 640x480x30      # WIDTHxHEIGHTxFPS (wrapper < 4.54: rgb_camera.profile)
    depth_module.depth_profile: 640x480x30    # (wrapper < 4.54: depth_module.profile)
    rgb_camera.color_format: RGB8
    depth_module.depth_format: Z16            # 16UC1 millimetres
    global_time_enabled: true                 # stamps in the host clock, comparable across cameras
    enable_sync: true                         # colour and depth frames of one camera paired
    pointcloud.enable: false
    publish_tf: true                          # the driver's own frames, on /tf_static
    tf_publish_rate: 0.0                      # static only
    depth_module.inter_cam_sync_mode: 2       # slave (the master, cam_mid, overrides it below)
    # Lens distortion: realsense publishes the colour stream's own D. rig_driver and the bag
    # reader undistort a non-zero D (plumb_bob, rational_polynomial, equidistant) before SLAM.

cam_up:
  ros__parameters:
    camera_name: cam_up                       # frame ids cam_up_link, cam_up_color_optical_frame
    serial_no: "'000000000001'"               # your camera's serial (quoted: a string, not a number)

cam_mid:
  ros__parameters:
    camera_name: cam_mid
    serial_no: "'000000000002'"
    depth_module.inter_cam_sync_mode: 1       # master: drives the sync cable

cam_down:
  ros__parameters:
    camera_name: cam_down
    serial_no: "'000000000003'"
