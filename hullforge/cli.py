"""``hullforge`` command line: a few verbs, each with ``--help``; heavy imports happen inside the verb.

Errors: exit 2 means the fix is on the user's side, exit 1 that it is in the code. A project error
(:class:`models.errors.HullforgeError` and its subclasses: they name the file, the field and what was
expected) prints ``hullforge: error: <one line>`` on stderr and exits 2; so does an OS error about a path
the user named, or the disk being full (see :func:`is_user_error`). Anything else (a ``ValueError``,
``KeyError``, ``MemoryError``... raised by a bug or by a library) is an internal error: ``hullforge:
internal error: <Type>: <one line> (run with --debug for the traceback)``, exit 1. ``--debug`` (or
``HULLFORGE_DEBUG=1``) prints the traceback before that line, with the same exit code; Ctrl-C exits 130.
Logging: library modules log through ``logging.getLogger(__name__)``; ``-v`` shows INFO, ``-vv`` DEBUG,
``-q`` only errors (the default shows warnings). A verb's own ``--quiet`` (no progress bar) is separate.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import json
import logging
import os
import sys
import traceback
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


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a bad flag is one ``<prog>: error: ...`` line (exit 2) like every other user error, with
    a pointer to ``--help`` instead of the usage block (subcommands inherit the class)."""

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="hullforge", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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


#: OS errors about the filesystem itself: the user frees space or picks a writable place, whatever path.
_DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS})
#: OS errors that are about one path: bad input when that path is one the user named (see is_user_error).
_PATH_ERRNOS = frozenset({errno.ENOENT, errno.EISDIR, errno.ENOTDIR, errno.EACCES, errno.EPERM})


def user_paths(args: argparse.Namespace) -> list[Path]:
    """Absolute forms of every string or path argument (flags, positionals, their defaults)."""
    out: list[Path] = []
    for value in vars(args).values():
        for v in value if isinstance(value, (list, tuple)) else (value,):
            if isinstance(v, (str, os.PathLike)) and str(v):
                out.append(Path(os.path.abspath(os.fspath(v))))
    return out


def _about(filename: Path, named: Path) -> bool:
    """``filename`` is ``named``, inside it, a folder it lives in, or the atomic-write temp file beside it."""
    return (filename == named or named in filename.parents or filename in named.parents
            or (filename.parent == named.parent and filename.name.startswith(f".{named.name}.")))


def is_user_error(exc: BaseException, paths: list[Path] = ()) -> bool:
    """True when the fix is the user's: exit 2 and one ``hullforge: error:`` line, not a bug report.

    A :class:`~models.errors.HullforgeError` always is. Of the plain ``OSError`` s, a full disk, a quota or
    a read-only filesystem always are, and a missing file, a folder where a file was expected (or the
    reverse) and a permission refusal are when they concern a path the user named (``paths``: the
    arguments, see :func:`user_paths`), a file inside it or the folder it should be in: ``--out
    /root/x.json`` refused, ``--dataset data/tyni`` mistyped. The same errors on a path the program made
    up (a module's data file, a name it derived) mean the code or the install is wrong: internal.
    """
    from models.errors import HullforgeError

    if isinstance(exc, HullforgeError):
        return True
    if not isinstance(exc, OSError) or exc.errno is None:
        return False
    if exc.errno in _DISK_ERRNOS:
        return True
    if exc.errno not in _PATH_ERRNOS or exc.filename is None:
        return False
    names = [exc.filename] + ([exc.filename2] if exc.filename2 is not None else [])
    files = [Path(os.path.abspath(os.fsdecode(n))) for n in names if isinstance(n, (str, bytes, os.PathLike))]
    return any(_about(f, p) for f in files for p in paths)


def user_message(exc: BaseException) -> str:
    """The one line after ``hullforge: error:``; an ``OSError`` names its path first."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{os.fsdecode(exc.filename)}: {exc.strerror}"
    return one_line(exc)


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
            traceback.print_exc()
        if is_user_error(exc, user_paths(args)):
            print(f"hullforge: error: {user_message(exc)}", file=sys.stderr)
            return EXIT_USER_ERROR
        print(f"hullforge: internal error: {type(exc).__name__}: {one_line(exc)} "
              "(run with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL_ERROR

if __name__ == "__main__":
    raise SystemExit(main())
