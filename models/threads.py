"""How a pose process uses threads: one BLAS thread, parallel frames in processes.

Importing this module imports no numeric library, so it can run before numpy is. The number of BLAS
threads can change the last bits of a frame's matrix products (the refinement's normal equations), so
results are the same bytes for the same thread count: the pose verbs and every process of a sequence use one.
"""

from __future__ import annotations

import os

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """Hold numpy's BLAS to one thread in this process, unless the user set it: a pose verb's matrices are
    small (a frame's 66 x 66 normal equations), so a second BLAS thread only spins (a 90-frame sequence
    spent 10 s of system time for the same wall time) and sequences run frames in worker processes
    instead. Takes effect only before numpy is imported: the verbs call it first (the parser imports none)."""
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


def one_blas_thread_now():
    """The same for a process whose numpy is loaded (a library caller, a forked worker): a context manager
    (``threadpoolctl``) that holds BLAS to one thread while it is open; calling it and not closing it holds
    it for good."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(1)
