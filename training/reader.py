"""Streaming reader over a dataset folder (``manifest.json`` + ``shards/*.h5``, docs/dataset_format.md).

Why streaming: a default dataset is ~1000-2000 frames x 2000 voxels x 1600 float16 shape-context values
(6-13 GB), more than a training machine should hold. The reader walks one shard at a time and one frame
at a time inside it; ``load_split`` keeps only a reproducible subsample of each frame's sampled voxels,
as many as fit the memory budget.

Why the split is enforced here: the only way to be sure a model never sees the test split is that the
code that reads training data cannot return anything else. Every shard is checked three ways -- its
manifest entry's split, its subject's split in the manifest, and the shard's own ``split`` attribute --
and a disagreement is an error, not a skip.

Why every shard is verified before it is read: a flipped bit in a gzip chunk can decode to plausible
numbers. A shard is parsed only from bytes that hashed to the manifest's sha256 (or, with
``verify="fast"``, whose size and file times match an earlier full check); a missing, truncated or
changed shard is a ``DatasetError`` naming it. Paths come from ``models.offline.dataset_format.shard_path``
(``shards/<safe name>.h5`` under the folder), never from the manifest's ``name``. The layout itself is
``models.offline.dataset_format``'s.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.errors import HullforgeError
from models.offline import dataset_format as fmt
from models.offline import shape_context_cache as sc_cache
from models.offline.dataset_format import FRAME_FIELDS, SPLITS, DatasetError
from models.progress import progress
from models.store.files import sha256_file
from models.store.names import UnsafeNameError, path_under

__all__ = ["Dataset", "DatasetError", "open_dataset", "iter_frames", "load_split", "parse_bytes",
           "FRAME_FIELDS", "SAMPLE_FIELDS", "SPLITS"]

#: Per-sampled-voxel fields. ``points``: (S, 3) float32 voxel centres in metres, world frame (from ijk);
#: ``voxel_features``: (S, n) float32 geodesic features of the frame's hull
#: (``models.descriptors.voxel_features``).
SAMPLE_FIELDS = ("shape_context", "label", "points", "index", "voxel_features")
log = logging.getLogger(__name__)


def parse_bytes(text) -> int | None:
    """``"2GB"``, ``"512MiB"``, ``"1.5G"``, ``4e9`` -> bytes (decimal units; ``i`` forms are binary)."""
    if text is None or text == "":
        return None
    if isinstance(text, int | float):
        return int(text)
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*([kmgt]?)(i?)b?\s*", str(text).lower())
    if not m:
        raise HullforgeError(f"memory size {text!r}: expected e.g. '4GB', '512MiB' or a number of bytes")
    base = 1024 if m.group(3) else 1000
    return int(float(m.group(1)) * base ** " kmgt".index(m.group(2) or " "))


@dataclass(frozen=True)
class Dataset:
    """An opened, validated dataset folder."""

    root: Path
    manifest: dict
    manifest_sha256: str
    verify: str = "full"
    sc_cache: bool = True

    @property
    def id(self) -> str:
        return self.manifest["id"]

    @property
    def name(self) -> str:
        """For display; checked as a safe name at open (``check_name``), but build paths from it only
        through ``models.store.names.path_under``."""
        return self.manifest.get("name") or self.root.resolve().name

    def tasks(self, split: str) -> list[dict]:
        """Manifest tasks of ``split`` only, in manifest order."""
        _check_split(split)
        return [t for t in self.manifest["tasks"] if t["split"] == split]

    def n_frames(self, split: str) -> int:
        return sum(int(t["n_frames"]) for t in self.tasks(split))

    def verify_all(self, split: str | None = None, mode: str | None = None) -> None:
        """Check every shard (of ``split``) against the manifest up front, raising on the first bad one;
        reading verifies each shard anyway, this just fails before any work is done."""
        for t in self.manifest["tasks"] if split is None else self.tasks(split):
            fmt.verify_shard(self.root, t, mode or self.verify)

    def open_shard(self, task: dict, split: str):
        """The task's shard, verified and split-checked (``models.offline.dataset_format.open_shard``)."""
        return _open_shard(self, task, split)


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise HullforgeError(f"split {split!r}: expected one of {SPLITS}")


def open_dataset(path, verify: str = "full", sc_cache: bool = True) -> Dataset:
    """Open ``path`` (a dataset folder or its manifest.json) and validate the manifest's structure.

    ``verify``: how each shard is checked when read, "full" (sha256 of its bytes) or "fast" (size and
    file times against a record of an earlier full check in ``.verified.json``; see the format module).
    ``sc_cache``: keep shape contexts computed for version-2 shards under ``<dataset>/.cache/``.
    """
    if verify not in fmt.VERIFY_MODES:
        raise HullforgeError(f"verify={verify!r}: expected one of {fmt.VERIFY_MODES}")
    if isinstance(path, Dataset):
        return path
    root = Path(path)
    if root.name == "manifest.json":
        root = root.parent
    mpath = root / "manifest.json"
    try:        # a manifest linked in from elsewhere would vouch for shards nobody built here
        path_under(root, "manifest.json")
    except UnsafeNameError:
        raise DatasetError(f"{mpath}: a symbolic link out of the dataset folder; expected the dataset's own "
                           "manifest file") from None
    if not mpath.is_file():
        raise FileNotFoundError(f"{mpath}: no manifest (is {root} a dataset folder? build one with "
                                f"'hullforge datasets build')")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as exc:  # RecursionError: nested too deeply for the parser
        raise DatasetError(f"{mpath}: not valid JSON ({type(exc).__name__}: {str(exc)[:100]})") from None
    fmt.validate_manifest(manifest, mpath, root)
    return Dataset(root=root, manifest=manifest, manifest_sha256=sha256_file(mpath), verify=verify,
                   sc_cache=sc_cache)


def _open_shard(ds: Dataset, task: dict, split: str):
    _check_split(split)
    h = fmt.open_shard(ds.root, task, split, verify=ds.verify)
    try:
        _check_descriptors(ds, h, fmt.shard_path(ds.root, task["file"]))
    except BaseException:
        h.close()
        raise
    return h


def _check_descriptors(ds: Dataset, h, path: Path) -> None:
    """The shard's own descriptor config (its contexts are computed with it) must be the manifest's, which
    training records in the classifier for the runtime: else the runtime describes voxels otherwise."""
    cfg = (ds.manifest.get("config") or {}).get("descriptors")
    if cfg is None or h.attrs.get("descriptors") is None:
        return
    from models.descriptors.shape_context import DescriptorConfig

    own = fmt.descriptor_config(h)
    if own != DescriptorConfig.from_dict(cfg):           # validate_manifest accepted it
        a, b = own.to_dict(), DescriptorConfig.from_dict(cfg).to_dict()
        diff = ", ".join(f"{k} {a[k]!r}" for k in a if a[k] != b[k])
        raise fmt.ShardError(path, f"attribute 'descriptors' has {diff}; the manifest's config.descriptors "
                                   "differs")


def _read(h, name: str, path: Path, sl=slice(None)):
    return fmt.read(h, name, sl)


def iter_frames(dataset, split: str, fields=("cylindrical", "orientation"), sample_select=None,
                workers: int = 1, sc_rows: bool = True, voxel_features=None) -> Iterator[dict]:
    """Yield one dict per frame of ``split``: each requested field as a numpy array.

    Frame fields have their per-frame shape (``orientation`` (3,) radians); sample fields are (S, ...)
    (``shape_context`` (S, 1600) float16, ``label`` (S,) int8, ``points`` (S, 3) float32 metres).
    ``sample_select(task_index, frame_index, S) -> row indices`` chooses a subset of the S samples.
    Also yields ``_task`` (the manifest key) and ``_frame`` (index within the shard). Only one frame's
    arrays are in memory at a time (plus the shard's small per-frame arrays).
    ``workers``: processes that compute a version-2 shard's selected shape-context rows (frames in
    parallel; the rows do not depend on it). ``sc_rows=False``: compute (and cache) every row of a
    version-2 shard, as before row selection existed (the benchmark's old path; same values).
    ``voxel_features``: the ``VoxelFeatureConfig`` of the ``voxel_features`` field (None: its defaults).
    """
    ds = open_dataset(dataset)
    _check_split(split)
    fields = tuple(fields)
    unknown = [f for f in fields if f not in FRAME_FIELDS and f not in SAMPLE_FIELDS]
    if unknown:
        raise HullforgeError(f"unknown field(s) {unknown}; known: {sorted(FRAME_FIELDS) + list(SAMPLE_FIELDS)}")
    tasks = ds.tasks(split)
    pool = own = None
    window: deque = deque()  # shards read, their shape-context rows computing in the pool
    try:
        for ti, task in enumerate(progress(tasks, desc=f"read {ds.name}/{split}", unit="shard")):
            if pool is None and workers > 1 and sample_select is not None and sc_rows and "shape_context" in fields:
                pool = _SHARED.get(int(workers))
                if pool is None:
                    pool = own = _pool(workers)
            window.append(_prepare(ds, split, ti, task, fields, sample_select, sc_rows, pool))
            # workers + 1 shards in flight keep every worker busy while this process reads and yields
            if len(window) > (workers if pool is not None else 0):
                yield from _emit(window.popleft(), fields, sample_select, voxel_features)
        while window:
            yield from _emit(window.popleft(), fields, sample_select, voxel_features)
    finally:
        for shard in window:
            shard.h.close()
        if own is not None:
            own.shutdown(cancel_futures=True)


@dataclass
class _Shard:
    """One open, verified shard between `_prepare` and `_emit`."""

    ti: int
    task: dict
    path: Path
    h: object
    frame_arrays: dict
    sc_all: np.ndarray | None = None
    sc_sel: object = None  # (F, k, D) float16, or a Future of it


def _prepare(ds: Dataset, split: str, ti: int, task: dict, fields, sample_select, sc_rows: bool, pool) -> _Shard:
    """Open and verify a shard, read its per-frame arrays and start its shape-context rows (in ``pool``)."""
    path = ds.root / task["file"]
    h = _open_shard(ds, task, split)
    try:
        frame_arrays = {}
        for f in fields:
            if f in FRAME_FIELDS:
                a = _read(h, FRAME_FIELDS[f], path)
                frame_arrays[f] = a.astype(str) if f == "sequence" else a
        F = int(task["n_frames"])
        if frame_arrays and len(next(iter(frame_arrays.values()))) != F:
            raise DatasetError(f"{path}: {len(next(iter(frame_arrays.values())))} frames, "
                               f"manifest says n_frames={F}")
        shard = _Shard(ti, task, path, h, frame_arrays)
        # version-2 shards store no contexts: computed (and cached) for the whole shard at once, or
        # only the selected rows when a selection leaves some out and no full cache exists
        if "shape_context" in fields and "samples/shape_context" not in h:
            sels = None
            if sample_select is not None and sc_rows:
                S = int(h["samples/index"].shape[1])
                sels = [np.asarray(sample_select(ti, fi, S)) for fi in range(F)]
                if all(len(s) == S for s in sels) or (ds.sc_cache and task.get("sha256")
                                                      and _full_cache(ds, task, h).is_file()):
                    sels = None
            if sels is None:
                shard.sc_all = sc_cache.shape_contexts(h, ds.root, task, cache=ds.sc_cache)
            else:
                shard.sc_sel = _selected_contexts(ds, h, task, sels, pool)
        return shard
    except BaseException:
        h.close()
        raise


def _emit(shard: _Shard, fields, sample_select, feature_config=None) -> Iterator[dict]:
    """Yield the frames of a `_prepare`d shard, then close it."""
    h, path, task = shard.h, shard.path, shard.task
    try:
        sc_sel = shard.sc_sel.result() if hasattr(shard.sc_sel, "result") else shard.sc_sel
        need_vox = "points" in fields or "voxel_features" in fields
        if "voxel_features" in fields:
            from models.descriptors.voxel_features import VoxelFeatureConfig, voxel_features

            feature_config = feature_config or VoxelFeatureConfig()
        if need_vox:
            offsets = _read(h, "frames/voxel_offset", path)
            origin = _read(h, "frames/grid_origin", path)
            vsize = float(h.attrs["voxel_size"])
        for fi in range(int(task["n_frames"])):
            out = {"_task": task["key"], "_frame": fi}
            for f, a in shard.frame_arrays.items():
                out[f] = a[fi]
            sel = None
            if any(f in SAMPLE_FIELDS for f in fields):
                index = _read(h, "samples/index", path, fi)
                sel = (np.arange(len(index)) if sample_select is None
                       else np.asarray(sample_select(shard.ti, fi, len(index))))
                if "index" in fields:
                    out["index"] = index[sel]
                if "label" in fields:
                    out["label"] = _read(h, "samples/label", path, fi)[sel]
                if sc_sel is not None:
                    out["shape_context"] = sc_sel[fi]
                elif "shape_context" in fields:
                    out["shape_context"] = (_read(h, "samples/shape_context", path, fi) if shard.sc_all is None
                                            else shard.sc_all[fi])[sel]
                if need_vox:
                    # The frame's voxel block is small (~40K x 3 int16); read it whole and index.
                    hull = _read(h, "voxels/ijk", path, slice(offsets[fi], offsets[fi + 1]))
                    if "points" in fields:
                        ijk = hull[index[sel]]
                        out["points"] = (origin[fi] + (ijk.astype(np.float32) + 0.5) * vsize).astype(np.float32)
                    if "voxel_features" in fields:     # the whole hull's geodesics, at the kept samples
                        out["voxel_features"] = voxel_features(hull, vsize, index[sel], feature_config)
            yield out
    finally:
        h.close()


def _full_cache(ds: Dataset, task: dict, h) -> Path:
    return sc_cache.cache_path(ds.root, task, h)


#: workers -> the pool of an enclosing `shared_workers`
_SHARED: dict = {}


@contextlib.contextmanager
def shared_workers(workers: int):
    """Reads inside the block share one pool of ``workers`` processes instead of spawning one per read
    (``train`` reads val, test and train; each spawn re-imports numpy and the kernels, ~2 s)."""
    if workers <= 1 or int(workers) in _SHARED:
        yield
        return
    pool = _SHARED[int(workers)] = _pool(workers)
    try:
        yield
    finally:
        del _SHARED[int(workers)]
        pool.shutdown(cancel_futures=True)


def _pool(workers: int):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # spawn: the parent may hold threads (BLAS, tqdm) that a fork would copy mid-state
    return ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn"))


def _selected_contexts(ds: Dataset, h, task: dict, sels: list, pool):
    """(F, k, D) float16: frame f's shape-context rows ``sels[f]`` of a version-2 shard, equal to the
    full computation's (``shape_context(..., rows=)``); cached per shard and selection under ``.cache/``.
    With a ``pool``, a Future of it: the shard is one job, which also writes the cache, so this process
    only reads while the workers bin pairs and compress."""
    import hashlib

    bind = b""
    sel = np.stack([np.asarray(s, dtype=np.int64) for s in sels])
    cfg = fmt.descriptor_config(h)
    shape = sel.shape + (cfg.sc_dim,)
    path = None
    if ds.sc_cache and task.get("sha256"):
        full = _full_cache(ds, task, h)
        digest = hashlib.sha256(sel.tobytes()).hexdigest()[:16]
        path = full.with_name(full.name.replace(sc_cache.CACHE_SUFFIX, f"-rows-{digest}{sc_cache.CACHE_SUFFIX}"))
        bind = sc_cache.cache_binding(task, h, sel)
        a = sc_cache.read_cached_array(path, shape, bind, sel)
        if a is not None:
            bad = sc_cache.check_cached_rows(h, a, sel)
            if bad is None:
                return a
            log.warning("%s: cache %s; recomputing it", path, bad)
    off = fmt.read(h, "frames/voxel_offset")
    origin = fmt.read(h, "frames/grid_origin").astype(np.float64)
    root = fmt.read(h, "frames/root")
    yaw = fmt.read(h, "frames/orientation")[:, 2]
    index = fmt.read(h, "samples/index")
    vs = float(h.attrs["voxel_size"])
    frames = []
    for f in range(len(sel)):
        ijk = fmt.read(h, "voxels/ijk", slice(int(off[f]), int(off[f + 1])))   # one frame's voxels at a time
        pts = origin[f] + (ijk[index[f]].astype(np.float64) + 0.5) * vs
        frames.append((pts, sel[f], np.asarray(root[f], np.float64), float(yaw[f])))
    job = (frames, cfg, shape, path, bind if path is not None else b"", sel)
    return _shard_rows(job) if pool is None else pool.submit(_shard_rows, job)


def _shard_rows(job) -> np.ndarray:
    """Picklable job: a shard's ``(frames, config, shape, cache path or None, binding, selection)`` ->
    (F, k, D) float16 rows; writes the cache (atomically; a read-only dataset just goes uncached)."""
    frames, cfg, shape, path, bind, sel = job
    a = np.stack([_frame_rows((*f[:4], cfg)) for f in frames]) if frames else np.empty(shape, np.float16)
    if path is not None:
        sc_cache.write_cached_array(path, a, bind, sel)
    return a


def _frame_rows(job) -> np.ndarray:
    """Picklable job: ``(sampled points (n, 3) metres, rows, root (3,), yaw, config)`` -> float16 rows,
    as the dataset's ``shape_context(...).astype(float16)`` gives them."""
    from models.descriptors.shape_context import shape_context

    points, rows, root, yaw, cfg = job
    return shape_context(points, np.arange(len(points)), root, yaw, config=cfg, rows=rows).astype(np.float16)


#: float16 bit pattern -> its float32 value (numpy's own conversion, tabulated: a lookup is ~2x faster)
_F16_TO_F32 = np.arange(1 << 16, dtype=np.uint16).view(np.float16).astype(np.float32)


def _to_float32(parts: list, tails: list | None = None, repeat: int = 1) -> np.ndarray:
    """float16 (k, D) blocks -> one (n, D) float32 array, converted straight into place (no float32 copy
    per frame, then a second one for the concatenation). ``tails``: (k, m) blocks written ``repeat`` times
    after each row's D columns, so the part inputs ``[shape context | features]`` are made in place too."""
    n = sum(len(p) for p in parts)
    D = parts[0].shape[1]
    m = 0 if tails is None else tails[0].shape[1]
    out = np.empty((n, D + m * repeat), dtype=np.float32)
    row = 0
    for i, p in enumerate(parts):
        np.take(_F16_TO_F32, np.asarray(p, dtype=np.float16).view(np.uint16), out=out[row:row + len(p), :D])
        for r in range(repeat if m else 0):
            out[row:row + len(p), D + r * m:D + (r + 1) * m] = tails[i]
        row += len(p)
    return out


def _sample_nbytes(fields, sc_dim: int, feature_config=None, appended: bool = False) -> int:
    """Bytes one sampled voxel costs in ``load_split``'s output (``feature_config``: the voxel features'
    ``VoxelFeatureConfig``, None: its defaults; ``appended``: their block also follows the shape context)."""
    from models.descriptors.voxel_features import VoxelFeatureConfig

    cfg = feature_config or VoxelFeatureConfig()
    per = {"shape_context": 4 * (sc_dim + (cfg.dim if appended else 0)), "label": 1, "points": 12, "index": 4,
           "voxel_features": 4 * cfg.n_features}
    return sum(per[f] for f in fields if f in per) + 8  # + the frame-of-sample index


def load_split(dataset, split: str, fields=("shape_context", "label"), max_memory=None,
               rng: np.random.Generator | None = None, voxels_per_frame: int | None = None,
               max_frames: int | None = None, workers: int = 1, sc_rows: bool = True,
               part_features=None) -> dict:
    """Stack a split into arrays, subsampling each frame's sampled voxels to fit ``max_memory``.

    Returns a dict: frame fields stacked to (F, ...); sample fields concatenated to (n, ...) with
    ``shape_context`` as float32 (what scikit-learn fits on, so no second copy is made);
    ``frame_of_sample`` (n,) int64 row into the frame arrays; ``task`` (F,) manifest keys;
    ``voxels_per_frame`` (the k used). The k voxels of a frame are the same for the same ``rng`` seed
    whatever the iteration order (each frame's choice derives from the seed, its task and frame index).
    ``max_memory``: bytes or "4GB"; ``voxels_per_frame`` caps k further; ``max_frames`` keeps an
    evenly spaced subset of frames (for benchmarks). ``workers``, ``sc_rows``: see ``iter_frames``.
    ``part_features``: a ``VoxelFeatureConfig``: with ``shape_context`` asked for, the result holds
    ``part_inputs`` (n, D + its dim) float32, each kept voxel's shape context with its geodesic features
    appended as the part classifier takes them (``models.descriptors.voxel_features.part_inputs``), in
    place of ``shape_context``; the same voxels are kept as without it when the memory budget allows.
    """
    ds = open_dataset(dataset)
    _check_split(split)
    rng = np.random.default_rng(0) if rng is None else rng
    base = int(rng.integers(0, 2**63 - 1))
    fields = tuple(fields)
    if part_features is not None and "shape_context" in fields and "voxel_features" not in fields:
        fields += ("voxel_features",)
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
    fdim = part_features.dim if part_features is not None and "shape_context" in fields else 0
    if budget is not None and sample_fields:
        frame_bytes = F_total * 4 * 64 * len(frame_fields)  # small, rough
        per_sample = _sample_nbytes(sample_fields, sc_dim, part_features, bool(fdim))
        k_fit = (budget - frame_bytes) // (F_total * per_sample)
        if k_fit < 1:
            need = frame_bytes + F_total * per_sample
            raise HullforgeError(f"max_memory (--max-memory, the share for split {split!r}): {budget} bytes "
                                 f"cannot hold even one voxel per frame for its {F_total} frames; expected at "
                                 f"least {need}")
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
    for rec in iter_frames(ds, split, fields, sample_select=select if sample_fields else None,
                           workers=workers, sc_rows=sc_rows, voxel_features=part_features):
        g_index += 1
        if keep_frames is not None and (g_index - 1) not in keep_frames:
            continue
        for f in frame_fields:
            frame_out[f].append(rec[f])
        for f in sample_fields:
            sample_out[f].append(rec[f])
        if sample_fields:
            fos.append(np.full(len(rec[sample_fields[0]]), row, np.int64))
        keys.append(rec["_task"])
        row += 1
    assert all(key in task_ids for key in keys)
    out = {f: np.stack(v) for f, v in frame_out.items()}
    if fdim:
        out["part_inputs"] = _to_float32(sample_out.pop("shape_context"), sample_out["voxel_features"],
                                         part_features.repeat)
    for f, v in sample_out.items():
        out[f] = _to_float32(v) if f == "shape_context" else np.concatenate(v)
    if sample_fields:
        out["frame_of_sample"] = np.concatenate(fos)
    out["task"] = np.array(keys)
    out["voxels_per_frame"] = k
    out["split"] = split
    return out


def _sample_shape(ds: Dataset, task: dict, split: str) -> tuple[int, int]:
    with _open_shard(ds, task, split) as h:
        return fmt.sample_dims(h)
