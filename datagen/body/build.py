"""Build the PCA body model: sample MakeHuman adults, morph hm08, PCA over vertices and joints.

The population is the only source of shape variation in the dataset, so its seed and size are part
of the model's card. Each body is put on the floor (lowest body vertex at z = 0) before PCA, so the
components carry stature, not a floating offset.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from datagen.body import assets
from datagen.body import makehuman as mh
from datagen.body.phenotypes import Phenotype, local_target_weights, macro_target_weights, sample_adult
from models.body import model as body_mod
from models.body.parts import label_vertices


class _TargetBank:
    """Dense morph targets loaded on first use (each (19158, 3) metres); ~300 of them fit easily."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._cache: dict[str, np.ndarray] = {}

    def get(self, rel: str) -> np.ndarray:
        if rel not in self._cache:
            path = self.root / "targets" / f"{rel}.target.gz"
            if not path.exists():
                raise FileNotFoundError(f"{path}: morph target missing from the asset cache")
            self._cache[rel] = mh.load_target(path)
        return self._cache[rel]


def morph(base: np.ndarray, bank: _TargetBank, p: Phenotype) -> np.ndarray:
    """Full-mesh vertices (19158, 3) metres for one phenotype."""
    v = base.copy()
    for rel, w in macro_target_weights(p).items():
        v += w * bank.get(f"macrodetails/{rel}")
    for rel, w in local_target_weights(p).items():
        v += w * bank.get(rel)
    return v


def build(n_population: int = 400, n_components: int = 10, seed: int = 0, progress: bool = True) -> dict:
    """Sample, morph, PCA. Returns the arrays of the model file (see ``models.body.model``)."""
    t0 = time.perf_counter()
    root = assets.mpfb2_dir()
    mesh = mh.load_base_mesh(root)
    rig = mh.load_rig(root)
    bank = _TargetBank(root)
    rng = np.random.default_rng(seed)
    n_body = mh.N_BODY
    rows = []
    statures = []
    for _ in tqdm(range(n_population), desc="bodies", unit="body", disable=not progress):
        v = morph(mesh.vertices, bank, sample_adult(rng))
        v[:, 2] -= v[:n_body, 2].min()
        heads, tails = mh.joints_from_vertices(rig, v)
        statures.append(v[:n_body, 2].max())
        rows.append(np.concatenate([v[:n_body].ravel(), heads.ravel(), tails.ravel()]))
    X = np.asarray(rows)
    mean = X.mean(axis=0)
    # SVD of the centred population: the economy form is cheap for n << D.
    U, S, Vt = np.linalg.svd(X - mean, full_matrices=False)
    var = S**2 / (len(X) - 1)
    ratio = var / var.sum()
    comps = Vt[:n_components]
    sigma = np.sqrt(var[:n_components])
    wi, wv = mh.load_weights(root)
    mean_v = mean[: n_body * 3].reshape(n_body, 3)
    mean_h = mean[n_body * 3: n_body * 3 + 93].reshape(31, 3)
    mean_t = mean[n_body * 3 + 93:].reshape(31, 3)
    labels = label_vertices(mean_v, mean_h, mean_t, wi, wv, mirror=mh.load_mirror(root))
    return {
        "mean": mean.astype(np.float64),
        "components": comps.astype(np.float64),
        "sigma": sigma,
        "explained_variance_ratio": ratio[:n_components],
        "faces": mesh.faces.astype(np.int32),
        "weights_idx": wi.astype(np.int16),
        "weights_val": wv.astype(np.float32),
        "labels": labels.astype(np.int8),
        "roll": rig.roll,
        "population_statures": np.asarray(statures),
        "meta_seed": np.int64(seed),
        "meta_population": np.int64(n_population),
        "meta_build_seconds": np.float64(time.perf_counter() - t0),
    }


def build_and_save(out_root: Path | None = None, **kw) -> Path:
    arrays = build(**kw)
    card = {
        "asset_wheel": assets.WHEEL_NAME,
        "asset_sha256": assets.WHEEL_SHA256,
        "population_size": int(arrays["meta_population"]),
        "seed": int(arrays["meta_seed"]),
        "n_components": int(arrays["components"].shape[0]),
        "explained_variance_ratio": [round(float(x), 6) for x in arrays["explained_variance_ratio"]],
        "explained_variance_total": round(float(arrays["explained_variance_ratio"].sum()), 6),
        "population_stature_m": [round(float(arrays["population_statures"].min()), 4),
                                 round(float(arrays["population_statures"].max()), 4)],
        "build_seconds": round(float(arrays["meta_build_seconds"]), 2),
    }
    return body_mod.save_body_model(arrays, card, root=out_root)
