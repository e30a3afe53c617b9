"""``hullforge`` command line: a few verbs, each with ``--help``; heavy imports happen inside the verb."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path


def _body_build(args) -> int:
    import time

    from datagen.body.build import build_and_save
    from datagen.body.picture import parts_picture
    from models.body import load_body_model

    t0 = time.perf_counter()
    path = build_and_save(out_root=args.artifacts, n_population=args.population, seed=args.seed,
                          n_components=args.components, progress=not args.quiet)
    body = load_body_model(path)
    print(f"wrote {path} in {time.perf_counter() - t0:.1f} s")
    print(json.dumps({k: body.card[k] for k in ("population_size", "seed", "explained_variance_total",
                                                 "population_stature_m", "build_seconds")}))
    if args.picture:
        out = parts_picture(body.vertices(), body.faces, body.labels, Path(args.picture))
        print(f"wrote {out}")
    return 0


def _body_fetch(args) -> int:
    from datagen.body import assets

    print(assets.mpfb2_dir())
    return 0


def _body_picture(args) -> int:
    from datagen.body.picture import parts_picture
    from models.body import load_body_model

    body = load_body_model(args.model)
    print(parts_picture(body.vertices(), body.faces, body.labels, Path(args.out)))
    return 0


#: Modules that add verbs: each has ``register(subparsers)`` and keeps its heavy imports inside handlers,
#: so ``hullforge --help`` stays fast.
COMMAND_MODULES = (
    "datagen.cli",     # render contact sheets, datasets build / inspect / show
    "training.cli",    # train, evaluate, models list
    "hullforge.pose_cli",  # pose
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hullforge", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    body = sub.add_parser("body", help="the PCA body model (MakeHuman CC0 shapes)")
    bsub = body.add_subparsers(dest="body_command", required=True)
    b = bsub.add_parser("build", help="sample MakeHuman adults, fit the PCA, label the 31 parts")
    b.add_argument("--population", type=int, default=400, help="number of sampled phenotypes (default 400)")
    b.add_argument("--components", type=int, default=10, help="PCA components kept (default 10)")
    b.add_argument("--seed", type=int, default=0, help="population seed (default 0)")
    b.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    b.add_argument("--picture", default="docs/parts.png", help="PNG of the labelled mean body ('' to skip)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_body_build)
    f = bsub.add_parser("fetch", help="download and verify the MakeHuman assets into the cache")
    f.set_defaults(func=_body_fetch)
    pic = bsub.add_parser("picture", help="PNG of a body model's part labels, front and side")
    pic.add_argument("--model", default=None, help="body model folder (default: latest)")
    pic.add_argument("--out", default="docs/parts.png")
    pic.set_defaults(func=_body_picture)
    for modname in COMMAND_MODULES:
        importlib.import_module(modname).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"hullforge: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
