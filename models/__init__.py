"""hullforge runtime: what downstream inference imports.

``models.load(name, version="latest")`` loads a verified training artifact; ``models.PoseEstimator``
estimates 3D pose from silhouettes and cameras. Both are resolved lazily so ``import models`` stays
light (numpy only) and never pulls scikit-learn until a model is used.
"""

from __future__ import annotations

__all__ = ["load", "PoseEstimator", "PoseResult"]


def __getattr__(name: str):
    if name == "load":
        from models.store.artifacts import load

        return load
    if name in ("PoseEstimator", "PoseResult"):
        from models.pose import estimator as pose

        return getattr(pose, name)
    raise AttributeError(f"module 'models' has no attribute {name!r}")
