"""Write one task's frames as an HDF5 shard (docs/dataset_format.md), deterministically and atomically.

Same frames -> same bytes, on any machine: the file is built in memory (h5py on a BytesIO), with a
pinned file format (``libver=("v110", "v110")``), no object timestamps (``track_times=False`` on every
dataset, and groups created through a property list with time tracking off), attribute creation order
tracked, and fixed chunk shapes and gzip levels. The bytes are then hashed and written with
``write_bytes_atomic`` (temp file + rename), so a killed job never leaves a half shard under the final
name, and the manifest records the sha256 of exactly what is on disk.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import h5py
import numpy as np

from datagen.frame.ground_truth import ORIENTATION_CONVENTION
from models.io_utils import write_bytes_atomic
from models.skeleton import H36M_NAMES

SHARD_FORMAT = "hullforge-shard/1"
LIBVER = ("v110", "v110")
VOXEL_CHUNK = 1 << 16
GZIP_LEVEL = 4


def _group(parent: h5py.Group, name: str) -> h5py.Group:
    """A group without modification times (h5py's create_group has no track_times switch)."""
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    gid = h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl)
    return h5py.Group(gid)


def _put(g: h5py.Group, name: str, data: np.ndarray, chunks=None, gzip: bool = False, **attrs):
    kw = {"track_times": False}
    if gzip and data.size:
        kw.update(chunks=chunks, compression="gzip", compression_opts=GZIP_LEVEL, shuffle=True)
    d = g.create_dataset(name, data=data, **kw)
    for k, v in attrs.items():
        d.attrs[k] = v
    return d


def shard_bytes(frames: list, meta: dict, voxel_size: float, store_silhouettes: bool = False) -> bytes:
    """Serialise ``frames`` (``frame_pipeline.FrameResult``) with root attributes ``meta`` to HDF5 bytes."""
    F = len(frames)
    if F == 0:
        raise ValueError(f"shard {meta.get('key')}: no frames")
    counts = np.array([len(fr.ijk) for fr in frames], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    S = frames[0].sample_index.shape[0]
    D = frames[0].shape_context.shape[1]
    bio = io.BytesIO()
    with h5py.File(bio, "w", libver=LIBVER, track_order=True) as f:
        for k, v in {"format": SHARD_FORMAT, **meta, "voxel_size": float(voxel_size),
                     "orientation_convention": ORIENTATION_CONVENTION}.items():
            f.attrs[k] = v
        g = _group(f, "frames")
        _put(g, "subject", np.full(F, int(meta["subject"]), dtype=np.int32))
        _put(g, "sequence", np.array([str(meta["sequence"]).encode()] * F, dtype="S32"))
        _put(g, "frame", np.array([fr.frame for fr in frames], dtype=np.int32),
             units="frame index in the resampled sequence")
        _put(g, "shape", np.stack([fr.shape for fr in frames]).astype(np.float32), units="PCA coefficients")
        _put(g, "orientation", np.stack([fr.orientation for fr in frames]).astype(np.float32),
             units="radians", convention=ORIENTATION_CONVENTION)
        _put(g, "root", np.stack([fr.root for fr in frames]).astype(np.float32), units="metres, world")
        _put(g, "joints", np.stack([fr.joints for fr in frames]).astype(np.float32), units="metres, world",
             names=np.array([n.encode() for n in H36M_NAMES], dtype="S16"))
        _put(g, "bone_heads", np.stack([fr.heads for fr in frames]).astype(np.float32), units="metres, world")
        _put(g, "bone_tails", np.stack([fr.tails for fr in frames]).astype(np.float32), units="metres, world")
        _put(g, "rotations", np.stack([fr.rotations for fr in frames]).astype(np.float32),
             units="local bone rotations, models.skeleton convention")
        _put(g, "cylindrical", np.stack([fr.cylindrical for fr in frames]).astype(np.float32))
        _put(g, "grid_origin", np.stack([fr.grid_origin for fr in frames]).astype(np.float32),
             units="metres, world")
        _put(g, "voxel_offset", offsets)
        v = _group(f, "voxels")
        n = int(offsets[-1])
        _put(v, "ijk", np.concatenate([fr.ijk for fr in frames]).astype(np.int16),
             chunks=(min(VOXEL_CHUNK, max(n, 1)), 3), gzip=True,
             units="grid cells; centre = origin + (ijk + 0.5) * voxel_size")
        _put(v, "label", np.concatenate([fr.label for fr in frames]).astype(np.int8),
             chunks=(min(VOXEL_CHUNK, max(n, 1)),), gzip=True, units="models.parts.PARTS index")
        s = _group(f, "samples")
        _put(s, "index", np.stack([fr.sample_index for fr in frames]).astype(np.int32),
             units="rows within the frame's voxels")
        _put(s, "label", np.stack([fr.sample_label for fr in frames]).astype(np.int8))
        _put(s, "shape_context", np.stack([fr.shape_context for fr in frames]).astype(np.float16),
             chunks=(1, S, D), gzip=True, units="vote fractions (each row sums to 1)")
        if store_silhouettes and frames[0].masks is not None:
            sil = _group(f, "silhouettes")
            packed = np.stack([np.stack([np.packbits(m, axis=-1) for m in fr.masks]) for fr in frames])
            _put(sil, "masks", packed, chunks=(1,) + packed.shape[1:], gzip=True,
                 units="np.packbits(mask, axis=-1) per camera", width=int(frames[0].masks[0].shape[1]))
    return bio.getvalue()


def write_shard(path, frames: list, meta: dict, voxel_size: float, store_silhouettes: bool = False) -> dict:
    """Write atomically; returns {"sha256", "bytes", "n_frames", "n_voxels"} for the manifest."""
    data = shard_bytes(frames, meta, voxel_size, store_silhouettes)
    write_bytes_atomic(path, data)
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data), "n_frames": len(frames),
            "n_voxels": int(sum(len(fr.ijk) for fr in frames))}


# ------------------------------------------------------------------------------------- reading
def read_frame(h5: h5py.File | str | Path, f: int, global_offsets: bool = False) -> dict:
    """Frame ``f`` of a shard or of ``dataset.h5`` as a dict of numpy arrays (metres, radians).

    Keys: the ``frames/*`` names, plus ``ijk``, ``label`` (its voxels), ``centres`` (N, 3) metres,
    ``sample_index``, ``sample_label``, ``shape_context`` (S, D) float32, ``masks`` (C, H, W) bool if stored.
    """
    if not isinstance(h5, h5py.File):
        with h5py.File(h5, "r") as fh:
            return read_frame(fh, f, global_offsets)
    fr = h5["frames"]
    n = fr["subject"].shape[0]
    if not 0 <= f < n:
        raise IndexError(f"{h5.filename}: frame {f} out of range [0, {n})")
    out = {k: fr[k][f] for k in fr if k not in ("voxel_offset", "voxel_offset_global")}
    off = fr["voxel_offset_global"] if "voxel_offset_global" in fr else fr["voxel_offset"]
    a, b = int(off[f]), int(off[f + 1])
    out["ijk"] = h5["voxels/ijk"][a:b]
    out["label"] = h5["voxels/label"][a:b]
    vs = float(h5.attrs["voxel_size"])
    out["voxel_size"] = vs
    out["centres"] = out["grid_origin"].astype(np.float64) + (out["ijk"].astype(np.float64) + 0.5) * vs
    out["sample_index"] = h5["samples/index"][f]
    out["sample_label"] = h5["samples/label"][f]
    out["shape_context"] = h5["samples/shape_context"][f].astype(np.float32)
    if "silhouettes/masks" in h5:
        packed = h5["silhouettes/masks"][f]
        a = h5["silhouettes/masks"].attrs
        w = int(a["width"]) if "width" in a else int(h5.attrs["silhouette_width"])  # shard / dataset.h5
        out["masks"] = np.unpackbits(packed, axis=-1)[..., :w].astype(bool)
    return out


def shard_ok(path, sha256: str | None) -> bool:
    """True if ``path`` exists and its bytes hash to ``sha256`` (truncated / corrupt shards fail)."""
    from models.io_utils import sha256_file

    p = Path(path)
    return bool(sha256) and p.is_file() and sha256_file(p) == sha256
