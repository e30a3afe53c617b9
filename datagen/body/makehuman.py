"""Reading the MakeHuman hm08 assets (base mesh, morph targets, cmu_mb rig and skin weights).

Everything leaves this module in the project's world frame: metres, Z up, body facing -Y, its left
at +X. MakeHuman stores decimetres with Y up and the body facing +Z, so (x, y, z) -> 0.1 (x, -z, y).
Only the ``body`` group's faces are kept for rendering; the helper ``joint-*`` cubes stay in the
vertex array because the rig's joint positions are means of their vertices, so joints follow the shape.
"""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from models.body.skeleton import BONES

#: hm08 body vertices are the first 13380 of the base mesh (mesh_metadata/hm08_config.json).
N_BODY = 13380


def to_world(xyz: np.ndarray) -> np.ndarray:
    """MakeHuman (decimetres, Y up, facing +Z) -> world (metres, Z up, facing -Y)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return 0.1 * np.stack([xyz[..., 0], -xyz[..., 2], xyz[..., 1]], axis=-1)


@dataclass(frozen=True)
class BaseMesh:
    """hm08 in world units. vertices (19158, 3) metres; faces (F, 3) triangles over body vertices only."""

    vertices: np.ndarray
    faces: np.ndarray
    groups: dict[str, np.ndarray]  # group name -> vertex indices (helper cubes included)


def _parse_obj(path: Path) -> BaseMesh:
    verts, faces, groups = [], [], {}
    group = None
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                verts.append(line.split()[1:4])
            elif line.startswith("g "):
                group = line.split(maxsplit=1)[1].strip()
                groups.setdefault(group, [])
            elif line.startswith("f "):
                idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
                groups[group].extend(idx)
                if group == "body":
                    for k in range(1, len(idx) - 1):  # fan-triangulate the quads
                        faces.append((idx[0], idx[k], idx[k + 1]))
    v = to_world(np.array(verts, dtype=np.float64))
    g = {k: np.unique(np.array(x, dtype=np.int64)) for k, x in groups.items()}
    return BaseMesh(vertices=v, faces=np.array(faces, dtype=np.int64), groups=g)


@lru_cache(maxsize=2)
def load_base_mesh(root: Path) -> BaseMesh:
    return _parse_obj(Path(root) / "3dobjs" / "base.obj")


def load_target(path: Path, n_vertices: int = 19158) -> np.ndarray:
    """A ``.target.gz`` morph as a dense (n_vertices, 3) world-frame offset in metres."""
    with gzip.open(path, "rt") as f:
        rows = [ln.split() for ln in f if ln.strip() and not ln.startswith("#")]
    out = np.zeros((n_vertices, 3))
    if not rows:
        return out
    arr = np.array(rows, dtype=np.float64)
    idx = arr[:, 0].astype(np.int64)
    if idx.max() >= n_vertices:
        raise ValueError(f"{path}: vertex index {idx.max()} out of range (mesh has {n_vertices})")
    out[idx] = to_world(arr[:, 1:4])
    return out


@dataclass(frozen=True)
class Rig:
    """cmu_mb rig: for each bone (in ``models.body.skeleton.BONES`` order) how its head/tail are found."""

    head_vertices: tuple[np.ndarray, ...]  # per bone: vertex indices whose mean is the head
    tail_vertices: tuple[np.ndarray, ...]
    roll: np.ndarray  # (31,) radians, Blender's bone roll (used only by the Blender scene)


def _joint_vertices(spec: dict, groups: dict[str, np.ndarray], where: str) -> np.ndarray:
    if spec.get("strategy") == "CUBE":
        name = spec["cube_name"]
        if name not in groups:
            raise ValueError(f"rig.cmu_mb.json: {where} names cube {name!r}, not a group of base.obj")
        return groups[name]
    if spec.get("strategy") == "MEAN":
        return np.asarray(spec["vertex_indices"], dtype=np.int64)
    raise ValueError(f"rig.cmu_mb.json: {where} has strategy {spec.get('strategy')!r}, expected CUBE or MEAN")


@lru_cache(maxsize=2)
def load_rig(root: Path) -> Rig:
    root = Path(root)
    spec = json.loads((root / "rigs" / "standard" / "rig.cmu_mb.json").read_text())
    missing = set(BONES) - set(spec)
    if missing:
        raise ValueError(f"{root}/rigs/standard/rig.cmu_mb.json: bones {sorted(missing)} missing")
    groups = load_base_mesh(root).groups
    heads = tuple(_joint_vertices(spec[b]["head"], groups, f"{b}.head") for b in BONES)
    tails = tuple(_joint_vertices(spec[b]["tail"], groups, f"{b}.tail") for b in BONES)
    roll = np.array([float(spec[b].get("roll", 0.0)) for b in BONES])
    return Rig(head_vertices=heads, tail_vertices=tails, roll=roll)


def joints_from_vertices(rig: Rig, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bone heads and tails (31, 3) each from full-mesh vertices (..., 19158, 3)."""
    heads = np.stack([vertices[..., ix, :].mean(axis=-2) for ix in rig.head_vertices], axis=-2)
    tails = np.stack([vertices[..., ix, :].mean(axis=-2) for ix in rig.tail_vertices], axis=-2)
    return heads, tails


def load_weights(root: Path, top_k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Skin weights of the body vertices as (N_BODY, top_k) bone indices and normalised weights.

    Top-k because Blender and our LBS both cost O(k) per vertex and MakeHuman rarely uses more than 4;
    a vertex with no weight at all is an asset error.
    """
    path = Path(root) / "rigs" / "standard" / "weights.cmu_mb.json"
    data = json.loads(path.read_text())["weights"]
    dense = np.zeros((N_BODY, len(BONES)))
    for b, pairs in data.items():
        if b not in BONES:
            raise ValueError(f"{path}: bone {b!r} is not in the cmu_mb rig")
        arr = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
        keep = arr[:, 0] < N_BODY
        dense[arr[keep, 0].astype(np.int64), BONES.index(b)] += arr[keep, 1]
    order = np.argsort(-dense, axis=1)[:, :top_k]
    val = np.take_along_axis(dense, order, axis=1)
    total = val.sum(axis=1)
    if np.any(total <= 0):
        bad = np.flatnonzero(total <= 0)[:5]
        raise ValueError(f"{path}: body vertices {bad.tolist()} have no skin weight")
    return order.astype(np.int64), val / total[:, None]


def load_mirror(root: Path) -> np.ndarray:
    """(N_BODY,) index of each body vertex's left/right mirror (``mesh_metadata/hm08.mirror``)."""
    path = Path(root) / "mesh_metadata" / "hm08.mirror"
    arr = np.loadtxt(path, usecols=(0, 1), dtype=np.int64)
    mirror = np.arange(19158)
    mirror[arr[:, 0]] = arr[:, 1]
    return mirror[:N_BODY]


@dataclass(frozen=True)
class FloorBody:
    """The base mesh's body, floor-referenced (lowest body vertex at z = 0, like every body-model
    subject), with its cmu_mb rest skeleton and top-4 skin weights: the one subject used when no PCA
    body model is given (previews, motion retargeting, tests, benchmarks)."""

    vertices: np.ndarray      # (13380, 3) metres
    faces: np.ndarray         # (F, 3)
    heads: np.ndarray         # (31, 3)
    tails: np.ndarray         # (31, 3)
    roll: np.ndarray          # (31,)
    weights_idx: np.ndarray
    weights_val: np.ndarray


@lru_cache(maxsize=2)
def floor_base_body(root: Path) -> FloorBody:
    mesh = load_base_mesh(root)
    rig = load_rig(root)
    heads, tails = joints_from_vertices(rig, mesh.vertices)
    wi, wv = load_weights(root)
    lift = np.array([0.0, 0.0, -mesh.vertices[:N_BODY, 2].min()])
    return FloorBody(mesh.vertices[:N_BODY] + lift, mesh.faces, heads + lift, tails + lift, rig.roll, wi, wv)
