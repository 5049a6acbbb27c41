"""GNSS (NMEA) and orientation (gravity + heading) priors."""

import math

import numpy as np
import pytest

from semvps.frames import world_from_camera_rotation
from semvps.priors import (
    PAPER_SEARCH_RADIUS_M,
    GnssPrior,
    OrientationPrior,
    default_search_radius_m,
    nmea_checksum,
    orientation_from_gravity_heading,
    parse_nmea,
)
from semvps.query import QueryError

G = 9.81

# Real sentences: the NMEA 0183 textbook examples and u-blox's protocol specification.
GGA_TEXTBOOK = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"
RMC_TEXTBOOK = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"
GGA_UBLOX = "$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B"
RMC_UBLOX = "$GPRMC,083559.00,A,4717.11437,N,00833.91522,E,0.004,77.52,091202,,,A*57"


def with_checksum(body: str) -> str:
    return f"${body}*{nmea_checksum(body):02X}"


def test_gga_textbook():
    p = parse_nmea(GGA_TEXTBOOK)
    assert p.lat_deg == pytest.approx(48 + 7.038 / 60)
    assert p.lon_deg == pytest.approx(11 + 31.0 / 60)
    assert p.h_m == pytest.approx(545.4)
    assert p.horizontal_accuracy_m == pytest.approx(0.9 * 5.0)
    assert p.source == "NMEA GPGGA"


def test_gga_ublox():
    p = parse_nmea(GGA_UBLOX + "\r\n")
    assert p.lat_deg == pytest.approx(47 + 17.11399 / 60)
    assert p.lon_deg == pytest.approx(8 + 33.91590 / 60)
    assert p.horizontal_accuracy_m == pytest.approx(5.05)


def test_rmc():
    p = parse_nmea(RMC_TEXTBOOK)
    assert (p.lat_deg, p.lon_deg) == pytest.approx((48 + 7.038 / 60, 11 + 31.0 / 60))
    assert p.h_m is None and p.horizontal_accuracy_m is None
    assert p.search_radius_m == PAPER_SEARCH_RADIUS_M
    q = parse_nmea(RMC_UBLOX)
    assert q.lat_deg == pytest.approx(47 + 17.11437 / 60)


def test_southern_western_and_gnss_talker():
    p = parse_nmea(with_checksum("GNGGA,010203.00,2217.1234,S,11409.5678,W,2,12,1.2,30.0,M,-2.0,M,,"))
    assert p.lat_deg == pytest.approx(-(22 + 17.1234 / 60)) and p.lon_deg == pytest.approx(-(114 + 9.5678 / 60))


def test_checksum_failure():
    bad = GGA_TEXTBOOK.replace("545.4", "545.5")
    with pytest.raises(QueryError, match="checksum mismatch"):
        parse_nmea(bad)
    with pytest.raises(QueryError, match="no checksum"):
        parse_nmea(GGA_TEXTBOOK.split("*")[0])
    with pytest.raises(QueryError, match="hex"):
        parse_nmea(GGA_TEXTBOOK[:-2] + "ZZ")


@pytest.mark.parametrize("body,match", [
    ("GPGGA,123519,48x7.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", r"field 2 \(latitude\)"),
    ("GPGGA,123519,4807.038,Q,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", r"field 3 \(latitude hemisphere\)"),
    ("GPGGA,123519,4807.038,N,01131.000,E,0,08,0.9,545.4,M,46.9,M,,", r"field 6 \(fix quality\).*no fix"),
    ("GPGGA,123519,4807.038,N,01131.000,E,1,08,abc,545.4,M,46.9,M,,", r"field 8 \(HDOP\)"),
    ("GPGGA,123519,4867.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", r"minutes"),
    ("GPGGA,123519,,,,,0,00,,,M,,M,,", r"latitude\) is empty"),
    ("GPGGA,123519,4807.038,N", r"missing"),
    ("GPRMC,123519,V,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W", r"field 2 \(status\)"),
    ("GPGSV,2,1,08,01,40,083,46", r"GPGSV.*not supported"),
])  # fmt: skip
def test_field_errors_name_the_field(body, match):
    with pytest.raises(QueryError, match=match):
        parse_nmea(with_checksum(body))


def test_gnss_prior_validation():
    for kw in (dict(lat_deg=91, lon_deg=0), dict(lat_deg=0, lon_deg=181), dict(lat_deg=float("nan"), lon_deg=0),
               dict(lat_deg=0, lon_deg=0, horizontal_accuracy_m=0), dict(lat_deg=0, lon_deg=0, h_m=float("inf"))):
        with pytest.raises(QueryError):
            GnssPrior(**kw)


def test_default_search_radius():
    assert default_search_radius_m(None) == 40.0
    # 99 % radius of a circular Gaussian whose 68 % radius is the accuracy: sqrt(ln 0.01 / ln 0.32)
    assert default_search_radius_m(20.0) == pytest.approx(20.0 * math.sqrt(math.log(0.01) / math.log(0.32)))
    assert default_search_radius_m(1.0) == 10.0
    assert default_search_radius_m(1000.0) == 150.0
    with pytest.raises(QueryError):
        default_search_radius_m(-1)


# --- orientation -------------------------------------------------------------------------


def test_upright_portrait():
    o = orientation_from_gravity_heading((0.0, G, 0.0), 123.0)
    assert (o.yaw_deg, o.pitch_deg, o.roll_deg) == pytest.approx((123.0, 0.0, 0.0), abs=1e-9)


def test_camera_aimed_30_degrees_up():
    # top edge tilted towards the photographer: the back (-z) faces up 30°, so up has a -z part
    g = (0.0, G * math.cos(math.radians(30)), -G * math.sin(math.radians(30)))
    o = orientation_from_gravity_heading(g, 0.0)
    assert o.pitch_deg == pytest.approx(30.0) and o.roll_deg == pytest.approx(0.0, abs=1e-9)
    down = orientation_from_gravity_heading((0.0, G * math.cos(math.radians(20)), G * math.sin(math.radians(20))), 0.0)
    assert down.pitch_deg == pytest.approx(-20.0)


@pytest.mark.parametrize("theta", [15.0, 90.0, -40.0])
def test_rotated_in_the_screen_plane(theta):
    t = math.radians(theta)
    o = orientation_from_gravity_heading((-G * math.sin(t), G * math.cos(t), 0.0), 10.0)
    assert o.roll_deg == pytest.approx(theta) and o.pitch_deg == pytest.approx(0.0, abs=1e-9)


def test_landscape_right_edge_down_is_roll_plus_90():
    # phone turned so that its right edge (device +x) points down: gravity reads -g on x
    o = orientation_from_gravity_heading((-G, 0.0, 0.0), 0.0)
    assert o.roll_deg == pytest.approx(90.0)
    # and that agrees with frames: at roll +90 the camera's x axis points down
    R = world_from_camera_rotation(0.0, o.pitch_deg, o.roll_deg)
    np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-12)


def test_gravity_consistent_with_frames():
    rng = np.random.default_rng(3)
    for yaw, pitch, roll in rng.uniform([-180, -80, -170], [180, 80, 170], (20, 3)):
        up_cam = world_from_camera_rotation(yaw, pitch, roll).T @ np.array([0.0, 0.0, 1.0])
        g_dev = G * np.array([up_cam[0], -up_cam[1], -up_cam[2]])  # camera (x, y, z) = device (x, -y, -z)
        o = orientation_from_gravity_heading(g_dev * 1.03, yaw)
        assert (o.pitch_deg, o.roll_deg) == pytest.approx((pitch, roll), abs=1e-9)


def test_gravity_and_orientation_validation():
    for g in ((0, 0, 0), (1, 2), (float("nan"), 9.8, 0), "abc"):
        with pytest.raises(QueryError):
            orientation_from_gravity_heading(g, 0.0)
    with pytest.raises(QueryError, match="heading"):
        orientation_from_gravity_heading((0, G, 0), float("nan"))
    for kw in (dict(yaw_deg=float("nan")), dict(yaw_deg=0, pitch_deg=91), dict(yaw_deg=0, roll_deg=200),
               dict(yaw_deg=0, yaw_accuracy_deg=0), dict(yaw_deg=0, pitch_deg=float("inf"))):
        with pytest.raises(QueryError):
            OrientationPrior(**kw)
    assert orientation_from_gravity_heading((0, G, 0), -90.0).yaw_deg == 270.0
