"""Latency of the pose runtime per frame and stage on one core, the compiled paths against the reference
paths in the same run, and frames/s over a 100-frame sequence (with and without warm starts).

Paths: ``compiled`` (the default pipeline), ``compiled_no_containment`` (the same without the fit's
containment stage, ``FitConfig(alpha_hull=0)``: what that stage costs), ``compiled_refine`` /
``compiled_no_refine`` (the silhouette refinement, ``PoseSettings.refine``, on / off: stage ``refine``) and
the reference. Reference path:
``PoseEstimator(reference=True)`` (numpy octree carve, numpy float32 shape context, numpy mean-shift,
scipy's ``least_squares`` over numpy kinematics in the fit) with scikit-learn's own ``predict_proba`` for
the parts; compiled path: the numba kernels (the fit's solver too: MINPACK's lmder, the same steps) and
``models.estimators.forest.FlatForest``. Frames are interleaved between the paths (a load change on the
shared machine hits both alike); the shape contexts and part probabilities of the two paths are compared
bit for bit.

Input: the body model's mean body posed by built-in motions (numpy skinning), silhouettes rendered with
pyrender into the default 4-view rig at 640 x 480, carved at 15 mm (the paper's setting), 2000 samples.
Models: the trained ``orientation_rvm`` + ``parts_rf`` under the artifacts root when they load. Without
them (``trained_models: false``) orientation and classification are not measured: the true orientation
is given and the part probabilities are the sampled voxels' true labels (nearest posed vertex) blurred
by seeded noise (0.8 one-hot + 0.2 sparse Dirichlet(0.1)), so carve, descriptors, mean-shift and the fit
run on realistic inputs; the forest's latency is then bench_forest's.

Medians over frames; run under ``taskset -c 0`` for one core (the 1-minute load average is recorded
beside the numbers: above ~1.5 they are not the machine's).

    python -m bench.bench_pose [--artifacts DIR] [--frames N] [--sequence N]  -> bench/results/pose.json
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
GOAL_MS = 100.0


class _OracleParts:
    """Stand-in part classifier: returns the probabilities set for the current frame (see module doc)."""

    descriptor_config = None

    def __init__(self):
        self.next = None

    def predict_proba(self, sc):
        assert self.next is not None and len(self.next) == len(sc)
        return self.next


class _NoOrientation:
    def predict(self, cyl):
        raise RuntimeError("orientation is given in the stand-in benchmark")


def _scene(body, n: int, motion: str | None = None, stride: int = 7):
    """Rendered frames: list of (masks, rotations, root, posed vertices)."""
    from datagen.mocap.motions import make_motion
    from datagen.render import make_renderer
    from models.body.skeleton import skin
    from models.offline.camera_rigs import default_rig

    cams = default_rig()
    rend = make_renderer("pyrender")
    h, _ = body.bones()
    V = body.vertices()
    names = (motion,) if motion else ("walk", "box", "arm_raise")
    motions = {m: make_motion(m, max(n * stride, 60) if not motion else n, 30.0) for m in names}
    out = []
    for k in range(n):
        m = motions[names[k % len(names)]]
        f = k if motion else (stride * k) % m.n_frames
        root = m.root_position[f] * [0, 0, 1]  # walking on the spot, in the middle of the volume
        verts = skin(V, h, body.weights_idx, body.weights_val, m.rotations[f], root)
        out.append((rend.render(verts, body.faces, cams), m.rotations[f], root, verts))
    rend.close()
    return cams, out


def _truth(body, R, root):
    from models.body.skeleton import h36m_from_bones, pose_skeleton

    h, t = body.bones()
    return h36m_from_bones(*pose_skeleton(h, t, R, root))


def _run_frames(ests, body, cams, frames, trained: bool, seed: int = 0):
    """Estimate every frame with each (estimator, oracle) of ``ests`` in turn (interleaved, so a load
    change on the shared machine hits every path alike). Returns per path (timings dicts, joint errors m,
    hull ijk list)."""
    from datagen.frame.ground_truth import orientation_angles
    from datagen.frame.labels import label_voxels
    from models.descriptors.shape_context import sample_voxels

    rng = np.random.default_rng(seed)
    out = [([], [], [], []) for _ in ests]
    for masks, R, root, verts in frames:
        probs = None
        for (est, oracle), (times, errs, hulls, proba) in zip(ests, out, strict=True):
            t0 = time.perf_counter()
            if trained:
                res = est.estimate(masks, cams)
                wall = time.perf_counter() - t0
            else:
                hull = est.carve(masks, cams)
                tc = time.perf_counter() - t0
                if probs is None:  # the stand-in's input, the same for every path, not timed
                    pts = hull.centres()
                    idx = sample_voxels(len(pts), est.descriptor_config.n_samples, rng)
                    lab = label_voxels(pts[idx], verts, body.labels)
                    probs = idx, 0.8 * np.eye(31)[lab] + 0.2 * rng.dirichlet(np.full(31, 0.1), size=len(idx))
                oracle.next = probs[1]
                t1 = time.perf_counter()
                res = est.estimate_hull(hull, orientation=orientation_angles(R[0]), timings={"carve": tc},
                                        sample_index=probs[0], silhouettes=masks, cameras=cams)
                wall = tc + time.perf_counter() - t1
            times.append(dict(res.timings, wall=wall, voxels=len(res.hull)))
            errs.append(float(np.linalg.norm(res.joints - _truth(body, R, root), axis=1).mean()))
            hulls.append(res.hull.ijk)
            proba.append(res.probabilities)
    return out


def _median_ms(times, key):
    return round(1000 * float(np.median([t[key] for t in times])), 2)


def run(artifacts=None, n_frames: int = 8, n_sequence: int = 100, write: bool = True) -> dict:
    """Per-stage median latency (ms), both paths, and sequence frames/s; JSON to RESULTS."""
    from threadpoolctl import threadpool_limits

    from models.body.model import find_body_model, load_body_model
    from models.descriptors.shape_context import shape_context
    from models.fit.skeleton_fit import SkeletonPrior
    from models.pose.estimator import STAGES, PoseEstimator
    from models.store.files import write_json_atomic

    with threadpool_limits(1):
        try:
            base = PoseEstimator.load(artifacts_root=artifacts)
            trained = True
            if hasattr(base.part_model, "estimator_") and hasattr(base.part_model.estimator_, "n_jobs"):
                base.part_model.estimator_.n_jobs = 1
        except Exception as exc:  # noqa: BLE001 - any missing / unreadable artifact -> stand-ins
            print(f"bench_pose: no trained models ({type(exc).__name__}: {str(exc)[:120]}); orientation and "
                  "classification are not measured (true orientation, probabilities from true labels)")
            trained = False
        body = load_body_model(find_body_model(artifacts) if artifacts else None)
        prior = SkeletonPrior.from_body(body)
        zeros = np.zeros(body.n_components)

        if trained:
            from models.store import artifacts as store

            # the scikit-learn PartClassifier without the FlatForest: scikit-learn's own walk (the reference)
            sklearn_parts = store.load(base.cards["parts"]["name"], base.cards["parts"]["version"], root=artifacts)[0]
            sklearn_parts._forest = lambda attr="estimator_": None
            for est in (sklearn_parts.estimator_, getattr(sklearn_parts, "context_", None)):
                if hasattr(est, "n_jobs"):
                    est.n_jobs = 1

        def make(reference: bool, warm: bool = False, containment: bool = True, refine: bool | None = None):
            from dataclasses import replace

            from models.fit.skeleton_fit import FitConfig
            from models.pose.estimator import PoseSettings

            fit = FitConfig() if containment else FitConfig(alpha_hull=0.0)
            settings = base.settings if trained else PoseSettings()
            settings = settings if refine is None else replace(settings, refine=refine)
            if trained:
                e = PoseEstimator(base.orientation_model, sklearn_parts if reference else base.part_model, prior,
                                  runtime=settings, subject_coeffs=zeros, warm_start=warm, reference=reference,
                                  fit_config=fit)
                return e, None
            oracle = _OracleParts()
            e = PoseEstimator(_NoOrientation(), oracle, prior, runtime=settings, subject_coeffs=zeros, warm_start=warm,
                              reference=reference, fit_config=fit)
            return e, oracle

        cams, frames = _scene(body, n_frames + 1)
        # "compiled_no_containment": the fit without its containment stage (FitConfig.alpha_hull = 0), which
        # shows what that stage costs; "compiled_refine" / "compiled_no_refine": the silhouette refinement
        # (PoseSettings.refine) on / off whatever the default, its cost and its joint error
        names = ("reference", "compiled", "compiled_no_containment", "compiled_refine", "compiled_no_refine")
        runs = _run_frames([make(True), make(False), make(False, containment=False), make(False, refine=True),
                            make(False, refine=False)], body, cams, frames, trained)
        paths = {n: (t[1:], e[1:], h[1:], p[1:]) for n, (t, e, h, p) in zip(names, runs, strict=True)}  # 0: warm-up
        same_hulls = all(np.array_equal(a, b) for a, b in zip(paths["reference"][2], paths["compiled"][2],
                                                              strict=True))
        same_proba = all(np.array_equal(a, b) for a, b in zip(paths["reference"][3], paths["compiled"][3],
                                                              strict=True))
        # Shape contexts, bit for bit, on the frames' hulls.
        from models.hull.voxels import VoxelGrid

        sc_equal = True
        rng = np.random.default_rng(1)
        for ijk in paths["compiled"][2][:3]:
            pts = VoxelGrid(np.array([-1.5, -1.5, 0.0]), 0.015, ijk).centres()
            o, yaw = pts.mean(0), float(rng.uniform(-np.pi, np.pi))
            a = shape_context(pts, np.random.default_rng(2), o, yaw)
            b = shape_context(pts, np.random.default_rng(2), o, yaw, reference=True)
            sc_equal &= bool(np.array_equal(a.view(np.uint32), b.view(np.uint32)))

        measured = [s for s in STAGES if trained or s not in ("orientation", "classification")]
        per_path = {}
        for name, (times, errs, _, _) in paths.items():
            st = {s: _median_ms(times, s) for s in measured}
            per_path[name] = {"per_frame_ms": st, "sum_of_measured_stages_ms": round(sum(st.values()), 2),
                              "wall_ms": _median_ms(times, "wall"),
                              "joint_error_mm": round(1000 * float(np.mean(errs)), 3)}
        ratio = {s: round(per_path["reference"]["per_frame_ms"][s] / max(per_path["compiled"]["per_frame_ms"][s],
                                                                         1e-9), 2)
                 for s in measured}

        # A 100-frame sequence (consecutive walk frames at 30 fps); the reference path is left out (~3x the time).
        _, seq = _scene(body, n_sequence, motion="walk")
        sequence = {}
        kinds = (("compiled", False, False), ("compiled_warm_start", False, True))
        ests = [make(ref, warm) for _, ref, warm in kinds]
        _run_frames(ests, body, cams, seq[:1], trained)  # compile / warm caches, then reset
        for e, _ in ests:
            e.reset()
        t0 = time.perf_counter()
        runs = _run_frames(ests, body, cams, seq, trained)
        for (name, _, _), (times, errs, _, _) in zip(kinds, runs, strict=True):
            total = sum(t["wall"] for t in times)
            sequence[name] = {"frames": len(seq), "frames_per_second": round(len(seq) / total, 2),
                              "wall_ms_median": _median_ms(times, "wall"),
                              "per_frame_ms_median": {st: _median_ms(times, st) for st in measured},
                              "joint_error_mm": round(1000 * float(np.mean(errs)), 3)}
        sequence["bench_wall_s"] = round(time.perf_counter() - t0, 1)
    out = {
        "benchmark": "pose", "trained_models": trained,
        "measured_stages": measured,
        "not_measured": [] if trained else ["orientation", "classification (the forest: bench of the artifacts)"],
        "frames": len(paths["compiled"][0]), "image": "4 x 640 x 480", "voxel_size_m": 0.015,
        "shape_context_samples": 2000,
        "voxels_median": int(np.median([t["voxels"] for t in paths["compiled"][0]])),
        "paths": per_path, "speedup_reference_over_compiled": ratio,
        "hulls_identical": bool(same_hulls), "shape_contexts_bit_identical": bool(sc_equal),
        "part_probabilities_identical_sklearn_vs_flat_forest": bool(same_proba) if trained else None,
        "sequence": sequence, "goal_ms": GOAL_MS, "kinect_fps_reference": KINECT_FPS,
        "timing": "median over frames, one thread (threadpool_limits(1)); run under `taskset -c 0` for one core",
        "classification": ("reference: scikit-learn predict_proba (n_jobs=1); "
                           "compiled: models.estimators.forest.FlatForest" if trained else None),
        "load_average_1min": round(os.getloadavg()[0], 2), "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(), "python": platform.python_version(),
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if write:
        write_json_atomic(RESULTS, out)
    return out


def main() -> None:
    import json

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--artifacts", default=None)
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--sequence", type=int, default=100)
    a = p.parse_args()
    print(json.dumps(run(a.artifacts, a.frames, a.sequence), indent=2))


if __name__ == "__main__":
    main()
