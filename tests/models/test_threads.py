"""A pose process holds BLAS to one thread unless the user chose otherwise."""

from __future__ import annotations

import json
import os
import subprocess
import sys

_CHILD = ("import json; from models.threads import one_blas_thread; one_blas_thread(); import numpy; "
          "from threadpoolctl import threadpool_info; "
          "print(json.dumps([i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']))")


def _blas_threads(**env) -> list[int]:
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                             "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", _CHILD], env={**clean, **env}, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


def test_one_blas_thread_and_the_users_setting_wins():
    assert _blas_threads() == [1]
    if len(os.sched_getaffinity(0)) >= 2:            # OpenBLAS caps its threads at the usable cores
        assert _blas_threads(OPENBLAS_NUM_THREADS="2") == [2]
