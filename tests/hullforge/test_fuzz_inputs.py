"""Property-based attacks (hypothesis) on the input edges: BVH files, rig JSON, dataset config TOML.

The property, everywhere: any input either loads into something valid or raises the project's error
(``models.errors.HullforgeError``, a ``ValueError``) with a one-line message; never another exception,
never a hang (each example runs under a SIGALRM guard). Examples are derandomised (same cases every run,
no example database written) and few enough that the module runs in seconds.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datagen.dataset.config import CONFIG_DIR, LIMITS, ConfigError, config_from_dict, load_config
from datagen.mocap import bvh
from models.errors import HullforgeError
from models.hull.camera import MAX_IMAGE_SIDE_PX, load_rig
from models.offline.camera_rigs import default_rig
from tests import shared_paths
from tests.datagen.mocap.test_bvh import tiny_bvh

FUZZ = settings(max_examples=120, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
EXAMPLE_SECONDS = 10          # far above any example's time, even on a loaded machine: a hang fails fast
REAL_BVH = shared_paths.VENDORED / "mocap" / "cmu" / "mb_converted_from_amc" / "02_02.bvh"


@contextlib.contextmanager
def no_hang(seconds: int = EXAMPLE_SECONDS):
    def alarm(signum, frame):
        raise TimeoutError(f"example took more than {seconds} s (a hang?)")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _one_line(exc: BaseException) -> None:
    assert isinstance(exc, HullforgeError), f"{type(exc).__name__}: {exc}"
    assert str(exc) and "\n" not in str(exc), repr(str(exc))


# ------------------------------------------------------------------------------------------ BVH
def _real_head(n_frames: int = 4) -> str:
    """The vendored CMU 02_02 file cut to its first frames (every kept byte the file's)."""
    text = REAL_BVH.read_text()
    head, _, rest = text.partition("Frame Time:")
    ft_line, _, frames = rest.partition("\n")
    rows = [r for r in frames.splitlines() if r.strip()][:n_frames]
    head = head.replace(head[head.index("Frames:"):], f"Frames: {n_frames}\n")
    return head + "Frame Time:" + ft_line + "\n" + "\n".join(rows) + "\n"


BASES = [tiny_bvh([[0] * 12, [1.5] * 12, [-30] * 12]), _real_head()]
TOKENS = ["{", "}", "End Site", "JOINT X", "JOINT Hips", "ROOT R", "OFFSET 1 2 3", "OFFSET 0 0 0",
          "CHANNELS 3 Xrotation Yrotation Zrotation", "CHANNELS 6 Xposition Yposition Zposition Zrotation "
          "Yrotation Xrotation", "CHANNELS 2 Xrotation Xrotation", "MOTION", "HIERARCHY", "Frames: 3",
          "Frames: -5", "Frame Time: 0.01", "Frame Time: 1e-300", "1 2 3", "", "\ufeff", "\x00"]
NUMBERS = ["nan", "inf", "-inf", "1e308", "1e-300", "-0", "0", "1e6", "1e7", "-5", "abc", "0x10", "1_0",
           "9" * 400, "1e", "--1", "+.5"]


@st.composite
def mutated_bvh(draw) -> str:
    lines = draw(st.sampled_from(BASES)).splitlines()
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["delete", "duplicate", "swap", "insert", "number", "truncate", "flip"]))
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "insert":
            lines.insert(i, draw(st.sampled_from(TOKENS)))
        elif op == "number":
            toks = lines[i].split()
            if toks:
                k = draw(st.integers(0, len(toks) - 1))
                toks[k] = draw(st.one_of(st.sampled_from(NUMBERS), st.floats().map(repr),
                                         st.integers(-10 ** 30, 10 ** 30).map(str)))
                lines[i] = " ".join(toks)
        elif op == "truncate":
            lines = lines[:i]
        else:
            s = lines[i]
            if s:
                k = draw(st.integers(0, len(s) - 1))
                lines[i] = s[:k] + draw(st.characters()) + s[k + 1:]
    sep = draw(st.sampled_from(["\n", "\r\n"]))
    return draw(st.sampled_from(["", "\ufeff"])) + sep.join(lines) + draw(st.sampled_from(["", sep]))


def _check_motion(m: bvh.BvhMotion) -> None:
    J = len(m.joints)
    assert J >= 1 and len(set(m.joints)) == J
    assert m.parents[0] == -1 and all(0 <= p < j for j, p in enumerate(m.parents) if j)
    n_ch = sum(len(c) for c in m.channels)
    assert m.frames.shape == (m.n_frames, n_ch) and m.n_frames >= 1
    assert np.all(np.isfinite(m.frames)) and np.abs(m.frames).max(initial=0) <= bvh.MAX_ABS_VALUE
    assert np.all(np.isfinite(m.offsets)) and bvh.MIN_FRAME_TIME <= m.frame_time <= bvh.MAX_FRAME_TIME
    for names in m.channels:
        assert len(set(names)) == len(names)
    G, P = m.forward_kinematics()
    assert np.all(np.isfinite(G)) and np.all(np.isfinite(P))


def _load_text(text: str, max_frames=None):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.bvh"
        p.write_text(text, encoding="utf-8", errors="surrogatepass")
        return bvh.load_bvh(p, max_frames=max_frames)


@FUZZ
@given(text=mutated_bvh(), max_frames=st.sampled_from([None, 1, 2]))
def test_bvh_mutations_parse_or_bvherror(text, max_frames):
    with no_hang():
        try:
            m = _load_text(text, max_frames)
        except bvh.BvhError as exc:
            _one_line(exc)
            assert "fuzz.bvh" in str(exc)
            return
    _check_motion(m)


@FUZZ
@given(data=st.binary(max_size=2000))
def test_bvh_random_bytes(data):
    with no_hang(), tempfile.TemporaryDirectory() as d:
        p = Path(d) / "b.bvh"
        p.write_bytes(data)
        try:
            _check_motion(bvh.load_bvh(p))
        except bvh.BvhError as exc:
            _one_line(exc)


@pytest.fixture(scope="module")
def rest(base_skeleton):
    return base_skeleton


@settings(FUZZ, max_examples=40)
@given(text=mutated_bvh())
def test_parsed_bvh_retargets_or_value_error(rest, text):
    """What the parser accepts, the dataset build can retarget or skip (a ValueError, never a crash)."""
    from datagen.mocap import retarget as rt

    with no_hang():
        try:
            m = _load_text(text)
        except bvh.BvhError:
            return
        try:
            r = rt.retarget(m, *rest)
        except ValueError:
            return
    assert np.all(np.isfinite(r.rotations)) and np.all(np.isfinite(r.root_position))


# ------------------------------------------------------------------------------------------ rig JSON
JSON_JUNK = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10 ** 400, 10 ** 400), st.floats(), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)
NUMBER = st.one_of(st.floats(), st.integers(-10 ** 30, 10 ** 30), st.sampled_from([0.0, 1e-300, 1e6, -1.0]))
CAMERA_KEYS = ["name", "K", "R", "t", "dist", "width", "height", "extra"]


@st.composite
def mutated_rig(draw) -> dict:
    cams = [c.to_dict() for c in default_rig()]
    doc = {"format": "hullforge-rig/1", "cameras": cams}
    for _ in range(draw(st.integers(1, 3))):
        cam = cams[draw(st.integers(0, len(cams) - 1))]
        key = draw(st.sampled_from(CAMERA_KEYS))
        op = draw(st.sampled_from(["junk", "number", "delete", "element", "scale", "top"]))
        if op in ("element", "scale") and not isinstance(cam.get(key), list):
            op = "number"
        if op == "junk":
            cam[key] = draw(JSON_JUNK)
        elif op == "delete":
            cam.pop(key, None)
        elif op == "number":
            cam[key] = draw(NUMBER)
        elif op == "element" and key in ("K", "R", "t", "dist") and key in cam:
            with contextlib.suppress(ValueError, TypeError, OverflowError):
                flat = np.array(cam[key], dtype=float)
                if flat.size:
                    flat.ravel()[draw(st.integers(0, flat.size - 1))] = draw(st.floats())
                    cam[key] = flat.tolist()
        elif op == "scale" and key in ("K", "R", "t", "dist") and key in cam:
            with contextlib.suppress(ValueError, TypeError, OverflowError):
                cam[key] = (np.array(cam[key], dtype=float) * draw(st.floats(-1e8, 1e8))).tolist()
        elif op == "top":
            doc[draw(st.sampled_from(["format", "cameras", "x"]))] = draw(JSON_JUNK)
    return doc


def _check_cameras(cams) -> None:
    assert cams and len({c.name for c in cams}) == len(cams)
    for c in cams:
        for a in (c.K, c.R, c.t, c.dist):
            assert np.all(np.isfinite(a))
        np.testing.assert_allclose(c.R @ c.R.T, np.eye(3), atol=1e-4)
        assert abs(np.linalg.det(c.R) - 1) < 1e-4 and c.K[0, 0] > 0 and c.K[1, 1] > 0
        assert 0 < c.width <= MAX_IMAGE_SIDE_PX and 0 < c.height <= MAX_IMAGE_SIDE_PX
        with np.errstate(all="ignore"):
            uv = c.project(np.array([[0.0, 0.0, 1.0], [0.5, 0.3, 1.2]]))
        assert uv.shape == (2, 2)


@FUZZ
@given(doc=mutated_rig())
def test_rig_json_loads_or_rig_error(doc):
    with no_hang(), tempfile.TemporaryDirectory() as d:
        p = Path(d) / "rig.json"
        p.write_text(json.dumps(doc))            # Python's json writes NaN / Infinity: attackers can too
        try:
            cams = load_rig(p)
        except HullforgeError as exc:
            _one_line(exc)
            assert str(p) in str(exc)
            return
    _check_cameras(cams)


@FUZZ
@given(data=st.binary(max_size=1000))
def test_rig_random_bytes(data):
    with no_hang(), tempfile.TemporaryDirectory() as d:
        p = Path(d) / "rig.json"
        p.write_bytes(data)
        try:
            _check_cameras(load_rig(p))
        except HullforgeError as exc:
            _one_line(exc)


# ------------------------------------------------------------------------------------------ config TOML
TINY = tomllib.loads((CONFIG_DIR / "tiny.toml").read_text())
DEFAULT = tomllib.loads((CONFIG_DIR / "default.toml").read_text())
TOML_VALUE = st.recursive(
    st.one_of(st.booleans(), st.integers(-2 ** 63, 2 ** 63 - 1), st.floats(), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)
TOML_NUMBER = st.one_of(st.integers(-2 ** 63, 2 ** 63 - 1), st.floats(),
                        st.sampled_from([0, 1, -1, 2.5, 10 ** 9, 1e9, float("inf"), float("nan")]))


def _leaves(d, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, prefix + (k,))
        yield prefix + (k,)


@st.composite
def mutated_config(draw) -> dict:
    doc = json.loads(json.dumps(draw(st.sampled_from([TINY, DEFAULT]))))
    keys = sorted(set(_leaves(doc)) | {(k,) for k in ("noise", "descriptors", "jobs")} |
                  {tuple(k.split(".")) for k in LIMITS})
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(keys))
        node = doc
        for k in key[:-1]:
            node = node.setdefault(k, {}) if isinstance(node.get(k, {}), dict) else {}
        op = draw(st.sampled_from(["number", "value", "delete"]))
        if op == "delete":
            node.pop(key[-1], None)
        else:
            node[key[-1]] = draw(TOML_NUMBER if op == "number" else TOML_VALUE)
    return doc


def _check_config(c) -> None:
    d = c.to_dict()
    text = json.dumps(d, allow_nan=False)            # finite, JSON-able: the manifest can hold it
    assert json.loads(text) == json.loads(json.dumps(d))
    assert len(c.sha256()) == 64
    for name, (lo, hi) in LIMITS.items():
        sec, _, key = name.partition(".")
        v = getattr(getattr(c, sec), key) if key else getattr(c, sec)
        vals = np.ravel(np.asarray(v, dtype=float))
        assert np.all((vals >= lo) & (vals <= hi)), (name, v)
    assert sum(c.subjects.split.values()) == c.subjects.count
    assert not any(isinstance(x, float) and not math.isfinite(x) for x in np.ravel(c.carve.bounds))


@FUZZ
@given(doc=mutated_config())
def test_config_loads_or_config_error(doc):
    with no_hang():
        try:
            c = config_from_dict(doc, "fuzz.toml")
        except ConfigError as exc:
            _one_line(exc)
            assert "fuzz.toml" in str(exc)
            return
    _check_config(c)


@FUZZ
@given(data=st.binary(max_size=600), base=st.booleans())
def test_config_random_bytes(data, base):
    raw = (CONFIG_DIR / "tiny.toml").read_bytes()
    if base and data:                                  # splice the junk into a real config
        k = data[0] * len(raw) // 256
        data = raw[:k] + data[1:] + raw[k:]
    with no_hang(), tempfile.TemporaryDirectory() as d:
        p = Path(d) / "c.toml"
        p.write_bytes(data)
        try:
            _check_config(load_config(p))
        except ConfigError as exc:
            _one_line(exc)


def test_deeply_nested_json_gives_the_file_s_own_error(tmp_path):
    """json.loads raises RecursionError, not ValueError, on deep nesting: every JSON reader turns it into its
    one-line error naming the file, like any other malformed JSON."""
    from datagen.dataset.manifest import read_manifest
    from models.fit.skeleton_fit import JointLimitsError, load_joint_limits
    from models.hull.silhouettes import MaskError, parse_camera_map
    from models.offline import folder_lock
    from models.offline.dataset_format import DatasetError

    deep = "[" * 100_000 + "]" * 100_000
    (tmp_path / "manifest.json").write_text(deep)
    with pytest.raises(DatasetError, match="manifest.json: not valid JSON"):
        read_manifest(tmp_path)
    from training.reader import open_dataset
    with pytest.raises(DatasetError, match="manifest.json: not valid JSON"):
        open_dataset(tmp_path)
    (tmp_path / "map.json").write_text(deep)
    with pytest.raises(MaskError, match="map.json: cannot read the camera map"):
        parse_camera_map(str(tmp_path / "map.json"))
    with pytest.raises(JointLimitsError, match="map.json: cannot read joint limits"):
        load_joint_limits(tmp_path / "map.json")
    assert folder_lock._holder(deep) == folder_lock._holder("[1]") == "an unknown holder"


@pytest.mark.parametrize("seed", [2**63, 2**64 - 1, 10**30])
def test_a_seed_beyond_64_bits_is_refused(tmp_path, seed):
    """tomllib reads integers of any size; a seed past LIMITS used to pass and fail deep inside a build."""
    p = tmp_path / "c.toml"
    p.write_text((CONFIG_DIR / "tiny.toml").read_text().replace("seed = 7", f"seed = {seed}"))
    with pytest.raises(ConfigError, match=r"c.toml: field 'seed': expected a value in \[0, 9.22337e\+18\]"):
        load_config(p)
    assert load_config(CONFIG_DIR / "tiny.toml").seed == 7


def test_a_rig_field_given_twice_is_refused_not_last_one_wins(tmp_path):
    from models.hull.camera import RigError, save_rig

    path = save_rig(tmp_path / "rig.json", default_rig(64, 48, f=50.0))
    text = path.read_text()
    assert load_rig(path)
    (tmp_path / "dup.json").write_text(text.replace('"width": 64', '"width": 64, "width": 640', 1))
    with pytest.raises(RigError, match=r"dup.json: field 'width' appears twice in one object"):
        load_rig(tmp_path / "dup.json")


# ------------------------------------------------------------------------------------------ bundles
@pytest.fixture(scope="module")
def small_bundle(tmp_path_factory):
    from models.offline.bundle import pack
    from models.store import artifacts

    tmp = tmp_path_factory.mktemp("bundle")
    artifacts.save({"a": list(range(300))}, "pose_runtime", tmp / "store")
    artifacts.save({"b": 1}, "other_settings", tmp / "store")
    return Path(pack(tmp / "b.tar", None, tmp / "store")["path"]).read_bytes()


def _disk_bytes(root: Path) -> int:
    return sum(p.lstat().st_size for p in root.rglob("*") if p.is_file()) if root.exists() else 0


@settings(FUZZ, max_examples=80)
@given(edits=st.lists(st.tuples(st.integers(0, 6 * 512 - 1), st.integers(0, 255)), min_size=1, max_size=8))
def test_bundle_header_mutations_unpack_or_bundle_error_within_the_file_size(small_bundle, edits):
    """Bytes of the first members' headers and PAX records (PAX records carry no checksum) changed: the
    unpack either succeeds or raises one line; never writes more than the bundle holds, never leaves its
    staging folder."""
    from models.offline.bundle import unpack

    data = bytearray(small_bundle)
    for pos, value in edits:
        data[pos] = value
    with no_hang(), tempfile.TemporaryDirectory() as d:
        b, root = Path(d) / "b.tar", Path(d) / "root"
        b.write_bytes(bytes(data))
        try:
            rows = unpack(b, root)
            assert rows
        except HullforgeError as exc:
            _one_line(exc)
        assert _disk_bytes(root) <= len(data)
        assert not list(root.glob(".unpack-*")) if root.exists() else True
