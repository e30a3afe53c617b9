"""OrientationRegressor: sin/cos -> PCA -> regressor -> atan2 round trip, both kinds, clone/pickle."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from sklearn.base import clone

from models.orientation import OrientationRegressor, angles_to_sincos, sincos_to_angles, wrap_angle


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
