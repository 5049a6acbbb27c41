"""Label images in: palettes, unknown colours, refusals (size, depth, truncation), cameras."""

import io
import math
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from semvps.camera import Intrinsics
from semvps.classes import MATERIALS, SKYLINE, VOID
from semvps.query import (
    BrownConrady,
    Query,
    QueryError,
    exif_camera,
    intrinsics_from_exif,
    load_query,
    read_label_image,
    to_working_resolution,
    undistort_labels,
)

SKY, STONE, GLASS, METAL, FOLIAGE, OTHERS = range(6)


def save(tmp_path, name, arr, mode=None, **kw):
    p = tmp_path / name
    Image.fromarray(arr, mode=mode).save(p, **kw) if mode else Image.fromarray(arr).save(p, **kw)
    return p


def stripes(values, h=6, w_each=5):
    """(h, len(values) * w_each) image whose column band i holds values[i]."""
    v = np.asarray(values)
    cols = np.repeat(np.arange(len(values)), w_each)
    return np.broadcast_to(v[cols], (h, *v[cols].shape)).copy()


# --- ids -------------------------------------------------------------------------------


def test_greyscale_ids(tmp_path):
    ids = stripes(np.array([0, 1, 2, 3, 4, 5, 255], np.uint8))
    li = read_label_image(save(tmp_path, "ids.png", ids))
    np.testing.assert_array_equal(li.labels, ids)
    assert li.source == "ids" and li.warnings == ()


def test_indexed_png_reads_indices_as_ids(tmp_path):
    ids = stripes(np.array([0, 1, 5], np.uint8))
    im = Image.fromarray(ids, mode="L").convert("P")
    im.putpalette(MATERIALS.palette().ravel().tolist())
    p = tmp_path / "idx.png"
    im.save(p)
    li = read_label_image(p)
    np.testing.assert_array_equal(li.labels, ids)
    assert li.warnings == ()


def test_indexed_png_whose_palette_disagrees_warns(tmp_path):
    ids = stripes(np.array([0, 1], np.uint8))
    im = Image.fromarray(ids, mode="L").convert("P")
    pal = MATERIALS.palette().copy()
    pal[[0, 1]] = pal[[1, 0]]  # index 0 coloured as stone, 1 as sky
    im.putpalette(pal.ravel().tolist())
    p = tmp_path / "swapped.png"
    im.save(p)
    li = read_label_image(p)
    np.testing.assert_array_equal(li.labels, ids)
    assert any("disagrees" in w for w in li.warnings)
    by_colour = read_label_image(p, palette="materials")
    np.testing.assert_array_equal(by_colour.labels, 1 - ids)


def test_bad_ids_error_lists_values_and_counts(tmp_path):
    ids = stripes(np.array([0, 7, 7, 9, 255], np.uint8), h=4, w_each=3)
    p = save(tmp_path, "bad.png", ids)
    with pytest.raises(QueryError) as e:
        read_label_image(p, palette="ids")
    msg = str(e.value)
    assert "7: 24 px" in msg and "9: 12 px" in msg and "bad.png" in msg
    li = read_label_image(p, palette="ids", unknown="void")
    assert li.labels[0, 3] == VOID and li.labels[0, 0] == 0
    assert li.unknown_colors == {7: 24, 9: 12} and li.warnings


def test_ids_of_another_class_set(tmp_path):
    ids = stripes(np.array([0, 1, 255], np.uint8))
    li = read_label_image(save(tmp_path, "s.png", ids), class_set=SKYLINE)
    np.testing.assert_array_equal(li.labels, ids)
    with pytest.raises(QueryError, match="2: "):
        read_label_image(save(tmp_path, "s2.png", stripes(np.array([0, 2], np.uint8))), class_set=SKYLINE)


def test_rgb_with_ids_palette_is_refused(tmp_path):
    rgb = MATERIALS.colorize(stripes(np.array([0, 1], np.uint8)))
    with pytest.raises(QueryError, match="single-channel"):
        read_label_image(save(tmp_path, "rgb.png", rgb), palette="ids")


# --- colours ---------------------------------------------------------------------------


def test_paper_palette_rgb_auto_and_explicit(tmp_path):
    ids = stripes(np.array([0, 1, 2, 3, 4, 5, 255], np.uint8))
    p = save(tmp_path, "mat.png", MATERIALS.colorize(ids))
    for pal in ("auto", "materials"):
        li = read_label_image(p, palette=pal)
        np.testing.assert_array_equal(li.labels, ids)
    assert read_label_image(p).source == "rgb:materials (auto)"


def test_unknown_colours_error_lists_colours_and_counts(tmp_path):
    rgb = MATERIALS.colorize(stripes(np.array([0, 1, 1], np.uint8), h=2, w_each=2))
    rgb[0, 0] = (1, 2, 3)
    rgb[1, 0] = (1, 2, 3)
    rgb[0, 5] = (9, 9, 9)
    p = save(tmp_path, "unk.png", rgb)
    with pytest.raises(QueryError) as e:
        read_label_image(p, palette="materials")
    msg = str(e.value)
    assert "(1, 2, 3): 2 px" in msg and "(9, 9, 9): 1 px" in msg and "2 colours" in msg and "unk.png" in msg


def test_unknown_colours_void_warns(tmp_path):
    rgb = MATERIALS.colorize(stripes(np.array([0, 1], np.uint8), h=2, w_each=2))
    rgb[0, 0] = (1, 2, 3)
    li = read_label_image(save(tmp_path, "unk.png", rgb), palette="materials", unknown="void")
    assert li.labels[0, 0] == VOID and li.labels[1, 0] == SKY and li.labels[0, 3] == STONE
    assert li.unknown_colors == {(1, 2, 3): 1}
    assert len(li.warnings) == 1 and "(1, 2, 3): 1 px" in li.warnings[0] and "void" in li.warnings[0]


def test_unknown_policy_is_checked(tmp_path):
    p = save(tmp_path, "ids.png", np.zeros((2, 2), np.uint8))
    with pytest.raises(QueryError, match="unknown"):
        read_label_image(p, unknown="ignore")
    with pytest.raises(QueryError, match="palette"):
        read_label_image(p, palette=42)
    with pytest.raises(QueryError, match="unknown label set"):
        read_label_image(p, palette="pascal")


def test_transparent_pixels_are_void(tmp_path):
    ids = stripes(np.array([0, 1], np.uint8), h=2, w_each=2)
    rgba = np.dstack([MATERIALS.colorize(ids), np.full(ids.shape, 255, np.uint8)])
    rgba[0, 0, 3] = 0
    rgba[0, 1, :3] = (7, 7, 7)  # unknown colour, but transparent: not reported
    rgba[0, 1, 3] = 0
    li = read_label_image(save(tmp_path, "a.png", rgba))
    assert li.labels[0, 0] == VOID and li.labels[0, 1] == VOID and li.labels[1, 0] == SKY
    assert li.unknown_colors == {}


def test_jpeg_label_image_warns_and_hints(tmp_path):
    rgb = MATERIALS.colorize(stripes(np.array([1, 2, 3, 4], np.uint8), h=16, w_each=16))
    p = tmp_path / "lossy.jpg"
    Image.fromarray(rgb).save(p, quality=60)
    with pytest.raises(QueryError, match="PNG"):
        read_label_image(p, palette="materials")
    li = read_label_image(p, palette="materials", unknown="void")
    assert any("lossy" in w for w in li.warnings)


# --- refusals --------------------------------------------------------------------------


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def _png_header_only(w: int, h: int, depth: int = 8, ctype: int = 2) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)  # far too little data: decoding would fail
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


@pytest.mark.parametrize("w,h", [(40000, 40000), (9000, 9000)])
def test_huge_png_refused_before_decoding(tmp_path, w, h):
    p = tmp_path / "huge.png"
    p.write_bytes(_png_header_only(w, h))
    assert p.stat().st_size < 200
    with pytest.raises(QueryError) as e:
        read_label_image(p)
    msg = str(e.value)
    assert f"{w}x{h}" in msg and "limit" in msg and "before decoding" in msg and "huge.png" in msg


def test_pixel_limit_is_a_parameter(tmp_path):
    p = save(tmp_path, "ids.png", np.zeros((30, 40), np.uint8))
    with pytest.raises(QueryError, match="limit"):
        read_label_image(p, max_pixels=1000)
    assert read_label_image(p, max_pixels=1200).labels.shape == (30, 40)


def test_huge_jpeg_refused_from_header(tmp_path):
    # not a PNG: PIL's lazy open gives the size without decoding
    p = tmp_path / "big.jpg"
    Image.new("RGB", (1000, 600)).save(p)
    with pytest.raises(QueryError, match="before decoding"):
        read_label_image(p, max_pixels=500_000)


def test_16bit_png_refused(tmp_path):
    p = save(tmp_path, "g16.png", np.arange(12, dtype=np.uint16).reshape(3, 4))
    with pytest.raises(QueryError, match="16-bit"):
        read_label_image(p)
    ok, enc = cv2.imencode(".png", np.zeros((3, 4, 3), np.uint16))
    p2 = tmp_path / "rgb16.png"
    p2.write_bytes(enc.tobytes())
    with pytest.raises(QueryError, match="16-bit"):
        read_label_image(p2, palette="materials")


def test_truncated_png_names_the_file(tmp_path):
    rng = np.random.default_rng(1)
    p = save(tmp_path, "full.png", rng.integers(0, 6, (64, 64), dtype=np.uint8))
    data = p.read_bytes()
    t = tmp_path / "cut.png"
    t.write_bytes(data[: len(data) // 2])
    with pytest.raises(QueryError) as e:
        read_label_image(t)
    assert "cut.png" in str(e.value) and "truncated" in str(e.value)


def test_missing_and_non_image_files(tmp_path):
    with pytest.raises(QueryError, match="does not exist"):
        read_label_image(tmp_path / "nope.png")
    bad = tmp_path / "text.png"
    bad.write_text("hello")
    with pytest.raises(QueryError, match="not an image"):
        read_label_image(bad)


def test_stream_input(tmp_path):
    buf = io.BytesIO()
    Image.fromarray(np.full((3, 3), 2, np.uint8)).save(buf, "PNG")
    buf.seek(0)
    assert (read_label_image(buf).labels == 2).all()


# --- cameras ---------------------------------------------------------------------------


def _jpeg_with_exif(path, size, tags, orientation=None):
    ex = Image.Exif()
    ex[0x010F] = "TestPhone"
    if orientation:
        ex[0x0112] = orientation
    sub = ex.get_ifd(0x8769)
    for k, v in tags.items():
        sub[k] = v
    Image.new("RGB", size, (90, 90, 90)).save(path, exif=ex)
    return path


def test_exif_35mm_equivalent(tmp_path):
    p = _jpeg_with_exif(tmp_path / "f35.jpg", (400, 300), {0xA405: 26})
    k = intrinsics_from_exif(p)
    f = 26 * 500 / math.hypot(36, 24)
    assert (k.width, k.height) == (400, 300)
    assert k.fx == pytest.approx(f) and k.fy == pytest.approx(f)
    assert (k.cx, k.cy) == (200, 150)
    # 26 mm equivalent: diagonal FOV 2 atan(43.27 / 52) ≈ 79.5°
    assert k.diagonal_fov_deg == pytest.approx(2 * math.degrees(math.atan(math.hypot(36, 24) / 52)), abs=1e-6)


def test_exif_focal_plane_resolution_beats_35mm(tmp_path):
    # 4.0 mm lens, 1000 px per cm on the sensor; the image was downsized 2x from 800 px
    tags = {0x920A: 4.0, 0xA20E: 1000.0, 0xA20F: 1000.0, 0xA210: 3, 0xA002: 800, 0xA003: 600, 0xA405: 99}
    k, note = exif_camera(_jpeg_with_exif(tmp_path / "fp.jpg", (400, 300), tags))
    assert k.fx == pytest.approx(4.0 * 100.0 * 0.5) and "FocalPlaneXResolution" in note


def test_exif_focal_length_with_sensor_width(tmp_path):
    p = _jpeg_with_exif(tmp_path / "fl.jpg", (400, 300), {0x920A: 5.0})
    with pytest.raises(QueryError, match="sensor width"):
        intrinsics_from_exif(p)
    k = intrinsics_from_exif(p, sensor_width_mm=6.4)
    assert k.fx == pytest.approx(5.0 / 6.4 * 400)


def test_exif_orientation_transposes_the_camera(tmp_path):
    tags = {0x920A: 4.0, 0xA20E: 100.0, 0xA20F: 50.0, 0xA210: 4}
    k = intrinsics_from_exif(_jpeg_with_exif(tmp_path / "rot.jpg", (400, 300), tags, orientation=6))
    assert (k.width, k.height) == (300, 400)
    assert k.fx == pytest.approx(200.0) and k.fy == pytest.approx(400.0)


def test_exif_without_focal_length_is_a_clear_error(tmp_path):
    p = _jpeg_with_exif(tmp_path / "nofocal.jpg", (64, 48), {0x9003: "2024:01:01 00:00:00"})
    with pytest.raises(QueryError) as e:
        intrinsics_from_exif(p)
    assert "nofocal.jpg" in str(e.value) and "focal length" in str(e.value) and "fov_deg" in str(e.value)
    plain = tmp_path / "plain.jpg"
    Image.new("RGB", (8, 8)).save(plain)
    with pytest.raises(QueryError, match="no EXIF"):
        intrinsics_from_exif(plain)


def test_brown_conrady_validation_and_parse():
    assert BrownConrady.parse("k1=-0.1,k2=0.01") == BrownConrady(k1=-0.1, k2=0.01)
    assert BrownConrady.parse([0.1]).k1 == 0.1
    for bad in ("k1=x", "q=1", "k1"):
        with pytest.raises(QueryError):
            BrownConrady.parse(bad)
    with pytest.raises(QueryError, match="finite"):
        BrownConrady(k1=float("nan"))


def test_undistort_zero_is_identity():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 6, (60, 80), dtype=np.uint8)
    k = Intrinsics.from_fov(90, 80, 60)
    np.testing.assert_array_equal(undistort_labels(labels, k, BrownConrady()), labels)


@pytest.mark.parametrize("k1,pd", [(-0.25, (250.5, 60.5)), (0.15, (285.5, 40.5)), (-0.1, (40.5, 200.5))])
def test_undistort_moves_a_point_where_opencv_says(k1, pd):
    k = Intrinsics.from_fov(100, 320, 240)
    d = BrownConrady(k1=k1)
    labels = np.full((240, 320), OTHERS, np.uint8)
    pd = np.array(pd)  # a distorted pixel centre towards a corner
    i, j = int(pd[1]), int(pd[0])
    labels[i - 1 : i + 2, j - 1 : j + 2] = GLASS
    out = undistort_labels(labels, k, d)
    # truth from OpenCV (its pixel centres are integers, ours at +0.5)
    Kcv = k.K.copy()
    Kcv[:2, 2] -= 0.5
    pu = cv2.undistortPoints((pd - 0.5).reshape(1, 1, 2), Kcv, d.coeffs, P=Kcv).reshape(2) + 0.5
    rows, cols = np.nonzero(out == GLASS)
    assert rows.size > 0
    centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
    assert np.linalg.norm(centroid - pu) < 1.0, (centroid, pu)
    assert np.linalg.norm(pu - pd) > 3  # the distortion really moved it
    # removing pincushion (k1 > 0) samples beyond the frame at the corners: no source, void
    assert (out[0, 0] == VOID) == (k1 > 0)


def test_working_resolution_scales_labels_and_camera():
    k = Intrinsics.from_fov(120, 1000, 750)
    labels = np.zeros((750, 1000), np.uint8)
    labels[:, 500:] = STONE
    labels[375:, :] = OTHERS
    lab, kk = to_working_resolution(labels, k, 250)
    assert lab.shape == (188, 250) and (kk.width, kk.height) == (250, 188)
    assert kk.fx == pytest.approx(k.fx * 0.25) and kk.cx == pytest.approx(125.0)
    assert kk.diagonal_fov_deg == pytest.approx(k.diagonal_fov_deg, abs=0.2)
    assert lab[10, 10] == SKY and lab[10, 200] == STONE and lab[180, 10] == OTHERS
    with pytest.raises(QueryError, match="labels are"):
        to_working_resolution(labels[:, :999], k, 250)


# --- load_query ------------------------------------------------------------------------


def test_load_query_default_camera_warns_and_scales(tmp_path):
    ids = np.zeros((300, 400), np.uint8)
    ids[150:] = OTHERS
    p = save(tmp_path, "q.png", ids)
    q = load_query(p, working_width_px=100)
    assert isinstance(q, Query) and q.labels.shape == (75, 100)
    assert (q.intrinsics.width, q.intrinsics.height) == (100, 75)
    assert q.intrinsics.diagonal_fov_deg == pytest.approx(120, abs=0.5)
    assert any("120°" in w for w in q.warnings)


def test_load_query_camera_spec_for_another_resolution(tmp_path):
    p = save(tmp_path, "q.png", np.zeros((300, 400), np.uint8))
    q = load_query(p, camera_spec="fx=500,fy=500,cx=400,cy=300,width=800,height=600")
    assert q.intrinsics == Intrinsics(250, 250, 200, 150, 400, 300) and q.warnings == ()
    q2 = load_query(p, camera_spec="fov_deg=90")
    assert (q2.intrinsics.width, q2.intrinsics.height) == (400, 300)
    assert q2.intrinsics.diagonal_fov_deg == pytest.approx(90)
    with pytest.raises(QueryError, match="aspect"):
        load_query(p, camera_spec="fov_deg=90,width=1000,height=1000")


def test_load_query_exif_from_photo_and_distortion(tmp_path):
    p = save(tmp_path, "q.png", np.full((300, 400), STONE, np.uint8))
    photo = _jpeg_with_exif(tmp_path / "photo.jpg", (800, 600), {0xA405: 26})
    q = load_query(p, exif=photo, distortion="k1=0.2")
    assert q.intrinsics.fx == pytest.approx(26 * 500 / math.hypot(36, 24))
    assert "35mm" in q.camera_source
    assert (q.labels[150, 200] == STONE) and (q.labels[0, 0] == VOID)


def test_load_query_reads_exif_of_the_label_file_itself(tmp_path):
    ex = Image.Exif()
    ex[0x010F] = "TestPhone"
    ex.get_ifd(0x8769)[0xA405] = 24
    p = tmp_path / "withexif.png"
    Image.fromarray(np.zeros((30, 40), np.uint8)).save(p, exif=ex)
    q = load_query(p)
    assert q.intrinsics.fx == pytest.approx(24 * 50 / math.hypot(36, 24)) and q.warnings == ()
    q2 = load_query(p, exif=False)
    assert q2.intrinsics.diagonal_fov_deg == pytest.approx(120) and q2.warnings
