# One answer of the mpf_ros localizer for one camera image.

# Stamp and frame_id of the image this message answers.
std_msgs/Header header

# False before S_min frames have been seen since activation (or after a reset):
# template_index is then -1, quality NaN and accepted false.
bool localized

# Index of the matched template in the reference map (0-based), -1 when not localized.
int32 template_index
# The template's own identifier (its image file name or bag frame) and stamp from the map
# (zero when the map has no timestamps).
string template_name
builtin_interfaces/Time template_stamp

# Sequence quality score: mean over the Viterbi path of (value at the path / largest value
# outside +-R). LOWER is better; NaN when not localized.
float32 quality
# The match is to be trusted: quality <= accept_threshold (paper preset) or
# confidence >= accept_confidence (robust preset).
bool accepted
# Number of frames the dynamic-length Viterbi used (S_min .. S_max).
uint16 sequence_length

# Per method (sad, hog, cnn, cnnd in use), the fraction of the sequence's frames whose
# emission used that method (MPF drops one method per frame; 1.0 without fusion).
string[] methods
float32[] vote_weights

# Number of the processed frame since activation (0-based).
uint32 frame_index

# Posterior probability in [0, 1] that the robot is within +-confidence_radius templates of
# template_index (HIGHER is better; NaN when not localized). With the robust preset,
# accepted means confidence >= accept_confidence.
float32 confidence
# Estimated speed in templates per camera frame (the velocity-state model's speed class;
# the last step of the path with the paper's window model); NaN when not localized.
float32 speed
# The share of the engine's recent matches (about the last 100 checked, each checked again
# hindsight_frames later against the best path then) that it moved by more than
# confidence_radius templates: how often it corrects itself on this traverse (robust preset,
# already folded into confidence; NaN without hindsight, e.g. the paper preset, or when not
# localized). A share well above a few percent means the view or the route has changed from
# the map's and the matches are less reliable than usual.
float32 revision_rate
# The match was confirmed by geometric verification (robust preset): the query's dense CNN
# cells agree, along the path's last frames, with the templates' on one image transform,
# at least twice as well as with the decoy places seen on this traverse (their 99th
# percentile), at a shift within 2 templates of the engine's match. A verified match is
# accepted, and reported where the verification put it.
bool verified
# The templates interval_low .. interval_high (around template_index) hold the true place
# with probability 0.95 by the engine's posterior: the along-route uncertainty of the match,
# from which /mpf/pose's covariance follows. -1 when not localized, or where the engine has
# no posterior (the SeqSLAM baseline).
int32 interval_low
int32 interval_high
# What the match says of where the robot is: "not_localized" (fewer than S_min frames since
# activation or a reset), "localized", or "off_route": the robot is more likely at none of
# the map's places than at any (a detour, a stretch the map lacks); template_index is then
# the least unlikely place, and accepted is false.
string status
