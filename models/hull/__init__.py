"""From views to the volume: the camera model and rig files, masks from files, the voxel grid, the carve, distance
outside a hull."""
