"""Property tests against the live server: no input gets a 500.

* schemathesis generates requests from the server's own OpenAPI spec (every operation,
  schema-valid and schema-violating data), bounded example counts;
* a hypothesis strategy of near-valid OSCP requests (real and broken images, cameras,
  priors in and out of coverage, odd formats) that reach deep into decoding and search.
"""

from __future__ import annotations

import base64

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from test_service_common import geopose_request, need, png_bytes, query_case, shared_server

schemathesis = need("schemathesis", "pip install -e '.[test]'")

TYPED_ERRORS = {400, 401, 404, 405, 409, 413, 415, 422, 503, 504}  # 409: learning off or no evidence yet
SETTINGS = dict(deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))


def _check(resp, what):
    assert resp.status_code < 500, f"{what} -> {resp.status_code}: {resp.text[:500]}"
    if resp.status_code >= 400:
        assert resp.status_code in TYPED_ERRORS, (what, resp.status_code, resp.text[:300])
        body = resp.json()
        assert {"error", "message", "status"} <= set(body), body


def test_openapi_generated_requests_get_no_500():
    """Every operation, schema-valid and schema-violating data: no 5xx, status codes, content
    types, headers and bodies as documented, invalid data rejected. (Schema-valid data may
    still be refused: coverage, image content and the like are not in the schema.)"""
    import schemathesis.checks as C
    from hypothesis.errors import Unsatisfiable
    from schemathesis import GenerationMode

    checks = [C.not_a_server_error, C.status_code_conformance, C.content_type_conformance,
              C.response_schema_conformance, C.response_headers_conformance, C.negative_data_rejection]
    s = shared_server()
    schema = schemathesis.openapi.from_url(s.url + "/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    assert {op.label for op in ops} >= {"POST /v1/localize", "POST /v1/localize/upload", "GET /v1/info", "GET /healthz"}

    def fuzz(op, mode, n):
        @settings(max_examples=n, **SETTINGS)
        @given(op.as_strategy(generation_mode=mode))
        def run(case):
            resp = case.call(base_url=s.url, timeout=30)
            _check(resp, f"{op.label} [{mode.value}] {case.body!r:.200}")
            case.validate_response(resp, checks=checks)

        return run

    for op in ops:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            try:
                fuzz(op, mode, 20 if op.method.upper() == "POST" else 6)()
            except Unsatisfiable:  # nothing to violate (e.g. GET /healthz has no parameters)
                assert mode == GenerationMode.NEGATIVE


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode("ascii")


@st.composite
def near_valid_requests(draw):
    labels, k, _, (lat, lon), heading = query_case()
    body = geopose_request()
    cam = body["sensorReadings"]["cameraReadings"][0]
    geo = body["sensorReadings"]["geolocationReadings"][0]
    ori = body["sensorReadings"]["orientationReadings"][0]
    kind = draw(st.sampled_from(["query", "random_ids", "random_rgb", "bytes", "truncated", "gray8"]))
    if kind == "random_ids":
        h, w = draw(st.integers(1, 40)), draw(st.integers(1, 40))
        arr = np.asarray(draw(st.lists(st.sampled_from([0, 1, 2, 3, 4, 5, 6, 9, 255]), min_size=h * w, max_size=h * w)), np.uint8)
        cam["imageBytes"] = _b64(png_bytes(arr.reshape(h, w)))
        cam["size"] = draw(st.one_of(st.none(), st.just([w, h]), st.lists(st.integers(-5, 50), min_size=2, max_size=2)))
    elif kind == "random_rgb":
        h, w = draw(st.integers(8, 24)), draw(st.integers(8, 24))
        color = draw(st.sampled_from([(0, 0, 255), (0, 255, 0), (128, 64, 128), (70, 70, 70), (1, 2, 3)]))
        arr = np.zeros((h, w, 3), np.uint8)
        arr[...] = color
        cam["imageBytes"] = _b64(png_bytes(arr))
        cam["size"] = None
        body["palette"] = draw(st.sampled_from(["auto", "materials", "cityscapes", "ade20k", "ids"]))
        body["unknown"] = draw(st.sampled_from(["error", "void"]))
    elif kind == "bytes":
        cam["imageBytes"] = _b64(draw(st.binary(max_size=64)))
    elif kind == "truncated":
        full = png_bytes(labels)
        cam["imageBytes"] = _b64(full[: draw(st.integers(0, len(full) - 1))])
    elif kind == "gray8":
        cam["imageFormat"] = "GRAY8"
        cam["imageBytes"] = _b64(labels.tobytes()[: draw(st.sampled_from([labels.size, labels.size - 1, 10]))])
    cam["imageFormat"] = draw(st.sampled_from([cam["imageFormat"]] * 6 + ["png", "JPG", "jpeg", "GRAY8", "RGBA32"]))
    cam["params"] = draw(st.one_of(
        st.none(),
        st.just(cam["params"]),
        st.builds(lambda m, v: {"model": m, "modelParams": v},
                  st.sampled_from(["PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "UNKNOWN_CAMERA", "X"]),
                  st.lists(st.floats(-1e4, 1e4, allow_nan=False), max_size=9)),
        st.builds(lambda f: {"fov_deg": f}, st.floats(0.01, 179.9)),
    ))
    geo["latitude"] = lat + draw(st.floats(-0.005, 0.005))  # the coverage is 0.008° across
    geo["longitude"] = lon + draw(st.floats(-0.005, 0.005))
    geo["accuracy"] = draw(st.one_of(st.none(), st.floats(0.01, 1e4)))
    geo["altitude"] = draw(st.one_of(st.none(), st.floats(-1e4, 1e4)))
    ori["yaw"] = draw(st.floats(-720, 720))
    ori["pitch"] = draw(st.floats(-90, 90))
    ori["roll"] = draw(st.floats(-180, 180))
    body["preset"] = {7: "demo", 8: "nope", 9: None}.get(draw(st.integers(0, 9)), "tiny")  # mostly tiny
    body["working_width_px"] = draw(st.one_of(st.none(), st.integers(16, 300)))
    return body


@settings(max_examples=60, **SETTINGS)
@given(near_valid_requests())
def test_near_valid_requests_get_no_500(body):
    s = shared_server()
    with s.client() as c:
        r = c.post("/v1/localize", json=body)
    _check(r, repr({k: v for k, v in body.items() if k != "sensorReadings"}))
    event(f"status {r.status_code} {r.json().get('error', '') if r.status_code >= 400 else r.json()['semvps']['status']}")
    if r.status_code == 200:
        b = r.json()
        assert b["semvps"]["status"] in ("ok", "low_confidence", "failed")
        if b["geopose"] is not None:
            q = b["geopose"]["quaternion"]
            assert abs(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 - 1) < 1e-9
