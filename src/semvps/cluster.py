"""A Dask client for the jobs that run on a cluster (``localize-batch``, ``update-model --scheduler``).

``scheduler="local"``: a :class:`dask.distributed.LocalCluster` of ``n_workers`` processes on
127.0.0.1, one Dask thread each, whose ray casting and scoring use their share of the cores
(``$SEMVPS_THREADS`` = cores // workers: else n workers run n x cores threads); any other value
is the address of a running scheduler.
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from typing import Iterator

from .errors import SemvpsError
from .render import THREADS_ENV

__all__ = ["dask_client"]


def _line(e: BaseException) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


@contextmanager
def dask_client(scheduler: str, n_workers: int, engine_threads: int | None = None, *, what: str = "this job",
                error: type[Exception] = SemvpsError) -> Iterator[tuple[object, str]]:
    """(client, where): a LocalCluster of ``n_workers`` processes on 127.0.0.1 (each engine on
    ``engine_threads`` threads, default its share of the cores), or a running scheduler.
    Setup problems raise ``error`` naming ``what`` (the command)."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as e:
        raise error(f"{what} needs dask.distributed: pip install 'semvps[dask]'") from e
    cluster = None
    if scheduler == "local":
        if n_workers < 1:
            raise error(f"--workers {n_workers}: must be at least 1")
        share = int(engine_threads) if engine_threads else max(1, (os.cpu_count() or 1) // n_workers)
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=logging.ERROR, env={THREADS_ENV: str(share)})
        client, where = Client(cluster), f"dask LocalCluster ({n_workers} worker processes)"
    else:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as e:
            raise error(f"--scheduler {scheduler}: cannot connect to the Dask scheduler ({_line(e)})") from None
        where = f"dask {scheduler}"
    try:
        yield client, where
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
