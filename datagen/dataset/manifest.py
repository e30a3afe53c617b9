"""The dataset manifest (config, seed, versions, split, per-shard checksums) and the merged ``dataset.h5``.

The manifest is the single source of truth for resume: a shard counts as done only when its file's
sha256 equals the manifest entry. It holds no timestamps or timings, so an interrupted-and-resumed
build writes the same manifest as an uninterrupted one. ``dataset.h5`` presents all complete shards as
one file through HDF5 virtual datasets (relative source paths, so the folder can be moved).
"""

from __future__ import annotations

import json
import subprocess
from importlib import metadata
from pathlib import Path

import h5py
import numpy as np

from datagen.dataset.shards import LIBVER, _group
from models.io_utils import write_json_atomic

FORMAT = "hullforge-dataset/1"
MANIFEST = "manifest.json"
MERGED = "dataset.h5"
RIG = "rig.json"
#: per-frame datasets concatenated over shards (leading axis = frames)
FRAME_KEYS = ("subject", "sequence", "frame", "shape", "orientation", "root", "joints", "bone_heads",
              "bone_tails", "rotations", "cylindrical", "grid_origin")
SAMPLE_KEYS = ("index", "label", "shape_context")
VOXEL_KEYS = ("ijk", "label")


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


def split_sequences(names: list[str], fractions: dict, seed: int) -> dict[str, str]:
    """Sequence name -> split. Sorted names are shuffled by the dataset seed, then cut by fractions;
    every split with a non-zero fraction gets at least one sequence when there are enough."""
    names = sorted(names)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    order = [names[i] for i in rng.permutation(len(names))]
    n = len(order)
    want = {k: fractions[k] for k in ("train", "val", "test")}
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


def new_manifest(config, body_card: dict, split: dict, tasks: list[dict], sequences: dict) -> dict:
    return {
        "format": FORMAT, "id": config.dataset_id, "name": config.name, "config": config.to_dict(),
        "config_sha256": config.sha256(), "seed": config.seed, "versions": code_versions(body_card),
        "split": split, "sequences": sequences, "rig": RIG, "complete": False, "tasks": tasks,
    }


def read_manifest(folder) -> dict | None:
    p = Path(folder) / MANIFEST
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON ({exc}); delete it to rebuild the dataset") from None


def write_manifest(folder, manifest: dict) -> Path:
    return write_json_atomic(Path(folder) / MANIFEST, manifest)


def _virtual(group: h5py.Group, name: str, layout: h5py.VirtualLayout) -> None:
    """``create_virtual_dataset`` with object time tracking off, so dataset.h5 is deterministic too."""
    dcpl = layout._get_dcpl(group.file.filename)
    dcpl.set_obj_track_times(False)
    space = h5py.h5s.create_simple(layout.shape)
    tid = h5py.h5t.py_create(np.dtype(layout.dtype), logical=1)
    h5py.h5d.create(group.id, name=name.encode(), tid=tid, space=space, dcpl=dcpl)


def build_merged(folder, manifest: dict) -> Path:
    """(Re)write ``dataset.h5``: virtual views over the complete shards, in manifest task order."""
    folder = Path(folder)
    done = [(i, t) for i, t in enumerate(manifest["tasks"]) if t.get("sha256")]
    shapes: dict[str, tuple] = {}
    dtypes: dict[str, np.dtype] = {}
    per_shard = []
    attrs = {}
    for i, t in done:
        with h5py.File(folder / t["file"], "r") as f:
            if not attrs:
                attrs = {k: f.attrs[k] for k in ("voxel_size", "orientation_convention", "config_sha256")}
            info = {"i": i, "file": t["file"], "F": f["frames/subject"].shape[0],
                    "N": f["voxels/ijk"].shape[0], "offset": f["frames/voxel_offset"][:], "shapes": {}}
            for grp, keys in (("frames", FRAME_KEYS), ("samples", SAMPLE_KEYS), ("voxels", VOXEL_KEYS)):
                for k in keys:
                    d = f[f"{grp}/{k}"]
                    info["shapes"][f"{grp}/{k}"] = d.shape
                    shapes.setdefault(f"{grp}/{k}", d.shape[1:])
                    dtypes.setdefault(f"{grp}/{k}", d.dtype)
            if "silhouettes/masks" in f:
                d = f["silhouettes/masks"]
                info["shapes"]["silhouettes/masks"] = d.shape
                shapes.setdefault("silhouettes/masks", d.shape[1:])
                dtypes.setdefault("silhouettes/masks", d.dtype)
                attrs["silhouette_width"] = int(d.attrs["width"])
            per_shard.append(info)
    tmp = folder / f".{MERGED}.tmp"
    with h5py.File(tmp, "w", libver=LIBVER, track_order=True) as out:
        out.attrs["format"] = "hullforge-merged/1"
        out.attrs["dataset_id"] = manifest["id"]
        for k, v in attrs.items():
            out.attrs[k] = v
        groups = {g: _group(out, g) for g in ("frames", "samples", "voxels", "silhouettes")
                  if any(name.startswith(g + "/") for name in shapes) or g in ("frames", "samples", "voxels")}
        for name, tail in shapes.items():
            grp, k = name.split("/")
            lead = "N" if grp == "voxels" else "F"
            total = sum(s[lead] for s in per_shard)
            layout = h5py.VirtualLayout(shape=(total,) + tuple(tail), dtype=dtypes[name])
            pos = 0
            for s in per_shard:
                n = s[lead]
                if n:
                    layout[pos:pos + n] = h5py.VirtualSource(s["file"], name, shape=s["shapes"][name])
                pos += n
            _virtual(groups[grp], k, layout)
        F = sum(s["F"] for s in per_shard)
        shard = np.concatenate([np.full(s["F"], s["i"], np.int32) for s in per_shard]) if per_shard else \
            np.zeros(0, np.int32)
        groups["frames"].create_dataset("shard", data=shard, track_times=False)
        glob = [np.zeros(1, np.int64)]
        base = 0
        for s in per_shard:
            glob.append(s["offset"][1:] + base)
            base += s["N"]
        groups["frames"].create_dataset("voxel_offset_global", data=np.concatenate(glob), track_times=False)
        assert len(shard) == F
    tmp.replace(folder / MERGED)
    return folder / MERGED
