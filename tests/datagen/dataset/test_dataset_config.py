"""Dataset config: packaged configs load; bad values fail at the edge naming file, field, expectation."""

import tomllib

import numpy as np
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
    ({"motions__frame_stride": 0}, "motions.frame_stride", "[1, 100000]"),
    ({"motions__sequence_split": {"train": 0.5, "val": 0.2, "test": 0.2}}, "motions.sequence_split", "sum"),
    ({"motions__speed": 2}, "motions.speed", "one of"),
    ({"camera__width": 5}, "camera.width/height", "[16, 4096]"),
    ({"carve__bounds": [[0, 0, 0], [1, -1, 1]]}, "carve.bounds", "x0 < x1"),
    ({"carve__voxel_size": 2.0}, "carve.voxel_size", "metres"),
    ({"noise__holes": -1}, "noise.holes", "[0, 1000]"),
    ({"noise__hole_radius_px": [3]}, "noise.hole_radius_px", "[min, max]"),
    ({"descriptors__sc_radial": 0}, "descriptors.sc_radial", "[1, 1024]"),
    ({"descriptors__sc_radial": 2.0}, "descriptors", "positive integer"),
    ({"jobs__workers": 0}, "jobs", "workers >= 1"),
])
def test_errors_name_file_field_and_expectation(over, field, expected):
    with pytest.raises(ConfigError) as err:
        config_from_dict(_doc(**over), "cfg/my.toml")
    msg = str(err.value)
    assert "cfg/my.toml" in msg and f"'{field}'" in msg and expected in msg, msg
    assert err.value.field == field


def test_unknown_name_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match=r"config no_such_config: field '<file>': expected a TOML file or one of the "
                                          r"packaged configs \['default', 'full', 'tiny'\], got 'not found'"):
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


# ---------------------------------------------------------------- TOML attacks
@pytest.mark.parametrize("over, field, expected", [
    ({"motions__fps": float("inf")}, "motions.fps", "a finite number"),
    ({"motions__fps": float("nan")}, "motions.fps", "a finite number"),
    ({"noise__jitter_px": float("nan")}, "noise.jitter_px", "a finite number"),   # nan would disable it
    ({"carve__bounds": [[0, 0, 0], [1, float("inf"), 1]]}, "carve.bounds", "a finite number"),
    ({"descriptors__r_max": float("inf")}, "descriptors.r_max", "a finite number"),
    ({"noise__dilation_radius": 2.5}, "noise.dilation_radius", "an integer"),       # was truncated to 2
    ({"noise__erosion_radius": True}, "noise.erosion_radius", "an integer"),
    ({"noise__dilation_radius": 10 ** 6}, "noise.dilation_radius", "[0, 64]"),
    ({"noise__hole_radius_px": [1, "a"]}, "noise.hole_radius_px", "[min, max]"),
    ({"noise__hole_radius_px": [1, 1e9]}, "noise.hole_radius_px", "[0.001, 512]"),
    ({"noise__jitter": 1}, "noise.jitter", "one of"),
    ({"subjects__count": 10 ** 9, "subjects__split": {"train": 10 ** 9 - 2, "val": 1, "test": 1}},
     "subjects.count", "[1, 10000]"),                                             # hung planning
    ({"subjects__count": 1e9}, "subjects.count", "an integer"),
    ({"subjects__count": 3.0}, "subjects.count", "an integer"),
    ({"motions__frames_per_task": 10 ** 12}, "motions.frames_per_task", "[1, 100000]"),
    ({"motions__max_frames_per_sequence": 10 ** 15}, "motions.max_frames_per_sequence", "[0, 1e+07]"),
    ({"motions__builtin_seconds": 1e9}, "motions.builtin_seconds", "[0.001, 3600]"),
    ({"camera__width": 640.0}, "camera.width", "an integer"),
    ({"camera__rig": 3}, "camera.rig", "a string"),
    ({"carve__bounds": [[-500, -500, 0], [500, 500, 2]]}, "carve.bounds", "at most 4096 voxels"),
    ({"carve__bounds": [[-5000, 0, 0], [1, 1, 1]]}, "carve.bounds", "[-1000, 1000]"),
    ({"descriptors__n_samples": 10 ** 9}, "descriptors.n_samples", "[1, 1e+06]"),
    ({"jobs__workers": 10 ** 6}, "jobs.workers", "[1, 1024]"),
    ({"name": ".."}, "name", "without slashes"),
    ({"name": "a" * 200}, "name", "without slashes"),
    ({"seed": 1.5}, "seed", "non-negative integer"),
    ({"store_silhouettes": 1}, "store_silhouettes", "true or false"),
    ({"subjects": 5}, "subjects", "a table"),
])
def test_toml_attacks_refused(over, field, expected):
    test_errors_name_file_field_and_expectation(over, field, expected)


def test_toml_file_attacks(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text('name = "x"\n[motions]\nfps = inf\n')
    with pytest.raises(ConfigError, match=r"x\.toml: field 'motions.fps': expected a finite number, got inf"):
        load_config(p)
    p.write_bytes(b"\xff\xfe name")
    with pytest.raises(ConfigError, match="UTF-8"):
        load_config(p)
    p.write_bytes("\ufeff".encode() + (CONFIG_DIR / "tiny.toml").read_bytes())      # BOM accepted
    assert load_config(p).name == "tiny"
    p.write_text("a = " + "[" * 5000 + "]" * 5000)
    with pytest.raises(ConfigError, match="valid TOML"):
        load_config(p)


#: sha256 of each packaged config's resolved dict (the dataset id): loading (extends, validation) must not
#: change what a packaged config means; a deliberate change to a .toml updates its line here.
PACKAGED_SHA256 = {"default": "aa694ca297115cd6defe6784d07ff8de8178ea605528e427fbc94b2a3f5e9b42",
                   "full": "cfe4232f6e8aedca2556bf2db63190ceafc2e1d94f6893af55599e8f03edaf2b",
                   "tiny": "f5538d10b3a206d85d8560655f362f8738ae87009ebaf4eb0e7c03dd17b72f7a"}


def test_packaged_config_ids_unchanged():
    """Validation must not change what a valid config resolves to (the dataset id is its hash)."""
    import json

    c = load_config("default")
    d = c.to_dict()
    assert isinstance(d["noise"]["holes"], float) and d["noise"]["dilation_radius"] == 0
    assert json.loads(json.dumps(d)) == d
    assert {n: load_config(n).sha256() for n in PACKAGED_SHA256} == PACKAGED_SHA256
    assert (load_config("default").extends, load_config("tiny").extends, load_config("full").extends) == \
        ((), (), ("default",))


def test_huge_plan_refused_quickly(monkeypatch, tmp_path):
    """subjects.count = 10000 with 1-frame tasks is within each field's limit but a 10^7-shard plan:
    planning stops at MAX_TASKS with a ConfigError instead of running for minutes."""
    from datagen.dataset.build import plan
    from datagen.dataset.config import MAX_TASKS

    monkeypatch.setenv("HULLFORGE_SHARED", str(tmp_path))
    doc = _doc(subjects__count=10_000, subjects__split={"train": 9_998, "val": 1, "test": 1},
               motions__frames_per_task=1, motions__frame_stride=1, motions__builtin_seconds=4.0)
    c = config_from_dict(doc, "big.toml")
    pattern = rf"big\.toml: field 'subjects.count': expected a plan of at most {MAX_TASKS}"
    with pytest.raises(ConfigError, match=pattern):
        plan(c)


def test_auto_source_that_falls_back_to_builtin_is_another_dataset_id(tmp_path, monkeypatch):
    """Same config, other data: the id tells a fresh clone's default (built-in motions) from the CMU one."""
    monkeypatch.setenv("HULLFORGE_SHARED", str(tmp_path))
    c = load_config("default")
    assert c.motions.source == "auto" and c.resolved_motion_source() == "builtin"
    assert c.dataset_id == f"default-{c.sha256()[:12]}-builtin"
    (tmp_path / "mocap" / "cmu").mkdir(parents=True)
    c2 = load_config("default")
    assert c2.sha256() == c.sha256() and c2.dataset_id == f"default-{c.sha256()[:12]}"
    tiny = load_config("tiny")  # an explicit "builtin" source is in the config itself
    assert tiny.motions.source == "builtin" and tiny.dataset_id == f"tiny-{tiny.sha256()[:12]}"


def test_bvh_listing_in_worker_processes_is_the_serial_listing(tmp_path):
    """Planning lists a BVH folder in the build's worker processes: the same names, counts and errors."""
    import shutil

    from datagen.dataset import build as B
    from tests.shared_paths import SHARED

    files = sorted((SHARED / "mocap" / "cmu").rglob("*.bvh"))[:10]
    assert len(files) >= 8
    for sub in ("a", "b"):                                   # the same trials twice: names qualified by folder
        (tmp_path / sub).mkdir()
        for f in files:
            shutil.copy(f, tmp_path / sub / f.name)
    (tmp_path / "a" / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    cfg = config_from_dict(_doc(motions__source=str(tmp_path)), "list.toml")
    serial = B._list_sequences(cfg, cfg.resolved_motion_source(), 1)
    parallel = B._list_sequences(cfg, cfg.resolved_motion_source(), 2)
    assert parallel == serial
    seqs, errors = serial
    assert len(seqs) == 2 * len(files) and len(errors) == 1 and "broken.bvh" in errors[0]
    assert any(k.startswith("b_") for k in seqs) and all(v["n_frames"] > 0 for v in seqs.values())


def test_a_worker_parses_each_bvh_once_and_sees_a_changed_file(tmp_path):
    import os
    import shutil

    from datagen.dataset import build as B
    from datagen.mocap.bvh import load_bvh
    from tests.shared_paths import SHARED

    src = sorted((SHARED / "mocap" / "cmu").rglob("*.bvh"))[0]
    f = tmp_path / src.name
    shutil.copy(src, f)
    a = B._parsed_bvh(f)
    assert B._parsed_bvh(f) is a and not a.frames.flags.writeable      # shared, so nobody may change it
    np.testing.assert_array_equal(a.frames, load_bvh(f).frames)
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))           # touched: parsed again
    assert B._parsed_bvh(f) is not a
    old = B.BVH_CACHE_BYTES
    try:
        B.BVH_CACHE_BYTES = 1                                         # over budget: only the newest stays
        B._parsed_bvh(f)
        assert len(B._BVH_CACHE) == 1
    finally:
        B.BVH_CACHE_BYTES = old


# ------------------------------------------------------------------------------------- extends
def _write(folder, name: str, text: str):
    p = folder / name
    p.write_text(text)
    return p


def test_a_small_config_gets_the_default_world(tmp_path):
    """No ``extends``: every key the config omits is default.toml's, the wide world included."""
    from datagen.dataset.config import WORLD_KEYS, world_summary

    p = _write(tmp_path, "mine.toml", 'seed = 3\n[subjects]\ncount = 3\nsplit = { train = 1, val = 1, test = 1 }\n'
                                      '[camera]\njitter_focal = 0.05\n')
    c, d = load_config(p), load_config("default")
    assert (c.name, c.seed, c.subjects.count, c.extends) == ("mine", 3, 3, ("default",))
    assert c.motions == d.motions and c.noise == d.noise and c.store_silhouettes is True
    assert c.camera.jitter_focal == 0.05 and c.camera.ring_probability == d.camera.ring_probability == 0.5
    assert "camera.jitter_focal" not in c.inherited and "seed" not in c.inherited
    assert {"motions.mirror", "motions.yaw_range_deg", "camera.sizes", "renderer"} <= set(c.inherited)
    w = world_summary(c.to_dict(), c.extends, c.inherited)
    assert w["kind"] == "wide" and w["extends"] == ["default"]
    assert w["from_base"] == [k for k in WORLD_KEYS if k != "camera.jitter_focal"]
    assert w["values"]["motions.yaw_range_deg"] == 360.0 and w["values"]["camera.ring_cameras"] == [3, 8]


def test_extends_none_keeps_the_field_defaults_and_chains_layer(tmp_path):
    from datagen.dataset.config import world_summary, world_text

    p = _write(tmp_path, "bare.toml", 'extends = "none"\n[motions]\nmirror = true\n')
    c = load_config(p)
    assert c.extends == () and c.inherited == () and c.motions.yaw_range_deg == 0.0 and not c.camera.varied
    w = world_summary(c.to_dict(), c.extends, c.inherited)
    assert w["kind"] == "partial" and w["from_base"] == []
    assert world_text(w).startswith("world: partial (extends none; 0 of 13 world keys from the base): mirror on, "
                                    "yaw 0-0 deg")
    (tmp_path / "sub").mkdir()
    q = _write(tmp_path / "sub", "child.toml", 'extends = "../bare.toml"\n[motions]\nstart_spread_m = 0.5\n')
    c2 = load_config(q)
    assert c2.name == "child" and c2.extends == ("../bare.toml",)       # the name is never inherited
    assert c2.motions.mirror and c2.motions.start_spread_m == 0.5 and c2.motions.yaw_range_deg == 0.0
    c3 = load_config(_write(tmp_path, "big.toml", 'extends = "full"\nname = "big"\n'))
    assert c3.extends == ("full", "default") and c3.subjects.count == 40 and c3.camera.width == 640
    assert c3.sha256() != load_config("full").sha256()                   # only the name differs
    assert {**c3.to_dict(), "name": "full"} == load_config("full").to_dict()


@pytest.mark.parametrize("text, expected", [
    ('extends = 3\n', r"x.toml: field 'extends': expected a packaged config name \['default', 'full', 'tiny'\]"),
    ('extends = "nosuch"\n', r"x.toml: field 'extends': expected a packaged config name .*, got 'nosuch'"),
    ('extends = "x.toml"\n', r"x.toml: field 'extends': expected a chain of at most 8 configs without a cycle"),
    ('extends = "base.toml"\n', r"base.toml: field 'seed': expected a non-negative integer, got -1"),
])
def test_bad_extends_is_a_config_error_naming_the_file(tmp_path, text, expected):
    _write(tmp_path, "base.toml", 'extends = "none"\nseed = -1\n')
    with pytest.raises(ConfigError, match=expected) as err:
        load_config(_write(tmp_path, "x.toml", text))
    assert "\n" not in str(err.value)


def test_manifest_and_inspect_show_the_world(tmp_path):
    """new_manifest records the resolved config, its bases and the world; inspect shows it, and derives it
    from the resolved config for a manifest that has no ``world``."""
    from datagen.dataset import manifest as mf
    from datagen.dataset.config import world_text
    from datagen.preview.dataset_view import _world

    c = load_config(_write(tmp_path, "m.toml", '[camera]\nring_probability = 0.0\n'))
    man = mf.new_manifest(c, {}, {}, [], {})
    assert man["config"] == c.to_dict() and man["config_sha256"] == c.sha256()
    assert man["config_origin"]["extends"] == ["default"] and "motions.mirror" in man["config_origin"]["inherited"]
    assert man["world"]["kind"] == "wide" and "camera.ring_probability" not in man["world"]["from_base"]
    assert _world(man) == man["world"]
    assert world_text(_world(man)).startswith("world: wide (extends default; 12 of 13 world keys from the base)")
    old = {k: v for k, v in man.items() if k not in ("world", "config_origin")}
    assert world_text(_world(old)).startswith("world: wide (extends not recorded): mirror on")
    assert _world({"tasks": []}) is None
    assert _world({"world": {"kind": 1}, "config": {}})["kind"] == "unknown"      # hand-edited: not trusted
    assert world_text(_world({"config": {"motions": {"mirror": False}}})).startswith(
        "world: narrow (extends not recorded): mirror off, yaw 0-? deg")
