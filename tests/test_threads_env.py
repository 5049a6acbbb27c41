"""``$SEMVPS_THREADS`` caps the threads of ray casting and of the fast search (``localize-batch``
sets it in each LocalCluster worker to its share of the cores)."""

from __future__ import annotations

import os

import pytest

from conftest import box_scene
from semvps.render import THREADS_ENV, RayCaster, default_threads


def test_default_threads_follow_the_environment(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert default_threads() == max(1, min(8, os.cpu_count() or 1))
    monkeypatch.setenv(THREADS_ENV, "3")
    assert default_threads() == 3
    with RayCaster(box_scene()) as rc:
        assert rc._n_threads == 3
    monkeypatch.setenv(THREADS_ENV, "0")
    assert default_threads() == 1
    monkeypatch.setenv(THREADS_ENV, "many")
    with pytest.raises(ValueError, match="SEMVPS_THREADS='many'"):
        default_threads()
