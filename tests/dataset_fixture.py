"""A small synthetic dataset in the documented format (docs/dataset_format.md), without Blender.

Why: the readers and trainers must be testable before (and independently of) the real generator. The
data are random but learnable: each part has its own mean shape context (sparse, non-negative, like
normalised histograms) plus noise, and the cylindrical descriptor is a fixed smooth map of the sin/cos
of the root angles plus noise, so both the classifiers and the orientation regressors have something
to find. Splits follow the format: train / val / test subjects *and* sequences. Written through
``models.offline.dataset_format`` (the generator's writer), so it cannot drift from the format the readers check.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from models.body.parts import N_PARTS
from models.offline import dataset_format as fmt
from models.store.files import write_json_atomic

SPLIT = {
    "train": {"subjects": [0, 1], "sequences": ["01_01", "02_01"]},
    "val": {"subjects": [2], "sequences": ["03_01"]},
    "test": {"subjects": [3], "sequences": ["04_01"]},
}
VOXEL_SIZE = 0.03
CONVENTION = "root rotation as extrinsic xyz Euler angles (scipy 'xyz'), radians, world frame Z up; yaw = angle about Z"


def _class_means(rng: np.random.Generator, n_features: int) -> np.ndarray:
    """(31, n_features) sparse non-negative per-part mean histograms, rows sum to 1."""
    m = rng.gamma(0.3, 1.0, size=(N_PARTS, n_features)) * (rng.random((N_PARTS, n_features)) < 0.3)
    m += 1e-3
    return m / m.sum(axis=1, keepdims=True)


def _write_shard(root: Path, task: dict, rng: np.random.Generator, means: np.ndarray, cyl_map: np.ndarray,
                 n_samples: int, noise: float, stored_contexts: bool = True) -> dict:
    """Write one shard through the format's writer; return its manifest fields."""
    F = task["n_frames"]
    S = n_samples
    n_vox = rng.integers(S + 50, S + 400, size=F)
    offsets = np.concatenate([[0], np.cumsum(n_vox)]).astype(np.int64)
    N = int(offsets[-1])
    # Orientation: a slow yaw turn plus small tilts.
    t = np.arange(F)
    yaw = np.mod(rng.uniform(-np.pi, np.pi) + 0.15 * t, 2 * np.pi) - np.pi
    ori = np.stack([rng.normal(0, 0.15, F), rng.normal(0, 0.15, F), yaw], axis=1).astype(np.float32)
    sc6 = np.concatenate([np.sin(ori), np.cos(ori)], axis=1)  # (F, 6)
    cyl = np.abs(sc6 @ cyl_map + 0.02 * rng.standard_normal((F, cyl_map.shape[1]))).astype(np.float32)
    ijk = rng.integers(0, 60, size=(N, 3)).astype(np.int16)
    label = rng.integers(0, N_PARTS, size=N).astype(np.int8)
    index = np.stack([np.sort(rng.choice(n_vox[f], S, replace=False)) for f in range(F)]).astype(np.int32)
    slabel = np.stack([label[offsets[f] + index[f]] for f in range(F)]).astype(np.int8)
    sc = means[slabel.astype(np.int64)]  # (F, S, D)
    sc = np.abs(sc + noise * means.mean() * rng.standard_normal(sc.shape)).astype(np.float16)
    arrays = {
        "frames/subject": np.full(F, task["subject"], np.int32),
        "frames/sequence": np.array([task["sequence"].encode()] * F, dtype="S32"),
        "frames/frame": (task["start"] + t).astype(np.int32),
        "frames/shape": rng.uniform(-1.5, 1.5, (F, 10)),
        "frames/orientation": ori,
        "frames/root": rng.normal(0, 0.5, (F, 3)),
        "frames/joints": rng.normal(0, 0.5, (F, 17, 3)),
        "frames/bone_heads": rng.normal(0, 0.5, (F, 31, 3)),
        "frames/bone_tails": rng.normal(0, 0.5, (F, 31, 3)),
        "frames/rotations": np.broadcast_to(np.eye(3, dtype=np.float32), (F, 31, 3, 3)),
        "frames/cylindrical": cyl,
        "frames/grid_origin": np.full((F, 3), -1.0, np.float32),
        "frames/voxel_offset": offsets,
        "voxels/ijk": ijk,
        "voxels/label": label,
        "samples/index": index,
        "samples/label": slabel,
        "samples/shape_context": sc,
    }
    if not stored_contexts:  # version 2: readers compute the contexts from the voxels
        del arrays["samples/shape_context"]
    attrs = {"key": task["key"], "subject": task["subject"], "sequence": task["sequence"], "split": task["split"],
             "seed": 0, "config_sha256": "0" * 64, "voxel_size": VOXEL_SIZE, "orientation_convention": CONVENTION}
    if not stored_contexts:
        attrs["descriptors"] = {"n_samples": n_samples}
    data = fmt.shard_bytes(arrays, attrs)
    fmt.write_shard(root, task["file"], data)
    return fmt.shard_entry(data)


def write_dataset(root, *, name: str = "synthetic", frames_per_task: int = 12, n_samples: int = 120,
                  noise: float = 1.0, seed: int = 0, sc_dim: int = 1600, cyl_dim: int = 400,
                  stored_contexts: bool = True) -> Path:
    """Write a dataset folder under ``root`` (manifest.json + shards/*.h5); return its path.

    Tasks: every (subject, sequence) whose splits agree, one shard each, ``frames_per_task`` frames of
    ``n_samples`` sampled voxels. ``noise`` scales the shape-context noise (higher = harder).
    ``stored_contexts=False`` writes version-2 shards (contexts computed from the random voxels on read).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    means = _class_means(rng, sc_dim)
    cyl_map = rng.normal(0, 1, (6, cyl_dim))
    config = {"name": name, "synthetic": True, "frames_per_task": frames_per_task, "n_samples": n_samples,
              "noise": noise, "seed": seed}
    cfg_text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    import hashlib

    cfg_sha = hashlib.sha256(cfg_text.encode()).hexdigest()
    tasks = []
    for split, spec in SPLIT.items():
        for subj in spec["subjects"]:
            for seq in spec["sequences"]:
                key = f"s{subj:03d}_{seq}_f0000-{frames_per_task:04d}"
                task = {"key": key, "split": split, "subject": subj, "sequence": seq, "start": 0,
                        "stop": frames_per_task, "file": fmt.shard_file(key), "n_frames": frames_per_task}
                task.update(_write_shard(root, task, np.random.default_rng([seed, len(tasks)]), means, cyl_map,
                                         n_samples, noise, stored_contexts))
                tasks.append(task)
    manifest = {"format": fmt.MANIFEST_FORMAT, "id": f"{name}-{cfg_sha[:12]}", "name": name, "config": config,
                "config_sha256": cfg_sha, "seed": seed,
                "versions": {"hullforge": "0.1.0", "git": None, "asset_sha256": None, "body_model_sha256": None,
                             "numpy": np.__version__, "bpy": None},
                "split": SPLIT, "complete": True, "tasks": tasks}
    write_json_atomic(root / fmt.MANIFEST, manifest)
    return root
