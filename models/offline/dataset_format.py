"""The on-disk dataset format (docs/dataset_format.md): its one owner.

Why one module, in ``models``: the generator writes shards, training and the previews read them, and the
test fixture fakes them; each used to spell the HDF5 paths, dtypes and attributes itself. Here are the
layout (:data:`LAYOUT`), the manifest fields the readers rely on (:func:`validate_manifest`), the one
deterministic shard writer (:func:`shard_bytes` + :func:`write_shard`), the shard opener that verifies
what it opens (:func:`open_shard`), the split check and the merged ``dataset.h5`` (write and a verified
open).

Same arrays -> same bytes, on any machine: a shard is built in memory (h5py on a BytesIO) with a pinned
file format (``libver=("v110", "v110")``), no object timestamps, attribute creation order tracked and
fixed chunk shapes and gzip levels; written with ``write_bytes_atomic``, so the manifest's sha256 is of
exactly what is on disk.

Versions: ``hullforge-shard/1`` stores ``samples/shape_context`` (F, S, 1600) float16, ~95 % of a shard;
``hullforge-shard/2`` (what the generator writes now) stores instead the descriptor settings in the root
attribute ``descriptors``, and readers compute the contexts from what the shard already holds -- the
voxels, the sample indices, root and yaw -- with ``models.descriptors.shape_context.shape_context``
(``models.offline.shape_context_cache.shape_contexts``),
cached per shard under ``<dataset>/.cache/`` keyed by the shard's sha256 and
the settings. Both versions read the same through every reader.

Integrity: a shard is opened only after its bytes hashed to the manifest's sha256 (``verify="full"``:
the bytes hashed are the bytes parsed, opened from memory), or after its size, mtime, ctime and inode
matched a record written by an earlier full verification (``verify="fast"``, records in
``.verified.json`` in the dataset folder; a record younger than :data:`RACY_SECONDS` than the file is
not trusted, because file times are coarse). A missing, truncated or changed shard is a
:class:`ShardError` naming the file, never zeros and never a raw ``OSError``. Before anything is read,
every dataset's declared shape must match the manifest's ``n_frames`` / ``n_voxels`` and the frame and
voxel limits, and its bytes must be stored (:func:`check_declared`), so what a shard decodes to is
bounded by its size; voxels are read a frame at a time.

Caches are derived data and never trusted: ``models.offline.shape_context_cache`` binds each entry to
its shard and settings and recomputes random rows on every read.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from models.body.parts import N_PARTS
from models.body.skeleton import H36M_NAMES
from models.errors import HullforgeError
from models.store.files import write_bytes_atomic, write_json_atomic
from models.store.names import UnsafeNameError, check_name, path_under

log = logging.getLogger(__name__)

__all__ = [
    "MANIFEST_FORMAT", "SHARD_FORMAT", "SHARD_FORMAT_V1", "SHARD_FORMATS", "MERGED_FORMAT", "CACHE_DIR",
    "MANIFEST", "MERGED", "RIG", "SHARD_DIR", "VERIFIED",
    "SPLITS", "LAYOUT", "FRAME_FIELDS", "SHARD_ATTRS", "VERIFY_MODES", "DatasetError", "ShardError", "Field",
    "shard_bytes", "shard_entry", "write_shard", "shard_file", "shard_path", "open_shard", "verify_shard",
    "check_split", "read", "read_frame", "unpack_masks", "validate_manifest", "write_merged", "open_merged",
    "descriptor_config", "sample_dims", "check_declared", "MAX_FRAMES_PER_SHARD", "MAX_VOXELS_PER_FRAME",
]

MANIFEST_FORMAT = "hullforge-dataset/1"
SHARD_FORMAT_V1 = "hullforge-shard/1"
SHARD_FORMAT = "hullforge-shard/2"
SHARD_FORMATS = (SHARD_FORMAT_V1, SHARD_FORMAT)
MERGED_FORMAT = "hullforge-merged/1"
MANIFEST = "manifest.json"
MERGED = "dataset.h5"
RIG = "rig.json"
SHARD_DIR = "shards"
VERIFIED = ".verified.json"
CACHE_DIR = ".cache"
SPLITS = ("train", "val", "test")
VERIFY_MODES = ("full", "fast")
RACY_SECONDS = 2.0
LIBVER = ("v110", "v110")
VOXEL_CHUNK = 1 << 16
GZIP_LEVEL = 4
#: Root attributes of a shard, in the order written (``format`` first, added by the writer).
SHARD_ATTRS = ("key", "subject", "sequence", "split", "seed", "config_sha256", "voxel_size",
               "orientation_convention")


@dataclass(frozen=True)
class Field:
    """One HDF5 dataset of a shard. ``axis``: what its leading axis counts (F frames, F+1, N voxels)."""

    path: str
    dtype: str
    axis: str
    units: str | None = None
    chunk: str | None = None  # None (contiguous), "voxels" (row blocks) or "frame" (one frame a chunk)
    optional: bool = False


_W = "metres, world"
#: Every dataset of a shard, in write order (the order is part of the bytes).
LAYOUT: tuple[Field, ...] = (
    Field("frames/subject", "int32", "F"),
    Field("frames/sequence", "S32", "F"),
    Field("frames/frame", "int32", "F", "frame index in the resampled sequence"),
    Field("frames/shape", "float32", "F", "PCA coefficients"),
    Field("frames/orientation", "float32", "F", "radians"),
    Field("frames/root", "float32", "F", _W),
    Field("frames/joints", "float32", "F", _W),
    Field("frames/bone_heads", "float32", "F", _W),
    Field("frames/bone_tails", "float32", "F", _W),
    Field("frames/rotations", "float32", "F", "local bone rotations, models.body.skeleton convention"),
    Field("frames/cylindrical", "float32", "F"),
    Field("frames/grid_origin", "float32", "F", _W),
    Field("frames/voxel_offset", "int64", "F+1"),
    Field("voxels/ijk", "int16", "N", "grid cells; centre = origin + (ijk + 0.5) * voxel_size", "voxels"),
    Field("voxels/label", "int8", "N", "models.body.parts.PARTS index", "voxels"),
    Field("samples/index", "int32", "F", "rows within the frame's voxels"),
    Field("samples/label", "int8", "F"),
    Field("samples/shape_context", "float16", "F", "vote fractions (each row sums to 1)", "frame", optional=True),
    Field("silhouettes/masks", "uint8", "F", "np.packbits(mask, axis=-1) per camera", "frame", optional=True),
)
_BY_PATH = {f.path: f for f in LAYOUT}
#: Per-frame fields by short name -> HDF5 path (what readers ask for).
FRAME_FIELDS = {f.path.split("/")[1]: f.path for f in LAYOUT if f.path.startswith("frames/")
                and f.path != "frames/voxel_offset"}
_TASK_KEYS = {"key": str, "split": str, "subject": int, "file": str, "n_frames": int}


class DatasetError(HullforgeError):
    """The dataset on disk does not match the documented format; the message names file and field."""


class ShardError(DatasetError):
    """One shard is missing, truncated, changed or malformed; ``path`` names it."""

    def __init__(self, path, message: str):
        super().__init__(f"{path}: {message}")
        self.path = Path(path)


# ------------------------------------------------------------------------------------- writing
def _group(parent: h5py.Group, name: str) -> h5py.Group:
    """A group without modification times (h5py's create_group has no track_times switch)."""
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    gid = h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl)
    return h5py.Group(gid)


def _check_arrays(arrays: Mapping[str, np.ndarray], key) -> tuple[int, int]:
    unknown = sorted(set(arrays) - set(_BY_PATH))
    if unknown:
        raise DatasetError(f"shard {key}: unknown dataset(s) {unknown}; the layout has {sorted(_BY_PATH)}")
    missing = [f.path for f in LAYOUT if not f.optional and f.path not in arrays]
    if missing:
        raise DatasetError(f"shard {key}: missing dataset(s) {missing}")
    F = len(arrays["frames/subject"])
    if F == 0:
        raise DatasetError(f"shard {key}: no frames")
    N = len(arrays["voxels/ijk"])
    off = np.asarray(arrays["frames/voxel_offset"])
    if off.shape != (F + 1,) or off[0] != 0 or off[-1] != N or np.any(np.diff(off) < 0):
        raise DatasetError(f"shard {key}: frames/voxel_offset must be (F+1,) non-decreasing from 0 to {N}")
    want = {"F": F, "F+1": F + 1, "N": N}
    for p, a in arrays.items():
        if len(a) != want[_BY_PATH[p].axis]:
            raise DatasetError(f"shard {key}: {p} has {len(a)} rows, expected {want[_BY_PATH[p].axis]}")
    idx = np.asarray(arrays["samples/index"])
    if idx.size and (idx.min() < 0 or np.any(idx.max(axis=1) >= np.diff(off))):
        raise DatasetError(f"shard {key}: samples/index must be rows within each frame's voxels")
    return F, N


def shard_bytes(arrays: Mapping[str, np.ndarray], attrs: Mapping[str, object],
                silhouette_width: int | None = None) -> bytes:
    """The HDF5 bytes of one shard: ``arrays`` by layout path (cast to the layout dtypes), root ``attrs``
    (every name in :data:`SHARD_ATTRS`). ``silhouette_width`` (pixels before packbits) is required with
    ``silhouettes/masks``. With ``samples/shape_context`` the shard is version 1; without, version 2
    and ``attrs["descriptors"]`` (the ``DescriptorConfig`` as a dict) is required."""
    key = attrs.get("key")
    missing = [a for a in SHARD_ATTRS if a not in attrs]
    if missing:
        raise DatasetError(f"shard {key}: missing root attribute(s) {missing}")
    v1 = "samples/shape_context" in arrays
    if not v1:
        if not isinstance(attrs.get("descriptors"), dict):
            raise DatasetError(f"shard {key}: without samples/shape_context, attrs['descriptors'] must be the "
                               "descriptor settings (a dict)")
        attrs = {**attrs, "descriptors": _descriptor_json(attrs["descriptors"])}
    try:
        check_name("shard key", key)
    except UnsafeNameError as exc:
        raise DatasetError(str(exc)) from None
    if "silhouettes/masks" in arrays and silhouette_width is None:
        raise DatasetError(f"shard {key}: silhouettes/masks needs silhouette_width")
    F, N = _check_arrays(arrays, key)
    bio = io.BytesIO()
    with h5py.File(bio, "w", libver=LIBVER, track_order=True) as f:
        f.attrs["format"] = SHARD_FORMAT_V1 if v1 else SHARD_FORMAT
        for k in SHARD_ATTRS:
            f.attrs[k] = attrs[k]
        for k, v in attrs.items():
            if k not in SHARD_ATTRS and k != "format":
                f.attrs[k] = v
        groups: dict[str, h5py.Group] = {}
        for fld in LAYOUT:
            if fld.path not in arrays:
                continue
            gname, name = fld.path.split("/")
            if gname not in groups:
                groups[gname] = _group(f, gname)
            data = np.ascontiguousarray(arrays[fld.path]).astype(fld.dtype, copy=False)
            kw: dict = {"track_times": False}
            if fld.chunk and data.size:
                chunks = (min(VOXEL_CHUNK, max(N, 1)),) + data.shape[1:] if fld.chunk == "voxels" else \
                    (1,) + data.shape[1:]
                kw.update(chunks=chunks, compression="gzip", compression_opts=GZIP_LEVEL, shuffle=True)
            d = groups[gname].create_dataset(name, data=data, **kw)
            if fld.units:
                d.attrs["units"] = fld.units
            if fld.path == "frames/orientation":
                d.attrs["convention"] = attrs["orientation_convention"]
            elif fld.path == "frames/joints":
                d.attrs["names"] = np.array([n.encode() for n in H36M_NAMES], dtype="S16")
            elif fld.path == "silhouettes/masks":
                d.attrs["width"] = int(silhouette_width)
            # Close it now: a dataset's chunks are flushed (and their file space allocated) when it is
            # closed, so when it closes is part of the bytes.
            d.id.close()
            del d
    return bio.getvalue()


def _descriptor_json(d: Mapping) -> str:
    from models.descriptors.shape_context import DescriptorConfig

    return json.dumps(DescriptorConfig.from_dict(dict(d)).to_dict(), sort_keys=True, separators=(",", ":"))


def shard_entry(data: bytes) -> dict:
    """The manifest fields of a shard's bytes: sha256, bytes, n_frames, n_voxels (read from the bytes)."""
    with _open_h5(Path("<shard bytes>"), data) as h:
        n_frames, n_voxels = int(h["frames/subject"].shape[0]), int(h["voxels/ijk"].shape[0])
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data), "n_frames": n_frames,
            "n_voxels": n_voxels}


def write_shard(root, file: str, data: bytes, sha256: str | None = None) -> Path:
    """Write shard bytes atomically to ``root/file`` (validated, inside root); if ``sha256`` is given
    the bytes must hash to it (bytes that travelled from a remote worker are checked on arrival)."""
    path = shard_path(root, file)
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise ShardError(path, f"received bytes do not hash to {sha256}; not written")
    write_bytes_atomic(path, data)
    return path


# ------------------------------------------------------------------------------------- paths
def shard_file(key: str) -> str:
    """The manifest ``file`` of a task: ``shards/<key>.h5`` (the key checked as a path component)."""
    return f"{SHARD_DIR}/{check_name('shard key', key)}.h5"


def shard_path(root, file: str) -> Path:
    """``root/file`` for a manifest ``file`` entry, refused unless it is ``shards/<safe name>.h5``."""
    parts = str(file).split("/")
    try:
        if len(parts) != 2 or parts[0] != SHARD_DIR or not parts[1].endswith(".h5"):
            raise UnsafeNameError(f"shard file {file!r}: expected '{SHARD_DIR}/<name>.h5'")
        check_name("shard file", parts[1])
        return path_under(root, SHARD_DIR, parts[1])
    except UnsafeNameError as exc:
        raise DatasetError(str(exc)) from None


# ------------------------------------------------------------------------------------- verified open
def _records_path(root: Path) -> Path:
    return Path(root) / VERIFIED


def _load_records(root: Path) -> dict:
    try:
        doc = json.loads(_records_path(root).read_text(encoding="utf-8"))
        return doc if isinstance(doc, dict) else {}
    except (OSError, ValueError):
        return {}


def _stat_key(st: os.stat_result) -> dict:
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "ctime_ns": st.st_ctime_ns, "ino": st.st_ino}


def _record_ok(root: Path, file: str, sha256: str, st: os.stat_result) -> bool:
    rec = _load_records(root).get(file)
    if not isinstance(rec, dict) or rec.get("sha256") != sha256:
        return False
    if any(rec.get(k) != v for k, v in _stat_key(st).items()):
        return False
    # racy: a change within the file-time granularity of the verification would keep the same times
    return int(rec.get("verified_ns", 0)) - max(st.st_mtime_ns, st.st_ctime_ns) > RACY_SECONDS * 1e9


def _save_record(root: Path, file: str, sha256: str, st: os.stat_result, verified_ns: int) -> None:
    recs = _load_records(root)
    recs[file] = {"sha256": sha256, "verified_ns": verified_ns, **_stat_key(st)}
    try:
        write_json_atomic(_records_path(root), recs)
    except OSError as exc:  # a read-only dataset is fine: fast mode just stays slow
        log.debug("cannot write %s: %s", _records_path(root), exc)


def _check_task_entry(task: Mapping, path: Path) -> tuple[str, int | None]:
    sha = task.get("sha256")
    if not isinstance(sha, str) or len(sha) != 64 or sha.strip("0123456789abcdef"):   # it names cache files
        raise ShardError(path, f"task {task.get('key')!r} has no sha256 in the manifest (not built; rerun "
                               "'hullforge datasets build')")
    size = task.get("bytes")
    return sha, int(size) if isinstance(size, int) and not isinstance(size, bool) else None


def _read_verified(root: Path, task: Mapping, path: Path, verify: str) -> bytes | None:
    """The shard's verified bytes (full mode or an untrusted record), or None when a record vouches."""
    if verify not in VERIFY_MODES:
        raise ValueError(f"verify={verify!r}: expected one of {VERIFY_MODES}")
    sha, size = _check_task_entry(task, path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ShardError(path, "missing (the manifest lists it; rebuild with 'hullforge datasets build')") from None
    except OSError as exc:
        raise ShardError(path, f"cannot stat ({exc.strerror})") from None
    if size is not None and st.st_size != size:
        raise ShardError(path, f"{st.st_size} bytes, the manifest says {size} (truncated or replaced)")
    if verify == "fast" and _record_ok(root, task["file"], sha, st):
        return None
    t0 = time.time_ns()
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ShardError(path, f"cannot read ({exc.strerror})") from None
    actual = hashlib.sha256(data).hexdigest()
    if actual != sha:
        raise ShardError(path, f"sha256 {actual[:16]}... differs from the manifest's {sha[:16]}... "
                               "(corrupt or changed)")
    if verify == "fast":
        st2 = path.stat()
        if _stat_key(st2) == _stat_key(st):
            _save_record(root, task["file"], sha, st, t0)
    return data


def _open_h5(path: Path, data: bytes | None) -> h5py.File:
    try:
        if data is None:
            return h5py.File(path, "r")
        h = h5py.File(h5py.h5f.open_file_image(data), "r")
    except OSError as exc:
        raise ShardError(path, f"not a readable HDF5 file ({exc})") from None
    h._source_path = str(path)    # an image of verified bytes is named "file_image_N": errors name the shard
    return h


def _filename(h) -> str:
    """The file an open shard was read from (its path also when opened from verified bytes in memory)."""
    return getattr(h, "_source_path", None) or h.filename


def _outside_reads(h: h5py.File, allowed: Mapping[str, str] | None = None) -> list[str]:
    """What in ``h`` would read another file: external links, external raw storage, virtual datasets.

    ``allowed`` (dataset.h5): dataset name -> nothing; a virtual dataset named there may view only the
    files in ``allowed[name]`` (the verified shards), each at its own name. Without it nothing may: a
    shard is self-contained, and a link to a file outside the dataset would be read (or a missing one
    read as zeros) past every sha256 check."""
    bad: list[str] = []

    def link(name, lk):
        if isinstance(lk, h5py.ExternalLink):
            bad.append(f"{name!r} is an external link to {lk.filename!r}")

    def obj(name, o):
        if not isinstance(o, h5py.Dataset):
            return
        if o.external:
            bad.append(f"dataset {name!r} keeps its data in another file ({o.external[0][0]!r})")
        if o.is_virtual:
            files = None if allowed is None else allowed.get(name)
            for src in o.virtual_sources():
                if files is None or src.file_name not in files or src.dset_name.lstrip("/") != name:
                    bad.append(f"dataset {name!r} views {src.file_name!r}:{src.dset_name!r}"
                               + ("" if allowed is None else ", not one of the dataset's verified shards"))
                    break

    h.visititems_links(link)
    h.visititems(obj)
    return bad


def _attr(h: h5py.File, name: str):
    v = h.attrs.get(name)
    return v.decode() if isinstance(v, bytes) else v


def verify_shard(root, task: Mapping, verify: str = "full") -> None:
    """Raise ``ShardError`` unless the task's shard exists and matches the manifest (sha256 / record)."""
    root = Path(root)
    _read_verified(root, task, shard_path(root, task["file"]), verify)


def open_shard(root, task: Mapping, split: str | None = None, verify: str = "full") -> h5py.File:
    """Open a task's shard read-only after verifying it (module docstring) and checking its format and,
    if ``split`` is given, that shard and manifest both say ``split``."""
    root = Path(root)
    path = shard_path(root, task["file"])
    h = _open_h5(path, _read_verified(root, task, path, verify))
    try:
        _check_open(h, task, path, split)
    except BaseException:
        h.close()
        raise
    return h


def _check_open(h: h5py.File, task: Mapping, path: Path, split: str | None = None) -> None:
    """The format checks of an open shard: no reads outside it, a known format, the split, declared shapes."""
    bad = _outside_reads(h)
    if bad:
        raise ShardError(path, f"reads outside the shard: {bad[0]}; refusing it")
    fmt = _attr(h, "format")
    if fmt not in SHARD_FORMATS:
        raise ShardError(path, f"attribute 'format' is {fmt!r}, expected one of {SHARD_FORMATS}")
    if split is not None:
        check_split(h, task, split, path)
    check_declared(h, task, path)


def _check_source(root: Path, task: Mapping) -> None:
    """A verified shard that ``dataset.h5`` views must also be a readable shard of the layout: a virtual
    dataset's read of garbage (a forged shard whose manifest sha256 was updated) fails deep inside h5py."""
    path = shard_path(root, task["file"])
    with _open_h5(path, None) as h:
        _check_open(h, task, path)


#: Bounds on what a shard may declare, checked before anything is read (a 49 KB file can declare a
#: (10^9, 3) voxel table whose unwritten chunks read as zeros). Frames per shard: the generator's
#: ``motions.frames_per_task`` limit; voxels per frame: far above any hull (a 2 m cube at 1 cm is 8e6).
MAX_FRAMES_PER_SHARD = 100_000
MAX_VOXELS_PER_FRAME = 1 << 24
#: Stored datasets must hold their declared bytes: every chunk written, deflate's best ratio (1032:1)
#: bounding what a chunk inflates to, so a shard's arrays decode to at most ~1000x its file size.
MAX_INFLATE_RATIO = 1100
_FILTERS_OK = (h5py.h5z.FILTER_DEFLATE, h5py.h5z.FILTER_SHUFFLE)


def check_declared(h: h5py.File, task: Mapping, path) -> None:
    """Raise ``ShardError`` naming the dataset unless every layout dataset's declared shape matches the
    manifest's ``n_frames`` (and ``n_voxels``), the frame and voxel limits, and its stored bytes (all
    chunks present, only the writer's filters): the bound on memory comes before any allocation."""
    F = task.get("n_frames")
    if not isinstance(F, int) or isinstance(F, bool) or not 1 <= F <= MAX_FRAMES_PER_SHARD:
        raise ShardError(path, f"manifest n_frames {F!r}: expected an integer in [1, {MAX_FRAMES_PER_SHARD}]")
    N = task.get("n_voxels")
    try:
        declared = {f.path: h[f.path] for f in LAYOUT if f.path in h}
    except (KeyError, OSError) as exc:
        raise ShardError(path, f"unreadable dataset header ({exc})") from None
    for fld in LAYOUT:
        if fld.path not in declared and not fld.optional:
            raise ShardError(path, f"dataset {fld.path!r} missing")
    n_vox = declared["voxels/ijk"].shape[0] if declared["voxels/ijk"].ndim else -1
    if N is not None and N != n_vox:
        raise ShardError(path, f"dataset 'voxels/ijk' declares {n_vox} rows, the manifest's n_voxels is {N!r}")
    if not 0 <= n_vox <= F * MAX_VOXELS_PER_FRAME:
        raise ShardError(path, f"dataset 'voxels/ijk' declares {n_vox} rows, expected at most "
                               f"{MAX_VOXELS_PER_FRAME} per frame x {F} frames")
    want = {"F": F, "F+1": F + 1, "N": n_vox}
    for name, d in declared.items():
        fld = _BY_PATH[name]
        shape = d.shape or ()
        if len(shape) < 1 or shape[0] != want[fld.axis]:
            raise ShardError(path, f"dataset {name!r} declares shape {shape}, expected {want[fld.axis]} rows "
                                   f"({fld.axis}, from the manifest's n_frames={F})")
        per_row = int(np.prod(shape[1:], dtype=np.float64))
        if per_row * d.dtype.itemsize > MAX_VOXELS_PER_FRAME * 8:
            raise ShardError(path, f"dataset {name!r} declares rows of shape {shape[1:]}, expected at most "
                                   f"{MAX_VOXELS_PER_FRAME * 8} bytes a row")
        nbytes = int(np.prod(shape, dtype=np.float64)) * d.dtype.itemsize
        if nbytes == 0:
            continue
        plist = d.id.get_create_plist()
        filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
        if any(f not in _FILTERS_OK for f in filters):
            raise ShardError(path, f"dataset {name!r} uses HDF5 filter(s) {filters}; expected only deflate "
                                   "and shuffle")
        stored = d.id.get_storage_size()
        if d.chunks is not None:
            n_chunks = int(np.prod([-(-s // c) for s, c in zip(shape, d.chunks, strict=True)], dtype=np.float64))
            if d.id.get_num_chunks() != n_chunks:
                raise ShardError(path, f"dataset {name!r} declares shape {shape} but stores "
                                       f"{d.id.get_num_chunks()} of its {n_chunks} chunks")
        if stored * (MAX_INFLATE_RATIO if filters else 1) < nbytes:
            raise ShardError(path, f"dataset {name!r} declares shape {shape} ({nbytes} bytes) but stores "
                                   f"{stored} bytes")
    off = read(h, "frames/voxel_offset")
    per = np.diff(off)
    if off[0] != 0 or off[-1] != n_vox or per.size and (per.min() < 0 or per.max() > MAX_VOXELS_PER_FRAME):
        raise ShardError(path, f"dataset 'frames/voxel_offset' must rise from 0 to {n_vox} by at most "
                               f"{MAX_VOXELS_PER_FRAME} a frame")


def check_split(h: h5py.File, task: Mapping, split: str, path) -> None:
    """The split guard: the shard's own ``split`` attribute and its manifest task must both be ``split``."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {SPLITS}")
    ssplit = _attr(h, "split")
    if ssplit != split or task.get("split") != split:
        raise DatasetError(f"{path}: shard split {ssplit!r} / manifest split {task.get('split')!r}, "
                           f"but split {split!r} was requested; refusing to mix splits")


def read(h: h5py.File, name: str, sl=slice(None)):
    """``h[name][sl]``; a missing dataset, an unreadable chunk or values outside the layout's range (see
    ``check_values``) are a ``ShardError`` naming the file and the dataset."""
    try:
        a = h[name][sl]
    except KeyError:
        raise ShardError(_filename(h), f"dataset {name!r} missing") from None
    except OSError as exc:
        raise ShardError(_filename(h), f"dataset {name!r} unreadable ({exc})") from None
    check_values(h, name, a, sl)
    return a


_LABELS = ("voxels/label", "samples/label")


def check_values(h: h5py.File, name: str, a, sl=slice(None)) -> None:
    """``ShardError`` unless what was read is what the writer can write: finite floats, part indices in
    0 .. N_PARTS - 1, sample indices within their frame's voxels. A shard rewritten with its manifest's
    sha256 updated passes the hash; its values must still fail here, naming the file and the dataset, not
    later inside scikit-learn, the carve or the shape-context kernel."""
    a = np.asarray(a)
    if a.size == 0:
        return
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ShardError(_filename(h), f"dataset {name!r}: non-finite values (NaN or infinity), expected finite "
                                     "numbers")
    if name in _LABELS and (a.min() < 0 or a.max() >= N_PARTS):
        raise ShardError(_filename(h), f"dataset {name!r}: labels {int(a.min())}..{int(a.max())}, expected part "
                                     f"indices 0..{N_PARTS - 1}")
    if name == "samples/index":
        off_name = "frames/voxel_offset_global" if "frames/voxel_offset_global" in h else "frames/voxel_offset"
        frames = np.atleast_1d(np.arange(h[off_name].shape[0] - 1)[sl])
        rows = np.atleast_2d(a)
        lo = int(frames.min()) if frames.size else 0
        off = h[off_name][lo:int(frames.max()) + 2] if frames.size else np.zeros(1, np.int64)
        counts = np.diff(off)[frames - lo]
        if len(frames) != len(rows) or rows.min() < 0 or (rows.max(axis=1) >= counts).any():
            raise ShardError(_filename(h), f"dataset {name!r}: sample indices outside their frame's voxels, "
                                         "expected rows 0 .. n_voxels - 1 of each frame")


def read_frame(h5: h5py.File, f: int) -> dict:
    """Frame ``f`` of an open shard or of ``dataset.h5`` as a dict of numpy arrays (metres, radians).

    Keys: the ``frames/*`` names, plus ``ijk``, ``label`` (its voxels), ``centres`` (N, 3) metres,
    ``sample_index``, ``sample_label``, ``shape_context`` (S, D) float32, ``masks`` (C, H, W) bool if stored.
    """
    fr = h5["frames"]
    n = fr["subject"].shape[0]
    if not 0 <= f < n:
        raise IndexError(f"{_filename(h5)}: frame {f} out of range [0, {n})")
    out = {k: read(h5, f"frames/{k}", f) for k in fr if k not in ("voxel_offset", "voxel_offset_global")}
    off = "frames/voxel_offset_global" if "voxel_offset_global" in fr else "frames/voxel_offset"
    a, b = (int(x) for x in read(h5, off, slice(f, f + 2)))
    out["ijk"] = read(h5, "voxels/ijk", slice(a, b))
    out["label"] = read(h5, "voxels/label", slice(a, b))
    vs = float(h5.attrs["voxel_size"])
    out["voxel_size"] = vs
    out["centres"] = out["grid_origin"].astype(np.float64) + (out["ijk"].astype(np.float64) + 0.5) * vs
    out["sample_index"] = read(h5, "samples/index", f)
    out["sample_label"] = read(h5, "samples/label", f)
    if "samples/shape_context" in h5:
        out["shape_context"] = read(h5, "samples/shape_context", f).astype(np.float32)
    else:
        out["shape_context"] = _frame_shape_context(descriptor_config(h5), out["centres"], out["sample_index"],
                                                    out["root"], out["orientation"]).astype(np.float32)
    if "silhouettes/masks" in h5:
        out["masks"] = unpack_masks(h5, read(h5, "silhouettes/masks", f))
    return out


def unpack_masks(h5: h5py.File, packed: np.ndarray) -> np.ndarray:
    """(C, H, ceil(W/8)) packed bits -> (C, H, W) bool, W from the dataset's (or dataset.h5's) attribute."""
    a = h5["silhouettes/masks"].attrs
    w = int(a["width"]) if "width" in a else int(h5.attrs["silhouette_width"])
    return np.unpackbits(packed, axis=-1)[..., :w].astype(bool)


# ------------------------------------------------------------------------------------- shape contexts
def descriptor_config(h: h5py.File):
    """The ``DescriptorConfig`` a version-2 shard (or its dataset.h5) was made with."""
    from models.descriptors.shape_context import DescriptorConfig

    text = _attr(h, "descriptors")
    try:
        return DescriptorConfig.from_dict(json.loads(text))
    except (TypeError, ValueError) as exc:
        raise ShardError(_filename(h), f"attribute 'descriptors' is not a descriptor config ({exc})") from None


def _frame_shape_context(cfg, centres, sample_index, root, orientation) -> np.ndarray:
    from models.descriptors.shape_context import shape_context

    return shape_context(centres, np.asarray(sample_index, dtype=np.int64), np.asarray(root, np.float64),
                         float(orientation[2]), config=cfg).astype(np.float16)


def sample_dims(h: h5py.File) -> tuple[int, int]:
    """(S samples per frame, D shape-context bins) of a shard of either version."""
    if "samples/shape_context" in h:
        shp = h["samples/shape_context"].shape
        if len(shp) != 3:
            raise ShardError(_filename(h), f"'samples/shape_context' has shape {shp}, expected (F, S, D)")
        return int(shp[1]), int(shp[2])
    return int(read(h, "samples/index", 0).shape[0]), int(descriptor_config(h).sc_dim)


# ------------------------------------------------------------------------------------- manifest
def validate_manifest(m, mpath: Path, root: Path, require_files: bool = True) -> None:
    """Raise ``DatasetError`` (naming file and field) unless ``m`` has the structure readers rely on."""
    try:        # a manifest linked in from elsewhere would vouch for shards nobody built here
        path_under(root, Path(mpath).name)
    except UnsafeNameError:
        raise DatasetError(f"{mpath}: a symbolic link out of the dataset folder; expected the dataset's own "
                           "manifest file") from None
    if not isinstance(m, dict):
        raise DatasetError(f"{mpath}: expected a JSON object")
    if m.get("format") != MANIFEST_FORMAT:
        raise DatasetError(f"{mpath}: field 'format' is {m.get('format')!r}, expected {MANIFEST_FORMAT!r}")
    if not isinstance(m.get("id"), str):
        raise DatasetError(f"{mpath}: field 'id' missing or not a string")
    if m.get("name") is not None:
        try:
            check_name("dataset name", m["name"])
        except UnsafeNameError as exc:
            raise DatasetError(f"{mpath}: field 'name': {exc}") from None
    cfg = m.get("config")
    if isinstance(cfg, dict) and cfg.get("descriptors") is not None:
        # training fits with this config and a classifier carries it to the runtime: a broken one must not
        # fall back to the defaults, which would describe voxels otherwise than the shards did
        from models.descriptors.shape_context import DescriptorConfig

        try:
            DescriptorConfig.from_dict(cfg["descriptors"])
        except (TypeError, ValueError, AttributeError) as exc:
            raise DatasetError(f"{mpath}: field 'config.descriptors': {' '.join(str(exc).split())}") from None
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
    files = {}
    for i, t in enumerate(tasks):
        if not isinstance(t, dict):
            raise DatasetError(f"{mpath}: tasks[{i}] is not an object")
        for key, typ in _TASK_KEYS.items():
            if not isinstance(t.get(key), typ) or isinstance(t.get(key), bool):
                raise DatasetError(f"{mpath}: tasks[{i}].{key} missing or not {typ.__name__} (got {t.get(key)!r})")
        if t["split"] not in SPLITS:
            raise DatasetError(f"{mpath}: tasks[{i}].split is {t['split']!r}, expected one of {SPLITS}")
        try:        # readers name files after the key (evaluate's pictures): one safe path component
            check_name("shard key", t["key"])
        except UnsafeNameError as exc:
            raise DatasetError(f"{mpath}: tasks[{i}].key: {exc}") from None
        if owner.get(t["subject"]) != t["split"]:
            raise DatasetError(f"{mpath}: tasks[{i}] ({t['key']}) has split {t['split']!r} but subject "
                               f"{t['subject']} belongs to split {owner.get(t['subject'])!r}")
        try:
            path = shard_path(root, t["file"])
        except DatasetError as exc:
            raise DatasetError(f"{mpath}: tasks[{i}].file: {exc}") from None
        if t["file"] in files:
            raise DatasetError(f"{mpath}: tasks[{i}].file {t['file']!r} is also tasks[{files[t['file']]}].file")
        files[t["file"]] = i
        if require_files and not path.is_file():
            raise ShardError(path, f"missing (manifest tasks[{i}] {t['key']}); rebuild with "
                                   "'hullforge datasets build'")


# ------------------------------------------------------------------------------------- dataset.h5
def _virtual(group: h5py.Group, name: str, layout: h5py.VirtualLayout) -> None:
    """``create_virtual_dataset`` with object time tracking off, so dataset.h5 is deterministic too."""
    dcpl = layout._get_dcpl(group.file.filename)
    dcpl.set_obj_track_times(False)
    space = h5py.h5s.create_simple(layout.shape)
    tid = h5py.h5t.py_create(np.dtype(layout.dtype), logical=1)
    h5py.h5d.create(group.id, name=name.encode(), tid=tid, space=space, dcpl=dcpl)


#: What dataset.h5 views, in its order (frames, samples, voxels, silhouettes; the order is in the bytes).
_MERGED_PATHS = tuple(f.path for g in ("frames", "samples", "voxels", "silhouettes") for f in LAYOUT
                      if f.path.startswith(g + "/") and f.path != "frames/voxel_offset")


def write_merged(folder, manifest: dict, verify: str = "full") -> Path:
    """(Re)write ``dataset.h5``: virtual views over the built shards (verified first), in manifest order."""
    folder = Path(folder)
    done = [(i, t) for i, t in enumerate(manifest["tasks"]) if t.get("sha256")]
    shapes: dict[str, tuple] = {}
    dtypes: dict[str, np.dtype] = {}
    per_shard = []
    attrs: dict = {}
    for i, t in done:
        with open_shard(folder, t, verify=verify) as f:
            if not attrs:
                attrs = {k: f.attrs[k] for k in ("voxel_size", "orientation_convention", "config_sha256")}
                if "descriptors" in f.attrs:
                    attrs["descriptors"] = f.attrs["descriptors"]
            info = {"i": i, "file": t["file"], "F": f["frames/subject"].shape[0],
                    "N": f["voxels/ijk"].shape[0], "offset": read(f, "frames/voxel_offset"), "shapes": {}}
            for p in _MERGED_PATHS:
                if p not in f:
                    continue
                d = f[p]
                info["shapes"][p] = d.shape
                shapes.setdefault(p, d.shape[1:])
                dtypes.setdefault(p, d.dtype)
                if p == "silhouettes/masks":
                    attrs["silhouette_width"] = int(d.attrs["width"])
            per_shard.append(info)
    # a resumed version-1 dataset finished by version-2 code: view only what every shard has
    for p in [p for p in shapes if any(p not in s["shapes"] for s in per_shard)]:
        del shapes[p]
    tmp = folder / f".{MERGED}.tmp"
    tmp.unlink(missing_ok=True)     # a leftover (or planted symlink) is replaced, never written through
    with h5py.File(tmp, "x", libver=LIBVER, track_order=True) as out:
        out.attrs["format"] = MERGED_FORMAT
        out.attrs["dataset_id"] = manifest["id"]
        for k, v in attrs.items():
            out.attrs[k] = v
        groups = {g: _group(out, g) for g in ("frames", "samples", "voxels", "silhouettes")
                  if any(name.startswith(g + "/") for name in shapes) or g in ("frames", "samples", "voxels")}
        for name, tail in shapes.items():
            grp, k = name.split("/")
            lead = "N" if grp == "voxels" else "F"
            total = sum(s[lead] for s in per_shard)
            layout = h5py.VirtualLayout(shape=(total,) + tuple(tail), dtype=dtypes[name])
            pos = 0
            for s in per_shard:
                n = s[lead]
                if n:
                    layout[pos:pos + n] = h5py.VirtualSource(s["file"], name, shape=s["shapes"][name])
                pos += n
            _virtual(groups[grp], k, layout)
        shard = np.concatenate([np.full(s["F"], s["i"], np.int32) for s in per_shard]) if per_shard else \
            np.zeros(0, np.int32)
        groups["frames"].create_dataset("shard", data=shard, track_times=False)
        glob = [np.zeros(1, np.int64)]
        base = 0
        for s in per_shard:
            glob.append(s["offset"][1:] + base)
            base += s["N"]
        groups["frames"].create_dataset("voxel_offset_global", data=np.concatenate(glob), track_times=False)
    tmp.replace(folder / MERGED)
    return folder / MERGED


def open_merged(folder, manifest: dict, verify: str | None = "full") -> h5py.File:
    """Open ``dataset.h5`` only after every shard it views verified: a virtual dataset reads a missing or
    damaged source as zeros (HDF5 fills it), so the check has to come first. ``verify=None``: the caller
    has just verified every shard itself."""
    folder = Path(folder)
    path = folder / MERGED
    if not path.is_file():
        raise DatasetError(f"{path}: missing; rerun 'hullforge datasets build' to complete it")
    try:
        h = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file ({exc})") from None
    try:
        if _attr(h, "format") != MERGED_FORMAT or _attr(h, "dataset_id") != manifest.get("id"):
            raise DatasetError(f"{path}: not the merged view of dataset {manifest.get('id')!r} "
                               f"(format {_attr(h, 'format')!r}, dataset_id {_attr(h, 'dataset_id')!r}); rebuild")
        used = sorted(set(int(i) for i in read(h, "frames/shard")))
        tasks = manifest["tasks"]
        if any(not 0 <= i < len(tasks) for i in used):
            raise DatasetError(f"{path}: frames/shard points past the manifest's {len(tasks)} tasks; rebuild")
        for i in used:
            if verify is None:
                if not tasks[i].get("sha256"):
                    raise ShardError(folder / str(tasks[i]["file"]), "viewed by dataset.h5 but not built")
            else:
                verify_shard(folder, tasks[i], verify)
            _check_source(folder, tasks[i])
        files = {str(tasks[i]["file"]) for i in used}
        bad = _outside_reads(h, {p: files for p in _MERGED_PATHS})
        bad += [f"dataset {p!r} is stored, not a view of the shards" for p in _MERGED_PATHS
                if p in h and not h[p].is_virtual]
        if bad:
            raise DatasetError(f"{path}: {bad[0]}; rebuild it with 'hullforge datasets build'")
        n = sum(int(tasks[i]["n_frames"]) for i in used)
        if n != h["frames/subject"].shape[0]:
            raise DatasetError(f"{path}: {h['frames/subject'].shape[0]} frames, its shards hold {n}; rebuild")
    except BaseException:
        h.close()
        raise
    return h


# ------------------------------------------------------------------------------------- per-shard rig
def shard_cameras(h: h5py.File) -> list | None:
    """The cameras a shard was rendered with (its ``cameras`` attribute, hullforge-rig/1 JSON), or None for
    a shard written before rigs varied per task (then the dataset's ``rig.json`` applies). Its stored
    silhouettes may be padded to a larger canvas: camera c's mask is ``masks[c, :height_c, :width_c]``."""
    from models.hull.camera import Camera

    text = _attr(h, "cameras")
    if text is None:
        return None
    try:
        return [Camera.from_dict(d) for d in json.loads(text)["cameras"]]
    except (TypeError, KeyError, ValueError) as exc:
        raise ShardError(_filename(h), f"attribute 'cameras' is not a rig ({exc})") from None
