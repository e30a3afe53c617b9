"""3D pose evaluation on a dataset split (the paper's Table 2), and calibration of the runtime settings.

``hullforge evaluate --dataset DIR`` (``training.cli``) calls :func:`evaluate`:
1. calibrate on the *train* split (:func:`calibrate`): root offset from the hull centroid, per-part
   mean-shift bandwidths and per-part centre offsets, from the trained part classifier's probabilities
   on the stored shape contexts; saved as the ``pose_runtime`` artifact so ``hullforge pose`` uses them;
2. on the test split, run the pipeline from the stored hull onward (``voxels/ijk`` + ``frames/grid_origin``
   rebuild exactly the carved hull; the stored sample indices are reused), once with the ground-truth
   orientation and once with the predicted one; the subject skeleton is re-estimated per sequence;
3. report mean joint position error (mm, 17 joints, world frame, no alignment) before and after the
   skeleton fit per sequence, the fraction of joints within 0.1 m, orientation error, pictures.

Why from the stored hull and not re-rendered: the hull is what the silhouettes carve to (the same
``models.carve``), so evaluation needs no renderer and sees exactly the frames the classifiers were
scored on.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from models.dataset_format import FRAME_FIELDS, read, shape_contexts, shard_cameras, unpack_masks
from models.meanshift import fit_bandwidths, mean_shift
from models.parts import part_targets
from models.pose import RUNTIME_ARTIFACT, PoseEstimator, default_runtime
from models.rotations import yaw_matrix
from models.voxels import VoxelGrid

#: The paper's Table 2 (mm, before -> after the skeleton fit), HumanEva-I.
PAPER_TABLE2 = (
    ("GT", "S2 jog", 75.03, 71.26), ("pred", "S2 jog", 77.16, 74.14),
    ("GT", "S3 jog", 83.75, 79.57), ("pred", "S3 jog", 84.25, 81.04),
    ("pred", "S1 jog", 90.95, 85.51),
    ("GT", "S2 box", 75.06, 81.21), ("pred", "S2 box", 88.58, 90.72),
)


def iter_frames(ds, split: str, with_shape_context: bool = False, max_frames: int | None = None):
    """One dict per frame of ``split``: hull (VoxelGrid), sample_index (S,), orientation (3,), root (3,),
    heads/tails (31, 3), joints (17, 3), subject, sequence, task key, masks (C, H, W) bool or None, and
    shape_context (S, 1600) float32 if asked. Reads one shard at a time."""
    n = 0
    widths = _rig_widths(ds)
    for task in ds.tasks(split):
        with ds.open_shard(task, split) as h:  # verified and split-checked (training.reader)
            size = float(h.attrs["voxel_size"])
            off = read(h, "frames/voxel_offset")
            origin = read(h, "frames/grid_origin").astype(np.float64)
            fr = {k: read(h, FRAME_FIELDS[k]) for k in ("orientation", "root", "bone_heads", "bone_tails", "joints")}
            sidx = read(h, "samples/index")
            has_masks = "silhouettes/masks" in h
            sc = shape_contexts(h, ds.root, task, cache=ds.sc_cache) if with_shape_context else None
            cams = shard_cameras(h) if has_masks else None  # per-task rigs: sizes and count per shard
            for f in range(int(task["n_frames"])):
                ijk = read(h, "voxels/ijk", slice(off[f], off[f + 1])).astype(np.int32)
                d = {"hull": VoxelGrid(origin[f], size, ijk), "sample_index": sidx[f].astype(np.int64),
                     "orientation": fr["orientation"][f].astype(np.float64), "root": fr["root"][f].astype(np.float64),
                     "heads": fr["bone_heads"][f].astype(np.float64), "tails": fr["bone_tails"][f].astype(np.float64),
                     "joints": fr["joints"][f].astype(np.float64), "subject": int(task["subject"]),
                     "sequence": str(task["sequence"]), "task": task["key"], "masks": None}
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
    from models.camera import load_rig

    return [c.size[0] for c in load_rig(rig)]


def calibrate(ds, part_model, split: str = "train", max_frames: int = 60) -> dict:
    """Runtime settings learnt on ``split`` frames (see module docstring); a dict for ``PoseEstimator``."""
    frames = []
    offsets_root = []
    for fr in iter_frames(ds, split, with_shape_context=True, max_frames=max_frames):
        pts = fr["hull"].centres()
        Rz = yaw_matrix(fr["orientation"][2])
        offsets_root.append(Rz.T @ (fr["root"] - pts.mean(axis=0)))
        proba = part_model.predict_proba(fr["shape_context"])
        frames.append((pts[fr["sample_index"]], proba, part_targets(fr["heads"], fr["tails"]), Rz))
    rt = default_runtime()
    if not frames:
        return rt
    bw = fit_bandwidths([(p, q, t) for p, q, t, _ in frames])
    offs = [(t - mean_shift(p, q, bw)[0]) @ Rz for p, q, t, Rz in frames]
    cfg = ds.manifest.get("config", {})
    with ds.open_shard(ds.tasks(split)[0], split) as h:
        voxel = float(h.attrs["voxel_size"])
    rt.update(root_offset=np.mean(offsets_root, axis=0).tolist(), bandwidths=bw.tolist(),
              part_offsets=np.mean(offs, axis=0).tolist(), voxel_size=voxel,
              bounds=(cfg.get("carve") or {}).get("bounds"), calibration_frames=len(frames),
              calibration_split=split)
    return rt


def _angle_err_deg(pred, true) -> np.ndarray:
    return np.degrees(np.abs(np.mod(np.asarray(pred) - np.asarray(true) + np.pi, 2 * np.pi) - np.pi))


def run_split(est_gt: PoseEstimator, est_pred: PoseEstimator, ds, split: str, picture_dir: Path | None = None,
              n_pictures: int = 6):
    """Per-frame errors grouped by sequence; pictures of the first frame of up to n sequences."""
    from training.figures import pose_figure

    rows = defaultdict(lambda: defaultdict(list))
    last_task = None
    pictures = []
    for fr in iter_frames(ds, split):
        if fr["task"] != last_task:
            seq_changed = last_task is None or fr["task"].split("_f")[0] != last_task.split("_f")[0]
            if seq_changed:
                est_gt.reset()
                est_pred.reset()
            last_task = fr["task"]
            first = seq_changed
        else:
            first = False
        seq = f"S{fr['subject']} {fr['sequence']}"
        gt = fr["joints"]
        for mode, est, ori in (("GT", est_gt, fr["orientation"]), ("pred", est_pred, None)):
            res = est.estimate_hull(fr["hull"], orientation=ori, sample_index=fr["sample_index"])
            eb = np.linalg.norm(res.joints_before - gt, axis=1)
            ea = np.linalg.norm(res.joints - gt, axis=1)
            r = rows[(mode, seq)]
            r["before"].append(eb.mean())
            r["after"].append(ea.mean())
            r["pck_before"].append(np.mean(eb < 0.1))
            r["pck_after"].append(np.mean(ea < 0.1))
            r["orient_err"].append(_angle_err_deg(res.orientation, fr["orientation"]))
            r["fit_s"].append(res.timings["fit"])
            if mode == "pred" and first and picture_dir is not None and len(pictures) < n_pictures:
                name = f"pose_{fr['task']}.png"
                pose_figure(picture_dir / name, res, fr["masks"], truth=gt,
                            title=f"{seq} frame 0: after fit {1000 * ea.mean():.0f} mm (red), truth green")
                pictures.append(name)
    table = []
    for (mode, seq), r in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        table.append({"orientation": mode, "sequence": seq, "frames": len(r["before"]),
                      "before_mm": 1000 * float(np.mean(r["before"])), "after_mm": 1000 * float(np.mean(r["after"])),
                      "pck_before": float(np.mean(r["pck_before"])), "pck_after": float(np.mean(r["pck_after"])),
                      "orientation_err_deg": np.mean(r["orient_err"], axis=0).round(2).tolist(),
                      "fit_ms": 1000 * float(np.mean(r["fit_s"]))})
    return table, pictures


def markdown(ds, table, pictures, runtime: dict, split: str) -> str:
    lines = [f"# 3D pose — dataset `{ds.name}` ({ds.id}), split `{split}`", "",
             "Mean joint position error over the 17 evaluation joints (mm, world frame, no alignment), before "
             "and after the skeleton fit, with the ground-truth (GT) and the predicted orientation; "
             "'within 0.1 m' = fraction of joints closer than 0.1 m to the truth (Shotton's criterion). "
             "Runtime settings calibrated on the train split "
             f"({runtime.get('calibration_frames', 0)} frames).", "",
             "| orientation | sequence | frames | before (mm) | after (mm) | within 0.1 m before | after | "
             "orientation error X/Y/Z (deg) |", "|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['orientation']} | {r['sequence']} | {r['frames']} | {r['before_mm']:.1f} | "
                     f"{r['after_mm']:.1f} | {r['pck_before']:.2f} | {r['pck_after']:.2f} | "
                     f"{' / '.join(f'{a:.1f}' for a in r['orientation_err_deg'])} |")
    for mode in ("GT", "pred"):
        rs = [r for r in table if r["orientation"] == mode]
        if rs:
            w = np.array([r["frames"] for r in rs], dtype=float)
            b = np.average([r["before_mm"] for r in rs], weights=w)
            a = np.average([r["after_mm"] for r in rs], weights=w)
            lines.append(f"| {mode} | **all** | {int(w.sum())} | **{b:.1f}** | **{a:.1f}** | | | |")
    lines += ["", "The paper (Table 2, HumanEva-I real silhouettes, trained on 100 synthetic frames):", "",
              "| orientation | sequence | before (mm) | after (mm) |", "|---|---|---|---|"]
    lines += [f"| {m} | {s} | {b:.2f} | {a:.2f} |" for m, s, b, a in PAPER_TABLE2]
    if pictures:
        lines += ["", "## Frames", "", "Silhouettes (if stored), sampled hull voxels coloured by predicted part, "
                  "fitted skeleton (red), joints from the part centres alone (grey dashed), ground truth (green)."]
        lines += [f"![{p}]({p})" for p in pictures]
    return "\n".join(lines) + "\n"


def evaluate(args) -> int:
    """``hullforge evaluate``: calibrate on train, evaluate ``args.split``, write the report."""
    from models import artifacts
    from models.io_utils import write_bytes_atomic, write_json_atomic
    from training.reader import open_dataset

    ds = open_dataset(args.dataset)
    split = getattr(args, "split", "test") or "test"
    root = getattr(args, "artifacts", None)
    parts = getattr(args, "parts_model", None) or "parts_rf"
    orient = getattr(args, "orientation_model", None) or "orientation_rvm"
    est_gt = PoseEstimator.load(orientation=orient, parts=parts, artifacts_root=root, runtime=None)
    runtime = calibrate(ds, est_gt.part_model)
    artifacts.save(runtime, RUNTIME_ARTIFACT, root=root, dataset={"id": ds.id, "checksum": ds.manifest_sha256},
                   params={"orientation": orient, "parts": parts},
                   extra={"calibration_split": "train",
                          "models": {k: [v.get("name"), v.get("version")] for k, v in est_gt.cards.items()}})
    est_gt.runtime = dict(default_runtime(), **runtime)
    est_pred = PoseEstimator(est_gt.orientation_model, est_gt.part_model, est_gt.prior, runtime=runtime,
                             cards=est_gt.cards)
    from training.report import report_dir

    report = Path(getattr(args, "report", None) or report_dir(ds.name))
    report.mkdir(parents=True, exist_ok=True)
    table, pictures = run_split(est_gt, est_pred, ds, split, picture_dir=report)
    write_bytes_atomic(report / "pose.md", markdown(ds, table, pictures, runtime, split).encode())
    write_json_atomic(report / "pose.json", {"dataset": ds.id, "split": split, "rows": table,
                                             "runtime": runtime, "models": {k: v.get("version")
                                                                            for k, v in est_gt.cards.items()}})
    for r in table:
        print(f"{r['orientation']:4s} {r['sequence']:20s} before {r['before_mm']:6.1f} mm  after "
              f"{r['after_mm']:6.1f} mm  within 0.1 m {r['pck_after']:.2f}")
    print(f"wrote {report / 'pose.md'}")
    return 0


__all__ = ["PAPER_TABLE2", "calibrate", "evaluate", "iter_frames", "run_split"]
