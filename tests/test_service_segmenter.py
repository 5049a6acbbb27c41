"""Optional parts of a server: an ONNX segmenter for photos (image_kind=photo), a panorama DB."""

from __future__ import annotations

import io

import numpy as np
import pytest

from test_service_common import FAST, SCENE, LiveServer, geopose_request, query_case

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")


def test_photo_is_segmented_then_localized(tmp_path):
    from PIL import Image

    from semvps.classes import MATERIALS
    from semvps.segment.onnx import OnnxSegmenter, read_photo

    from test_segment_onnx import make
    from test_service_api import direct_localize
    from test_service_common import city

    model = make(tmp_path, h=16, w=16, stride=2)
    labels, k, truth, latlon, heading = query_case()
    # a "photo" in the tiny model's colours: sky blue above the horizon, dark building below
    photo = np.zeros((*labels.shape, 3), np.uint8)
    photo[labels == 0] = (20, 20, 250)
    photo[labels != 0] = (10, 10, 10)
    buf = io.BytesIO()
    Image.fromarray(photo).save(buf, format="JPEG", quality=95)
    with LiveServer(SCENE, segmenter=str(model), **FAST) as s, s.client() as c:
        assert c.get("/v1/info").json()["segmenter"] is True
        r = c.post("/v1/localize", json=geopose_request(image=buf.getvalue(), fmt="JPG", image_kind="photo"))
        assert r.status_code == 200, r.text
        b = r.json()
        assert b["semvps"]["status"] in ("ok", "low_confidence") and b["geopose"] is not None
        # the segmenter did its job: its sky is the rendered query's sky (the 16 x 16 model blurs the skyline)
        rgb = read_photo(io.BytesIO(buf.getvalue()), 10**7)
        seg = OnnxSegmenter(str(model), class_set=city().model.class_set).segment(rgb, rectify_with=(k, 0.0, 0.0))
        sky = MATERIALS.id("sky")
        assert np.mean((seg == sky) == (labels == sky)) > 0.9
        # and the answer is the library's on those labels (not the prior, which is 0.92 m / 2° off the truth:
        # a sky / stone photo of a city with glass and ground is matched 3 m off, and that is the engine's answer)
        ref = direct_localize(seg, k, latlon, heading)
        np.testing.assert_allclose(b["semvps"]["pose"]["position_model"], ref.position_model_m, atol=1e-9)
        assert b["semvps"]["pose"]["yaw_deg"] == pytest.approx(ref.pose.yaw_deg, abs=1e-9)
        assert b["semvps"]["status"] == ref.status and b["semvps"]["disagreement"] == pytest.approx(ref.disagreement)
        # a PNG photo works too
        buf2 = io.BytesIO()
        Image.fromarray(photo).save(buf2, format="PNG")
        r2 = c.post("/v1/localize", json=geopose_request(image=buf2.getvalue(), image_kind="photo"))
        assert r2.status_code == 200, r2.text


def test_panorama_db_is_opened_and_checked_against_the_scene(tmp_path):
    zarr = pytest.importorskip("zarr")  # noqa: F841
    from semvps.db import Area, build_database

    from test_service_common import city

    _, _, truth, *_ = query_case()
    out = tmp_path / "city.zarr"
    build_database(city().model, Area.disc(truth.position_m[:2], 2.0), out=out, spacing_m=1.0, pano_res_deg=2.0,
                   levels_deg=(), n_workers=1)
    with LiveServer(SCENE, db=str(out), **FAST) as s, s.client() as c:
        info = c.get("/v1/info").json()
        assert info["scene"]["panorama_db"] == out.name  # the name, never the server's path
        r = c.post("/v1/localize", json=geopose_request())
        assert r.status_code == 200, r.text

    other = LiveServer("synthetic:street:3", db=str(out), **FAST)  # another city: the DB does not match
    with pytest.raises(RuntimeError, match="failed to start"):
        other.start()
