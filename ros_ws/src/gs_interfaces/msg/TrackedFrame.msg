# A rig frame with the pose tracking found for it, from the tracker to the mapper and loop server.
std_msgs/Header header            # stamp: the frame's; frame_id: the map frame
RigFrame frame
geometry_msgs/Pose pose           # map <- rig base
string kind                       # "keyframe", "rand" (rand-list) or "" (neither)
uint8[32] auth_tag                # HMAC-SHA256 of every byte before it (gs_conversions.authentication); zeros unsigned
