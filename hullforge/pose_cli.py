"""Verb ``pose`` for ``hullforge``: silhouettes on disk + a camera rig -> 3D pose (JSON, NPZ, BVH).

Input (``--silhouettes``): one frame (``DIR/<camera>.png``), or a sequence: ``DIR/<camera>/<...><n>.png``
or ``DIR/<camera>_<n>.png``; ``--camera-map`` pairs cameras with differently named files / folders.
Output: ``--out result.json`` for one frame (the JSON of one frame), or ``--out FOLDER`` for any input: per-frame
JSON, ``pose.npz``, ``motion.bvh``, ``sequence.json`` (resumable: rerun the same command after an
interruption). ``--rerender`` renders the BVH back through the cameras and reports silhouette IoU.

Only parses and calls: masks are ``models.hull.silhouettes``, the run ``models.pose.sequence``, pictures
``training.figures``, the re-render ``datagen.preview.rerender``.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from models.errors import HullforgeError


def register(subparsers) -> None:
    from models.pose import DEFAULT_MAX_TURN_DEG_S

    p = subparsers.add_parser("pose", help="3D pose from silhouette PNGs (one frame or a sequence) with the "
                              "trained models", description=__doc__)
    p.add_argument("--silhouettes", required=True, help="folder of silhouette PNGs (layouts above; a pixel >= 50 %% "
                   "of full scale is silhouette, alpha if the image has transparency)")
    p.add_argument("--cameras", required=True, help="camera rig JSON (models.hull.camera.save_rig format)")
    p.add_argument("--views", default=None, metavar="CAM[,CAM...]", help="use only these cameras of the rig "
                   "(names as in the rig JSON; default all)")
    p.add_argument("--out", required=True, help="result JSON path (one frame) or output folder (any input)")
    p.add_argument("--camera-map", default=None, help="CAM=NAME[,CAM=NAME...] or a JSON file {camera: file stem "
                   "or folder name} for masks not named like the cameras")
    p.add_argument("--frames", default=None, help="START:STOP[:STEP] frame numbers (STOP exclusive)")
    p.add_argument("--chunk", type=int, default=25, help="frames per resumable chunk (default 25)")
    p.add_argument("--fps", type=float, default=30.0, help="capture frame rate, for the BVH and jitter (default 30)")
    p.add_argument("--smooth", default=None, metavar="WINDOW[,ORDER]", help="also write Savitzky-Golay smoothed "
                   "motion (e.g. 7,2; off by default)")
    p.add_argument("--seed", type=int, default=0, help="voxel sampling seed (default 0)")
    p.add_argument("--workers", type=int, default=None, help="worker processes for a sequence (default: the "
                   "usable cores; 1: one process); the results do not depend on it")
    p.add_argument("--max-turn", type=float, default=DEFAULT_MAX_TURN_DEG_S, metavar="DEG_S",
                   help="a sequence's front/back flips of the predicted yaw are resolved assuming no faster turn "
                        f"than this at --fps (default {DEFAULT_MAX_TURN_DEG_S:g} deg/s; 0: each frame on its own)")
    p.add_argument("--png", action="store_true", help="pictures: <out>.png for one frame; for a folder, "
                   "figures/ of the first, middle and last frame")
    p.add_argument("--rerender", action="store_true", help="render motion.bvh with the subject's shape through "
                   "the cameras: IoU per view and frame (rerender.json) and a contact sheet (rerender.png)")
    p.add_argument("--renderer", default="pyrender", help="renderer for --rerender (default pyrender)")
    p.add_argument("--no-refine", action="store_true", help="skip the silhouette refinement after the skeleton "
                   "fit (joints_after_fit is then the skeleton fit's)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    p.add_argument("--orientation-model", default="orientation_rvm", help="artifact name (default orientation_rvm)")
    p.add_argument("--parts-model", default="parts_rf", help="artifact name (default parts_rf)")
    p.set_defaults(func=_pose)


def _smooth_arg(spec):
    if spec is None:
        return None
    try:
        vals = [int(v) for v in str(spec).split(",")]
    except ValueError:
        raise HullforgeError(f"--smooth: expected WINDOW[,ORDER] integers, found {spec!r}") from None
    if len(vals) not in (1, 2):
        raise HullforgeError(f"--smooth: expected WINDOW[,ORDER], found {spec!r}")
    from models.pose.smoothing import DEFAULT_ORDER, savgol

    window, order = vals[0], vals[1] if len(vals) == 2 else DEFAULT_ORDER
    try:
        savgol([0.0, 0.0, 0.0], window, order)       # validates window / order
    except ValueError as exc:
        raise HullforgeError(f"--smooth {spec}: {exc}") from None
    return window, order


def _views_arg(rig, spec, where, camera_map):
    """(the rig's cameras named by ``--views``, in that order; the camera map without the other cameras)."""
    if spec is None:
        return rig, camera_map
    from models.hull.silhouettes import parse_camera_map

    have = [c.name for c in rig]
    want = [v.strip() for v in str(spec).split(",")]
    if not all(want) or len(set(want)) != len(want):
        raise HullforgeError(f"--views: expected distinct camera names CAM[,CAM...], found {spec!r}")
    unknown = [v for v in want if v not in have]
    if unknown:
        raise HullforgeError(f"--views: {where} has no camera {unknown[0]!r}; its cameras: {', '.join(have)}")
    cmap = {k: v for k, v in parse_camera_map(camera_map).items() if k in want or k not in have}
    return [rig[have.index(v)] for v in want], cmap


def run_pose(masks, cams, names, out: Path, png=False, artifacts=None, orientation="orientation_rvm",
             parts="parts_rf", est=None) -> Path:
    """One frame -> its result JSON (and picture)."""
    from time import perf_counter

    from models.hull.carve import DEFAULT_BOUNDS
    from models.hull.silhouettes import MaskError, check_hull
    from models.pose.estimator import PoseEstimator
    from models.store.files import write_json_atomic

    est = est or PoseEstimator.load(orientation=orientation, parts=parts, artifacts_root=artifacts)
    t0 = perf_counter()
    hull = est.carve(masks, cams)
    b = est.settings.bounds
    check_hull(hull, DEFAULT_BOUNDS if b is None else b, est.settings.voxel_size, where=", ".join(names))
    if len(hull) < 2:
        raise MaskError(f"the visual hull has {len(hull)} voxels: do the silhouettes and the cameras match?")
    res = est.estimate_hull(hull, timings={"carve": perf_counter() - t0}, silhouettes=masks, cameras=cams)
    d = res.to_dict()
    d["inputs"] = {"silhouettes": names, "cameras": [c.name for c in cams]}
    d["models"] = {k: {"name": v.get("name"), "version": v.get("version")} for k, v in est.cards.items()}
    from models.pose.containment import mask_containment

    d["containment"] = mask_containment(res.joints, masks, cams)
    write_json_atomic(out, d)
    if png:
        from training.figures import pose_figure

        pose_figure(Path(out).with_suffix(".png"), res, masks, cameras=cams,
                    title=f"{Path(out).name}: {len(cams)} views, hull {len(res.hull)} voxels of "
                          f"{100 * res.hull.size:g} cm")
    return Path(out)


def _workers_arg(n: int | None) -> int:
    import os

    if n is None:
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return n


def _pose(args) -> int:
    from models.threads import one_blas_thread

    one_blas_thread()
    import math

    from models.hull.camera import load_rig
    from models.hull.silhouettes import discover, parse_frames
    from models.pose.estimator import PoseEstimator
    from models.store.files import check_outputs

    if not (math.isfinite(args.fps) and args.fps > 0):
        raise HullforgeError(f"--fps: expected a positive frame rate, found {args.fps}")
    if args.chunk < 1:
        raise HullforgeError(f"--chunk: expected a number of frames >= 1, found {args.chunk}")
    if not (math.isfinite(args.max_turn) and 0 <= args.max_turn <= 36000):
        raise HullforgeError(f"--max-turn: expected degrees per second in [0, 36000] (0: off), found {args.max_turn}")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise HullforgeError(f"--workers: expected a number of processes in [1, 256], found {args.workers}")
    if not 0 <= args.seed < 2**63:
        raise HullforgeError(f"--seed: expected an integer in [0, 2**63), found {args.seed}")
    cams, camera_map = _views_arg(load_rig(Path(args.cameras)), args.views, args.cameras, args.camera_map)
    seq = discover(Path(args.silhouettes), cams, camera_map, parse_frames(args.frames))
    out = Path(args.out)
    if out.suffix.lower() == ".json":      # one frame: the result (and picture) must not replace an input
        map_file = [Path(args.camera_map)] if str(args.camera_map or "").lower().endswith(".json") else []
        try:        # the paths are the user's flags: a clash is bad input
            check_outputs({"--out": out, **({"--png": out.with_suffix(".png")} if args.png else {})},
                          [Path(args.cameras), *map_file, *(f for frame in seq.files for f in frame)])
        except ValueError as exc:
            raise HullforgeError(str(exc)) from None
    smooth = _smooth_arg(args.smooth)
    est = PoseEstimator.load(orientation=args.orientation_model, parts=args.parts_model,
                             artifacts_root=args.artifacts, seed=args.seed)     # one frame: its voxel sample
    if args.no_refine:
        est.settings = replace(est.settings, refine=False)
    if out.suffix.lower() == ".json":
        if len(seq) != 1:
            raise HullforgeError(f"{args.silhouettes}: a sequence of {len(seq)} frames needs --out to be a folder")
        if args.rerender or smooth:
            raise HullforgeError("--rerender and --smooth write into an output folder: give --out a folder, "
                                 "not a .json")
        print(f"wrote {run_pose(seq.read(0), cams, seq.names(0), out, png=args.png, est=est)}")
        return 0
    from models.pose.sequence import run_sequence

    on_frame = None
    if args.png:
        from training.figures import pose_figure

        pick = {seq.frames[0], seq.frames[len(seq) // 2], seq.frames[-1]}

        def on_frame(n, res, masks):
            if n in pick:
                pose_figure(out / "figures" / f"frame_{n:06d}.png", res, masks, title=f"frame {n}", cameras=cams)

    try:
        result = run_sequence(est, seq, out, chunk=args.chunk, seed=args.seed, fps=args.fps, smooth=smooth,
                              workers=_workers_arg(args.workers),
                              progress=not args.quiet, on_frame=on_frame, max_turn_deg_s=args.max_turn)
    except KeyboardInterrupt:
        print(f"hullforge: interrupted; finished chunks are kept in {out}: rerun the same command to resume",
              file=sys.stderr)
        return 130
    s = result.summary
    rate = s["frames_per_s_wall_now"] or s["frames_per_s"]
    print(f"wrote {out}: {s['frames']} frames ({rate} frames/s, {s['workers']} process(es)), {result.bvh.name}, "
          f"{result.npz.name}; jitter {s['jitter_m_per_s2']:.3f} m/s^2")
    if args.rerender:
        from datagen.preview.rerender import rerender_report
        from models.body.model import find_body_model, load_body_model
        from models.store import artifacts

        try:
            body = find_body_model(artifacts.resolve_root(args.artifacts))
        except FileNotFoundError:
            body = find_body_model()                   # the default artifacts root, as PoseEstimator.load
        body = load_body_model(body)
        rep = rerender_report(out, seq, body, renderer=args.renderer, progress=not args.quiet)
        print(f"wrote {out / 'rerender.json'}: silhouette IoU mean {rep['iou_mean']:.3f} "
              f"(min view {min(rep['iou_per_view'].values()):.3f}), {out / 'rerender.png'}")
    from training.plausibility import annotate_sequence

    added = annotate_sequence(out, seq, rep if args.rerender else None)
    print(f"joints strictly inside every mask: {100 * added['containment']['joints_inside_every_mask']:.1f} % "
          f"(sequence.json, frames/)")
    return 0
