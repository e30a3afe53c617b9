"""The part forest's context stage (``models.descriptors.part_context``), fitted on out-of-fold labels.

The second forest must learn from first-stage probabilities as wrong as the runtime's: a forest labelling
the frames it was grown on is right far more often. So the train split's motions (a motion with its
mirror) are dealt into ``CONTEXT_FOLDS`` folds, a first-stage forest with the default's parameters is grown
on the others' voxels, and each train frame is labelled by the forest that did not see its motion. Every
sampled voxel of the frame is labelled (the context means need the runtime's sample density), and
``CONTEXT_VOXELS_PER_FRAME`` of them, drawn per frame from the seed, become the context forest's rows.

Measured on the CMU default (``hullforge train``'s report, stored descriptors at the true yaw, every sampled
voxel of each frame; the 40-tree geodesic forest as the first stage; 2 folds), first stage -> with the context
stage:
val accuracy 77.3 -> 78.4 %, mean per-part recall 68.0 -> 72.3 %, wrists 22.8 / 27.5 -> 45.1 / 45.8 %,
elbows 56.2 / 58.8 -> 64.3 / 66.1 %; test 76.5 -> 78.3 %, 63.5 -> 67.7 %, wrists 17.0 / 19.8 -> 31.1 / 30.0 %.
On val, means over balls of 6 and 15 cm of the samples (``scipy.spatial.cKDTree`` pairs) gave 78.4 % as
well, and with them class weights n_c^-0.75 instead of the first stage's -0.5 76.9 % (wrists 50 / 47 %).
The figures above are 40 context trees; ``CONTEXT_TREES`` says why the default has 20.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np

from training.reader import iter_frames, open_dataset

__all__ = ["CONTEXT_FOLDS", "CONTEXT_VOXELS_PER_FRAME", "CONTEXT_TREES", "fit_context", "score_context"]

#: Folds of the train motions (at most one per motion; a single motion's frames are dealt instead). Each
#: fold's forest is grown on the others' voxels: with more folds it is nearer the runtime's forest grown on
#: all of them. Measured through the pipeline (refined joints, GT /
#: predicted orientation): 2 folds val 46.5 / 53.1 mm, test 46.1 / 56.5; 5 folds val 46.3 / 48.5, test
#: 44.9 / 55.2 (the fresh clone's built-in motions: 32.4 / 47.0 against 32.2 / 47.9 mm); stored
#: descriptors, every sample: val 78.0 -> 78.3 %, test 78.0 -> 78.1 %. Training pays ~40 s per fold.
CONTEXT_FOLDS = 5
CONTEXT_VOXELS_PER_FRAME = 400
#: The context forest: the first stage's parameters with these changed. 20 trees keep both forests within
#: 20 ms a frame on one core (first stage ~13 ms, context features ~1.5 ms, these trees ~3.8 ms; 40 trees
#: ~7.5 ms). Measured through the pipeline (``hullforge evaluate``, refined joints GT / predicted, parts):
#: 40 trees val 46.4 / 51.2 mm, 76.7 %, test 46.2 / 56.8 mm, 75.2 %; 20 trees val 46.5 / 53.1 mm, 76.4 %,
#: test 46.1 / 56.2 mm, 74.9 %. On val's stored descriptors (every sample): 40 trees 78.40 %, depth 18
#: 78.27 %, depth 16 78.16 %, 30 trees of depth 18 78.14 %, 20 trees 78.06 %, with 60 features per node 78.11 %.
CONTEXT_TREES = {"n_estimators": 20, "max_features": 30}


def _group(sequence) -> str:
    return str(sequence).removesuffix("_mirror")


def _frames(ds, split: str, fcfg, workers: int):
    """Each frame of ``split`` with every sample: (sequence, first-stage input rows, points, geodesic
    features, labels). Full shape contexts are computed, not cached (a frame's are ~6 MB)."""
    plain = open_dataset(ds.root, verify="fast", sc_cache=False)
    fields = ("sequence", "shape_context", "label", "points", "voxel_features")
    for rec in iter_frames(plain, split, fields, voxel_features=fcfg, workers=workers):
        vf = rec["voxel_features"]
        X = np.hstack([rec["shape_context"].astype(np.float32), *([vf] * fcfg.repeat)])
        yield rec["sequence"], X, rec["points"].astype(np.float64), vf, rec["label"].astype(np.int64)


def fit_context(ds, clf, tr: dict, *, config=None, params: dict | None = None, seed: int = 0, workers: int = 1,
                fit_first=None, log=print, parallel=None):
    """Fit ``clf``'s context stage (``PartClassifier.fit_context``) from the train split ``tr`` (``load_split``'s
    output, with ``sequence`` and ``frame_of_sample``) and every sample of its frames. ``fit_first(X, y)``
    grows a first-stage forest as ``clf`` was grown (on a fold); ``parallel()``: the context manager the
    context forest grows in (``training.fit.parallel_context``: local or a Dask cluster). Returns clf."""
    from models.descriptors.part_context import ContextConfig, context_features
    from models.descriptors.voxel_features import feature_config_of

    cfg = config or ContextConfig()
    fcfg = feature_config_of(clf)
    if fcfg is None:
        raise ValueError("fit_context: the context stage reads the geodesic features; the forest has none")
    groups = np.array([_group(q) for q in tr["sequence"]])
    names = np.unique(groups)
    if len(names) < 2:                      # one motion: its frames are dealt instead
        groups = np.arange(len(groups)).astype(str)
        names = np.unique(groups)
    folds = min(CONTEXT_FOLDS, len(names))
    if folds < 2:
        raise ValueError(f"fit_context: the train split has {len(groups)} frame(s); the out-of-fold labels need "
                         "at least 2 (or --rf-params '{\"context\": false}')")
    order = np.random.default_rng([seed, 3]).permutation(len(names))
    fold_of = {names[i]: k % folds for k, i in enumerate(order)}
    fold_frame = np.array([fold_of[g] for g in groups])
    fold = fold_frame[tr["frame_of_sample"]]
    X, y = tr["part_inputs"], np.asarray(tr["label"]).astype(np.int64)
    firsts = []
    for k in range(folds):
        t0 = time.perf_counter()
        firsts.append(fit_first(X[fold != k], y[fold != k]))
        log(f"rf context: first-stage forest without fold {k} of {folds} ({int((fold == k).sum())} voxels left "
            f"out) in {time.perf_counter() - t0:.1f} s")
    rows, labels = [], []
    t0 = time.perf_counter()
    for n, (seq, Xf, pts, vf, lab) in enumerate(_frames(ds, "train", fcfg, workers)):
        if str(seq) != str(tr["sequence"][n]):
            raise ValueError(f"fit_context: train frame {n} is {seq!r} here and {tr['sequence'][n]!r} in the "
                             "training arrays (read in another order)")
        first = firsts[fold_frame[n]]
        F = context_features(first.predict_proba(Xf), pts, vf, cfg)
        pick = np.random.default_rng([seed, 4, n]).choice(len(F), min(CONTEXT_VOXELS_PER_FRAME, len(F)),
                                                          replace=False)
        rows.append(F[np.sort(pick)])
        labels.append(lab[np.sort(pick)])
    log(f"rf context: {len(rows)} train frames labelled out of fold in {time.perf_counter() - t0:.1f} s")
    with (parallel or contextlib.nullcontext)():
        return clf.fit_context(np.vstack(rows), np.concatenate(labels), cfg,
                               params={**CONTEXT_TREES, **(params or {})})


def score_context(ds, clf, split: str, workers: int = 1) -> dict:
    """Accuracy and per-part recall on every sample of ``split``'s frames (stored descriptors, the true yaw):
    the first stage alone and with the context stage."""
    from models.body.parts import N_PARTS, PARTS
    from models.descriptors.voxel_features import feature_config_of
    from models.estimators.predictors import frame_probabilities

    conf = {"first": np.zeros((N_PARTS, N_PARTS)), "context": np.zeros((N_PARTS, N_PARTS))}
    for _, Xf, pts, _, lab in _frames(ds, split, feature_config_of(clf), workers):
        p2, p1 = frame_probabilities(clf, Xf, pts)
        np.add.at(conf["first"], (lab, p1.argmax(axis=1)), 1)
        np.add.at(conf["context"], (lab, p2.argmax(axis=1)), 1)
    out = {}
    for k, c in conf.items():
        recall = np.diag(c) / np.maximum(c.sum(axis=1), 1)
        out[k] = {"accuracy": float(np.trace(c) / max(c.sum(), 1)), "mean_recall": float(recall.mean()),
                  "recall": {p: float(r) for p, r in zip(PARTS, recall, strict=True)}}
    return out
