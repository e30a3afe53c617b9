"""hullforge runtime: from silhouette PNGs and a rig JSON to 3D joints (docs/api.md).

    import models

    est = models.PoseEstimator.load(artifacts_root="artifacts")
    masks, cameras, names = models.read_silhouettes("frame_dir", "rig.json")
    result = est.estimate(masks, cameras)      # result.joints: (17, 3) metres, models.H36M_NAMES order

Every name is resolved on first use, so ``import models`` stays light (numpy only) and never pulls
scikit-learn or numba until a model is used. Errors a caller can fix derive from :class:`HullforgeError`
(a ``ValueError``) and name the file and the field.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

#: The package version; pyproject.toml reads it from here (``[tool.setuptools.dynamic]``).
__version__ = "0.1.0"

if TYPE_CHECKING:
    from models.body.skeleton import H36M_NAMES
    from models.errors import HullforgeError, RigError
    from models.hull.camera import Camera, load_rig
    from models.hull.silhouettes import MaskError, read_mask, read_silhouettes
    from models.pose.estimator import PoseEstimator, PoseResult, PoseSettings, SettingsError
    from models.store.artifacts import (
        ArtifactError,
        ArtifactFormatError,
        ArtifactIntegrityError,
        ArtifactNotFoundError,
        ArtifactUnsafeError,
        load,
    )

#: Public name -> the module that defines it.
_WHERE = {
    "PoseEstimator": "models.pose.estimator",
    "PoseResult": "models.pose.estimator",
    "PoseSettings": "models.pose.estimator",
    "SettingsError": "models.pose.estimator",
    "load": "models.store.artifacts",
    "load_rig": "models.hull.camera",
    "Camera": "models.hull.camera",
    "read_silhouettes": "models.hull.silhouettes",
    "read_mask": "models.hull.silhouettes",
    "MaskError": "models.hull.silhouettes",
    "H36M_NAMES": "models.body.skeleton",
    "HullforgeError": "models.errors",
    "RigError": "models.errors",
    "ArtifactError": "models.store.artifacts",
    "ArtifactNotFoundError": "models.store.artifacts",
    "ArtifactIntegrityError": "models.store.artifacts",
    "ArtifactUnsafeError": "models.store.artifacts",
    "ArtifactFormatError": "models.store.artifacts",
}

__all__ = [
    "__version__",
    "PoseEstimator", "PoseResult", "PoseSettings", "load", "load_rig", "Camera", "read_silhouettes", "read_mask",
    "H36M_NAMES",
    "HullforgeError", "RigError", "MaskError", "SettingsError", "ArtifactError", "ArtifactNotFoundError",
    "ArtifactIntegrityError", "ArtifactUnsafeError", "ArtifactFormatError",
]


def __getattr__(name: str) -> Any:
    where = _WHERE.get(name)
    if where is None:
        raise AttributeError(f"module 'models' has no attribute {name!r}")
    value = getattr(import_module(where), name)
    globals()[name] = value          # resolved once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
