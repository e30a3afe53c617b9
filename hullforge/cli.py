"""``hullforge`` command line: a few verbs, each with ``--help``; heavy imports happen inside the verb.

Errors: a bad input (any :class:`models.errors.HullforgeError` or ``ValueError``, a missing or
unreadable file, a corrupt HDF5 file, an artifact error, an overflow) prints ``hullforge: error: <one
line>`` on stderr and exits 2; an unexpected exception prints one line too and exits 1; ``--debug``
(or ``HULLFORGE_DEBUG=1``) shows the traceback instead; Ctrl-C exits 130.
Logging: library modules log through ``logging.getLogger(__name__)``; ``-v`` shows INFO, ``-vv`` DEBUG,
``-q`` only errors (the default shows warnings). A verb's own ``--quiet`` (no progress bar) is separate.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from pathlib import Path

EXIT_USER_ERROR = 2
EXIT_INTERNAL_ERROR = 1
EXIT_INTERRUPTED = 130


def _body_build(args) -> int:
    import time

    from datagen.body.build import build_and_save
    from datagen.body.picture import parts_picture
    from models.body.model import load_body_model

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
    from models.body.model import load_body_model

    body = load_body_model(args.model)
    print(parts_picture(body.vertices(), body.faces, body.labels, Path(args.out)))
    return 0


#: Modules that add verbs: each has ``register(subparsers)`` and keeps its heavy imports inside handlers,
#: so ``hullforge --help`` stays fast.
COMMAND_MODULES = (
    "datagen.cli",     # render contact sheets, datasets build / inspect / show
    "training.cli",    # train, evaluate, models list
    "hullforge.pose_cli",  # pose
    "hullforge.capture_cli",  # rig import-calib, plausibility (real captures)
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hullforge", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", dest="log_verbose", action="count", default=0,
                   help="more log output (-v INFO, -vv DEBUG)")
    p.add_argument("-q", "--quiet", dest="log_quiet", action="store_true", help="log errors only")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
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


def configure_logging(verbose: int = 0, quiet: bool = False) -> None:
    """Root logger to stderr: WARNING by default, INFO with -v, DEBUG with -vv, ERROR with -q."""
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr,
                        force=True)


def _user_error_types() -> tuple[type, ...]:
    """Exception types that mean "this input is wrong", not "this program is wrong"."""
    types: list[type] = [ValueError, OSError, OverflowError, RuntimeError, EOFError, MemoryError]
    for mod, name in (("models.store.artifacts", "ArtifactError"), ("pickle", "UnpicklingError"),
                      ("zipfile", "BadZipFile"), ("tarfile", "TarError")):
        module = sys.modules.get(mod)
        if module is not None and isinstance(getattr(module, name, None), type):
            types.append(getattr(module, name))
    return tuple(types)


def _from_h5py(exc: BaseException) -> bool:
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_globals.get("__name__", "").startswith("h5py"):
            return True
        tb = tb.tb_next
    return False


def one_line(exc: BaseException) -> str:
    """The exception as one line: its message with line breaks folded ("; "), or its type's name."""
    text = "; ".join(part.strip() for part in str(exc).splitlines() if part.strip())
    if isinstance(exc, KeyError) and len(exc.args) == 1:
        text = str(exc.args[0])
    return text or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # argparse stops filling a trailing ``nargs="*"`` positional at the first option, so
    # ``models pack OUT --artifacts DIR parts_rf`` left ``parts_rf`` over: a subcommand that names such a
    # positional in ``intermixed`` takes what is left (anything that is not an option)
    where = getattr(args, "intermixed", None)
    if extra and where and not any(e.startswith("-") for e in extra):
        setattr(args, where, [*getattr(args, where), *extra])
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    debug = args.debug or os.environ.get("HULLFORGE_DEBUG", "") not in ("", "0")
    configure_logging(args.log_verbose, args.log_quiet)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print("hullforge: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:                  # `hullforge ... | head`: the reader went away
        sys.stderr.close()
        return EXIT_USER_ERROR
    except Exception as exc:  # noqa: BLE001 -- the one place every error becomes one line
        if debug:
            raise
        if isinstance(exc, _user_error_types()) or _from_h5py(exc):
            print(f"hullforge: error: {one_line(exc)}", file=sys.stderr)
            return EXIT_USER_ERROR
        print(f"hullforge: internal error: {type(exc).__name__}: {one_line(exc)} "
              "(a bug; rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
