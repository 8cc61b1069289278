# A consumer's word that it has finished with a frame; lockstep replay waits for it.
std_msgs/Header header            # stamp: the acknowledged frame's own stamp
uint64 frame_index
string consumer                   # node name of the acknowledging consumer
uint8[32] auth_tag                # HMAC-SHA256 of every byte before it (gs_conversions.authentication); zeros unsigned
