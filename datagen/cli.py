"""``hullforge`` verbs of datagen: ``datasets build``, ``dataset inspect`` / ``show``, ``render sheet``.

Heavy imports (bpy, h5py, dask, matplotlib) stay inside the handlers so ``hullforge --help`` is fast.
"""

from __future__ import annotations

import json
import sys

from models.errors import HullforgeError


def _datasets_build(args) -> int:
    from datagen.dataset.build import build
    from datagen.dataset.config import load_config

    if args.workers is not None and not 1 <= args.workers <= 1024:
        raise HullforgeError(f"--workers: expected a number of processes in [1, 1024], found {args.workers}")
    if args.max_tasks is not None and args.max_tasks < 1:
        raise HullforgeError(f"--max-tasks: expected a number of shards >= 1, found {args.max_tasks}")
    config = load_config(args.config)
    summary = build(config, out=args.out, backend=args.backend, scheduler=args.scheduler,
                    workers=args.workers, progress=not args.quiet, max_tasks=args.max_tasks)
    print(json.dumps(summary, indent=1))
    return 0


def _dataset_inspect(args) -> int:
    from datagen.preview.dataset_view import inspect_dataset

    info = inspect_dataset(args.path, verify="fast" if args.fast else "full")
    print(json.dumps(info, indent=1) if args.json else info["text"])
    if info["problems"]:
        print(f"hullforge: error: {len(info['problems'])} bad shard(s), first: {info['problems'][0]}",
              file=sys.stderr)
        return 1
    return 0


def _dataset_show(args) -> int:
    from datagen.preview.dataset_view import show_frame

    print(show_frame(args.path, args.frame, args.out))
    return 0


def _render_sheet(args) -> int:
    from datagen.mocap.motions import BUILTIN
    from datagen.preview.contact_sheet import render_sheet

    if args.frame < 0:
        raise HullforgeError(f"--frame {args.frame}: expected a frame number >= 0")
    for name, v in (("width", args.width), ("height", args.height)):
        if not 16 <= v <= 4096:
            raise HullforgeError(f"--{name} {v}: expected pixels in [16, 4096]")
    if args.motion is not None and args.motion not in BUILTIN:
        raise HullforgeError(f"--motion {args.motion!r}: expected one of {', '.join(BUILTIN)}")
    print(render_sheet(args.out, bvh=args.bvh, motion=args.motion, frame=args.frame, posing=args.posing,
                       backend=args.backend, width=args.width, height=args.height))
    return 0


def register(sub) -> None:
    p = sub.add_parser("datasets", help="build sharded visual-hull datasets")
    ps = p.add_subparsers(dest="datasets_command", required=True)
    b = ps.add_parser("build", help="generate (or resume) a dataset from a config",
                      description="Plan tasks (subject, sequence, frame range), run them, write shards, "
                                  "manifest.json, rig.json and dataset.h5. Rerunning resumes: shards whose "
                                  "sha256 matches the manifest are kept, the rest regenerated.")
    b.add_argument("--config", default="default", help="packaged name (default, full, tiny) or a TOML path")
    b.add_argument("--out", default=None, help="dataset folder (default data/<name>)")
    b.add_argument("--max-tasks", type=int, default=None, metavar="N",
                   help="build at most N of the missing shards, in plan order (a slice, e.g. to measure "
                        "throughput); the manifest stays incomplete and a later run builds the rest")
    b.add_argument("--backend", choices=("local", "dask"), default="local",
                   help="local worker processes, or a Dask distributed cluster")
    b.add_argument("--scheduler", default=None,
                   help="Dask scheduler address, e.g. tcp://HOST:8786 (default: start a LocalCluster)")
    b.add_argument("--workers", type=int, default=None, help="local processes / LocalCluster workers "
                                                              "(default: config jobs.workers)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_datasets_build)

    d = sub.add_parser("dataset", help="look at a built dataset")
    ds = d.add_subparsers(dest="dataset_command", required=True)
    i = ds.add_parser("inspect", help="verify every shard's sha256, then summarise: frames, voxels per "
                                      "frame, label histogram, splits (exit 1 naming any bad shard)")
    i.add_argument("path", help="dataset folder (or its dataset.h5)")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.add_argument("--fast", action="store_true",
                   help="skip hashing shards whose size and file times match an earlier full verification")
    i.set_defaults(func=_dataset_inspect)
    s = ds.add_parser("show", help="PNG of one frame's hull coloured by part beside its silhouettes")
    s.add_argument("path", help="dataset folder (or its dataset.h5)")
    s.add_argument("--frame", type=int, default=0, help="global frame index in dataset.h5")
    s.add_argument("--out", default=None, help="PNG path (default <dataset>/show_frame<N>.png)")
    s.set_defaults(func=_dataset_show)

    r = sub.add_parser("render", help="rendering previews")
    rs = r.add_subparsers(dest="render_command", required=True)
    sh = rs.add_parser("sheet", help="contact sheet: one frame's 4 silhouettes beside a shaded view")
    sh.add_argument("out", help="output PNG path")
    src = sh.add_mutually_exclusive_group()
    src.add_argument("--bvh", help="BVH file (any of the three CMU naming schemes) to pose the body from")
    src.add_argument("--motion", help="built-in synthetic motion (see datagen.mocap.motions.BUILTIN)")
    sh.add_argument("--frame", type=int, default=0, help="frame after resampling to 30 fps (default 0)")
    sh.add_argument("--posing", choices=("blender", "numpy"), default="blender",
                    help="skin with Blender's Armature modifier (default) or the numpy LBS reference")
    sh.add_argument("--backend", choices=("pyrender", "blender"), default="pyrender")
    sh.add_argument("--width", type=int, default=320)
    sh.add_argument("--height", type=int, default=240)
    sh.set_defaults(func=_render_sheet)
