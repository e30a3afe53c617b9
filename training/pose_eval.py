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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from models.body.parts import part_targets
from models.body.rotations import yaw_matrix
from models.descriptors.voxel_features import feature_config_of, part_inputs_for
from models.errors import HullforgeError
from models.estimators.predictors import frame_probabilities
from models.fit.meanshift import fit_min_prob, mean_shift
from models.hull.voxels import VoxelGrid
from models.offline.dataset_format import FRAME_FIELDS, read, shard_cameras, unpack_masks
from models.offline.shape_context_cache import shape_contexts
from models.pose.estimator import RUNTIME_ARTIFACT, PoseEstimator, PoseSettings
from models.pose.smoothing import jitter
from models.pose.yaw_sequence import DEFAULT_MAX_TURN_DEG_S
from models.progress import progress
from training.pose_report import EVAL_VOXELS_PER_FRAME, MODES, markdown, overall, pct

log = logging.getLogger(__name__)

MAX_ORIENTATION_PLOTS = 12


class EvaluateError(HullforgeError):
    """The evaluation cannot be run as asked; the message says what to pass instead."""


class MixedModelsError(EvaluateError):
    """The orientation and part models were trained on different datasets."""


class CalibrationError(EvaluateError):
    """No train split is available to calibrate the runtime settings on."""


def iter_frames(ds, split: str, with_shape_context: bool = False, max_frames: int | None = None,
                with_masks: bool = True):
    """One dict per frame of ``split``: hull (VoxelGrid), sample_index (S,), orientation (3,), root (3,),
    heads/tails (31, 3), joints (17, 3), shape (K,) the body's PCA coefficients, subject, sequence, task
    key, time (s, in the sequence), masks (C, H, W) bool or None (always None without ``with_masks``),
    with masks their cameras (None in a shard without its own rig), and shape_context (S, 1600) float32
    if asked. Reads one shard at a time."""
    n = 0
    widths = _rig_widths(ds)
    fps = float(((ds.manifest.get("config") or {}).get("motions") or {}).get("fps", 30.0))
    for task in ds.tasks(split):
        with ds.open_shard(task, split) as h:  # verified and split-checked (training.reader)
            size = float(h.attrs["voxel_size"])
            off = read(h, "frames/voxel_offset")
            origin = read(h, "frames/grid_origin").astype(np.float64)
            fr = {k: read(h, FRAME_FIELDS[k]) for k in ("orientation", "root", "bone_heads", "bone_tails", "joints",
                                                        "shape")}
            sidx = read(h, "samples/index")
            has_masks = with_masks and "silhouettes/masks" in h
            sc = shape_contexts(h, ds.root, task, cache=ds.sc_cache) if with_shape_context else None
            cams = shard_cameras(h) if has_masks else None  # per-task rigs: sizes and count per shard
            for f in range(int(task["n_frames"])):
                ijk = read(h, "voxels/ijk", slice(off[f], off[f + 1])).astype(np.int32)
                d = {"hull": VoxelGrid(origin[f], size, ijk), "sample_index": sidx[f].astype(np.int64),
                     "orientation": fr["orientation"][f].astype(np.float64), "root": fr["root"][f].astype(np.float64),
                     "heads": fr["bone_heads"][f].astype(np.float64), "tails": fr["bone_tails"][f].astype(np.float64),
                     "joints": fr["joints"][f].astype(np.float64), "shape": fr["shape"][f].astype(np.float64),
                     "subject": int(task["subject"]),
                     "sequence": str(task["sequence"]), "task": task["key"], "masks": None,
                     "time": (int(task.get("start", 0)) + f * int(task.get("stride") or 1)) / fps}
                if has_masks:
                    bits = unpack_masks(h, read(h, "silhouettes/masks", f))
                    d["cameras"] = cams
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


def calibrate(ds, part_model, split: str = "train", max_frames: int = CALIBRATION_FRAMES) -> PoseSettings:
    """Runtime settings learnt on ``split`` frames (see module docstring), for ``PoseEstimator``.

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
        proba = frame_probabilities(part_model, part_inputs_for(part_model, fr["shape_context"], fr["hull"],
                                                                fr["sample_index"]), pts[fr["sample_index"]])[0]
        frames.append((pts[fr["sample_index"]], proba, part_targets(fr["heads"], fr["tails"]), Rz))
    lo, bw = fit_min_prob([(p, q, t) for p, q, t, _ in frames])
    offs = [(t - mean_shift(p, q, bw, min_prob=lo)[0]) @ Rz for p, q, t, Rz in frames]
    cfg = ds.manifest.get("config", {})
    with ds.open_shard(ds.tasks(split)[0], split) as h:
        voxel = float(h.attrs["voxel_size"])
    rt = {"root_offset": np.mean(offsets_root, axis=0), "bandwidths": bw, "part_offsets": np.mean(offs, axis=0),
          "voxel_size": voxel, "bounds": (cfg.get("carve") or {}).get("bounds"), "min_prob": lo,
          "calibration_frames": len(frames), "calibration_split": split, "calibration_dataset": ds.id}
    return PoseSettings.from_dict(rt, f"runtime settings calibrated on {ds.root}")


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


@dataclass(frozen=True)
class ModeEstimators:
    """One PoseEstimator per mode of the pose table (``MODES``; None: not scored): gt, pred, hyp
    (``pred+yaw``: the yaw re-chosen among hypotheses by part confidence), seq (``pred+seq``: front/back flips
    resolved along the sequence, ``seq_orientations`` from :func:`sequence_orientations`)."""

    gt: PoseEstimator
    pred: PoseEstimator
    hyp: PoseEstimator | None = None
    seq: PoseEstimator | None = None
    seq_orientations: list[np.ndarray | None] | None = None

    def reset(self) -> None:
        """A new sequence: every estimator forgets its subject skeleton and previous frame."""
        for e in filter(None, (self.gt, self.pred, self.hyp, self.seq)):
            e.reset()

    def modes(self, fr: dict, n_seen: int) -> list[tuple[str, PoseEstimator, np.ndarray | None]]:
        """(mode, estimator, orientation to give it) for frame ``fr``, the ``n_seen``-th of the split."""
        out: list[tuple[str, PoseEstimator, np.ndarray | None]] = [("GT", self.gt, fr["orientation"]),
                                                                    ("pred", self.pred, None)]
        if self.seq is not None and self.seq_orientations is not None:
            out.append(("pred+seq", self.seq, self.seq_orientations[n_seen]))
        if self.hyp is not None:
            out.append(("pred+yaw", self.hyp, hypothesis_orientation(self.hyp, fr)))
        return out


def _prior(artifacts_root=None):
    from models.body.model import find_body_model, load_body_model
    from models.fit.skeleton_fit import SkeletonPrior
    from models.store import artifacts

    try:
        body = find_body_model(artifacts.resolve_root(artifacts_root))
    except FileNotFoundError:
        body = find_body_model()
    return SkeletonPrior.from_body(load_body_model(body))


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
                   part_features=feature_config_of(part_model),
                   rng=np.random.default_rng([seed, 1]), voxels_per_frame=voxels_per_frame)
    return ev.part_metrics(h["label"], part_model.predict(h.get("part_inputs", h.get("shape_context"))))


def hypothesis_orientation(est: PoseEstimator, fr: dict) -> np.ndarray:
    """The regressor's angles with the yaw chosen among hypotheses by part confidence (models.pose.yaw_hypotheses)."""
    pts = fr["hull"].centres()
    return est.hypothesis_yaw(pts, fr["sample_index"], est.predicted_orientation(pts), fr["hull"])[0]


def sequence_orientations(est: PoseEstimator, ds, split: str, max_frames: int | None = None,
                          max_turn_deg_s: float = DEFAULT_MAX_TURN_DEG_S) -> list[np.ndarray | None]:
    """Per frame (``iter_frames`` order), the regressor's angles (as ``est.estimate_hull`` predicts them)
    with the yaw turned round where the front/back resolution along each (subject, sequence) turns it
    (``models.pose.yaw_sequence``), None where it does not (the estimator regresses them itself, so those
    frames are estimated exactly like mode ``pred``'s, the upside-down hypothesis included, as
    ``hullforge pose`` does)."""
    from models.pose.yaw_sequence import resolve_flips

    angles, times, keys = [], [], []
    for fr in iter_frames(ds, split, max_frames=max_frames, with_masks=False):
        angles.append(est.predicted_orientation(fr["hull"].centres()))
        times.append(fr["time"])
        keys.append((fr["subject"], fr["sequence"]))
    out: list[np.ndarray | None] = [None] * len(angles)
    for key in dict.fromkeys(keys):
        sel = [i for i, k in enumerate(keys) if k == key]
        order = sorted(sel, key=lambda i: times[i])
        yaw, flipped = resolve_flips([angles[i][2] for i in order], [times[i] for i in order], max_turn_deg_s)
        for i, y, f in zip(order, yaw, flipped, strict=True):
            if f:
                out[i] = np.r_[angles[i][:2], y]
    return out


class _SequenceMotion:
    """With a ``bvh_dir``: each sequence's mode-``pred`` results, written as one BVH on the subject skeleton
    (at the dataset's frame rate over the task's stride) when the sequence ends; the names go to ``col``."""

    def __init__(self, ds, est: PoseEstimator, bvh_dir: Path | None, col: dict):
        self.ds, self.est, self.bvh_dir, self.col = ds, est, bvh_dir, col
        self.results: list[tuple] = []          # (PoseResult, fitted on the subject skeleton)
        self.key: tuple | None = None

    def flush(self) -> None:
        if self.bvh_dir is not None and self.results:
            from models.pose.sequence import write_results_bvh

            subject, sequence, task = self.key
            stride = {t["key"]: int(t.get("stride") or 1) for t in self.ds.manifest["tasks"]}.get(task, 1)
            fps = float(((self.ds.manifest.get("config") or {}).get("motions") or {}).get("fps", 30.0))
            path = Path(self.bvh_dir) / f"s{subject:03d}_{_safe(sequence)}.bvh"
            write_results_bvh(self.est, [r for r, _ in self.results], [ok for _, ok in self.results], path,
                              fps / stride)
            self.col["bvh"].append(path.name)
        self.results = []


def _score_frame(rows: dict, col: dict, mode: str, seq: str, res, fr: dict, prior=None) -> np.ndarray:
    """Append one mode's errors on frame ``fr`` to its (mode, sequence) row; (17,) joint errors after the fit
    (the skeleton fit's; ``refined`` is the final estimate's, the same where the refinement did not run)."""
    gt = fr["joints"]
    eb = np.linalg.norm(res.joints_before - gt, axis=1)
    ea = np.linalg.norm((res.joints if res.joints_fit is None else res.joints_fit) - gt, axis=1)
    er = np.linalg.norm(res.joints - gt, axis=1)
    r = rows[(mode, seq)]
    for key, value in (("before", eb.mean()), ("after", ea.mean()), ("pck_before", np.mean(eb < 0.1)),
                       ("pck_after", np.mean(ea < 0.1)), ("refined", er.mean()), ("pck_refined", np.mean(er < 0.1)),
                       ("was_refined", bool(res.refined)), ("refine_s", res.timings.get("refine", 0.0)),
                       ("fit_s", res.timings["fit"]), ("joints", res.joints),
                       ("stature_err", _stature_error(res, fr, prior)),
                       ("orient_err", _angle_err_deg(res.orientation, fr["orientation"])), ("truth", gt)):
        r[key].append(value)
    col[f"pred_{mode}"].append(np.argmax(res.probabilities, axis=1))
    if mode != "GT":
        col[f"orientation_{mode}"].append(np.asarray(res.orientation, dtype=np.float64))
    return ea


def _stature_error(res, fr: dict, prior) -> float:
    """|stature of the body the frame's joints were estimated on - the true body's| metres (NaN: unknown)."""
    est = (res.body or {}).get("stature_m")
    true = prior.stature(fr["shape"]) if prior is not None and fr.get("shape") is not None else None
    return float("nan") if est is None or true is None else abs(float(est) - true)


def _table(rows: dict) -> list[dict]:
    """The pose table: one row per (mode, sequence), sorted by sequence then mode."""
    table = []
    for (mode, seq), r in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        table.append({"orientation": mode, "sequence": seq, "frames": len(r["before"]),
                      "before_mm": 1000 * float(np.mean(r["before"])), "after_mm": 1000 * float(np.mean(r["after"])),
                      "pck_before": float(np.mean(r["pck_before"])), "pck_after": float(np.mean(r["pck_after"])),
                      "orientation_err_deg": np.mean(r["orient_err"], axis=0).round(2).tolist(),
                      "fit_ms": 1000 * float(np.mean(r["fit_s"])),
                      # the refinement (PoseSettings.refine; equal to after where it did not run)
                      "refined_mm": 1000 * float(np.mean(r["refined"])),
                      "pck_refined": float(np.mean(r["pck_refined"])), "refined_frames": int(np.sum(r["was_refined"])),
                      "refine_ms": 1000 * float(np.mean(r["refine_s"])),
                      "stature_err_mm": (1000 * float(np.nanmean(r["stature_err"]))
                                         if np.isfinite(r["stature_err"]).any() else None),
                      # mean frame-to-frame acceleration of the fitted joints vs the truth's (mm / frame^2)
                      "jitter_mm": 1000 * jitter(np.asarray(r["joints"])),
                      "jitter_true_mm": 1000 * jitter(np.asarray(r["truth"]))})
    return table


def _starts_sequence(task: str, last_task: str | None) -> bool:
    """Does ``task`` begin another (subject, sequence) than ``last_task`` (tasks ``<sequence>_f<start>``)?"""
    return last_task is None or task.split("_f")[0] != last_task.split("_f")[0]


def run_split(ests: ModeEstimators, ds, split: str, picture_dir: Path | None = None, n_pictures: int = 6,
              max_frames: int | None = None, collect: dict | None = None, bvh_dir: Path | None = None):
    """(pose table, picture names): per-frame errors grouped by sequence for every mode of ``ests``;
    pictures of the first frame of up to ``n_pictures`` sequences (mode ``pred``). Every estimator is
    reset at the start of each sequence, so the subject skeleton is re-estimated per sequence.

    ``bvh_dir``: write each sequence's estimated motion (mode ``pred``) there as
    ``<subject>_<sequence>.bvh`` on the subject skeleton (``models.pose.sequence.write_results_bvh``), at the
    dataset's frame rate divided by the sequence's frame stride; the file names go to ``collect["bvh"]``.

    ``collect`` (a dict) receives per-frame arrays for the part and orientation scores: ``labels`` and
    ``pred_<mode>`` (sampled-voxel part labels and argmax predictions), ``orientation_true``,
    ``orientation_<mode>`` (modes other than GT), ``subject``, ``sequence``, ``frame`` (index within the
    sequence).
    """
    from training.figures import pose_figure
    from training.reader import iter_frames as reader_frames

    labels = reader_frames(ds, split, fields=("label",))
    rig = None       # the dataset's rig, for shards without their own cameras (the refinement needs them)
    rows: dict = defaultdict(lambda: defaultdict(list))
    col: dict = defaultdict(list)
    pictures: list[str] = []
    motion = _SequenceMotion(ds, ests.pred, bvh_dir, col)
    last_task = None
    frame_in_seq = 0
    n_frames = ds.n_frames(split) if max_frames is None else min(int(max_frames), ds.n_frames(split))
    frames = progress(iter_frames(ds, split, max_frames=max_frames), total=n_frames, desc=f"evaluate {split}",
                      unit="frame")
    for n_seen, fr in enumerate(frames):
        lab = next(labels)
        if lab["_task"] != fr["task"]:
            raise RuntimeError(f"{ds.root}: frame order differs between readers ({lab['_task']} vs {fr['task']})")
        first = _starts_sequence(fr["task"], last_task)
        if first:
            motion.flush()
            motion.key = (fr["subject"], fr["sequence"], fr["task"])
            ests.reset()
            frame_in_seq = 0
        last_task = fr["task"]
        seq = f"S{fr['subject']} {fr['sequence']}"
        col["labels"].append(np.asarray(lab["label"], dtype=np.int64))
        for mode, est, ori in ests.modes(fr, n_seen):
            on_subject = est.subject_coeffs is not None
            cams = fr.get("cameras")
            if fr["masks"] is not None and cams is None and est.settings.refine:
                from models.hull.camera import load_rig

                rig = load_rig(ds.root / "rig.json") if rig is None and (ds.root / "rig.json").exists() else rig
                cams = rig
            views = {"silhouettes": fr["masks"], "cameras": cams} if fr["masks"] is not None and cams else {}
            res = est.estimate_hull(fr["hull"], orientation=ori, sample_index=fr["sample_index"], **views)
            ea = _score_frame(rows, col, mode, seq, res, fr, est.prior)
            if mode != "pred":
                continue
            if bvh_dir is not None:
                motion.results.append((res, on_subject))
            if first and picture_dir is not None and len(pictures) < n_pictures:
                name = f"pose_{fr['task']}.png"
                pose_figure(picture_dir / name, res, fr["masks"], truth=fr["joints"], cameras=fr.get("cameras"),
                            title=f"{seq} frame 0: after fit {1000 * ea.mean():.0f} mm, truth green")
                pictures.append(name)
        col["orientation_true"].append(fr["orientation"])
        col["subject"].append(fr["subject"])
        col["sequence"].append(fr["sequence"])
        col["frame"].append(frame_in_seq)
        frame_in_seq += 1
    motion.flush()
    labels.close()
    if collect is not None:
        collect.update(col)
    return _table(rows), pictures


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


@dataclass(frozen=True)
class EvalOptions:
    """What :func:`evaluate` scores and writes: the ``hullforge evaluate`` flags (its --help says more).

    parts / orientation: ``rf``, ``svm`` / ``rvm``, ``linear``, or an artifact ``NAME[:VERSION][@SHA256]``.
    report None: ``reports/<dataset name>``; calibrate_on None: the part model's own training data.
    yaw_hypotheses / max_turn_deg_s > 0: also score modes ``pred+yaw`` / ``pred+seq`` (:class:`ModeEstimators`),
    yaw_continuity being the former's score lost per radian of yaw jump. bvh_dir True: ``<report>/bvh``.
    refine: run the silhouette refinement (rows ``refined_mm``; frames need stored masks), None: the
    ``PoseSettings`` default.
    """

    parts: str = "rf"
    orientation: str = "rvm"
    split: str = "test"
    artifacts: Path | None = None
    report: Path | None = None
    calibrate_on: Path | None = None
    save_runtime: bool = False
    allow_mixed: bool = False
    max_frames: int | None = None
    n_pictures: int = 6
    yaw_hypotheses: bool = False
    yaw_continuity: float = 0.0
    bvh_dir: Path | bool | None = None
    max_turn_deg_s: float = DEFAULT_MAX_TURN_DEG_S
    refine: bool | None = None


@dataclass(frozen=True)
class _Models:
    """The two loaded artifacts: (resolved artifact name, model, card) of each."""

    pname: str
    pmodel: Any
    pcard: dict
    oname: str
    omodel: Any
    ocard: dict


def _load_models(opts: EvalOptions) -> _Models:
    from models.estimators.compat import check_pose_models

    part_alias, ori_alias = model_aliases()
    for flag, spec, other in (("parts", opts.parts, ori_alias), ("orientation", opts.orientation, part_alias)):
        if str(spec).partition(":")[0].strip() in other:
            raise EvaluateError(f"--{flag} {spec!r} names a model of the other kind; expected "
                                f"{'rf|svm' if flag == 'parts' else 'rvm|linear'} or an artifact NAME[:VERSION]")
    pname, pver = parse_model_spec(opts.parts, part_alias, "parts")
    oname, over = parse_model_spec(opts.orientation, ori_alias, "orientation")
    pmodel, pcard = load_model(pname, pver, "parts", opts.artifacts)
    omodel, ocard = load_model(oname, over, "orientation", opts.artifacts)
    check_pose_models(omodel, ocard, pmodel, pcard, root=opts.artifacts)
    return _Models(pname, pmodel, pcard, oname, omodel, ocard)


def _calibrate(opts: EvalOptions, m: _Models):
    """(calibration dataset, settings, saved artifact path or None): see the module docstring, step 2."""
    from models.store import artifacts as art

    cal_ds = calibration_dataset(m.pcard, opts.calibrate_on)
    log.info("calibrating the runtime on the train split of %s (%s)", cal_ds.root, cal_ds.id)
    runtime = calibrate(cal_ds, m.pmodel)
    saved = None
    if opts.save_runtime:
        # with --yaw-hypotheses the saved runtime makes `hullforge pose` score them too; the evaluation's
        # own "pred" estimator keeps the regressor's yaw, so its rows stay the regressor alone
        saved_rt = (replace(runtime, yaw_hypotheses=True, yaw_continuity=opts.yaw_continuity)
                    if opts.yaw_hypotheses else runtime)
        saved = art.save(saved_rt.to_dict(), RUNTIME_ARTIFACT, root=opts.artifacts,
                         dataset={"id": cal_ds.id, "checksum": cal_ds.manifest_sha256},
                         params={"orientation": m.oname, "parts": m.pname},
                         extra={"calibration_split": "train", "calibration_dataset_root": str(cal_ds.root),
                                "models": {"orientation": [m.ocard["name"], m.ocard["version"]],
                                           "parts": [m.pcard["name"], m.pcard["version"]]}})
        log.info("saved %s", saved)
    return cal_ds, runtime, saved


def _mode_estimators(m: _Models, runtime: PoseSettings, ds, opts: EvalOptions) -> ModeEstimators:
    prior = _prior(opts.artifacts)
    cards = {"orientation": m.ocard, "parts": m.pcard}

    def make(settings: PoseSettings = runtime) -> PoseEstimator:
        return PoseEstimator(m.omodel, m.pmodel, prior, runtime=settings, cards=cards)

    hyp = make(replace(runtime, yaw_continuity=opts.yaw_continuity)) if opts.yaw_hypotheses else None
    seq = seq_ori = None
    if opts.max_turn_deg_s > 0:
        seq = make()
        seq_ori = sequence_orientations(seq, ds, opts.split, opts.max_frames, opts.max_turn_deg_s)
    return ModeEstimators(make(), make(), hyp, seq, seq_ori)


def _part_scores(ds, split: str, m: _Models, col: dict, out: Path) -> tuple[dict, list[str]]:
    """Part scores (stored descriptors, when their layout is the model's, and each mode's pipeline) and
    their pictures (confusion matrix of the headline scores, per-part recall)."""
    from training import evaluate as ev
    from training.figures import part_recall_figure

    part_scores = {}
    stored = stored_part_metrics(ds, split, m.pmodel)
    if stored is not None:
        part_scores["stored descriptors"] = stored
    y = np.concatenate(col["labels"])
    for mode in MODES:
        if col.get(f"pred_{mode}"):
            part_scores[f"pipeline, {mode} orientation"] = ev.part_metrics(y, np.concatenate(col[f"pred_{mode}"]))
    headline = "stored descriptors" if stored is not None else "pipeline, pred orientation"
    who = f"{m.pname} {m.pcard['version']}"
    pics = [ev.plot_confusion(part_scores[headline]["confusion"], out / "confusion_parts.png",
                              f"{who} on {ds.name} {split} ({headline}): accuracy "
                              f"{pct(part_scores[headline]['accuracy'])}").name,
            part_recall_figure(out / "recall_parts.png", {k: v["per_part"] for k, v in part_scores.items()},
                               f"{who}: per-part recall, {ds.name} {split}").name]
    return part_scores, pics


def _orientation_scores(opts: EvalOptions, m: _Models, col: dict, out: Path) -> dict:
    """Orientation errors overall and per sequence (and with sequence flips / yaw hypotheses, when scored),
    with one plot per sequence (at most ``MAX_ORIENTATION_PLOTS``) under ``pictures``."""
    from training import evaluate as ev

    true = np.stack(col["orientation_true"])
    pred = np.stack(col["orientation_pred"])
    subj, seqs, frames = np.array(col["subject"]), np.array(col["sequence"]), np.array(col["frame"])
    extra = {name: np.stack(col[f"orientation_{mode}"])
             for mode, name in (("pred+seq", "sequence flips"), ("pred+yaw", "yaw hypotheses"))
             if col.get(f"orientation_{mode}")}
    by_seq = ev.orientation_by_sequence(true, pred, subj, seqs)
    keys = np.array([f"s{int(s)} {q}" for s, q in zip(subj, seqs, strict=True)])
    pics = []
    for k in list(by_seq)[:MAX_ORIENTATION_PLOTS]:
        sel = keys == k
        preds = {m.oname: pred[sel]} | {f"{m.oname} + {name}": a[sel] for name, a in extra.items()}
        pics.append(ev.plot_orientation(frames[sel], true[sel], preds, out / f"orientation_{_safe(k)}.png",
                                        f"root orientation, {opts.split} {k}: truth vs {m.oname}").name)
    kind = str((m.ocard.get("params") or {}).get("kind", ""))
    ori = {"kind": kind, "all": ev.orientation_metrics(true, pred), "by_sequence": by_seq, "pictures": pics}
    for name, key, param, value in (("sequence flips", "with_sequence_flips", "max_turn_deg_s", opts.max_turn_deg_s),
                                    ("yaw hypotheses", "with_yaw_hypotheses", "continuity", opts.yaw_continuity)):
        if name in extra:
            ori[key] = {"all": ev.orientation_metrics(true, extra[name]),
                        "by_sequence": ev.orientation_by_sequence(true, extra[name], subj, seqs), param: value}
    return ori


def evaluate(dataset: Path, options: EvalOptions | None = None) -> dict:
    """Score the chosen artifacts (:class:`EvalOptions`) on a split of ``dataset``; write ``pose.md`` +
    ``pose.json`` + PNGs under the report folder; return the results (what ``pose.json`` holds).

    Raises MixedModelsError, CalibrationError or EvaluateError (all ValueError) with what to pass instead.
    """
    from models.store.files import write_bytes_atomic, write_json_atomic
    from training.reader import open_dataset
    from training.report import report_dir

    opts = options or EvalOptions()
    split = opts.split
    if split not in ("val", "test"):
        raise EvaluateError(f"split {split!r}: expected 'val' or 'test' (the train split is what models learnt)")
    ds = open_dataset(dataset)
    if ds.n_frames(split) == 0:
        raise EvaluateError(f"{ds.root / 'manifest.json'}: dataset {ds.id} has no {split} frames")
    m = _load_models(opts)
    same = check_same_training_data(m.ocard, m.pcard, opts.allow_mixed)
    cal_ds, runtime, saved = _calibrate(opts, m)
    if opts.refine is not None:
        runtime = replace(runtime, refine=bool(opts.refine))
    ests = _mode_estimators(m, runtime, ds, opts)
    out = Path(opts.report) if opts.report is not None else report_dir(ds.name)
    out.mkdir(parents=True, exist_ok=True)
    bvh_dir = out / "bvh" if opts.bvh_dir is True else opts.bvh_dir or None
    log.info("evaluating %s split %s (%d frames)", ds.root, split, ds.n_frames(split))
    col: dict = {}
    table, pictures = run_split(ests, ds, split, picture_dir=out, n_pictures=opts.n_pictures,
                                max_frames=opts.max_frames, collect=col, bvh_dir=bvh_dir)
    part_scores, part_pics = _part_scores(ds, split, m, col, out)
    ori = _orientation_scores(opts, m, col, out)
    models = {role: {"name": c["name"], "version": c["version"], "dataset_id": (c.get("dataset") or {}).get("id"),
                     "dataset_checksum": (c.get("dataset") or {}).get("checksum")}
              for role, c in (("orientation", m.ocard), ("parts", m.pcard))}
    calibration = {"dataset_id": cal_ds.id, "dataset_root": str(cal_ds.root), "split": "train",
                   "frames": runtime.calibration_frames or 0, "saved": str(saved) if saved else None,
                   "source": "--calibrate-on" if opts.calibrate_on is not None else "the part model's training data"}
    extra = {"models": models, "calibration": calibration, "parts": part_scores, "part_pictures": part_pics,
             "orientation": ori, "bvh": {"dir": str(bvh_dir), "files": col.get("bvh", [])} if bvh_dir else None}
    result = {"dataset": {"id": ds.id, "name": ds.name, "root": str(ds.root), "manifest_sha256": ds.manifest_sha256},
              "split": split, "models": models, "same_training_data": same, "calibration": calibration,
              "runtime": runtime.to_dict(), "bvh": extra["bvh"],
              "parts": {k: {kk: vv for kk, vv in v.items() if kk != "confusion"} for k, v in part_scores.items()},
              "orientation": {k: v for k, v in ori.items() if k != "pictures"},
              "rows": table, "overall": {mm: overall(table, mm) for mm in MODES if overall(table, mm)},
              "pictures": part_pics + ori["pictures"] + pictures, "report": str(out / "pose.md")}
    write_bytes_atomic(out / "pose.md", markdown(ds, table, pictures, runtime, split, extra).encode())
    write_json_atomic(out / "pose.json", result)
    log.info("wrote %s", out / "pose.md")
    return result


__all__ = ["CalibrationError", "EvalOptions", "EvaluateError", "MixedModelsError", "ModeEstimators",
           "calibrate", "calibration_dataset", "check_same_training_data", "evaluate", "iter_frames",
           "parse_model_spec", "run_split", "stored_part_metrics"]
