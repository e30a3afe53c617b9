"""The learnt models: the RVM orientation regressor, the part classifiers (forest, calibrated SVMs) and the
flat compiled forest walk."""
