"""What a user of ``hullforge pose`` waits for and holds: one-frame calls and a sequence, end to end, in fresh
processes, with the trained models of the artifact store.

- ``one_frame``: ``hullforge pose`` on one 4-view frame (PNG files, the default stages, ``--out x.json``),
  ``RUNS`` times in a row; wall time, CPU time and peak RSS of each process (``os.wait4``). The first run
  may still fill the OS page cache; the docs quote the later runs. ``kernel_build`` says which kernels
  ran (``aot``: built ahead of time by ``python -m models._aot_build``; else numba's and why); ``jit``
  holds the same calls with ``HULLFORGE_JIT=1`` (numba's kernels from its cache), interleaved with them.
- ``in_process``: a fresh interpreter timing its own imports, ``PoseEstimator.load``, the first
  ``estimate`` and the median of later ones on the same frame, wall and CPU time (what the first call
  costs over a later one: numba's cache loads without the build, the forest's table), its peak RSS, and
  the parts forest's table laid out from the model file's compact arrays against from the expanded
  scikit-learn trees (same run, same table), which heavy libraries the call imported (``heavy_modules``)
  and which of numba's kernels it loaded (``kernels``: none with the build).
- ``import_cpu_s``: CPU time of a fresh interpreter importing each of ``IMPORTS`` alone, over a bare one
  (``python -c pass``, the ``baseline``): what each library costs a process that needs it.
- ``sequence``: ``hullforge pose`` on ``FRAMES`` consecutive frames (10 s of capture at 30 frames/s;
  ``--out DIR``: per-frame JSON, ``pose.npz``, ``motion.bvh``, ``sequence.json``), with the default
  ``--workers`` (the usable cores): frames/s over the whole command (``sequence_frames_per_s``, start-up
  included), over the run as ``sequence.json`` reports it (``frames_per_s_wall_now``), and from the
  frames' own stage timings (``reported_frames_per_s``: one process's rate).

Frames: a test sequence of the dataset rendered by ``scripts/sequence_demo.py`` (pyrender, the dataset's
rig: 4 x 320 x 240 on the CMU default). The 1-minute load average is recorded beside the numbers; the
machine is shared, so compare ratios within one run.

    python -m bench.bench_latency [--dataset data/default] [--artifacts artifacts] [--frames 30]
        -> bench/results/latency.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from models.store.files import write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "latency.json"
RUNS = 3
FRAMES = 300
TARGETS = {"one_frame_wall_s": 1.0, "one_frame_peak_rss_mb": 400.0, "load_s": 0.3, "first_over_later": 2.0,
           "parts_forest_file_mb": 40.0, "sequence_frames_per_s": 15.0}
#: Libraries whose import a one-frame call pays if anything on its path imports them (``heavy_modules``).
HEAVY = ("sklearn", "scipy.stats", "scipy.optimize", "scipy.linalg", "numba", "joblib", "h5py", "PIL", "tqdm")
#: Imports timed alone in fresh interpreters (``import_cpu_s``).
IMPORTS = ("numpy", "scipy.linalg", "scipy.optimize", "sklearn.base", "numba", "joblib", "PIL.Image")


def loaded_kernels(modules=None) -> list[str]:
    """``module.name`` of each numba dispatcher that holds a compiled (or cache-loaded) signature, in
    ``modules`` (default: the project's kernel modules imported so far, ``models.*._*_kernels``); none
    while numba is not imported."""
    from numba.core.registry import CPUDispatcher

    if "numba" not in sys.modules:
        return []                                   # the build ahead of time ran every kernel: none is numba's
    if modules is None:
        modules = [m for n, m in sorted(sys.modules.items())
                   if n.startswith("models.") and n.rsplit(".", 1)[-1].startswith("_") and n.endswith("_kernels")]
    return [f"{m.__name__}.{k}" for m in modules for k, v in sorted(vars(m).items())
            if isinstance(v, CPUDispatcher) and v.signatures]

_IN_PROCESS = r"""
import json, resource, statistics, sys, time
t0 = time.perf_counter()
from models.threads import one_blas_thread
one_blas_thread()                       # as hullforge pose runs
from models.hull.silhouettes import read_silhouettes
from models.pose.estimator import PoseEstimator
t1 = time.perf_counter()
est = PoseEstimator.load(artifacts_root=sys.argv[1])
t2 = time.perf_counter()
masks, cams, _ = read_silhouettes(sys.argv[2], sys.argv[3])
t3, c3 = time.perf_counter(), time.process_time()
est.estimate(masks, cams)
t4, c4 = time.perf_counter(), time.process_time()
from bench.bench_latency import HEAVY, loaded_kernels
from models._jit import aot_status
heavy = {m: m in sys.modules for m in HEAVY}
kernels = loaded_kernels()
build = "aot" if not aot_status() else "jit: " + aot_status()
later, later_cpu = [], []
for _ in range(5):
    s, c = time.perf_counter(), time.process_time()
    est.estimate(masks, cams)
    later.append(time.perf_counter() - s)
    later_cpu.append(time.process_time() - c)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
from models.estimators.forest import FlatForest
rf = est.part_model.estimator_
s = time.perf_counter(); a = FlatForest.from_sklearn(rf); compact_s = time.perf_counter() - s
s = time.perf_counter(); b = FlatForest._from_trees(rf, int(rf.n_features_in_), int(rf.n_classes_))
trees_s = time.perf_counter() - s
same = all(bool((getattr(a, k) == getattr(b, k)).all()) for k in ("table", "roots", "depth"))
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "read_s": t3 - t2, "first_estimate_s": t4 - t3,
                  "later_estimate_s": statistics.median(later), "first_estimate_cpu_s": c4 - c3,
                  "later_estimate_cpu_s": statistics.median(later_cpu), "peak_rss_mb": peak,
                  "forest_nodes": int(a.n_nodes), "forest_trees": int(a.n_trees),
                  "table_from_compact_s": compact_s, "table_from_trees_s": trees_s, "tables_identical": same,
                  "heavy_modules": heavy, "kernel_build": build, "n_kernels": len(kernels), "kernels": kernels}))
"""


#: Runs argv[2:] as its child and writes that child's rusage (JSON) to the file argv[1]. Linux carries a
#: process's peak RSS across exec from the process that spawned it, so a command spawned straight from a
#: large parent (a test session that imported bpy: ~500 MB) would report the parent's peak; spawned from
#: this small launcher it reports its own.
_LAUNCHER = """
import json, os, sys
pid = os.fork()
if pid == 0:
    os.execvp(sys.argv[2], sys.argv[2:])
_, status, ru = os.wait4(pid, 0)
with open(sys.argv[1], "w") as f:
    json.dump({"status": status, "cpu_s": ru.ru_utime + ru.ru_stime, "maxrss_kb": ru.ru_maxrss}, f)
sys.exit(os.waitstatus_to_exitcode(status) & 255)
"""


def _timed(cmd: list[str], env: dict) -> dict:
    """Wall, CPU and peak RSS of one child process: its own rusage, taken by ``os.wait4`` in a small
    launcher (``_LAUNCHER``), not the maximum over every child so far (``RUSAGE_CHILDREN``) nor the
    spawning process's peak."""
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rusage.json"
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _LAUNCHER, str(rec), *cmd], env=env, capture_output=True)
        wall = time.perf_counter() - t0
        if proc.returncode:
            raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr.decode()[-2000:]}")
        ru = json.loads(rec.read_text())
    return {"wall_s": round(wall, 3), "cpu_s": round(ru["cpu_s"], 3),
            "peak_rss_mb": round(ru["maxrss_kb"] / 1024, 1), "stdout": proc.stdout.decode()}


def _frames(dataset: Path, out: Path, n: int, env: dict) -> tuple[Path, Path]:
    """(one-frame folder <cam>.png, sequence folder <cam>/<n>.png) of a test sequence of ``dataset``."""
    seq = out / "seq"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "sequence_demo.py"), str(dataset), str(seq),
                    "--frames", str(n)], env=env, check=True, capture_output=True)
    one = out / "one"
    one.mkdir()
    for cam in sorted(p for p in seq.iterdir() if p.is_dir()):
        shutil.copy(sorted(cam.glob("*.png"))[0], one / f"{cam.name}.png")
    return one, seq


def import_cpu(env: dict, modules=IMPORTS, runs: int = 2) -> dict:
    """CPU seconds of a fresh interpreter importing each of ``modules`` alone, less a bare interpreter's
    (``baseline``, itself absolute); the least of ``runs`` each."""
    def cpu(code: str) -> float:
        return min(_timed([sys.executable, "-c", code], env)["cpu_s"] for _ in range(runs))

    base = cpu("pass")
    return {"baseline": round(base, 3), **{m: round(cpu(f"import {m}") - base, 3) for m in modules}}


def measure(dataset: Path, artifacts: Path, frames: int = FRAMES, runs: int = RUNS) -> dict:
    env = {**os.environ, "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "osmesa")}
    hullforge = [sys.executable, "-m", "hullforge"]
    rig = dataset / "rig.json"
    with tempfile.TemporaryDirectory(prefix="bench_latency_") as tmp:
        tmp = Path(tmp)
        one, seq = _frames(dataset, tmp, frames, env)
        # the kernels built ahead of time (when current) and numba's (HULLFORGE_JIT=1), runs interleaved
        envs = {"default": {k: v for k, v in env.items() if k != "HULLFORGE_JIT"}, "jit": {**env, "HULLFORGE_JIT": "1"}}
        one_frame = {k: [] for k in envs}
        for i in range(runs):
            for k, e in envs.items():
                r = _timed([*hullforge, "pose", "--silhouettes", str(one), "--cameras", str(rig), "--out",
                            str(tmp / f"one_{k}_{i}.json"), "--artifacts", str(artifacts), "-q"], e)
                r.pop("stdout")
                one_frame[k].append(r)
        inprocs = {k: json.loads(_timed([sys.executable, "-c", _IN_PROCESS, str(artifacts), str(one), str(rig)],
                                        e)["stdout"].strip().splitlines()[-1]) for k, e in envs.items()}
        env = envs["default"]
        s = _timed([*hullforge, "pose", "--silhouettes", str(seq), "--cameras", str(rig), "--out",
                    str(tmp / "seq_out"), "--artifacts", str(artifacts), "-q"], env)
        summary = json.loads((tmp / "seq_out" / "sequence.json").read_text())
        summary = summary.get("summary", summary)
    model = sorted((artifacts / "parts_rf").glob("v*/model.npz"))[-1]
    calls = {}
    for k in envs:
        later = one_frame[k][1:] or one_frame[k]
        ip = {n: round(v, 3) if isinstance(v, float) else v for n, v in inprocs[k].items()}
        calls[k] = {"one_frame": one_frame[k], "one_frame_wall_s": round(min(r["wall_s"] for r in later), 3),
                    "one_frame_cpu_s": round(min(r["cpu_s"] for r in later), 3),
                    "one_frame_peak_rss_mb": max(r["peak_rss_mb"] for r in later), "in_process": ip,
                    "first_over_later": round(ip["first_estimate_s"] / ip["later_estimate_s"], 2),
                    "first_over_later_cpu": round(ip["first_estimate_cpu_s"] / ip["later_estimate_cpu_s"], 2)}
    inproc = calls["default"]["in_process"]
    res = {
        **{k: v for k, v in calls["default"].items() if not k.startswith("first_over_later")},
        "kernel_build": inproc["kernel_build"],
        "jit": calls["jit"],
        "load_s": inproc["load_s"],
        "first_over_later": calls["default"]["first_over_later"],
        "first_over_later_cpu": calls["default"]["first_over_later_cpu"],
        "table_from_trees_over_compact": round(inproc["table_from_trees_s"] / inproc["table_from_compact_s"], 1),
        "parts_forest_file_mb": round(model.stat().st_size / 1e6, 2),
        "sequence": {"frames": frames, "wall_s": s["wall_s"], "cpu_s": s["cpu_s"], "peak_rss_mb": s["peak_rss_mb"],
                     "reported_frames_per_s": summary.get("frames_per_s"),
                     "frames_per_s_wall_now": summary.get("frames_per_s_wall_now"), "workers": summary.get("workers")},
        "sequence_frames_per_s": round(frames / s["wall_s"], 2),
        "import_cpu_s": import_cpu(env),
    }
    res["targets"] = targets(res)
    return res


def targets(res: dict) -> dict:
    """Each of ``TARGETS`` with its measured value and whether it is met (frames/s: at least; the rest: at most)."""
    return {k: {"target": v, "measured": res[k], "met": res[k] >= v if k.endswith("per_s") else res[k] <= v}
            for k, v in TARGETS.items()}


def run(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, default=ROOT / "data" / "default")
    ap.add_argument("--artifacts", type=Path, default=Path(os.environ.get("HULLFORGE_ARTIFACTS", ROOT / "artifacts")))
    ap.add_argument("--frames", type=int, default=FRAMES)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args([] if argv is None else argv)
    res = measure(args.dataset.resolve(), args.artifacts.resolve(), args.frames)
    res["machine"] = {"cpus": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2),
                      "python": platform.python_version()}
    res["command"] = "python -m bench.bench_latency " + " ".join(argv or [])
    write_json_atomic(args.out, res)
    return res


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1:]), indent=1))
