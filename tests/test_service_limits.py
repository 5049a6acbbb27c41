"""The worker pool's bounds: 503 when the queue is full, 504 past the timeout (and the
search really stops), and a graceful shutdown that lets in-flight requests finish; the
server's own limits: the 32 KiB request head, --limit-concurrency, the server-wide memory
budget (503 memory_busy) and glibc's malloc arenas."""

from __future__ import annotations

import os
import socket
import signal
import subprocess
import sys
import threading
import time

import pytest

from test_service_common import FAST, SCENE, LiveServer, free_port, geopose_request, httpx, png_bytes, query_case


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


# ----------------------------------------------------------------------------- the server's own limits
# The limits `semvps serve` documents (semvps.service.server): the 32 KiB request head, the
# --limit-concurrency 503, the server-wide memory budget's 503 memory_busy, and glibc's malloc arenas.


def _raw(port: int, head: bytes, cuts=(), pause_s: float = 0.3) -> bytes:
    """Send ``head`` in pieces (ending at the offsets ``cuts``, negative from the end), pausing between
    them so that the server reads each piece on its own; the status line of the answer."""
    s = socket.create_connection(("127.0.0.1", port), timeout=15)
    try:
        last = 0
        for c in [*cuts, len(head)]:
            c = c if c >= 0 else len(head) + c
            try:
                s.sendall(head[last:c])
            except (BrokenPipeError, ConnectionResetError):
                break
            last = c
            time.sleep(pause_s)
        try:
            data = s.recv(4096)
        except ConnectionResetError:
            return b"reset"
        return data.split(b"\r\n", 1)[0]
    finally:
        s.close()


def _head(total_bytes: int) -> bytes:
    """A GET /healthz head of exactly ``total_bytes`` (a padding header fills it)."""
    base = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\nX-Pad: \r\n\r\n"
    pad = total_bytes - len(base)
    return base.replace(b"X-Pad: ", b"X-Pad: " + b"a" * pad)


@pytest.fixture(scope="module")
def plain_server():
    with LiveServer(SCENE, **FAST) as s:
        yield s


def test_request_head_cap_is_32_kib(plain_server):
    """The cap (32768 bytes: h11's max_incomplete_event_size, and the server's own count of the head up to
    its blank line): a head held back 4 bytes short of its end is refused when it exceeds 32 KiB and served
    when it does not (100 bytes either side)."""
    from semvps.service.server import DEFAULT_MAX_HEADER_BYTES

    assert DEFAULT_MAX_HEADER_BYTES == 32 * 1024
    port = plain_server.port
    assert _raw(port, _head(32 * 1024 - 96), cuts=(-4,)) == b"HTTP/1.1 200 OK"
    assert _raw(port, _head(32 * 1024 + 104), cuts=(-4,)) in (b"HTTP/1.1 400 Bad Request",
                                                              b"HTTP/1.1 431 Request Header Fields Too Large")


@pytest.mark.parametrize("cuts", [(), (20_000,)], ids=["one-read", "two-reads"])
def test_request_head_over_32_kib_is_refused_however_it_arrives(plain_server, cuts):
    status = _raw(plain_server.port, _head(40_000), cuts=cuts)
    assert status in (b"HTTP/1.1 400 Bad Request", b"HTTP/1.1 431 Request Header Fields Too Large"), status


def test_limit_concurrency_answers_503_beyond_it():
    """uvicorn counts open connections: with limit_concurrency 3, a request on the 3rd open connection gets
    503 before the app; on the 2nd it is served; closing the idle ones serves again."""
    with LiveServer(SCENE, server={"limit_concurrency": 3}, **FAST) as s:
        idle = [socket.create_connection(("127.0.0.1", s.port), timeout=15)]
        try:
            time.sleep(0.3)  # accepted by the event loop
            assert _raw(s.port, _head(200), pause_s=0.0) == b"HTTP/1.1 200 OK"  # 2 open
            idle.append(socket.create_connection(("127.0.0.1", s.port), timeout=15))
            time.sleep(0.3)
            assert _raw(s.port, _head(200), pause_s=0.0) == b"HTTP/1.1 503 Service Unavailable"  # 3 open
        finally:
            for c in idle:
                c.close()
        time.sleep(0.3)
        assert _raw(s.port, _head(200), pause_s=0.0) == b"HTTP/1.1 200 OK"


def test_cli_limit_concurrency_flag_reaches_the_server():
    """`python -m semvps.service --limit-concurrency 2`: /v1/info reports it (and the 32 KiB head) and the 2nd
    open connection gets 503."""
    port = free_port()
    cmd = [sys.executable, "-m", "semvps.service", "--model", SCENE, "--port", str(port), "--workers", "1",
           "--allow-preset", "tiny", "--default-preset", "tiny", "--pano-res-deg", "1.0", "--limit-concurrency", "2",
           "--log-level", "warning"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        def up():
            if proc.poll() is not None:
                raise AssertionError(proc.stdout.read().decode(errors="replace"))
            try:
                return _raw(port, _head(200), pause_s=0.0) == b"HTTP/1.1 200 OK"
            except OSError:
                return False

        wait_for(up, timeout_s=60.0, step=0.2)
        limits = httpx.get(f"http://127.0.0.1:{port}/v1/info", timeout=10).json()["limits"]["server"]
        assert limits["limit_concurrency"] == 2 and limits["max_header_bytes"] == 32 * 1024, limits
        idle = socket.create_connection(("127.0.0.1", port), timeout=15)
        try:
            time.sleep(0.3)
            assert _raw(port, _head(200), pause_s=0.0) == b"HTTP/1.1 503 Service Unavailable"
        finally:
            idle.close()
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def test_server_memory_budget_spent_is_503_memory_busy():
    """Each request reserves its estimate (2 x body + the decoded image + 64 B a working pixel) from the
    server-wide budget before decoding and holds it until answered.  A budget of 1.5 requests: while one slow
    request is in flight the next is refused at once (503 memory_busy), and served once the first is done."""
    from semvps.service import imaging as im

    labels, *_ = query_case()
    h, w = labels.shape
    need = im.estimate_request_bytes(w, h, 1, (w, h), full_path=False, body_bytes=len(png_bytes(labels)))
    budget = need + need // 2
    with LiveServer(SCENE, allowed_presets=("tiny", "small"), default_preset="tiny", pano_res_deg=0.5, workers=2,
                    timeout_s=60.0, request_memory_bytes=budget, server_memory_bytes=budget) as s, s.client() as c:
        out = {}

        def slow():
            with s.client() as c2:
                out["r"] = c2.post("/v1/localize", json=geopose_request(preset="small", scorer="exact"))

        th = threading.Thread(target=slow)
        th.start()
        try:
            used = wait_for(lambda: c.get("/healthz").json()["memory_used_bytes"])
            assert used == need  # the reservation is the documented estimate
            busy = c.post("/v1/localize", json=geopose_request())
            assert busy.status_code == 503 and busy.json()["error"] == "memory_busy", busy.text
            assert c.get("/healthz").json()["in_flight"] == 1  # refused before it took a worker
        finally:
            th.join(60)
        assert out["r"].status_code == 200, out["r"].text
        assert wait_for(lambda: c.get("/healthz").json()["memory_used_bytes"] == 0, timeout_s=5.0)
        assert c.post("/v1/localize", json=geopose_request()).status_code == 200


_ARENAS = r"""
import ctypes, os, re, sys, tempfile, threading
sys.path.insert(0, {tests!r})
mode = sys.argv[1]
if mode == "engine":  # the service's start-up, on a small scene
    from conftest import box_scene
    from semvps.service.engine import Engine
    e = Engine(box_scene(), allowed_presets=("tiny",), warm_up=False)
    e.start()
    e.close()
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.fdopen.restype = ctypes.c_void_p
barrier, keep = threading.Barrier(8), []
def work():  # 8 threads allocating at once: without a cap glibc gives each its own arena
    barrier.wait()
    keep.append([libc.malloc(4096) for _ in range(100)])
    barrier.wait()
ts = [threading.Thread(target=work) for _ in range(8)]
[t.start() for t in ts]
[t.join() for t in ts]
fd, path = tempfile.mkstemp()
fp = ctypes.c_void_p(libc.fdopen(fd, b"w"))
libc.malloc_info(0, fp)
libc.fclose(fp)
print(len(re.findall(r'<heap nr="[0-9]+">', open(path).read())))
os.unlink(path)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_info")
def test_service_start_caps_malloc_arenas_unless_the_environment_sets_them():
    """Engine.start() caps glibc's arenas at MALLOC_ARENAS (2): 8 allocating threads then share 2 arenas
    (9 without the cap: one each and the main one); a MALLOC_ARENA_MAX in the environment wins (4)."""
    from pathlib import Path

    from semvps.service.engine import MALLOC_ARENAS

    code = _ARENAS.format(tests=str(Path(__file__).resolve().parent))
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}

    def arenas(mode, **extra):
        r = subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True, timeout=120, env=env | extra)
        assert r.returncode == 0, r.stderr
        return int(r.stdout.split()[-1])

    assert MALLOC_ARENAS == 2
    assert arenas("plain") > 4  # the measurement sees per-thread arenas when nothing caps them
    assert arenas("engine") == MALLOC_ARENAS
    assert arenas("engine", MALLOC_ARENA_MAX="4") == 4
