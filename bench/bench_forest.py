"""Forest inference benchmark: scikit-learn's ``predict_proba`` vs ``models.estimators.forest.FlatForest``
(numba), one core.

The forest is the trained ``parts_rf`` of the artifact store when there is one; otherwise the training
defaults (``training.fit``: ``RF_TREES``, depth 20, ``RF_MIN_SAMPLES_LEAF``, ``RF_MAX_SAMPLES`` bootstrap
voxels per tree) grown on the synthetic shape contexts of ``bench.bench_train`` (real shapes;
they grow full-depth trees, so this is a worst case for depth), fitted on all cores. It is written with
``models.store.serialize`` and timed in a fresh process pinned to one core with one BLAS/OpenMP thread, on 2000
rows (one frame) and 30k rows. Both paths are checked to give
identical probabilities. onnxruntime is timed too when it is installed (it is not a dependency).
Results go atomically to ``bench/results/forest.json``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from models.store.files import write_json_atomic

OUT = Path(__file__).parent / "results" / "forest.json"
ROWS = (2000, 30_000)
N_TRAIN = 40_000


def _best(f, reps: int) -> float:
    f()  # warm-up (and numba's compile or cache load)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def _measure(model_path: str, rows: tuple[int, ...]) -> dict:
    """Child process, one core: load the forest and time each path."""
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    from bench.bench_train import _part_data
    from models.estimators.forest import FlatForest
    from models.store import serialize

    t0 = time.perf_counter()
    rf = serialize.load(model_path)
    load_s = time.perf_counter() - t0
    rf.n_jobs = 1
    t0 = time.perf_counter()
    flat = FlatForest.from_sklearn(rf)
    flat_build_s = time.perf_counter() - t0
    onnx = None
    try:
        import onnxruntime  # noqa: F401
        from skl2onnx import to_onnx
    except ImportError:
        onnx_note = "onnxruntime / skl2onnx not installed"
    else:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        onx = to_onnx(rf, np.zeros((1, rf.n_features_in_), np.float32), options={"zipmap": False})
        onnx = ort.InferenceSession(onx.SerializeToString(), opts, providers=["CPUExecutionProvider"])
        onnx_note = "onnxruntime, 1 thread"
    out = {"load_seconds": round(load_s, 2), "flat_build_seconds": round(flat_build_s, 2),
           "flat_mb": round(flat.nbytes / 2**20, 1), "nodes": flat.n_nodes,
           "mean_depth": float(flat.depth.mean()), "onnx": onnx_note, "rows": []}
    for n in rows:
        X, _ = _part_data(n, 1)
        ref = rf.predict_proba(X)
        got = flat.predict_proba(X)
        reps = 5 if n <= 2000 else 2
        row = {"n_rows": n, "identical_to_sklearn": bool(np.array_equal(ref, got)),
               "sklearn_ms": round(1000 * _best(lambda X=X: rf.predict_proba(X), reps), 1),
               "flat_numba_ms": round(1000 * _best(lambda X=X: flat.predict_proba(X), reps), 1)}
        if onnx is not None:
            name = onnx.get_inputs()[0].name
            probs = onnx.run(None, {name: X})[1]
            row["onnx_max_abs_diff"] = float(np.abs(probs - ref).max())
            row["onnx_ms"] = round(1000 * _best(lambda X=X, name=name: onnx.run(None, {name: X}), reps), 1)
        row["speedup_vs_sklearn"] = round(row["sklearn_ms"] / row["flat_numba_ms"], 2)
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
    return out


def _trained_forest(artifacts_root=None):
    """The trained ``parts_rf`` classifier when the artifact store has one (else None)."""
    from models.store import artifacts

    try:
        clf, card = artifacts.load("parts_rf", root=artifacts_root)
    except Exception:  # noqa: BLE001 - no store, no artifact, unreadable: fit the synthetic one
        return None, None
    return (clf, card.get("version")) if getattr(clf, "kind", None) == "rf" else (None, None)


def run(n_train: int = N_TRAIN, rows=ROWS, out: Path | None = OUT, artifacts_root=None) -> dict:
    """Time inference on one core of the trained ``parts_rf`` if there is one, else of the default forest
    fitted on ``n_train`` synthetic voxels; write JSON."""
    from bench.bench_train import _part_data
    from models.store import serialize

    clf, version = _trained_forest(artifacts_root)
    fit_s = None
    if clf is None:
        from training.fit import fit_parts

        X, y = _part_data(n_train, 0)
        t0 = time.perf_counter()
        clf = fit_parts(X, y, "rf", random_state=0)
        fit_s = time.perf_counter() - t0
        del X, y
    with tempfile.TemporaryDirectory() as tmp:
        path = serialize.dump(clf.estimator_, Path(tmp) / "forest.npz")
        size_mb = path.stat().st_size / 2**20
        env = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update({k: "1" for k in env})
        try:
            with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
                res = pool.submit(_measure, str(path), tuple(rows)).result()
        finally:
            for k, v in env.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    result = {
        "bench": "forest",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "forest": {"source": f"trained parts_rf {version}" if fit_s is None else "synthetic (no trained parts_rf)",
                   "n_train": None if fit_s is None else n_train, "n_estimators": len(clf.estimator_.estimators_),
                   "fit_seconds": None if fit_s is None else round(fit_s, 1),
                   "model_file_mb": round(size_mb, 1), **{k: res.pop(k) for k in ("nodes", "mean_depth")}},
        "notes": "one core (sched_setaffinity) and 1 BLAS/OpenMP thread; sklearn predict_proba with n_jobs=1; "
                 "best of 5 (2000 rows) or 2 (30k rows) after a warm-up; synthetic shape contexts",
        "load_average_1min": os.getloadavg()[0],
        **res,
    }
    if out is not None:
        write_json_atomic(out, result)
    return result


if __name__ == "__main__":
    import sys

    print(json.dumps(run(*( [int(sys.argv[1])] if len(sys.argv) > 1 else [])), indent=1))
