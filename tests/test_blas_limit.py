"""limit_blas_threads shares one process-wide limit between concurrent blocks (the service's
worker threads): the first block sets it, the last one restores it."""

from __future__ import annotations

import threading

from semvps.search import backends


def test_overlapping_blocks_keep_the_limit_until_the_last_leaves(monkeypatch):
    """A enters, B enters, A leaves while B still runs: the limit must hold until B leaves.  (With
    a limit set and restored per block, A's exit restored the old limit under B's feet.)"""
    calls: list[str] = []
    limit = {"n": 8}

    def fake_set(n: int):
        calls.append(f"set {n}")
        before = limit["n"]
        limit["n"] = n

        def restore() -> None:
            calls.append("restore")
            limit["n"] = before

        return restore

    monkeypatch.setattr(backends, "_set_blas_threads", fake_set)
    monkeypatch.setattr(backends, "_BLAS_STATE", {"depth": 0, "n": None, "restore": None})  # no other search counts
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def a():
        with backends.limit_blas_threads(1):
            a_in.set()
            b_in.wait(10)
        a_out.set()

    def b():
        a_in.wait(10)
        with backends.limit_blas_threads(1):
            b_in.set()
            a_out.wait(10)  # A has left its block: B's must still run at one thread
            seen["b_after_a"] = limit["n"]

    ta, tb = threading.Thread(target=a), threading.Thread(target=b)
    ta.start(), tb.start()
    ta.join(20), tb.join(20)
    assert seen["b_after_a"] == 1
    assert limit["n"] == 8 and calls == ["set 1", "restore"]
    assert backends._BLAS_STATE["depth"] == 0


def test_a_block_that_raises_still_restores(monkeypatch):
    restored = []
    monkeypatch.setattr(backends, "_set_blas_threads", lambda n: (lambda: restored.append(n)))
    monkeypatch.setattr(backends, "_BLAS_STATE", {"depth": 0, "n": None, "restore": None})
    try:
        with backends.limit_blas_threads(1):
            raise RuntimeError("search failed")
    except RuntimeError:
        pass
    assert restored == [1] and backends._BLAS_STATE["depth"] == 0



def test_the_limit_holds_in_any_thread_not_only_the_first():
    """threadpoolctl (3.8) lets only the first thread that set a limit change OpenBLAS's while it
    lives; the scorer's limit sets OpenBLAS itself, so a search in a second thread runs at one
    BLAS thread too, and the count comes back after it."""
    import concurrent.futures as cf

    import pytest

    controls = backends._openblas_controls()
    if not controls:
        pytest.skip("no OpenBLAS in this process")
    before = [get() for get, _ in controls]

    def counts():
        return [get() for get, _ in controls]

    def limited_counts():
        with backends.limit_blas_threads(1):
            return counts()

    try:
        with cf.ThreadPoolExecutor(1) as w1, cf.ThreadPoolExecutor(1) as w2:
            w1.submit(limited_counts).result()  # w1 limits first, and stays alive
            for _, set_threads in controls:
                set_threads(2)
            assert w2.submit(limited_counts).result() == [1] * len(controls)
            assert counts() == [2] * len(controls)  # restored after the block
    finally:
        for (_, set_threads), b in zip(controls, before):
            set_threads(b)
