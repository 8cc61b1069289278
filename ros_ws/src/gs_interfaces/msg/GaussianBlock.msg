# Some Gaussians of the map, each in full, in parallel arrays sorted by id.
uint64[] ids                      # stable identities; increase in the order Gaussians were added
float32[] means                   # x y z per Gaussian, metres, in the map frame
float32[] log_scales              # log of the isotropic standard deviation (metres)
float32[] colors                  # r g b per Gaussian, nominally in [0, 1]
float32[] opacity_logits          # opacity = sigmoid(logit)
int64[] anchor_frames             # frame index that created the Gaussian (the paper's anchor)
float64[] anchor_times            # that frame's stamp, seconds
