"""Dataset generation cost: end-to-end frames/s on 2 cores (Blender, pyrender), per-stage ms, bytes per
frame of the current shard format, and the ``full`` config's throughput on a Dask LocalCluster of 1 and
2 workers with the projected wall time and disk for the whole of it on N machines.

- end to end: ``datasets build`` of a slice (the first ``E2E_TASKS`` shards in plan order, ``max_tasks``)
  of the *default* config itself (its CMU motions, rigs, noise, 15 mm voxels), 2 worker processes; wall
  time from the call to the merged ``dataset.h5`` (plan, worker start-up, Blender import, scene builds,
  merge: everything a user waits for), and the same run's per-stage ms per frame summed in the workers
  ("setup" = per-task imports, scene, motion retarget and rig; "write" = shard serialisation).
- bytes per frame: the slice's shard files (format ``models.offline.dataset_format.SHARD_FORMAT``, no stored
  shape contexts) over its frames.
- Dask: a slice of the ``full`` config on ``models.offline.cluster.dask_client`` LocalClusters of 1 and 2
  worker processes (``DASK_TASKS`` shards each, 25 frames per shard); throughput = frames / wall of the
  run phase. Projection for the whole ``full`` plan = its frames / (2-worker throughput x machines),
  assuming each 2-core machine runs like this one and the client is not the bottleneck (it only
  writes the shards it receives). ``python -m bench.bench_datasets 80 8`` runs only the Dask slice
  (80 shards = 2000 frames on 2 workers, 8 on 1) into ``bench/results/datasets_dask_slice.json``.
The machine is shared; the 1-minute load average is recorded beside every number.

    python -m bench.run datasets   -> bench/results/datasets.json
"""

from __future__ import annotations

import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
E2E_TASKS = {"blender": 80, "pyrender": 80}   # x 3 frames (default config: 3 frames per shard)
DASK_TASKS = {1: 2, 2: 4}                    # x 25 frames (full config)
MACHINES = (1, 4, 16)


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _shard_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in (folder / "shards").glob("*.h5"))


def end_to_end(renderer: str, n_tasks: int) -> dict:
    """A ``max_tasks`` slice of the default config with 2 local workers."""
    from datagen.dataset.build import build
    from datagen.dataset.config import load_config

    cfg = dataclasses.replace(load_config("default"), renderer=renderer, name=f"bench_e2e_{renderer}")
    with tempfile.TemporaryDirectory(prefix="hf_bench_ds_") as tmp:
        load0 = _load()
        t0 = time.perf_counter()
        s = build(cfg, out=Path(tmp) / cfg.name, workers=2, progress=False, max_tasks=n_tasks)
        wall = time.perf_counter() - t0
        nbytes = _shard_bytes(Path(tmp) / cfg.name)
    n = s["frames_generated"]
    return {"frames": n, "tasks": s["generated"], "workers": 2, "wall_s": round(wall, 2),
            "frames_per_second": round(n / wall, 2), "frames_per_second_run_phase": s["frames_per_second"],
            "plan_s": s["plan_seconds"], "run_s": s["run_seconds"], "merge_s": s["merge_seconds"],
            "ms_per_frame_in_workers": {k: round(1000 * v, 1) for k, v in s["stage_seconds_per_frame"].items()},
            "worker_ms_per_frame_total": round(1000 * sum(s["stage_seconds_per_frame"].values()), 1),
            "bytes_per_frame": nbytes // max(n, 1), "load_1min": [load0, _load()]}


def dask_slice(n_tasks: dict, config: str = "full") -> dict:
    """The first ``n_tasks[w]`` shards of ``config`` on a LocalCluster of ``w`` workers, for each w."""
    from datagen.dataset.build import build
    from datagen.dataset.config import load_config

    cfg = load_config(config)
    out: dict = {"config": config, "runs": {}}
    for w, k in sorted(n_tasks.items()):
        with tempfile.TemporaryDirectory(prefix="hf_bench_dask_") as tmp:
            load0 = _load()
            t0 = time.perf_counter()
            s = build(cfg, out=Path(tmp) / "full", backend="dask", workers=w, progress=False, max_tasks=k)
            wall = time.perf_counter() - t0
            nbytes = _shard_bytes(Path(tmp) / "full")
        n = s["frames_generated"]
        out["plan"] = {"tasks": s["tasks"], "frames": s["frames"]}  # the whole config's
        out["runs"][str(w)] = {"workers": w, "tasks": s["generated"], "frames": n, "wall_s": round(wall, 2),
                               "run_s": s["run_seconds"], "frames_per_second": s["frames_per_second"],
                               "ms_per_frame_in_workers": {kk: round(1000 * v, 1)
                                                           for kk, v in s["stage_seconds_per_frame"].items()},
                               "bytes_per_frame": nbytes // max(n, 1), "load_1min": [load0, _load()]}
    runs = out["runs"]
    if "1" in runs and "2" in runs:
        out["speedup_2_vs_1"] = round(runs["2"]["frames_per_second"] / runs["1"]["frames_per_second"], 2)
    best = runs[max(runs, key=int)]
    fps, bpf, total = best["frames_per_second"], best["bytes_per_frame"], out["plan"]["frames"]
    out["projection_full"] = {
        "basis": f"{best['workers']}-worker throughput of this slice per 2-core machine, linear in machines",
        "disk_gb": round(total * bpf / 1e9, 1),
        "wall_hours_by_machines": {str(m): round(total / (fps * m) / 3600, 1) for m in MACHINES}}
    return out


def run(renderers=("blender", "pyrender")) -> dict:
    from models.store.files import write_json_atomic

    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    res = {"benchmark": "datasets", "settings": "default config slices (2 workers); full config on Dask",
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                       "platform": platform.platform()},
           "load_average_1min_before": _load()}
    for r in renderers:
        res[f"end_to_end_{r}"] = end_to_end(r, E2E_TASKS[r])
    res["dask_full"] = dask_slice(DASK_TASKS)
    res["load_average_1min_after"] = _load()
    res["aims"] = {"blender_fps_2_cores": 8, "pyrender_fps_2_cores": 16}
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json_atomic(RESULTS / "datasets.json", res)
    return res


def record_dask_slice(n_tasks: int, n_tasks_1: int | None = None) -> dict:
    """The long measurement: ``n_tasks`` full-config shards on 2 workers, ``n_tasks_1`` (default half as
    many) on 1; written to ``bench/results/datasets_dask_slice.json``."""
    from models.store.files import write_json_atomic

    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    res = {"load_average_1min_before": _load(), **dask_slice({1: n_tasks_1 or max(1, n_tasks // 2), 2: n_tasks})}
    res["load_average_1min_after"] = _load()
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json_atomic(RESULTS / "datasets_dask_slice.json", res)
    return res


if __name__ == "__main__":
    import json
    import sys

    # python -m bench.bench_datasets [TASKS_2_WORKERS [TASKS_1_WORKER]]: with numbers, only the Dask slice
    n = [int(a) for a in sys.argv[1:3]]
    print(json.dumps(record_dask_slice(*n) if n else run(), indent=1))
