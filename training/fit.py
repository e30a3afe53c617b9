"""Fit the paper's models on a dataset's train split, score them on val and test, save artifacts.

Models and artifact names: ``orientation_rvm`` / ``orientation_linear`` (``models.estimators.orientation``) and
``parts_rf`` / ``parts_svm`` (``models.estimators.part_classifier``). Training data comes only from
``training.reader.load_split(..., "train")``, which refuses any shard that is not train; val and test
are read afterwards, for scores only.

Forest size: the paper's forest (300 trees, depth 20) grown on hundreds of thousands of voxels with
leaves of one sample would be gigabytes (each node stores 31 class fractions in float64). So by
default each tree is grown on a bootstrap of at most ``RF_MAX_SAMPLES`` voxels and leaves hold at
least ``RF_MIN_SAMPLES_LEAF``: the trees together still see all the data, train several times faster,
and keep the artifact to a few hundred MB. The forest is 40 trees testing 40 features per node, not
the paper's 300 x 10 (``RF_TREES``): fewer, larger trees for the same nodes are more accurate and a
fraction of the cost per frame at run time.

Parallelism: the forest's trees are fitted through joblib, so ``backend="dask"`` only wraps the same
``fit`` in ``joblib.parallel_backend("dask")`` with a ``distributed.Client``. The per-tree seeds are
drawn from ``random_state`` before any tree is fitted, so the forest is the same on either backend.
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path

import numpy as np

from training import evaluate as ev
from training.reader import open_dataset, parse_bytes, shared_workers

__all__ = ["train", "fit_orientation", "fit_parts", "parallel_context", "MODEL_NAMES", "ARTIFACT_NAMES"]

MODEL_NAMES = ("rf", "svm", "rvm", "linear")
ARTIFACT_NAMES = {"rf": "parts_rf", "svm": "parts_svm", "rvm": "orientation_rvm", "linear": "orientation_linear"}
#: Each tree grows on a bootstrap of at most this many voxels and stops at leaves of this many: a
#: depth-20 forest on every voxel is several GB on disk and ~0.5 s per frame to evaluate; this keeps the
#: artifact in the low hundreds of MB for a point or two of accuracy.
RF_MAX_SAMPLES = 120_000
RF_MIN_SAMPLES_LEAF = 5
#: Trees and features tested per node. Measured on the default set's val split (249 train voxels per
#: frame, unweighted, leaves of 15): 300 x 10 features 70.4 %, 100 x 10 70.4 % (same accuracy, a third
#: of the run-time cost), 100 x 40 73.5 %, 100 x 10 with leaves of 5 72.9 %, 100 x 40 with leaves of 5
#: 75.3 % (mean per-part recall 40.9 -> 53.0 %). Then, with the class weights below and leaves of 5, at
#: about the same total nodes (trees x bootstrap voxels): 100 x 40,000 76.71 % (908k nodes, 25 ms per
#: 1000 voxels in scikit-learn), 60 x 80,000 77.15 %, 40 x 120,000 77.18 % (796k nodes, 13 ms),
#: 30 x 160,000 76.96 %: 40 x 120,000 is kept (test 75.03 -> 75.51 %).
RF_TREES = {"n_estimators": 40, "max_features": 40}
#: Class weights n_c^-0.5 (``models.estimators.part_classifier.tempered_class_weight``): unweighted, the forest's
#: leaves of 15 voxels starve the joint parts (wrists 0 %, feet 1 %, knees 11 % recall). Measured on the
#: default set (test / val): accuracy 69.3 -> 73.2 / 70.4 -> 74.8 %, mean per-part recall 38.3 -> 55.5 /
#: 40.6 -> 59.0 %; power 1 ("balanced") costs overall accuracy (seen on a partial set: 67 -> 64 %).
RF_CLASS_WEIGHT_POWER = 0.5
#: The SVMs' cost grows with the voxels (liblinear, 31 one-vs-rest problems); beyond this many they are
#: fitted on a reproducible random subset. The inputs are scaled but not centred and passed as CSR
#: (``models.estimators.part_classifier``), so a pass of dual coordinate descent costs the non-zeros (~19 % of a shape
#: context), not every entry. Solver: liblinear's primal trust-region Newton at its own default for that
#: solver (``tol=0.01``; scikit-learn's 1e-4 is what made the primal look slow): on the default set's
#: 40k rows (one run, both under load), 62 s, val 70.6 %, at most 106 Newton steps of 1000, against
#: the dual's 100 s, val 70.2 %, 742 passes at its default ``tol=0.1`` (and at the primal's tol 1e-3,
#: 160 s, 70.3 %). One binary problem per class (``per_class``), on ``workers`` processes.
SVM_MAX_SAMPLES = 40_000
SVM_DEFAULTS = {"dual": False, "C": 0.01, "max_iter": 1000, "tol": 0.01, "per_class": True}
#: Rows the RVM is fitted on after the turn rolls (8 per frame on the default descriptor): its kernel
#: matrix is N x N and each step costs O(N M); 3000 of the 8000 rolled rows of the default set keep the
#: fit to seconds and were as accurate as 2000 (test yaw 16.7 vs 16.6 deg) in the measurement.
RVM_MAX_SAMPLES = 3000
#: The RVM's kernel, noise and outputs, measured on the default set's val split (1000 train frames; the RVM
#: in its canonical frame, ``models.estimators.orientation``, on 3 rolls per frame = 3000 rows). The noise is
#: fixed: learnt, it collapses and the RVM interpolates (rolled rows, gamma 0.0025: 922 of 1000 rows kept,
#: noise variance 0.007; canonical rows: 839 of 1000). Fixed at 0.5 (standardised targets) with gamma 0.001
#: (0.4 / descriptor length) it converges in 1837 steps keeping 607 of 3000 rows (20 %). All 6 sin/cos
#: outputs are kept: 3 PCA components explain 85 % of them and lose pitch and roll (val Y 3.89 -> 3.33 deg).
RVM_PARAMS = {"gamma": 0.001, "noise": 0.5, "max_iter": 5000}
RVM_COMPONENTS = 6
#: Share of ``max_memory`` given to the training voxels; the rest is headroom for the SVM's scaled
#: copy, the forest itself and the evaluation arrays.
TRAIN_MEMORY_SHARE = 0.4
DEFAULT_VOXELS_PER_FRAME = 300
EVAL_VOXELS_PER_FRAME = 400
#: The forest's per-voxel inputs (``models.descriptors.voxel_features.FEATURE_SETS``), chosen by the "features"
#: key of its parameters (``hullforge train --rf-params '{"features": "shape_context+geodesic"}'``, with an
#: optional "voxel_features" dict of ``VoxelFeatureConfig`` fields). Measured on the default set's val split
#: (this forest, the same training voxels; ``hullforge evaluate --split val --no-refine --max-turn 0``, each
#: model with its own calibrated runtime): shape contexts alone, through the pipeline with the predicted
#: orientation, 75.12 % of voxels, mean per-part recall 63.3 %, wrists 14.2 / 17.9 %, lower arms 52.4 / 49.0 %,
#: joints 83.7 mm after the skeleton fit; with the geodesic features (3-voxel cells, block x4) 75.51 %, 66.9 %,
#: wrists 24.5 / 27.7 %, lower arms 62.3 / 54.9 %, joints 78.8 mm (test: 71.64 -> 73.25 %, wrists 11 -> 19-20 %,
#: joints 78.2 -> 74.4 mm). The forest's default is the geodesic set; the SVMs take shape contexts only
#: (``{"features": "shape_context"}`` gives the paper's forest, the baseline).
PART_FEATURES = "shape_context+geodesic"
#: The forest's context stage (``training.context``; ``--rf-params '{"context": false}'`` leaves it out).
CONTEXT = True


@contextlib.contextmanager
def parallel_context(backend: str = "local", scheduler: str | None = None):
    """joblib backend for the forest: local processes/threads, or a Dask cluster at ``scheduler``.

    ``backend="dask"`` without a scheduler starts a ``LocalCluster`` for the duration (handy for tests).
    """
    if backend == "local":
        yield None
        return
    if backend != "dask":
        raise ValueError(f"backend={backend!r}: expected 'local' or 'dask'")
    import joblib

    from models.offline.cluster import dask_client

    with dask_client(scheduler, workers=2) as client, joblib.parallel_backend("dask"):
        yield client


def fit_orientation(X, y, kind: str, params: dict | None = None, descriptor_config=None, groups=None):
    """OrientationRegressor(kind) fitted on descriptors X (N, 400) and angles y (N, 3) radians.

    By default the regressor is made equivariant to turning (``angular_bins`` of the dataset's
    descriptor; see ``models.estimators.orientation``); the RVM sees at most ``RVM_MAX_SAMPLES`` of the rolled rows,
    with ``RVM_PARAMS`` and ``RVM_COMPONENTS``. ``params`` override (``{"angular_bins": 0}`` gives the paper's
    plain regressor; its ``rvm_params`` update ``RVM_PARAMS``). ``groups``: (N,) sequence labels, kept within
    one fold of the RVM's out-of-fold headings.
    """
    from models.descriptors.shape_context import DescriptorConfig
    from models.estimators.orientation import OrientationRegressor

    cfg = descriptor_config or DescriptorConfig()
    kw = {"angular_bins": cfg.cyl_angular, "max_samples": RVM_MAX_SAMPLES if kind == "rvm" else None}
    params = dict(params or {})
    if kind == "rvm":
        kw["n_components"] = RVM_COMPONENTS
        kw["rvm_params"] = {**RVM_PARAMS, **(params.pop("rvm_params", None) or {})}
    kw.update(params)
    return OrientationRegressor(kind=kind, **kw).fit(X, y, groups=groups)


def rf_params_for(n_samples: int, overrides: dict | None = None) -> dict:
    """Forest parameters for a training set of ``n_samples`` voxels (see module docstring)."""
    params = {**RF_TREES, "max_samples": (RF_MAX_SAMPLES if n_samples > RF_MAX_SAMPLES else None),
              "min_samples_leaf": RF_MIN_SAMPLES_LEAF, "class_weight": RF_CLASS_WEIGHT_POWER}
    params.update(overrides or {})
    return params


def part_features(params: dict | None, kind: str):
    """(feature set name, ``VoxelFeatureConfig`` or None, the other parameters) from a parts model's
    parameters (``PART_FEATURES``); a bad entry is a one-line error naming the field."""
    from models.descriptors.voxel_features import BASELINE, FEATURE_SETS, VoxelFeatureConfig
    from models.errors import HullforgeError

    params = dict(params or {})
    name = params.pop("features", PART_FEATURES if kind == "rf" else BASELINE)
    given = params.pop("voxel_features", None)
    where = f"{kind}_params (--{kind}-params)"
    if name not in FEATURE_SETS:
        raise HullforgeError(f"{where} field 'features': {name!r}, expected one of {list(FEATURE_SETS)}")
    if name == BASELINE:
        if given is not None:
            raise HullforgeError(f"{where} field 'voxel_features': set, but 'features' is {BASELINE!r}; expected "
                                 "it only with the geodesic features")
        return name, None, params
    if kind != "rf":
        raise HullforgeError(f"{where} field 'features': {name!r}; expected {BASELINE!r} (the SVMs' calibration "
                             "bound assumes shape-context rows)")
    if given is not None and not isinstance(given, dict):
        raise HullforgeError(f"{where} field 'voxel_features': expected an object of VoxelFeatureConfig fields")
    try:
        cfg = VoxelFeatureConfig.from_dict(given or {})
    except (TypeError, ValueError) as exc:
        raise HullforgeError(f"{where} field 'voxel_features': {exc}") from None
    return name, cfg, params


def context_setting(params: dict | None, voxel_features):
    """(``ContextConfig`` or None, the other parameters) from the forest's parameters: key "context" is true
    (the default: ``CONTEXT``), false (the first stage alone, the baseline) or an object of ContextConfig
    fields; the context stage reads the geodesic features, so it is off for shape contexts alone."""
    from models.descriptors.part_context import ContextConfig
    from models.errors import HullforgeError

    params = dict(params or {})
    given = params.pop("context", CONTEXT)
    if given is False or voxel_features is None:
        if given not in (False, CONTEXT):
            raise HullforgeError("rf_params (--rf-params) field 'context': set, but the forest takes shape contexts "
                                 "alone; expected it only with the geodesic features")
        return None, params
    if given is True:
        return ContextConfig(), params
    if not isinstance(given, dict):
        raise HullforgeError(f"rf_params (--rf-params) field 'context': {given!r}, expected true, false or an "
                             "object of ContextConfig fields")
    try:
        return ContextConfig.from_dict(given), params
    except (TypeError, ValueError) as exc:
        raise HullforgeError(f"rf_params (--rf-params) field 'context': {exc}") from None


def fit_parts(X, y, kind: str, *, params: dict | None = None, descriptor_config=None, random_state: int = 0,
              backend: str = "local", scheduler: str | None = None, n_jobs: int | None = None,
              voxel_features=None):
    """PartClassifier(kind) on shape contexts X (n, 1600) and labels y (n,); the forest on ``backend``;
    ``n_jobs``: processes for the SVM's classes (the result does not depend on it). ``voxel_features``: the
    ``VoxelFeatureConfig`` of the columns appended to X (``models.descriptors.voxel_features.part_inputs``)."""
    from models.estimators.part_classifier import PartClassifier

    extra = {}
    if voxel_features is not None:
        extra["voxel_features"] = voxel_features.to_dict()
    if kind == "rf":
        clf = PartClassifier(kind="rf", rf_params=rf_params_for(len(X), params),
                             descriptor_config=descriptor_config, random_state=random_state, n_jobs=-1)
        with parallel_context(backend, scheduler):
            return clf.fit(X, y, **extra)
    svm_params = dict(SVM_DEFAULTS)
    svm_params.update(params or {})
    max_n = svm_params.pop("max_samples", SVM_MAX_SAMPLES)
    if n_jobs is not None:
        svm_params.setdefault("n_jobs", n_jobs)
    if max_n is not None and len(X) > max_n:
        keep = np.sort(np.random.default_rng([random_state, 2]).choice(len(X), int(max_n), replace=False))
        X, y = X[keep], np.asarray(y)[keep]
    return PartClassifier(kind="svm", svm_params=svm_params, descriptor_config=descriptor_config,
                          random_state=random_state).fit(X, y)


def _descriptor_config(manifest: dict):
    """The DescriptorConfig the dataset was built with (manifest ``config.descriptors``), else default."""
    from models.descriptors.shape_context import DescriptorConfig

    cfg = (manifest.get("config") or {}).get("descriptors")
    if isinstance(cfg, dict):
        try:
            return DescriptorConfig.from_dict(cfg)
        except (TypeError, ValueError):
            pass
    return DescriptorConfig()


def _fit_orientation_timed(X, y, kind: str, params: dict | None, descriptor_config, quiet: bool = False,
                           groups=None):
    """(fitted OrientationRegressor, seconds): a job for the background process (its bar stays quiet)."""
    if quiet:
        logging.getLogger().setLevel(logging.ERROR)
    t = time.perf_counter()
    model = fit_orientation(X, y, kind, params, descriptor_config=descriptor_config, groups=groups)
    return model, time.perf_counter() - t


@contextlib.contextmanager
def _background_rvm(ds, models, rvm_params, enabled: bool):
    """An ``AsyncResult`` of the RVM fitted in a spawned process on the train frames' descriptors, or
    None (not asked for, or ``enabled`` false); the process is terminated on leaving."""
    if "rvm" not in models or not enabled:
        yield None
        return
    import multiprocessing as mp

    ori = _load(ds, "train", ("cylindrical", "orientation", "subject", "sequence"), None, np.random.default_rng(0),
                None)
    pool = mp.get_context("spawn").Pool(1)
    try:
        yield pool.apply_async(_fit_orientation_timed, (ori["cylindrical"], ori["orientation"], "rvm",
                                                        {"rvm_params": rvm_params} if rvm_params else None,
                                                        _descriptor_config(ds.manifest), True,
                                                        _sequence_groups(ori)))
    finally:
        pool.terminate()
        pool.join()


def train(dataset, models=MODEL_NAMES, *, max_memory="4GB", backend: str = "local", scheduler: str | None = None,
          artifacts=None, voxels_per_frame: int | None = DEFAULT_VOXELS_PER_FRAME,
          eval_voxels_per_frame: int = EVAL_VOXELS_PER_FRAME, seed: int = 0, rf_params: dict | None = None,
          svm_params: dict | None = None, rvm_params: dict | None = None, workers: int = 2,
          sc_rows: bool = True, overlap: bool = True, log=None) -> dict:
    """Fit ``models`` on the train split of ``dataset``, score on val/test, save; return the results.

    ``workers``: processes for the shape contexts of a read and for the SVM's classes (results do not
    depend on it). ``sc_rows``: compute only the kept voxels' shape-context rows (False: every row, the
    old path; same values). ``overlap``: fit the RVM in a background process while the shape contexts
    are read and the classifiers fitted (it needs only the frames' descriptors, and is one core's work).

    Returns ``{"dataset": {...}, "models": {name: {"artifact", "fit_seconds", "params", "metrics"}},
    "eval": {...arrays for the report...}}``.
    """
    models = tuple(models)
    bad = [m for m in models if m not in MODEL_NAMES]
    if bad:
        raise ValueError(f"unknown model(s) {bad}; expected some of {MODEL_NAMES}")
    ds = open_dataset(dataset)
    with _background_rvm(ds, models, rvm_params, overlap and workers > 1) as rvm_job, shared_workers(workers):
        return _train(ds, models, max_memory=max_memory, backend=backend, scheduler=scheduler, artifacts=artifacts,
                      voxels_per_frame=voxels_per_frame, eval_voxels_per_frame=eval_voxels_per_frame, seed=seed,
                      rf_params=rf_params, svm_params=svm_params, rvm_params=rvm_params, workers=workers,
                      sc_rows=sc_rows, rvm_job=rvm_job, log=log)


def _train(ds, models, *, max_memory, backend, scheduler, artifacts, voxels_per_frame, eval_voxels_per_frame, seed,
           rf_params, svm_params, rvm_params, workers, sc_rows, rvm_job, log) -> dict:
    """``train`` after its checks, inside the background RVM's lifetime (``rvm_job``: its result or None)."""
    log = log or logging.getLogger(__name__).info  # the CLI passes print: these lines are its output
    from models.store import artifacts as art

    budget = parse_bytes(max_memory)
    dcfg = _descriptor_config(ds.manifest)
    ds_card = {"id": ds.id, "checksum": ds.manifest_sha256}
    results = {"dataset": {"id": ds.id, "name": ds.name, "root": str(ds.root), "manifest_sha256": ds.manifest_sha256,
                           "frames": {s: ds.n_frames(s) for s in ("train", "val", "test")}},
               "models": {}, "eval": {}}
    want_parts = [m for m in models if m in ("rf", "svm")]
    want_ori = [m for m in models if m in ("rvm", "linear")]
    feats = {}                       # parts model -> (feature set, VoxelFeatureConfig or None)
    context = None
    if "rf" in want_parts:
        rf_set, rf_cfg, rf_params = part_features(rf_params, "rf")
        feats["rf"] = (rf_set, rf_cfg)
        context, rf_params = context_setting(rf_params, rf_cfg)
    if "svm" in want_parts:
        svm_set, _, svm_params = part_features(svm_params, "svm")
        feats["svm"] = (svm_set, None)
    fcfg = feats.get("rf", (None, None))[1]
    fields = ("cylindrical", "orientation", "subject", "sequence", "frame") + \
        (("shape_context", "label") if want_parts else ())
    # Held-out data first (small: voxels capped per frame), so the train arrays are the last big allocation.
    held = _load_held(ds, fields, budget, seed, eval_voxels_per_frame, workers, sc_rows, bool(want_parts), log,
                      fcfg)
    tr = _load_train(ds, fields, budget, np.random.default_rng(seed), voxels_per_frame, workers, sc_rows,
                     bool(want_parts), held, results["dataset"], log, fcfg)
    for name in models:
        t1 = time.perf_counter()
        if name == "rvm" and rvm_job is not None:
            model, fit_s = rvm_job.get()  # its own process's time; waited for only if still running
        else:
            model = _fit_one(name, tr, name in want_ori, dcfg=dcfg, seed=seed, backend=backend, scheduler=scheduler,
                             workers=workers, rf_params=rf_params, svm_params=svm_params, rvm_params=rvm_params,
                             voxel_features=feats.get(name, (None, None))[1])
            if name == "rf" and context is not None:
                from training.context import fit_context, score_context

                def first(X, y):
                    return fit_parts(X, y, "rf", params=rf_params, descriptor_config=dcfg, random_state=seed,
                                     backend=backend, scheduler=scheduler, voxel_features=rf_cfg)

                fit_context(ds, model, tr, config=context, seed=seed, workers=workers, fit_first=first, log=log,
                            parallel=lambda: parallel_context(backend, scheduler))
            fit_s = time.perf_counter() - t1
        metrics = {"fit_seconds": round(fit_s, 2), "train_frames": int(len(tr["orientation"]))}
        if name == "rf" and context is not None:
            metrics["context"] = {s: score_context(ds, model, s, workers) for s in ("val", "test")
                                  if ds.n_frames(s)}
        own = feats.get(name, (None, None))[1]
        ev_out = _score_held(name in want_ori, model, held, metrics, lambda d, own=own: _part_X(d, own, dcfg))
        metrics.update(_solver_metrics(name, model, tr, name in want_ori, svm_params))
        params = _model_params(name, model, tr, rf_params, svm_params)
        if name in feats:
            params["features"] = _feature_card(*feats[name], dcfg)
        path = art.save(model, ARTIFACT_NAMES[name], artifacts, dataset=ds_card, params=params, metrics=metrics,
                        extra={"dataset_root": str(ds.root), "manifest_sha256": ds.manifest_sha256,
                               "train_tasks": results["dataset"]["train_tasks"], "backend": backend,
                               "voxels_per_frame": tr.get("voxels_per_frame"), "seed": seed})
        summary = _summary(name, metrics)
        log(f"{name}: fit {fit_s:.1f} s; {summary}; saved {path}")
        results["models"][name] = {"artifact": str(path), "fit_seconds": fit_s, "params": params,
                                   "metrics": metrics}
        results["eval"][name] = ev_out
    results["held"] = {s: {k: h[k] for k in ("orientation", "subject", "sequence", "frame")} for s, h in held.items()}
    return results


def _load_held(ds, fields, budget, seed, voxels_per_frame, workers, sc_rows, parts: bool, log,
               part_features=None) -> dict:
    """val and test (those with frames), voxels capped per frame, within 15 % of the memory budget."""
    held = {}
    for split in ("val", "test"):
        if ds.n_frames(split) == 0:
            continue
        held[split] = _load(ds, split, fields, None if budget is None else budget * 0.15,
                            np.random.default_rng([seed, 1]), voxels_per_frame, workers, sc_rows, part_features)
        log(f"{split}: {len(held[split]['orientation'])} frames"
            + (f", {len(held[split]['label'])} voxels" if parts else ""))
    return held


def _load_train(ds, fields, budget, rng, voxels_per_frame, workers, sc_rows, parts: bool, held: dict,
                about: dict, log, part_features=None) -> dict:
    """The train split within its share of the budget; records its size in ``about`` (the results'
    dataset entry) and refuses a task that is also held out."""
    t0 = time.perf_counter()
    tr = _load(ds, "train", fields, None if budget is None else budget * TRAIN_MEMORY_SHARE, rng, voxels_per_frame,
               workers, sc_rows, part_features)
    about["train_voxels_per_frame"] = tr.get("voxels_per_frame")
    about["train_voxels"] = int(len(tr["label"])) if parts else 0
    log(f"train: {len(tr['orientation'])} frames" + (f", {len(tr['label'])} voxels "
        f"({tr['voxels_per_frame']} per frame)" if parts else "") + f", read in {time.perf_counter() - t0:.1f} s")
    held_keys = {str(k) for s in held.values() for k in s["task"]}
    leaked = held_keys & {str(k) for k in tr["task"]}
    if leaked:  # the reader guarantees this; checked again because a leak would void every number
        raise RuntimeError(f"held-out tasks appear in the training data: {sorted(leaked)[:5]}")
    about["train_tasks"] = sorted({str(k) for k in tr["task"]})
    return tr


def _fit_one(name: str, tr: dict, orientation: bool, *, dcfg, seed, backend, scheduler, workers, rf_params,
             svm_params, rvm_params, voxel_features=None):
    if orientation:
        return fit_orientation(tr["cylindrical"], tr["orientation"], name,
                               {"rvm_params": rvm_params} if name == "rvm" and rvm_params else None,
                               descriptor_config=dcfg, groups=_sequence_groups(tr))
    return fit_parts(_part_X(tr, voxel_features, dcfg), tr["label"], name,
                     params=rf_params if name == "rf" else svm_params, descriptor_config=dcfg, random_state=seed,
                     backend=backend if name == "rf" else "local", scheduler=scheduler, n_jobs=workers,
                     voxel_features=voxel_features)


def _part_X(d: dict, voxel_features, dcfg):
    """A parts model's input rows from ``load_split``'s output: the part inputs when the model takes the
    geodesic features, else the shape contexts (the first columns of the part inputs, when those were read)."""
    if voxel_features is not None:
        return d["part_inputs"]
    return d["shape_context"] if "shape_context" in d else d["part_inputs"][:, :dcfg.sc_dim]


def _feature_card(name: str, voxel_features, dcfg) -> dict:
    """What the card says about a parts model's inputs: the set and the width of each block, in order."""
    out = {"set": name, "widths": {"shape_context": int(dcfg.sc_dim)}}
    if voxel_features is not None:
        from models.descriptors.voxel_features import feature_names

        out["widths"]["geodesic"] = int(voxel_features.dim)
        out["voxel_features"] = voxel_features.to_dict()
        out["names"] = list(feature_names(voxel_features))
    return out


def _sequence_groups(frames: dict) -> np.ndarray:
    """(F,) the motion of each frame, mirror or not: frames of one motion share a fold of the RVM's
    out-of-fold headings, so the headings it is fitted on come from motions the ridge has not seen."""
    return np.array([str(q).removesuffix("_mirror") for q in frames["sequence"]])


def _score_held(orientation: bool, model, held: dict, metrics: dict, part_X=None) -> dict:
    """Score ``model`` on each held-out split into ``metrics[split]``; the per-split details for the report.
    ``part_X(split data)``: a parts model's input rows (default: the shape contexts)."""
    ev_out = {}
    for split, h in held.items():
        if orientation:
            pred = model.predict(h["cylindrical"])
            metrics[split] = ev.orientation_metrics(h["orientation"], pred)
            ev_out[split] = {"pred": pred,
                             "by_sequence": ev.orientation_by_sequence(h["orientation"], pred, h["subject"],
                                                                       h["sequence"])}
        else:
            t2 = time.perf_counter()
            pred = model.predict(h["shape_context"] if part_X is None else part_X(h))
            pm = ev.part_metrics(h["label"], pred)
            metrics[split] = {"accuracy": pm["accuracy"], "mean_part_accuracy": pm["mean_part_accuracy"],
                              "per_part_recall": {k: (None if v is None else round(v, 4))
                                                  for k, v in pm["per_part"].items()},
                              "n_voxels": pm["n_voxels"],
                              "predict_ms_per_1000_voxels": 1000 * (time.perf_counter() - t2) / len(pred) * 1000}
            ev_out[split] = pm
    return ev_out


def _solver_metrics(name: str, model, tr: dict, orientation: bool, svm_params) -> dict:
    """Relevance vectors and RVM convergence; or the voxels fitted and liblinear's iterations vs its cap."""
    out: dict = {}
    if orientation:
        out["n_relevance_vectors"] = model.n_relevance_vectors_
        out["train_rows"] = int(model.n_train_rows_)
        reg = model.regressor_
        if hasattr(reg, "converged_"):   # the RVM: say whether it converged or stopped at max_iter
            out["relevance_fraction"] = round(model.n_relevance_vectors_ / model.n_train_rows_, 4)
            out["solver"] = {"steps": int(reg.n_iter_), "max_iter": int(reg.max_iter),
                             "converged": bool(reg.converged_),
                             "noise_variance": [float(v) for v in np.atleast_1d(reg.noise_variance_)],
                             "noise_at_floor": bool(reg.noise == "learn" and np.isclose(
                                 float(np.max(reg.beta_)), 1.0 / reg.min_noise))}
        return out
    n_fit = len(tr["label"])
    if name == "svm":
        cap = {**SVM_DEFAULTS, "max_samples": SVM_MAX_SAMPLES, **(svm_params or {})}["max_samples"]
        n_fit = n_fit if cap is None else min(n_fit, int(cap))
    out["train_voxels"] = int(n_fit)
    if name == "svm":                  # liblinear iterations (Newton steps) of the slowest class vs the cap
        svm = model.estimator_
        out["solver"] = {"iterations": int(svm.n_iter_), "max_iter": int(svm.max_iter),
                         "converged": bool(int(svm.n_iter_) < int(svm.max_iter))}
        if getattr(svm, "n_iter_per_class_", None) is not None:
            out["solver"]["iterations_per_class"] = [int(v) for v in svm.n_iter_per_class_]
    return out


def _model_params(name: str, model, tr: dict, rf_params, svm_params) -> dict:
    params = model.get_params(deep=False)
    if name == "rf":
        params["rf_params_resolved"] = rf_params_for(len(tr["label"]), rf_params)
        params["context"] = getattr(model, "context_config_", None)
    if name == "svm":
        params["svm_params_resolved"] = {**SVM_DEFAULTS, "max_samples": SVM_MAX_SAMPLES, **(svm_params or {})}
    return params


def _summary(name: str, metrics: dict) -> str:
    t = metrics.get("test") or metrics.get("val") or {}
    if "accuracy" in t:
        return f"test accuracy {100 * t['accuracy']:.1f} %"
    if "error_deg_x" in t:
        return "test error X/Y/Z {:.1f}/{:.1f}/{:.1f} deg".format(t["error_deg_x"], t["error_deg_y"], t["error_deg_z"])
    return "no held-out split"


def _load(ds, split, fields, budget, rng, voxels_per_frame, workers: int = 1, sc_rows: bool = True,
          part_features=None):
    from training.reader import load_split

    return load_split(ds, split, fields, max_memory=None if budget is None else int(budget), rng=rng,
                      voxels_per_frame=voxels_per_frame, workers=workers, sc_rows=sc_rows,
                      part_features=part_features)


def default_report_dir(dataset_name: str) -> Path:
    from training.report import report_dir

    return report_dir(dataset_name)
