# One camera of a rig frame, as its driver published it.
string name                       # "up", "mid", "down" by default
sensor_msgs/Image color           # rgb8 or bgr8
sensor_msgs/Image depth           # 16UC1 in millimetres or 32FC1 in metres (REP-118); 0 or NaN = no reading
sensor_msgs/CameraInfo info       # intrinsics; must match the image sizes
geometry_msgs/Transform extrinsic # T_base_cam: the camera's optical frame in the rig base frame at motor angle 0
