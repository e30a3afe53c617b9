"""Dataset configuration: plain dataclasses loaded from TOML and validated once, here, at the edge.

A config names everything that decides a dataset's bytes (subjects, motions, cameras, carving, noise,
descriptors, renderer, seed); inner code trusts it. Errors name the file, the field and what was
expected. ``load_config("default")`` reads the packaged ``datagen/dataset/configs/default.toml``; any other
argument is a path. ``to_dict`` is the canonical resolved form stored in the manifest (its sha256 is
the dataset id), so two configs that resolve to the same dict make the same dataset.

A config extends another (top-level ``extends``): a key it omits takes the base's value. Without
``extends`` the base is the packaged ``default``, so a user's small config (a name, a subject count, a
rig) gets the wide training world that ``default.toml`` switches on (mirror, yaw, drift, start spread,
jittered and ring rigs) rather than the dataclass defaults, where every one of those is off and the
models would learn a narrow world nobody asked for. ``extends = "none"`` is the way to say "only what I
write, the rest at the field defaults" (the packaged ``default`` and ``tiny`` do so: the root of the
chain, and a test fixture whose bytes must not follow changes to the default); ``extends = "full"`` or
a path (relative to the config's folder) layers on another config. Implicit-default was chosen over
requiring ``extends``: a required key would fail every existing small config, and an optional one that
defaults to "none" leaves the silent narrow world in place. Which world applied, and which keys came
from the base, are recorded beside the config (``world_summary``, in the manifest and ``dataset inspect``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from datagen.frame.noise import NoiseConfig
from datagen.render.registry import BACKENDS
from models.descriptors.shape_context import DescriptorConfig
from models.errors import HullforgeError
from models.offline.paths import shared_root

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
SPLITS = ("train", "val", "test")
RENDERERS = tuple(BACKENDS)


class ConfigError(HullforgeError):
    """A config value is missing or wrong: the message names file, field and what was expected."""

    def __init__(self, path, fieldname: str, expected: str, got=None):
        self.path, self.field = str(path), fieldname
        tail = "" if got is None else f", got {got!r}"
        super().__init__(f"dataset config {path}: field '{fieldname}': expected {expected}{tail}")


@dataclass(frozen=True)
class SubjectsConfig:
    """count subjects; split = how many go to train/val/test, assigned in id order (0.. train first)."""

    count: int = 6
    split: dict = field(default_factory=lambda: {"train": 4, "val": 1, "test": 1})
    shape_bound: float = 1.5  # coefficients uniform in [-bound sigma, +bound sigma] (the paper)


@dataclass(frozen=True)
class MotionsConfig:
    """source: "auto" (CMU BVH under the shared folder if present, else built-in), "builtin", or a folder.

    fps: rate motions are resampled to; frame_stride: keep every n-th resampled frame;
    frames_per_task: kept frames per task (one shard); max_frames_per_sequence: cap on resampled
    frames per sequence (0 = all); builtin_seconds: length of each built-in motion;
    builtin_frame_stride: stride used instead when the source resolves to the built-in library;
    sequence_split: fractions of the (seeded, shuffled) sequences per split.
    frames_per_sequence: when > 0, each sequence keeps about this many frames spread over its (capped)
    length: its stride is max(stride, length // frames_per_sequence), and each subject starts at its own
    phase within the stride (long and short trials weigh alike; subjects see different frames);
    mirror: also generate each sequence's left/right mirror image, ``<seq>_mirror``, in its source's split;
    yaw_range_deg: each (subject, sequence) is turned about +Z by a yaw uniform in [0, yaw_range_deg);
    yaw_drift_deg_per_s: plus a slow turn at a rate uniform in [-d, +d] deg/s along the sequence;
    start_spread_m: and moved by an offset uniform in [-s, s]^2 metres (then wrapped into the volume).
    """

    source: str = "auto"
    fps: float = 30.0
    frame_stride: int = 1
    frames_per_task: int = 20
    max_frames_per_sequence: int = 0
    builtin_seconds: float = 2.0
    builtin_frame_stride: int = 0  # stride for the built-in library (0 = frame_stride): it is shorter than CMU
    sequence_split: dict = field(default_factory=lambda: {"train": 0.6, "val": 0.2, "test": 0.2})
    frames_per_sequence: int = 0
    builtin_frames_per_sequence: int = 0  # instead, for the built-in library (0 = frames_per_sequence)
    mirror: bool = False
    yaw_range_deg: float = 0.0
    yaw_drift_deg_per_s: float = 0.0
    start_spread_m: float = 0.0


@dataclass(frozen=True)
class CameraConfig:
    """rig: "default" (HumanEva-like ring, f scaled with width) or a name/path for ``load_any``; width and
    height apply to "default" only (a real rig keeps its own, mixed sizes included).

    Varied rigs, drawn per (subject, sequence) from the task seed (``datagen.dataset.rigs``):
    ring_probability: chance of a ring rig of ring_cameras [min, max] cameras at ring_radius_m and
    ring_height_m [min, max] (each camera its own height) aimed near the volume's centre, image size one of
    ``sizes`` ([[w, h], ...]; empty = width x height); otherwise the base rig, jittered: each camera's
    centre by jitter_position_m horizontally and jitter_height_m vertically, its aim by up to
    jitter_aim_deg, its focal length by a factor in [1 - jitter_focal, 1 + jitter_focal]. A varied camera's
    focal length is lowered where needed so the whole capture volume stays in its image.
    """

    rig: str = "default"
    width: int = 640
    height: int = 480
    jitter_position_m: float = 0.0
    jitter_height_m: float = 0.0
    jitter_aim_deg: float = 0.0
    jitter_focal: float = 0.0
    ring_probability: float = 0.0
    ring_cameras: tuple = (3, 8)
    ring_radius_m: tuple = (3.0, 5.0)
    ring_height_m: tuple = (0.8, 2.8)
    sizes: tuple = ()

    @property
    def varied(self) -> bool:
        return bool(self.ring_probability or self.jitter_position_m or self.jitter_height_m
                    or self.jitter_aim_deg or self.jitter_focal)


@dataclass(frozen=True)
class CarveConfig:
    """voxel_size metres; bounds = [[x0, y0, z0], [x1, y1, z1]] metres, world (the capture volume)."""

    voxel_size: float = 0.015
    bounds: tuple = ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.3))


@dataclass(frozen=True)
class JobsConfig:
    """workers: local processes; tasks_per_worker: recycle a worker process after this many tasks."""

    workers: int = 2
    tasks_per_worker: int = 25


@dataclass(frozen=True)
class DatasetConfig:
    name: str
    seed: int = 0
    renderer: str = "blender"
    store_silhouettes: bool = False
    body_model: str = ""  # "" = latest under the artifacts root (built if missing)
    subjects: SubjectsConfig = field(default_factory=SubjectsConfig)
    motions: MotionsConfig = field(default_factory=MotionsConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    carve: CarveConfig = field(default_factory=CarveConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    jobs: JobsConfig = field(default_factory=JobsConfig)
    source_path: str = ""  # where it was read from (not part of the identity)
    extends: tuple = ()    # the bases applied, nearest first ("default", ...); () = none (not identity)
    inherited: tuple = ()  # dotted keys whose values came from a base, sorted (not identity)

    def to_dict(self) -> dict:
        """Canonical JSON-able dict (the manifest's ``config``); excludes ``source_path``, ``extends``,
        ``inherited`` and ``jobs``, which do not change any byte of the data."""
        d = asdict(self)
        for key in ("source_path", "extends", "inherited", "jobs"):
            d.pop(key)
        d["carve"]["bounds"] = [list(map(float, b)) for b in self.carve.bounds]
        d["noise"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["noise"].items()}
        d["camera"] = {k: json.loads(json.dumps(v)) for k, v in d["camera"].items()}  # tuples as lists
        return d

    def sha256(self) -> str:
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def dataset_id(self) -> str:
        """``name-<config sha256[:12]>``, plus ``-builtin`` where ``source = "auto"`` found no BVH folder: the
        same config then makes other data (a fresh clone's default is not the CMU default), and the id is
        what model cards and reports name."""
        tag = "-builtin" if self.motions.source == "auto" and self.resolved_motion_source() == "builtin" else ""
        return f"{self.name}-{self.sha256()[:12]}{tag}"

    def subject_split(self, subject: int) -> str:
        s = self.subjects.split
        if subject < s["train"]:
            return "train"
        return "val" if subject < s["train"] + s["val"] else "test"

    def frame_stride(self) -> int:
        """The stride that applies to the resolved motion source."""
        m = self.motions
        builtin = self.resolved_motion_source() == "builtin"
        return m.builtin_frame_stride if builtin and m.builtin_frame_stride else m.frame_stride

    def frames_per_sequence(self) -> int:
        """The frames-per-sequence target that applies to the resolved motion source (0 = stride only)."""
        m = self.motions
        builtin = self.resolved_motion_source() == "builtin"
        return m.builtin_frames_per_sequence if builtin and m.builtin_frames_per_sequence else m.frames_per_sequence

    def resolved_motion_source(self) -> str:
        """"builtin" or an existing folder of BVH files (``${HULLFORGE_SHARED}`` expanded)."""
        src = self.motions.source
        if src == "builtin":
            return src
        if src == "auto":
            cmu = shared_root() / "mocap" / "cmu"
            return str(cmu) if cmu.is_dir() else "builtin"
        return str(Path(os.path.expandvars(src.replace("${HULLFORGE_SHARED}", str(shared_root())))).expanduser())


# ---------------------------------------------------------------------------------------- limits
#: Inclusive [lo, hi] per numeric field (dotted TOML name). Far beyond any useful dataset; they stop a
#: typo (``count = 1000000000``) from hanging planning or exhausting memory. New numeric options should
#: get an entry here; every number, listed or not, must be finite (inf and nan are refused).
LIMITS: dict[str, tuple[float, float]] = {
    "seed": (0, 2**63 - 1),
    "subjects.count": (1, 10_000),
    "motions.fps": (1e-3, 1000.0),
    "motions.frame_stride": (1, 100_000),
    "motions.frames_per_task": (1, 100_000),
    "motions.max_frames_per_sequence": (0, 10_000_000),
    "motions.builtin_seconds": (1e-3, 3600.0),
    "motions.builtin_frame_stride": (0, 100_000),
    "motions.frames_per_sequence": (0, 10_000_000),
    "motions.builtin_frames_per_sequence": (0, 10_000_000),
    "motions.yaw_range_deg": (0.0, 360.0),
    "motions.yaw_drift_deg_per_s": (0.0, 360.0),
    "motions.start_spread_m": (0.0, 100.0),
    "camera.width": (16, 4096),
    "camera.height": (16, 4096),
    "camera.jitter_position_m": (0.0, 5.0),
    "camera.jitter_height_m": (0.0, 5.0),
    "camera.jitter_aim_deg": (0.0, 45.0),
    "camera.jitter_focal": (0.0, 0.9),
    "camera.ring_probability": (0.0, 1.0),
    "camera.ring_cameras": (2, 64),
    "camera.ring_radius_m": (0.5, 100.0),
    "camera.ring_height_m": (-10.0, 100.0),
    "camera.sizes": (16, 4096),
    "noise.dilation_radius": (0, 64),
    "noise.erosion_radius": (0, 64),
    "noise.jitter_px": (0.0, 100.0),
    "noise.jitter_scale_px": (1e-3, 1000.0),
    "noise.holes": (0.0, 1000.0),
    "noise.blobs": (0.0, 1000.0),
    "noise.hole_radius_px": (1e-3, 512.0),
    "noise.blob_radius_px": (1e-3, 512.0),
    "descriptors.cyl_axial": (1, 1024),
    "descriptors.cyl_radial": (1, 1024),
    "descriptors.cyl_angular": (1, 1024),
    "descriptors.sc_radial": (1, 1024),
    "descriptors.sc_elevation": (1, 1024),
    "descriptors.sc_azimuth": (1, 1024),
    "descriptors.r_min": (1e-6, 1e6),
    "descriptors.r_max": (1e-6, 1e6),
    "descriptors.n_samples": (1, 1_000_000),
    "jobs.workers": (1, 1024),
    "jobs.tasks_per_worker": (1, 10_000_000),
    "carve.bounds": (-1000.0, 1000.0),
}
MAX_TASKS = 200_000             # planned tasks (shards) per dataset: see check_plan_size
MAX_GRID_CELLS_PER_AXIS = 4096   # carve: (bounds extent / voxel_size) per axis
MAX_STRING_LEN = 4096
MAX_CONFIG_BYTES = 1 << 20
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_plan_size(config: DatasetConfig, n_tasks: int) -> None:
    """Planning calls this as it goes: a plan beyond ``MAX_TASKS`` shards is refused, not built for hours
    (each field may be within its limit while their product is not, e.g. many subjects x 1-frame tasks)."""
    if n_tasks > MAX_TASKS:
        raise ConfigError(config.source_path or "<dict>", "subjects.count",
                          f"a plan of at most {MAX_TASKS} tasks (subjects x sequences x frames / "
                          "(motions.frame_stride x motions.frames_per_task)); lower subjects.count or "
                          "raise motions.frames_per_task", f"more than {MAX_TASKS}")


def _check_finite(obj, path, name: str = "") -> None:
    """Every number anywhere in the document must be finite: TOML allows inf and nan."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ConfigError(path, name or "<toml>", "a finite number", obj)
    if isinstance(obj, str) and len(obj) > MAX_STRING_LEN:
        raise ConfigError(path, name, f"a string of at most {MAX_STRING_LEN} characters", obj[:40] + "...")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, path, f"{name}.{k}" if name else str(k))
    elif isinstance(obj, list):
        for v in obj:
            _check_finite(v, path, name)


def _check_limits(path, name: str, value) -> None:
    if name not in LIMITS:
        return
    lo, hi = LIMITS[name]
    vals = value if isinstance(value, (list, tuple)) else [value]
    for v in vals:
        if isinstance(v, (list, tuple)):
            for x in v:
                _check_limits(path, name, x)
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and not lo <= v <= hi:
            raise ConfigError(path, name, f"a value in [{lo:g}, {hi:g}]", value)


def _check_section_limits(path, prefix: str, obj) -> None:
    for f in fields(obj):
        _check_limits(path, f"{prefix}.{f.name}", getattr(obj, f.name))


# ---------------------------------------------------------------------------------------- loading
def _section(doc: dict, name: str, path) -> dict:
    sec = doc.get(name, {})
    if not isinstance(sec, dict):
        raise ConfigError(path, name, "a table", sec)
    return sec


def _typed(cls, sec: dict, prefix: str, path):
    """Build dataclass ``cls`` from a TOML table, checking unknown keys and scalar types."""
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(sec) - set(known))
    if unknown:
        raise ConfigError(path, f"{prefix}.{unknown[0]}", f"one of {sorted(known)}", "unknown key")
    kw = {}
    defaults = cls()
    for k, v in sec.items():
        want = type(getattr(defaults, k))
        name = f"{prefix}.{k}"
        if want is bool and not isinstance(v, bool):
            raise ConfigError(path, name, "true or false", v)
        if want is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise ConfigError(path, name, "an integer", v)
        if want is float and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ConfigError(path, name, "a number", v)
        if want is str and not isinstance(v, str):
            raise ConfigError(path, name, "a string", v)
        if want in (tuple, list) and not isinstance(v, list):
            raise ConfigError(path, name, "a list", v)
        if want is dict and not isinstance(v, dict):
            raise ConfigError(path, name, "a table", v)
        kw[k] = float(v) if want is float else (tuple(v) if want is tuple else v)
    try:
        return cls(**kw)
    except (ValueError, TypeError) as exc:
        raise ConfigError(path, prefix, str(exc)) from None


def _split_table(d: dict, path, name: str, kind: type) -> dict:
    if set(d) != set(SPLITS):
        raise ConfigError(path, name, "a table with exactly train, val, test", d)
    for k in SPLITS:
        v = d[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0 or (kind is int and v != int(v)):
            raise ConfigError(path, f"{name}.{k}", f"a non-negative {kind.__name__}", v)
    return {k: kind(d[k]) for k in SPLITS}


TOP_KEYS = frozenset({"extends", "name", "seed", "renderer", "store_silhouettes", "body_model", "subjects",
                      "motions", "camera", "carve", "noise", "descriptors", "jobs"})
DEFAULT_BASE = "default"   # what a config without ``extends`` layers on
NO_BASE = "none"           # ``extends = "none"``: omitted keys take the dataclass field defaults
MAX_EXTENDS_DEPTH = 8
#: The training world's keys (``datagen.dataset.build`` applies them per subject and sequence).
WORLD_KEYS = ("motions.mirror", "motions.yaw_range_deg", "motions.yaw_drift_deg_per_s", "motions.start_spread_m",
              "camera.jitter_position_m", "camera.jitter_height_m", "camera.jitter_aim_deg", "camera.jitter_focal",
              "camera.ring_probability", "camera.ring_cameras", "camera.ring_radius_m", "camera.ring_height_m",
              "camera.sizes")


def _base_path(ref, path) -> Path:
    """The file ``extends = ref`` names: a bare name is a packaged config (whatever the current folder
    holds); anything else is a TOML path, relative to the extending file's folder."""
    expected = f"a packaged config name {sorted(q.stem for q in CONFIG_DIR.glob('*.toml'))}, a TOML path or {NO_BASE!r}"
    if not isinstance(ref, str) or not ref or len(ref) > MAX_STRING_LEN:
        raise ConfigError(path, "extends", expected, ref)
    if "/" not in ref and os.sep not in ref and not ref.endswith(".toml"):
        p = CONFIG_DIR / f"{ref}.toml"
    else:
        p = Path(ref).expanduser()
        here = Path(str(path)).parent
        p = p if p.is_absolute() or not Path(str(path)).is_file() else here / p
    if not p.is_file():
        raise ConfigError(path, "extends", expected, ref)
    return p


def _merge(base: dict, doc: dict) -> tuple[dict, list[str]]:
    """``doc`` over ``base``, table by table (a table's keys replace the base's one by one; a list or an
    inline table such as ``subjects.split`` is one value). ``name`` and ``extends`` are never inherited.
    Returns the merged document and the dotted keys taken from ``base``."""
    out, inherited = {}, []
    for key in sorted(set(base) | set(doc)):
        if key in ("name", "extends") and key not in doc:
            continue
        if key not in doc:
            out[key] = base[key]
            inherited += ([f"{key}.{k}" for k in base[key]] if isinstance(base[key], dict) else [key])
        elif isinstance(doc[key], dict) and isinstance(base.get(key), dict):
            out[key] = {**base[key], **doc[key]}
            inherited += [f"{key}.{k}" for k in base[key] if k not in doc[key]]
        else:
            out[key] = doc[key]
    return out, inherited


def resolve_extends(doc: dict, path="<dict>", _seen: tuple = ()) -> tuple[dict, tuple, tuple]:
    """(document with its bases merged in, the bases applied nearest first, the dotted keys they gave).

    Each base is validated under its own file name first, so an error in it names that file."""
    ref = doc.get("extends", DEFAULT_BASE)
    if ref == NO_BASE:
        return {k: v for k, v in doc.items() if k != "extends"}, (), ()
    base_file = _base_path(ref, path)
    key = str(base_file.resolve())
    if key in _seen or len(_seen) >= MAX_EXTENDS_DEPTH:
        raise ConfigError(path, "extends", f"a chain of at most {MAX_EXTENDS_DEPTH} configs without a cycle",
                          ref)
    base_doc = _read_toml(base_file)
    base, chain, _ = resolve_extends(base_doc, base_file, (*_seen, key))
    _validate(base, base_file, base_doc.get("name", base_file.stem))
    merged, inherited = _merge(base, doc)
    merged.pop("extends", None)
    return merged, (ref, *chain), tuple(sorted(inherited))


def config_from_dict(doc: dict, path="<dict>") -> DatasetConfig:
    """Validate a parsed TOML document (see ``datagen/dataset/configs/default.toml`` for every field),
    after merging in the config it ``extends`` (the packaged default unless it says otherwise)."""
    if not isinstance(doc, dict):
        raise ConfigError(path, "<toml>", "a table of fields", type(doc).__name__)
    _check_top(doc, path)
    merged, chain, inherited = resolve_extends(doc, path)
    name = doc.get("name", Path(str(path)).stem)
    cfg = _validate(merged, path, name)
    return replace(cfg, extends=chain, inherited=inherited)


def _check_top(doc: dict, path) -> None:
    unknown = sorted(set(doc) - TOP_KEYS)
    if unknown:
        raise ConfigError(path, unknown[0], f"one of {sorted(TOP_KEYS)}", "unknown key")
    _check_finite(doc, path)


def _validate(doc: dict, path, name) -> DatasetConfig:
    """One fully merged document -> a checked ``DatasetConfig`` (keys it lacks: the field defaults)."""
    _check_top(doc, path)
    top = _top_fields(doc, path, name)
    return DatasetConfig(**top, subjects=_subjects(doc, path), motions=_motions(doc, path),
                         camera=_camera(doc, path), carve=_carve(doc, path), noise=_noise(doc, path),
                         descriptors=_descriptors(doc, path), jobs=_jobs(doc, path), source_path=str(path))


def _top_fields(doc: dict, path, name) -> dict:
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ConfigError(path, "name", "a non-empty string without slashes or spaces (letters, digits, "
                          "'.', '_', '-'; not starting with '.' or '-'; <= 128 characters)", name)
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(path, "seed", "a non-negative integer", seed)
    _check_limits(path, "seed", seed)        # TOML integers are 64-bit, but tomllib reads any size
    renderer = doc.get("renderer", "blender")
    if renderer not in RENDERERS:
        raise ConfigError(path, "renderer", f"one of {RENDERERS}", renderer)
    sil = doc.get("store_silhouettes", False)
    if not isinstance(sil, bool):
        raise ConfigError(path, "store_silhouettes", "true or false", sil)
    body_model = doc.get("body_model", "")
    if not isinstance(body_model, str):
        raise ConfigError(path, "body_model", "a path string ('' = latest)", body_model)
    return {"name": name, "seed": seed, "renderer": renderer, "store_silhouettes": sil, "body_model": body_model}


def _subjects(doc: dict, path) -> SubjectsConfig:
    subjects = _typed(SubjectsConfig, _section(doc, "subjects", path), "subjects", path)
    _check_limits(path, "subjects.count", subjects.count)
    split = _split_table(subjects.split, path, "subjects.split", int)
    if subjects.count < 1 or sum(split.values()) != subjects.count:
        raise ConfigError(path, "subjects.split", f"counts summing to subjects.count = {subjects.count}", split)
    if not 0 < subjects.shape_bound <= 3:
        raise ConfigError(path, "subjects.shape_bound", "a number in (0, 3] (sigmas)", subjects.shape_bound)
    return SubjectsConfig(subjects.count, split, subjects.shape_bound)


def _motions(doc: dict, path) -> MotionsConfig:
    motions = _typed(MotionsConfig, _section(doc, "motions", path), "motions", path)
    _check_section_limits(path, "motions", motions)
    seq_split = _split_table(motions.sequence_split, path, "motions.sequence_split", float)
    if abs(sum(seq_split.values()) - 1.0) > 1e-6:
        raise ConfigError(path, "motions.sequence_split", "fractions summing to 1", seq_split)
    for k, lo in (("fps", 0.0), ("builtin_seconds", 0.0)):
        if not getattr(motions, k) > lo:
            raise ConfigError(path, f"motions.{k}", "a positive number", getattr(motions, k))
    for k in ("frame_stride", "frames_per_task"):
        if getattr(motions, k) < 1:
            raise ConfigError(path, f"motions.{k}", "an integer >= 1", getattr(motions, k))
    if motions.builtin_frame_stride < 0:
        raise ConfigError(path, "motions.builtin_frame_stride", "an integer >= 0 (0 = frame_stride)",
                          motions.builtin_frame_stride)
    for k in ("frames_per_sequence", "builtin_frames_per_sequence"):
        if getattr(motions, k) < 0:
            raise ConfigError(path, f"motions.{k}", "an integer >= 0 (0 = use the stride)", getattr(motions, k))
    for k in ("yaw_range_deg", "yaw_drift_deg_per_s", "start_spread_m"):
        if getattr(motions, k) < 0:
            raise ConfigError(path, f"motions.{k}", "a number >= 0", getattr(motions, k))
    if motions.max_frames_per_sequence < 0:
        raise ConfigError(path, "motions.max_frames_per_sequence", "an integer >= 0 (0 = all)",
                          motions.max_frames_per_sequence)
    return MotionsConfig(**{**asdict(motions), "sequence_split": seq_split})


def _camera(doc: dict, path) -> CameraConfig:
    camera = _typed(CameraConfig, _section(doc, "camera", path), "camera", path)
    if not camera.rig:
        raise ConfigError(path, "camera.rig", "a rig name or path", camera.rig)
    if not (16 <= camera.width <= 4096 and 16 <= camera.height <= 4096):
        raise ConfigError(path, "camera.width/height", "integers in [16, 4096] pixels",
                          (camera.width, camera.height))
    return _check_camera(camera, path)


def _carve(doc: dict, path) -> CarveConfig:
    carve = _typed(CarveConfig, _section(doc, "carve", path), "carve", path)
    try:
        b = tuple(tuple(float(x) for x in row) for row in carve.bounds)
        ok = len(b) == 2 and all(len(r) == 3 for r in b) and all(b[0][i] < b[1][i] for i in range(3))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(path, "carve.bounds", "[[x0, y0, z0], [x1, y1, z1]] metres with x0 < x1 etc.",
                          carve.bounds)
    if not 0.002 <= carve.voxel_size <= 0.2:
        raise ConfigError(path, "carve.voxel_size", "metres in [0.002, 0.2]", carve.voxel_size)
    _check_limits(path, "carve.bounds", b)
    cells = max((b[1][i] - b[0][i]) / carve.voxel_size for i in range(3))
    if cells > MAX_GRID_CELLS_PER_AXIS:
        raise ConfigError(path, "carve.bounds", f"at most {MAX_GRID_CELLS_PER_AXIS} voxels of carve.voxel_size "
                          "along each axis", carve.bounds)
    return CarveConfig(carve.voxel_size, b)


def _noise(doc: dict, path) -> NoiseConfig:
    noise_sec = dict(_section(doc, "noise", path))
    noise_fields = {f.name: f for f in fields(NoiseConfig)}
    noise_defaults = NoiseConfig()
    for k, v in noise_sec.items():
        if k not in noise_fields:
            raise ConfigError(path, f"noise.{k}", f"one of {sorted(noise_fields)}", "unknown key")
        want = type(getattr(noise_defaults, k))
        if k in ("hole_radius_px", "blob_radius_px"):
            if not (isinstance(v, list) and len(v) == 2 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise ConfigError(path, f"noise.{k}", "[min, max] pixels", v)
            noise_sec[k] = (float(v[0]), float(v[1]))
        elif want is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise ConfigError(path, f"noise.{k}", "an integer (pixels)", v)
        elif want is float and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ConfigError(path, f"noise.{k}", "a number", v)
        _check_limits(path, f"noise.{k}", noise_sec[k])
    try:
        return NoiseConfig(**noise_sec)
    except TypeError:
        raise ConfigError(path, "noise", f"fields of NoiseConfig {[f.name for f in fields(NoiseConfig)]}",
                          sorted(noise_sec)) from None
    except ValueError as exc:
        raise ConfigError(path, "noise", str(exc)) from None


def _descriptors(doc: dict, path) -> DescriptorConfig:
    desc_sec = _section(doc, "descriptors", path)
    for k, v in desc_sec.items():
        _check_limits(path, f"descriptors.{k}", v)
    try:
        return DescriptorConfig.from_dict(desc_sec)
    except (TypeError, ValueError) as exc:
        raise ConfigError(path, "descriptors", str(exc)) from None


def _jobs(doc: dict, path) -> JobsConfig:
    jobs = _typed(JobsConfig, _section(doc, "jobs", path), "jobs", path)
    if jobs.workers < 1 or jobs.tasks_per_worker < 1:
        raise ConfigError(path, "jobs", "workers >= 1 and tasks_per_worker >= 1", asdict(jobs))
    _check_section_limits(path, "jobs", jobs)
    return jobs


def world_summary(config: dict, extends=None, inherited=None) -> dict:
    """Which training world a resolved config (``DatasetConfig.to_dict()``, as in a manifest) applies: its
    world keys, a word for it ("wide": mirror, a full-circle yaw, a start spread and varied rigs all on;
    "narrow": all off; "unknown": none recorded; else "partial"), and, when known, the bases and which
    world keys came from them."""
    sections = {sec: config.get(sec) if isinstance(config.get(sec), dict) else {} for sec in ("motions", "camera")}
    values = {k: sections[k.split(".")[0]].get(k.split(".")[1]) for k in WORLD_KEYS}
    cam = sections["camera"]
    varied = any(cam.get(k) for k in ("ring_probability", "jitter_position_m", "jitter_height_m",
                                      "jitter_aim_deg", "jitter_focal"))
    on = [bool(values["motions.mirror"]), bool(values["motions.yaw_range_deg"]),
          bool(values["motions.start_spread_m"]), varied]
    yaw = values["motions.yaw_range_deg"]
    full_circle = isinstance(yaw, (int, float)) and yaw >= 360.0
    kind = "wide" if all(on) and full_circle else ("narrow" if not any(on) else "partial")
    if all(x is None for x in values.values()):
        kind = "unknown"
    out = {"kind": kind, "values": values}
    if extends is not None:
        out["extends"] = list(extends)
    if inherited is not None:
        out["from_base"] = [k for k in WORLD_KEYS if k in set(inherited)]
    return out


def world_text(world: dict) -> str:
    """One line for ``dataset inspect``: the kind, the bases, what is on ("?" for a value not recorded)."""
    v = world["values"]

    def num(key, i=None):
        x = v.get(key)
        x = x[i] if i is not None and isinstance(x, (list, tuple)) and len(x) > i else (None if i is not None else x)
        return f"{x:g}" if isinstance(x, (int, float)) and not isinstance(x, bool) else "?"

    if "extends" in world:
        base = (f"extends {' > '.join(world['extends'])}" if world["extends"] else "extends none")
        base += f"; {len(world.get('from_base', []))} of {len(WORLD_KEYS)} world keys from the base"
    else:
        base = "extends not recorded"
    mirror = {True: "on", False: "off"}.get(v.get("motions.mirror"), "?")
    parts = [f"mirror {mirror}",
             f"yaw 0-{num('motions.yaw_range_deg')} deg, drift +-{num('motions.yaw_drift_deg_per_s')} deg/s",
             f"start spread {num('motions.start_spread_m')} m",
             f"rig jitter {num('camera.jitter_position_m')} m / {num('camera.jitter_height_m')} m / "
             f"{num('camera.jitter_aim_deg')} deg / focal {num('camera.jitter_focal')}",
             f"rings p {num('camera.ring_probability')} ({num('camera.ring_cameras', 0)}-"
             f"{num('camera.ring_cameras', 1)} cameras, r {num('camera.ring_radius_m', 0)}-"
             f"{num('camera.ring_radius_m', 1)} m)"]
    return f"world: {world['kind']} ({base}): " + ", ".join(parts)


def _range(path, name: str, v, kind: type) -> tuple:
    """A [min, max] pair of numbers (integers for ``kind`` int) with min <= max, within LIMITS."""
    ok = isinstance(v, (list, tuple)) and len(v) == 2 and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and (kind is float or x == int(x)) for x in v)
    if not ok or v[0] > v[1]:
        raise ConfigError(path, name, f"[min, max] {'integers' if kind is int else 'numbers'} with min <= max", v)
    _check_limits(path, name, v)
    return (kind(v[0]), kind(v[1]))


def _check_camera(camera: CameraConfig, path) -> CameraConfig:
    _check_section_limits(path, "camera", camera)
    for k in ("jitter_position_m", "jitter_height_m", "jitter_aim_deg", "jitter_focal", "ring_probability"):
        if getattr(camera, k) < 0:
            raise ConfigError(path, f"camera.{k}", "a number >= 0", getattr(camera, k))
    kw = {"ring_cameras": _range(path, "camera.ring_cameras", camera.ring_cameras, int),
          "ring_radius_m": _range(path, "camera.ring_radius_m", camera.ring_radius_m, float),
          "ring_height_m": _range(path, "camera.ring_height_m", camera.ring_height_m, float)}
    sizes = []
    for i, wh in enumerate(camera.sizes):
        if not (isinstance(wh, (list, tuple)) and len(wh) == 2 and all(
                isinstance(x, int) and not isinstance(x, bool) and 16 <= x <= 4096 for x in wh)):
            raise ConfigError(path, f"camera.sizes[{i}]", "[width, height] integers in [16, 4096] pixels", wh)
        sizes.append((int(wh[0]), int(wh[1])))
    return CameraConfig(**{**{f.name: getattr(camera, f.name) for f in fields(camera)}, **kw,
                           "sizes": tuple(sizes)})


def config_path(name_or_path: str | os.PathLike) -> Path:
    """A packaged config name ("default", "full", "tiny") or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        packaged = CONFIG_DIR / f"{name_or_path}.toml"
        if packaged.exists():
            return packaged
        names = sorted(q.stem for q in CONFIG_DIR.glob("*.toml"))
        raise ConfigError(name_or_path, "<file>", f"a TOML file or one of the packaged configs {names}", "not found")
    if not p.exists():
        raise ConfigError(p, "<file>", "an existing TOML file", "not found")
    return p


def _read_toml(path: Path) -> dict:
    """A TOML file's document; a file that cannot be read or parsed is a ConfigError naming it."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(path, "<file>", "a readable TOML file", exc.strerror or str(exc)) from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(path, "<file>", f"at most {MAX_CONFIG_BYTES} bytes", len(data))
    try:
        return tomllib.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise ConfigError(path, "<toml>", "UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<toml>", "valid TOML", str(exc)) from None
    except ValueError as exc:              # an integer past Python's digit limit (int_max_str_digits)
        key = _long_number_key(data)
        if key is None:
            raise
        raise ConfigError(path, key, "a number of at most 4300 digits", str(exc).split(";")[0]) from None
    except RecursionError:
        raise ConfigError(path, "<toml>", "valid TOML", "nested too deeply") from None


def _long_number_key(data: bytes) -> str | None:
    """``"<key> (line N)"`` of the first number too long for Python's int parser (tomllib does not say);
    None when there is none (the ValueError was something else)."""
    import re

    m = re.search(rb"\d{4301,}", data)
    if m is None:
        return None
    line = data[:m.start()].count(b"\n") + 1
    start = data.rfind(b"\n", 0, m.start()) + 1
    key = re.match(rb"\s*([A-Za-z0-9_.\"'-]+)\s*=", data[start:m.start()])
    return f"{key.group(1).decode('ascii', 'replace') if key else '<toml>'} (line {line})"


def load_config(name_or_path: str | os.PathLike) -> DatasetConfig:
    path = config_path(name_or_path)
    return config_from_dict(_read_toml(path), path)
