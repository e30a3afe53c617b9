"""Versioned model artifacts: ``<root>/<name>/<version>/{model.npz, card.json}``.

Why this shape: a trained model is only trustworthy together with what made it (dataset id and
checksum, parameters, library versions) and proof that the bytes are the ones written (sha256 in
the card). Versions (``v0001``, ``v0002``, ...) are never overwritten: each is assembled in a temp
directory next to its siblings and ``os.rename``-d into place, which is atomic and fails if the
target exists, so a reader sees either a complete version or none.

Loading never runs code from the artifact: model files are plain arrays + JSON (``models.store.serialize``,
which says why not pickle or skops), rebuilt only into a fixed list of trusted estimator classes; an old
pickled ``model.joblib`` is refused, never opened. The card's sha256 sits beside the file, so it detects
damage, not tampering: pin a version and its hash (``load("parts_rf:v0003@<sha256>")``) when the hash
comes from somewhere you trust. Every path is built from validated names and must resolve (symlinks
followed) inside the root: a version folder that is a symlink out of the root is refused.

The root is ``$HULLFORGE_ARTIFACTS`` if set, else ``./artifacts``, unless passed explicitly.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import platform
import re
import shutil
import stat
import tempfile
import warnings
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from models.errors import HullforgeError
from models.store import checks, names, serialize
from models.store.files import set_default_mode, sha256_file, write_json_atomic

__all__ = [
    "ArtifactError",
    "ArtifactIntegrityError",
    "ArtifactNotFoundError",
    "ArtifactUnsafeError",
    "ArtifactFormatError",
    "LibraryVersionWarning",
    "MODEL_FILE",
    "CARD_FILE",
    "save",
    "save_file",
    "load",
    "locate",
    "list_artifacts",
    "resolve_root",
    "library_versions",
    "parse_ref",
    "check_name",
    "path_under",
]

logger = logging.getLogger(__name__)

MODEL_FILE = "model.npz"
CARD_FILE = "card.json"
CARD_FORMAT = 2
ENV_ROOT = "HULLFORGE_ARTIFACTS"
_VERSION_RE = re.compile(r"^v(\d{4,})$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
# A mismatch in these can change how rebuilt estimators behave; others (joblib, python) rarely do.
_CHECKED_LIBS = ("numpy", "scipy", "sklearn")
#: The class an artifact's name says it holds (a name, or a prefix ending in "_"): the pose runtime and the
#: CLI use a loaded ``parts_*`` as a part classifier without asking, so another class is refused here.
EXPECTED_CLASS = {
    "parts_": "models.estimators.part_classifier.PartClassifier",
    "orientation_": "models.estimators.orientation.OrientationRegressor",
    "pose_runtime": "builtins.dict",
}
#: The ``kind`` an artifact name implies (the names ``training.fit`` saves under).
EXPECTED_KIND = {"parts_rf": "rf", "parts_svm": "svm", "orientation_rvm": "rvm", "orientation_linear": "linear"}


class ArtifactError(HullforgeError):
    """Base class: an artifact is missing, malformed or untrustworthy."""


class ArtifactNotFoundError(ArtifactError, FileNotFoundError):
    """No such artifact name or version (or no valid version)."""


class ArtifactIntegrityError(ArtifactError, HullforgeError):
    """The model file's sha256 differs from the card's; the file was not unpickled."""


class ArtifactUnsafeError(ArtifactError, HullforgeError):
    """A path would leave the artifacts root (a symlink out of it, a bad name), or a pinned hash differs."""


class ArtifactFormatError(ArtifactError, HullforgeError):
    """The model file is not one we can rebuild without running code (e.g. a pickle)."""


class LibraryVersionWarning(UserWarning):
    """The artifact was written with other numpy / scipy / scikit-learn versions than are running."""


def resolve_root(root: str | os.PathLike | None = None) -> Path:
    """``root`` if given, else ``$HULLFORGE_ARTIFACTS``, else ``./artifacts``."""
    if root is None:
        root = os.environ.get(ENV_ROOT) or "artifacts"
    return Path(root)


def _pkg_version(dist: str) -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def library_versions() -> dict[str, str]:
    """Versions recorded in every card: python, numpy, scipy, sklearn, joblib, hullforge. From the installed
    distributions' metadata (the same strings as each package's ``__version__``), so a load imports none of them;
    looked up once per process (~3 ms each)."""
    return dict(_library_versions())


@functools.cache
def _library_versions() -> tuple[tuple[str, str], ...]:
    return (("python", platform.python_version()), ("numpy", _pkg_version("numpy")),
            ("scipy", _pkg_version("scipy")), ("sklearn", _pkg_version("scikit-learn")),
            ("joblib", _pkg_version("joblib")), ("hullforge", _pkg_version("hullforge")))


def _jsonable(obj: Any) -> Any:
    """Best-effort conversion to JSON: numpy scalars/arrays to Python, unknown objects to repr."""
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj if obj == obj and abs(obj) != float("inf") else repr(obj)
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy scalar or array
        return _jsonable(obj.tolist())
    return repr(obj)


def check_name(name: str, what: str = "artifact name") -> str:
    """``name`` if it is safe as one path component (``models.store.names.check_name``); else ValueError naming
    ``what``."""
    return names.check_name(what, name)


def path_under(root: str | os.PathLike, *parts: str) -> Path:
    """``root / parts...`` (not resolved) after checking with ``models.store.names.path_under`` that it resolves
    (symlinks followed) inside ``root``; ArtifactUnsafeError otherwise: nothing outside the root is read
    or written."""
    try:
        names.path_under(root, *parts)
    except names.PathEscapeError as exc:
        raise ArtifactUnsafeError(f"{Path(root, *parts)}: resolves outside the artifacts root ({exc}); "
                                  "refusing to follow it") from None
    return Path(root, *parts)


def _is_name(text: str) -> bool:
    try:
        names.check_name("artifact name", text)
    except ValueError:
        return False
    return True


def _check_name(name: str) -> None:
    check_name(name)


def _format_version(number: int) -> str:
    return f"v{number:04d}"


def _parse_version(version: str | int) -> str:
    if isinstance(version, int) and not isinstance(version, bool):
        if version < 1:
            raise ArtifactError(f"artifact version {version}: expected >= 1")
        return _format_version(version)
    text = str(version)
    if text.isdigit():
        return _parse_version(int(text))
    if _VERSION_RE.match(text):
        return text
    raise ArtifactError(f"artifact version {version!r}: expected 'latest', an integer or 'vNNNN'")


def _version_dirs(name_dir: Path) -> list[tuple[int, Path]]:
    """All ``vNNNN`` directories (valid or not), highest first."""
    if not name_dir.is_dir():
        return []
    out = []
    for p in name_dir.iterdir():
        m = _VERSION_RE.match(p.name)
        if m and p.is_dir():
            out.append((int(m.group(1)), p))
    return sorted(out, reverse=True)


def _read_card(version_dir: Path) -> dict:
    """The card of one version; raises ArtifactError naming the file and the problem."""
    root = version_dir.parent.parent
    path = path_under(root, version_dir.parent.name, version_dir.name, CARD_FILE)
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ArtifactNotFoundError(f"{path}: card missing") from None
    except (OSError, ValueError, RecursionError) as exc:       # RecursionError: JSON nested too deeply
        raise ArtifactError(f"{path}: unreadable card ({exc})") from None
    if not isinstance(card, dict):
        raise ArtifactError(f"{path}: expected a JSON object")
    for key in ("name", "version", "sha256", "model_file"):
        if not isinstance(card.get(key), str):
            raise ArtifactError(f"{path}: field {key!r} missing or not a string")
    for key in ("dataset", "params", "metrics", "extra", "libraries"):
        if card.get(key) is not None and not isinstance(card[key], dict):
            raise ArtifactError(f"{path}: field {key!r} must be a JSON object, got {type(card[key]).__name__}")
    if card["version"] != version_dir.name or card["name"] != version_dir.parent.name:
        raise ArtifactError(
            f"{path}: card says {card['name']}/{card['version']}, "
            f"directory is {version_dir.parent.name}/{version_dir.name}"
        )
    if Path(card["model_file"]).name != card["model_file"]:
        raise ArtifactError(f"{path}: 'model_file' must be a plain file name, got {card['model_file']!r}")
    path_under(root, version_dir.parent.name, version_dir.name, card["model_file"])
    if not (version_dir / card["model_file"]).is_file():
        raise ArtifactError(f"{path}: model file {card['model_file']!r} missing")
    return card


def _valid_cards(name_dir: Path, strict: bool = True, refused: list[str] | None = None) -> list[dict]:
    """Cards of the valid versions, highest first. A version that points out of the root raises
    (strict: an attack, not damage, so never fall back to an older version silently) or is logged.
    ``refused`` collects why each invalid version was skipped (its card's path and problem)."""
    cards = []
    for _, vdir in _version_dirs(name_dir):
        try:
            cards.append(_read_card(vdir))
        except ArtifactUnsafeError as exc:
            if strict:
                raise
            logger.warning("skipping %s", exc)
        except ArtifactError as exc:
            if refused is not None:
                refused.append(str(exc))
            continue
    return cards


def save(
    model: Any,
    name: str,
    root: str | os.PathLike | None = None,
    *,
    dataset: dict | None = None,
    params: dict | None = None,
    metrics: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """Write a new version of artifact ``name`` (``models.store.serialize``: arrays + JSON); return its directory.

    dataset: ``{"id": ..., "checksum": ...}`` of the training data. params: defaults to
    ``model.get_params(deep=False)`` when the model has it. metrics: held-out scores.
    """
    if params is None and hasattr(model, "get_params"):
        params = model.get_params(deep=False)
    return save_file(
        lambda path: serialize.dump(model, path), name, root, model_file=MODEL_FILE, model_format=serialize.FORMAT,
        model_class=f"{type(model).__module__}.{type(model).__qualname__}",
        dataset=dataset, params=params, metrics=metrics, extra=extra,
    )


def save_file(
    write: Callable[[Path], Any],
    name: str,
    root: str | os.PathLike | None = None,
    *,
    model_file: str = MODEL_FILE,
    model_format: str = "",
    model_class: str = "",
    dataset: dict | None = None,
    params: dict | None = None,
    metrics: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """Write a new version ``<root>/<name>/vNNNN`` whose model file ``write(path)`` creates.

    The one place versions are allocated, for pickled models and plain-array files (the body model)
    alike. The version is one more than the highest existing ``vNNNN`` directory (valid or not), so
    nothing is ever overwritten; a concurrent writer that wins the rename pushes us to the next number.
    """
    _check_name(name)
    if dataset is not None and not isinstance(dataset, dict):
        raise TypeError(f"dataset: expected a dict with 'id' and 'checksum', got {type(dataset).__name__}")
    if Path(model_file).name != model_file:
        raise ValueError(f"model_file {model_file!r}: expected a plain file name")
    root = resolve_root(root)
    root.mkdir(parents=True, exist_ok=True)
    name_dir = path_under(root, name)
    name_dir.mkdir(exist_ok=True)
    path_under(root, name)  # not swapped for a symlink meanwhile
    _remove_stale_temps(name_dir)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=name_dir))
    try:
        set_default_mode(tmp)          # published as the version folder: the umask's mode, not mkdtemp's 0700
        write(tmp / model_file)
        card = {
            "format": CARD_FORMAT,
            "name": name,
            "version": None,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "model_class": model_class,
            "model_file": model_file,
            "model_format": model_format,
            "sha256": sha256_file(tmp / model_file),
            "dataset": {
                "id": None if dataset is None else _jsonable(dataset.get("id")),
                "checksum": None if dataset is None else _jsonable(dataset.get("checksum")),
            },
            "params": _jsonable(params or {}),
            "metrics": _jsonable(metrics or {}),
            "extra": _jsonable(extra or {}),
            "libraries": library_versions(),
        }
        for _attempt in range(1000):
            existing = _version_dirs(name_dir)
            version = _format_version(existing[0][0] + 1 if existing else 1)
            card["version"] = version
            write_json_atomic(tmp / CARD_FILE, card)
            try:
                os.rename(tmp, name_dir / version)  # atomic; fails if a non-empty target exists
            except OSError:
                if (name_dir / version).exists():
                    continue  # lost a race: take the next number
                raise
            return name_dir / version
        raise ArtifactError(f"{name_dir}: could not allocate a new version")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


#: A save's temp folder untouched this long belongs to a killed save (a save writes for seconds).
STALE_TEMP_SECONDS = 6 * 3600


def _remove_stale_temps(name_dir: Path) -> None:
    """Delete ``.tmp-*`` folders a killed save left (each can hold a 290 MB forest); only real folders
    (never through a symlink) not modified for ``STALE_TEMP_SECONDS``, so a concurrent save keeps its own."""
    import time

    now = time.time()
    for p in name_dir.glob(".tmp-*"):
        try:
            st = p.lstat()
        except OSError:
            continue
        if stat.S_ISDIR(st.st_mode) and now - st.st_mtime > STALE_TEMP_SECONDS:
            shutil.rmtree(p, ignore_errors=True)


def _find_version_dir(name: str, version: str | int, root: Path) -> Path:
    name_dir = path_under(root, name)
    if version == "latest":
        refused: list[str] = []
        cards = _valid_cards(name_dir, refused=refused)
        if not cards:
            # the newest version's refusal names the file and the field: "no valid version" alone does not
            why = f" (newest: {refused[0]})" if refused else ""
            raise ArtifactNotFoundError(f"{name_dir}: no valid version of artifact {name!r}{why}")
        return name_dir / cards[0]["version"]
    vdir = name_dir / _parse_version(version)
    if not vdir.is_dir():
        raise ArtifactNotFoundError(f"{vdir}: no such artifact version")
    return path_under(root, name, vdir.name)


def parse_ref(ref: str, version: str | int = "latest") -> tuple[str, str | int, str | None]:
    """``"name[:version][@sha256]"`` -> ``(name, version, sha256 or None)``; ``version`` is the default.

    ``parts_rf``, ``parts_rf:v0003``, ``parts_rf:3``, ``parts_rf@<64 hex>``, ``parts_rf:v0003@<64 hex>``.
    """
    if not isinstance(ref, str):
        raise ArtifactError(f"artifact reference {ref!r}: expected 'name[:version][@sha256]'")
    text, _, sha = ref.partition("@")
    name, sep, ver = text.partition(":")
    check_name(name)
    if sep:
        version = _parse_version(ver) if ver != "latest" else "latest"
    if sha and not _SHA_RE.match(sha):
        raise ArtifactError(f"artifact reference {ref!r}: the pin after '@' must be 64 lower-case hex digits (sha256)")
    return name, version, sha or None


def locate(name: str, version: str | int = "latest", root: str | os.PathLike | None = None, *,
           sha256: str | None = None) -> tuple[Path, dict]:
    """``(model file path, card)`` of a version whose model file matches its card's sha256.

    ``name`` may be a reference ``name[:version][@sha256]`` (see ``parse_ref``). With a pin (``sha256``
    or ``@...``) the file must also hash to it: the card is then not trusted at all. For artifacts the
    caller reads itself (the body model's ``.npz``).
    """
    name, version, pin = parse_ref(name, version)
    pin = sha256 or pin
    if pin is not None and not _SHA_RE.match(pin):
        raise ArtifactError(f"sha256 pin {pin!r}: expected 64 lower-case hex digits")
    root = resolve_root(root)
    vdir = _find_version_dir(name, version, root)
    card = _read_card(vdir)
    model_path = path_under(root, name, vdir.name, card["model_file"])
    actual = sha256_file(model_path)
    if pin is not None and actual != pin:
        raise ArtifactUnsafeError(f"{model_path}: sha256 {actual} is not the pinned {pin}; refusing to read it")
    if actual != card["sha256"]:
        raise ArtifactIntegrityError(
            f"{model_path}: sha256 mismatch: expected {card['sha256']}, actual {actual}; refusing to read it"
        )
    return model_path, card


def load(name: str, version: str | int = "latest", root: str | os.PathLike | None = None, *,
         sha256: str | None = None, runtime: bool = False) -> tuple[Any, dict]:
    """Return ``(model, card)``, rebuilt from arrays + JSON after the sha256 check; never unpickles.

    name: an artifact name or reference ``name[:version][@sha256]``. version: ``"latest"`` (highest
    version whose card is valid), an integer, or ``"vNNNN"``. sha256: pin the model file's hash.
    runtime: the predict-only objects of ``models.estimators.predictors`` (inference: no scikit-learn import)
    instead of the scikit-learn estimators (training, ``check_estimator``); ``serialize.load`` says how.
    Raises ArtifactIntegrityError on hash mismatch, ArtifactUnsafeError for a path out of the root or a
    pin mismatch, ArtifactFormatError for a file that is not a safe model file (e.g. an old pickle);
    warns with LibraryVersionWarning when numpy / scipy / scikit-learn differ from those in the card (numpy alone
    with ``runtime`` or for plain data such as ``pose_runtime``: all they compute with).
    """
    model_path, card = locate(name, version, root, sha256=sha256)
    vdir = model_path.parent
    card_path = vdir / CARD_FILE
    if card["model_file"].endswith((".joblib", ".pkl", ".pickle")):
        raise ArtifactFormatError(
            f"{card_path}: field 'model_file' is {card['model_file']!r}, a pickle, expected a .npz model file; "
            "pickles are never loaded because loading one runs code: retrain with `hullforge train` (and "
            "`hullforge evaluate` for pose_runtime)")
    if not card["model_file"].endswith(".npz"):
        raise ArtifactFormatError(f"{card_path}: field 'model_file' is {card['model_file']!r}, expected a .npz "
                                  "model file")
    if card.get("model_format") not in serialize.FORMATS:
        raise ArtifactFormatError(f"{card_path}: field 'model_format' is {checks.brief(card.get('model_format'))}, "
                                  f"expected one of {list(serialize.FORMATS)}")
    recorded = card.get("libraries") or {}
    if runtime or str(card.get("model_class")).startswith("builtins."):
        # predict-only objects and plain data compute with numpy alone
        import numpy

        libs: tuple[str, ...] = ("numpy",)
        current = {"numpy": numpy.__version__}
    else:
        libs, current = _CHECKED_LIBS, library_versions()
    diffs = [
        f"{lib} {recorded.get(lib)} (artifact) vs {current[lib]} (running)"
        for lib in libs
        if recorded.get(lib) != current[lib]
    ]
    if diffs:
        warnings.warn(
            LibraryVersionWarning(f"{vdir}: library versions differ: " + "; ".join(diffs)), stacklevel=2
        )
    try:
        model = serialize.load(model_path, runtime=runtime)
    except serialize.SerializationError as exc:
        raise ArtifactFormatError(str(exc)) from None
    actual = _file_format(model_path)
    if actual != card["model_format"]:
        raise ArtifactFormatError(f"{card_path}: field 'model_format' is {card['model_format']!r}, but "
                                  f"{model_path.name} is {actual!r} (a model file under another card?); refusing it")
    _check_model(model, card, model_path)
    return model, card


def _file_format(model_path: Path) -> str:
    """The format a model file says it is (its state's ``format``); read after ``serialize.load``
    accepted the file, so its sizes and its JSON are already known good."""
    import numpy as np

    with np.load(model_path, allow_pickle=False) as npz:
        return json.loads(npz[serialize.STATE_MEMBER].tobytes().decode("utf-8"))["format"]


def _same_public_class(public: str, claimed: str) -> bool:
    """Whether a card's ``model_class``, the defining module's path (``sklearn.preprocessing._data.StandardScaler``),
    names the trusted public path a predict-only object stands for (``sklearn.preprocessing.StandardScaler``)."""
    return (public in serialize.TRUSTED and claimed.split(".")[0] == public.split(".")[0]
            and claimed.rpartition(".")[2] == public.rpartition(".")[2])


def _check_model(model: Any, card: dict, model_path: Path) -> None:
    """ArtifactFormatError unless the model's class is the card's ``model_class`` and the class and
    ``kind`` the artifact's name implies (``EXPECTED_CLASS``, ``EXPECTED_KIND``), and the card's
    ``params.kind`` agrees: a model file moved under another name or card is refused, not used as one."""
    name = card["name"]
    card_path = model_path.parent / CARD_FILE
    got = serialize.stored_name(model)
    claimed = card.get("model_class")
    if not isinstance(claimed, str) or not claimed:
        raise ArtifactFormatError(f"{card_path}: field 'model_class' is {claimed!r}, expected the dotted class of "
                                  f"the model ({got} in {model_path.name})")
    if got != serialize.current_name(claimed) and not _same_public_class(got, claimed):
        raise ArtifactFormatError(f"{model_path}: holds a {got}, its card says {claimed!r} (another "
                                  "artifact's model file?); refusing it")
    for key, want in EXPECTED_CLASS.items():
        if name == key or (key.endswith("_") and name.startswith(key)):
            if got != want:
                raise ArtifactFormatError(f"{model_path}: holds a {got}; an artifact named {name!r} must hold a "
                                          f"{want}")
            break
    kind = getattr(model, "kind", None) if not isinstance(model, dict) else None
    if name in EXPECTED_KIND and kind != EXPECTED_KIND[name]:
        raise ArtifactFormatError(f"{model_path}: field 'kind' is {checks.brief(kind)}; an artifact named {name!r} "
                                  f"holds kind {EXPECTED_KIND[name]!r}")
    params = card.get("params") or {}
    if "kind" in params and kind is not None and params["kind"] != kind:
        raise ArtifactFormatError(f"{card_path}: field 'params.kind' is {params['kind']!r}, the model in "
                                  f"{model_path.name} has kind {kind!r}")


def list_artifacts(root: str | os.PathLike | None = None) -> list[dict]:
    """Every valid version under ``root``, sorted by name then version.

    Each item: ``{"name", "version", "created", "metrics", "dataset_id", "path"}``.
    """
    root = resolve_root(root)
    if not root.is_dir():
        return []
    rows = []
    for name_dir in sorted(p for p in root.iterdir() if p.is_dir() and _is_name(p.name)):
        for card in reversed(_valid_cards(name_dir, strict=False)):
            rows.append(
                {
                    "name": card["name"],
                    "version": card["version"],
                    "created": card.get("created"),
                    "metrics": card.get("metrics", {}),
                    "dataset_id": (card.get("dataset") or {}).get("id"),
                    "path": str(name_dir / card["version"]),
                }
            )
    return rows
