"""Training benchmark: fit time and peak memory per model vs training-set size; prediction time per frame.

Why synthetic inputs: the cost of a fit depends on the array sizes and the model, not on what the
numbers mean, so the bench runs anywhere without a generated dataset (the learnable class-dependent
shape contexts of ``tests.dataset_fixture`` keep the trees realistically deep). Set
``HULLFORGE_BENCH_DATASET`` to a dataset folder to take real train-split data instead.

Each measurement runs in a fresh process, so its peak resident memory (``VmHWM``) is its own: we report
the peak, and the peak minus the resident size just before the fit (what the fit itself added).
Results go atomically to ``bench/results/train.json``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from models.store.files import write_json_atomic

OUT = Path(__file__).parent / "results" / "train.json"
#: Voxels in the classifier training set (frames x sampled voxels per frame at 300 per frame:
#: ~27, ~80, ~240 frames).
PART_SIZES = (8_000, 24_000, 72_000)
#: Frames in the orientation training set.
ORIENT_SIZES = (250, 500, 1000)
PREDICT_VOXELS = 2000


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def _part_data(n: int, seed: int):
    real = os.environ.get("HULLFORGE_BENCH_DATASET")
    if real:  # n voxels of the real train split, 300 per frame from evenly spaced frames
        from training.reader import load_split

        split = "train" if seed == 0 else "test"
        d = load_split(real, split, ("shape_context", "label"), voxels_per_frame=300,
                       max_frames=max(1, -(-n // 300)), rng=np.random.default_rng(seed))
        reps = -(-n // len(d["label"]))
        return np.tile(d["shape_context"], (reps, 1))[:n], np.tile(d["label"], reps)[:n]
    rng = np.random.default_rng(seed)
    m = rng.gamma(0.3, 1.0, (31, 1600)) * (rng.random((31, 1600)) < 0.3) + 1e-3
    m /= m.sum(1, keepdims=True)
    y = rng.integers(0, 31, n)
    X = np.abs(m[y] + 12 * m.mean() * rng.standard_normal((n, 1600))).astype(np.float32)
    return X, y


def _orient_data(n: int, seed: int):
    rng = np.random.default_rng(seed)
    ang = np.stack([rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), rng.uniform(-np.pi, np.pi, n)], 1)
    W = np.random.default_rng(1).normal(size=(6, 400))
    X = np.abs(np.concatenate([np.sin(ang), np.cos(ang)], 1) @ W) + 0.05 * rng.standard_normal((n, 400))
    return X, ang


def _measure(kind: str, n: int) -> dict:
    """Runs in a child process: build data, fit, time, and (classifiers) time a 2000-voxel prediction."""
    from training.fit import fit_orientation, fit_parts

    if kind in ("rf", "svm"):
        X, y = _part_data(n, 0)
    else:
        X, y = _orient_data(n, 0)
    before = _rss_kb("VmRSS")
    t0 = time.perf_counter()
    if kind in ("rf", "svm"):
        model = fit_parts(X, y, kind, random_state=0)
    else:
        model = fit_orientation(X, y, kind)
    fit_s = time.perf_counter() - t0
    out = {"model": kind, "n_train": n, "fit_seconds": round(fit_s, 3),
           "peak_rss_mb": round(_rss_kb("VmHWM") / 1024, 1),
           "fit_added_mb": round(max(_rss_kb("VmHWM") - before, 0) / 1024, 1),
           "train_data_mb": round(X.nbytes / 2**20, 1)}
    if kind in ("rf", "svm"):
        Xp, _ = _part_data(PREDICT_VOXELS, 1)
        model.predict_proba(Xp[:100])  # warm-up
        reps = []
        for _ in range(3):
            t1 = time.perf_counter()
            model.predict_proba(Xp)
            reps.append(time.perf_counter() - t1)
        out["predict_ms_per_frame"] = round(1000 * min(reps), 1)
        import tempfile

        from models.store import serialize

        with tempfile.TemporaryDirectory() as tmp:   # the artifact's model file (arrays + JSON)
            out["model_mb"] = round(serialize.dump(model, Path(tmp) / "m.npz").stat().st_size / 2**20, 1)
        if kind == "svm":
            out["solver_iterations"] = int(model.estimator_.n_iter_)
    else:
        out["n_relevance_vectors"] = model.n_relevance_vectors_
        if kind == "rvm":
            out["rvm_steps"], out["rvm_converged"] = int(model.regressor_.n_iter_), bool(model.regressor_.converged_)
    return out


def _rf_trees() -> str:
    from training.fit import RF_TREES

    return f"{RF_TREES['n_estimators']} trees, {RF_TREES['max_features']} features/node"


def _rf_defaults():
    from training.fit import RF_MAX_SAMPLES, RF_MIN_SAMPLES_LEAF

    return RF_MAX_SAMPLES, RF_MIN_SAMPLES_LEAF


#: ``hullforge train`` options of the unoptimised path, timed beside the default one (every shape-context
#: row, one process, the RVM after the classifiers, one multi-class liblinear call at tol 1e-3, the RVM
#: stopped at 1000 steps with learnt noise). It computes the same values for the rows it keeps.
OLD_PATH = ["--all-rows", "--workers", "1", "--no-overlap",
            "--svm-params", json.dumps({"per_class": False, "tol": 1e-3, "max_iter": 200}),
            "--rvm-params", json.dumps({"max_iter": 1000, "noise": "learn"})]


def _cli_train(dataset: Path, extra: list[str], tmp: Path) -> dict:
    """``hullforge train`` on a cold copy of ``dataset`` (no shape-context cache): wall time, the per-model
    fit times and scores it saved, and the load average around it."""
    import shutil
    import subprocess
    import sys

    from models.offline.dataset_format import CACHE_DIR

    cold = tmp / "dataset"
    shutil.rmtree(cold, ignore_errors=True)
    shutil.copytree(dataset, cold, ignore=shutil.ignore_patterns(CACHE_DIR, "*.lock"))
    art, rep = tmp / "artifacts", tmp / "report"
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "hullforge", "-q", "train", "--dataset", str(cold), "--artifacts",
                           str(art), "--report", str(rep), *extra], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise RuntimeError(f"hullforge train failed: {proc.stderr[-2000:]}")
    models = {}
    for meta in sorted(art.glob("*/v*/card.json")):
        m = json.loads(meta.read_text())
        met = m.get("metrics") or {}
        row = {"fit_seconds": met.get("fit_seconds"), "solver": met.get("solver")}
        for split in ("val", "test"):
            sm = met.get(split) or {}
            row[split] = {k: sm[k] for k in ("accuracy", "mean_part_accuracy", "error_deg_x", "error_deg_y",
                                            "error_deg_z") if k in sm}
        models[meta.parent.parent.name] = row
    shutil.rmtree(cold, ignore_errors=True)
    return {"options": extra, "wall_seconds": round(wall, 1), "load_average_before": load0,
            "load_average_after": os.getloadavg(), "models": models,
            "convergence_warnings": proc.stderr.count("ConvergenceWarning") + proc.stdout.count("did not converge")}


def run_cli(dataset, out: Path | None = None, before: bool = True) -> dict:
    """``hullforge train`` wall time on ``dataset``: the default path and (``before``) ``OLD_PATH``, back to back."""
    import tempfile

    res = {}
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        res["after"] = _cli_train(Path(dataset), [], Path(tmp) / "after")
        print(json.dumps(res["after"]), flush=True)
        if before:
            res["before"] = _cli_train(Path(dataset), OLD_PATH, Path(tmp) / "before")
            print(json.dumps(res["before"]), flush=True)
    return res


def run(part_sizes=PART_SIZES, orient_sizes=ORIENT_SIZES, out: Path | None = OUT) -> dict:
    """Measure every model at every size; write JSON to ``out`` (None: do not write); return the dict.

    With ``HULLFORGE_BENCH_DATASET`` set, also the whole ``hullforge train`` on it (cold cache), the default
    path and ``OLD_PATH`` (skip the latter with ``HULLFORGE_BENCH_TRAIN_BEFORE=0``: ~4 min idle)."""
    import importlib.util

    kinds = ["rf", "rvm", "linear"]
    if importlib.util.find_spec("models.estimators.calibrated_svm") is not None:
        kinds.insert(1, "svm")
    rows = []
    ctx = mp.get_context("spawn")
    for kind in kinds:
        for n in (part_sizes if kind in ("rf", "svm") else orient_sizes):
            # not a multiprocessing.Pool: its daemon workers make joblib fall back to n_jobs=1
            with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                r = pool.submit(_measure, kind, n).result()
            print(json.dumps(r), flush=True)
            rows.append(r)
    RF_MAX_SAMPLES, RF_MIN_SAMPLES_LEAF = _rf_defaults()
    result = {
        "bench": "train",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "data": os.environ.get("HULLFORGE_BENCH_DATASET") or "synthetic",
        "notes": "inputs: HULLFORGE_BENCH_DATASET's train split if set, else synthetic; "
                 "real shapes (1600-d shape contexts, 400-d cylindrical); forest = "
                 f"training.fit defaults ({_rf_trees()}, depth 20, <= {RF_MAX_SAMPLES} bootstrap "
                 f"voxels/tree, min {RF_MIN_SAMPLES_LEAF} per leaf), n_jobs=-1; "
                 "prediction = one frame of 2000 voxels, best of 3",
        "load_average_1min": os.getloadavg()[0],
        "models_unavailable": [m for m in ("svm",) if m not in kinds],
        "results": rows,
    }
    real = os.environ.get("HULLFORGE_BENCH_DATASET")
    if real:
        result["hullforge_train"] = run_cli(real, before=os.environ.get("HULLFORGE_BENCH_TRAIN_BEFORE", "1") != "0")
    if out is not None:
        write_json_atomic(out, result)
    return result


if __name__ == "__main__":
    print(json.dumps(run(), indent=1))
