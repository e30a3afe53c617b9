"""Per-voxel 3D shape descriptors: the shape context and the cylindrical histogram, identical at data and at
inference time."""
