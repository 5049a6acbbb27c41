"""Shared helpers for the benchmarks: machine/version info, medians, atomic JSON output.

Rules (see README): warm up once, report medians of repeated runs, fixed seeds, and a
ratio against a baseline measured in the same run; JSON goes to bench/results/.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from importlib import metadata
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine_info() -> dict:
    vers = {}
    for pkg in ("semvps", "numpy", "scipy", "embreex", "opencv-python-headless", "trimesh", "zarr"):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "versions": vers,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def median_time(fn, repeat: int = 5, warmup: int = 1) -> tuple[float, list[float]]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), ts


def write_json(name: str, data: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    p = RESULTS / f"{name}.json"
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"machine": machine_info(), **data}, indent=2))
    tmp.replace(p)
    return p


def server_env(pairs, error) -> dict:
    """The environment of a benchmarked server: this one plus ``NAME=VALUE`` pairs (``error``
    is called with a message for a malformed one, e.g. ``argparse``'s ``ap.error``)."""
    env = dict(os.environ)
    for kv in pairs:
        name, sep, value = kv.partition("=")
        if not sep or not name:
            error(f"--server-env wants NAME=VALUE, got {kv!r}")
        env[name] = value
    return env


def wait_healthy(url: str, proc, timeout_s: float = 180.0) -> float:
    """Poll ``url/healthz`` until the server answers 200; seconds it took (SystemExit with its
    stderr's tail when the process dies or ``timeout_s`` passes)."""
    import httpx

    t0 = time.monotonic()
    while True:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return time.monotonic() - t0
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() - t0 > timeout_s:
            raise SystemExit(f"server did not start: {proc.stderr.read().decode(errors='replace')[-2000:]}")
        time.sleep(0.1)


def stop_server(proc) -> None:
    """SIGTERM a benchmarked server; kill it if it has not exited within 60 s."""
    import signal
    import subprocess

    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def run_threads(threads, sampler, done) -> float:
    """Start ``sampler`` and the client ``threads``, join the clients, then set ``done`` and
    join the sampler; the clients' wall-clock seconds."""
    sampler.start()
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    done.set()
    sampler.join()
    return wall
