"""The pose evaluation's Markdown report: the tables of ``hullforge evaluate`` beside the paper's Table 2.

Apart from ``training.pose_eval`` (which runs the estimators and scores frames) so the scoring and its
presentation change independently; this module computes nothing from data.
"""

from __future__ import annotations

import numpy as np

from models.body.parts import PARTS
from models.pose.estimator import PoseSettings

__all__ = ["EVAL_VOXELS_PER_FRAME", "MODES", "PAPER_TABLE2", "markdown", "overall", "pct"]

#: The paper's Table 2 (mm, before -> after the skeleton fit), HumanEva-I.
PAPER_TABLE2 = (
    ("GT", "S2 jog", 75.03, 71.26), ("pred", "S2 jog", 77.16, 74.14),
    ("GT", "S3 jog", 83.75, 79.57), ("pred", "S3 jog", 84.25, 81.04),
    ("pred", "S1 jog", 90.95, 85.51),
    ("GT", "S2 box", 75.06, 81.21), ("pred", "S2 box", 88.58, 90.72),
)
#: Cap on sampled voxels per frame for the part scores on stored shape contexts (as ``training.fit``).
EVAL_VOXELS_PER_FRAME = 400
#: Orientation modes of the pose table: ground truth, the regressor's, and the regressor's with the yaw
#: re-chosen among hypotheses (front/back flips and offsets) by part-classifier confidence.
MODES = ("GT", "pred", "pred+seq", "pred+yaw")


def overall(table: list[dict], mode: str) -> dict | None:
    rs = [r for r in table if r["orientation"] == mode]
    if not rs:
        return None
    w = np.array([r["frames"] for r in rs], dtype=float)
    return {"frames": int(w.sum()), "before_mm": float(np.average([r["before_mm"] for r in rs], weights=w)),
            "after_mm": float(np.average([r["after_mm"] for r in rs], weights=w)),
            "refined_mm": float(np.average([r["refined_mm"] for r in rs], weights=w)),
            "refined_frames": int(sum(r["refined_frames"] for r in rs)),
            "stature_err_mm": _nanaverage([r.get("stature_err_mm") for r in rs], w),
            "pck_after": float(np.average([r["pck_after"] for r in rs], weights=w)),
            "jitter_mm": float(np.average([r["jitter_mm"] for r in rs], weights=w)),
            "jitter_true_mm": float(np.average([r["jitter_true_mm"] for r in rs], weights=w))}


def _nanaverage(values, weights) -> float | None:
    """Weighted mean over the rows that have a value (None where none has)."""
    ok = [i for i, v in enumerate(values) if v is not None and v == v]
    return float(np.average([values[i] for i in ok], weights=weights[ok])) if ok else None


def _mm(v) -> str:
    return "-" if v is None or v != v else f"{v:.0f}"


def pct(v) -> str:
    return "-" if v is None or v != v else f"{100 * v:.1f} %"


def _orientation_table(scores: dict) -> list[str]:
    """Markdown rows of per-sequence and overall X / Y / Z errors (``{"by_sequence": ..., "all": ...}``)."""
    def row(name, m, bold=""):
        return (f"| {name} | {bold}{m['error_deg_x']:.2f}{bold} | {bold}{m['error_deg_y']:.2f}{bold} | "
                f"{bold}{m['error_deg_z']:.2f}{bold} | {m['n_frames']} |")

    return (["| test sequence | X | Y | Z | frames |", "|---|---|---|---|---|"]
            + [row(seq, m) for seq, m in scores["by_sequence"].items()] + [row("**all**", scores["all"], "**")])


def markdown(ds, table, pictures, runtime: PoseSettings, split: str, extra: dict | None = None) -> str:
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
              f"({runtime.calibration_frames or 0} frames, {cal.get('source', '')}); "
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
            lines.append(f"| {k} | {pct(m['accuracy'])} | {pct(m['mean_part_accuracy'])} | {m['n_voxels']} |")
        lines.append("")
        lines += [f"![{p}]({p})" for p in x.get("part_pictures", [])] + [""]
        keys = list(parts)
        lines += ["Per-part recall:", "", "| part | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        for p in PARTS:
            lines.append(f"| {p} | " + " | ".join(pct(parts[k]["per_part"].get(p)) for k in keys) + " |")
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
        o = overall(table, mode)
        if o:
            lines.append(f"| {mode} | **all** | {o['frames']} | **{o['before_mm']:.1f}** | **{o['after_mm']:.1f}** "
                         f"| | {o['pck_after']:.2f} | | {o['jitter_mm']:.1f} ({o['jitter_true_mm']:.1f}) |")
    if any(r.get("refined_frames") for r in table):
        lines += ["", "Refined (silhouette refinement after the skeleton fit, ``PoseSettings.refine``):", "",
                  "| orientation | sequence | frames refined | after (mm) | refined (mm) | within 0.1 m refined | "
                  "refine (ms) | stature error (mm) |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['orientation']} | {r['sequence']} | {r['refined_frames']} | {r['after_mm']:.1f} | "
                  f"{r['refined_mm']:.1f} | {r['pck_refined']:.2f} | {r['refine_ms']:.1f} | "
                  f"{_mm(r.get('stature_err_mm'))} |" for r in table]
        lines += [f"| {mode} | **all** | {o['refined_frames']} | **{o['after_mm']:.1f}** | **{o['refined_mm']:.1f}** "
                  f"| | | {_mm(o['stature_err_mm'])} |" for mode in MODES if (o := overall(table, mode))]
        lines += ["", "Stature error: |stature of the body the joints were estimated on (the frame's own shape "
                  "fit, or the subject's) - the true body's| (rest pose, top of the head to the soles)."]
    lines += ["", "The paper (Table 2, HumanEva-I real silhouettes, trained on 100 synthetic frames):", "",
              "| orientation | sequence | before (mm) | after (mm) |", "|---|---|---|---|"]
    lines += [f"| {m} | {s} | {b:.2f} | {a:.2f} |" for m, s, b, a in PAPER_TABLE2]
    if pictures:
        lines += ["", "## Frames", "", "Silhouettes (if stored), sampled hull voxels coloured by predicted part, "
                  "fitted skeleton (red), joints from the part centres alone (grey dashed), ground truth (green)."]
        lines += [f"![{p}]({p})" for p in pictures]
    return "\n".join(lines) + "\n"
