"""The service's host BLAS runs one thread, in every thread of the process (:func:`pin_blas_threads`).

Why: OpenBLAS's float32 GEMM gives other bits with 2 threads than with 1 on the fast scorer's
skinny products (measured: ``(6, 13, 2976) @ (6, 2976, 15)`` differs by 1.8e-4, 4.7e-7 relative),
so a search's answer depended on the BLAS thread count it ran under.  The search asks for one
thread (:func:`semvps.search.backends.limit_blas_threads`, through threadpoolctl), but
threadpoolctl (3.8) lets only its *controlling thread*, the first that set a limit, change a
pthreads OpenBLAS's limit, silently ignoring every other thread; a standalone limit never hands
that control back.  So the worker thread that searched first ran its searches with one BLAS
thread and every other worker (the other replica's, a second worker of the same pool) with the
default: two replicas answered one session's frames ~1e-8 m apart, and one replica did too
whenever a request landed on another worker than the first.  Pinned here once per process with
OpenBLAS's own process-wide setter (no controlling thread), every worker computes the same bits,
and the search's own limit is then a no-op (it restores the pinned value).  The service's
parallelism is its workers and the scorer's and ray caster's threads, not BLAS's.
"""

from __future__ import annotations

__all__ = ["pin_blas_threads", "SERVICE_BLAS_THREADS"]

#: BLAS threads of a serving process (each worker's products run single-threaded).
SERVICE_BLAS_THREADS = 1


def pin_blas_threads(n: int = SERVICE_BLAS_THREADS) -> int:
    """Set every loaded BLAS to ``n`` threads, process-wide and from any thread: each OpenBLAS
    through its own ``openblas_set_num_threads`` (threadpoolctl ignores a thread that is not its
    controlling one), other BLAS libraries (MKL, BLIS) through threadpoolctl when it is installed.
    Returns the number of libraries set (0: none found, nothing to pin)."""
    from ..search.backends import _openblas_controls

    if int(n) < 1:
        raise ValueError(f"BLAS threads must be >= 1, got {n}")
    controls = _openblas_controls()
    for _, set_threads in controls:
        set_threads(int(n))
    count = len(controls)
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return count
    blas = ThreadpoolController().select(user_api="blas")
    apis = sorted({c.internal_api for c in blas.lib_controllers} - {"openblas"})
    if not apis:
        return count
    others = blas.select(internal_api=apis)
    others.limit(limits=int(n))  # standalone: kept for the process's life
    return count + len(others.lib_controllers)
