"""The OSCP GeoPose protocol's schema (transcribed from its README, tests/data/geopose/) and the
README client: strict on the protocol's objects, and our own answer builder passes both."""

from __future__ import annotations

import copy
import math

import pytest

from geopose_protocol import parse_geopose_resp, schema_errors, validate_answer


def _answer() -> dict:
    from semvps.service.answers import protocol_response

    geopose = {"position": {"lat": 22.28, "lon": 114.16, "h": 12.5}, "quaternion": {"x": 0.5, "y": -0.5, "z": 0.5, "w": 0.5}}
    return protocol_response("req-1", geopose, 1.25, 3.5, {"status": "ok", "pose": {"yaw_deg": 10.0}})


def test_our_answer_is_the_protocols_response():
    a = _answer()
    validate_answer(a)
    assert set(a) == {"id", "timestamp", "type", "geopose", "accuracy", "semvps"}
    assert a["accuracy"] == {"position": 1.25, "orientation": 3.5}
    r = parse_geopose_resp(a)
    assert (r.accuracy.position, r.accuracy.orientation) == (1.25, 3.5)
    assert (r.geopose.position.lat, r.geopose.position.lon, r.geopose.position.h) == (22.28, 114.16, 12.5)
    q = r.geopose.quaternion
    assert math.isclose(math.hypot(q.x, q.y, q.z, q.w), 1.0)
    assert abs(a["timestamp"] - __import__("time").time() * 1000) < 60_000  # ms since the epoch


@pytest.mark.parametrize("where", [("accuracy",), ("geopose",), ("geopose", "position"), ("geopose", "quaternion"), ()])
def test_an_unknown_key_inside_a_protocol_object_is_rejected(where):
    a = _answer()
    obj = a
    for k in where:
        obj = obj[k]
    obj["horizontal_m"] = 1.0
    errors = schema_errors(a)
    assert errors and "horizontal_m" in errors[0], errors
    if where and where[-1] != "geopose":  # the README client builds these from their keys: an unknown one breaks it
        with pytest.raises(TypeError, match="horizontal_m"):
            parse_geopose_resp(a)


@pytest.mark.parametrize("path", [("accuracy", "orientation"), ("geopose", "quaternion", "w"), ("geopose", "position", "h"),
                                  ("id",), ("timestamp",), ("type",), ("accuracy",)])
def test_a_missing_or_mistyped_protocol_field_is_rejected(path):
    a = _answer()
    parent = a
    for k in path[:-1]:
        parent = parent[k]
    b = copy.deepcopy(a)
    p2 = b
    for k in path[:-1]:
        p2 = p2[k]
    del parent[path[-1]]
    assert schema_errors(a), path
    p2[path[-1]] = "not a number" if path[-1] not in ("id", "type") else 7
    assert schema_errors(b), path


def test_the_old_answer_breaks_the_readme_client_as_the_issue_reports():
    """Our answer before: extra keys inside ``accuracy`` (the protocol client's
    ``GeoPoseAccuracy.__init__() got an unexpected keyword argument 'horizontal_m'``)."""
    a = _answer()
    a["accuracy"].update(horizontal_m=1.25, yaw_deg=3.5, confidence=0.68)
    with pytest.raises(TypeError, match="unexpected keyword argument 'horizontal_m'"):
        parse_geopose_resp(a)
    assert schema_errors(a)


def test_no_pose_is_null_geopose_and_still_a_response():
    a = _answer()
    a["geopose"] = None
    validate_answer(a)


def test_request_definitions_are_strict_too():
    req = {"id": "x", "timestamp": 1.0, "type": "geopose", "sensors": [{"id": "cam", "type": "camera"}],
           "sensorReadings": {"cameraReadings": []}, "priorPoses": [_answer()]}
    assert schema_errors(req, "GeoPoseReq") == []
    req["sensorReadings"]["orientationReadings"] = []  # not one of the README's reading lists
    assert schema_errors(req, "GeoPoseReq")
