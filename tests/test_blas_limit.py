"""limit_blas_threads shares one process-wide limit between concurrent blocks (the service's
worker threads): while any block runs, BLAS stays at its limit; the last one restores it."""

from __future__ import annotations

import threading

import pytest

from semvps.search.backends import limit_blas_threads


def _blas_threads() -> list[int]:
    threadpoolctl = pytest.importorskip("threadpoolctl")
    return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]


def test_overlapping_blocks_keep_the_limit_until_the_last_leaves():
    before = _blas_threads()
    if not before:
        pytest.skip("no BLAS found by threadpoolctl")
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def a():
        with limit_blas_threads(1):
            a_in.set()
            b_in.wait(10)
        a_out.set()

    def b():
        a_in.wait(10)
        with limit_blas_threads(1):
            b_in.set()
            a_out.wait(10)  # A has left its block: B's must still run at one thread
            seen["b_after_a"] = _blas_threads()

    ta, tb = threading.Thread(target=a), threading.Thread(target=b)
    ta.start(), tb.start()
    ta.join(20), tb.join(20)
    assert seen["b_after_a"] == [1] * len(before)
    assert _blas_threads() == before
