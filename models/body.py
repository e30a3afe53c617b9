"""The PCA body model at run time: shapes from 10 coefficients, rest skeletons, skin weights, part labels.

The model file is plain ``.npz`` (no pickle), so loading it is safe without a hash check; its card
still records the hash. Row layout of the PCA: [13380 body vertices x 3, 31 bone heads x 3,
31 bone tails x 3], metres, world frame (Z up, facing -Y), feet on z = 0.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

N_BODY = 13380
N_BONES = 31
NAME = "body_pca"
FILE = "body_pca.npz"


def artifacts_root(root: str | Path | None = None) -> Path:
    return Path(root if root is not None else os.environ.get("HULLFORGE_ARTIFACTS", "artifacts"))


@dataclass(frozen=True)
class BodyModel:
    mean: np.ndarray                # (D,)
    components: np.ndarray          # (K, D) orthonormal rows
    sigma: np.ndarray               # (K,) standard deviation of each coefficient in the population
    explained_variance_ratio: np.ndarray
    faces: np.ndarray               # (F, 3) int32 triangles over body vertices
    weights_idx: np.ndarray         # (N_BODY, k) bone indices
    weights_val: np.ndarray         # (N_BODY, k) normalised weights
    labels: np.ndarray              # (N_BODY,) int8 part index (models.parts.PARTS)
    roll: np.ndarray                # (31,) Blender bone roll, radians
    card: dict

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    def _flat(self, coeffs) -> np.ndarray:
        c = np.zeros(self.n_components) if coeffs is None else np.asarray(coeffs, dtype=np.float64)
        if c.shape[-1] != self.n_components:
            raise ValueError(f"shape coefficients: expected {self.n_components} values, got {c.shape[-1]}")
        return self.mean + c @ self.components

    def vertices(self, coeffs=None) -> np.ndarray:
        """(..., N_BODY, 3) rest-pose vertices, metres."""
        x = self._flat(coeffs)
        return x[..., : N_BODY * 3].reshape(*x.shape[:-1], N_BODY, 3)

    def bones(self, coeffs=None) -> tuple[np.ndarray, np.ndarray]:
        """Rest-pose bone heads and tails, (..., 31, 3) each, metres."""
        x = self._flat(coeffs)[..., N_BODY * 3:]
        h = x[..., : N_BONES * 3].reshape(*x.shape[:-1], N_BONES, 3)
        t = x[..., N_BONES * 3:].reshape(*x.shape[:-1], N_BONES, 3)
        return h, t

    def sample_coefficients(self, rng: np.random.Generator, n: int | None = None, bound: float = 1.5):
        """Coefficients uniform in [-bound sigma, +bound sigma] per component (the paper: 1.5)."""
        size = (self.n_components,) if n is None else (n, self.n_components)
        return rng.uniform(-bound, bound, size=size) * self.sigma


def save_body_model(arrays: dict, card: dict, root: str | Path | None = None) -> Path:
    """Write a new version ``<root>/body_pca/vNNNN/`` (temp dir, then rename; never overwrites)."""
    from models.io_utils import sha256_file, write_json_atomic

    base = artifacts_root(root) / NAME
    base.mkdir(parents=True, exist_ok=True)
    tmp = base / f".tmp-{os.getpid()}"
    tmp.mkdir(exist_ok=True)
    np.savez(tmp / FILE, **arrays)
    card = dict(card, name=NAME, file=FILE, sha256=sha256_file(tmp / FILE))
    while True:
        existing = [int(p.name[1:]) for p in base.glob("v[0-9]*") if p.name[1:].isdigit()]
        version = f"v{(max(existing) + 1) if existing else 1:04d}"
        card["version"] = version
        write_json_atomic(tmp / "card.json", card)
        try:
            os.rename(tmp, base / version)
            return base / version
        except OSError:
            continue


def find_body_model(root: str | Path | None = None, version: str = "latest") -> Path:
    base = artifacts_root(root) / NAME
    if version != "latest":
        path = base / version
    else:
        versions = sorted(p for p in base.glob("v[0-9]*") if (p / "card.json").exists())
        if not versions:
            raise FileNotFoundError(f"no body model under {base}; build one with `hullforge body build`")
        path = versions[-1]
    if not (path / FILE).exists():
        raise FileNotFoundError(f"{path / FILE}: body model file missing")
    return path


def load_body_model(path: str | Path | None = None) -> BodyModel:
    """Load from a version folder, an ``.npz`` file, or the latest version under the artifacts root."""
    p = Path(path) if path is not None else find_body_model()
    if p.is_dir() and not (p / FILE).exists():
        p = find_body_model(p.parent, p.name) if p.name.startswith("v") else find_body_model(p.parent.parent)
    npz = p / FILE if p.is_dir() else p
    card_path = npz.parent / "card.json"
    card = json.loads(card_path.read_text()) if card_path.exists() else {}
    with np.load(npz) as z:
        missing = {"mean", "components", "sigma", "faces", "weights_idx", "weights_val", "labels"} - set(z)
        if missing:
            raise ValueError(f"{npz}: body model lacks fields {sorted(missing)}")
        wv = z["weights_val"].astype(np.float64)
        wv /= wv.sum(axis=1, keepdims=True)  # stored as float32: renormalise so rest is exact
        return BodyModel(
            mean=z["mean"], components=z["components"], sigma=z["sigma"],
            explained_variance_ratio=z["explained_variance_ratio"], faces=z["faces"].astype(np.int64),
            weights_idx=z["weights_idx"].astype(np.int64), weights_val=wv,
            labels=z["labels"].astype(np.int64), roll=z["roll"], card=card,
        )
