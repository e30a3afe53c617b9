"""One dataset frame: pose (Blender, or numpy skinning for other renderers) -> 4 silhouettes -> (noise) ->
carve -> part labels -> descriptors.

Carving and descriptors are the ``models`` functions the runtime uses, so training data and inference
see identical features. The shape context is computed in the human frame of the *ground-truth* root
(Hips head) and yaw: at training time the frame is known; at inference the estimated one replaces it.
Each stage is timed (seconds) so the benchmark can say what bounds generation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from datagen.frame.ground_truth import ground_truth
from datagen.frame.labels import label_voxels
from datagen.frame.noise import apply_noise
from models.body.skeleton import skin
from models.descriptors.shape_context import cylindrical_descriptor, sample_voxels, shape_context
from models.hull.carve import carve

try:  # a scikit-learn dependency; without it only speed is lost
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None


@dataclass
class FrameResult:
    """Everything one frame stores (see docs/dataset_format.md); arrays in metres / radians."""

    frame: int
    shape: np.ndarray            # (K,) float
    orientation: np.ndarray      # (3,) radians
    root: np.ndarray             # (3,) metres
    joints: np.ndarray           # (17, 3) metres
    heads: np.ndarray            # (31, 3) metres
    tails: np.ndarray            # (31, 3) metres
    rotations: np.ndarray        # (31, 3, 3)
    cylindrical: np.ndarray      # (400,)
    grid_origin: np.ndarray      # (3,) metres
    ijk: np.ndarray              # (N, 3) int16
    label: np.ndarray            # (N,) int8
    sample_index: np.ndarray     # (S,) int32 rows within this frame's voxels
    sample_label: np.ndarray     # (S,) int8
    shape_context: np.ndarray | None  # (S, sc_dim) float16; None when not computed (format 2)
    masks: list | None = None    # per camera (H, W) bool, when silhouettes are stored
    timings: dict = field(default_factory=dict)


class SubjectScene:
    """One subject in one process: its rest body, a poser, a renderer and the rig.

    The poser is Blender's armature for the Blender renderer (what it renders is Blender's own mesh), and
    the numpy linear-blend skinning (``models.body.skeleton.skin``, equal to Blender's to 0.0005 mm) for any
    other renderer, so pyrender generation never imports bpy. Build one per (process, subject);
    :meth:`close` resets Blender (when used) so the next subject starts clean.

    threads: Blender's render threads, and the BLAS threads of the process while the scene is open. A
    dataset worker runs per core, where a second BLAS thread only has to be woken on a busy core: with
    two, the 4x4 inverse pyrender takes per view cost ~1.7 ms instead of microseconds on a loaded
    2-core machine. Thread counts change no result (BLAS splits work by output block).
    """

    def __init__(self, body_model, coeffs, cameras, renderer: str = "blender", threads: int = 1):
        from datagen.render import make_renderer

        self.body = body_model
        self.coeffs = np.asarray(coeffs, dtype=np.float64)
        self.cameras = list(cameras)
        self.rest_vertices = body_model.vertices(self.coeffs)
        self.rest_heads, self.rest_tails = body_model.bones(self.coeffs)
        self.blender = None
        if renderer == "blender":
            from datagen.blender import scene as blender_scene

            blender_scene.reset()
            self.blender = blender_scene.build_body(self.rest_vertices, body_model.faces, self.rest_heads,
                                                    self.rest_tails, body_model.roll, body_model.weights_idx,
                                                    body_model.weights_val)
        kw = {"threads": threads} if renderer == "blender" else {}
        self.renderer = make_renderer(renderer, **kw)
        self._blas = threadpool_limits(limits=threads, user_api="blas") if threadpool_limits else None

    def pose(self, rotations, root_position) -> np.ndarray:
        """(V, 3) posed vertices, metres, world: rotations (31, 3, 3) project convention, root (3,)."""
        if self.blender is not None:
            return self.blender.pose(rotations, root_position)[0]
        return skin(self.rest_vertices, self.rest_heads, self.body.weights_idx, self.body.weights_val,
                    np.asarray(rotations, dtype=np.float64), np.asarray(root_position, dtype=np.float64))

    def close(self) -> None:
        if self._blas is not None:
            self._blas.restore_original_limits()
            self._blas = None
        if self.blender is not None:
            from datagen.blender import scene as blender_scene

            blender_scene.reset()
            self.blender = None


def process_frame(scene: SubjectScene, frame: int, rotations, root_position, rng: np.random.Generator,
                  noise, carve_cfg, descriptors, keep_masks: bool = False, reference: bool = False,
                  shape_contexts: bool = True) -> FrameResult:
    """rotations (31, 3, 3) project convention; root_position (3,) metres; rng drives noise + sampling.

    shape_contexts: compute them (``FrameResult.shape_context``). Format-2 shards do not store them
    (readers recompute them from the voxels and sample indices), so the builder passes False; they draw
    nothing from ``rng``, so every stored array is the same either way.

    reference: every stage on its numpy reference path (whole-image noise, numpy octree, scipy's default
    KD-tree, numpy shape context): the same frame, for the benchmark's before / after comparison."""
    t = {}
    t0 = time.perf_counter()
    vertices = scene.pose(rotations, root_position)
    t["pose"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    masks = scene.renderer.render(vertices, scene.body.faces, scene.cameras)
    t["render"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if noise.enabled:
        masks = [apply_noise(m, noise, rng, reference=reference) for m in masks]
    t["noise"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    lo, hi = (np.asarray(b, dtype=np.float64) for b in carve_cfg.bounds)
    grid = carve(masks, scene.cameras, bounds=(lo, hi), leaf_size=carve_cfg.voxel_size, reference=reference)
    t["carve"] = time.perf_counter() - t0
    if len(grid) < 2:
        raise RuntimeError(f"frame {frame}: the visual hull has {len(grid)} voxels; is the body inside "
                           f"the carve bounds {carve_cfg.bounds} and seen by every camera?")

    t0 = time.perf_counter()
    centres = grid.centres()
    labels = label_voxels(centres, vertices, scene.body.labels, reference=reference)
    gt = ground_truth(scene.rest_heads, scene.rest_tails, rotations, root_position, scene.coeffs)
    t["label"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    cyl = cylindrical_descriptor(centres, descriptors)
    idx = sample_voxels(len(grid), descriptors.n_samples, rng)
    sc = shape_context(centres, idx, gt.root, gt.yaw, config=descriptors, reference=reference) \
        if shape_contexts else None
    t["descriptors"] = time.perf_counter() - t0

    return FrameResult(
        frame=int(frame), shape=gt.shape, orientation=gt.orientation, root=gt.root, joints=gt.joints,
        heads=gt.heads, tails=gt.tails, rotations=np.asarray(rotations, dtype=np.float64),
        cylindrical=cyl, grid_origin=grid.origin, ijk=grid.ijk.astype(np.int16), label=labels,
        sample_index=idx.astype(np.int32), sample_label=labels[idx],
        shape_context=None if sc is None else sc.astype(np.float16),
        masks=[np.asarray(m, dtype=bool) for m in masks] if keep_masks else None, timings=t,
    )
