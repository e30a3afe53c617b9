"""Latency of the pose runtime per frame and stage, on one core: carve, descriptors, orientation,
classification, mean-shift, skeleton fit, total; frames per second.

Input: the PCA mean body posed by the built-in walk / box / arm-raise motions, silhouettes rendered with
pyrender into the default 4-view rig at 640 x 480, carved at 15 mm (the paper's setting). Models: the
trained ``orientation_rvm`` + ``parts_rf`` under the artifacts root; without them, stand-ins of the
same structure (a 300-tree depth-20 forest on random shape contexts, a linear orientation regressor),
flagged ``stand_in_models`` — latency depends on the forest's size, not on what it learnt.

    python -m bench.bench_pose [--artifacts DIR] [--frames N]  -> bench/results/pose.json
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "pose.json"
KINECT_FPS = 200.0


def _stand_ins(rng):
    from models.orientation import OrientationRegressor
    from models.part_classifier import RF_DEFAULTS, PartClassifier

    X = rng.dirichlet(np.ones(1600) * 0.1, size=3000).astype(np.float32)
    y = rng.integers(0, 31, size=3000)
    parts = PartClassifier(kind="rf", rf_params=dict(RF_DEFAULTS), n_jobs=1).fit(X, y)
    cyl = rng.dirichlet(np.ones(400), size=200)
    ori = OrientationRegressor(kind="linear").fit(cyl, rng.uniform(-np.pi, np.pi, (200, 3)))
    return ori, parts


def _frames(body, n: int):
    from datagen.mocap.motions import builtin_motions
    from datagen.render import make_renderer
    from models.camera_rigs import default_rig
    from models.skeleton import skin

    cams = default_rig()
    rend = make_renderer("pyrender")
    h, t = body.bones()
    V = body.vertices()
    motions = {m.name: m for m in builtin_motions()}
    out = []
    for k in range(n):
        m = motions[("walk", "box", "arm_raise")[k % 3]]
        f = (7 * k) % m.n_frames
        root = m.root_position[f] * [0, 0, 1]
        verts = skin(V, h, body.weights_idx, body.weights_val, m.rotations[f], root)
        out.append(rend.render(verts, body.faces, cams))
    return cams, out


def run(artifacts=None, n_frames: int = 6, write: bool = True) -> dict:
    """Per-stage mean latency (ms) over ``n_frames`` frames after one warm-up frame; JSON to RESULTS."""
    from threadpoolctl import threadpool_limits

    from models.body import find_body_model, load_body_model
    from models.io_utils import write_json_atomic
    from models.pose import STAGES, PoseEstimator
    from models.skeleton_fit import SkeletonPrior

    rng = np.random.default_rng(0)
    with threadpool_limits(1):
        try:
            est = PoseEstimator.load(artifacts_root=artifacts)
            stand_in = False
            if hasattr(est.part_model, "estimator_") and hasattr(est.part_model.estimator_, "n_jobs"):
                est.part_model.estimator_.n_jobs = 1
        except Exception:  # noqa: BLE001 - any missing / unreadable artifact -> stand-ins
            ori, parts = _stand_ins(rng)
            est = PoseEstimator(ori, parts, SkeletonPrior.from_body(load_body_model(find_body_model())))
            stand_in = True
        body = load_body_model(find_body_model())
        cams, frames = _frames(body, n_frames + 1)
        times = []
        for i, masks in enumerate(frames):
            t0 = time.perf_counter()
            res = est.estimate(masks, cams)
            wall = time.perf_counter() - t0
            if i:
                times.append(dict(res.timings, wall=wall, voxels=len(res.hull)))
    stages = {s: 1000 * float(np.mean([t[s] for t in times])) for s in STAGES}
    total = 1000 * float(np.mean([t["wall"] for t in times]))
    out = {"per_frame_ms": stages, "total_ms": total, "frames_per_second": 1000.0 / total,
           "kinect_fps_reference": KINECT_FPS, "frames": len(times),
           "voxels_mean": float(np.mean([t["voxels"] for t in times])), "image": "4 x 640 x 480",
           "voxel_size_m": float(est.runtime["voxel_size"]), "shape_context_samples": est.descriptor_config.n_samples,
           "stand_in_models": stand_in, "threads": 1, "machine": platform.processor() or platform.machine(),
           "python": platform.python_version()}
    if write:
        write_json_atomic(RESULTS, out)
    return out


def main() -> None:
    import json

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--artifacts", default=None)
    p.add_argument("--frames", type=int, default=6)
    a = p.parse_args()
    print(json.dumps(run(a.artifacts, a.frames), indent=2))


if __name__ == "__main__":
    main()
