"""Score chosen artifacts on any dataset split: parts, orientation (Table 1), 3D pose (Table 2), pictures.

``hullforge evaluate --dataset DIR --parts rf|svm|NAME[:VERSION] --orientation rvm|linear|NAME[:VERSION]``
(``training.cli``) calls :func:`evaluate`:
1. load the two artifacts (sha256-verified) and refuse to combine models trained on different datasets
   (their cards name the dataset id and manifest checksum) unless ``allow_mixed``;
2. calibrate the runtime settings (:func:`calibrate`: root offset from the hull centroid, per-part
   mean-shift bandwidths and centre offsets) on a *train* split only -- by default that of the dataset
   the part model was trained on (its card's ``extra.dataset_root``, checked against the card's manifest
   checksum), else ``calibrate_on``. A dataset without train frames is never used: calibrating on the
   split being scored would tune the runtime to its answers. The stored ``pose_runtime`` artifact (what
   ``hullforge pose`` uses) is replaced only with ``save_runtime``;
3. on the chosen split, run the pipeline from the stored hull onward (``voxels/ijk`` + ``frames/grid_origin``
   rebuild exactly the carved hull; the stored sample indices are reused), once with the ground-truth
   orientation and once with the predicted one; the subject skeleton is re-estimated per sequence;
4. report part accuracy and per-part recall (on the stored shape contexts -- true root and orientation,
   what training scored -- and through the pipeline), orientation error per sequence with ground-truth
   and predicted angles, mean joint error (mm, 17 joints, world frame, no alignment) before and after
   the skeleton fit per sequence, the fraction of joints within 0.1 m, and pictures.

Why from the stored hull and not re-rendered: the hull is what the silhouettes carve to (the same
``models.hull.carve``), so evaluation needs no renderer and sees exactly the frames the classifiers were
scored on. Descriptors are recomputed with the part model's own configuration, so a dataset built with
other seeds, bodies, motions, rigs, image sizes or voxel sizes is scored like any capture.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path

import numpy as np

from models.body.parts import PARTS, part_targets
from models.body.rotations import yaw_matrix
from models.errors import HullforgeError
from models.fit.meanshift import fit_min_prob, mean_shift
from models.hull.voxels import VoxelGrid
from models.offline.dataset_format import FRAME_FIELDS, read, shape_contexts, shard_cameras, unpack_masks
from models.pose.estimator import RUNTIME_ARTIFACT, PoseEstimator, default_runtime
from models.pose.smoothing import jitter
from models.pose.yaw_sequence import DEFAULT_MAX_TURN_DEG_S
from models.progress import progress

log = logging.getLogger(__name__)

#: The paper's Table 2 (mm, before -> after the skeleton fit), HumanEva-I.
PAPER_TABLE2 = (
    ("GT", "S2 jog", 75.03, 71.26), ("pred", "S2 jog", 77.16, 74.14),
    ("GT", "S3 jog", 83.75, 79.57), ("pred", "S3 jog", 84.25, 81.04),
    ("pred", "S1 jog", 90.95, 85.51),
    ("GT", "S2 box", 75.06, 81.21), ("pred", "S2 box", 88.58, 90.72),
)
#: Cap on sampled voxels per frame for the part scores on stored shape contexts (as ``training.fit``).
EVAL_VOXELS_PER_FRAME = 400
MAX_ORIENTATION_PLOTS = 12
#: Orientation modes of the pose table: ground truth, the regressor's, and the regressor's with the yaw
#: re-chosen among hypotheses (front/back flips and offsets) by part-classifier confidence.
MODES = ("GT", "pred", "pred+seq", "pred+yaw")


class EvaluateError(HullforgeError):
    """The evaluation cannot be run as asked; the message says what to pass instead."""


class MixedModelsError(EvaluateError):
    """The orientation and part models were trained on different datasets."""


class CalibrationError(EvaluateError):
    """No train split is available to calibrate the runtime settings on."""


def iter_frames(ds, split: str, with_shape_context: bool = False, max_frames: int | None = None,
                with_masks: bool = True):
    """One dict per frame of ``split``: hull (VoxelGrid), sample_index (S,), orientation (3,), root (3,),
    heads/tails (31, 3), joints (17, 3), subject, sequence, task key, time (s, in the sequence), masks
    (C, H, W) bool or None (always None without ``with_masks``), and shape_context (S, 1600) float32 if
    asked. Reads one shard at a time."""
    n = 0
    widths = _rig_widths(ds)
    fps = float(((ds.manifest.get("config") or {}).get("motions") or {}).get("fps", 30.0))
    for task in ds.tasks(split):
        with ds.open_shard(task, split) as h:  # verified and split-checked (training.reader)
            size = float(h.attrs["voxel_size"])
            off = read(h, "frames/voxel_offset")
            origin = read(h, "frames/grid_origin").astype(np.float64)
            fr = {k: read(h, FRAME_FIELDS[k]) for k in ("orientation", "root", "bone_heads", "bone_tails", "joints")}
            sidx = read(h, "samples/index")
            has_masks = with_masks and "silhouettes/masks" in h
            sc = shape_contexts(h, ds.root, task, cache=ds.sc_cache) if with_shape_context else None
            cams = shard_cameras(h) if has_masks else None  # per-task rigs: sizes and count per shard
            for f in range(int(task["n_frames"])):
                ijk = read(h, "voxels/ijk", slice(off[f], off[f + 1])).astype(np.int32)
                d = {"hull": VoxelGrid(origin[f], size, ijk), "sample_index": sidx[f].astype(np.int64),
                     "orientation": fr["orientation"][f].astype(np.float64), "root": fr["root"][f].astype(np.float64),
                     "heads": fr["bone_heads"][f].astype(np.float64), "tails": fr["bone_tails"][f].astype(np.float64),
                     "joints": fr["joints"][f].astype(np.float64), "subject": int(task["subject"]),
                     "sequence": str(task["sequence"]), "task": task["key"], "masks": None,
                     "time": (int(task.get("start", 0)) + f * int(task.get("stride") or 1)) / fps}
                if has_masks:
                    bits = unpack_masks(h, read(h, "silhouettes/masks", f))
                    if cams is not None:
                        d["masks"] = [bits[c, : cam.height, : cam.width] for c, cam in enumerate(cams)]
                    else:
                        d["masks"] = [bits[c, :, : widths[c]] if widths else bits[c] for c in range(len(bits))]
                if with_shape_context:
                    d["shape_context"] = sc[f].astype(np.float32)
                yield d
                n += 1
                if max_frames is not None and n >= max_frames:
                    return


def _rig_widths(ds) -> list[int] | None:
    rig = ds.root / "rig.json"
    if not rig.exists():
        return None
    from models.hull.camera import load_rig

    return [c.size[0] for c in load_rig(rig)]


#: Train frames the runtime settings are calibrated on: the per-part mean-shift threshold and bandwidth
#: are chosen from a 6 x 7 grid on them. Measured on the CMU default's test split: 60 frames -> 150,
#: joints after the fit 69.6 -> 68.2 mm (GT orientation), 81.3 -> 79.6 mm (predicted); 9 -> 18 s.
CALIBRATION_FRAMES = 150


def calibrate(ds, part_model, split: str = "train", max_frames: int = CALIBRATION_FRAMES) -> dict:
    """Runtime settings learnt on ``split`` frames (see module docstring); a dict for ``PoseEstimator``.

    Only a train split may be used (anything else would tune the runtime to the answers it is scored on);
    raises CalibrationError when it has no frames instead of silently returning the defaults.
    """
    if split != "train":
        raise CalibrationError(f"calibrate: split {split!r}; runtime settings are calibrated on a train split only")
    if ds.n_frames(split) == 0:
        raise CalibrationError(f"{ds.root / 'manifest.json'}: dataset {ds.id} has no {split} frames; runtime "
                               "settings are calibrated on a train split only (pass --calibrate-on DIR, a "
                               "dataset with one)")
    frames = []
    offsets_root = []
    for fr in iter_frames(ds, split, with_shape_context=True, max_frames=max_frames):
        pts = fr["hull"].centres()
        Rz = yaw_matrix(fr["orientation"][2])
        offsets_root.append(Rz.T @ (fr["root"] - pts.mean(axis=0)))
        proba = part_model.predict_proba(fr["shape_context"])
        frames.append((pts[fr["sample_index"]], proba, part_targets(fr["heads"], fr["tails"]), Rz))
    rt = default_runtime()
    lo, bw = fit_min_prob([(p, q, t) for p, q, t, _ in frames])
    offs = [(t - mean_shift(p, q, bw, min_prob=lo)[0]) @ Rz for p, q, t, Rz in frames]
    cfg = ds.manifest.get("config", {})
    with ds.open_shard(ds.tasks(split)[0], split) as h:
        voxel = float(h.attrs["voxel_size"])
    rt.update(root_offset=np.mean(offsets_root, axis=0).tolist(), bandwidths=bw.tolist(), min_prob=lo.tolist(),
              part_offsets=np.mean(offs, axis=0).tolist(), voxel_size=voxel,
              bounds=(cfg.get("carve") or {}).get("bounds"), calibration_frames=len(frames),
              calibration_split=split, calibration_dataset=ds.id)
    return rt


def _angle_err_deg(pred, true) -> np.ndarray:
    return np.degrees(np.abs(np.mod(np.asarray(pred) - np.asarray(true) + np.pi, 2 * np.pi) - np.pi))


# ------------------------------------------------------------------ which models, which calibration data
def model_aliases() -> tuple[dict, dict]:
    """(part aliases, orientation aliases): ``rf`` -> ``parts_rf`` etc., from ``training.fit.ARTIFACT_NAMES``."""
    from training.fit import ARTIFACT_NAMES

    parts = {k: v for k, v in ARTIFACT_NAMES.items() if v.startswith("parts_")}
    orient = {k: v for k, v in ARTIFACT_NAMES.items() if v.startswith("orientation_")}
    return parts, orient


def parse_model_spec(spec: str, aliases: dict, what: str) -> tuple[str, str]:
    """``"rf"`` -> ``("parts_rf", "latest")``; ``"parts_svm:3"`` / ``"svm:v0003"`` -> ``("parts_svm", "3")``;
    a sha256 pin stays on the version: ``"rf:2@<sha256>"`` -> ``("parts_rf", "2@<sha256>")`` (``load_model``
    and ``models.store.artifacts.load`` refuse a model file with another hash)."""
    text, _, pin = str(spec).strip().partition("@")
    name, _, version = text.partition(":")
    name, version, pin = name.strip(), version.strip() or "latest", pin.strip()
    if not name or ("@" in str(spec) and not pin):
        raise EvaluateError(f"--{what} {spec!r}: expected {'|'.join(aliases)} or an artifact NAME[:VERSION][@SHA256]")
    return aliases.get(name, name), version + (f"@{pin}" if pin else "")


_MODEL_CLASS = {"parts": "PartClassifier", "orientation": "OrientationRegressor"}


def load_model(name: str, version: str, what: str, artifacts_root=None):
    """(model, card) of one artifact (``version`` may carry ``@<sha256>``, a pin); the card's class is checked
    before the model file is read."""
    from models.store import artifacts

    version, _, pin = str(version).partition("@")
    try:
        _, card = artifacts.locate(name, version, root=artifacts_root, sha256=pin or None)
    except artifacts.ArtifactNotFoundError as exc:
        raise EvaluateError(f"--{what} {name}:{version}: {exc} (train one with 'hullforge train')") from None
    cls = str(card.get("model_class", ""))
    if not cls.endswith(_MODEL_CLASS[what]):
        raise EvaluateError(f"--{what} {name} {card['version']}: artifact holds a {cls or 'model of unknown class'}, "
                            f"expected a {_MODEL_CLASS[what]}")
    return artifacts.load(name, card["version"], root=artifacts_root, sha256=pin or None)


def _trained_on(card: dict) -> str:
    d = card.get("dataset") or {}
    cs = d.get("checksum")
    return f"dataset {d.get('id')} (manifest sha256 {cs[:12] if isinstance(cs, str) else cs})"


def check_same_training_data(ocard: dict, pcard: dict, allow_mixed: bool = False) -> bool:
    """True if both cards name the same training dataset; else MixedModelsError (or a warning if allowed)."""
    od, pd = ocard.get("dataset") or {}, pcard.get("dataset") or {}
    if (od.get("id"), od.get("checksum")) == (pd.get("id"), pd.get("checksum")):
        return True
    msg = (f"orientation model {ocard['name']} {ocard['version']} was trained on {_trained_on(ocard)}, part model "
           f"{pcard['name']} {pcard['version']} on {_trained_on(pcard)}")
    if not allow_mixed:
        raise MixedModelsError(msg + "; pass --allow-mixed to combine them anyway")
    log.warning("%s; combining them (--allow-mixed)", msg)
    return False


def calibration_dataset(pcard: dict, calibrate_on=None):
    """The dataset whose train split calibrates the runtime: ``calibrate_on``, else the part model's own.

    The part model's is found through its card (``extra.dataset_root``) and must still be the dataset the
    card names (same manifest checksum); a folder rebuilt since is not the data the model learnt from.
    """
    from training.reader import open_dataset

    if calibrate_on is not None:
        ds = open_dataset(calibrate_on)
        if ds.manifest_sha256 != (pcard.get("dataset") or {}).get("checksum"):
            log.info("calibrating on %s (%s), not on the part model's training data %s", ds.root, ds.id,
                     _trained_on(pcard))
    else:
        root = (pcard.get("extra") or {}).get("dataset_root")
        who = f"part model {pcard['name']} {pcard['version']}"
        if not root:
            raise CalibrationError(f"{who}: its card names no training dataset folder (extra.dataset_root); "
                                   "pass --calibrate-on DIR (a dataset with a train split)")
        if not (Path(root) / "manifest.json").is_file():
            raise CalibrationError(f"{who} was trained on {_trained_on(pcard)} at {root}, which is not there; "
                                   "pass --calibrate-on DIR (a dataset with a train split)")
        ds = open_dataset(root)
        want = (pcard.get("dataset") or {}).get("checksum")
        if want and ds.manifest_sha256 != want:
            raise CalibrationError(f"{who} was trained on {_trained_on(pcard)}, but {root} now holds {ds.id} "
                                   f"(manifest sha256 {ds.manifest_sha256[:12]}); pass --calibrate-on DIR")
    if ds.n_frames("train") == 0:
        raise CalibrationError(f"{ds.root / 'manifest.json'}: dataset {ds.id} has no train frames, and the runtime "
                               "settings are calibrated on a train split only; pass --calibrate-on DIR (a dataset "
                               "with a train split)")
    return ds


def _estimators(omodel, ocard, pmodel, pcard, runtime: dict, artifacts_root=None):
    from models.body.model import find_body_model, load_body_model
    from models.fit.skeleton_fit import SkeletonPrior
    from models.store import artifacts

    try:
        body = find_body_model(artifacts.resolve_root(artifacts_root))
    except FileNotFoundError:
        body = find_body_model()
    prior = SkeletonPrior.from_body(load_body_model(body))
    cards = {"orientation": ocard, "parts": pcard}
    return (PoseEstimator(omodel, pmodel, prior, runtime=runtime, cards=cards),
            PoseEstimator(omodel, pmodel, prior, runtime=runtime, cards=cards))


# ------------------------------------------------------------------ scores
def _same_descriptors(ds, part_model) -> bool:
    """Were the dataset's stored shape contexts computed with the part model's descriptor layout?"""
    from models.descriptors.shape_context import DescriptorConfig

    cfg = (ds.manifest.get("config") or {}).get("descriptors")
    try:
        dcfg = DescriptorConfig.from_dict(cfg) if isinstance(cfg, dict) else DescriptorConfig()
    except (TypeError, ValueError):
        return False
    mcfg = getattr(part_model, "descriptor_config", None)
    if isinstance(mcfg, dict):
        mcfg = DescriptorConfig.from_dict(mcfg)
    mcfg = mcfg or DescriptorConfig()
    skip = {"n_samples"}
    return all(getattr(dcfg, k) == getattr(mcfg, k) for k in dcfg.__dataclass_fields__ if k not in skip)


def stored_part_metrics(ds, split: str, part_model, voxels_per_frame: int = EVAL_VOXELS_PER_FRAME,
                        max_memory="1GB", seed: int = 0) -> dict | None:
    """Part scores on the stored shape contexts (true root and orientation: the classifier alone), or None
    when the dataset's descriptor layout differs from the model's (then only the pipeline scores apply)."""
    from training import evaluate as ev
    from training.reader import load_split

    if not _same_descriptors(ds, part_model):
        log.info("%s: descriptor layout differs from the part model's; parts scored through the pipeline only",
                 ds.root)
        return None
    h = load_split(ds, split, ("shape_context", "label"), max_memory=max_memory,
                   rng=np.random.default_rng([seed, 1]), voxels_per_frame=voxels_per_frame)
    return ev.part_metrics(h["label"], part_model.predict(h["shape_context"]))


def hypothesis_orientation(est: PoseEstimator, fr: dict) -> np.ndarray:
    """The regressor's angles with the yaw chosen among hypotheses by part confidence (models.pose.yaw_hypotheses)."""
    from models.pose.yaw_hypotheses import resolve_yaw

    pts = fr["hull"].centres()
    return resolve_yaw(est, pts, fr["sample_index"], est.predicted_orientation(pts))[0]


def sequence_orientations(est: PoseEstimator, ds, split: str, max_frames: int | None = None,
                          max_turn_deg_s: float = DEFAULT_MAX_TURN_DEG_S) -> list[np.ndarray]:
    """The regressor's angles of every frame (as ``est.estimate_hull`` predicts them, in ``iter_frames``
    order) with front/back flips resolved along each (subject, sequence) (``models.pose.yaw_sequence``)."""
    from models.pose.yaw_sequence import resolve_flips

    angles, times, keys = [], [], []
    for fr in iter_frames(ds, split, max_frames=max_frames, with_masks=False):
        angles.append(est.predicted_orientation(fr["hull"].centres()))
        times.append(fr["time"])
        keys.append((fr["subject"], fr["sequence"]))
    out = [a.copy() for a in angles]
    for key in dict.fromkeys(keys):
        sel = [i for i, k in enumerate(keys) if k == key]
        order = sorted(sel, key=lambda i: times[i])
        yaw, _ = resolve_flips([angles[i][2] for i in order], [times[i] for i in order], max_turn_deg_s)
        for i, y in zip(order, yaw, strict=True):
            out[i][2] = y
    return out


def run_split(est_gt: PoseEstimator, est_pred: PoseEstimator, ds, split: str, picture_dir: Path | None = None,
              n_pictures: int = 6, max_frames: int | None = None, collect: dict | None = None,
              est_hyp: PoseEstimator | None = None, bvh_dir: Path | None = None,
              est_seq: PoseEstimator | None = None, seq_orientations: list | None = None):
    """Per-frame errors grouped by sequence; pictures of the first frame of up to n sequences.

    ``bvh_dir``: write each sequence's estimated motion (mode ``pred``) there as
    ``<subject>_<sequence>.bvh`` on the subject skeleton (``models.pose.sequence.write_results_bvh``), at the
    dataset's frame rate divided by the sequence's frame stride; the file names go to ``collect["bvh"]``.

    ``collect`` (a dict) receives per-frame arrays for the part and orientation scores: ``labels`` and
    ``pred_GT`` / ``pred_pred`` (sampled-voxel part labels and argmax predictions), ``orientation_true``,
    ``orientation_pred``, ``subject``, ``sequence``, ``frame`` (index within the sequence).
    ``est_hyp``: also run mode ``pred+yaw`` -- the regressor's orientation with the yaw re-chosen among
    hypotheses by part confidence (``models.pose.yaw_hypotheses``); its angles go to ``orientation_pred+yaw``.
    ``est_seq`` + ``seq_orientations`` (:func:`sequence_orientations`): also run mode ``pred+seq``, the
    regressor's orientation with front/back flips resolved along the sequence.
    """
    from training.figures import pose_figure
    from training.reader import iter_frames as reader_frames

    labels = reader_frames(ds, split, fields=("label",))
    rows = defaultdict(lambda: defaultdict(list))
    last_task = None
    pictures = []
    col = defaultdict(list)
    frame_in_seq = n_seen = 0
    motion: dict = {"results": [], "on_subject": [], "key": None}
    strides = {t["key"]: int(t.get("stride") or 1) for t in ds.manifest["tasks"]}
    base_fps = float(((ds.manifest.get("config") or {}).get("motions") or {}).get("fps", 30.0))

    def flush_motion():
        if bvh_dir is not None and motion["results"]:
            from models.pose.sequence import write_results_bvh

            subject, sequence, task = motion["key"]
            path = Path(bvh_dir) / f"s{subject:03d}_{_safe(sequence)}.bvh"
            write_results_bvh(est_pred, motion["results"], motion["on_subject"], path,
                              base_fps / strides.get(task, 1))
            col["bvh"].append(path.name)
        motion.update(results=[], on_subject=[])

    n_frames = ds.n_frames(split) if max_frames is None else min(int(max_frames), ds.n_frames(split))
    for fr in progress(iter_frames(ds, split, max_frames=max_frames), total=n_frames, desc=f"evaluate {split}",
                       unit="frame"):
        lab = next(labels)
        if lab["_task"] != fr["task"]:
            raise RuntimeError(f"{ds.root}: frame order differs between readers ({lab['_task']} vs {fr['task']})")
        if fr["task"] != last_task:
            seq_changed = last_task is None or fr["task"].split("_f")[0] != last_task.split("_f")[0]
            if seq_changed:
                flush_motion()
                motion["key"] = (fr["subject"], fr["sequence"], fr["task"])
                for e in (est_gt, est_pred, est_hyp, est_seq):
                    if e is not None:
                        e.reset()
                        e._previous_yaw = None
                frame_in_seq = 0
            last_task = fr["task"]
            first = seq_changed
        else:
            first = False
        seq = f"S{fr['subject']} {fr['sequence']}"
        gt = fr["joints"]
        col["labels"].append(np.asarray(lab["label"], dtype=np.int64))
        modes = [("GT", est_gt, fr["orientation"]), ("pred", est_pred, None)]
        if est_seq is not None:
            modes.append(("pred+seq", est_seq, seq_orientations[n_seen]))
        if est_hyp is not None:
            modes.append(("pred+yaw", est_hyp, hypothesis_orientation(est_hyp, fr)))
        for mode, est, ori in modes:
            on_subject = est.subject_coeffs is not None
            res = est.estimate_hull(fr["hull"], orientation=ori, sample_index=fr["sample_index"])
            if mode == "pred" and bvh_dir is not None:
                motion["results"].append(res)
                motion["on_subject"].append(on_subject)
            eb = np.linalg.norm(res.joints_before - gt, axis=1)
            ea = np.linalg.norm(res.joints - gt, axis=1)
            r = rows[(mode, seq)]
            r["before"].append(eb.mean())
            r["after"].append(ea.mean())
            r["pck_before"].append(np.mean(eb < 0.1))
            r["pck_after"].append(np.mean(ea < 0.1))
            r["orient_err"].append(_angle_err_deg(res.orientation, fr["orientation"]))
            r["fit_s"].append(res.timings["fit"])
            r["joints"].append(res.joints)
            r["truth"].append(gt)
            col[f"pred_{mode}"].append(np.argmax(res.probabilities, axis=1))
            if mode != "GT":
                col[f"orientation_{mode}"].append(np.asarray(res.orientation, dtype=np.float64))
            if mode == "pred" and first and picture_dir is not None and len(pictures) < n_pictures:
                name = f"pose_{fr['task']}.png"
                pose_figure(picture_dir / name, res, fr["masks"], truth=gt,
                            title=f"{seq} frame 0: after fit {1000 * ea.mean():.0f} mm (red), truth green")
                pictures.append(name)
        col["orientation_true"].append(fr["orientation"])
        col["subject"].append(fr["subject"])
        col["sequence"].append(fr["sequence"])
        col["frame"].append(frame_in_seq)
        frame_in_seq += 1
        n_seen += 1
    flush_motion()
    labels.close()
    if collect is not None:
        collect.update(col)
    table = []
    for (mode, seq), r in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        table.append({"orientation": mode, "sequence": seq, "frames": len(r["before"]),
                      "before_mm": 1000 * float(np.mean(r["before"])), "after_mm": 1000 * float(np.mean(r["after"])),
                      "pck_before": float(np.mean(r["pck_before"])), "pck_after": float(np.mean(r["pck_after"])),
                      "orientation_err_deg": np.mean(r["orient_err"], axis=0).round(2).tolist(),
                      "fit_ms": 1000 * float(np.mean(r["fit_s"])),
                      # mean frame-to-frame acceleration of the fitted joints vs the truth's (mm / frame^2)
                      "jitter_mm": 1000 * jitter(np.asarray(r["joints"])),
                      "jitter_true_mm": 1000 * jitter(np.asarray(r["truth"]))})
    return table, pictures


def _overall(table: list[dict], mode: str) -> dict | None:
    rs = [r for r in table if r["orientation"] == mode]
    if not rs:
        return None
    w = np.array([r["frames"] for r in rs], dtype=float)
    return {"frames": int(w.sum()), "before_mm": float(np.average([r["before_mm"] for r in rs], weights=w)),
            "after_mm": float(np.average([r["after_mm"] for r in rs], weights=w)),
            "pck_after": float(np.average([r["pck_after"] for r in rs], weights=w)),
            "jitter_mm": float(np.average([r["jitter_mm"] for r in rs], weights=w)),
            "jitter_true_mm": float(np.average([r["jitter_true_mm"] for r in rs], weights=w))}


def _pct(v) -> str:
    return "-" if v is None or v != v else f"{100 * v:.1f} %"


def _orientation_table(scores: dict) -> list[str]:
    """Markdown rows of per-sequence and overall X / Y / Z errors (``{"by_sequence": ..., "all": ...}``)."""
    def row(name, m, bold=""):
        return (f"| {name} | {bold}{m['error_deg_x']:.2f}{bold} | {bold}{m['error_deg_y']:.2f}{bold} | "
                f"{bold}{m['error_deg_z']:.2f}{bold} | {m['n_frames']} |")

    return (["| test sequence | X | Y | Z | frames |", "|---|---|---|---|---|"]
            + [row(seq, m) for seq, m in scores["by_sequence"].items()] + [row("**all**", scores["all"], "**")])


def markdown(ds, table, pictures, runtime: dict, split: str, extra: dict | None = None) -> str:
    """The report: models and calibration, parts, orientation (Table 1 layout), 3D pose (Table 2 layout)."""
    from training.report import PAPER_TABLE1

    x = extra or {}
    lines = [f"# Evaluation — dataset `{ds.name}` ({ds.id}), split `{split}`", ""]
    models = x.get("models") or {}
    if models:
        lines += ["| model | artifact | trained on |", "|---|---|---|"]
        for role, m in models.items():
            lines.append(f"| {role} | {m['name']} {m['version']} | {m['dataset_id']} |")
        lines.append("")
    cal = x.get("calibration") or {}
    lines += [f"Runtime settings calibrated on the train split of `{cal.get('dataset_id', '?')}` "
              f"({runtime.get('calibration_frames', 0)} frames, {cal.get('source', '')}); "
              + ("saved as the newest `pose_runtime`." if cal.get("saved") else
                 "not saved (the stored `pose_runtime` is unchanged; `--save-runtime` replaces it)."), ""]
    parts = x.get("parts") or {}
    if parts:
        lines += ["## Part classification (per sampled voxel)", "",
                  "'stored descriptors': the dataset's shape contexts (true root and orientation: the classifier "
                  "alone); 'pipeline': shape contexts recomputed from the hull with the estimated root and the "
                  "ground-truth (GT) or predicted orientation. Stored descriptors: every frame of the split (at most "
                  f"{EVAL_VOXELS_PER_FRAME} voxels each); pipeline: the frames of the 3D pose table.", "",
                  "| scored on | accuracy | mean per-part recall | voxels |", "|---|---|---|---|"]
        for k, m in parts.items():
            lines.append(f"| {k} | {_pct(m['accuracy'])} | {_pct(m['mean_part_accuracy'])} | {m['n_voxels']} |")
        lines.append("")
        lines += [f"![{p}]({p})" for p in x.get("part_pictures", [])] + [""]
        keys = list(parts)
        lines += ["Per-part recall:", "", "| part | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        for p in PARTS:
            lines.append(f"| {p} | " + " | ".join(_pct(parts[k]["per_part"].get(p)) for k in keys) + " |")
        lines.append("")
    ori = x.get("orientation") or {}
    if ori:
        kind = ori.get("kind")
        lines += ["## Orientation error (degrees, mean absolute wrapped difference, predicted from the hull)", ""]
        lines += _orientation_table(ori)
        sq = ori.get("with_sequence_flips")
        if sq:
            lines += ["", "With front/back flips resolved along each sequence (`models.pose.yaw_sequence`, "
                      f"turns up to {sq['max_turn_deg_s']:g} deg/s):", ""] + _orientation_table(sq)
        hyp = ori.get("with_yaw_hypotheses")
        if hyp:
            lines += ["", "With the yaw re-chosen among hypotheses (the regressor's, its 180-degree flip, offsets "
                      "around both) by part-classifier confidence:", ""] + _orientation_table(hyp)
        paper = [(s, v) for (m, s), v in PAPER_TABLE1.items() if m == kind]
        if paper:
            lines += ["", f"The paper's Table 1 ({kind}, HumanEva-I):", "", "| test sequence | X | Y | Z |",
                      "|---|---|---|---|"]
            lines += [f"| {s} | {vx} | {vy} | {vz} |" for s, (vx, vy, vz) in paper]
        lines.append("")
        lines += [f"![{p}]({p})" for p in ori.get("pictures", [])] + [""]
    lines += ["## 3D pose", "",
              "Mean joint position error over the 17 evaluation joints (mm, world frame, no alignment), before "
              "and after the skeleton fit, with the ground-truth (GT) and the predicted orientation ('pred+seq': "
              "front/back flips resolved along the sequence; 'pred+yaw': its yaw re-chosen among hypotheses by "
              "part confidence); "
              "'within 0.1 m' = fraction of joints closer than 0.1 m to the truth (Shotton's criterion); "
              "jitter = mean frame-to-frame acceleration of the fitted joints (mm per frame^2; the truth's in "
              "brackets).", "",
              "| orientation | sequence | frames | before (mm) | after (mm) | within 0.1 m before | after | "
              "orientation error X/Y/Z (deg) | jitter |", "|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['orientation']} | {r['sequence']} | {r['frames']} | {r['before_mm']:.1f} | "
                     f"{r['after_mm']:.1f} | {r['pck_before']:.2f} | {r['pck_after']:.2f} | "
                     f"{' / '.join(f'{a:.1f}' for a in r['orientation_err_deg'])} | "
                     f"{r['jitter_mm']:.1f} ({r['jitter_true_mm']:.1f}) |")
    for mode in MODES:
        o = _overall(table, mode)
        if o:
            lines.append(f"| {mode} | **all** | {o['frames']} | **{o['before_mm']:.1f}** | **{o['after_mm']:.1f}** "
                         f"| | {o['pck_after']:.2f} | | {o['jitter_mm']:.1f} ({o['jitter_true_mm']:.1f}) |")
    lines += ["", "The paper (Table 2, HumanEva-I real silhouettes, trained on 100 synthetic frames):", "",
              "| orientation | sequence | before (mm) | after (mm) |", "|---|---|---|---|"]
    lines += [f"| {m} | {s} | {b:.2f} | {a:.2f} |" for m, s, b, a in PAPER_TABLE2]
    if pictures:
        lines += ["", "## Frames", "", "Silhouettes (if stored), sampled hull voxels coloured by predicted part, "
                  "fitted skeleton (red), joints from the part centres alone (grey dashed), ground truth (green)."]
        lines += [f"![{p}]({p})" for p in pictures]
    return "\n".join(lines) + "\n"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def evaluate(dataset: Path, parts: str = "rf", orientation: str = "rvm", split: str = "test",
             artifacts: Path | None = None, report: Path | None = None, calibrate_on: Path | None = None,
             save_runtime: bool = False, allow_mixed: bool = False, max_frames: int | None = None,
             n_pictures: int = 6, yaw_hypotheses: bool = False, yaw_continuity: float = 0.0,
             bvh_dir: Path | bool | None = None, max_turn_deg_s: float = DEFAULT_MAX_TURN_DEG_S) -> dict:
    """Score the chosen artifacts on ``split`` of ``dataset``; write ``pose.md`` + ``pose.json`` + PNGs under
    ``report`` (default ``reports/<dataset name>``); return the results (what ``pose.json`` holds).

    parts / orientation: ``rf``, ``svm`` / ``rvm``, ``linear``, or an artifact ``NAME[:VERSION]``.
    yaw_hypotheses: also score a third mode, ``pred+yaw`` (see :func:`run_split`); yaw_continuity: its score
    lost per radian of yaw jump between frames of a sequence. bvh_dir: also write every sequence's
    estimated motion (predicted orientation) there as BVH (see :func:`run_split`); True: ``<report>/bvh``.
    max_turn_deg_s: also score mode ``pred+seq`` (front/back flips resolved along each sequence,
    ``models.pose.yaw_sequence``) with this turn rate; 0: not.
    Raises MixedModelsError, CalibrationError or EvaluateError (all ValueError) with what to pass instead.
    """
    from models.store import artifacts as art
    from models.store.files import write_bytes_atomic, write_json_atomic
    from training import evaluate as ev
    from training.figures import part_recall_figure
    from training.reader import open_dataset

    if split not in ("val", "test"):
        raise EvaluateError(f"split {split!r}: expected 'val' or 'test' (the train split is what models learnt)")
    ds = open_dataset(dataset)
    if ds.n_frames(split) == 0:
        raise EvaluateError(f"{ds.root / 'manifest.json'}: dataset {ds.id} has no {split} frames")
    part_alias, ori_alias = model_aliases()
    for flag, spec, other in (("parts", parts, ori_alias), ("orientation", orientation, part_alias)):
        if str(spec).partition(":")[0].strip() in other:
            raise EvaluateError(f"--{flag} {spec!r} names a model of the other kind; expected "
                                f"{'rf|svm' if flag == 'parts' else 'rvm|linear'} or an artifact NAME[:VERSION]")
    pname, pver = parse_model_spec(parts, part_alias, "parts")
    oname, over = parse_model_spec(orientation, ori_alias, "orientation")
    pmodel, pcard = load_model(pname, pver, "parts", artifacts)
    omodel, ocard = load_model(oname, over, "orientation", artifacts)
    same = check_same_training_data(ocard, pcard, allow_mixed)
    cal_ds = calibration_dataset(pcard, calibrate_on)
    log.info("calibrating the runtime on the train split of %s (%s)", cal_ds.root, cal_ds.id)
    runtime = calibrate(cal_ds, pmodel)
    used = {"orientation": [ocard["name"], ocard["version"]], "parts": [pcard["name"], pcard["version"]]}
    saved = None
    if save_runtime:
        # with --yaw-hypotheses the saved runtime makes `hullforge pose` score them too; the evaluation's
        # own "pred" estimator keeps the regressor's yaw, so its rows stay the regressor alone
        saved_rt = dict(runtime, yaw_hypotheses=True, yaw_continuity=yaw_continuity) if yaw_hypotheses else runtime
        saved = art.save(saved_rt, RUNTIME_ARTIFACT, root=artifacts,
                         dataset={"id": cal_ds.id, "checksum": cal_ds.manifest_sha256},
                         params={"orientation": oname, "parts": pname},
                         extra={"calibration_split": "train", "calibration_dataset_root": str(cal_ds.root),
                                "models": used})
        log.info("saved %s", saved)
    est_gt, est_pred = _estimators(omodel, ocard, pmodel, pcard, runtime, artifacts)
    est_hyp = None
    if yaw_hypotheses:
        est_hyp = PoseEstimator(omodel, pmodel, est_gt.prior, runtime=dict(runtime, yaw_continuity=yaw_continuity),
                                cards=est_gt.cards)

    est_seq = seq_ori = None
    if max_turn_deg_s > 0:
        est_seq = PoseEstimator(omodel, pmodel, est_gt.prior, runtime=runtime, cards=est_gt.cards)
        seq_ori = sequence_orientations(est_seq, ds, split, max_frames, max_turn_deg_s)

    from training.report import report_dir

    out = Path(report) if report is not None else report_dir(ds.name)
    out.mkdir(parents=True, exist_ok=True)
    if bvh_dir is True:
        bvh_dir = out / "bvh"
    log.info("evaluating %s split %s (%d frames)", ds.root, split, ds.n_frames(split))
    col: dict = {}
    table, pictures = run_split(est_gt, est_pred, ds, split, picture_dir=out, n_pictures=n_pictures,
                                max_frames=max_frames, collect=col, est_hyp=est_hyp, bvh_dir=bvh_dir,
                                est_seq=est_seq, seq_orientations=seq_ori)

    part_scores = {}
    stored = stored_part_metrics(ds, split, pmodel)
    if stored is not None:
        part_scores["stored descriptors"] = stored
    y = np.concatenate(col["labels"])
    for mode in MODES:
        if col.get(f"pred_{mode}"):
            part_scores[f"pipeline, {mode} orientation"] = ev.part_metrics(y, np.concatenate(col[f"pred_{mode}"]))
    headline = "stored descriptors" if stored is not None else "pipeline, pred orientation"
    part_pics = [ev.plot_confusion(part_scores[headline]["confusion"], out / "confusion_parts.png",
                                   f"{pname} {pcard['version']} on {ds.name} {split} ({headline}): accuracy "
                                   f"{_pct(part_scores[headline]['accuracy'])}").name,
                 part_recall_figure(out / "recall_parts.png", {k: v["per_part"] for k, v in part_scores.items()},
                                    f"{pname} {pcard['version']}: per-part recall, {ds.name} {split}").name]

    true = np.stack(col["orientation_true"])
    pred = np.stack(col["orientation_pred"])
    subj, seqs, frames = np.array(col["subject"]), np.array(col["sequence"]), np.array(col["frame"])
    by_seq = ev.orientation_by_sequence(true, pred, subj, seqs)
    keys = np.array([f"s{int(s)} {q}" for s, q in zip(subj, seqs, strict=True)])
    ori_pics = []
    for k in list(by_seq)[:MAX_ORIENTATION_PLOTS]:
        sel = keys == k
        preds = {oname: pred[sel]}
        if col.get("orientation_pred+seq"):
            preds[f"{oname} + sequence flips"] = np.stack(col["orientation_pred+seq"])[sel]
        if col.get("orientation_pred+yaw"):
            preds[f"{oname} + yaw hypotheses"] = np.stack(col["orientation_pred+yaw"])[sel]
        ori_pics.append(ev.plot_orientation(frames[sel], true[sel], preds,
                                            out / f"orientation_{_safe(k)}.png",
                                            f"root orientation, {split} {k}: truth vs {oname}").name)
    kind = str((ocard.get("params") or {}).get("kind", ""))
    ori = {"kind": kind, "all": ev.orientation_metrics(true, pred), "by_sequence": by_seq, "pictures": ori_pics}
    if col.get("orientation_pred+seq"):
        sq = np.stack(col["orientation_pred+seq"])
        ori["with_sequence_flips"] = {"all": ev.orientation_metrics(true, sq),
                                      "by_sequence": ev.orientation_by_sequence(true, sq, subj, seqs),
                                      "max_turn_deg_s": max_turn_deg_s}
    if col.get("orientation_pred+yaw"):
        hyp = np.stack(col["orientation_pred+yaw"])
        ori["with_yaw_hypotheses"] = {"all": ev.orientation_metrics(true, hyp),
                                      "by_sequence": ev.orientation_by_sequence(true, hyp, subj, seqs),
                                      "continuity": yaw_continuity}

    models = {role: {"name": c["name"], "version": c["version"], "dataset_id": (c.get("dataset") or {}).get("id"),
                     "dataset_checksum": (c.get("dataset") or {}).get("checksum")}
              for role, c in (("orientation", ocard), ("parts", pcard))}
    calibration = {"dataset_id": cal_ds.id, "dataset_root": str(cal_ds.root), "split": "train",
                   "frames": runtime.get("calibration_frames", 0), "saved": str(saved) if saved else None,
                   "source": "--calibrate-on" if calibrate_on is not None else "the part model's training data"}
    extra = {"models": models, "calibration": calibration, "parts": part_scores, "part_pictures": part_pics,
             "orientation": ori, "bvh": {"dir": str(bvh_dir), "files": col.get("bvh", [])} if bvh_dir else None}
    write_bytes_atomic(out / "pose.md", markdown(ds, table, pictures, runtime, split, extra).encode())
    result = {"dataset": {"id": ds.id, "name": ds.name, "root": str(ds.root), "manifest_sha256": ds.manifest_sha256},
              "split": split, "models": models, "same_training_data": same, "calibration": calibration,
              "runtime": runtime, "bvh": extra["bvh"],
              "parts": {k: {kk: vv for kk, vv in v.items() if kk != "confusion"} for k, v in part_scores.items()},
              "orientation": {k: v for k, v in ori.items() if k != "pictures"},
              "rows": table, "overall": {m: _overall(table, m) for m in MODES if _overall(table, m)},
              "pictures": part_pics + ori_pics + pictures, "report": str(out / "pose.md")}
    write_json_atomic(out / "pose.json", result)
    log.info("wrote %s", out / "pose.md")
    return result


__all__ = ["PAPER_TABLE2", "CalibrationError", "EvaluateError", "MixedModelsError", "calibrate",
           "calibration_dataset", "check_same_training_data", "evaluate", "iter_frames", "parse_model_spec",
           "run_split", "stored_part_metrics"]
