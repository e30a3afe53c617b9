"""Cost of the hull front end: octree (compiled, and the numpy reference path) vs dense carving, and the
2000 x 1600 shape context (compiled vs the numpy reference path, bit-identical).

Hull: a human-sized synthetic body (union of 11 ellipsoids, 1.75 m tall, arms slightly out), ray cast
exactly through pixel centres into the 4-view default rig at 640 x 480, carved at 15 mm over the
default capture volume (3 x 3 x 2.2 m). Median of ``repeats`` runs (the machine is shared and noisy; the
1-minute load average is recorded beside the numbers).

    python -m bench.bench_carve   -> bench/results/carve_descriptors.json (printed too)
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from models.descriptors.shape_context import cylindrical_descriptor, shape_context
from models.hull.carve import DEFAULT_BOUNDS, carve, carve_dense
from models.offline.camera_rigs import default_rig

RESULTS = Path(__file__).resolve().parent / "results" / "carve_descriptors.json"

# (centre xyz, semi-axes xyz), metres; person stands on z = 0 facing -Y, left = +X.
BODY = [
    ((0.0, 0.0, 1.62), (0.09, 0.10, 0.12)),  # head
    ((0.0, 0.0, 1.25), (0.18, 0.11, 0.25)),  # torso
    ((0.0, 0.0, 0.95), (0.17, 0.11, 0.12)),  # pelvis
    ((0.25, 0.0, 1.25), (0.05, 0.05, 0.16)),  # left upper arm
    ((0.30, 0.0, 0.95), (0.04, 0.04, 0.15)),  # left forearm
    ((-0.25, 0.0, 1.25), (0.05, 0.05, 0.16)),  # right upper arm
    ((-0.30, 0.0, 0.95), (0.04, 0.04, 0.15)),  # right forearm
    ((0.10, 0.0, 0.65), (0.075, 0.075, 0.22)),  # left thigh
    ((0.10, 0.0, 0.25), (0.055, 0.055, 0.22)),  # left shin
    ((-0.10, 0.0, 0.65), (0.075, 0.075, 0.22)),  # right thigh
    ((-0.10, 0.0, 0.25), (0.055, 0.055, 0.22)),  # right shin
]


def body_masks(cameras, body=BODY) -> list[np.ndarray]:
    """(H, W) bool per camera: pixel centre's ray hits any ellipsoid."""
    masks = []
    for cam in cameras:
        v, u = np.mgrid[0 : cam.height, 0 : cam.width]
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
        d = np.linalg.solve(cam.K, pix.T).T @ cam.R
        o = cam.center
        hit = np.zeros(u.size, dtype=bool)
        for c, a in body:
            oc = (o - np.asarray(c)) / np.asarray(a)
            dd = d / np.asarray(a)
            A = np.einsum("ij,ij->i", dd, dd)
            B = 2 * dd @ oc
            C = oc @ oc - 1.0
            disc = B * B - 4 * A * C
            hit |= (disc >= 0) & (-B + np.sqrt(np.maximum(disc, 0)) > 0)
        masks.append(hit.reshape(cam.height, cam.width))
    return masks


def _median(fn, repeats: int):
    ts, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out


def _write_atomic(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(doc, fh, indent=1)
    os.replace(tmp, path)


def run(repeats: int = 7, write: bool = True) -> dict:
    cams = default_rig()
    masks = body_masks(cams)
    leaf = 0.015
    carve(masks, cams, DEFAULT_BOUNDS, leaf)  # compile (numba caches to disk) / warm up
    t_oct, hull = _median(lambda: carve(masks, cams, DEFAULT_BOUNDS, leaf), repeats)
    t_ref, ref = _median(lambda: carve(masks, cams, DEFAULT_BOUNDS, leaf, reference=True), repeats)
    t_dense, dense = _median(lambda: carve_dense(masks, cams, DEFAULT_BOUNDS, leaf), max(1, repeats // 3))
    same = len(hull) == len(dense) and np.array_equal(hull.ijk, dense.sorted().ijk)
    same_ref = np.array_equal(hull.ijk, ref.ijk)
    pts = hull.centres()
    t_cyl, _ = _median(lambda: cylindrical_descriptor(pts), repeats)
    origin = np.r_[pts[:, :2].mean(0), pts[:, 2].mean()]

    def sc(reference):
        return shape_context(pts, np.random.default_rng(0), origin, 0.4, n_samples=2000, reference=reference)

    sc(False)
    t_sc, fast = _median(lambda: sc(False), repeats)
    t_sc_ref, slow = _median(lambda: sc(True), repeats)
    doc = {
        "benchmark": "carve_descriptors",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "numpy": np.__version__, "platform": platform.platform()},
        "setup": {"views": len(cams), "image": [cams[0].width, cams[0].height], "leaf_size_m": leaf,
                  "bounds_m": [b.tolist() for b in DEFAULT_BOUNDS],
                  "hull": "11-ellipsoid synthetic body, 1.75 m", "repeats": repeats,
                  "timing": "median of repeats, in this process's threads (run under taskset -c 0)"},
        "load_average_1min": round(os.getloadavg()[0], 2),
        "hull_voxels": len(hull),
        "octree_equals_dense": bool(same),
        "compiled_octree_equals_numpy_octree": bool(same_ref),
        "carve_octree_ms": round(t_oct * 1e3, 2),
        "carve_octree_numpy_reference_ms": round(t_ref * 1e3, 2),
        "carve_dense_ms": round(t_dense * 1e3, 2),
        "octree_speedup_over_dense": round(t_dense / t_oct, 2),
        "carve_speedup_over_numpy_octree": round(t_ref / t_oct, 2),
        "cylindrical_ms": round(t_cyl * 1e3, 3),
        "shape_context_ms": round(t_sc * 1e3, 2),
        "shape_context_numpy_reference_ms": round(t_sc_ref * 1e3, 2),
        "shape_context_speedup": round(t_sc_ref / t_sc, 2),
        "shape_context_bit_identical": bool(np.array_equal(fast.view(np.uint32), slow.view(np.uint32))),
        "shape_context_shape": list(fast.shape),
    }
    if write:
        _write_atomic(RESULTS, doc)
    return doc


if __name__ == "__main__":
    print(json.dumps(run(), indent=1))
