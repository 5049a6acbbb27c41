import csv

import numpy as np
import pytest

from semvps.geo import GeoError, GeoFrame, lonlat_to_model, model_to_lonlat

from conftest import data_path


def _rows():
    with open(data_path("reference", "hk80", "hk80_test_points.csv")) as f:
        lines = [l for l in f if not l.startswith("#")]
    cols = ["source", "input_crs", "a", "b", "output_crs", "oa", "ob", "provenance"]
    return [dict(zip(cols, r)) for r in csv.reader(lines)]


def test_hk80_official_converter_points_to_5mm():
    rows = [r for r in _rows() if {r["input_crs"], r["output_crs"]} == {"EPSG:4326", "EPSG:2326"}]
    assert len(rows) >= 2
    for r in rows:
        if r["input_crs"] == "EPSG:4326":
            e, n = lonlat_to_model(float(r["b"]), float(r["a"]), "EPSG:2326")
            assert abs(float(e) - float(r["ob"])) <= 0.005 and abs(float(n) - float(r["oa"])) <= 0.005
        else:
            lon, lat = model_to_lonlat(float(r["b"]), float(r["a"]), "EPSG:2326")
            # compare on the ground: project both to the grid
            e1, n1 = lonlat_to_model(lon, lat, "EPSG:2326")
            e2, n2 = lonlat_to_model(float(r["ob"]), float(r["oa"]), "EPSG:2326")
            assert np.hypot(e1 - e2, n1 - n2) <= 0.005


def test_local_origin_roundtrip_exact_at_hk_coordinates():
    g = GeoFrame("EPSG:2326", (832500.0, 820300.0, 0.0))
    p = g.local_from_latlon(22.32224, 114.14118, 23.128)
    assert abs(p[0]) < 200 and abs(p[1]) < 200  # small local numbers: float32-safe
    lat, lon, h = g.latlon_from_local(p)
    assert lat == pytest.approx(22.32224, abs=1e-8) and lon == pytest.approx(114.14118, abs=1e-8) and h == pytest.approx(23.128)
    # float32 of the local coordinates keeps mm precision, float32 of the raw grid does not
    assert np.abs(p.astype(np.float32) - p).max() < 1e-4
    raw = np.array([832590.508, 820358.910])
    assert np.abs(raw.astype(np.float32) - raw).max() > 1e-3


def test_bad_inputs():
    with pytest.raises(GeoError, match="unknown CRS"):
        lonlat_to_model(114.1, 22.3, "EPSG:999999")
    with pytest.raises(GeoError, match="finite"):
        lonlat_to_model(float("nan"), 22.3, "EPSG:2326")
    with pytest.raises(GeoError, match="latitude"):
        lonlat_to_model(114.1, 95.0, "EPSG:2326")
