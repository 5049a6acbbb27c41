"""Protocol conformance: a client written from the OSCP GeoPose protocol's own documents
(its README's GeoPoseReq interfaces and what its Python demo client fills in), not from our
schema; sensors from raw accelerometer + magnetometer readings; accuracy 0 = unknown."""

from __future__ import annotations

import base64
import math
import time
import uuid

import numpy as np
import pytest

from geopose_protocol import VALIDATED, parse_geopose_resp
from test_service_common import SCENE, LiveServer, geopose_request, png_bytes, query_case, shared_server

OSCP = "application/vnd.oscp+json; version=2.0"


def oscp_reference_request(image: bytes, width: int, height: int, lat: float, lon: float, h: float = 0.0,
                           camera=("PINHOLE", None)) -> dict:
    """A GeoPoseReq as the protocol's reference Python client builds one: the file's bytes with
    ``imageFormat`` "RGBA32" whatever they are, every optional reading list present and empty,
    ``privacy`` objects, rig fields with a zero quaternion, ``accuracy`` / ``heading`` /
    ``speed`` 0.0 (its defaults for "unknown"), no orientation at all, timestamps in ms."""
    now = time.time() * 1000.0
    privacy = {"dataRetention": [], "dataAcceptableUse": [], "dataSanitizationApplied": [], "dataSanitizationRequested": []}
    rig = {"rigIdentifier": "", "rigRotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0},
           "rigTranslation": {"x": 0.0, "y": 0.0, "z": 0.0}}
    model, params = camera
    return {
        "type": "geopose", "id": str(uuid.uuid4()), "timestamp": now,
        "sensors": [{"type": "camera", "id": "my_camera_sensor", "name": "", "model": "", **rig},
                    {"type": "geolocation", "id": "my_gps_sensor", "name": "", "model": "", **rig}],
        "sensorReadings": {
            "cameraReadings": [{"timestamp": now, "sensorId": "my_camera_sensor", "privacy": privacy, "sequenceNumber": 1,
                                "imageFormat": "RGBA32", "size": [width, height],
                                "imageBytes": base64.b64encode(image).decode("utf-8"),
                                "imageOrientation": {"mirrored": False, "rotation": 0.0},
                                "params": {"model": model, "modelParams": params, "minMaxDepth": [], "minMaxDisparity": []}}],
            "geolocationReadings": [{"timestamp": now, "sensorId": "my_gps_sensor", "privacy": privacy, "latitude": lat,
                                     "longitude": lon, "altitude": h, "accuracy": 0.0, "altitudeAccuracy": 0.0,
                                     "heading": 0.0, "speed": 0.0}],
            "accelerometerReading": [], "gyroscopeReadings": [], "magnetometerReadings": [], "wifiReadings": [],
            "bluetoothReadings": [],
        },
        "priorPoses": [],
    }


@pytest.fixture(scope="module")
def shipped_server():
    """The server with its shipped defaults (auto region, fast scorer), 1° panoramas for time."""
    with LiveServer(SCENE, pano_res_deg=1.0, workers=2, timeout_s=120.0) as s:
        yield s


def test_reference_client_request_gets_a_pose_within_2_m(shipped_server):
    labels, k, truth, (lat, lon), _ = query_case()
    body = oscp_reference_request(png_bytes(labels), labels.shape[1], labels.shape[0], lat, lon, 42.0,
                                  ("OPENCV", [k.fx, k.fy, k.cx, k.cy, 0.0, 0.0, 0.0, 0.0]))
    with shipped_server.client(timeout=120) as c:
        r = c.post("/geopose", json=body, headers={"Accept": OSCP})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/vnd.oscp+json")
    b = r.json()
    assert b["type"] == "geopose" and b["id"] == body["id"]
    # the protocol's objects exactly (the strict schema checked it already, in the client's hook), ours under semvps
    assert set(b) == {"id", "timestamp", "type", "geopose", "accuracy", "semvps"}
    assert set(b["accuracy"]) == {"position", "orientation"} and set(b["geopose"]) == {"position", "quaternion"}
    # a client written from the README, building each protocol object from the keys it finds, parses it
    assert VALIDATED["geopose"] >= 1  # the client's hook checked this answer against the protocol's schema
    resp = parse_geopose_resp(b)
    assert resp.id == body["id"] and resp.type == "geopose"
    assert resp.accuracy.position == b["semvps"]["accuracy"]["horizontal_m"] > 0
    assert resp.accuracy.orientation == b["semvps"]["accuracy"]["yaw_deg"] > 0
    q = resp.geopose.quaternion
    assert math.isclose(math.hypot(q.x, q.y, q.z, q.w), 1.0, abs_tol=1e-9)
    assert (resp.geopose.position.lat, resp.geopose.position.lon) == (b["semvps"]["pose"]["lat"], b["semvps"]["pose"]["lon"])
    err = math.hypot(*(np.array(b["semvps"]["pose"]["position_local"][:2]) - truth.position_m[:2]))
    assert err < 2.0, (err, b["semvps"]["status"], b["semvps"]["reason"])
    # accuracy 0.0 = unknown (the paper's 40 m), no orientation = compass-free (the full circle)
    assert b["semvps"]["prior"]["accuracy_m"] is None and b["semvps"]["prior"]["yaw_deg"] is None
    assert b["semvps"]["search"]["region"]["compass_free"] is True and b["semvps"]["preset"] == "auto" and b["semvps"]["scorer"] == "fast"
    assert any("RGBA32" in w and "PNG" in w for w in b["semvps"]["warnings"]), b["semvps"]["warnings"]


def test_geopose_alias_and_plain_json():
    s = shared_server()
    with s.client() as c:
        a = c.post("/geopose", json=geopose_request())
        b = c.post("/v1/localize", json=geopose_request())
    assert a.status_code == b.status_code == 200
    assert a.headers["content-type"] == b.headers["content-type"] == "application/json"
    assert a.json()["semvps"]["pose"]["position_model"] == b.json()["semvps"]["pose"]["position_model"]


def test_accuracy_zero_is_unknown_and_stated_accuracy_is_used():
    s = shared_server()
    body = geopose_request()
    sr = body["sensorReadings"]
    sr["geolocationReadings"][0]["accuracy"] = 0.0
    sr["orientationReadings"][0]["yawAccuracy"] = 0.0
    with s.client() as c:
        r = c.post("/v1/localize", json=body)
        assert r.status_code == 200, r.text
        assert r.json()["semvps"]["prior"]["accuracy_m"] is None and r.json()["semvps"]["prior"]["yaw_accuracy_deg"] is None
        sr["geolocationReadings"][0]["accuracy"] = 4.0
        sr["orientationReadings"][0]["yawAccuracy"] = 7.0
        r = c.post("/v1/localize", json=body).json()
        assert r["semvps"]["prior"]["accuracy_m"] == 4.0 and r["semvps"]["prior"]["yaw_accuracy_deg"] == 7.0


def test_no_orientation_is_compass_free():
    s = shared_server()
    body = geopose_request()
    del body["sensorReadings"]["orientationReadings"]
    with s.client() as c:
        r = c.post("/v1/localize", json=body)
    assert r.status_code == 200, r.text
    b = r.json()
    assert b["semvps"]["prior"]["yaw_deg"] is None and "compass-free" in b["semvps"]["prior"]["source"]
    assert b["semvps"]["search"]["region"]["yaw_range_deg"] == 180.0
    labels, k, truth, *_ = query_case()
    assert math.hypot(*(np.array(b["semvps"]["pose"]["position_local"][:2]) - truth.position_m[:2])) < 1.0


def test_accelerometer_and_magnetometer_give_the_heading():
    from semvps.service.sensors import device_readings_for_camera

    s = shared_server()
    labels, k, truth, (lat, lon), heading = query_case()
    ref = geopose_request()
    for pitch, roll in ((0.0, 0.0), (12.0, -7.0)):
        acc, mag = device_readings_for_camera(heading, pitch, roll)  # magnetic north = true north here
        body = geopose_request()
        body["sensors"] += [{"id": "acc", "type": "accelerometer"}, {"id": "mag", "type": "magnetometer"}]
        sr = body["sensorReadings"]
        del sr["orientationReadings"]
        sr["accelerometerReadings"] = [{"sensorId": "acc", "x": acc[0], "y": acc[1], "z": acc[2]}]
        sr["magnetometerReadings"] = [{"sensorId": "mag", "x": mag[0], "y": mag[1], "z": mag[2]}]
        with s.client() as c:
            r = c.post("/v1/localize", json=body)
            want = c.post("/v1/localize", json=ref).json()["semvps"]["prior"]
        assert r.status_code == 200, r.text
        p = r.json()["semvps"]["prior"]
        assert "magnetometer" in p["source"]
        assert p["yaw_deg"] == pytest.approx(want["yaw_deg"], abs=1e-6)
        assert p["pitch_deg"] == pytest.approx(pitch, abs=1e-6) and p["roll_deg"] == pytest.approx(roll, abs=1e-6)
        assert p["yaw_accuracy_deg"] == 20.0
    # degenerate: field parallel to gravity
    body = geopose_request()
    sr = body["sensorReadings"]
    del sr["orientationReadings"]
    sr["accelerometerReadings"] = [{"x": 0.0, "y": 9.81, "z": 0.0}]
    sr["magnetometerReadings"] = [{"x": 0.0, "y": -40.0, "z": 0.0}]
    with s.client() as c:
        r = c.post("/v1/localize", json=body)
    assert r.status_code == 422 and r.json()["error"] == "invalid_sensor", r.text


def test_tilt_compensated_heading_inverts_the_readings():
    from semvps.priors import orientation_from_gravity_heading
    from semvps.service.sensors import SensorError, device_readings_for_camera, tilt_compensated_heading_deg

    rng = np.random.default_rng(3)
    for _ in range(300):
        y, p, r = rng.uniform(-180, 180), rng.uniform(-80, 80), rng.uniform(-170, 170)
        field = (rng.uniform(-5, 5), rng.uniform(15, 40), rng.uniform(-50, 50))  # declination-free, any dip
        acc, mag = device_readings_for_camera(y, p, r, field_enu=(0.0, field[1], field[2]))
        h = tilt_compensated_heading_deg(acc, mag)
        o = orientation_from_gravity_heading(acc, h)
        assert abs((o.yaw_deg - y + 180) % 360 - 180) < 1e-6
        assert o.pitch_deg == pytest.approx(p, abs=1e-6)
    acc, mag = device_readings_for_camera(30.0, 89.0, 0.0)
    with pytest.raises(SensorError, match="straight up"):
        tilt_compensated_heading_deg(acc, mag)
    with pytest.raises(SensorError, match="no length"):
        tilt_compensated_heading_deg((0, 0, 0), (1, 2, 3))


def test_image_format_that_disagrees_with_the_bytes_is_sniffed():
    s = shared_server()
    labels, *_ = query_case()
    with s.client() as c:
        ref = c.post("/v1/localize", json=geopose_request()).json()
        for fmt in ("RGBA32", "JPG", "GRAY8", "unknown"):
            r = c.post("/v1/localize", json=geopose_request(image=png_bytes(labels), fmt=fmt))
            assert r.status_code == 200, (fmt, r.text)
            assert r.json()["semvps"]["pose"]["position_model"] == ref["semvps"]["pose"]["position_model"]
            assert any(f"{fmt!r}" in w and "PNG" in w for w in r.json()["semvps"]["warnings"]), r.json()["semvps"]["warnings"]
        # raw RGBA32 pixels in the palette
        from semvps.classes import MATERIALS

        rgba = np.concatenate([MATERIALS.colorize(labels), np.full((*labels.shape, 1), 255, np.uint8)], axis=2)
        r = c.post("/v1/localize", json=geopose_request(image=rgba.tobytes(), fmt="RGBA32"))
        assert r.status_code == 200, r.text
        assert r.json()["semvps"]["pose"]["position_model"] == ref["semvps"]["pose"]["position_model"]
