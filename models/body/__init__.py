"""The human: the 31-bone skeleton and its pose convention, the 31 parts, rotations, the PCA body model."""
