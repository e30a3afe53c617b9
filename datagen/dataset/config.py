"""Dataset configuration: plain dataclasses loaded from TOML and validated once, here, at the edge.

A config names everything that decides a dataset's bytes (subjects, motions, cameras, carving, noise,
descriptors, renderer, seed); inner code trusts it. Errors name the file, the field and what was
expected. ``load_config("default")`` reads the packaged ``datagen/dataset/configs/default.toml``; any other
argument is a path. ``to_dict`` is the canonical resolved form stored in the manifest (its sha256 is
the dataset id), so two configs that resolve to the same dict make the same dataset.
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from datagen.frame.noise import NoiseConfig
from datagen.render.registry import BACKENDS
from models.descriptors import DescriptorConfig
from models.paths import shared_root

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
SPLITS = ("train", "val", "test")
RENDERERS = tuple(BACKENDS)


class ConfigError(ValueError):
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
    """

    source: str = "auto"
    fps: float = 30.0
    frame_stride: int = 1
    frames_per_task: int = 20
    max_frames_per_sequence: int = 0
    builtin_seconds: float = 2.0
    builtin_frame_stride: int = 0  # stride for the built-in library (0 = frame_stride): it is shorter than CMU
    sequence_split: dict = field(default_factory=lambda: {"train": 0.6, "val": 0.2, "test": 0.2})


@dataclass(frozen=True)
class CameraConfig:
    """rig: "default" (HumanEva-like ring, f scaled with width) or a name/path for ``load_any``."""

    rig: str = "default"
    width: int = 640
    height: int = 480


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

    def to_dict(self) -> dict:
        """Canonical JSON-able dict (the manifest's ``config``); excludes ``source_path`` and ``jobs``,
        which do not change any byte of the data."""
        d = asdict(self)
        d.pop("source_path")
        d.pop("jobs")
        d["carve"]["bounds"] = [list(map(float, b)) for b in self.carve.bounds]
        d["noise"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["noise"].items()}
        return d

    def sha256(self) -> str:
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def dataset_id(self) -> str:
        return f"{self.name}-{self.sha256()[:12]}"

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

    def resolved_motion_source(self) -> str:
        """"builtin" or an existing folder of BVH files (``${HULLFORGE_SHARED}`` expanded)."""
        src = self.motions.source
        if src == "builtin":
            return src
        if src == "auto":
            cmu = shared_root() / "mocap" / "cmu"
            return str(cmu) if cmu.is_dir() else "builtin"
        return str(Path(os.path.expandvars(src.replace("${HULLFORGE_SHARED}", str(shared_root())))).expanduser())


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


def config_from_dict(doc: dict, path="<dict>") -> DatasetConfig:
    """Validate a parsed TOML document (see ``datagen/dataset/configs/default.toml`` for every field)."""
    top = {"name", "seed", "renderer", "store_silhouettes", "body_model", "subjects", "motions", "camera",
           "carve", "noise", "descriptors", "jobs"}
    unknown = sorted(set(doc) - top)
    if unknown:
        raise ConfigError(path, unknown[0], f"one of {sorted(top)}", "unknown key")
    name = doc.get("name", Path(str(path)).stem)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\ "):
        raise ConfigError(path, "name", "a non-empty string without slashes or spaces", name)
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(path, "seed", "a non-negative integer", seed)
    renderer = doc.get("renderer", "blender")
    if renderer not in RENDERERS:
        raise ConfigError(path, "renderer", f"one of {RENDERERS}", renderer)
    sil = doc.get("store_silhouettes", False)
    if not isinstance(sil, bool):
        raise ConfigError(path, "store_silhouettes", "true or false", sil)
    body_model = doc.get("body_model", "")
    if not isinstance(body_model, str):
        raise ConfigError(path, "body_model", "a path string ('' = latest)", body_model)

    subjects = _typed(SubjectsConfig, _section(doc, "subjects", path), "subjects", path)
    split = _split_table(subjects.split, path, "subjects.split", int)
    if subjects.count < 1 or sum(split.values()) != subjects.count:
        raise ConfigError(path, "subjects.split", f"counts summing to subjects.count = {subjects.count}", split)
    if not 0 < subjects.shape_bound <= 3:
        raise ConfigError(path, "subjects.shape_bound", "a number in (0, 3] (sigmas)", subjects.shape_bound)
    subjects = SubjectsConfig(subjects.count, split, subjects.shape_bound)

    motions = _typed(MotionsConfig, _section(doc, "motions", path), "motions", path)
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
    if motions.max_frames_per_sequence < 0:
        raise ConfigError(path, "motions.max_frames_per_sequence", "an integer >= 0 (0 = all)",
                          motions.max_frames_per_sequence)
    motions = MotionsConfig(**{**asdict(motions), "sequence_split": seq_split})

    camera = _typed(CameraConfig, _section(doc, "camera", path), "camera", path)
    if not (16 <= camera.width <= 4096 and 16 <= camera.height <= 4096):
        raise ConfigError(path, "camera.width/height", "integers in [16, 4096] pixels",
                          (camera.width, camera.height))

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
    carve = CarveConfig(carve.voxel_size, b)

    noise_sec = dict(_section(doc, "noise", path))
    for k in ("hole_radius_px", "blob_radius_px"):
        if k in noise_sec:
            v = noise_sec[k]
            if not (isinstance(v, list) and len(v) == 2):
                raise ConfigError(path, f"noise.{k}", "[min, max] pixels", v)
            noise_sec[k] = (float(v[0]), float(v[1]))
    try:
        noise = NoiseConfig(**noise_sec)
    except TypeError:
        raise ConfigError(path, "noise", f"fields of NoiseConfig {[f.name for f in fields(NoiseConfig)]}",
                          sorted(noise_sec)) from None
    except ValueError as exc:
        raise ConfigError(path, "noise", str(exc)) from None

    try:
        descriptors = DescriptorConfig.from_dict(_section(doc, "descriptors", path))
    except (TypeError, ValueError) as exc:
        raise ConfigError(path, "descriptors", str(exc)) from None
    jobs = _typed(JobsConfig, _section(doc, "jobs", path), "jobs", path)
    if jobs.workers < 1 or jobs.tasks_per_worker < 1:
        raise ConfigError(path, "jobs", "workers >= 1 and tasks_per_worker >= 1", asdict(jobs))
    return DatasetConfig(name=name, seed=seed, renderer=renderer, store_silhouettes=sil, body_model=body_model,
                         subjects=subjects, motions=motions, camera=camera, carve=carve, noise=noise,
                         descriptors=descriptors, jobs=jobs, source_path=str(path))


def config_path(name_or_path: str | os.PathLike) -> Path:
    """A packaged config name ("default", "full", "tiny") or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        packaged = CONFIG_DIR / f"{name_or_path}.toml"
        if packaged.exists():
            return packaged
        names = sorted(q.stem for q in CONFIG_DIR.glob("*.toml"))
        raise FileNotFoundError(f"dataset config {name_or_path!r}: not a file and not one of {names}")
    if not p.exists():
        raise FileNotFoundError(f"dataset config {p}: file not found")
    return p


def load_config(name_or_path: str | os.PathLike) -> DatasetConfig:
    path = config_path(name_or_path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<toml>", "valid TOML", str(exc)) from None
    return config_from_dict(doc, path)
