"""Streaming reader over a dataset folder (``manifest.json`` + ``shards/*.h5``, docs/dataset_format.md).

Why streaming: a default dataset is ~1000-2000 frames x 2000 voxels x 1600 float16 shape-context values
(6-13 GB), more than a training machine should hold. The reader walks one shard at a time and one frame
at a time inside it; ``load_split`` keeps only a reproducible subsample of each frame's sampled voxels,
as many as fit the memory budget.

Why the split is enforced here: the only way to be sure a model never sees the test split is that the
code that reads training data cannot return anything else. Every shard is checked three ways -- its
manifest entry's split, its subject's split in the manifest, and the shard's own ``split`` attribute --
and a disagreement is an error, not a skip.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.io_utils import sha256_file

__all__ = ["Dataset", "DatasetError", "open_dataset", "iter_frames", "load_split", "parse_bytes",
           "FRAME_FIELDS", "SAMPLE_FIELDS", "SPLITS"]

SPLITS = ("train", "val", "test")
MANIFEST_FORMAT = "hullforge-dataset/1"
SHARD_FORMAT = "hullforge-shard/1"

#: Per-frame fields: name -> HDF5 path. ``sequence`` is decoded to str.
FRAME_FIELDS = {
    "subject": "frames/subject", "sequence": "frames/sequence", "frame": "frames/frame",
    "shape": "frames/shape", "orientation": "frames/orientation", "root": "frames/root",
    "joints": "frames/joints", "bone_heads": "frames/bone_heads", "bone_tails": "frames/bone_tails",
    "rotations": "frames/rotations", "cylindrical": "frames/cylindrical", "grid_origin": "frames/grid_origin",
}
#: Per-sampled-voxel fields. ``points``: (S, 3) float32 voxel centres in metres, world frame (from ijk).
SAMPLE_FIELDS = ("shape_context", "label", "points", "index")
_TASK_KEYS = {"key": str, "split": str, "subject": int, "file": str, "n_frames": int}


class DatasetError(ValueError):
    """The dataset on disk does not match the documented format; the message names file and field."""


def parse_bytes(text) -> int | None:
    """``"2GB"``, ``"512MiB"``, ``"1.5G"``, ``4e9`` -> bytes (decimal units; ``i`` forms are binary)."""
    if text is None or text == "":
        return None
    if isinstance(text, int | float):
        return int(text)
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*([kmgt]?)(i?)b?\s*", str(text).lower())
    if not m:
        raise ValueError(f"memory size {text!r}: expected e.g. '4GB', '512MiB' or a number of bytes")
    base = 1024 if m.group(3) else 1000
    return int(float(m.group(1)) * base ** " kmgt".index(m.group(2) or " "))


@dataclass(frozen=True)
class Dataset:
    """An opened, validated dataset folder."""

    root: Path
    manifest: dict
    manifest_sha256: str

    @property
    def id(self) -> str:
        return self.manifest["id"]

    @property
    def name(self) -> str:
        return self.manifest.get("name") or self.root.name

    def tasks(self, split: str) -> list[dict]:
        """Manifest tasks of ``split`` only, in manifest order."""
        _check_split(split)
        return [t for t in self.manifest["tasks"] if t["split"] == split]

    def n_frames(self, split: str) -> int:
        return sum(int(t["n_frames"]) for t in self.tasks(split))

    def verify(self, split: str | None = None) -> None:
        """Check every shard's sha256 against the manifest (reads all bytes: slow on big datasets)."""
        for t in self.manifest["tasks"] if split is None else self.tasks(split):
            actual = sha256_file(self.root / t["file"])
            if t.get("sha256") and actual != t["sha256"]:
                raise DatasetError(f"{self.root / t['file']}: sha256 {actual} != manifest {t['sha256']}")


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {SPLITS}")


def open_dataset(path) -> Dataset:
    """Open ``path`` (a dataset folder or its manifest.json) and validate the manifest's structure."""
    if isinstance(path, Dataset):
        return path
    root = Path(path)
    if root.name == "manifest.json":
        root = root.parent
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise FileNotFoundError(f"{mpath}: no manifest (is {root} a dataset folder? build one with "
                                f"'hullforge datasets build')")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise DatasetError(f"{mpath}: not valid JSON ({exc})") from exc
    _validate_manifest(manifest, mpath, root)
    return Dataset(root=root, manifest=manifest, manifest_sha256=sha256_file(mpath))


def _validate_manifest(m, mpath: Path, root: Path) -> None:
    if not isinstance(m, dict):
        raise DatasetError(f"{mpath}: expected a JSON object")
    if m.get("format") != MANIFEST_FORMAT:
        raise DatasetError(f"{mpath}: field 'format' is {m.get('format')!r}, expected {MANIFEST_FORMAT!r}")
    if not isinstance(m.get("id"), str):
        raise DatasetError(f"{mpath}: field 'id' missing or not a string")
    split = m.get("split")
    if not isinstance(split, dict) or not set(SPLITS) <= set(split):
        raise DatasetError(f"{mpath}: field 'split' must have 'train', 'val' and 'test'")
    owner = {}
    for s in SPLITS:
        subjects = (split[s] or {}).get("subjects") if isinstance(split[s], dict) else None
        if not isinstance(subjects, list):
            raise DatasetError(f"{mpath}: field 'split.{s}.subjects' missing or not a list")
        for subj in subjects:
            if subj in owner:
                raise DatasetError(f"{mpath}: subject {subj} is in both split {owner[subj]!r} and {s!r}")
            owner[subj] = s
    tasks = m.get("tasks")
    if not isinstance(tasks, list):
        raise DatasetError(f"{mpath}: field 'tasks' missing or not a list")
    for i, t in enumerate(tasks):
        if not isinstance(t, dict):
            raise DatasetError(f"{mpath}: tasks[{i}] is not an object")
        for key, typ in _TASK_KEYS.items():
            if not isinstance(t.get(key), typ) or isinstance(t.get(key), bool):
                raise DatasetError(f"{mpath}: tasks[{i}].{key} missing or not {typ.__name__} (got {t.get(key)!r})")
        if t["split"] not in SPLITS:
            raise DatasetError(f"{mpath}: tasks[{i}].split is {t['split']!r}, expected one of {SPLITS}")
        if owner.get(t["subject"]) != t["split"]:
            raise DatasetError(f"{mpath}: tasks[{i}] ({t['key']}) has split {t['split']!r} but subject "
                               f"{t['subject']} belongs to split {owner.get(t['subject'])!r}")
        if Path(t["file"]).is_absolute() or ".." in Path(t["file"]).parts:
            raise DatasetError(f"{mpath}: tasks[{i}].file {t['file']!r} must be relative, inside the dataset")
        if not (root / t["file"]).is_file():
            raise DatasetError(f"{mpath}: tasks[{i}].file {t['file']!r} does not exist under {root}")


def _open_shard(ds: Dataset, task: dict, split: str):
    import h5py

    path = ds.root / task["file"]
    h = h5py.File(path, "r")
    fmt = h.attrs.get("format")
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    ssplit = h.attrs.get("split")
    ssplit = ssplit.decode() if isinstance(ssplit, bytes) else ssplit
    if fmt != SHARD_FORMAT:
        h.close()
        raise DatasetError(f"{path}: attribute 'format' is {fmt!r}, expected {SHARD_FORMAT!r}")
    if ssplit != split or task["split"] != split:
        h.close()
        raise DatasetError(f"{path}: shard split {ssplit!r} / manifest split {task['split']!r}, "
                           f"but split {split!r} was requested; refusing to mix splits")
    return h


def _read(h, name: str, path: Path, sl=slice(None)):
    try:
        return h[name][sl]
    except KeyError:
        raise DatasetError(f"{path}: dataset {name!r} missing") from None


def iter_frames(dataset, split: str, fields=("cylindrical", "orientation"), sample_select=None
                ) -> Iterator[dict]:
    """Yield one dict per frame of ``split``: each requested field as a numpy array.

    Frame fields have their per-frame shape (``orientation`` (3,) radians); sample fields are (S, ...)
    (``shape_context`` (S, 1600) float16, ``label`` (S,) int8, ``points`` (S, 3) float32 metres).
    ``sample_select(task_index, frame_index, S) -> row indices`` chooses a subset of the S samples.
    Also yields ``_task`` (the manifest key) and ``_frame`` (index within the shard). Only one frame's
    arrays are in memory at a time (plus the shard's small per-frame arrays).
    """
    ds = open_dataset(dataset)
    _check_split(split)
    fields = tuple(fields)
    unknown = [f for f in fields if f not in FRAME_FIELDS and f not in SAMPLE_FIELDS]
    if unknown:
        raise ValueError(f"unknown field(s) {unknown}; known: {sorted(FRAME_FIELDS) + list(SAMPLE_FIELDS)}")
    for ti, task in enumerate(ds.tasks(split)):
        path = ds.root / task["file"]
        with _open_shard(ds, task, split) as h:
            frame_arrays = {}
            for f in fields:
                if f in FRAME_FIELDS:
                    a = _read(h, FRAME_FIELDS[f], path)
                    frame_arrays[f] = a.astype(str) if f == "sequence" else a
            F = int(task["n_frames"])
            if frame_arrays and len(next(iter(frame_arrays.values()))) != F:
                raise DatasetError(f"{path}: {len(next(iter(frame_arrays.values())))} frames, "
                                   f"manifest says n_frames={F}")
            need_vox = "points" in fields
            if need_vox:
                offsets = _read(h, "frames/voxel_offset", path)
                origin = _read(h, "frames/grid_origin", path)
                vsize = float(h.attrs["voxel_size"])
            for fi in range(F):
                out = {"_task": task["key"], "_frame": fi}
                for f, a in frame_arrays.items():
                    out[f] = a[fi]
                sel = None
                if any(f in SAMPLE_FIELDS for f in fields):
                    index = _read(h, "samples/index", path, fi)
                    sel = (np.arange(len(index)) if sample_select is None
                           else np.asarray(sample_select(ti, fi, len(index))))
                    if "index" in fields:
                        out["index"] = index[sel]
                    if "label" in fields:
                        out["label"] = _read(h, "samples/label", path, fi)[sel]
                    if "shape_context" in fields:
                        out["shape_context"] = _read(h, "samples/shape_context", path, fi)[sel]
                    if need_vox:
                        # The frame's voxel block is small (~40K x 3 int16); read it whole and index.
                        ijk = h["voxels/ijk"][offsets[fi]:offsets[fi + 1]][index[sel]]
                        out["points"] = (origin[fi] + (ijk.astype(np.float32) + 0.5) * vsize).astype(np.float32)
                yield out


def _sample_nbytes(fields, sc_dim: int) -> int:
    """Bytes one sampled voxel costs in ``load_split``'s output."""
    per = {"shape_context": 4 * sc_dim, "label": 1, "points": 12, "index": 4}
    return sum(per[f] for f in fields if f in per) + 8  # + the frame-of-sample index


def load_split(dataset, split: str, fields=("shape_context", "label"), max_memory=None,
               rng: np.random.Generator | None = None, voxels_per_frame: int | None = None,
               max_frames: int | None = None) -> dict:
    """Stack a split into arrays, subsampling each frame's sampled voxels to fit ``max_memory``.

    Returns a dict: frame fields stacked to (F, ...); sample fields concatenated to (n, ...) with
    ``shape_context`` as float32 (what scikit-learn fits on, so no second copy is made);
    ``frame_of_sample`` (n,) int64 row into the frame arrays; ``task`` (F,) manifest keys;
    ``voxels_per_frame`` (the k used). The k voxels of a frame are the same for the same ``rng`` seed
    whatever the iteration order (each frame's choice derives from the seed, its task and frame index).
    ``max_memory``: bytes or "4GB"; ``voxels_per_frame`` caps k further; ``max_frames`` keeps an
    evenly spaced subset of frames (for benchmarks).
    """
    ds = open_dataset(dataset)
    _check_split(split)
    rng = np.random.default_rng(0) if rng is None else rng
    base = int(rng.integers(0, 2**63 - 1))
    fields = tuple(fields)
    sample_fields = [f for f in fields if f in SAMPLE_FIELDS]
    frame_fields = [f for f in fields if f in FRAME_FIELDS]
    tasks = ds.tasks(split)
    F_total = ds.n_frames(split)
    if F_total == 0:
        raise DatasetError(f"{ds.root / 'manifest.json'}: split {split!r} has no frames")
    keep_frames = None
    if max_frames is not None and max_frames < F_total:
        keep_frames = set(np.linspace(0, F_total - 1, max_frames).round().astype(int).tolist())
        F_total = len(keep_frames)
    S, sc_dim = _sample_shape(ds, tasks[0], split)
    k = S
    if voxels_per_frame is not None:
        k = min(k, int(voxels_per_frame))
    budget = parse_bytes(max_memory)
    if budget is not None and sample_fields:
        frame_bytes = F_total * 4 * 64 * len(frame_fields)  # small, rough
        k_fit = (budget - frame_bytes) // (F_total * _sample_nbytes(sample_fields, sc_dim))
        if k_fit < 1:
            raise ValueError(f"max_memory={max_memory!r} cannot hold even one voxel per frame "
                             f"for {F_total} frames of split {split!r}")
        k = min(k, int(k_fit))
    task_ids = {t["key"]: i for i, t in enumerate(tasks)}

    def select(ti, fi, n):
        if k >= n:
            return np.arange(n)
        g = np.random.default_rng([base, ti, fi])
        return np.sort(g.choice(n, k, replace=False))

    frame_out = {f: [] for f in frame_fields}
    sample_out = {f: [] for f in sample_fields}
    keys, fos = [], []
    g_index = 0
    row = 0
    for rec in iter_frames(ds, split, fields, sample_select=select if sample_fields else None):
        g_index += 1
        if keep_frames is not None and (g_index - 1) not in keep_frames:
            continue
        for f in frame_fields:
            frame_out[f].append(rec[f])
        for f in sample_fields:
            a = rec[f]
            sample_out[f].append(a.astype(np.float32) if f == "shape_context" else a)
        if sample_fields:
            fos.append(np.full(len(rec[sample_fields[0]]), row, np.int64))
        keys.append(rec["_task"])
        row += 1
    assert all(key in task_ids for key in keys)
    out = {f: np.stack(v) for f, v in frame_out.items()}
    for f, v in sample_out.items():
        out[f] = np.concatenate(v)
    if sample_fields:
        out["frame_of_sample"] = np.concatenate(fos)
    out["task"] = np.array(keys)
    out["voxels_per_frame"] = k
    out["split"] = split
    return out


def _sample_shape(ds: Dataset, task: dict, split: str) -> tuple[int, int]:
    with _open_shard(ds, task, split) as h:
        path = ds.root / task["file"]
        if "samples/shape_context" not in h:
            raise DatasetError(f"{path}: dataset 'samples/shape_context' missing")
        shp = h["samples/shape_context"].shape
        if len(shp) != 3:
            raise DatasetError(f"{path}: 'samples/shape_context' has shape {shp}, expected (F, S, D)")
        return int(shp[1]), int(shp[2])
