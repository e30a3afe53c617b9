"""One task's frames (``datagen.frame.pipeline.FrameResult``) as shard arrays, written by the one writer.

The layout, dtypes, attributes and the deterministic byte encoding live in ``models.offline.dataset_format``;
this module only maps the generator's per-frame results onto that layout.
"""

from __future__ import annotations

import numpy as np

from datagen.frame.ground_truth import ORIENTATION_CONVENTION
from models.offline import dataset_format as fmt


def frame_arrays(frames: list, meta: dict, store_silhouettes: bool = False, store_shape_context: bool = True
                 ) -> tuple[dict, int | None]:
    """(layout path -> array, silhouette width or None) for ``frames`` of one task (``meta``)."""
    if not frames:
        raise ValueError(f"shard {meta.get('key')}: no frames")
    counts = np.array([len(fr.ijk) for fr in frames], dtype=np.int64)
    F = len(frames)
    a = {
        "frames/subject": np.full(F, int(meta["subject"]), dtype=np.int32),
        "frames/sequence": np.array([str(meta["sequence"]).encode()] * F, dtype="S32"),
        "frames/frame": np.array([fr.frame for fr in frames], dtype=np.int32),
        "frames/shape": np.stack([fr.shape for fr in frames]),
        "frames/orientation": np.stack([fr.orientation for fr in frames]),
        "frames/root": np.stack([fr.root for fr in frames]),
        "frames/joints": np.stack([fr.joints for fr in frames]),
        "frames/bone_heads": np.stack([fr.heads for fr in frames]),
        "frames/bone_tails": np.stack([fr.tails for fr in frames]),
        "frames/rotations": np.stack([fr.rotations for fr in frames]),
        "frames/cylindrical": np.stack([fr.cylindrical for fr in frames]),
        "frames/grid_origin": np.stack([fr.grid_origin for fr in frames]),
        "frames/voxel_offset": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "voxels/ijk": np.concatenate([fr.ijk for fr in frames]),
        "voxels/label": np.concatenate([fr.label for fr in frames]),
        "samples/index": np.stack([fr.sample_index for fr in frames]),
        "samples/label": np.stack([fr.sample_label for fr in frames]),
    }
    if store_shape_context:
        a["samples/shape_context"] = np.stack([fr.shape_context for fr in frames])
    width = None
    if store_silhouettes and frames[0].masks is not None:
        a["silhouettes/masks"] = np.stack([np.stack([np.packbits(m, axis=-1) for m in fr.masks]) for fr in frames])
        width = int(frames[0].masks[0].shape[1])
    return a, width


def shard_bytes(frames: list, meta: dict, voxel_size: float, store_silhouettes: bool = False,
                descriptors: dict | None = None) -> bytes:
    """The shard bytes of ``frames``; ``meta``: key, subject, sequence, split, seed, config_sha256.

    With ``descriptors`` (the ``DescriptorConfig`` as a dict) a version-2 shard: no stored shape
    contexts, readers recompute them from the voxels; without, version 1 (stored contexts).
    """
    arrays, width = frame_arrays(frames, meta, store_silhouettes, store_shape_context=descriptors is None)
    attrs = {**meta, "voxel_size": float(voxel_size), "orientation_convention": ORIENTATION_CONVENTION}
    if descriptors is not None:
        attrs["descriptors"] = dict(descriptors)
    return fmt.shard_bytes(arrays, attrs, silhouette_width=width)
