"""Model bundles: chosen artifact versions with their cards in one tar, verified and extracted safely.

Why a tar of the store's own layout (``<name>/<version>/{card.json, model file}`` plus a manifest): the
receiving machine gets exactly the folders ``models.store.artifacts`` reads, so ``PoseEstimator.load`` works on
the unpacked root with only the runtime dependencies, and versions keep their numbers (``pose_runtime``'s
card names the model versions it was calibrated with).

Unpacking trusts nothing in the file: members are read one by one with our own path construction (never
``extractall``), so only regular files under ``<valid name>/<vNNNN>/<file>`` are accepted; absolute paths,
``..``, links, devices and anything not listed in the manifest are refused before anything is written. Each
file's sha256 must match the manifest and each model file the sha256 of its card.

Bounded before anything is written: only plain members (tar types '0' / NUL, no GNU sparse maps, no PAX
size or sparse records), each member's size equal to the manifest's ``bytes`` for it (bundles packed
without sizes: bounded by the bundle file itself, since a plain member's data is in the file), and at
most :data:`MAX_TOTAL_BYTES` in all; so disk written <= the declared total.

All or nothing, also under SIGKILL: the whole bundle is staged in ``<root>/.unpack-*`` (locked by the
running unpack) and verified; then a commit record is written in the staging folder (one atomic
rename) and the versions are renamed into place. A run that finds an unlocked staging folder (its unpack
died) completes it if it has the record, else deletes it (:func:`recover`; every unpack runs it first),
so after any kill the next run leaves either every version of the bundle or none (a version already
present with the same bytes is kept; one with other bytes is a conflict, refused). Pickled (legacy)
artifacts are never packed. The manifest's hashes detect damage in transit, not a forged bundle: pass
``sha256=`` (``--sha256``) with the hash ``pack`` printed, obtained over a trusted channel.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import shutil
import tarfile
import tempfile
from pathlib import Path

from models.errors import HullforgeError
from models.offline.folder_lock import FolderLockedError, folder_lock
from models.store import artifacts
from models.store.files import DuplicateKeyError, check_outputs, sha256_file, unique_keys, write_json_atomic

__all__ = ["BundleError", "MANIFEST", "FORMAT", "MAX_TOTAL_BYTES", "pack", "unpack", "read_manifest", "recover"]

logger = logging.getLogger(__name__)
MANIFEST = "hullforge-bundle.json"
FORMAT = "hullforge-bundle/1"
_CHUNK = 1 << 20
_MAX_MANIFEST = 16 << 20
#: Cap on the bytes one bundle may unpack (the members' sizes summed): far above any model set.
MAX_TOTAL_BYTES = 64 << 30
_STAGE = ".unpack-"
_COMMIT = "commit.json"
#: PAX records a packed member may carry (names, owners, times); "size" and GNU.sparse.* change what is
#: read or written and are refused.
_PAX_OK = frozenset({"path", "uid", "gid", "uname", "gname", "mtime", "atime", "ctime", "comment", "hdrcharset"})


class BundleError(HullforgeError):
    """A bundle is malformed, unsafe, damaged, or conflicts with the target root."""


def _latest_refs(root: Path) -> list[str]:
    latest = {}
    for row in artifacts.list_artifacts(root):
        latest[row["name"]] = row["version"]        # rows are sorted by version: the last one wins
    return [f"{n}:{v}" for n, v in sorted(latest.items())]


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.mtime, info.type = size, 0o644, 0, tarfile.REGTYPE
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def pack(out: str | os.PathLike, refs=None, root=None) -> dict:
    """Write the artifact versions ``refs`` (``name[:version][@sha256]``; default: the latest version of
    every artifact under ``root``) into the tar ``out``; return ``{"path", "sha256", "artifacts"}``.

    Each version is verified first (card, sha256, path inside the root). Same versions -> same bytes.
    """
    root = artifacts.resolve_root(root)
    refs = list(refs) if refs else _latest_refs(root)
    if not refs:
        raise BundleError(f"{root}: no artifacts to pack")
    entries, seen = [], set()
    for ref in refs:
        model_path, card = artifacts.locate(ref, root=root)
        key = (card["name"], card["version"])
        if key in seen:
            continue
        seen.add(key)
        if model_path.suffix != ".npz":
            raise BundleError(f"{model_path}: a pickled (legacy) artifact is never packed; retrain it")
        card_path = model_path.parent / artifacts.CARD_FILE
        paths = {artifacts.CARD_FILE: card_path, card["model_file"]: model_path}
        entries.append({"name": card["name"], "version": card["version"],
                        "files": {artifacts.CARD_FILE: sha256_file(card_path), card["model_file"]: card["sha256"]},
                        "bytes": {f: p.stat().st_size for f, p in paths.items()}, "_paths": paths})
    manifest = {"format": FORMAT,
                "artifacts": [{k: v for k, v in e.items() if not k.startswith("_")} for e in entries]}
    out = Path(out)
    try:                      # `pack artifacts/x/v0001/model.npz` would replace the artifact with the bundle
        check_outputs({"bundle": out}, [p for e in entries for p in e["_paths"].values()])
    except ValueError as exc:
        raise BundleError(str(exc)) from None
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())          # mkstemp's 0600: a bundle is a file to hand over
        with os.fdopen(fd, "wb") as fh, tarfile.open(fileobj=fh, mode="w", format=tarfile.PAX_FORMAT) as tf:
            data = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
            tf.addfile(_tarinfo(MANIFEST, len(data)), io.BytesIO(data))
            for e in entries:
                for fname, path in sorted(e["_paths"].items()):
                    with open(path, "rb") as src:
                        size = os.fstat(src.fileno()).st_size
                        if size != e["bytes"][fname]:
                            raise BundleError(f"{path}: changed while packing ({size} bytes, was "
                                              f"{e['bytes'][fname]})")
                        tf.addfile(_tarinfo(f"{e['name']}/{e['version']}/{fname}", size), src)
            tf.close()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    digest = sha256_file(out)
    logger.info("packed %d artifact versions into %s (sha256 %s)", len(entries), out, digest)
    return {"path": str(out), "sha256": digest, "artifacts": manifest["artifacts"]}


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _member_parts(m: tarfile.TarInfo, where: Path) -> tuple[str, ...]:
    """The validated path parts of a member; BundleError for anything we would not write."""
    name = m.name
    kinds = {tarfile.SYMTYPE: "a symbolic link", tarfile.LNKTYPE: "a hard link", tarfile.CHRTYPE: "a device",
             tarfile.BLKTYPE: "a device", tarfile.FIFOTYPE: "a FIFO", tarfile.DIRTYPE: "a directory",
             tarfile.GNUTYPE_SPARSE: "a sparse file", tarfile.CONTTYPE: "a contiguous file"}
    if m.type not in (tarfile.REGTYPE, tarfile.AREGTYPE):
        raise BundleError(f"{where}: member {name!r} is {kinds.get(m.type, f'of type {m.type!r}')}; "
                          "only regular files are unpacked")
    extra = sorted(k for k in m.pax_headers if k not in _PAX_OK)
    if getattr(m, "sparse", None) is not None or extra:
        raise BundleError(f"{where}: member {name!r} is not a plain file (PAX record(s) "
                          f"{extra or ['GNU.sparse']}); only plain regular files are unpacked")
    if name.startswith("/") or "\\" in name or "\x00" in name:
        raise BundleError(f"{where}: member {name!r} has an absolute or non-portable path")
    parts = tuple(name.split("/"))
    if any(p in ("", ".", "..") for p in parts):
        raise BundleError(f"{where}: member {name!r}: empty, '.' or '..' path component")
    if parts == (MANIFEST,):
        return parts
    if len(parts) != 3:
        raise BundleError(f"{where}: member {name!r}: expected NAME/vNNNN/FILE or {MANIFEST}")
    try:
        artifacts.check_name(parts[0])
        if artifacts._VERSION_RE.match(parts[1]) is None:
            raise ValueError(f"version {parts[1]!r}: expected vNNNN")
        artifacts.check_name(parts[2], "file name")
    except ValueError as exc:
        raise BundleError(f"{where}: member {name!r}: {exc}") from None
    return parts


def read_manifest(tf: tarfile.TarFile, where: Path) -> dict:
    """The validated manifest of an open bundle."""
    try:
        found = [m for m in tf.getmembers() if m.name == MANIFEST]
    except tarfile.TarError as exc:
        raise BundleError(f"{where}: damaged tar ({exc})") from None
    if not found:
        raise BundleError(f"{where}: no {MANIFEST}: not a hullforge model bundle")
    if len(found) > 1:      # tarfile would use the last one, a reader listing the tar sees the first
        raise BundleError(f"{where}: member {MANIFEST!r} appears {len(found)} times; expected once")
    m = found[0]
    _member_parts(m, where)
    if m.size > _MAX_MANIFEST:
        raise BundleError(f"{where}: {MANIFEST} is {m.size} bytes")
    try:
        manifest = json.loads(tf.extractfile(m).read().decode("utf-8"), object_pairs_hook=unique_keys)
    except DuplicateKeyError as exc:
        raise BundleError(f"{where}: {MANIFEST}: field {exc.args[0]!r} appears twice in one object") from None
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise BundleError(f"{where}: {MANIFEST} is not JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise BundleError(f"{where}: {MANIFEST}: field 'format' must be {FORMAT!r}")
    arts = manifest.get("artifacts")
    if not isinstance(arts, list) or not arts:
        raise BundleError(f"{where}: {MANIFEST}: field 'artifacts' must be a non-empty list")
    for a in arts:
        ok = (isinstance(a, dict) and isinstance(a.get("name"), str) and isinstance(a.get("version"), str)
              and isinstance(a.get("files"), dict) and artifacts.CARD_FILE in a["files"]
              and all(isinstance(k, str) and isinstance(v, str) and artifacts._SHA_RE.match(v)
                      for k, v in a["files"].items()))
        if not ok:
            raise BundleError(f"{where}: {MANIFEST}: bad artifact entry {str(a)[:120]!r} (expected name, version, "
                              "files: {file: sha256})")
        sizes = a.get("bytes")
        if sizes is not None and not (isinstance(sizes, dict) and set(sizes) <= set(a["files"]) and all(
                type(v) is int and 0 <= v <= MAX_TOTAL_BYTES for v in sizes.values())):
            raise BundleError(f"{where}: {MANIFEST}: {a['name']}/{a['version']}: field 'bytes' must map its "
                              f"files to sizes in [0, {MAX_TOTAL_BYTES}]")
    return manifest



def _copy_member(tf, m, dest: Path) -> str:
    """Stream a member to a new file ``dest`` (never overwriting); return its sha256."""
    h = hashlib.sha256()
    src = tf.extractfile(m)
    with open(dest, "xb") as out:
        for chunk in iter(lambda: src.read(_CHUNK), b""):
            h.update(chunk)
            out.write(chunk)
        out.flush()
        os.fsync(out.fileno())
    return h.hexdigest()


def _same_version(a: Path, b: Path) -> bool:
    names = sorted(p.name for p in a.iterdir())
    return (names == sorted(p.name for p in b.iterdir())
            and all((b / n).is_file() and not (b / n).is_symlink() and sha256_file(a / n) == sha256_file(b / n)
                    for n in names))


def _check_members(tf: tarfile.TarFile, bundle: Path, manifest: dict) -> list[tuple[tarfile.TarInfo, tuple, str]]:
    """Every member validated before anything is written: (member, path parts, expected sha256)."""
    expected, sizes = {}, {}
    for a in manifest["artifacts"]:
        for fname, digest in a["files"].items():
            key = f"{a['name']}/{a['version']}/{fname}"
            _member_parts(_tarinfo(key, 0), bundle)      # the manifest's names obey the same rules
            if key in expected:
                raise BundleError(f"{bundle}: {MANIFEST} lists {key!r} twice")
            expected[key] = digest
            if a.get("bytes") is not None:
                sizes[key] = a["bytes"][fname]
    for k in tf.pax_headers:                      # global PAX records apply to every member
        if k not in _PAX_OK:
            raise BundleError(f"{bundle}: global PAX record {k!r}; only plain regular files are unpacked")
    try:
        members = tf.getmembers()
    except tarfile.TarError as exc:
        raise BundleError(f"{bundle}: damaged tar ({exc})") from None
    file_size = bundle.stat().st_size
    out, seen, total = [], set(), 0
    for m in members:
        parts = _member_parts(m, bundle)
        if parts == (MANIFEST,):
            continue
        if m.name in seen:
            raise BundleError(f"{bundle}: member {m.name!r} appears twice")
        if m.name not in expected:
            raise BundleError(f"{bundle}: member {m.name!r} is not listed in {MANIFEST}")
        seen.add(m.name)
        if m.name in sizes and m.size != sizes[m.name]:
            raise BundleError(f"{bundle}: member {m.name!r} is {m.size} bytes, {MANIFEST} says {sizes[m.name]}")
        if m.offset_data + m.size > file_size:
            raise BundleError(f"{bundle}: member {m.name!r} declares {m.size} bytes, more than the bundle holds "
                              "(truncated?)")
        total += m.size
        if total > MAX_TOTAL_BYTES:
            raise BundleError(f"{bundle}: members hold more than {MAX_TOTAL_BYTES} bytes in all")
        out.append((m, parts, expected[m.name]))
    missing = sorted(set(expected) - seen)
    if missing:
        raise BundleError(f"{bundle}: listed in {MANIFEST} but missing: {missing[:5]}")
    return out


def recover(root) -> list[str]:
    """Finish what killed unpacks left under ``root``: a staging folder whose unpack is gone (its lock is
    free) is completed if it holds the commit record, else deleted. Returns what was done, one line each.
    Staging folders of running unpacks (locked) are left alone."""
    root = Path(root)
    done = []
    for stage in sorted(root.glob(_STAGE + "*")):
        try:
            if stage.is_symlink() or not stage.is_dir():
                continue
            with folder_lock(stage, "models unpack recovery"):
                rows = _read_commit(stage)
                if rows is not None:
                    _publish(root, stage, rows)
                    done.append(f"{stage}: completed ({len(rows)} version(s))")
                else:
                    done.append(f"{stage}: removed (its unpack died before committing)")
                shutil.rmtree(stage, ignore_errors=True)
        except FolderLockedError:
            continue                                      # a running unpack
        except (BundleError, OSError) as exc:     # e.g. a conflicting version appeared: kept for a person
            if not isinstance(exc, FileNotFoundError):    # (not found: another recovery took it)
                logger.warning("%s: a killed unpack cannot be completed (%s); left in place", stage, exc)
    for line in done:
        logger.warning("%s", line)
    return done


def _read_commit(stage: Path) -> list[dict] | None:
    try:
        rows = json.loads((stage / _COMMIT).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:      # written atomically: damage means another writer; roll back
        logger.warning("%s: unreadable commit record (%s); rolling back", stage, exc)
        return None
    ok = isinstance(rows, list) and all(
        isinstance(r, dict) and isinstance(r.get("name"), str) and isinstance(r.get("version"), str)
        and artifacts._is_name(r["name"]) and artifacts._VERSION_RE.match(r["version"]) for r in rows)
    return rows if ok else None


def _publish(root: Path, stage: Path, rows: list[dict], moved: list | None = None) -> None:
    """Rename each committed version from the staging folder into place (those already moved are done);
    ``moved`` collects (staged, published) pairs of this call."""
    for r in rows:
        src = stage / r["name"] / r["version"]
        if not src.is_dir():
            continue                      # moved before the kill
        dst = artifacts.path_under(root, r["name"], r["version"])
        dst.parent.mkdir(exist_ok=True)
        artifacts.path_under(root, r["name"])
        if dst.exists() or dst.is_symlink():
            if dst.is_symlink() or not dst.is_dir() or not _same_version(src, dst):
                raise BundleError(f"{dst} appeared with other content while unpacking; the staged copy is "
                                  f"left in {stage}")
            continue
        os.rename(src, dst)               # fails if it appeared meanwhile
        if moved is not None:
            moved.append((src, dst))
    _fsync_dir(root)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def unpack(bundle: str | os.PathLike, root=None, *, sha256: str | None = None) -> list[dict]:
    """Verify ``bundle`` and add its artifact versions under ``root``; return one row per version
    (``{"name", "version", "status": "added" | "present"}``). Nothing is written unless all verify, and
    a killed unpack leaves all or nothing once the next one has run (module docstring)."""
    bundle = Path(bundle)
    root = artifacts.resolve_root(root)
    if sha256 is not None:
        if not artifacts._SHA_RE.match(sha256):
            raise BundleError(f"--sha256 {sha256!r}: expected 64 lower-case hex digits")
        actual = sha256_file(bundle)
        if actual != sha256:
            raise BundleError(f"{bundle}: sha256 {actual} is not the expected {sha256}; refusing to open it")
    try:
        tf = tarfile.open(bundle, mode="r:")
    except (tarfile.TarError, OSError) as exc:
        raise BundleError(f"{bundle}: not a readable tar ({exc})") from None
    with tf:
        manifest = read_manifest(tf, bundle)
        members = _check_members(tf, bundle, manifest)
        root.mkdir(parents=True, exist_ok=True)
        recover(root)
        tmp = Path(tempfile.mkdtemp(prefix=_STAGE, dir=root))
        try:
            with folder_lock(tmp, "models unpack"):
                return _stage_and_publish(tf, bundle, root, tmp, manifest, members)
        finally:
            if not (tmp / _COMMIT).exists():      # committed but interrupted: the next run completes it
                shutil.rmtree(tmp, ignore_errors=True)


def _stage_and_publish(tf, bundle: Path, root: Path, tmp: Path, manifest: dict, members) -> list[dict]:
    for m, parts, digest in members:
        dest = tmp.joinpath(*parts)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            got = _copy_member(tf, m, dest)
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise BundleError(f"{bundle}: member {m.name!r} unreadable ({exc})") from None
        if got != digest:
            raise BundleError(f"{bundle}: member {m.name!r}: sha256 {got}, manifest says {digest}")
    rows = []
    for a in manifest["artifacts"]:
        vdir = tmp / a["name"] / a["version"]
        try:
            card = artifacts._read_card(vdir)
        except artifacts.ArtifactError as exc:
            raise BundleError(f"{bundle}: {a['name']}/{a['version']}: {exc}") from None
        if card["model_file"] not in a["files"] or set(a["files"]) != {artifacts.CARD_FILE, card["model_file"]}:
            raise BundleError(f"{bundle}: {a['name']}/{a['version']}: files {sorted(a['files'])} do not match "
                              f"the card's model file {card['model_file']!r}")
        if a["files"][card["model_file"]] != card["sha256"]:
            raise BundleError(f"{bundle}: {a['name']}/{a['version']}/{card['model_file']}: sha256 differs from "
                              "its card's")
        if not card["model_file"].endswith(".npz"):
            raise BundleError(f"{bundle}: {a['name']}/{a['version']}: {card['model_file']!r} is not an .npz "
                              "model file; pickles are never unpacked")
        target = artifacts.path_under(root, a["name"], a["version"])
        status = "added"
        if target.exists() or target.is_symlink():
            if target.is_symlink() or not target.is_dir() or not _same_version(vdir, target):
                raise BundleError(f"{target} already exists with other content; nothing was unpacked "
                                  "(move it away or unpack into another --artifacts root)")
            status = "present"
        artifacts.path_under(root, a["name"])
        rows.append({"name": a["name"], "version": a["version"], "status": status})
    added = [{"name": r["name"], "version": r["version"]} for r in rows if r["status"] == "added"]
    _fsync_dir(tmp)
    write_json_atomic(tmp / _COMMIT, added)      # the commit point: from here a killed run is completed
    moved: list = []
    try:
        _publish(root, tmp, added, moved)
    except (OSError, BundleError) as exc:
        for src, dst in reversed(moved):          # all or nothing
            os.rename(dst, src)
        (tmp / _COMMIT).unlink()
        raise BundleError(f"{bundle}: could not move the versions into {root} ({exc}); nothing was "
                          "unpacked") from None
    (tmp / _COMMIT).unlink()
    return rows
