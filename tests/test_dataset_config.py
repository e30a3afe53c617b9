"""Dataset config: packaged configs load; bad values fail at the edge naming file, field, expectation."""

import tomllib

import pytest

from datagen.dataset.config import CONFIG_DIR, ConfigError, config_from_dict, load_config


@pytest.mark.parametrize("name", ["default", "full", "tiny"])
def test_packaged_configs_load(name):
    c = load_config(name)
    assert c.name == name
    assert sum(c.subjects.split.values()) == c.subjects.count
    assert c.dataset_id.startswith(name + "-") and len(c.sha256()) == 64
    assert load_config(CONFIG_DIR / f"{name}.toml").sha256() == c.sha256()


def _doc(**over):
    doc = tomllib.loads((CONFIG_DIR / "tiny.toml").read_text())
    for k, v in over.items():
        sec, _, key = k.partition("__")
        if key:
            doc.setdefault(sec, {})[key] = v
        else:
            doc[sec] = v
    return doc


@pytest.mark.parametrize("over, field, expected", [
    ({"renderer": "povray"}, "renderer", "one of"),
    ({"seed": -1}, "seed", "non-negative integer"),
    ({"colour": 1}, "colour", "one of"),
    ({"subjects__split": {"train": 1, "val": 1, "test": 5}}, "subjects.split", "summing"),
    ({"subjects__split": {"train": 1, "val": 2}}, "subjects.split", "exactly train, val, test"),
    ({"subjects__count": "three"}, "subjects.count", "an integer"),
    ({"motions__frame_stride": 0}, "motions.frame_stride", ">= 1"),
    ({"motions__sequence_split": {"train": 0.5, "val": 0.2, "test": 0.2}}, "motions.sequence_split", "sum"),
    ({"motions__speed": 2}, "motions.speed", "one of"),
    ({"camera__width": 5}, "camera.width/height", "[16, 4096]"),
    ({"carve__bounds": [[0, 0, 0], [1, -1, 1]]}, "carve.bounds", "x0 < x1"),
    ({"carve__voxel_size": 2.0}, "carve.voxel_size", "metres"),
    ({"noise__holes": -1}, "noise", ">= 0"),
    ({"noise__hole_radius_px": [3]}, "noise.hole_radius_px", "[min, max]"),
    ({"descriptors__sc_radial": 0}, "descriptors", "positive integer"),
    ({"jobs__workers": 0}, "jobs", "workers >= 1"),
])
def test_errors_name_file_field_and_expectation(over, field, expected):
    with pytest.raises(ConfigError) as err:
        config_from_dict(_doc(**over), "cfg/my.toml")
    msg = str(err.value)
    assert "cfg/my.toml" in msg and f"'{field}'" in msg and expected in msg, msg
    assert err.value.field == field


def test_unknown_name_and_bad_toml(tmp_path):
    with pytest.raises(FileNotFoundError, match="not one of"):
        load_config("no_such_config")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [")
    with pytest.raises(ConfigError, match="valid TOML"):
        load_config(bad)


def test_auto_source_falls_back_to_builtin(tmp_path, monkeypatch):
    monkeypatch.setenv("HULLFORGE_SHARED", str(tmp_path))
    assert load_config("default").resolved_motion_source() == "builtin"
    (tmp_path / "mocap" / "cmu").mkdir(parents=True)
    assert load_config("default").resolved_motion_source() == str(tmp_path / "mocap" / "cmu")


def test_default_plans_enough_training_frames(monkeypatch, tmp_path):
    """Without shared data the default still gives >= 1000 train frames from built-in motions."""
    from datagen.dataset.build import plan

    monkeypatch.setenv("HULLFORGE_SHARED", str(tmp_path))
    tasks, split, seqs, errors = plan(load_config("default"))
    frames = {k: sum(t["n_frames"] for t in tasks if t["split"] == k) for k in split}
    assert frames["train"] >= 1000 and frames["val"] > 0 and frames["test"] > 0
    assert not set(split["train"]["sequences"]) & set(split["test"]["sequences"])
    assert not set(split["train"]["subjects"]) & set(split["test"]["subjects"])
    assert len({t["key"] for t in tasks}) == len(tasks)
