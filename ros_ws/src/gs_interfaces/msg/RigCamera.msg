# One camera of a rig frame, as its driver published it.
string name                       # "up", "mid", "down" by default
sensor_msgs/Image color           # rgb8 or bgr8; header.stamp: when it was exposed
sensor_msgs/Image depth           # 16UC1 in millimetres or 32FC1 in metres (REP-118); 0 or NaN = no reading
sensor_msgs/CameraInfo info       # intrinsics; must match the image sizes
geometry_msgs/Transform extrinsic # T_base_cam: the camera's optical frame in the rig base frame at motor angle 0
# The encoder's angle (rad) at each image's stamp, NaN where no reading brackets it. Free-running
# cameras expose apart, and each image is placed at the rig pose of its own stamp.
float64 color_motor_angle
float64 depth_motor_angle
