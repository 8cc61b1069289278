# One step of the mapper's Gaussian map, from base_version to version. A replica applies
# updates in order; one whose version is not base_version has missed an update and asks
# for a resync (the mapper then sends full = true: the whole map, replacing the replica).
std_msgs/Header header            # frame_id: the map frame
uint64 version
uint64 base_version
bool full
GaussianBlock added
GaussianBlock changed             # new state of Gaussians that moved (mapping, loop correction)
uint64[] removed_ids
uint8[32] auth_tag                # HMAC-SHA256 of every byte before it (gs_conversions.authentication); zeros unsigned
