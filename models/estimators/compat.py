"""Whether an orientation regressor and a part classifier can run together in the pose runtime.

Loading checks each model file on its own (``models.store.artifacts.load``); what it cannot see is the
role a model is loaded for and the descriptors the runtime will feed it. An artifact saved under a custom
name has no prefix that says what it holds, so an orientation model passed as the part classifier would
fail at the first frame (``predict_proba`` missing) or, with a width that happens to fit, predict
nonsense. The runtime describes voxels with the part classifier's descriptor config, so the orientation
regressor must take that config's cylindrical width and the classifier its shape-context width.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from models.descriptors.shape_context import DescriptorConfig
from models.descriptors.voxel_features import input_width
from models.errors import HullforgeError

__all__ = ["ModelCompatError", "check_pose_models", "runtime_descriptor_config"]

#: The class each role takes (dotted, as a card's ``model_class`` names it).
ROLE_CLASS = {
    "parts": "models.estimators.part_classifier.PartClassifier",
    "orientation": "models.estimators.orientation.OrientationRegressor",
}
_NOUN = {"parts": "a part classifier", "orientation": "an orientation regressor"}


class ModelCompatError(HullforgeError):
    """A loaded model does not fit the role it is loaded for or the runtime's descriptors."""


def _card_path(card: dict, root: str | os.PathLike | None) -> str:
    """Where the card lives, for the error line (the card dict itself does not carry its path)."""
    from models.store.artifacts import CARD_FILE, resolve_root

    name, version = card.get("name"), card.get("version")
    if not isinstance(name, str) or not isinstance(version, str):
        return f"artifact {name!r} {version!r}"
    return str(Path(resolve_root(root)) / name / version / CARD_FILE)


def _class_name(model: Any) -> str:
    """The class a model file names for ``model``: a predict-only object (``models.estimators.predictors``, as
    the runtime loads it) counts as the class it was rebuilt from."""
    from models.store.serialize import stored_name

    return stored_name(model)


def runtime_descriptor_config(parts: Any) -> DescriptorConfig:
    """The descriptor config the runtime describes voxels with: the part classifier's (as
    ``PoseEstimator`` takes it), the defaults when it records none."""
    cfg = getattr(parts, "descriptor_config", None)
    if isinstance(cfg, DescriptorConfig):
        return cfg
    return DescriptorConfig.from_dict(cfg) if cfg else DescriptorConfig()


def check_pose_models(orientation: Any, orientation_card: dict, parts: Any, parts_card: dict,
                      root: str | os.PathLike | None = None) -> DescriptorConfig:
    """Raise ModelCompatError (one line naming the card, the field and what was expected) unless
    ``orientation`` is an ``OrientationRegressor`` taking the runtime's cylindrical width and ``parts`` a
    ``PartClassifier`` taking its shape-context width; return that descriptor config.

    ``root``: the artifacts root the cards were read from (only to name the card's file)."""
    for role, model, card in (("orientation", orientation, orientation_card), ("parts", parts, parts_card)):
        got = _class_name(model)
        if got != ROLE_CLASS[role]:
            other = next((r for r, c in ROLE_CLASS.items() if c == got), None)
            what = f" ({_NOUN[other]})" if other else ""
            raise ModelCompatError(f"{_card_path(card, root)}: field 'model_class' is {got!r}{what}, loaded as the "
                                   f"{role} model, which must be {_NOUN[role]} ({ROLE_CLASS[role]})")
    try:
        cfg = runtime_descriptor_config(parts)
    except (TypeError, ValueError) as exc:
        raise ModelCompatError(f"{_card_path(parts_card, root)}: field 'descriptor_config': {exc}") from None
    widths = (("orientation", orientation, orientation_card, cfg.cyl_dim, "cylindrical"),
              ("parts", parts, parts_card, input_width(parts, cfg.sc_dim), "shape-context"))
    for role, model, card, want, what in widths:
        got_width = getattr(model, "n_features_in_", None)
        if got_width != want:
            raise ModelCompatError(
                f"{_card_path(card, root)}: field 'n_features_in_' is {got_width!r}, the runtime's {what} "
                f"descriptors have {want} values (descriptor config of {parts_card.get('name')!r} "
                f"{parts_card.get('version')!r}); the {role} model was trained on other descriptors")
    bins = getattr(orientation, "angular_bins", 0)
    if bins not in (0, cfg.cyl_angular):
        raise ModelCompatError(
            f"{_card_path(orientation_card, root)}: field 'angular_bins' is {bins!r}, expected 0 or the runtime's "
            f"cyl_angular {cfg.cyl_angular} (the regressor turns its input by whole angular bins)")
    return cfg
