"""The worker pool's bounds: 503 when the queue is full, 504 past the timeout (and the
search really stops), and a graceful shutdown that lets in-flight requests finish."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from test_service_common import SCENE, LiveServer, free_port, geopose_request, httpx


def wait_for(pred, timeout_s=20.0, step=0.02):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError("condition not met in time")


def test_queue_full_is_503_and_slow_search_is_504():
    # 0.5° panoramas: tiny ~0.6 s, small ~6 s; one worker, no queue, 1.5 s per request
    with LiveServer(SCENE, allowed_presets=("tiny", "small"), default_preset="tiny", pano_res_deg=0.5,
                    workers=1, queue_size=0, timeout_s=1.5) as s, s.client() as c:
        out = {}

        def slow():
            with s.client() as c2:
                t0 = time.monotonic()
                # the exhaustive scorer: slow on purpose
                out["r"] = c2.post("/v1/localize", json=geopose_request(preset="small", scorer="exact"))
                out["t"] = time.monotonic() - t0

        th = threading.Thread(target=slow)
        th.start()
        wait_for(lambda: c.get("/healthz").json()["in_flight"] == 1)
        busy = c.post("/v1/localize", json=geopose_request())
        assert busy.status_code == 503, busy.text
        assert busy.json()["error"] == "busy" and busy.headers.get("retry-after") == "1"
        th.join(30)
        r = out["r"]
        assert r.status_code == 504, r.text
        assert r.json()["error"] == "timeout" and "1.5 s" in r.json()["message"]
        assert out["t"] < 3.0
        # the search stopped at its next position: the slot frees well before the ~6 s it needed
        t_free = time.monotonic()
        wait_for(lambda: c.get("/healthz").json()["in_flight"] == 0, timeout_s=5.0)
        assert time.monotonic() - t_free < 2.0
        # the worker serves again: the next request is taken (not 503 busy); on a loaded machine a tiny search can
        # itself exceed the 1.5 s limit, so a 504 from *this* request also shows the slot was free
        ok = c.post("/v1/localize", json=geopose_request())
        assert ok.status_code in (200, 504), ok.text
        if ok.status_code == 504:
            assert ok.json()["error"] == "timeout"


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_graceful_shutdown_finishes_in_flight_requests():
    port = free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "semvps.service", "--model", SCENE, "--port", str(port), "--workers", "1",
           "--allow-preset", "tiny", "--allow-preset", "small", "--default-preset", "tiny", "--pano-res-deg", "1.0",
           "--log-level", "warning"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    try:
        url = f"http://127.0.0.1:{port}"

        def up():
            try:
                return httpx.get(url + "/healthz", timeout=1.0).status_code == 200
            except httpx.TransportError:
                if proc.poll() is not None:
                    raise AssertionError(proc.stdout.read().decode(errors="replace")) from None
                return False

        wait_for(up, timeout_s=60.0, step=0.1)
        out = {}

        def slow():
            out["r"] = httpx.post(url + "/v1/localize", json=geopose_request(preset="small"), timeout=60.0)

        th = threading.Thread(target=slow)
        th.start()
        wait_for(lambda: httpx.get(url + "/healthz", timeout=5.0).json()["in_flight"] == 1)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        th.join(60)
        r = out["r"]
        assert r.status_code == 200, r.text
        assert r.json()["semvps"]["preset"] == "small"
        # uvicorn re-raises the captured SIGTERM once shut down (exit by the signal) or exits 0
        assert proc.wait(30) in (0, -signal.SIGTERM)
        log = proc.stdout.read().decode(errors="replace")
        assert "Traceback" not in log, log
        with pytest.raises(httpx.TransportError):
            httpx.get(url + "/healthz", timeout=2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_cli_refuses_public_bind_without_key():
    r = subprocess.run([sys.executable, "-m", "semvps.service", "--model", SCENE, "--host", "0.0.0.0"],
                       capture_output=True, text=True, timeout=60, env={k: v for k, v in os.environ.items() if k != "SEMVPS_API_KEY"})
    assert r.returncode == 2
    assert "needs an API key" in r.stderr
