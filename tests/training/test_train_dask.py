"""The forest trained through joblib's Dask backend on a real LocalCluster equals the local one."""

from __future__ import annotations

import numpy as np
import pytest

from models.body.parts import N_PARTS
from training.fit import fit_parts

distributed = pytest.importorskip("distributed")


def test_dask_forest_equals_local():
    rng = np.random.default_rng(0)
    means = rng.gamma(0.5, 1.0, (N_PARTS, 1600))
    y = rng.integers(0, N_PARTS, 1500)
    X = (means[y] + rng.standard_normal((1500, 1600))).astype(np.float32)
    params = {"n_estimators": 16, "max_depth": 12}
    local = fit_parts(X, y, "rf", params=params, random_state=7, backend="local")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        with distributed.get_task_stream(client) as ts:
            remote = fit_parts(X, y, "rf", params=params, random_state=7, backend="dask",
                               scheduler=cluster.scheduler_address)
        workers = {t["worker"] for t in ts.data}
    assert len(ts.data) >= 2 and workers  # the trees really were fitted on the cluster's workers
    a, b = local.estimator_.estimators_, remote.estimator_.estimators_
    assert len(a) == len(b) == 16
    for ta, tb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ta.tree_.feature, tb.tree_.feature)
        np.testing.assert_array_equal(ta.tree_.threshold, tb.tree_.threshold)
        np.testing.assert_array_equal(ta.tree_.value, tb.tree_.value)
    # identical trees; the forest's threaded sum of tree probabilities may differ in the last bit
    pa, pb = local.predict_proba(X[:200]), remote.predict_proba(X[:200])
    np.testing.assert_allclose(pa, pb, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(pa.argmax(1), pb.argmax(1))
