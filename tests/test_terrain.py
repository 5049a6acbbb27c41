"""The ground of real models as published: a GeoTIFF DTM in another CRS (``terrain=``), a
bare mesh split into buildings, and the ground height the candidates stand on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from semvps.citymodel.load import ModelError, load_model
from semvps.render import RayCaster
from semvps.search.candidates import ground_below

rasterio = pytest.importorskip("rasterio")

X0, Y0, Z0 = 2684600.0, 1246400.0, 450.0  # LV95 (EPSG:2056), Zurich
GX, GY = 0.06, -0.035  # the plane's grades


def plane_z(x, y):
    return Z0 + GX * (np.asarray(x) - X0) + GY * (np.asarray(y) - Y0)


def box_obj(path: Path, centres, size=10.0, height=12.0, unshared=False) -> Path:
    """Boxes standing on the tilted plane (their bottom corners on it), one OBJ without groups."""
    vs, fs = [], []
    quads = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7)]
    for cx, cy in centres:
        h = size / 2
        xy = [(cx - h, cy - h), (cx + h, cy - h), (cx + h, cy + h), (cx - h, cy + h)]
        bottom = [(x, y, float(plane_z(x, y))) for x, y in xy]
        top = [(x, y, float(plane_z(cx, cy)) + height) for x, y in xy]
        corners = bottom + top
        for q in quads:
            for tri in ((q[0], q[1], q[2]), (q[0], q[2], q[3])):
                if unshared:
                    base = len(vs)
                    vs.extend(corners[k] for k in tri)
                    fs.append((base, base + 1, base + 2))
                else:
                    fs.append(tuple(len(vs) + k for k in tri))
        if not unshared:
            vs.extend(corners)
    # shared: faces were numbered before their box's vertices were appended
    lines = [f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in vs] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in fs]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_dtm_utm(path: Path, res_m: float = 2.0, half_m: float = 400.0) -> None:
    """The tilted plane as a GeoTIFF in UTM 32N (EPSG:32632): heights at the cell centres."""
    from pyproj import Transformer
    from rasterio.transform import from_origin

    to_utm = Transformer.from_crs("EPSG:2056", "EPSG:32632", always_xy=True)
    to_lv = Transformer.from_crs("EPSG:32632", "EPSG:2056", always_xy=True)
    ux, uy = to_utm.transform(X0, Y0)
    n = int(2 * half_m / res_m)
    x_left, y_top = ux - half_m, uy + half_m
    cols, rows = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5)
    ex, ny = x_left + cols * res_m, y_top - rows * res_m
    lx, ly = to_lv.transform(ex, ny)
    z = plane_z(lx, ly).astype(np.float32)
    z[:3, :3] = -9999.0  # a nodata corner
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32", crs="EPSG:32632",
                       transform=from_origin(x_left, y_top, res_m, res_m), nodata=-9999.0) as ds:
        ds.write(z, 1)


CENTRES = [(X0 - 60, Y0 - 40), (X0 + 50, Y0 - 30), (X0 - 10, Y0 + 60), (X0 + 70, Y0 + 55), (X0 - 80, Y0 + 20)]


def _street_ground(scene, rng, n=800, span=100.0):
    xy = np.column_stack([X0, Y0]) + rng.uniform(-span, span, (n, 2))
    loc = scene.to_local(np.column_stack([xy, np.zeros(len(xy))]))[:, :2]
    with RayCaster(scene) as rc:
        z, ok = ground_below(rc, loc)
    return xy, z + scene.origin_m[2], ok


def test_geotiff_dtm_in_another_crs_is_the_ground_within_5_cm(tmp_path):
    dtm = tmp_path / "dtm_utm32.tif"
    write_dtm_utm(dtm)
    obj = box_obj(tmp_path / "boxes.obj", CENTRES)
    m = load_model(obj, crs="EPSG:2056", terrain=dtm)
    g = m.report.ground
    assert g["method"] == "terrain file" and g["source"] == str(dtm) and m.report.ground_added
    lo, hi = m.scene.bounds_m()
    assert hi[0] - lo[0] > 2000  # the rim reaches the margin (1 km) beyond the raster's window
    xy, z, ok = _street_ground(m.scene, np.random.default_rng(1))
    assert ok.all()
    err = np.abs(z - plane_z(xy[:, 0], xy[:, 1]))
    assert err.max() < 0.05, err.max()
    # relief of the raster's window: the plane's rise over it (0.069 x ~1 km), well above zero
    assert 40 < g["relief_m"] < 120
    n_ground = int((m.scene.face_object < 0).sum())
    m2 = load_model(obj, crs="EPSG:2056", terrain=dtm, rules={"geometry": {"add_ground": "auto"}})
    assert int((m2.scene.face_object < 0).sum()) == n_ground


def test_dtm_decimated_to_a_bounded_triangle_count(tmp_path):
    from semvps.citymodel.terrain import terrain_part

    dtm = tmp_path / "dtm.tif"
    write_dtm_utm(dtm, res_m=1.0, half_m=300.0)  # 600 x 600 cells: ~720 000 triangles undecimated
    lo, hi = np.array([X0 - 100, Y0 - 100, 400.0]), np.array([X0 + 100, Y0 + 100, 500.0])
    part, info = terrain_part(dtm, "EPSG:2056", lo, hi, np.array([X0, Y0, 0.0]), 5, max_triangles=20_000)
    assert 15_000 < len(part["faces"]) <= 20_000  # the rim included
    rng = np.random.default_rng(2)
    from semvps.citymodel.scene import Scene

    sc = Scene(part["verts"], part["faces"], part["cls"], np.array([X0, Y0, 0.0]), "EPSG:2056")
    xy = rng.uniform(-100, 100, (300, 2))
    with RayCaster(sc) as rc:
        z, ok = ground_below(rc, xy)
    assert ok.all() and np.abs(z - plane_z(xy[:, 0] + X0, xy[:, 1] + Y0)).max() < 0.05


def test_dtm_errors_name_the_file(tmp_path):
    obj = box_obj(tmp_path / "boxes.obj", CENTRES)
    with pytest.raises(ModelError, match="nope.tif: no such file"):
        load_model(obj, crs="EPSG:2056", terrain=tmp_path / "nope.tif")
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"not a tiff")
    with pytest.raises(ModelError, match="bad.tif: cannot be read as a raster"):
        load_model(obj, crs="EPSG:2056", terrain=bad)
    far = tmp_path / "far.tif"
    from rasterio.transform import from_origin

    with rasterio.open(far, "w", driver="GTiff", width=4, height=4, count=1, dtype="float32", crs="EPSG:32632",
                       transform=from_origin(100000.0, 100000.0, 1.0, 1.0)) as ds:
        ds.write(np.zeros((4, 4), np.float32), 1)
    with pytest.raises(ModelError, match="far.tif: the raster does not cover the model's extent"):
        load_model(obj, crs="EPSG:2056", terrain=far)
    dtm = tmp_path / "dtm.tif"
    write_dtm_utm(dtm)
    with pytest.raises(ModelError, match="the model has no CRS"):
        load_model(obj, crs="local", terrain=dtm)
