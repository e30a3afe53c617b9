"""Dataset generation cost: per-stage wall time per frame, end-to-end frames/s on 2 cores, memory, bytes.

Settings are the default dataset's (320 x 240, 4 views, 15 mm voxels, 2000 x 1600 shape contexts,
silhouette noise, bit-packed silhouettes). Two measurements per renderer (Blender Cycles, pyrender):
- stages: one process, ``FRAMES`` frames of built-in motions after a warm-up frame; median ms per stage
  (pose, render, noise, carve, label, descriptors, write = shard serialisation incl. gzip), for the
  compiled paths and the numpy reference paths on the same frames (``frames_identical`` checks they agree);
- end to end: ``datasets build`` of a small built-in-motion dataset with 2 worker processes, wall time
  from the call to the last shard (includes worker start-up, Blender import and scene builds).
The machine is shared; the 1-minute load average is recorded beside the numbers.

    python -m bench.bench_datasets   -> bench/results/datasets.json
"""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "datasets.json"
FRAMES = 12


def _config(renderer: str, name: str):
    from datagen.dataset.config import load_config

    c = load_config("default")
    m = dataclasses.replace(c.motions, source="builtin", builtin_seconds=4.0, builtin_frame_stride=4,
                            frames_per_task=10, sequence_split={"train": 1.0, "val": 0.0, "test": 0.0})
    s = dataclasses.replace(c.subjects, count=2, split={"train": 2, "val": 0, "test": 0})
    return dataclasses.replace(c, name=name, renderer=renderer, motions=m, subjects=s)


def _frames(scene, cfg, motion, reference: bool):
    from datagen.dataset.build import task_rng
    from datagen.frame.pipeline import process_frame

    rng = task_rng(0, "bench")
    return [process_frame(scene, i, motion.rotations[4 * i], motion.root_position[4 * i] * [1, 0, 1], rng,
                          cfg.noise, cfg.carve, cfg.descriptors, keep_masks=True, reference=reference)
            for i in range(FRAMES + 1)]


def _same_frames(a, b) -> bool:
    """Every stored array of the two frame lists equal (bit for bit)."""
    keys = ("ijk", "label", "sample_index", "sample_label", "shape_context", "cylindrical", "joints")
    return all(np.array_equal(getattr(x, k), getattr(y, k)) for x, y in zip(a, b, strict=True) for k in keys) and \
        all(np.array_equal(m, n) for x, y in zip(a, b, strict=True) for m, n in zip(x.masks, y.masks, strict=True))


def _stages(renderer: str) -> dict:
    """Median ms per stage of FRAMES frames (after one warm-up frame), the compiled paths and the numpy
    reference paths (``process_frame(reference=True)``) on the same frames, and whether they are equal."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    from datagen.dataset.build import _cameras, subject_coefficients
    from datagen.dataset.shards import shard_bytes
    from datagen.frame.pipeline import SubjectScene
    from datagen.mocap.motions import make_motion
    from models.body import load_body_model

    cfg = _config(renderer, f"bench_{renderer}")
    body = load_body_model()
    t0 = time.perf_counter()
    scene = SubjectScene(body, subject_coefficients(body, 0, 0, 1.5), _cameras(cfg), renderer, threads=1)
    build_s = time.perf_counter() - t0
    motion = make_motion("walk", 4 * (FRAMES + 1), 30.0)
    out = {}
    runs = {}
    for name, ref in (("compiled", False), ("reference", True)):
        frames = _frames(scene, cfg, motion, ref)[1:]  # the first frame warms caches (Blender, numba)
        runs[name] = frames
        stages = {}
        for fr in frames:
            for k, v in fr.timings.items():
                stages.setdefault(k, []).append(v)
        ms = {k: round(1000 * float(np.median(v)), 1) for k, v in stages.items()}
        t0 = time.perf_counter()
        data = shard_bytes(frames, {"key": "bench", "subject": 0, "sequence": "walk", "split": "train", "seed": 0,
                                    "config_sha256": cfg.sha256()}, cfg.carve.voxel_size, True)
        ms["write"] = round(1000 * (time.perf_counter() - t0) / len(frames), 1)
        ms["total"] = round(sum(ms.values()), 1)
        out[f"ms_per_frame_{name}"] = ms
        out["shard_bytes_per_frame"] = len(data) // len(frames)
    scene.close()
    out["frames_identical"] = _same_frames(runs["compiled"], runs["reference"])
    out["scene_build_s"] = round(build_s, 2)
    out["voxels_per_frame"] = int(np.mean([len(f.ijk) for f in runs["compiled"]]))
    return out


def _end_to_end(renderer: str) -> dict:
    from datagen.dataset.build import build

    cfg = _config(renderer, f"bench_e2e_{renderer}")
    with tempfile.TemporaryDirectory(prefix="hf_bench_ds_") as tmp:
        t0 = time.perf_counter()
        summary = build(cfg, out=Path(tmp) / cfg.name, workers=2, progress=False)
        wall = time.perf_counter() - t0
        nbytes = sum(p.stat().st_size for p in (Path(tmp) / cfg.name / "shards").glob("*.h5"))
    return {"frames": summary["frames"], "workers": 2, "wall_s": round(wall, 2),
            "frames_per_second": round(summary["frames"] / wall, 2),
            "bytes_per_frame": nbytes // summary["frames"],
            "stage_seconds_per_frame_in_workers": summary["stage_seconds_per_frame"]}


def run(renderers=("blender", "pyrender"), end_to_end: bool = True) -> dict:
    from models.io_utils import write_json_atomic

    res = {"benchmark": "datasets", "settings": "default dataset config (320x240, 15 mm, 2000x1600 SC, noise)",
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                       "platform": platform.platform()},
           "load_average_1min_before": round(os.getloadavg()[0], 2)}
    for r in renderers:
        res[f"stages_{r}"] = _stages(r)
        if end_to_end:
            res[f"end_to_end_{r}"] = _end_to_end(r)
    res["peak_rss_mb"] = {
        "this_process": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "largest_worker": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)}
    res["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    res["aims"] = {"blender_fps_2_cores": 8, "pyrender_fps_2_cores": 16}
    res["before"] = {"end_to_end_fps": {"blender": 4.2, "pyrender": 4.4},
                     "source": "README / issue 11, main before the compiled paths, idle machine"}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(RESULTS, res)
    return res


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=1))
