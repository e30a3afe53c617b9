"""Dataset generation cost: per-stage wall time per frame, end-to-end frames/s on 2 cores, memory, bytes.

Settings are the default dataset's (320 x 240, 4 views, 15 mm voxels, 2000 x 1600 shape contexts,
silhouette noise, bit-packed silhouettes). Two measurements per renderer (Blender Cycles, pyrender):
- stages: one process, ``FRAMES`` frames of built-in motions after a warm-up frame; median ms per stage
  (pose, render, noise, carve, label, descriptors, write = shard serialisation incl. gzip);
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


def _stages(renderer: str) -> dict:
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    from datagen.dataset.build import _cameras, subject_coefficients, task_rng
    from datagen.dataset.shards import shard_bytes
    from datagen.frame.pipeline import SubjectScene, process_frame
    from datagen.mocap.motions import make_motion
    from models.body import load_body_model

    cfg = _config(renderer, f"bench_{renderer}")
    body = load_body_model()
    t0 = time.perf_counter()
    scene = SubjectScene(body, subject_coefficients(body, 0, 0, 1.5), _cameras(cfg), renderer, threads=1)
    build_s = time.perf_counter() - t0
    motion = make_motion("walk", 4 * (FRAMES + 1), 30.0)
    rng = task_rng(0, "bench")
    frames, stages = [], {}
    for i in range(FRAMES + 1):
        fr = process_frame(scene, i, motion.rotations[4 * i], motion.root_position[4 * i] * [1, 0, 1], rng,
                           cfg.noise, cfg.carve, cfg.descriptors, keep_masks=True)
        if i:  # the first frame warms caches (Blender's first render is slow)
            frames.append(fr)
            for k, v in fr.timings.items():
                stages.setdefault(k, []).append(v)
    t0 = time.perf_counter()
    data = shard_bytes(frames, {"key": "bench", "subject": 0, "sequence": "walk", "split": "train", "seed": 0,
                                "config_sha256": cfg.sha256()}, cfg.carve.voxel_size, True)
    write = (time.perf_counter() - t0) / len(frames)
    scene.close()
    out = {k: round(1000 * float(np.median(v)), 1) for k, v in stages.items()}
    out["write"] = round(1000 * write, 1)
    out["total"] = round(sum(out.values()), 1)
    return {"ms_per_frame": out, "scene_build_s": round(build_s, 2), "voxels_per_frame":
            int(np.mean([len(f.ijk) for f in frames])), "shard_bytes_per_frame": len(data) // len(frames)}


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


def run() -> dict:
    from models.io_utils import write_json_atomic

    res = {"benchmark": "datasets", "settings": "default dataset config (320x240, 15 mm, 2000x1600 SC, noise)",
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                       "platform": platform.platform()},
           "load_average_1min_before": round(os.getloadavg()[0], 2)}
    for r in ("blender", "pyrender"):
        res[f"stages_{r}"] = _stages(r)
        res[f"end_to_end_{r}"] = _end_to_end(r)
    res["peak_rss_mb"] = {
        "this_process": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "largest_worker": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)}
    res["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    res["aims"] = {"blender_fps_2_cores": 4, "pyrender_fps_2_cores": 8}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(RESULTS, res)
    return res


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=1))
