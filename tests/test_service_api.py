"""The HTTP service against a real uvicorn server on loopback: the localize round trip,
GeoPose conventions, the info / map / results endpoints, and every bad input's 4xx."""

from __future__ import annotations

import base64
import io
import json
import math

import numpy as np
import pytest

from test_service_common import FAST, IN_CI, SCENE, LiveServer, city, geopose_request, png_bytes, query_case, shared_server


@pytest.fixture(scope="module")
def server():
    return shared_server()


@pytest.fixture(scope="module")
def client(server):
    with server.client() as c:
        yield c


def direct_localize(labels, k, latlon, heading, preset="tiny", accuracy_m=1.5):
    """What the public engine (semvps.Localizer) gives for the same input, prior built independently."""
    import semvps
    from semvps.api import scene_geo

    sc = city().model
    geo = scene_geo(sc)
    p = geo.local_from_latlon(latlon[0], latlon[1], None)
    yaw_grid = heading + geo.grid_convergence_deg(p)
    prior = semvps.Prior(latlon=tuple(latlon), yaw_deg=float((yaw_grid + 180) % 360 - 180), accuracy_m=accuracy_m)
    cfg = semvps.CONFIGS[preset].with_(working_width_px=250, pano_res_deg=FAST["pano_res_deg"])
    with semvps.Localizer(sc) as loc:
        return loc.localize((labels, k), prior, cfg)


def test_localize_roundtrip_matches_localize(client):
    labels, k, truth, latlon, heading = query_case()
    r = client.post("/v1/localize", json=geopose_request())
    assert r.status_code == 200, r.text
    body = r.json()
    ref = direct_localize(labels, k, latlon, heading)
    assert body["semvps"]["status"] == ref.status == "ok"
    assert body["id"] == "test-1" and body["type"] == "geopose"
    np.testing.assert_allclose(body["semvps"]["pose"]["position_model"], ref.position_model_m, atol=1e-9)
    assert body["semvps"]["pose"]["yaw_deg"] == pytest.approx(ref.pose.yaw_deg, abs=1e-9)
    assert body["semvps"]["pose"]["pitch_deg"] == pytest.approx(ref.pose.pitch_deg, abs=1e-9)
    assert body["semvps"]["pose"]["roll_deg"] == pytest.approx(ref.pose.roll_deg, abs=1e-9)
    lat, lon, h = ref.latlon_h
    pos = body["geopose"]["position"]
    assert (pos["lat"], pos["lon"], pos["h"]) == pytest.approx((lat, lon, h), abs=1e-12)
    for m in ("dice", "jaccard", "bf", "likelihood"):
        assert body["semvps"]["scores"][m] == pytest.approx(ref.scores[m], abs=1e-12)
    assert body["semvps"]["candidates_evaluated"] == ref.candidates_evaluated
    # what ran, from the result itself
    ours = body["semvps"]
    assert ours["scorer"] == ref.scorer == "fast" and ours["preset"] == "tiny" and ours["method"] == "combined"
    assert body["semvps"]["search"]["region"]["radius_m"] == 2.0 and body["semvps"]["search"]["escalations"] == []
    assert body["semvps"]["classes_used"] == ref.classes_used
    assert body["semvps"]["class_set"] == ref.class_set == "materials"
    assert body["semvps"]["prior"]["accuracy_m"] == 1.5
    # and the estimate is where the query was rendered (model-rendered query, tiny search)
    assert math.hypot(*(np.array(body["semvps"]["pose"]["position_local"][:2]) - truth.position_m[:2])) < 1.0
    acc, detail = body["accuracy"], body["semvps"]["accuracy"]
    assert set(acc) == {"position", "orientation"}  # the protocol's GeoPoseAccuracy exactly; ours under semvps
    assert acc["position"] == detail["horizontal_m"] > 0 and acc["orientation"] == detail["yaw_deg"] > 0
    assert detail["confidence"] == 0.68
    assert set(body["semvps"]["timing_s"]) >= {"queue_s", "decode_s", "localize_s", "total_s"}


def test_geopose_quaternion_is_world_from_camera_in_true_enu(client):
    from semvps.frames import world_from_camera_rotation
    from semvps.service.geopose import matrix_from_quaternion, rot_z

    body = client.post("/v1/localize", json=geopose_request()).json()
    p = body["semvps"]["pose"]
    q = body["geopose"]["quaternion"]
    R = matrix_from_quaternion((q["x"], q["y"], q["z"], q["w"]))
    want = rot_z(p["grid_convergence_deg"]) @ world_from_camera_rotation(p["yaw_deg"], p["pitch_deg"], p["roll_deg"])
    np.testing.assert_allclose(R, want, atol=1e-9)
    np.testing.assert_allclose(R, world_from_camera_rotation(p["yaw_true_deg"], p["pitch_deg"], p["roll_deg"]), atol=1e-9)
    assert q["w"] >= 0
    g = p["quaternion_opengl"]
    Rg = matrix_from_quaternion((g["x"], g["y"], g["z"], g["w"]))
    np.testing.assert_allclose(Rg, R @ np.diag([1.0, -1.0, -1.0]), atol=1e-9)


def test_multipart_upload_gives_the_same_pose(client):
    labels, k, _, latlon, heading = query_case()
    js = client.post("/v1/localize", json=geopose_request()).json()
    r = client.post("/v1/localize/upload", files={"image": ("q.png", png_bytes(labels), "image/png")},
                    data={"lat": latlon[0], "lon": latlon[1], "heading_deg": heading, "fx": k.fx, "fy": k.fy,
                          "cx": k.cx, "cy": k.cy, "preset": "tiny", "accuracy_m": 1.5, "visualize": "true"})
    assert r.status_code == 200, r.text
    up = r.json()
    assert up["semvps"]["pose"]["position_model"] == js["semvps"]["pose"]["position_model"]
    assert up["semvps"]["pose"]["yaw_deg"] == js["semvps"]["pose"]["yaw_deg"]
    # the visualised result
    res = client.get(up["semvps"]["result_url"])
    assert res.status_code == 200, res.text
    d = res.json()
    assert set(d["images"]) == {"query", "candidate", "disagreement"}
    for uri in d["images"].values():
        assert uri.startswith("data:image/png;base64,")
        assert base64.b64decode(uri.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(d["heatmap"]["values"]) == up["semvps"]["positions_evaluated"] == len(d["candidates"]["positions_local"])
    png = client.get(f"{up['semvps']['result_url']}/candidate.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert client.get(f"{up['semvps']['result_url']}/nope.png").status_code == 404
    assert client.get("/v1/results/0123456789abcdef").status_code == 404


def test_orientation_from_gravity_and_heading(client):
    labels, k, _, latlon, heading = query_case()
    body = geopose_request()
    body["sensors"] += [{"id": "grav", "type": "gravity"}, {"id": "mag", "type": "heading"}]
    sr = body["sensorReadings"]
    del sr["orientationReadings"]
    sr["gravityReadings"] = [{"sensorId": "grav", "x": 0.0, "y": 9.81, "z": 0.0}]  # upright portrait
    sr["headingReadings"] = [{"sensorId": "mag", "heading": heading % 360}]
    r = client.post("/v1/localize", json=body)
    assert r.status_code == 200, r.text
    ref = client.post("/v1/localize", json=geopose_request()).json()
    assert r.json()["semvps"]["prior"]["source"] == "gravityReadings + headingReadings"
    assert r.json()["semvps"]["prior"]["yaw_deg"] == pytest.approx(ref["semvps"]["prior"]["yaw_deg"], abs=1e-9)
    assert r.json()["semvps"]["pose"]["position_model"] == ref["semvps"]["pose"]["position_model"]


def test_prior_pose_quaternion_as_orientation_prior(client):
    ref = client.post("/v1/localize", json=geopose_request()).json()
    body = geopose_request()
    del body["sensorReadings"]["orientationReadings"]
    body["priorPoses"] = [{"geopose": ref["geopose"]}]
    r = client.post("/v1/localize", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["semvps"]["prior"]["source"] == "priorPoses"
    # the grid convergence at the prior vs at the estimate
    assert r.json()["semvps"]["prior"]["yaw_deg"] == pytest.approx(ref["semvps"]["pose"]["yaw_deg"], abs=1e-3)


def test_gray8_raw_ids(client):
    labels, k, *_ = query_case()
    png = client.post("/v1/localize", json=geopose_request()).json()
    body = geopose_request(image=labels.tobytes(), fmt="GRAY8")
    r = client.post("/v1/localize", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["semvps"]["pose"]["position_model"] == png["semvps"]["pose"]["position_model"]


def test_healthz_info_map_docs(client):
    h = client.get("/healthz").json()
    assert h["status"] == "ok" and h["scene"] == "synthetic-street-2-model" and h["auth_required"] is False
    info = client.get("/v1/info").json()
    assert info["crs"] == "EPSG:2326" and info["class_set"] == "materials"
    assert [c["name"] for c in info["classes"]][:2] == ["sky", "stone"]
    ring = info["coverage"]["coordinates"][0]
    assert info["coverage"]["type"] == "Polygon" and ring[0] == ring[-1] and len(ring) > 4
    lon0, lat0, lon1, lat1 = info["coverage_bbox"]
    assert 22.2 < lat0 < lat1 < 22.4 and 114.0 < lon0 < lon1 < 114.3
    assert [p["name"] for p in info["presets"]] == ["tiny", "small"] and info["default_preset"] == "tiny"
    assert info["limits"]["max_body_bytes"] == 10_000_000
    assert "ENU" in info["quaternion_frame"]
    m = client.get("/v1/map").json()
    assert m["n_triangles"] == len(m["triangles"]) > 10 and len(m["triangles"][0]) == 6
    assert m["affine_max_error_m"] < 0.1
    # the affine maps the scene centre onto the coverage
    (a, b) = m["lonlat_from_local"]
    assert lon0 < a[2] < lon1 and lat0 < b[2] < lat1
    spec = client.get("/openapi.json").json()
    assert "/v1/localize" in spec["paths"] and "/v1/localize/upload" in spec["paths"]
    docs = client.get("/docs")
    assert docs.status_code == 200
    try:
        import fastapi_offline  # noqa: F401  (ships Swagger UI: /docs works without network)
    except ImportError:
        if IN_CI:
            raise
    else:
        assert "cdn" not in docs.text.lower() and "/static-docs/swagger-ui-bundle.js" in docs.text
        assert client.get("/static-docs/swagger-ui-bundle.js").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and "viewer.js" in page.text
    assert client.get("/static/viewer.js").status_code == 200


# --- bad input: each gets its 4xx, none a 500 ---------------------------------------------------


def err(r, status, code=None):
    assert r.status_code == status, (r.status_code, r.text)
    b = r.json()
    assert b["status"] == status and b["message"]
    if code:
        assert b["error"] == code, b
    return b


def test_body_over_the_limit_is_413(client):
    big = b'{"x": "' + b"a" * 10_000_001 + b'"}'
    err(client.post("/v1/localize", content=big, headers={"content-type": "application/json"}), 413, "payload_too_large")

    def chunks():  # no Content-Length: counted while reading
        for _ in range(11):
            yield b" " * 1_000_000

    err(client.post("/v1/localize", content=chunks(), headers={"content-type": "application/json"}), 413, "payload_too_large")
    files = {"image": ("big.png", b"\0" * 10_500_000, "image/png")}
    err(client.post("/v1/localize/upload", files=files, data={"lat": 0, "lon": 0, "heading_deg": 0}), 413)


def test_image_pixel_limits_before_decoding(client):
    big = np.zeros((4100, 4100), np.uint8)  # 16.8 MP > 16 MP, ~17 kB as PNG
    b = err(client.post("/v1/localize", json=geopose_request(image=png_bytes(big))), 413, "image_too_large")
    assert "MP" in b["message"]
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.zeros((4100, 4100), np.uint8)).save(buf, format="JPEG", quality=10)
    err(client.post("/v1/localize", json=geopose_request(image=buf.getvalue(), fmt="JPG")), 413, "image_too_large")
    body = geopose_request(image=b"\0" * 10, fmt="GRAY8")
    body["sensorReadings"]["cameraReadings"][0]["size"] = [5000, 5000]
    err(client.post("/v1/localize", json=body), 413, "image_too_large")


def test_nan_and_infinity_are_422(client):
    for path, value in ((("geolocationReadings", 0, "latitude"), float("nan")),
                        (("orientationReadings", 0, "yaw"), float("inf")),
                        (("cameraReadings", 0, "params", "modelParams"), [float("nan"), 1.0, 1.0, 1.0])):
        body = geopose_request()
        node = body["sensorReadings"]
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
        raw = json.dumps(body)  # Python writes NaN / Infinity literals
        assert "NaN" in raw or "Infinity" in raw
        b = err(client.post("/v1/localize", content=raw, headers={"content-type": "application/json"}), 422, "invalid_request")
        assert path[-1] in b["message"]


def test_unsupported_images_are_415(client):
    err(client.post("/v1/localize", json=geopose_request(image=b"GIF89a" + b"\0" * 100, fmt="BMP")), 415, "unsupported_image")
    err(client.post("/v1/localize", json=geopose_request(image=b"GIF89a" + b"\0" * 100)), 415, "unsupported_image")
    err(client.post("/v1/localize", json=geopose_request(image=b"GIF89a" + b"\0" * 100, fmt="RGBA32")), 422, "size_mismatch")
    err(client.post("/v1/localize", content=b"hello", headers={"content-type": "text/plain"}), 415, "unsupported_media_type")
    err(client.post("/v1/localize/upload", json={"a": 1}), 415, "unsupported_media_type")
    files = {"image": ("q.gif", b"GIF89a" + b"\0" * 100, "image/gif")}
    lat, lon = query_case()[3]
    err(client.post("/v1/localize/upload", files=files, data={"lat": lat, "lon": lon, "heading_deg": 0}), 415, "unsupported_image")


def test_prior_outside_coverage_is_422_naming_it(client):
    b = err(client.post("/v1/localize", json=geopose_request(latlon=(22.4, 114.3), labels=query_case()[0], k=query_case()[1],
                                                                heading=0.0)), 422, "outside_coverage")
    assert "coverage of scene 'synthetic-street-2-model'" in b["message"] and "lat 22." in b["message"]
    b = err(client.post("/v1/localize", json=geopose_request(latlon=(-45.0, -170.0), labels=query_case()[0], k=query_case()[1],
                                                                heading=0.0)), 422, "outside_coverage")


def _mut(fn):
    body = geopose_request()
    fn(body)
    return body


@pytest.mark.parametrize("name, mutate, code", [
    ("bad base64", lambda b: b["sensorReadings"]["cameraReadings"][0].update(imageBytes="###"), "invalid_base64"),
    ("empty image", lambda b: b["sensorReadings"]["cameraReadings"][0].update(imageBytes=""), "empty_image"),
    ("truncated png", lambda b: b["sensorReadings"]["cameraReadings"][0].update(
        imageBytes=base64.b64encode(png_bytes(query_case()[0])[:200]).decode()), "invalid_image"),
    ("no geolocation", lambda b: b["sensorReadings"].update(geolocationReadings=[]), "invalid_request"),
    ("no camera reading", lambda b: b["sensorReadings"].update(cameraReadings=[]), "invalid_request"),
    ("two camera readings", lambda b: b["sensorReadings"].update(
        cameraReadings=b["sensorReadings"]["cameraReadings"] * 2), "invalid_request"),
    ("preset not allowed", lambda b: b.update(preset="paper-full"), "preset_not_allowed"),
    ("unknown preset", lambda b: b.update(preset="huge"), "preset_not_allowed"),
    ("latitude > 90", lambda b: b["sensorReadings"]["geolocationReadings"][0].update(latitude=91), "invalid_request"),
    ("wrong type", lambda b: b.update(type="pose"), "invalid_request"),
    ("string for number", lambda b: b["sensorReadings"]["geolocationReadings"][0].update(longitude="east"), "invalid_request"),
    ("unknown sensor id", lambda b: b["sensorReadings"]["cameraReadings"][0].update(sensorId="nope"), "unknown_sensor"),
    ("sensor type mismatch", lambda b: b["sensorReadings"]["cameraReadings"][0].update(sensorId="gnss"), "sensor_type_mismatch"),
    ("size mismatch", lambda b: b["sensorReadings"]["cameraReadings"][0].update(size=[10, 10]), "size_mismatch"),
    ("wrong param count", lambda b: b["sensorReadings"]["cameraReadings"][0]["params"].update(modelParams=[1, 2]), "invalid_camera"),
    ("negative focal", lambda b: b["sensorReadings"]["cameraReadings"][0]["params"].update(
        modelParams=[-100, 100, 100, 75]), "invalid_camera"),
    ("tiny focal", lambda b: b["sensorReadings"]["cameraReadings"][0]["params"].update(
        modelParams=[1e-6, 1e-6, 100, 75]), "invalid_camera"),
    ("unknown camera model", lambda b: b["sensorReadings"]["cameraReadings"][0]["params"].update(model="FISHEYE"), "unsupported_camera"),
    ("rotated image", lambda b: b["sensorReadings"]["cameraReadings"][0].update(
        imageOrientation={"rotation": 90}), "unsupported_orientation"),
    ("photo without segmenter", lambda b: b.update(image_kind="photo"), "no_segmenter"),
    ("mapping-file palette", lambda b: b.update(palette="/etc/passwd"), "invalid_request"),
    ("invalid json", None, "invalid_request"),
])
def test_bad_requests_are_422(client, name, mutate, code):
    if mutate is None:
        r = client.post("/v1/localize", content=b'{"id": ', headers={"content-type": "application/json"})
    else:
        r = client.post("/v1/localize", json=_mut(mutate))
    err(r, 422, code)


def test_unknown_colours_and_labels_are_422(client):
    labels, *_ = query_case()
    rgb = np.zeros((*labels.shape, 3), np.uint8)
    rgb[...] = (12, 34, 56)  # in no palette
    b = err(client.post("/v1/localize", json=geopose_request(image=png_bytes(rgb))), 422, "invalid_image")
    assert "not in the" in b["message"]
    bad = labels.copy()
    bad[:5] = 17  # not a class id
    err(client.post("/v1/localize", json=geopose_request(image=png_bytes(bad))), 422, "invalid_image")
    # unknown='void' turns them into void and localizes anyway
    r = client.post("/v1/localize", json=geopose_request(image=png_bytes(bad), unknown="void"))
    assert r.status_code == 200 and r.json()["semvps"]["warnings"]


def test_all_void_query_is_refused_with_the_reason(client):
    """Nothing to match (the engine's class-compatibility rule): a 422 that says so, no pose."""
    labels, *_ = query_case()
    r = client.post("/v1/localize", json=geopose_request(image=png_bytes(np.full_like(labels, 255))))
    b = err(r, 422, "cannot_localize")
    assert "nothing to match" in b["message"]


def test_scorer_is_what_ran(client):
    for scorer in ("exact", "fast"):
        r = client.post("/v1/localize", json=geopose_request(scorer=scorer))
        assert r.status_code == 200, r.text
        assert r.json()["semvps"]["scorer"] == scorer
    assert client.post("/v1/localize", json=geopose_request()).json()["semvps"]["scorer"] == "fast"  # the default
    err(client.post("/v1/localize", json=geopose_request(scorer="magic")), 422, "scorer_unavailable")


def test_404_405_are_typed(client):
    err(client.get("/v1/nothing"), 404, "not_found")
    err(client.get("/v1/localize"), 405, "method_not_allowed")


# --- API key, binding ---------------------------------------------------------------------------


def test_non_loopback_bind_needs_an_api_key():
    from semvps.service.app import check_bind, create_app

    with pytest.raises(ValueError, match="API key"):
        create_app(SCENE, host="0.0.0.0")
    with pytest.raises(ValueError, match="API key"):
        check_bind("192.0.2.7", None)
    for h in ("127.0.0.1", "localhost", "::1", "127.1.2.3"):
        check_bind(h, None)
    create_app(SCENE, host="0.0.0.0", api_key="k")  # builds (nothing loads until the lifespan)


def test_api_key_is_required_when_set():
    with LiveServer(SCENE, api_key="s3cret", **FAST) as s, s.client() as c:
        assert c.get("/healthz").json()["auth_required"] is True
        err(c.get("/v1/info"), 401, "unauthorized")
        err(c.get("/v1/info", headers={"X-API-Key": "wrong"}), 401, "unauthorized")
        err(c.post("/v1/localize", json=geopose_request()), 401, "unauthorized")
        assert c.get("/v1/info", headers={"X-API-Key": "s3cret"}).status_code == 200
        r = c.post("/v1/localize", json=geopose_request(), headers={"X-API-Key": "s3cret"})
        assert r.status_code == 200, r.text
        assert c.get("/").status_code == 200  # the viewer page itself is public; it asks for the key


def test_depth_when_asked_is_the_models_range_at_the_answer(client):
    """Paper §5.2 "precise AR": the answer carries the model's depth at the estimated pose (16-bit mm PNG)."""
    from PIL import Image

    req = geopose_request()
    assert client.post("/v1/localize", json=req).json()["semvps"]["depth"] is None
    req["depth"] = True
    body = client.post("/v1/localize", json=req).json()
    d = body["semvps"]["depth"]
    mm = np.asarray(Image.open(io.BytesIO(base64.b64decode(d["png_base64"]))))
    assert mm.dtype == np.uint16 and mm.shape == (d["height"], d["width"]) == tuple(body["semvps"]["working_size_px"][::-1])
    # independent truth: ray-cast the model at the returned pose with the working camera
    import semvps
    from semvps.frames import Pose

    labels, k, truth, latlon, heading = query_case()
    kw = k.scaled(body["semvps"]["working_size_px"][0] / k.width)
    p = body["semvps"]["pose"]
    with semvps.Localizer(semvps.load_scene(SCENE)) as loc:
        ref = loc.depth_at(Pose(tuple(p["position_local"]), p["yaw_deg"], p["pitch_deg"], p["roll_deg"]), kw)
    fin = np.isfinite(ref) & (ref < 65.0)
    assert np.abs(mm[fin] / 1000.0 - ref[fin]).max() < 0.002 and (mm[~np.isfinite(ref)] == 0).all()
