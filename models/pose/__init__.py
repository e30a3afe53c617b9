"""The pose pipeline: one frame (hull -> orientation -> parts -> mean-shift -> skeleton fit), front/back yaw
hypotheses, sequences, smoothing and BVH out."""

#: Fastest turn (deg/s) the front/back resolution of a sequence's yaw allows (``yaw_sequence``); here,
#: without numpy, so the command line's parser can show it.
DEFAULT_MAX_TURN_DEG_S = 120.0
