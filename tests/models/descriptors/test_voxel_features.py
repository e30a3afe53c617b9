"""Geodesic voxel features: distances on known shapes, invariance to heading, translation and voxel order."""

import numpy as np
import pytest

from models.descriptors.voxel_features import (
    BASELINE,
    FEATURE_SETS,
    VoxelFeatureConfig,
    feature_names,
    part_inputs,
    voxel_features,
)

VS = 0.015
COL = {n: i for i, n in enumerate(feature_names())}


def _box(lo, hi):
    g = np.mgrid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].reshape(3, -1).T
    return g


def _body():
    """A blocky asymmetric figure, Z up: legs, torso, head, a long right arm out sideways and a short
    left arm hanging down; voxel units."""
    parts = [_box((0, 0, 0), (4, 4, 40)), _box((8, 0, 0), (12, 4, 40)),        # legs
             _box((0, 0, 40), (12, 6, 70)),                                      # torso
             _box((4, 1, 72), (9, 6, 80)), _box((5, 2, 70), (8, 5, 72)),         # head and neck
             _box((12, 1, 64), (42, 4, 67)),                                     # right arm, 30 long
             _box((-3, 1, 50), (0, 4, 70))]                                      # left arm, 20 down
    return np.unique(np.concatenate(parts), axis=0).astype(np.int16)


def test_extremities_and_geodesics_on_a_known_figure():
    ijk = _body()
    f = voxel_features(ijk, VS)
    assert f.shape == (len(ijk), 18) and f.dtype == np.float32
    height = (ijk[:, 2].max() + 1 - ijk[:, 2].min()) * VS
    # the right arm's tip: the farthest point from the centre, an extremity (distance 0 to it)
    tip = np.flatnonzero(ijk[:, 0] == 41)
    cell = VoxelFeatureConfig().cell * VS
    assert f[tip, COL["geodesic_nearest_extremity"]].min() * height < 2 * cell
    # its path from the centre runs along the arm: longer than the straight line, by the detour up the torso
    g = f[tip, COL["geodesic_root"]] * height
    straight = np.linalg.norm((ijk[tip] - (ijk.mean(0) - 0.5)) * VS, axis=1)
    assert np.all(g >= straight - 2 * cell) and np.all(g < 1.6 * straight)
    # the feet's voxels are nearest an extremity at the floor; the head's, one at the top
    feet = np.flatnonzero(ijk[:, 2] == 0)
    assert np.all(f[feet, COL["nearest_extremity_height"]] < 0.05)
    top = np.flatnonzero(ijk[:, 2] == 79)
    assert np.all(f[top, COL["nearest_extremity_height"]] > 0.95)
    np.testing.assert_allclose(f[:, COL["height_m"]], ijk[:, 2] * VS, atol=1e-6)
    np.testing.assert_allclose(f[:, COL["height"]], ijk[:, 2] * VS / height, atol=1e-6)
    np.testing.assert_allclose(f[:, COL["hull_height_m"]], height, atol=1e-6)
    np.testing.assert_allclose(f[:, COL["geodesic_root_m"]], f[:, COL["geodesic_root"]] * height, rtol=1e-5)


def test_unchanged_by_heading_translation_and_voxel_order():
    ijk = _body().astype(np.int64)
    rows = np.random.default_rng(0).choice(len(ijk), 500, replace=False)
    f = voxel_features(ijk, VS, rows)
    # a quarter turn about Z and a shift that keeps the voxels of each cell together (cells of 2 or 3)
    turned = np.stack([-ijk[:, 1] + 11, ijk[:, 0] + 6, ijk[:, 2] + 102], axis=1)
    np.testing.assert_allclose(voxel_features(turned, VS, rows), f, atol=1e-5)
    perm = np.random.default_rng(1).permutation(len(ijk))
    np.testing.assert_array_equal(voxel_features(ijk[perm], VS, np.argsort(perm)[rows]), f)


def test_debris_is_never_an_extremity():
    ijk = _body()
    debris = np.array([[60, 60, 75]], dtype=np.int16)      # a voxel carved far from the figure
    with_debris = np.concatenate([ijk, debris])
    f = voxel_features(with_debris, VS)
    alone = voxel_features(ijk, VS)
    np.testing.assert_allclose(f[:-1], alone, atol=1e-3)         # the centroid moves by 1/len(ijk) of it
    assert f[-1, COL["geodesic_nearest_extremity"]] > 0.2      # straight-line stand-in, not 0


def test_part_inputs_layout_and_baseline():
    ijk = _body()
    rows = np.arange(0, len(ijk), 7)
    sc = np.random.default_rng(2).random((len(rows), 1600)).astype(np.float32)
    assert part_inputs(sc, ijk, VS, rows, None) is not None
    np.testing.assert_array_equal(part_inputs(sc, ijk, VS, rows, None), sc)
    cfg = VoxelFeatureConfig()
    x = part_inputs(sc, ijk, VS, rows, cfg)
    assert x.shape == (len(rows), 1600 + cfg.dim) and cfg.dim == 18 * 4
    np.testing.assert_array_equal(x[:, :1600], sc)
    for k in range(cfg.repeat):
        np.testing.assert_array_equal(x[:, 1600 + 18 * k:1600 + 18 * (k + 1)], voxel_features(ijk, VS, rows))
    with pytest.raises(ValueError, match="shape-context rows"):
        part_inputs(sc[:-1], ijk, VS, rows, cfg)
    assert FEATURE_SETS[0] == BASELINE


def test_config_round_trip_and_validation():
    cfg = VoxelFeatureConfig(cell=3, n_extremities=4, repeat=2)
    assert VoxelFeatureConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.n_features == 17 and cfg.dim == 34 and len(feature_names(cfg)) == 17
    with pytest.raises(ValueError, match="'cell'"):
        VoxelFeatureConfig(cell=0)
    with pytest.raises(ValueError, match="unknown"):
        VoxelFeatureConfig.from_dict({"cells": 2})
    with pytest.raises(ValueError, match="integer"):
        voxel_features(np.zeros((3, 3)), VS)


def test_part_inputs_for_follows_the_models_recorded_settings():
    from types import SimpleNamespace

    from models.descriptors.voxel_features import input_width, part_inputs_for
    from models.hull.voxels import VoxelGrid

    hull = VoxelGrid(np.zeros(3), VS, _body())
    rows = np.arange(0, len(hull), 11)
    sc = np.random.default_rng(3).random((len(rows), 1600)).astype(np.float32)
    paper = SimpleNamespace()                                        # no voxel_features_: the paper's inputs
    assert part_inputs_for(paper, sc, hull, rows) is sc and input_width(paper, 1600) == 1600
    cfg = VoxelFeatureConfig(cell=3, repeat=2)
    for recorded in (cfg, cfg.to_dict()):                            # as fitted, or as loaded from a file
        model = SimpleNamespace(voxel_features_=recorded)
        np.testing.assert_array_equal(part_inputs_for(model, sc, hull, rows),
                                      part_inputs(sc, hull.ijk, hull.size, rows, cfg))
        assert input_width(model, 1600) == 1600 + 2 * 18
