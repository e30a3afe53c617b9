"""Verbs ``train``, ``evaluate`` and ``models list|pack|unpack`` for ``hullforge``; heavy imports stay inside
handlers."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from models.errors import HullforgeError

__all__ = ["register"]


def _model_list(text: str) -> tuple[str, ...]:
    from training.fit import MODEL_NAMES

    names = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in names if m not in MODEL_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"--models {text!r}: expected a comma list of {','.join(MODEL_NAMES)}")
    return names


def _json_dict(text: str) -> dict:
    try:
        d = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r} ({exc})") from None
    if not isinstance(d, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return d


#: Sizes an estimator allocates from a parameter: refused beyond these before anything is fitted (a
#: forest of 10**12 trees grew past 8 GB before failing).
_PARAM_BOUNDS = {"n_estimators": (1, 10_000), "max_depth": (1, 10_000), "max_iter": (1, 10**7),
                 "n_jobs": (-1, 1024)}


def _check_params(flag: str, params: dict | None, estimator: type, extra: tuple[str, ...] = ()) -> None:
    """A ``--*-params`` override may set only the estimator's constructor parameters (``extra``: those the
    trainer itself reads), and the sizes in ``_PARAM_BOUNDS`` within their range; else one line naming the
    flag and the key."""
    if not params:
        return
    known = set(estimator().get_params(deep=False)) | set(extra)
    for key, value in params.items():
        if key not in known:
            raise HullforgeError(f"{flag}: unknown parameter {key!r} for {estimator.__name__}; expected one of "
                                 f"{sorted(known)}")
        if key in _PARAM_BOUNDS and value is not None:
            lo, hi = _PARAM_BOUNDS[key]
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise HullforgeError(f"{flag}: {key} {value!r}, expected an integer in [{lo}, {hi}]")


def _check_dataset(flag: str, path) -> None:
    """A dataset flag that names no dataset is the user's typo: say so before any model loads."""
    p = Path(path)
    if not (p / "manifest.json").is_file() and not (p.name == "manifest.json" and p.is_file()):
        raise HullforgeError(f"{flag} {p}: no manifest.json there; expected a dataset folder (build one with "
                             "'hullforge datasets build')")


def _train(args) -> int:
    import time

    from training.fit import train
    from training.reader import open_dataset, parse_bytes
    from training.report import write_report

    if args.voxels_per_frame < 0:
        raise HullforgeError(f"--voxels-per-frame: expected a number of voxels >= 0 (0 = all that fit), found "
                             f"{args.voxels_per_frame}")
    if not 0 <= args.seed < 2**63:
        raise HullforgeError(f"--seed: expected an integer in [0, 2**63), found {args.seed}")
    if not 1 <= args.workers <= 256:
        raise HullforgeError(f"--workers: expected a number of processes in [1, 256], found {args.workers}")
    try:
        parse_bytes(args.max_memory)
    except ValueError as exc:
        raise HullforgeError(f"--max-memory: {exc}") from None
    from sklearn.ensemble import RandomForestClassifier

    from models.estimators.calibrated_svm import OneVsRestCalibratedSVM
    from models.estimators.rvm import RVR

    _check_params("--rf-params", args.rf_params, RandomForestClassifier, ("features", "voxel_features", "context"))
    _check_params("--svm-params", args.svm_params, OneVsRestCalibratedSVM, ("max_samples",))
    _check_params("--rvm-params", args.rvm_params, RVR)
    if args.backend == "dask" and not args.scheduler:
        print("hullforge train: --backend dask without --scheduler starts a local 2-worker cluster",
              file=sys.stderr)
    _check_dataset("--dataset", args.dataset)
    t0 = time.perf_counter()
    ds = open_dataset(args.dataset)
    results = train(ds, args.models, max_memory=args.max_memory, backend=args.backend, scheduler=args.scheduler,
                    artifacts=args.artifacts, voxels_per_frame=args.voxels_per_frame or None, seed=args.seed,
                    rf_params=args.rf_params, svm_params=args.svm_params, rvm_params=args.rvm_params,
                    workers=args.workers, sc_rows=not args.all_rows, overlap=not args.no_overlap, log=print)
    from training.report import report_dir as default_report_dir

    report_dir = Path(args.report) if args.report else default_report_dir(ds.name)
    md = write_report(results, report_dir)
    print(f"report: {md}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def _fmt_metrics(metrics: dict) -> str:
    try:
        return _fmt_known_metrics(metrics)
    except (AttributeError, TypeError, ValueError, KeyError):   # a card's metrics are free-form JSON
        return "?"


def _fmt_known_metrics(metrics: dict) -> str:
    t = metrics.get("test") or metrics.get("val") or {}
    split = "test" if metrics.get("test") else "val"
    if "accuracy" in t:
        return f"{split} acc {100 * t['accuracy']:.1f}%"
    if "error_deg_x" in t:
        s = f"{split} err X/Y/Z {t['error_deg_x']:.1f}/{t['error_deg_y']:.1f}/{t['error_deg_z']:.1f} deg"
        if metrics.get("n_relevance_vectors") is not None:
            s += f", {metrics['n_relevance_vectors']} RVs"
        return s
    return "-"


def _models_list(args) -> int:
    from models.store.artifacts import list_artifacts, resolve_root

    rows = list_artifacts(args.artifacts)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print(f"no artifacts under {resolve_root(args.artifacts)}")
        return 0
    table = [("name", "version", "created", "dataset", "fit s", "metrics")]
    for r in rows:
        m = r.get("metrics") or {}
        table.append((r["name"], r["version"], str(r.get("created") or "-"), str(r.get("dataset_id") or "-"),
                      str(m.get("fit_seconds", "-")), _fmt_metrics(m)))
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    for i, row in enumerate(table):
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))
    return 0


def _models_pack(args) -> int:
    from models.offline.bundle import pack

    res = pack(args.out, args.refs, args.artifacts)
    for a in res["artifacts"]:
        print(f"{a['name']}  {a['version']}")
    print(f"wrote {res['path']} ({len(res['artifacts'])} artifact versions)")
    print(f"sha256 {res['sha256']}  (check it on the other side: hullforge models unpack --sha256 ...)")
    return 0


def _models_unpack(args) -> int:
    from models.offline.bundle import unpack
    from models.store.artifacts import resolve_root

    rows = unpack(args.bundle, args.artifacts, sha256=args.sha256)
    for r in rows:
        print(f"{r['name']}  {r['version']}  {r['status']}")
    print(f"unpacked into {resolve_root(args.artifacts)}")
    return 0


def _evaluate(args) -> int:
    from models.threads import one_blas_thread

    one_blas_thread()
    import math

    from training.pose_eval import EvalOptions, evaluate

    if args.max_frames is not None and args.max_frames < 1:       # 0 or -1 used to score one frame
        raise HullforgeError(f"--max-frames: expected a number of frames >= 1, found {args.max_frames}")
    if not (math.isfinite(args.yaw_continuity) and args.yaw_continuity >= 0):
        raise HullforgeError(f"--yaw-continuity: expected a finite score per radian >= 0, found {args.yaw_continuity}")
    if not (math.isfinite(args.max_turn) and 0 <= args.max_turn <= 36000):
        raise HullforgeError(f"--max-turn: expected degrees per second in [0, 36000] (0: off), found {args.max_turn}")
    _check_dataset("--dataset", args.dataset)
    if args.calibrate_on:
        _check_dataset("--calibrate-on", args.calibrate_on)
    res = evaluate(Path(args.dataset), EvalOptions(
        parts=args.parts, orientation=args.orientation, split=args.split,
        artifacts=args.artifacts, report=Path(args.report) if args.report else None,
        calibrate_on=Path(args.calibrate_on) if args.calibrate_on else None,
        save_runtime=args.save_runtime, allow_mixed=args.allow_mixed, max_frames=args.max_frames,
        yaw_hypotheses=args.yaw_hypotheses, yaw_continuity=args.yaw_continuity,
        bvh_dir=_bvh_dir(args), max_turn_deg_s=args.max_turn, refine=False if args.no_refine else None))
    m, cal = res["models"], res["calibration"]
    print(f"models: parts {m['parts']['name']} {m['parts']['version']}, orientation {m['orientation']['name']} "
          f"{m['orientation']['version']}; calibrated on {cal['dataset_id']} train ({cal['frames']} frames)"
          + (f", saved {cal['saved']}" if cal["saved"] else ", pose_runtime not replaced"))
    for k, v in res["parts"].items():
        print(f"parts ({k}): accuracy {100 * v['accuracy']:.1f} %, mean per-part recall "
              f"{100 * v['mean_part_accuracy']:.1f} %")
    for label, a in (("", res["orientation"]["all"]),
                     (" with yaw hypotheses", (res["orientation"].get("with_yaw_hypotheses") or {}).get("all"))):
        if a:
            print(f"orientation error{label} X/Y/Z {a['error_deg_x']:.1f} / {a['error_deg_y']:.1f} / "
                  f"{a['error_deg_z']:.1f} deg")
    for r in res["rows"]:
        print(f"{r['orientation']:4s} {r['sequence']:20s} before {r['before_mm']:6.1f} mm  after "
              f"{r['after_mm']:6.1f} mm  within 0.1 m {r['pck_after']:.2f}")
    if res.get("bvh"):
        print(f"wrote {len(res['bvh']['files'])} BVH files to {res['bvh']['dir']}")
    print(f"wrote {res['report']}")
    return 0


def _bvh_dir(args):
    """``--bvh`` alone: True (``<report>/bvh``); ``--bvh DIR``: there; absent: no BVH."""
    return None if args.bvh is None else (Path(args.bvh) if args.bvh else True)


def register(subparsers) -> None:
    """Add ``train``, ``evaluate`` and ``models list|pack|unpack`` to the ``hullforge`` parser."""
    _register_train(subparsers)
    _register_evaluate(subparsers)
    _register_models(subparsers)


def _register_train(subparsers) -> None:
    t = subparsers.add_parser("train", help="fit orientation regressors and part classifiers on a dataset",
                              description="Fit on the train split, score on val and test, save versioned "
                                          "artifacts and write a Markdown report.")
    t.add_argument("--dataset", required=True, help="dataset folder (with manifest.json)")
    t.add_argument("--models", type=_model_list, default=("rf", "svm", "rvm", "linear"),
                   help="comma list of rf,svm,rvm,linear (default: all)")
    t.add_argument("--max-memory", default="4GB",
                   help="memory budget; voxels per frame are subsampled to fit (default 4GB)")
    t.add_argument("--voxels-per-frame", type=int, default=300,
                   help="cap on sampled voxels per training frame (default 300; 0 = all that fit)")
    t.add_argument("--backend", choices=("local", "dask"), default="local", help="random-forest backend")
    t.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    t.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    t.add_argument("--report", default=None, help="report folder (default reports/<dataset name>)")
    t.add_argument("--seed", type=int, default=0, help="subsampling and forest seed (default 0)")
    t.add_argument("--rf-params", type=_json_dict, default=None,
                   help='JSON overrides for the forest, e.g. \'{"n_estimators": 100}\'')
    t.add_argument("--svm-params", type=_json_dict, default=None, help="JSON parameters of the calibrated SVM")
    t.add_argument("--rvm-params", type=_json_dict, default=None, help="JSON parameters of the RVR")
    t.add_argument("--workers", type=int, default=2,
                   help="processes for shape contexts, the SVM's classes and the background RVM (default 2; "
                        "results do not depend on it)")
    t.add_argument("--all-rows", action="store_true",
                   help="compute every shape-context row, not just the kept voxels' (the old path; same values)")
    t.add_argument("--no-overlap", action="store_true", help="fit the RVM after the classifiers, not alongside")
    t.set_defaults(func=_train)


def _register_evaluate(subparsers) -> None:
    from models.pose import DEFAULT_MAX_TURN_DEG_S

    e = subparsers.add_parser("evaluate", help="score chosen models on a dataset split: parts, orientation, 3D pose",
                              description="Score a part classifier and an orientation regressor on the test (or val) "
                                          "split of any dataset: part accuracy and per-part recall, orientation "
                                          "error per sequence (Table 1 layout), 3D pose before/after the fit "
                                          "(Table 2 layout), pictures. The runtime settings are calibrated on a "
                                          "train split: the part model's own training data, or --calibrate-on.")
    e.add_argument("--dataset", required=True, help="dataset folder (with manifest.json)")
    e.add_argument("--parts", default="rf", help="rf, svm or an artifact NAME[:VERSION] (default rf = parts_rf latest)")
    e.add_argument("--orientation", default="rvm",
                   help="rvm, linear or an artifact NAME[:VERSION] (default rvm = orientation_rvm latest)")
    e.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    e.add_argument("--split", default="test", choices=("val", "test"))
    e.add_argument("--report", default=None, help="report folder (default reports/<dataset name>)")
    e.add_argument("--calibrate-on", default=None, metavar="DIR",
                   help="dataset whose train split calibrates the runtime (default: the part model's training data)")
    e.add_argument("--no-refine", action="store_true",
                   help="skip the silhouette refinement (no refined_mm rows); the saved runtime keeps refine on")
    e.add_argument("--save-runtime", action="store_true",
                   help="save the calibration as the newest pose_runtime artifact (what 'hullforge pose' uses)")
    e.add_argument("--allow-mixed", action="store_true",
                   help="combine an orientation and a part model trained on different datasets")
    e.add_argument("--max-frames", type=int, default=None, help="score only the first N frames of the split")
    e.add_argument("--yaw-hypotheses", action="store_true",
                   help="also score the predicted orientation with its yaw re-chosen among hypotheses (flip, "
                        "offsets) by part-classifier confidence (rows 'pred+yaw')")
    e.add_argument("--yaw-continuity", type=float, default=0.0,
                   help="with --yaw-hypotheses: score lost per radian of yaw jump between frames (default 0)")
    e.add_argument("--max-turn", type=float, default=DEFAULT_MAX_TURN_DEG_S, metavar="DEG_S",
                   help="rows 'pred+seq': front/back flips of the predicted yaw resolved along each sequence, "
                        f"assuming no faster turn than this (default {DEFAULT_MAX_TURN_DEG_S:g} deg/s; 0: off)")
    e.add_argument("--bvh", nargs="?", const="", default=None, metavar="DIR",
                   help="also write each sequence's estimated motion (predicted orientation) as BVH, "
                        "in DIR (default <report>/bvh)")
    e.set_defaults(func=_evaluate)


def _register_models(subparsers) -> None:
    existing = subparsers.choices.get("models")
    if existing is None:
        m = subparsers.add_parser("models", help="trained model artifacts")
        msub = m.add_subparsers(dest="models_command", required=True)
    else:  # another module registered 'models' first: add to its sub-verbs
        msub = next(a for a in existing._actions if isinstance(a, argparse._SubParsersAction))
    ml = msub.add_parser("list", help="artifacts with their metrics")
    ml.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    ml.add_argument("--json", action="store_true", help="print JSON rows instead of a table")
    ml.set_defaults(func=_models_list)

    mp = msub.add_parser("pack", help="write chosen artifact versions with their cards into one tar bundle",
                         description="Bundle artifact versions (default: the latest of every artifact) for "
                                     "another machine; prints the bundle's sha256.")
    mp.add_argument("out", help="bundle file to write, e.g. models.tar")
    mp.add_argument("refs", nargs="*", metavar="NAME[:VERSION]",
                    help="artifacts to include, e.g. parts_rf orientation_rvm:v0002 (default: latest of each)")
    mp.add_argument("--artifacts", default=None, help="artifacts root to read (default $HULLFORGE_ARTIFACTS or "
                                                      "./artifacts)")
    mp.set_defaults(func=_models_pack, intermixed="refs")

    mu = msub.add_parser("unpack", help="verify a bundle and add its artifact versions to an artifacts root",
                         description="Checks every member's sha256 against the bundle manifest and the cards, "
                                     "refuses links and paths outside the root, and moves versions in atomically.")
    mu.add_argument("bundle", help="bundle file written by 'hullforge models pack'")
    mu.add_argument("--artifacts", default=None, help="artifacts root to add to (default $HULLFORGE_ARTIFACTS or "
                                                      "./artifacts)")
    mu.add_argument("--sha256", default=None, help="expected sha256 of the bundle file (as printed by pack)")
    mu.set_defaults(func=_models_unpack)
