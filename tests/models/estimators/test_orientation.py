"""OrientationRegressor: sin/cos -> PCA -> regressor -> atan2 round trip, both kinds, clone/pickle."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from sklearn.base import clone

from models.estimators.orientation import OrientationRegressor, angles_to_sincos, sincos_to_angles, wrap_angle


def _data(n, rng):
    yaw = rng.uniform(-np.pi, np.pi, n)
    ang = np.stack([rng.normal(0, 0.1, n), rng.normal(0, 0.1, n), yaw], axis=1)
    W = np.random.default_rng(99).normal(size=(6, 400))
    X = np.abs(angles_to_sincos(ang) @ W) + 0.01 * rng.standard_normal((n, 400))
    return X, ang


def test_sincos_round_trip_and_wrap():
    a = np.array([[0.1, -3.0, 3.1]])
    np.testing.assert_allclose(sincos_to_angles(angles_to_sincos(a)), a)
    np.testing.assert_allclose(wrap_angle(np.radians([359.0, -359.0, 180.0])), np.radians([-1.0, 1.0, -180.0]))


@pytest.mark.parametrize("kind", ["linear", "rvm"])
def test_fit_predict_yaw(kind):
    rng = np.random.default_rng(0)
    X, y = _data(300, rng)
    Xt, yt = _data(100, rng)
    m = OrientationRegressor(kind=kind).fit(X, y)
    p = m.predict(Xt)
    assert p.shape == (100, 3) and np.all(np.abs(p) <= np.pi)
    yaw_err = np.degrees(np.abs(wrap_angle(p[:, 2] - yt[:, 2]))).mean()
    assert yaw_err < 10, yaw_err
    # the fitted object carries everything inference needs
    m2 = pickle.loads(pickle.dumps(m))
    np.testing.assert_allclose(m2.predict(Xt), p)
    assert m.pca_.n_components_ == 3
    if kind == "rvm":
        assert 0 < m.n_relevance_vectors_ < 300
    else:
        assert m.n_relevance_vectors_ is None
    c = clone(m)
    assert c.get_params() == m.get_params() and not hasattr(c, "regressor_")


def test_bad_kind_and_targets():
    X = np.zeros((5, 4))
    with pytest.raises(ValueError, match="kind"):
        OrientationRegressor(kind="svr").fit(X, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="angles"):
        OrientationRegressor(kind="linear").fit(X, np.zeros(5))


def _body(rng, yaw):
    """A torso with a nose, arms and feet forward (asymmetric front/back), turned by ``yaw``: hull points."""
    t = rng.normal(size=(1500, 3)) * [0.17, 0.10, 0.30] + [0, 0, 1.1]
    nose = rng.normal(size=(120, 3)) * 0.03 + [0, -0.14, 1.6]
    arm = rng.normal(size=(300, 3)) * [0.03, 0.15, 0.03] + [0.22, -0.18, 1.3]
    feet = rng.normal(size=(200, 3)) * [0.12, 0.06, 0.02] + [0, -0.08, 0.03]
    p = np.concatenate([t, nose, arm, feet])
    c, s = np.cos(yaw), np.sin(yaw)
    return p @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [0.4, -0.3, 0]


def _turning_data(yaws, rng):
    from models.descriptors.shape_context import cylindrical_descriptor

    X = np.stack([cylindrical_descriptor(_body(rng, a)) for a in yaws])
    return X, np.stack([np.zeros_like(yaws), np.zeros_like(yaws), yaws], axis=1)


@pytest.mark.parametrize("kind", ["linear", "rvm"])
def test_turn_rolls_make_unseen_headings_work(kind):
    """Trained only on headings within 40 deg of -Y, asked about every heading: the rolled model holds,
    the plain one cannot know the headings it never saw."""
    rng = np.random.default_rng(3)
    X, y = _turning_data(rng.uniform(-0.7, 0.7, 120), rng)
    Xt, yt = _turning_data(rng.uniform(-np.pi, np.pi, 60), rng)
    errs = {}
    for bins in (0, 8):
        m = OrientationRegressor(kind=kind, angular_bins=bins, max_samples=600 if kind == "rvm" else None).fit(X, y)
        errs[bins] = np.degrees(np.abs(wrap_angle(m.predict(Xt)[:, 2] - yt[:, 2]))).mean()
    assert errs[8] < 25 and errs[0] > 60, errs


def test_turn_rolls_are_exactly_equivariant():
    rng = np.random.default_rng(4)
    X, y = _turning_data(rng.uniform(-np.pi, np.pi, 80), rng)
    m = OrientationRegressor(kind="linear", angular_bins=8).fit(X, y)
    p = m.predict(X[:10])
    for k in (1, 3):
        rolled = np.roll(X[:10].reshape(10, -1, 8), k, axis=2).reshape(10, -1)
        q = m.predict(rolled)
        np.testing.assert_allclose(wrap_angle(q[:, 2] - p[:, 2] - k * np.pi / 4), 0, atol=1e-9)
        np.testing.assert_allclose(q[:, :2], p[:, :2], atol=1e-9)
    with pytest.raises(ValueError, match="angular_bins"):
        OrientationRegressor(kind="linear", angular_bins=7).fit(X, y)


def test_canonical_rvm_is_exactly_equivariant_and_round_trips(tmp_path):
    """The RVM in the ridge's canonical frame: a whole-bin turn of the input turns the yaw by that much and
    leaves pitch and roll; the model file rebuilds the same predictions."""
    from models.store.artifacts import load, save

    rng = np.random.default_rng(5)
    X, y = _turning_data(rng.uniform(-np.pi, np.pi, 80), rng)
    m = OrientationRegressor(kind="rvm", angular_bins=8, n_components=6,
                             rvm_params={"gamma": 0.001, "noise": 0.5}).fit(X, y)
    assert m.stage1_.kind == "linear" and m.canonical_offsets_.tolist() == [-1, 0, 1]
    assert m.n_train_rows_ == 3 * 80 and m.pca_.n_components_ == 6
    assert m.regressor_.converged_ and 0 < m.n_relevance_vectors_ < 0.25 * m.n_train_rows_
    p = m.predict(X[:10])
    for k in (1, 3, 4):
        rolled = np.roll(X[:10].reshape(10, -1, 8), k, axis=2).reshape(10, -1)
        q = m.predict(rolled)
        np.testing.assert_allclose(wrap_angle(q[:, 2] - p[:, 2] - k * np.pi / 4), 0, atol=1e-9)
        np.testing.assert_allclose(q[:, :2], p[:, :2], atol=1e-9)
    save(m, "orientation_rvm", tmp_path)
    back, _ = load("orientation_rvm", root=tmp_path)
    np.testing.assert_array_equal(back.predict(X[:10]), p)


def test_canonical_rows_roll_each_frame_to_its_heading():
    """Each frame's rows are its descriptor rolled to the whole bins around its out-of-fold ridge heading,
    the yaw turned with it, so the rows of a frame at its true heading carry a yaw within half a bin of
    zero plus the ridge's error."""
    rng = np.random.default_rng(6)
    X, y = _turning_data(rng.uniform(-np.pi, np.pi, 60), rng)
    m = OrientationRegressor(kind="rvm", angular_bins=8)
    R, T = m._canonical_rows(X, y, groups=np.repeat(np.arange(12), 5))
    assert R.shape == (180, X.shape[1]) and T.shape == (180, 3)
    centre = T[60:120]                       # offset 0: turned to the ridge's heading
    assert np.median(np.degrees(np.abs(wrap_angle(centre[:, 2])))) < 22.5
    np.testing.assert_allclose(wrap_angle(T[:60, 2] - centre[:, 2]), -np.pi / 4, atol=1e-12)
    turn = wrap_angle(centre[:, 2] - y[:, 2]) / (np.pi / 4)
    k = np.round(turn).astype(int)
    np.testing.assert_allclose(turn, k, atol=1e-9)                     # whole bins
    np.testing.assert_array_equal(T[:, :2], np.tile(y[:, :2], (3, 1)))  # pitch and roll untouched
    np.testing.assert_array_equal(R[60:120], m._roll_rows(X, k))
    np.testing.assert_array_equal(m._roll_rows(X[:2], np.array([3, 3])),
                                  np.roll(X[:2].reshape(2, -1, 8), 3, axis=2).reshape(2, -1))
