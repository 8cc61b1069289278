# The three cameras of one rig trigger, bundled so that one rig pose can be solved for them.
std_msgs/Header header            # stamp of the trigger; frame_id: the rig base frame
uint64 frame_index                # 0-based position in the sequence; gaps mean dropped frames
float64 motor_angle               # rad, from the encoder (or the commanded rate)
RigCamera[] cameras

# Ground truth rig pose (world <- rig), set only by simulated or annotated sources.
bool has_ground_truth
geometry_msgs/Pose ground_truth

# A survey: the station the rig stood at (0 first). A change starts a new turn elsewhere,
# registered against the map (gs_mapper ~/register_station) before it is tracked.
uint32 station
# The base odometry when the frame was taken (odom <- the rig's mount), where the robot has one.
bool has_base_odometry
geometry_msgs/Pose base_odometry
