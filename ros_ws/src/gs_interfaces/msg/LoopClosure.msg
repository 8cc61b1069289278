# A closed (or refused) loop from the loop server: the loop edge and the corrected poses.
std_msgs/Header header            # stamp: of frame_j; frame_id: the map frame
uint64 frame_i                    # the older end (dominant anchor of the visible history Gaussians)
uint64 frame_j                    # the frame that came back
geometry_msgs/Pose relative_pose  # T_i^-1 T_j measured against the history Gaussians
bool accepted
string reason                     # why not, when refused
uint64[] frame_indices            # every frame the pose graph moved ...
geometry_msgs/Pose[] poses        # ... and its corrected pose (map <- rig base)
float64 correction_m              # how far frame_j moved
uint8[32] auth_tag                # HMAC-SHA256 of every byte before it (gs_conversions.authentication); zeros unsigned
