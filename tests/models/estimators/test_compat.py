"""models.estimators.compat: a model loaded for the wrong role, or for other descriptors than the runtime
feeds, is one error line naming its card and the field; the predict-only models the runtime loads
(``runtime=True``) count as the classes their files name."""

from __future__ import annotations

import numpy as np
import pytest

from models.body.parts import N_PARTS
from models.descriptors.shape_context import DescriptorConfig
from models.errors import HullforgeError
from models.estimators.compat import ModelCompatError, check_pose_models
from models.estimators.orientation import OrientationRegressor
from models.estimators.part_classifier import PartClassifier
from models.store import artifacts


def _orientation(width=400, bins=8):
    rng = np.random.default_rng(1)
    return OrientationRegressor(kind="linear", angular_bins=bins).fit(rng.random((60, width)),
                                                                       rng.uniform(-np.pi, np.pi, (60, 3)))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """Genuine models saved under custom names (no prefix says what they hold), loaded back with their cards."""
    root = tmp_path_factory.mktemp("compat")
    rng = np.random.default_rng(0)
    X = rng.random((300, 1600)).astype(np.float32)
    parts = PartClassifier(rf_params={"n_estimators": 2, "max_depth": 4}, n_jobs=1).fit(X, np.arange(300) % N_PARTS)
    artifacts.save(parts, "my_parts", root)
    artifacts.save(_orientation(), "my_orient", root)
    artifacts.save(_orientation(width=200, bins=4), "my_narrow_orient", root)
    load = {n: artifacts.load(n, root=root) for n in ("my_parts", "my_orient", "my_narrow_orient")}
    light = {n: artifacts.load(n, root=root, runtime=True) for n in load}
    return root, load, light


def test_a_genuine_pair_gives_the_runtime_descriptor_config(saved):
    root, m, light = saved
    cfg = check_pose_models(*m["my_orient"], *m["my_parts"], root=root)
    assert (cfg.cyl_dim, cfg.sc_dim) == (400, 1600)
    assert type(light["my_parts"][0]).__name__ == "PartModel"
    assert check_pose_models(*light["my_orient"], *light["my_parts"], root=root) == cfg


@pytest.mark.parametrize("orient, parts, card, expected", [
    ("my_parts", "my_parts", "my_parts", "field 'model_class' is 'models.estimators.part_classifier.PartClassifier' "
     "(a part classifier), loaded as the orientation model, which must be an orientation regressor "
     "(models.estimators.orientation.OrientationRegressor)"),
    ("my_orient", "my_orient", "my_orient", "field 'model_class' is "
     "'models.estimators.orientation.OrientationRegressor' (an orientation regressor), loaded as the parts "
     "model, which must be a part classifier"),
    ("my_narrow_orient", "my_parts", "my_narrow_orient", "field 'n_features_in_' is 200, the runtime's cylindrical "
     "descriptors have 400 values (descriptor config of 'my_parts' 'v0001'); the orientation model was trained"),
])
@pytest.mark.parametrize("runtime", [False, True])
def test_a_model_in_the_wrong_role_or_width_is_refused_naming_its_card(saved, orient, parts, card, expected, runtime):
    root, m = saved[0], saved[2 if runtime else 1]
    with pytest.raises(ModelCompatError) as err:
        check_pose_models(*m[orient], *m[parts], root=root)
    msg = str(err.value)
    assert isinstance(err.value, HullforgeError) and "\n" not in msg
    assert msg.startswith(f"{root / card / 'v0001' / 'card.json'}: {expected}"), msg


def test_parts_width_other_than_its_descriptor_config_is_refused(saved):
    """The runtime feeds the classifier its config's shape-context width; a classifier that claims another
    (built in memory: a loaded one is refused earlier, by its own check) is named."""
    root, m, _ = saved
    parts, pcard = m["my_parts"]
    parts.descriptor_config = DescriptorConfig(sc_radial=5)                # 800 wide, the model takes 1600
    try:
        with pytest.raises(ModelCompatError, match=r"my_parts/v0001/card\.json: field 'n_features_in_' is 1600, the "
                                                   r"runtime's shape-context descriptors have 800 values"):
            check_pose_models(*m["my_orient"], parts, pcard, root=root)
        parts.descriptor_config = DescriptorConfig(cyl_angular=4, cyl_axial=20)   # cylindrical still 400 wide
        with pytest.raises(ModelCompatError, match=r"my_orient/v0001/card\.json: field 'angular_bins' is 8, expected "
                                                   r"0 or the runtime's cyl_angular 4"):
            check_pose_models(*m["my_orient"], parts, pcard, root=root)
    finally:
        parts.descriptor_config = None
