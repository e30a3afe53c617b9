"""Forest inference benchmark: scikit-learn's ``predict_proba`` vs ``models.estimators.forest.FlatForest``
(numba), one core.

The forest is the trained ``parts_rf`` of the artifact store when there is one; otherwise the training
defaults (``training.fit``: ``RF_TREES``, depth 20, ``RF_MIN_SAMPLES_LEAF``, ``RF_MAX_SAMPLES`` bootstrap
voxels per tree) grown on the synthetic shape contexts of ``bench.bench_train`` (real shapes;
they grow full-depth trees, so this is a worst case for depth), fitted on all cores. It is saved as a
``parts_rf`` artifact twice, in the compact tree encoding ``artifacts.save`` writes and as full node tables
(``hullforge-npz/1``), and timed in a fresh process pinned to one core with one BLAS/OpenMP thread:
``artifacts.load`` of each file, then inference on 2000 rows (one frame) and 30k rows. The compact file's
forest is checked to predict bit for bit as the full one, by scikit-learn's walk and by FlatForest.
onnxruntime is timed too when it is installed (it is not a dependency). Results go atomically to
``bench/results/forest.json``.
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


def _measure(roots: dict[str, str], rows: tuple[int, ...]) -> dict:
    """Child process, one core: ``artifacts.load`` each encoding (best of 3), then time each path on the
    compact one's forest."""
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    from bench.bench_train import _part_data
    from models.estimators.forest import FlatForest
    from models.store import artifacts

    load_s, models = {}, {}
    for enc, root in roots.items():
        times = []
        for _ in range(3):
            models.pop(enc, None)
            t0 = time.perf_counter()
            models[enc] = artifacts.load("parts_rf", root=root)[0]
            times.append(time.perf_counter() - t0)
        load_s[enc] = round(min(times), 2)
    rf, rf_full = models["compact"].estimator_, models["full"].estimator_
    rf.n_jobs = rf_full.n_jobs = 1
    t0 = time.perf_counter()
    flat = FlatForest.from_sklearn(rf)
    flat_build_s = time.perf_counter() - t0
    flat_full = FlatForest.from_sklearn(rf_full)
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
    out = {"load_seconds": load_s, "flat_build_seconds": round(flat_build_s, 2),
           "flat_mb": round(flat.nbytes / 2**20, 1), "nodes": flat.n_nodes,
           "mean_depth": float(flat.depth.mean()), "onnx": onnx_note, "rows": []}
    for n in rows:
        X, _ = _part_data(n, 1)
        ref = rf_full.predict_proba(X)                          # the trees as trained
        got = flat.predict_proba(X)
        same = [np.array_equal(ref, rf.predict_proba(X)), np.array_equal(ref, flat_full.predict_proba(X)),
                np.array_equal(models["full"].predict_proba(X), models["compact"].predict_proba(X))]
        reps = 5 if n <= 2000 else 2
        row = {"n_rows": n, "identical_to_sklearn": bool(np.array_equal(ref, got)),
               "compact_identical_to_full": bool(all(same)),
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


def _artifact_roots(clf, tmp: Path) -> dict[str, str]:
    """``clf`` saved as ``parts_rf`` under ``tmp/compact`` (``artifacts.save``) and ``tmp/full`` (the same
    card, the model file written as full node tables)."""
    from models.store import artifacts, serialize
    from models.store.files import sha256_file, write_json_atomic

    vdir = artifacts.save(clf, "parts_rf", tmp / "compact")
    full = tmp / "full" / "parts_rf" / vdir.name
    full.mkdir(parents=True)
    serialize.dump(clf, full / "model.npz", compact=False)
    card = json.loads((vdir / "card.json").read_text())
    card.update(sha256=sha256_file(full / "model.npz"), model_format=serialize.FORMATS[0])
    write_json_atomic(full / "card.json", card)
    return {"full": str(tmp / "full"), "compact": str(tmp / "compact")}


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
        roots = _artifact_roots(clf, Path(tmp))
        size_mb = {enc: round(next(Path(r).glob("parts_rf/v*/model.npz")).stat().st_size / 2**20, 1)
                   for enc, r in roots.items()}
        n_trees = len(clf.estimator_.estimators_)
        del clf                                                   # the child loads its own copies
        env = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update({k: "1" for k in env})
        try:
            with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
                res = pool.submit(_measure, roots, tuple(rows)).result()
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
                   "n_train": None if fit_s is None else n_train, "n_estimators": n_trees,
                   "fit_seconds": None if fit_s is None else round(fit_s, 1),
                   "model_file_mb": size_mb, **{k: res.pop(k) for k in ("nodes", "mean_depth")}},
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
