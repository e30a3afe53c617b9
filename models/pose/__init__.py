"""The pose pipeline: one frame (hull -> orientation -> parts -> mean-shift -> skeleton fit), front/back yaw
hypotheses, sequences, smoothing and BVH out."""
