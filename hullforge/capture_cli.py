"""Verbs for real captures: ``rig import-calib`` (a calibration file -> our rig JSON) and ``plausibility``
(checks of a pose estimate without ground truth). Only parses and calls: ``models.offline.realcapture``,
``training.plausibility``."""

from __future__ import annotations

import json
from pathlib import Path

from models.errors import HullforgeError

__all__ = ["register"]


def _import_calib(args) -> int:
    from models.hull.camera import save_rig
    from models.offline.realcapture import import_calibration
    from models.store.files import check_outputs, write_json_atomic

    out = Path(args.out)
    rep = Path(args.report) if args.report else out.with_suffix(".report.json")
    masks = Path(args.masks)
    try:            # the paths are the user's flags: a clash is bad input
        check_outputs({"--out": out, "--report": rep},
                      [Path(args.calib), *(sorted(masks.iterdir()) if masks.is_dir() else [])])
    except ValueError as exc:
        raise HullforgeError(str(exc)) from None
    cams, report = import_calibration(Path(args.calib), masks, units=args.units, distortion=args.distortion)
    save_rig(out, cams)
    write_json_atomic(rep, report)
    u, up = report["units"], report["up"]
    print(f"wrote {out} ({len(cams)} cameras) and {rep}")
    print(f"up: {up['method']}; hull long axis {up['hull_axis_vs_up_deg']:.1f} deg from it")
    print(f"units: {u['unit']} ({u['method']}): hull {u['hull_height_m']:.3f} m tall above the floor "
          f"(where its cross-section halves; {report['floor']['hull_below_floor_m']:.2f} m of unseen wedge below); "
          f"distortion {'applied' if report['distortion']['applied'] else 'not applied'}")
    p = report["person"]
    print(f"person: x {p['hull_min_m'][0]:.2f}..{p['hull_max_m'][0]:.2f}, y {p['hull_min_m'][1]:.2f}.."
          f"{p['hull_max_m'][1]:.2f}, z {p['hull_min_m'][2]:.2f}..{p['hull_max_m'][2]:.2f} m; "
          f"cameras {report['cameras_m']['ring_radius_mean']:.2f} m from the centre")
    return 0


def _plausibility(args) -> int:
    from models.threads import one_blas_thread

    one_blas_thread()
    from training.plausibility import plausibility

    if args.subset_size < 2:
        raise HullforgeError(f"--subset-size {args.subset_size}: expected at least 2 cameras per subset")
    if args.views < 1:
        raise HullforgeError(f"--views {args.views}: expected at least 1 view in the picture")
    from models.hull.camera import load_rig

    n_cams = len(load_rig(args.rig))
    if args.subset_size > n_cams:
        raise HullforgeError(f"--subset-size {args.subset_size}: expected at most the {n_cams} cameras of "
                             f"{args.rig}")
    r = plausibility(Path(args.rig), Path(args.masks), Path(args.out), parts=args.parts, orientation=args.orientation,
                     artifacts=args.artifacts, subset_size=args.subset_size, views=args.views,
                     yaw_hypotheses=args.yaw_hypotheses)
    h, a, s = r["hull"], r["all_views"], r["subsets"]
    print(json.dumps({"hull_height_m": round(h["height_m"], 3),
                      "reprojection_iou_mean": round(h["reprojection_iou_mean"], 3),
                      "joints_inside_hull": a["joints_inside_hull"],
                      "joints_inside_every_mask": a["joints_inside_every_mask"],
                      "subset_pairwise_mm": s["pairwise_mean_joint_distance_mm"],
                      "joints_outside_hull_mm": a["joints_outside_hull_mm"],
                      "joints_outside_a_mask_mm": a["joints_outside_a_mask_mm"],
                      "subset_joints_inside_hull": s["joints_inside_all_view_hull"],
                      "yaw_deg": [round(a["yaw_deg"], 1)] + [round(y, 1) for y in s["yaw_deg"]],
                      "subset_yaw_range_deg": _round(s["yaw_spread"]["range_deg"]),
                      "subset_yaw_circular_std_deg": _round(s["yaw_spread"]["circular_std_deg"]),
                      "mean_asymmetry": round(a["skeleton"]["mean_asymmetry"], 3)}))
    print(f"wrote {Path(args.out) / 'plausibility.md'}")
    return 0


def _round(v):
    return None if v is None else round(v, 1)


def register(subparsers) -> None:
    existing = subparsers.choices.get("rig")
    if existing is None:
        r = subparsers.add_parser("rig", help="camera rigs")
        rsub = r.add_subparsers(dest="rig_command", required=True)
    else:  # another module registered 'rig' first: add to its sub-verbs
        import argparse

        rsub = next(a for a in existing._actions if isinstance(a, argparse._SubParsersAction))
    i = rsub.add_parser("import-calib", help="a CalibParams calibration + masks -> hullforge-rig/1 (metres, Z up)",
                        description="Read a CalibParams-style calibration (world = camera 0, unknown units) and "
                                    "write a rig in our convention: metres, Z up, floor at z = 0, origin under the "
                                    "point the cameras look at. Up, units and floor are found from the cameras and "
                                    "the hull carved from the masks, and reported.")
    i.add_argument("calib", help="calibration text file (e.g. CalibParamsB.txt)")
    i.add_argument("--masks", required=True, help="folder with one mask PNG per camera (the index in the name)")
    i.add_argument("--out", required=True, help="rig JSON to write")
    i.add_argument("--report", default=None, help="report JSON (default <out>.report.json)")
    i.add_argument("--units", default=None, choices=("m", "dm", "cm", "mm"), help="file units (default: found)")
    i.add_argument("--distortion", default="auto", choices=("auto", "on", "off"),
                   help="apply the file's k1 k2 (auto: if the hull is larger with them)")
    i.set_defaults(func=_import_calib)

    p = subparsers.add_parser("plausibility", help="checks of a pose estimate on a real capture (no ground truth)",
                              description="Hull height, per-view reprojection IoU, joints strictly inside the hull "
                                          "(own voxel occupied) and every mask (nearest pixel a silhouette pixel "
                                          "in every view) with the distance outside, agreement and yaw spread of "
                                          "disjoint camera subsets, bone lengths and symmetry, and a picture of "
                                          "the skeletons over the masks.")
    p.add_argument("--rig", required=True, help="rig JSON (e.g. from 'hullforge rig import-calib')")
    p.add_argument("--masks", required=True, help="folder of mask PNGs named like the rig's cameras")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--parts", default="rf", help="rf, svm or an artifact name (default rf)")
    p.add_argument("--orientation", default="rvm", help="rvm, linear or an artifact name (default rvm)")
    p.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    p.add_argument("--subset-size", type=int, default=4, help="cameras per disjoint subset (default 4)")
    p.add_argument("--views", type=int, default=4, help="views in the picture (default 4)")
    p.add_argument("--yaw-hypotheses", action="store_true",
                   help="re-choose the predicted yaw among hypotheses (flip, offsets) by part-classifier confidence")
    p.set_defaults(func=_plausibility)
