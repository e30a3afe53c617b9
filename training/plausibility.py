"""Plausibility of a pose estimate on a real capture without ground truth.

What can be checked without 3D truth, on one frame of N calibrated masks (``hullforge plausibility``):
- the hull: its height, and per view the IoU of the hull's reprojection with the mask (a hull that does
  not reproject onto its masks means the rig or the masks are wrong, before any model is involved);
- the pose from all N views: fitted joints strictly inside the hull (the joint's own lattice cell is
  occupied) and strictly inside every mask (:data:`MASK_RULE`), with how far outside (mm) the others are;
- agreement: the same frame estimated from disjoint camera subsets (interleaved around the rig, 4 views
  each by default); mean per-joint distance between every pair of subset estimates, and to the all-view
  estimate, the subsets' predicted yaw and its spread, and the fraction of their joints inside the
  all-view hull;
- the skeleton: bone lengths (17-joint H3.6M limbs) and left/right symmetry (|L - R| / mean per pair);
- a picture: the skeletons projected over the real masks from several views.

Why this module is in ``training`` and not the runtime: it loads the trained artifacts, draws figures and
writes a report, like ``training.pose_eval``; the estimate itself is ``models.pose.estimator.PoseEstimator``.
"""

from __future__ import annotations

import logging
from itertools import combinations
from pathlib import Path

import numpy as np

from models.body.skeleton import H36M_NAMES
from models.errors import HullforgeError
from models.pose.containment import MASK_RULE, _mm, joints_inside_masks, mask_containment, mask_outside_mm

log = logging.getLogger(__name__)

__all__ = ["plausibility", "hull_reprojection", "joints_inside_hull", "hull_outside_mm", "joints_inside_masks",
           "mask_outside_mm", "mask_containment", "annotate_sequence", "yaw_spread", "bone_lengths",
           "disjoint_subsets", "BONES", "SYMMETRIC_BONES", "HULL_RULE", "MASK_RULE"]

#: The containment rules, as the reports state them.
HULL_RULE = ("strict: the joint's own cell of the hull's lattice is occupied (no neighbour slack); outside: "
             "distance (mm) to the nearest occupied cell")
#: Bones of the 17-joint skeleton (H3.6M indices) by name.
BONES = {
    "pelvis-right_hip": (0, 1), "right_thigh": (1, 2), "right_shin": (2, 3),
    "pelvis-left_hip": (0, 4), "left_thigh": (4, 5), "left_shin": (5, 6),
    "pelvis-spine": (0, 7), "spine-thorax": (7, 8), "thorax-neck": (8, 9), "neck-head": (9, 10),
    "thorax-left_shoulder": (8, 11), "left_upper_arm": (11, 12), "left_forearm": (12, 13),
    "thorax-right_shoulder": (8, 14), "right_upper_arm": (14, 15), "right_forearm": (15, 16),
}
SYMMETRIC_BONES = (("pelvis-left_hip", "pelvis-right_hip"), ("left_thigh", "right_thigh"),
                   ("left_shin", "right_shin"), ("thorax-left_shoulder", "thorax-right_shoulder"),
                   ("left_upper_arm", "right_upper_arm"), ("left_forearm", "right_forearm"))


def hull_reprojection(hull, cam) -> np.ndarray:
    """(H, W) bool: the hull's voxels splatted into ``cam`` (each cell as a square of its projected size)."""
    pts = hull.centres()
    uv, z = cam.project(pts, return_depth=True)
    ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
    uv, z = uv[ok], z[ok]
    half = np.ceil(0.5 * cam.K[0, 0] * hull.size / z).astype(np.int64)  # half the projected cell, pixels
    out = np.zeros((cam.height, cam.width), dtype=bool)
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    for r in np.unique(half):
        sel = half == r
        for du in range(-r, r + 1):
            for dv in range(-r, r + 1):
                uu, vv = u[sel] + du, v[sel] + dv
                inside = (uu >= 0) & (uu < cam.width) & (vv >= 0) & (vv < cam.height)
                out[vv[inside], uu[inside]] = True
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else float("nan")


def joints_inside_hull(joints: np.ndarray, hull) -> np.ndarray:
    """(J,) bool: the joint's own cell of the hull's lattice is occupied (:data:`HULL_RULE`). No neighbour
    slack: a cell of slack at 1-2 cm voxels would count a wrist beside a thin forearm as inside."""
    return hull_outside_mm(joints, hull) == 0


def hull_outside_mm(joints: np.ndarray, hull) -> np.ndarray:
    """(J,) distance (mm) from each joint to the nearest occupied cell (0 inside one; inf for an empty hull)."""
    J = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    if len(hull) == 0:
        return np.full(len(J), np.inf)
    lo = hull.origin + hull.ijk.astype(np.float64) * hull.size          # cell low corners
    out = np.empty(len(J))
    for k, p in enumerate(J):
        gap = np.maximum(np.maximum(lo - p, p - (lo + hull.size)), 0.0)  # per-axis distance to each cell's box
        out[k] = 1000.0 * np.sqrt(np.min(np.einsum("ij,ij->i", gap, gap)))
    return out


def annotate_sequence(out, seq, rerender: dict | None = None) -> dict:
    """Add the measures without ground truth to a sequence folder written by ``models.pose.sequence``:
    ``containment`` (:func:`mask_containment` of the fitted joints) in every ``frames/frame_<n>.json`` that
    lacks it (the run writes it with each frame), and with a ``rerender`` report (``datagen.preview.rerender``)
    each frame's silhouette IoU per view; their summaries in ``sequence.json``. Returns the fields added to
    ``sequence.json``."""
    import json

    from models.store.files import write_json_atomic

    out = Path(out)
    with np.load(out / "pose.npz", allow_pickle=False) as z:
        joints, frames = z["joints"], z["frames"].tolist()
    if frames != list(seq.frames):
        raise HullforgeError(f"{out / 'pose.npz'}: frames {frames[:3]}... do not match the input sequence")
    cams = seq.cameras
    iou_rows = None
    if rerender is not None:
        if rerender["frames"] != frames or rerender["cameras"] != [c.name for c in cams]:
            raise HullforgeError(f"{out / 'rerender.json'}: frames or cameras do not match the input sequence")
        iou_rows = np.asarray(rerender["iou"], dtype=np.float64)
    inside = np.zeros((len(frames), joints.shape[1]), dtype=bool)
    for k, n in enumerate(frames):
        path = out / "frames" / f"frame_{n:06d}.json"
        d = json.loads(path.read_text())
        c = d.get("containment")
        changed = not (isinstance(c, dict) and c.get("rule") == MASK_RULE and isinstance(c.get("outside"), dict))
        if changed:             # a frame the run did not measure (written by an older version): measure it now
            c = d["containment"] = mask_containment(joints[k], seq.read(k), cams)
        inside[k] = [name not in c["outside"] for name in H36M_NAMES]
        if iou_rows is not None or "rerender_iou" in d:
            d.pop("rerender_iou", None)
            d.pop("rerender_iou_mean", None)
            changed = True
        if iou_rows is not None:
            d["rerender_iou"] = {cam.name: round(float(v), 4) for cam, v in zip(cams, iou_rows[k], strict=True)}
            d["rerender_iou_mean"] = round(float(iou_rows[k].mean()), 4)
        if changed:
            write_json_atomic(path, d)
    added = {"containment": {
        "rule": MASK_RULE, "joints_inside_every_mask": round(float(inside.mean()), 4),
        "frames_with_every_joint_inside": round(float(inside.all(axis=1).mean()), 4),
        "frames_outside_per_joint": {H36M_NAMES[j]: int((~inside[:, j]).sum())
                                     for j in range(inside.shape[1]) if not inside[:, j].all()}}}
    if iou_rows is not None:
        added["rerender_iou_per_view"] = {c.name: round(float(v), 4) for c, v in zip(cams, iou_rows.mean(0),
                                                                                     strict=True)}
        added["rerender_iou_mean"] = round(float(iou_rows.mean()), 4)
    summary = json.loads((out / "sequence.json").read_text())
    summary.update(added)
    write_json_atomic(out / "sequence.json", summary)
    return added


def yaw_spread(yaws_deg) -> dict:
    """Spread of angles (degrees) on the circle: ``range_deg`` the shortest arc holding them all (so 350 and
    10 are 20 apart, not 340), ``circular_std_deg`` sqrt(-2 ln R) of the mean resultant length R."""
    a = np.mod(np.asarray(yaws_deg, dtype=np.float64), 360.0)
    if a.size < 2:
        return {"range_deg": 0.0 if a.size else None, "circular_std_deg": 0.0 if a.size else None}
    s = np.sort(a)
    gaps = np.diff(np.r_[s, s[0] + 360.0])
    r = float(np.abs(np.mean(np.exp(1j * np.radians(a)))))
    return {"range_deg": float(360.0 - gaps.max()),
            "circular_std_deg": float(np.degrees(np.sqrt(-2.0 * np.log(max(r, 1e-300)))))}


def bone_lengths(joints: np.ndarray) -> dict:
    """Bone lengths (m) and left/right asymmetry |L - R| / mean for each symmetric pair."""
    J = np.asarray(joints)
    lengths = {k: float(np.linalg.norm(J[a] - J[b])) for k, (a, b) in BONES.items()}
    sym = {f"{left} / {right}": abs(lengths[left] - lengths[right]) / max(0.5 * (lengths[left] + lengths[right]), 1e-9)
           for left, right in SYMMETRIC_BONES}
    return {"lengths_m": lengths, "asymmetry": sym, "mean_asymmetry": float(np.mean(list(sym.values())))}


def disjoint_subsets(n_cameras: int, size: int = 4) -> list[list[int]]:
    """``n // size`` disjoint subsets of ``size`` cameras, interleaved (0, k, 2k, ...) so each spans the rig."""
    k = n_cameras // size
    if k < 1:
        raise HullforgeError(f"need at least {size} cameras for a {size}-camera subset, got {n_cameras}")
    return [[i + j * k for j in range(size)] for i in range(k)]


def _mean_joint_distance(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1).mean())


def _yaw_deg(res) -> float:
    return float(np.degrees(res.orientation[2]))


def _estimate(est, masks, cams, yaw_hypotheses: bool):
    """``est.estimate``, or with the yaw re-chosen among hypotheses by part confidence."""
    if not yaw_hypotheses:
        return est.estimate(masks, cams)
    from models.descriptors.shape_context import sample_voxels
    from training.pose_eval import hypothesis_orientation

    hull = est.carve(masks, cams)
    if len(hull) < 2:
        raise HullforgeError(f"the visual hull has {len(hull)} voxels: do the masks match the cameras?")
    idx = sample_voxels(len(hull), est.descriptor_config.n_samples, np.random.default_rng(est.seed))
    angles = hypothesis_orientation(est, {"hull": hull, "sample_index": idx})
    return est.estimate_hull(hull, orientation=angles, sample_index=idx, silhouettes=masks, cameras=cams)


def plausibility(rig: Path, masks: Path, out: Path, parts: str = "rf", orientation: str = "rvm",
                 artifacts: Path | None = None, subset_size: int = 4, views: int = 4,
                 yaw_hypotheses: bool = False) -> dict:
    """Estimate the pose from all views and from disjoint ``subset_size``-camera subsets; write
    ``plausibility.json``, ``plausibility.md`` and ``skeleton_views.png`` under ``out``; return the numbers.

    The models are the chosen artifacts' latest versions (``rf``/``svm``/NAME, ``rvm``/``linear``/NAME) with
    the stored ``pose_runtime`` (what ``hullforge pose`` uses); ``yaw_hypotheses`` re-chooses the predicted
    yaw among hypotheses by part confidence (``models.pose.yaw_hypotheses``).
    """
    from models.hull.silhouettes import read_silhouettes
    from models.pose.estimator import PoseEstimator
    from models.store.files import write_bytes_atomic, write_json_atomic
    from training.figures import skeleton_over_masks_figure
    from training.pose_eval import model_aliases, parse_model_spec

    if isinstance(subset_size, bool) or not isinstance(subset_size, int) or subset_size < 2:
        raise ValueError(f"--subset-size {subset_size}: expected at least 2 cameras per subset")
    if isinstance(views, bool) or not isinstance(views, int) or views < 1:
        raise ValueError(f"--views {views}: expected at least 1 view in the picture")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mask_list, cams, names = read_silhouettes(Path(masks), Path(rig))
    pa, oa = model_aliases()
    pname, pver = parse_model_spec(parts, pa, "parts")
    oname, over = parse_model_spec(orientation, oa, "orientation")
    est = PoseEstimator.load(orientation=f"{oname}:{over}", parts=f"{pname}:{pver}", artifacts_root=artifacts)

    est.reset()
    full = _estimate(est, mask_list, cams, yaw_hypotheses)
    hull = full.hull
    z = hull.centres()[:, 2]
    reproj = [iou(hull_reprojection(hull, c), np.asarray(m, bool)) for c, m in zip(cams, mask_list, strict=True)]
    hull_mm = hull_outside_mm(full.joints, hull)
    in_hull = hull_mm == 0
    mask_mm = mask_outside_mm(full.joints, mask_list, cams)
    in_masks = mask_mm == 0
    worst_mask_mm = mask_mm.max(axis=1)

    subsets = disjoint_subsets(len(cams), subset_size)
    sub_res = []
    for s in subsets:
        est.reset()
        sub_res.append(_estimate(est, [mask_list[i] for i in s], [cams[i] for i in s], yaw_hypotheses))
    pair = [_mean_joint_distance(a.joints, b.joints) for a, b in combinations(sub_res, 2)]
    sub_in_hull = np.concatenate([joints_inside_hull(r.joints, hull) for r in sub_res])
    result = {
        "rig": str(rig), "masks": str(masks), "n_cameras": len(cams), "cameras": [c.name for c in cams],
        "yaw_hypotheses": bool(yaw_hypotheses),
        "models": {k: {"name": v.get("name"), "version": v.get("version"),
                       "dataset_id": (v.get("dataset") or {}).get("id")} for k, v in est.cards.items()},
        "runtime": {k: est.settings.to_dict().get(k) for k in ("voxel_size", "bounds", "calibration_dataset",
                                                               "calibration_frames")},
        "hull": {"voxels": len(hull), "voxel_size_m": hull.size,
                 "height_m": float(z.max() - z.min() + hull.size), "lowest_m": float(z.min() - hull.size / 2),
                 "reprojection_iou": {c.name: v for c, v in zip(cams, reproj, strict=True)},
                 "reprojection_iou_mean": float(np.nanmean(reproj)), "reprojection_iou_min": float(np.nanmin(reproj))},
        "all_views": {"joints": np.round(full.joints, 4).tolist(), "yaw_deg": _yaw_deg(full),
                      "hull_rule": HULL_RULE, "mask_rule": MASK_RULE,
                      "joints_inside_hull": float(in_hull.mean()),
                      "joints_outside_hull": [H36M_NAMES[j] for j in np.flatnonzero(~in_hull)],
                      "joints_outside_hull_mm": {H36M_NAMES[j]: round(float(hull_mm[j]), 1)
                                                 for j in np.flatnonzero(~in_hull)},
                      "joints_inside_every_mask": float(in_masks.all(axis=1).mean()),
                      "joints_outside_a_mask_mm": {H36M_NAMES[j]: _mm(worst_mask_mm[j])
                                                   for j in np.flatnonzero(~in_masks.all(axis=1))},
                      "joints_inside_mask_per_view": {c.name: float(in_masks[:, i].mean()) for i, c in enumerate(cams)},
                      "skeleton": bone_lengths(full.joints), "body": full.body},
        "subsets": {"size": subset_size, "cameras": [[cams[i].name for i in s] for s in subsets],
                    "yaw_deg": [_yaw_deg(r) for r in sub_res],
                    "yaw_spread": yaw_spread([_yaw_deg(r) for r in sub_res]),
                    "pairwise_mean_joint_distance_mm": 1000 * float(np.mean(pair)) if pair else None,
                    "pairwise_max_mm": 1000 * float(np.max(pair)) if pair else None,
                    "to_all_views_mm": [1000 * _mean_joint_distance(r.joints, full.joints) for r in sub_res],
                    "joints_inside_all_view_hull": float(sub_in_hull.mean()),
                    "mean_asymmetry": [bone_lengths(r.joints)["mean_asymmetry"] for r in sub_res]},
    }
    step = max(1, len(cams) // max(1, views))
    show = list(range(0, len(cams), step))[:views]
    colours = {"all views": "r"}
    joint_sets = {"all views": full.joints}
    for k, (s, r) in enumerate(zip(subsets[:3], sub_res[:3], strict=False)):
        label = f"subset {k + 1} ({','.join(str(i) for i in s)})"
        joint_sets[label] = r.joints
        colours[label] = ("c", "y", "m")[k]
    where = f"{Path(masks).resolve().parent.name}/{Path(masks).name}"
    png = skeleton_over_masks_figure(out / "skeleton_views.png", [mask_list[i] for i in show], [cams[i] for i in show],
                                     joint_sets, colours, f"{where}: fitted skeletons over the masks "
                                     f"(all {len(cams)} views red, {subset_size}-view subsets)")
    result["pictures"] = [png.name]
    write_json_atomic(out / "plausibility.json", result)
    write_bytes_atomic(out / "plausibility.md", _markdown(result).encode())
    log.info("wrote %s", out / "plausibility.md")
    return result


def _metres(v) -> str:
    return "-" if v is None else f"{float(v):.3f} m"


def _diff_mm(a, b):
    return None if a is None or b is None else round(1000 * (float(a) - float(b)))


def _markdown(r: dict) -> str:
    h, a, s = r["hull"], r["all_views"], r["subsets"]
    m = r["models"]
    lines = [f"# Plausibility: `{r['masks']}` ({r['n_cameras']} cameras)", "",
             f"Models: parts {m['parts']['name']} {m['parts']['version']}, orientation {m['orientation']['name']} "
             f"{m['orientation']['version']} (trained on {m['parts']['dataset_id']}). No ground truth: these are "
             "consistency checks.", "",
             "| check | value |", "|---|---|",
             f"| hull height | {h['height_m']:.3f} m ({h['voxels']} voxels of {1000 * h['voxel_size_m']:.0f} mm) |",
             f"| estimated stature (the body the joints were fitted on: {(a.get('body') or {}).get('source', '-')}) "
             f"| {_metres((a.get('body') or {}).get('stature_m'))} (hull height - stature: "
             f"{_fmt(_diff_mm(h['height_m'], (a.get('body') or {}).get('stature_m')), 'mm')}) |",
             f"| hull reprojection IoU, mean / min over views | {h['reprojection_iou_mean']:.3f} / "
             f"{h['reprojection_iou_min']:.3f} |",
             f"| fitted joints strictly inside the {r['n_cameras']}-view hull (own voxel occupied) | "
             f"{100 * a['joints_inside_hull']:.0f} %{_outside(a['joints_outside_hull_mm'])} |",
             f"| fitted joints strictly inside every mask (nearest pixel, no slack) | "
             f"{100 * a['joints_inside_every_mask']:.0f} %{_outside(a['joints_outside_a_mask_mm'])} |",
             f"| {s['size']}-view subsets: mean per-joint distance between pairs | "
             + ("-" if s["pairwise_mean_joint_distance_mm"] is None
                else f"{s['pairwise_mean_joint_distance_mm']:.0f} mm")
             + " |",
             f"| {s['size']}-view subsets: joints inside the {r['n_cameras']}-view hull | "
             f"{100 * s['joints_inside_all_view_hull']:.0f} % |",
             f"| predicted yaw, all views / subsets | {a['yaw_deg']:.0f} / "
             + ", ".join(f"{y:.0f}" for y in s["yaw_deg"]) + " deg |",
             f"| subsets' yaw spread: shortest arc / circular std | {_fmt(s['yaw_spread']['range_deg'], 'deg')} / "
             f"{_fmt(s['yaw_spread']['circular_std_deg'], 'deg')} |",
             f"| left/right bone asymmetry (mean) | {100 * a['skeleton']['mean_asymmetry']:.1f} % |", "",
             "Bone lengths (all views):", "", "| bone | length (m) |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in a["skeleton"]["lengths_m"].items()]
    lines += ["", f"Hull containment, {a['hull_rule']}.", "", f"Mask containment, {a['mask_rule']}.", ""]
    lines += ["", *[f"![{p}]({p})" for p in r.get("pictures", [])], ""]
    return "\n".join(lines)


def _outside(mm: dict) -> str:
    return "" if not mm else " (outside: " + ", ".join(f"{k} {_fmt(v, 'mm')}" for k, v in mm.items()) + ")"


def _fmt(v, unit: str) -> str:
    return "-" if v is None else f"{v:.0f} {unit}"
