"""Shape contexts of version-2 shards, computed from what a shard holds and cached per shard.

Caches are derived data and never trusted: an entry's digest covers the shard's sha256, its descriptor
settings and the row selection (:func:`cache_binding`), and random rows of every frame are recomputed
on each read (:func:`check_cached_rows`); one that differs is recomputed and rewritten. Kept apart from
``dataset_format`` (the on-disk layout and verified reads) because it is a derived view of a shard, not
part of its format.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np

from models.offline.dataset_format import (
    CACHE_DIR,
    DatasetError,
    _attr,
    _frame_shape_context,
    descriptor_config,
    open_shard,
    read,
    sample_dims,
)
from models.store.files import write_bytes_atomic
from models.store.names import UnsafeNameError, path_under

log = logging.getLogger(__name__)

__all__ = ["CACHE_CHECK_ROWS", "CACHE_FORMAT", "CACHE_SUFFIX", "cache_binding", "cache_path", "check_cached_rows",
           "check_caches", "compute_shape_contexts", "read_cached_array", "shape_contexts", "write_cached_array"]


def _frame_centres(h: h5py.File, f: int, off, origin, vs: float) -> np.ndarray:
    """(n, 3) float64 voxel centres of frame ``f``, metres (one frame's voxels read at a time)."""
    ijk = read(h, "voxels/ijk", slice(int(off[f]), int(off[f + 1])))
    return origin[f] + (ijk.astype(np.float64) + 0.5) * vs


def _frame_inputs(h) -> tuple:
    """What recomputing a version-2 shard's shape contexts needs: (descriptor config, voxel offsets, grid
    origins, roots, orientations, sample indices, voxel size)."""
    return (descriptor_config(h), read(h, "frames/voxel_offset"), read(h, "frames/grid_origin").astype(np.float64),
            read(h, "frames/root"), read(h, "frames/orientation"), read(h, "samples/index"),
            float(h.attrs["voxel_size"]))


def compute_shape_contexts(h: h5py.File) -> np.ndarray:
    """(F, S, D) float16 shape contexts of a version-2 shard, from its voxels, samples, root and yaw."""
    cfg, off, origin, root, ori, index, vs = _frame_inputs(h)
    out = np.empty(index.shape + (cfg.sc_dim,), dtype=np.float16)
    for f in range(len(index)):
        out[f] = _frame_shape_context(cfg, _frame_centres(h, f, off, origin, vs), index[f], root[f], ori[f])
    return out


def cache_path(root: Path, task: Mapping, h: h5py.File) -> Path:
    """The cache file of a shard; DatasetError if the cache folder leads out of the dataset (a symlink)."""
    key = hashlib.sha256(_attr(h, "descriptors").encode()).hexdigest()[:16]
    try:
        path_under(root, CACHE_DIR, "shape_context", f"{task['sha256']}-{key}{CACHE_SUFFIX}")
    except UnsafeNameError as exc:
        raise DatasetError(f"shape-context cache: {exc}; remove the link (the cache is rebuilt)") from None
    return Path(root) / CACHE_DIR / "shape_context" / f"{task['sha256']}-{key}{CACHE_SUFFIX}"


#: Cache files: ``.npy`` compressed by zstd level 1 (3x faster to write and read than gzip level 1 on
#: shape-context rows, and smaller: a cold ``make train`` writes one per shard), in front the sha256 of
#: what the entry is of (:func:`cache_binding`) and the compressed bytes. A rows entry holds the row
#: selection after the rows. Older ``.npy.gz`` caches are not read (rebuilt once; delete them).
CACHE_SUFFIX = ".npy.zst"


CACHE_FORMAT = "hullforge-sc-cache/2"


#: Rows per frame of a cached entry recomputed bit for bit each time it is read, drawn from os.urandom so
#: whoever writes the cache cannot know which (~5 % of computing the frame: the pair-distance scale is
#: shared). The sha256 in front only catches damage: anyone who writes a cache can recompute it.
CACHE_CHECK_ROWS = 16


def cache_binding(task: Mapping, h: h5py.File, sel: np.ndarray | None = None) -> bytes:
    """What a cache entry is of: the shard's verified sha256, its descriptor settings, the row selection."""
    rows = "" if sel is None else hashlib.sha256(np.ascontiguousarray(sel, np.int64).tobytes()).hexdigest()
    return "\n".join((CACHE_FORMAT, str(task["sha256"]), str(_attr(h, "descriptors")), rows)).encode()


def _read_cache(path: Path, max_bytes: int) -> tuple[bytes, np.ndarray, np.ndarray | None] | None:
    """(sha256 of the binding and payload as stored, array, selection or None); None if unreadable."""
    import zstandard

    try:
        blob = path.read_bytes()
    except OSError:
        return None
    digest, payload = blob[:32], blob[32:]
    try:
        bio = io.BytesIO(zstandard.ZstdDecompressor().decompress(payload, max_output_size=max_bytes))
        a = np.load(bio, allow_pickle=False)
        sel = np.load(bio, allow_pickle=False) if bio.tell() < len(bio.getbuffer()) else None
    except (OSError, ValueError, EOFError, zstandard.ZstdError) as exc:
        log.warning("%s: cache unreadable (%s); recomputing", path, exc)
        return None
    return digest, payload, a, sel


def read_cached_array(path: Path, shape: tuple, bind: bytes = b"", sel: np.ndarray | None = None
                      ) -> np.ndarray | None:
    """The cached array, or None if absent or not exactly what was written for ``bind`` (and ``sel``);
    the caller then checks sampled rows (:func:`check_cached_rows`) before trusting it."""
    n_sel = 0 if sel is None else int(np.asarray(sel).size) * 8 + 4096
    got = _read_cache(path, int(np.prod(shape)) * 2 + n_sel + 4096)
    if got is None:
        return None
    digest, payload, a, stored_sel = got
    if hashlib.sha256(bind + payload).digest() != digest:
        log.warning("%s: cache damaged or not of this shard and settings; recomputing", path)
        return None
    if a.shape != tuple(shape) or a.dtype != np.float16:
        return None
    if (sel is None) != (stored_sel is None) or (sel is not None and not np.array_equal(sel, stored_sel)):
        return None
    return a


def write_cached_array(path: Path, a: np.ndarray, bind: bytes = b"", sel: np.ndarray | None = None) -> None:
    """Write a derived float16 array (``CACHE_SUFFIX``) that ``read_cached_array`` checks; a read-only
    dataset just goes uncached."""
    import zstandard

    bio = io.BytesIO()
    np.save(bio, a, allow_pickle=False)
    if sel is not None:
        np.save(bio, np.ascontiguousarray(sel, np.int64), allow_pickle=False)
    payload = zstandard.ZstdCompressor(level=1).compress(bio.getvalue())
    try:
        write_bytes_atomic(path, hashlib.sha256(bind + payload).digest() + payload)
    except OSError as exc:  # read-only dataset: no cache, still correct
        log.debug("cannot write %s: %s", path, exc)


def check_cached_rows(h: h5py.File, a: np.ndarray, sel: np.ndarray | None = None,
                      n_rows: int = CACHE_CHECK_ROWS, rng: np.random.Generator | None = None) -> str | None:
    """None if ``n_rows`` random rows of every frame of the cached (F, k, D) ``a`` equal their recomputation
    from the open, verified shard ``h`` bit for bit (``sel``: the (F, k) sample rows a rows entry holds);
    else what differs. The rows come from ``os.urandom`` unless ``rng`` is given."""
    from models.descriptors.shape_context import shape_context

    rng = np.random.default_rng(int.from_bytes(os.urandom(16), "little")) if rng is None else rng
    cfg, off, origin, root, ori, index, vs = _frame_inputs(h)
    if a.shape[0] != len(index) or (sel is not None and sel.shape != a.shape[:2]):
        return f"holds {a.shape[0]} frames, the shard {len(index)}"
    k = a.shape[1]
    for f in range(len(index)):
        if k == 0:
            break
        js = np.sort(rng.choice(k, size=min(int(n_rows), k), replace=False))
        rows = js if sel is None else np.asarray(sel[f], np.int64)[js]
        got = shape_context(_frame_centres(h, f, off, origin, vs), np.asarray(index[f], np.int64),
                            np.asarray(root[f], np.float64), float(ori[f][2]), config=cfg,
                            rows=rows).astype(np.float16)
        if not np.array_equal(got.view(np.uint16), a[f, js].view(np.uint16)):
            j = int(js[np.flatnonzero((got.view(np.uint16) != a[f, js].view(np.uint16)).any(axis=1))[0]])
            return f"frame {f} row {j} differs from its recomputation from the shard"
    return None


def shape_contexts(h: h5py.File, root=None, task: Mapping | None = None, cache: bool = True) -> np.ndarray:
    """(F, S, D) float16 shape contexts of an open, verified shard of either version.

    Version 1: the stored array. Version 2: computed (:func:`compute_shape_contexts`); with ``cache`` and
    the dataset ``root`` and manifest ``task``, kept in ``<root>/.cache/shape_context/<shard sha256>-
    <settings hash>.npy.zst``. An entry is used only if it is of this shard and these settings and
    :data:`CACHE_CHECK_ROWS` random rows of every frame recompute to it bit for bit; otherwise it is
    recomputed and rewritten, never used.
    """
    if "samples/shape_context" in h:
        return read(h, "samples/shape_context")
    use_cache = cache and root is not None and task is not None and task.get("sha256")
    F, (S, D) = h["samples/index"].shape[0], sample_dims(h)
    if use_cache:
        path = cache_path(Path(root), task, h)
        bind = cache_binding(task, h)
        a = read_cached_array(path, (F, S, D), bind)
        if a is not None:
            bad = check_cached_rows(h, a)
            if bad is None:
                return a
            log.warning("%s: cache %s; recomputing it", path, bad)
    a = compute_shape_contexts(h)
    if use_cache:
        write_cached_array(path, a, bind)
    return a


def check_caches(root, manifest: Mapping, verify: str = "full", n_rows: int = 4 * CACHE_CHECK_ROWS) -> list[str]:
    """One line per shape-context cache entry under ``root`` that is not what its shard and settings give
    (damaged, of another shard or settings, or a sampled row that does not recompute); empty if all good.
    Entries of shards the manifest does not list are ignored (no reader would use them)."""
    root = Path(root)
    folder = root / CACHE_DIR / "shape_context"
    if not folder.is_dir():
        return []
    problems = []
    by_sha = {t["sha256"]: t for t in manifest.get("tasks", []) if isinstance(t, dict) and t.get("sha256")}
    for p in sorted(folder.glob("*" + CACHE_SUFFIX)):
        task = by_sha.get(p.name.split("-")[0])
        if task is None:
            continue
        try:
            with open_shard(root, task, verify=verify) as h:
                full = cache_path(root, task, h).name
                if "samples/shape_context" in h or (p.name != full and not p.name.startswith(
                        full.replace(CACHE_SUFFIX, "-rows-"))):
                    problems.append(f"{p}: not a cache of shard {task['file']} with its descriptor settings")
                    continue
                F, (S, D) = h["samples/index"].shape[0], sample_dims(h)
                got = _read_cache(p, F * S * (2 * D + 8) + 8192)
                if got is None:
                    problems.append(f"{p}: unreadable")
                    continue
                digest, payload, a, sel = got
                if hashlib.sha256(cache_binding(task, h, sel) + payload).digest() != digest:
                    problems.append(f"{p}: damaged or not of shard {task['file']} and its settings")
                    continue
                k = S if sel is None else (sel.shape[1] if sel.ndim == 2 else -1)
                if a.shape != (F, k, D) or a.dtype != np.float16 or (sel is not None and (
                        sel.shape != (F, k) or sel.dtype.kind not in "iu" or sel.min(initial=0) < 0
                        or sel.max(initial=0) >= S)):
                    problems.append(f"{p}: holds {a.dtype} {a.shape}, expected float16 ({F}, {k}, {D})")
                    continue
                bad = check_cached_rows(h, a, sel, n_rows)
                if bad is not None:
                    problems.append(f"{p}: {bad} (forged or stale; delete it, it is recomputed)")
        except DatasetError as exc:
            problems.append(f"{p}: its shard cannot be checked ({exc})")
    return problems
