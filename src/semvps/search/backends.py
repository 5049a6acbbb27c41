"""Array backends for the fast scorer's candidate side (:mod:`semvps.search.fast`).

The fast scorer's heavy work is array code written against a numpy-compatible module
``xp``: building the candidates' label/boundary/dilated-boundary maps, expanding them into
per-class float maps and the batched matrix products with the query's Toeplitz stacks.
The query side (a few small arrays) is always prepared with numpy and moved over once.

Backends:

* ``"numpy"`` (default, the reference): numpy + the BLAS numpy links to; runs everywhere.
* ``"cupy"`` (optional, GPU): the same code on CuPy arrays.  CuPy is imported only when
  this backend is asked for; without it (or without a CUDA device) :func:`get_backend`
  raises :class:`BackendUnavailable` saying how to install it.  This backend is kept
  deliberately small (it is the numpy code with ``xp = cupy``) and is not exercised by
  the test suite, which runs without a GPU.

A torch backend is not provided: torch's array API differs from numpy's enough (``take``,
``roll``, dtype names) that it would be a second implementation rather than a backend.
"""

from __future__ import annotations

import contextlib
import threading
import ctypes
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from ..errors import BackendUnavailable  # defined there, re-exported here

__all__ = ["Backend", "BackendUnavailable", "BACKENDS", "get_backend", "limit_blas_threads"]

#: Names accepted by :func:`get_backend`.
BACKENDS: tuple[str, ...] = ("numpy", "cupy")


@dataclass(frozen=True)
class Backend:
    """A numpy-compatible array module plus host<->device transfers."""

    name: str
    xp: ModuleType

    def asarray(self, a, dtype=None):
        """Host (numpy) array -> backend array (no copy for numpy when the dtype matches)."""
        return self.xp.asarray(a, dtype=dtype)

    def to_numpy(self, a) -> np.ndarray:
        """Backend array -> numpy array on the host."""
        if self.name == "numpy":
            return np.asarray(a)
        return self.xp.asnumpy(a)


def get_backend(name: str | Backend = "numpy") -> Backend:
    """The backend called ``name`` (``"numpy"`` or ``"cupy"``); a :class:`Backend` passes through.

    >>> get_backend().name
    'numpy'
    """
    if isinstance(name, Backend):
        return name
    if name == "numpy":
        return Backend("numpy", np)
    if name == "cupy":
        try:
            import cupy  # noqa: PLC0415 - optional, imported only when selected
        except ImportError as e:
            raise BackendUnavailable(
                "the 'cupy' backend needs CuPy and a CUDA GPU: pip install cupy-cuda12x "
                "(or the wheel matching your CUDA); use backend='numpy' otherwise"
            ) from e
        try:
            n = cupy.cuda.runtime.getDeviceCount()
        except Exception as e:  # CUDA driver missing or broken
            raise BackendUnavailable(f"the 'cupy' backend found no usable CUDA device: {e}") from e
        if n < 1:
            raise BackendUnavailable("the 'cupy' backend found no CUDA device")
        return Backend("cupy", cupy)
    raise ValueError(f"unknown array backend {name!r} (choose from {', '.join(BACKENDS)})")


def _openblas_controls() -> list[tuple]:
    """(get, set) thread-count functions of every OpenBLAS loaded in this process (Linux).

    The same lookup threadpoolctl does, for when it is not installed: numpy's wheels ship
    OpenBLAS as ``libscipy_openblas64_*.so`` with prefixed/suffixed symbol names.
    """
    paths: set[str] = set()
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 6 and "openblas" in parts[-1].lower() and ".so" in parts[-1]:
                    paths.add(parts[-1])
    except OSError:
        return []
    out = []
    for p in sorted(paths):
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        for prefix in ("scipy_", ""):
            for suffix in ("64_", ""):
                g = getattr(lib, f"{prefix}openblas_get_num_threads{suffix}", None)
                s = getattr(lib, f"{prefix}openblas_set_num_threads{suffix}", None)
                if g is not None and s is not None:
                    g.restype = ctypes.c_int
                    s.argtypes = [ctypes.c_int]
                    out.append((g, s))
                    break
            else:
                continue
            break
    return out


#: Blocks inside :func:`limit_blas_threads` now, process-wide: the BLAS limit is process-wide,
#: so the first block sets it and the last one restores it (two concurrent searches restoring
#: each other's limit changed one's BLAS thread count mid-search, and with it the GEMM
#: summation order: answers ~1e-8 m apart that a 100-frame session filter amplified).
_BLAS_LOCK = threading.Lock()
_BLAS_STATE = {"depth": 0, "n": None, "restore": None}


def _set_blas_threads(n: int):
    """Limit the host BLAS to ``n`` threads; returns a function that restores the previous limits.

    Each OpenBLAS through its own process-wide setter: threadpoolctl (3.8) lets only its
    *controlling thread* (the first that set a limit) change a pthreads OpenBLAS and silently
    ignores the others, so a search in any other thread ran at the default thread count, whose
    float32 products give other bits (semvps.service.blas).  Other BLAS libraries (MKL, BLIS)
    through threadpoolctl where it is installed."""
    controls = _openblas_controls()
    before = [g() for g, _ in controls]
    for _, s in controls:
        s(int(n))
    other = None
    try:
        from threadpoolctl import ThreadpoolController  # noqa: PLC0415 - optional
    except ImportError:
        pass
    else:
        blas = ThreadpoolController().select(user_api="blas")
        apis = sorted({c.internal_api for c in blas.lib_controllers} - {"openblas"})
        if apis:
            other = blas.select(internal_api=apis).limit(limits=int(n))

    def restore() -> None:
        for (_, s), b in zip(controls, before):
            s(int(b))
        if other is not None:
            other.restore_original_limits()

    return restore


@contextlib.contextmanager
def limit_blas_threads(n: int = 1):
    """Run the block with the host BLAS limited to ``n`` threads (threadpoolctl if installed,
    else OpenBLAS's own setter; a no-op where neither is found).

    The fast scorer's matrix products are skinny (a few dozen columns); under CPU
    contention OpenBLAS's own threading of them measured 5-10x *slower* than one thread,
    so the scorer parallelises over batches of positions itself and keeps BLAS at one
    thread per batch.  Concurrent blocks (the service's worker threads) share one limit:
    the first sets it, the last restores it; a block asking for another ``n`` than the
    blocks running runs under theirs.
    """
    with _BLAS_LOCK:
        if _BLAS_STATE["depth"] == 0:
            _BLAS_STATE["restore"], _BLAS_STATE["n"] = _set_blas_threads(int(n)), int(n)
        _BLAS_STATE["depth"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_STATE["depth"] -= 1
            if _BLAS_STATE["depth"] == 0:
                restore, _BLAS_STATE["restore"] = _BLAS_STATE["restore"], None
                restore()
