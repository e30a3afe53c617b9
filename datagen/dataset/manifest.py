"""The dataset manifest (config, seed, versions, split, per-shard checksums) and the merged ``dataset.h5``.

The manifest is the single source of truth for resume: a shard counts as done only when its file's
sha256 equals the manifest entry. It holds no timestamps or timings, so an interrupted-and-resumed
build writes the same manifest as an uninterrupted one. ``dataset.h5`` presents all complete shards as
one file through HDF5 virtual datasets (relative source paths, so the folder can be moved). The fields
readers rely on and the file layouts are ``models.offline.dataset_format``'s.
"""

from __future__ import annotations

import json
import subprocess
from importlib import metadata
from pathlib import Path

import h5py
import numpy as np

from models.offline import dataset_format as fmt
from models.store.files import write_json_atomic

FORMAT = fmt.MANIFEST_FORMAT
MANIFEST = fmt.MANIFEST
MERGED = fmt.MERGED
RIG = fmt.RIG


def _version(pkg: str) -> str | None:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return None


def code_versions(body_card: dict) -> dict:
    repo = Path(__file__).resolve().parents[2]
    try:
        git = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        git = None
    return {"hullforge": _version("hullforge"), "git": git, "asset_sha256": body_card.get("asset_sha256"),
            "body_model_sha256": body_card.get("sha256"), "body_model_version": body_card.get("version"),
            "numpy": np.__version__, "h5py": h5py.__version__, "bpy": _version("bpy"),
            "pyrender": _version("pyrender")}


def split_sequences(names: list[str], fractions: dict, seed: int, families: dict | None = None) -> dict[str, str]:
    """Sequence name -> split. Sorted names are shuffled by the dataset seed, then cut by fractions;
    every split with a non-zero fraction gets at least one sequence when there are enough.

    families (name -> kind of motion, e.g. the built-in library's ``FAMILY``): stratify instead. The
    families (and the names within each) are shuffled by the seed; the first of every family goes to
    train, the others to whichever split is furthest below its share of the names dealt so far, so the
    totals still follow the fractions and no kind of motion is held out entirely.
    """
    names = sorted(names)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    want = {k: fractions[k] for k in ("train", "val", "test")}
    if families is not None:
        return _split_stratified(names, want, families, rng)
    order = [names[i] for i in rng.permutation(len(names))]
    n = len(order)
    counts = {k: int(round(v * n)) for k, v in want.items()}
    for k in ("val", "test"):
        if want[k] > 0 and counts[k] == 0 and n >= 3:
            counts[k] = 1
    counts["train"] = max(n - counts["val"] - counts["test"], 0)
    out, i = {}, 0
    for k in ("train", "val", "test"):
        for name in order[i:i + counts[k]]:
            out[name] = k
        i += counts[k]
    return out


def _split_stratified(names: list[str], want: dict, families: dict, rng) -> dict[str, str]:
    missing = [q for q in names if q not in families]
    if missing:
        raise ValueError(f"split_sequences: no family for {missing[:3]}")
    kinds = sorted({str(families[q]) for q in names})
    total = sum(want.values())
    share = {k: v / total for k, v in want.items()} if total > 0 else {"train": 1.0, "val": 0.0, "test": 0.0}
    dealt = {k: 0 for k in share}
    out: dict[str, str] = {}
    for kind in (kinds[i] for i in rng.permutation(len(kinds))):
        members = [q for q in names if str(families[q]) == kind]
        for j, q in enumerate(members[i] for i in rng.permutation(len(members))):
            n = sum(dealt.values()) + 1
            k = ("train" if j == 0 and share["train"] > 0
                 else max(share, key=lambda s: (share[s] * n - dealt[s], s == "train")))
            out[q] = k
            dealt[k] += 1
    return dict(sorted(out.items()))


def new_manifest(config, body_card: dict, split: dict, tasks: list[dict], sequences: dict) -> dict:
    """``config`` is the fully resolved config; ``config_origin`` the bases it extends and the keys they
    gave; ``world`` the training world that applied (``datagen.dataset.config.world_summary``)."""
    from datagen.dataset.config import world_summary

    resolved = config.to_dict()
    return {
        "format": FORMAT, "id": config.dataset_id, "name": config.name, "config": resolved,
        "config_sha256": config.sha256(), "seed": config.seed, "versions": code_versions(body_card),
        "config_origin": {"extends": list(config.extends), "inherited": list(config.inherited)},
        "world": world_summary(resolved, config.extends, config.inherited),
        "split": split, "sequences": sequences, "rig": RIG, "complete": False, "tasks": tasks,
    }


def read_manifest(folder) -> dict | None:
    """The folder's manifest, structure-checked (``models.offline.dataset_format.validate_manifest``; shards
    may be missing: resume regenerates them), or None if there is none."""
    p = Path(folder) / MANIFEST
    if not p.exists():
        return None
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise fmt.DatasetError(f"{p}: not valid JSON ({exc}); delete it to rebuild the dataset") from None
    fmt.validate_manifest(doc, p, Path(folder), require_files=False)
    return doc


def write_manifest(folder, manifest: dict) -> Path:
    return write_json_atomic(Path(folder) / MANIFEST, manifest)


def build_merged(folder, manifest: dict) -> Path:
    """(Re)write ``dataset.h5`` over the built shards (``models.offline.dataset_format.write_merged``)."""
    return fmt.write_merged(folder, manifest)
