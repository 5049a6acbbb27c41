"""Where the cameras stand, through the thin layers: ``track`` (the prior's altitude with a
stated vertical accuracy, else the ground + the camera height, in the prior's region and the
predicted one) and the service engine (``altitudeAccuracy``, ``terrain=``)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

import semvps
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.demo import dynamic_as_void
from semvps.render import RayCaster
from semvps.search.candidates import ground_below
from semvps.track import track
from semvps.track.run import TrackOptions
from semvps.track.sequences import SequenceSpec, make_sequence

SMALL_CAM = Intrinsics(155.0, 155.0, 80.0, 67.0, 160, 134)
FAST = semvps.Config(name="test", region="auto", working_width_px=64, pano_res_deg=1.0, spacing_m=2.0, escalate=False, top_k=4,
                     refine=False)


@pytest.fixture(scope="module")
def walk():
    city = synthetic.make_city("street-slope", 0)
    loc = semvps.Localizer(city.model)
    rc = RayCaster(dynamic_as_void(city.reality))
    spec = SequenceSpec(n_frames=3, spacing_m=4.0, gnss_bias_sigma_m=2.0, gnss_white_m=0.5, imu_yaw_bias_deg=3.0)
    seq = make_sequence(city, loc.caster, rc, spec, seed=3, camera=SMALL_CAM)
    yield city, loc, seq
    rc.close()
    loc.close()


def test_track_cameras_at_the_stated_altitude_else_ground_plus_height(walk):
    city, loc, seq = walk
    oz = float(city.model.origin_m[2])
    frames = [dataclasses.replace(f, position_model=(*f.position_model[:2], f.position_model[2] + 0.7)) for f in seq.frames]
    res = track(loc, frames, queries=seq.queries, config=FAST, options=TrackOptions(altitude_accuracy_m=0.5, refine_predicted=False))
    assert res.filter["frames_predicted_region"] >= 1  # both kinds of search are covered
    for f, out in zip(frames, res.frames):
        z = np.asarray(out.single.search.candidates.positions_m)[:, 2]
        assert np.allclose(z, f.position_model[2] - oz, atol=1e-6)
    res = track(loc, frames, queries=seq.queries, config=FAST.with_(camera_height_m=2.0),
                options=TrackOptions(refine_predicted=False))
    assert res.filter["frames_predicted_region"] >= 1
    for out in res.frames:
        c = out.single.search.candidates
        above = np.asarray(c.positions_m)[:, 2] - np.asarray(c.ground_m)
        assert np.allclose(above, 2.0, atol=1e-6)


pytest.importorskip("rasterio")
sys.path.insert(0, str(Path(__file__).parent))
from test_terrain import CENTRES, X0, Y0, box_obj, plane_z, write_dtm_utm  # noqa: E402


def raised_dtm(path: Path, up_m: float) -> Path:
    """The tilted-plane DTM of test_terrain, ``up_m`` higher: a ground the boxes cannot give."""
    import rasterio

    src = path.with_name("plane.tif")
    write_dtm_utm(src)
    with rasterio.open(src) as ds:
        z, prof = ds.read(1), ds.profile
    z = np.where(z == prof["nodata"], z, z + up_m).astype(np.float32)
    with rasterio.open(path, "w", **prof) as ds:
        ds.write(z, 1)
    return path


def test_service_engine_loads_the_terrain_and_reads_altitude_accuracy(tmp_path):
    pytest.importorskip("fastapi")
    from semvps.service import schemas as S
    from semvps.service.engine import Engine

    obj = box_obj(tmp_path / "boxes.obj", CENTRES, unshared=True)
    dtm = raised_dtm(tmp_path / "dtm.tif", 3.0)
    eng = Engine(str(obj), crs="EPSG:2056", terrain=dtm, warm_up=False)
    eng.start()
    try:
        sc = eng.scene
        xy = np.array([[X0 + 20.0, Y0 + 5.0], [X0 - 35.0, Y0 - 70.0]])
        loc = sc.to_local(np.column_stack([xy, np.zeros(2)]))[:, :2]
        z, ok = ground_below(eng.caster, loc)
        assert ok.all()
        assert np.allclose(z + sc.origin_m[2], plane_z(xy[:, 0], xy[:, 1]) + 3.0, atol=0.05)
        # the GeoPose reading's altitudeAccuracy fills the prior's altitude accuracy
        lat, lon, _ = eng.geo.latlon_from_local(np.array([loc[0, 0], loc[0, 1], 0.0]))
        from test_service_common import geopose_request

        labels = np.zeros((60, 80), np.uint8)
        labels[:30] = 1
        k = Intrinsics(80.0, 80.0, 40.0, 30.0, 80, 60)
        for vacc, want in ((0.8, 0.8), (0.0, None), (None, None)):
            body = geopose_request(labels, k, (lat, lon), 10.0, preset="auto")
            g = body["sensorReadings"]["geolocationReadings"][0]
            g["altitude"] = float(plane_z(*xy[0])) + 4.5
            if vacc is not None:
                g["altitudeAccuracy"] = vacc
            prep = eng.prepare(S.GeoPoseRequest.model_validate(body))
            eng.release(prep)
            assert prep.prior.altitude_accuracy_m == want
    finally:
        eng.close()
