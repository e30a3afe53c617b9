"""Verb ``pose`` for ``hullforge``: silhouettes on disk + a camera rig -> 3D pose JSON (and a picture).

Only parses and calls: reading masks is ``models.silhouettes``, the estimate ``models.pose``, the
picture ``training.figures``.
"""

from __future__ import annotations

from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("pose", help="3D pose from silhouette PNGs with the trained models",
                              description=__doc__)
    p.add_argument("--silhouettes", required=True, help="folder of PNG silhouettes (non-zero = person)")
    p.add_argument("--cameras", required=True, help="camera rig JSON (models.camera.save_rig format)")
    p.add_argument("--out", required=True, help="result JSON path (written atomically)")
    p.add_argument("--png", action="store_true", help="also write <out>.png: silhouettes, parts, skeleton")
    p.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    p.add_argument("--orientation-model", default="orientation_rvm", help="artifact name (default orientation_rvm)")
    p.add_argument("--parts-model", default="parts_rf", help="artifact name (default parts_rf)")
    p.set_defaults(func=_pose)


def run_pose(masks, cams, names, out: Path, png=False, artifacts=None, orientation="orientation_rvm",
             parts="parts_rf") -> Path:
    from models.io_utils import write_json_atomic
    from models.pose import PoseEstimator

    est = PoseEstimator.load(orientation=orientation, parts=parts, artifacts_root=artifacts)
    res = est.estimate(masks, cams)
    d = res.to_dict()
    d["inputs"] = {"silhouettes": names, "cameras": [c.name for c in cams]}
    d["models"] = {k: {"name": v.get("name"), "version": v.get("version")} for k, v in est.cards.items()}
    write_json_atomic(out, d)
    if png:
        from training.figures import pose_figure

        pose_figure(Path(out).with_suffix(".png"), res, masks)
    return Path(out)


def _pose(args) -> int:
    from models.silhouettes import read_silhouettes

    masks, cams, names = read_silhouettes(Path(args.silhouettes), Path(args.cameras))
    out = run_pose(masks, cams, names, Path(args.out), png=args.png, artifacts=args.artifacts,
                   orientation=args.orientation_model, parts=args.parts_model)
    print(f"wrote {out}")
    return 0
