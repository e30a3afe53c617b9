"""Front/back resolution downstream of the orientation regressor: score yaw hypotheses by part confidence.

A near-symmetric hull gives the cylindrical descriptor little to tell front from back, so a regressor can
be right up to 180 degrees. The part classifier can: its shape contexts are taken in the human frame, so
with the wrong yaw the left arm's voxels look like a right arm seen from behind, and the forest is less
sure. Each hypothesis (the regressor's yaw, its 180-degree flip, and a few offsets around both) gets the
mean log of the classifier's top probability over the sampled voxels; an optional continuity term
penalises yaw jumps from the previous frame of a sequence. The best-scoring yaw replaces the predicted one.

``PoseEstimator.estimate_hull`` calls it (through ``PoseEstimator.hypothesis_yaw``, which keeps the previous
frame's yaw and forgets it on ``reset()``) when ``PoseSettings.yaw_hypotheses`` is on, after the voxel
sample is drawn and before the shape contexts. This module keeps no state.
"""

from __future__ import annotations

import numpy as np

from models.body.rotations import yaw_matrix
from models.descriptors.shape_context import shape_context

__all__ = ["DEFAULT_OFFSETS_DEG", "yaw_candidates", "score_yaws", "resolve_yaw"]

#: Offsets tried around the predicted yaw and around its flip (degrees): with both, a 30-degree ring, because
#: a regressor that never saw a turn can be off by 90 degrees, not only by 180.
DEFAULT_OFFSETS_DEG = (0.0, -30.0, 30.0, -60.0, 60.0, -90.0, 90.0)
#: After the best hypothesis, its neighbours this many degrees either side are scored too.
DEFAULT_REFINE_DEG = 10.0


def _wrap(a):
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi


def yaw_candidates(yaw: float, offsets_deg=DEFAULT_OFFSETS_DEG, flip: bool = True) -> np.ndarray:
    """(K,) distinct wrapped yaws: ``yaw + offsets`` and, with ``flip``, ``yaw + 180 deg + offsets``; the first
    is ``yaw``."""
    base = [yaw] + ([yaw + np.pi] if flip else [])
    out: list[float] = []
    for a in _wrap([b + np.radians(o) for b in base for o in offsets_deg]):
        if not any(abs(_wrap(a - b)) < 1e-6 for b in out):
            out.append(float(a))
    return np.array(out)


def score_yaws(points, sample_index, yaws, part_model, descriptor_config, root_offset, hull=None) -> np.ndarray:
    """(K,) mean log top-part probability of the sampled voxels, shape contexts taken with each yaw.
    hull: the VoxelGrid of ``points``, for a classifier that also takes the (yaw-free) geodesic features."""
    from models.descriptors.voxel_features import feature_config_of, voxel_features

    pts = np.asarray(points, dtype=np.float64)
    idx = np.asarray(sample_index)
    centroid = pts.mean(axis=0)
    off = np.asarray(root_offset, dtype=np.float64)
    out = np.empty(len(yaws))
    fcfg = feature_config_of(part_model)
    block = (None if fcfg is None or hull is None
             else np.tile(voxel_features(hull.ijk, hull.size, idx, fcfg), fcfg.repeat))   # the same for every yaw
    for k, yaw in enumerate(yaws):
        root = centroid + yaw_matrix(float(yaw)) @ off
        sc = shape_context(pts, idx, root, float(yaw), config=descriptor_config)
        proba = np.asarray(part_model.predict_proba(sc if block is None else np.hstack([sc, block])))
        out[k] = float(np.mean(np.log(np.maximum(proba.max(axis=1), 1e-6))))
    return out


def _or(value, default):
    return default if value is None else value


def resolve_yaw(estimator, points, sample_index, angles, offsets_deg=None, continuity: float | None = None,
                refine_deg: float | None = None, previous: float | None = None, hull=None):
    """(angles, yaw, Rz, root) with the yaw of the best hypothesis (see module docstring).

    estimator: anything with ``part_model``, ``descriptor_config`` and ``settings`` (a ``PoseSettings``:
    ``root_offset``, ``yaw_offsets_deg``, ``yaw_refine_deg``, ``yaw_continuity``; the arguments override
    them). previous: the previous frame's yaw; with a continuity > 0 (score lost per radian of jump from
    it) that yaw and its +-``yaw_refine_deg`` neighbours are candidates too.
    Cost: one classifier pass per hypothesis (14 by default) instead of one.
    """
    rt = estimator.settings
    offsets = _or(offsets_deg, _or(rt.yaw_offsets_deg, DEFAULT_OFFSETS_DEG))
    lam = float(_or(continuity, _or(rt.yaw_continuity, 0.0)))
    angles = np.array(angles, dtype=np.float64)
    refine = float(_or(refine_deg, _or(rt.yaw_refine_deg, DEFAULT_REFINE_DEG)))
    prev = previous

    def best_of(yaws):
        scores = score_yaws(points, sample_index, yaws, estimator.part_model, estimator.descriptor_config,
                            rt.root_offset, hull=hull)
        if prev is not None and lam > 0:
            scores = scores - lam * np.abs(_wrap(yaws - prev))
        k = int(np.argmax(scores))
        return float(yaws[k]), float(scores[k])

    cands = yaw_candidates(float(angles[2]), offsets)
    if prev is not None and lam > 0:             # staying put must be a candidate for continuity to matter
        cands = np.r_[cands, _wrap(prev + np.radians([0.0, -refine, refine]))]
    best, score = best_of(cands)
    if refine > 0:
        near, near_score = best_of(_wrap(best + np.radians([-refine, refine])))
        if near_score > score:
            best = near
    angles[2] = best
    Rz = yaw_matrix(best)
    root = np.asarray(points, dtype=np.float64).mean(axis=0) + Rz @ np.asarray(rt.root_offset, dtype=np.float64)
    return angles, best, Rz, root
