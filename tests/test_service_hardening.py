"""Hardening: the API key before the body, header / body / idle timeouts, physical camera
ranges (422 naming the field), the memory budgets (413 before decoding), decoding straight
to the working size."""

from __future__ import annotations

import socket
import struct
import time
import zlib

import numpy as np
import pytest

from test_service_common import FAST, SCENE, LiveServer, geopose_request, png_bytes, query_case, shared_server


def _png_header_only(w: int, h: int, depth: int, ctype: int) -> bytes:
    """A PNG signature + IHDR (valid CRC) and nothing else: enough for the size checks."""
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF)
    return b"\x89PNG\r\n\x1a\n" + chunk


def _closed_within(sock: socket.socket, seconds: float) -> tuple[bool, bytes]:
    sock.settimeout(seconds)
    got = b""
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < seconds:
            b = sock.recv(65536)
            if not b:
                return True, got
            got += b
    except (socket.timeout, TimeoutError):
        return False, got
    except ConnectionResetError:
        return True, got
    return False, got


@pytest.fixture(scope="module")
def guarded():
    """A server with short timeouts and two API keys."""
    with LiveServer(SCENE, api_key="key-a,key-b", body_timeout_s=1.0, server={"header_timeout_s": 1.0, "keep_alive_s": 1.0},
                    **FAST) as s:
        yield s


def test_api_key_is_checked_before_the_body_is_read(guarded):
    with socket.create_connection(("127.0.0.1", guarded.port)) as sock:
        sock.sendall(b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 5000000\r\n\r\n")  # and no body at all
        t0 = time.monotonic()
        closed, got = _closed_within(sock, 5.0)
    assert got.startswith(b"HTTP/1.1 401"), got[:200]
    assert time.monotonic() - t0 < 0.9  # answered from the headers, not after the body timeout
    with guarded.client() as c:
        assert c.get("/v1/info", headers={"X-API-Key": "key-b"}).status_code == 200
        assert c.get("/v1/info", headers={"X-API-Key": "key-c"}).status_code == 401
        assert c.get("/healthz").status_code == 200 and c.get("/").status_code == 200


@pytest.mark.parametrize("what, data", [
    ("idle connection", b""),
    ("partial headers", b"POST /v1/localize HTTP/1.1\r\nHost: x\r\n"),
])
def test_slow_or_idle_connections_are_closed(guarded, what, data):
    with socket.create_connection(("127.0.0.1", guarded.port)) as sock:
        if data:
            sock.sendall(data)
        t0 = time.monotonic()
        closed, _ = _closed_within(sock, 6.0)
    assert closed, f"{what}: still open after 6 s"
    assert time.monotonic() - t0 < 4.0


def test_partial_body_is_408(guarded):
    with socket.create_connection(("127.0.0.1", guarded.port)) as sock:
        sock.sendall(b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nX-API-Key: key-a\r\n"
                     b"Content-Length: 1000\r\n\r\n{\"id\": ")
        closed, got = _closed_within(sock, 6.0)
    assert got.startswith(b"HTTP/1.1 408"), got[:200]
    assert closed


def test_keep_alive_connection_closes_when_idle(guarded):
    with socket.create_connection(("127.0.0.1", guarded.port)) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        closed, got = _closed_within(sock, 6.0)
    assert got.startswith(b"HTTP/1.1 200") and closed


def _cam(b, params):
    b["sensorReadings"]["cameraReadings"][0]["params"] = params
    return b


@pytest.mark.parametrize("params, field", [
    ({"model": "OPENCV", "modelParams": [100, 100, 100, 75, 1e9, 0, 0, 0]}, "modelParams[4] (k1)"),
    ({"model": "OPENCV", "modelParams": [100, 100, 100, 75, 0, -80, 0, 0]}, "modelParams[5] (k2)"),
    ({"model": "OPENCV", "modelParams": [100, 100, 100, 75, 0, 0, 0.5, 0]}, "modelParams[6] (p1)"),
    ({"model": "SIMPLE_RADIAL", "modelParams": [100, 100, 75, -3.0]}, "modelParams[3] (k1)"),
    ({"model": "OPENCV", "modelParams": [100, 100, 100, 75, -1.5, 0, 0, 0]}, "folds back"),
    ({"model": "PINHOLE", "modelParams": [100, 1000, 100, 75]}, "modelParams[1] (fy)"),
    ({"model": "PINHOLE", "modelParams": [0, 100, 100, 75]}, "modelParams[0]"),
])
def test_impossible_cameras_are_422_naming_the_field(params, field):
    with shared_server().client() as c:
        r = c.post("/v1/localize", json=_cam(geopose_request(), params))
    assert r.status_code == 422, r.text
    assert r.json()["error"] == "invalid_camera" and field in r.json()["message"], r.json()["message"]


def test_memory_budgets_refuse_before_decoding_and_are_stated():
    s = shared_server()
    with s.client() as c:
        info = c.get("/v1/info").json()["limits"]
        assert info["request_memory_budget_bytes"] >= 32 << 20 and info["server_memory_budget_bytes"] >= info["request_memory_budget_bytes"]
        assert "before decoding" in info["memory_budget_rule"]
        # 16-bit RGBA at 15.6 MP (under the pixel limit): 8 B a pixel, over the per-request budget
        body = geopose_request(image=_png_header_only(4000, 3900, 16, 6))
        body["sensorReadings"]["cameraReadings"][0]["size"] = None
        body["sensorReadings"]["cameraReadings"][0]["params"] = None
        r = c.post("/v1/localize", json=body)
        assert r.status_code == 413 and r.json()["error"] == "over_memory_budget", r.text
        assert c.get("/healthz").json()["memory_used_bytes"] == 0  # nothing left reserved


def test_small_request_budget_and_server_budget():
    labels, *_ = query_case()
    big = np.repeat(np.repeat(labels, 10, axis=0), 10, axis=1)  # 2000 x 1500 ids
    with LiveServer(SCENE, request_memory_bytes=4 << 20, server_memory_bytes=8 << 20, **FAST) as s, s.client() as c:
        body = geopose_request(image=png_bytes(big))
        body["sensorReadings"]["cameraReadings"][0]["size"] = None
        body["sensorReadings"]["cameraReadings"][0]["params"] = {"fov_deg": 120.0}
        r = c.post("/v1/localize", json=body)
        assert r.status_code == 413 and r.json()["error"] == "over_memory_budget", r.text
        assert c.get("/v1/info").json()["limits"]["server_memory_budget_bytes"] == 8 << 20
        assert c.post("/v1/localize", json=geopose_request()).status_code == 200


def test_large_label_image_is_decoded_to_the_working_size():
    """A 2000 x 1500 label image: resampled to 250 px before palette mapping; the same pose as
    the engine gives on the image resampled by semvps.query itself."""
    from semvps.query import to_working_resolution

    from test_service_api import direct_localize

    labels, k, truth, latlon, heading = query_case()
    big = np.repeat(np.repeat(labels, 10, axis=0), 10, axis=1)
    from semvps.camera import Intrinsics

    kb = Intrinsics.from_fov(120.0, big.shape[1], big.shape[0])
    body = geopose_request(image=png_bytes(big))
    body["sensorReadings"]["cameraReadings"][0]["size"] = [big.shape[1], big.shape[0]]
    body["sensorReadings"]["cameraReadings"][0]["params"] = {"model": "PINHOLE", "modelParams": [kb.fx, kb.fy, kb.cx, kb.cy]}
    with shared_server().client() as c:
        r = c.post("/v1/localize", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["semvps"]["working_size_px"] == [250, 188]
    lw, kw = to_working_resolution(big, kb, 250)
    ref = direct_localize(lw, kw, latlon, heading)
    np.testing.assert_allclose(r.json()["semvps"]["pose"]["position_model"], ref.position_model_m, atol=1e-9)


def test_a_boolean_is_not_a_number():
    """JSON true where a number belongs is a 422 naming the field (pydantic alone reads it as 1)."""
    s = shared_server()
    with s.client() as c:
        r = c.post("/v1/sessions", json={"ttl_s": True})
        assert r.status_code == 422 and "ttl_s" in r.json()["message"], r.text
        body = geopose_request()
        body["sensorReadings"]["geolocationReadings"][0]["accuracy"] = True
        r = c.post("/v1/localize", json=body)
        assert r.status_code == 422 and "accuracy" in r.json()["message"], r.text
        body["sensorReadings"]["geolocationReadings"][0]["accuracy"] = 3.0
        body["visualize"] = True  # a real boolean field still takes one
        assert c.post("/v1/localize", json=body).status_code == 200
