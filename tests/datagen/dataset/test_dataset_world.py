"""The training world options: yaw / drift / start spread, mirrored copies, varied rigs, real mixed-size rigs.

Planning-level tests are fast (no rendering); the builds use pyrender on tiny configs with one frame per
sequence.
"""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from datagen.dataset import build as B
from datagen.dataset import rigs
from datagen.dataset.config import CONFIG_DIR, ConfigError, config_from_dict, load_config
from models.body.skeleton import H36M_NAMES

WORLD = """
[motions]
mirror = true
yaw_range_deg = 360.0
yaw_drift_deg_per_s = 10.0
start_spread_m = 1.0
[camera]
jitter_position_m = 0.3
jitter_height_m = 0.3
jitter_aim_deg = 3.0
jitter_focal = 0.1
ring_probability = 0.5
sizes = [[160, 120], [200, 150]]
"""


def _doc(extra: str = WORLD, **top) -> dict:
    """The tiny config with ``extra`` tables merged in (test-local TOML)."""
    import tomllib

    doc = tomllib.loads((CONFIG_DIR / "tiny.toml").read_text())
    for sec, tab in tomllib.loads(extra).items():
        doc.setdefault(sec, {}).update(tab) if isinstance(tab, dict) else doc.__setitem__(sec, tab)
    doc.update(top)
    return doc


def _cfg(extra: str = WORLD, **top):
    return config_from_dict(_doc(extra, **top), "world.toml")


# ------------------------------------------------------------------------------------- planning
def test_mirror_copies_stay_in_their_sources_split():
    tasks, split, seqs, _ = B.plan(_cfg())
    plain = [q for q in seqs if not q.endswith("_mirror")]
    assert len(seqs) == 2 * len(plain)
    for q in plain:
        assert seqs[f"{q}_mirror"]["split"] == seqs[q]["split"]
        assert seqs[f"{q}_mirror"]["mirror"] is True
    for k in ("train", "val", "test"):
        assert all((q.removesuffix("_mirror") in split[k]["sequences"]) for q in split[k]["sequences"])
    assert {t["sequence"] for t in tasks} == {q for k in split for q in split[k]["sequences"]}
    off, _, seqs0, _ = B.plan(_cfg(""))
    assert not any(q.endswith("_mirror") for q in seqs0)


def test_builtin_split_trains_on_every_kind_of_motion():
    from datagen.dataset.manifest import split_sequences
    from datagen.mocap.motions import BUILTIN, FAMILY

    fractions = {"train": 0.5, "val": 0.25, "test": 0.25}
    for seed in range(12):
        sp = split_sequences(list(BUILTIN), fractions, seed, families=FAMILY)
        assert sorted(sp) == sorted(BUILTIN)
        assert [list(sp.values()).count(k) for k in ("train", "val", "test")] == [10, 5, 5], seed
        assert {FAMILY[q] for q, k in sp.items() if k == "train"} == set(FAMILY.values()), seed
        assert sp == split_sequences(list(BUILTIN), fractions, seed, families=FAMILY)
    # the plan uses it for the built-in library, mirrors following their sources
    _, split, seqs, _ = B.plan(_cfg())
    assert {seqs[q]["family"] for q in split["train"]["sequences"]} == set(FAMILY.values())
    # without families the split is the plain seeded cut, unchanged (BVH datasets keep their splits)
    plain = split_sequences(list(BUILTIN), fractions, 0)
    assert sorted(q for q, k in plain.items() if k == "test") == ["jog", "jog_diagonal", "jump", "run", "squat"]
    with pytest.raises(ValueError, match="no family"):
        split_sequences(["a", "b"], fractions, 0, families={"a": "x"})


def test_yaw_covers_the_circle_and_is_reproducible():
    c = _cfg()
    yaws = np.array([B.world_params(c, s, f"seq{i}")["yaw_deg"] for s in range(3) for i in range(40)])
    assert yaws.min() >= 0 and yaws.max() < 360
    hist = np.histogram(yaws, bins=8, range=(0, 360))[0]
    assert hist.min() >= 5, hist  # every 45-degree sector is used
    assert B.world_params(c, 1, "seq3") == B.world_params(_cfg(), 1, "seq3")
    w = B.world_params(c, 0, "seq0")
    assert abs(w["yaw_drift_deg_per_s"]) <= 10.0 and all(abs(o) <= 1.0 for o in w["offset_m"])
    off = _cfg("")
    assert B.world_params(off, 1, "seq3") == {"yaw_deg": 0.0, "yaw_drift_deg_per_s": 0.0, "offset_m": [0.0, 0.0]}


def test_place_applies_yaw_drift_and_mirror():
    from datagen.mocap.motions import make_motion

    c = _cfg()
    m = make_motion("walk", 30, 30.0)
    w = {"yaw_deg": 90.0, "yaw_drift_deg_per_s": 30.0, "offset_m": [0.5, -0.2]}
    p = B.place(c, m, {"mirror": False}, w)
    # frame 0 root stays (plus offset); the root rotation turned by 90 deg, then 30 deg/s more
    assert np.allclose(p.root_position[0], m.root_position[0] + [0.5, -0.2, 0.0])
    from models.body.rotations import yaw_matrix

    for f in (0, 29):
        Q = yaw_matrix(np.radians(90.0 + 30.0 * f / 30.0))
        assert np.allclose(p.rotations[f, 0], Q @ m.rotations[f, 0], atol=1e-9)
        assert np.allclose(p.rotations[f, 1:], m.rotations[f, 1:])
    mm = B.place(c, m, {"mirror": True}, {"yaw_deg": 0.0, "yaw_drift_deg_per_s": 0.0, "offset_m": [0.0, 0.0]})
    assert np.allclose(mm.root_position[:, 0], -m.root_position[:, 0])


def test_frames_per_sequence_evens_out_long_and_short_trials():
    c = _cfg("[motions]\nframes_per_sequence = 3\n")
    for n in (40, 400, 4000):
        strides = [B.sequence_stride(c, n, s, 1) for s in range(4)]
        counts = [len(range(ph, n, st)) for st, ph in strides]
        assert all(3 <= k <= 4 for k in counts), (n, counts)
        if n >= 400:  # subjects start at different phases: they see different frames
            assert len({ph for _, ph in strides}) == 4
    assert B.sequence_stride(_cfg(""), 400, 2, 4) == (4, 0)


def test_varied_rigs_differ_per_sequence_reproducibly_and_see_the_volume():
    c = _cfg()
    box = rigs.capture_box(c, B.WRAP_M)
    rigs_seen = {}
    for q in ("a", "b", "c", "d", "e", "f"):
        cams = B.task_cameras(c, 0, q)
        again = B.task_cameras(_cfg(), 0, q)
        assert [x.to_dict() for x in cams] == [x.to_dict() for x in again]
        assert 3 <= len(cams) <= 8
        for cam in cams:
            assert cam.size in ((160, 120), (200, 150))
            uv = np.asarray(cam.project(box))
            u, v = uv[:, 0], uv[:, 1]
            assert np.all((u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)), cam
        rigs_seen[q] = rigs.rig_json(cams)
    assert len(set(rigs_seen.values())) == len(rigs_seen)
    assert len({len(json.loads(r)["cameras"]) for r in rigs_seen.values()}) > 1  # rings and jittered base
    assert rigs.mask_canvas(c, rigs.base_rig(c)) == (8, 150, 200)
    plain = _cfg("")
    assert [x.to_dict() for x in B.task_cameras(plain, 0, "a")] == [x.to_dict() for x in rigs.base_rig(plain)]
    assert rigs.mask_canvas(plain, rigs.base_rig(plain)) is None


def test_real_mixed_size_rig_is_accepted():
    from models.offline.paths import shared_root

    if not (shared_root() / "cameras").is_dir():
        pytest.skip("no shared cameras folder")
    c = _cfg("", camera={"rig": "h36m"})
    base = B._cameras(c)
    assert {cam.size for cam in base} == {(1000, 1000), (1000, 1002)}
    assert rigs.mask_canvas(c, base) == (4, 1002, 1000)


@pytest.mark.parametrize("field,value", [
    ("motions.yaw_range_deg", 400.0), ("motions.yaw_drift_deg_per_s", -1.0), ("motions.start_spread_m", float("nan")),
    ("motions.mirror", 1), ("motions.frames_per_sequence", -2), ("camera.jitter_focal", 2.0),
    ("camera.ring_probability", 1.5), ("camera.ring_cameras", [8, 3]), ("camera.ring_cameras", [3.5, 8]),
    ("camera.ring_radius_m", [3.0]), ("camera.sizes", [[320, 240, 3]]), ("camera.sizes", [[8, 8]]),
])
def test_world_options_are_validated(field, value):
    sec, key = field.split(".")
    doc = _doc("")
    doc[sec][key] = value
    with pytest.raises(ConfigError) as e:
        config_from_dict(doc, "bad.toml")
    msg = str(e.value)
    assert "bad.toml" in msg and key in msg and "\n" not in msg


def test_packaged_configs_switch_the_world_on():
    for name in ("default", "full"):
        c = load_config(name)
        assert c.motions.mirror and c.motions.yaw_range_deg == 360.0 and c.motions.start_spread_m > 0
        assert c.camera.varied and c.camera.ring_probability > 0
    t = load_config("tiny")
    assert not t.motions.mirror and not t.camera.varied


def test_a_config_that_omits_the_world_gets_the_default_one(tmp_path):
    """Omitting the world keys used to mean "off"; now they come from default.toml (unless extends = "none")."""
    from datagen.dataset.config import WORLD_KEYS

    p = tmp_path / "own.toml"
    p.write_text('[motions]\nsource = "builtin"\n')
    own, default = load_config(p), load_config("default")
    for key in WORLD_KEYS:
        sec, name = key.split(".")
        assert getattr(getattr(own, sec), name) == getattr(getattr(default, sec), name), key
    p.write_text('extends = "none"\n[motions]\nsource = "builtin"\n')
    assert not load_config(p).motions.mirror and not load_config(p).camera.varied


# ------------------------------------------------------------------------------------- builds
def _mirror_joints(j: np.ndarray) -> np.ndarray:
    swap = [H36M_NAMES.index(n.replace("left", "#").replace("right", "left").replace("#", "right"))
            for n in H36M_NAMES]
    return j[..., swap, :] * np.array([-1.0, 1.0, 1.0])


def _shards(folder: Path) -> dict:
    m = json.loads((folder / "manifest.json").read_text())
    out = {}
    for t in m["tasks"]:
        with h5py.File(folder / t["file"], "r") as h:
            out[(t["subject"], t["sequence"])] = {
                "world": json.loads(h.attrs["world"]), "cameras": json.loads(h.attrs["cameras"]),
                "orientation": h["frames/orientation"][:], "joints": h["frames/joints"][:],
                "frame": h["frames/frame"][:], "masks": h["silhouettes/masks"].shape}
    return out


SMALL = """
renderer = "pyrender"
store_silhouettes = true
[motions]
builtin_seconds = 0.2
frame_stride = 6
frames_per_task = 3
"""


def _small(tmp_path, body_model_dir, world: str, name: str) -> Path:
    import tomllib

    doc = _doc(SMALL)
    for sec, tab in tomllib.loads(world).items():
        doc.setdefault(sec, {}).update(tab)
    doc["body_model"] = str(body_model_dir)
    doc["name"] = name
    lines = []
    for k, v in doc.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {json.dumps(v)}")
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {_toml(vv)}" for kk, vv in v.items()]
    p = tmp_path / f"{name}.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    return json.dumps(v)


@pytest.mark.slow
def test_world_build_spreads_yaw_varies_rigs_and_reproduces(tmp_path, body_model_dir):
    cfg = load_config(_small(tmp_path, body_model_dir, WORLD, "world"))
    B.build(cfg, out=tmp_path / "a", progress=False, workers=2)
    B.build(cfg, out=tmp_path / "b", progress=False, workers=1)
    sa = _shards(tmp_path / "a")
    yaws = np.degrees([v["orientation"][0, 2] for k, v in sa.items()]) % 360
    gaps = np.diff(np.sort(np.r_[yaws, yaws.min() + 360]))
    assert len(yaws) >= 30 and gaps.max() < 60, np.sort(yaws)  # the circle is covered
    assert len({json.dumps(v["cameras"]) for v in sa.values()}) == len(sa)  # a rig per (subject, sequence)
    assert {v["masks"][1:] for v in sa.values()} == {(8, 150, 25)}  # padded to one canvas
    assert any(k[1].endswith("_mirror") for k in sa)
    for d in ("shards",):  # same config + seed = same bytes, whatever the worker count
        fa = sorted((tmp_path / "a" / d).glob("*.h5"))
        assert fa and all(p.read_bytes() == (tmp_path / "b" / d / p.name).read_bytes() for p in fa)
    assert (tmp_path / "a" / "dataset.h5").read_bytes() == (tmp_path / "b" / "dataset.h5").read_bytes()


@pytest.mark.slow
def test_mirrored_sequences_have_mirrored_joints(tmp_path, body_model_dir):
    cfg = load_config(_small(tmp_path, body_model_dir, "[motions]\nmirror = true\n", "mirror"))
    B.build(cfg, out=tmp_path / "m", progress=False)
    s = _shards(tmp_path / "m")
    pairs = [(k, (k[0], k[1] + "_mirror")) for k in s if not k[1].endswith("_mirror")]
    assert len(pairs) >= 10
    errs = []
    for a, b in pairs:
        assert np.array_equal(s[a]["frame"], s[b]["frame"])
        ja, jb = s[a]["joints"].astype(np.float64), s[b]["joints"].astype(np.float64)
        errs.append(np.abs(_mirror_joints(ja) - jb).max())
        assert s[b]["world"]["mirror"] and not s[a]["world"]["mirror"]
    # the rest skeleton is left/right symmetric up to the body model's small asymmetry
    assert max(errs) < 0.02, errs


@pytest.mark.slow
def test_mixed_size_real_rig_generates(tmp_path, body_model_dir):
    from models.offline.paths import shared_root

    if not (shared_root() / "cameras").is_dir():
        pytest.skip("no shared cameras folder")
    world = '[subjects]\ncount = 1\nsplit = { train = 1, val = 0, test = 0 }\n' \
            '[motions]\nsequence_split = { train = 1.0, val = 0.0, test = 0.0 }\nmax_frames_per_sequence = 1\n' \
            '[camera]\nrig = "h36m"\n'
    cfg = load_config(_small(tmp_path, body_model_dir, world, "h36m"))
    r = B.build(cfg, out=tmp_path / "h", progress=False)
    assert r["frames"] == 20
    s = _shards(tmp_path / "h")
    sizes = {(c["width"], c["height"]) for v in s.values() for c in v["cameras"]["cameras"]}
    assert sizes == {(1000, 1000), (1000, 1002)}
    assert {v["masks"][1:] for v in s.values()} == {(4, 1002, 125)}
