"""Joints from part evidence: mean-shift part centres and the Levenberg-Marquardt skeleton fit with its priors."""
