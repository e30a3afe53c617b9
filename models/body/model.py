"""The PCA body model at run time: shapes from 10 coefficients, rest skeletons, skin weights, part labels.

The model file is plain ``.npz`` read with ``allow_pickle=False``, so loading it runs no code; its card's
hash is still checked (a silently changed body would not be the one a dataset's manifest describes).
Row layout of the PCA: [13380 body vertices x 3, 31 bone heads x 3,
31 bone tails x 3], metres, world frame (Z up, facing -Y), feet on z = 0.
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.body.parts import N_PARTS
from models.errors import HullforgeError

N_BODY = 13380
N_BONES = 31
NAME = "body_pca"
FILE = "body_pca.npz"
#: Cap on the body model file's members, uncompressed, checked from the zip directory before any is
#: inflated: the model is ~4 MB (10 components), so this is no body model but a memory bomb.
MAX_FILE_BYTES = 256 << 20


class BodyModelError(HullforgeError, ValueError):
    """A body model file that is unreadable or whose arrays are not a body model (names the file and field)."""


@dataclass(frozen=True)
class BodyModel:
    mean: np.ndarray                # (D,)
    components: np.ndarray          # (K, D) orthonormal rows
    sigma: np.ndarray               # (K,) standard deviation of each coefficient in the population
    explained_variance_ratio: np.ndarray
    faces: np.ndarray               # (F, 3) int32 triangles over body vertices
    weights_idx: np.ndarray         # (N_BODY, k) bone indices
    weights_val: np.ndarray         # (N_BODY, k) normalised weights
    labels: np.ndarray              # (N_BODY,) int8 part index (models.body.parts.PARTS)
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
    """Write a new version ``<root>/body_pca/vNNNN/`` through the artifact store (never overwrites)."""
    from models.store import artifacts

    return artifacts.save_file(lambda path: np.savez(path, **arrays), NAME, root, model_file=FILE,
                               model_format="npz", model_class="models.body.model.BodyModel", extra=card)


def find_body_model(root: str | Path | None = None, version: str = "latest") -> Path:
    """The version folder of a body model whose file matches its card's sha256."""
    from models.store import artifacts

    try:
        path, _ = artifacts.locate(NAME, version, root)
    except artifacts.ArtifactNotFoundError:
        raise artifacts.ArtifactNotFoundError(
            f"no body model under {artifacts.resolve_root(root) / NAME}; build one with `hullforge body build`"
        ) from None
    return path.parent


_D = (N_BODY + 2 * N_BONES) * 3
#: field -> (shape with "K" / "F" / "k" free, kind: "f" finite numbers, else (lo, hi) integer range)
_FIELDS = {"mean": ((_D,), "f"), "components": (("K", _D), "f"), "sigma": (("K",), "f"),
           "explained_variance_ratio": (("K",), "f"), "faces": (("F", 3), (0, N_BODY - 1)),
           "weights_idx": ((N_BODY, "k"), (0, N_BONES - 1)), "weights_val": ((N_BODY, "k"), "f"),
           "labels": ((N_BODY,), (0, N_PARTS - 1)), "roll": ((N_BONES,), "f")}


def _check_fields(z, npz) -> None:
    """BodyModelError naming the field unless every array has its shape, dtype and range: the skinning and the
    renderers index with faces / weights_idx / labels, where a negative index wraps round silently."""
    free: dict[str, int] = {}
    for name, (shape, kind) in _FIELDS.items():
        a = z[name]
        shape_ok = a.ndim == len(shape) and all(
            free.setdefault(d, n) == n if isinstance(d, str) else d == n for d, n in zip(shape, a.shape, strict=True))
        if kind == "f":
            values_ok = a.dtype.kind in "fiu" and bool(np.isfinite(a).all())
        else:
            values_ok = a.dtype.kind in "iu" and (a.size == 0 or kind[0] <= a.min() and a.max() <= kind[1])
        if not (shape_ok and values_ok) or 0 in a.shape:
            want = "finite numbers" if kind == "f" else f"integers in [{kind[0]}, {kind[1]}]"
            shape = tuple(free.get(d, d) if isinstance(d, str) else d for d in shape)
            values = ("" if values_ok or a.dtype.kind not in "fiu" else "non-finite values" if kind == "f"
                      else "values out of range")
            raise BodyModelError(f"{npz}: body model field {name!r}: expected shape {shape} of {want}, got "
                                 f"shape {a.shape} of {a.dtype}" + (f" with {values}" if values else ""))
    if (z["weights_val"] < 0).any() or not (z["weights_val"].sum(axis=1) > 0).all():
        raise BodyModelError(f"{npz}: body model field 'weights_val': expected weights >= 0 with a positive sum per "
                             "vertex")


def load_body_model(path: str | Path | None = None) -> BodyModel:
    """Load from a version folder (``.../body_pca/vNNNN``) or the latest version under the artifacts root.

    The card's sha256 is checked first: a dataset built from a silently changed body would not be the
    dataset its manifest describes.
    """
    from models.store import artifacts

    if path is None:
        vdir = find_body_model()
    else:
        vdir = Path(path)
        if vdir.name == NAME:  # the artifact's name folder: take its latest version
            vdir = find_body_model(vdir.parent)
    npz, card = artifacts.locate(NAME, vdir.name, vdir.parent.parent)
    card = dict(card.get("extra", {}), **{k: card[k] for k in ("name", "version", "sha256", "created")})
    try:
        with np.load(npz, allow_pickle=False) as z:
            sizes = {i.filename: i.file_size for i in z.zip.infolist()}
            if sum(sizes.values()) > MAX_FILE_BYTES:
                raise BodyModelError(f"{npz}: body model members hold {sum(sizes.values())} bytes uncompressed, "
                                     f"expected at most {MAX_FILE_BYTES}")
            missing = set(_FIELDS) - set(z)
            if missing:
                raise BodyModelError(f"{npz}: body model lacks fields {sorted(missing)}")
            _check_fields(z, npz)
            wv = z["weights_val"].astype(np.float64)
            wv /= wv.sum(axis=1, keepdims=True)  # stored as float32: renormalise so rest is exact
            return BodyModel(
                mean=z["mean"], components=z["components"], sigma=z["sigma"],
                explained_variance_ratio=z["explained_variance_ratio"], faces=z["faces"].astype(np.int64),
                weights_idx=z["weights_idx"].astype(np.int64), weights_val=wv,
                labels=z["labels"].astype(np.int64), roll=z["roll"], card=card,
            )
    except BodyModelError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as exc:
        raise BodyModelError(f"{npz}: unreadable body model file ({exc})") from None
