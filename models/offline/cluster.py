"""One way to get a Dask client, for dataset generation and forest training alike.

``distributed`` is imported inside the call, so ``import models`` stays light. Without a scheduler
address a ``LocalCluster`` of single-threaded worker processes is started on loopback (no dashboard,
random free ports, so parallel test runs never fight over 8786/8787) and waited for: the client only
returns once every worker has joined, which makes task placement and start-up independent of load.
"""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int = 2, timeout: float = 120.0):
    """Yield a ``distributed.Client`` for ``scheduler`` (``tcp://HOST:8786``) or a fresh local cluster."""
    from distributed import Client, LocalCluster

    cluster = None
    if scheduler:
        client = Client(scheduler, timeout=timeout)
    else:
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                               death_timeout=timeout)
        client = Client(cluster, timeout=timeout)
        client.wait_for_workers(int(workers), timeout=timeout)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
