"""The prior's altitude accuracy from NMEA: GST field 8 (the altitude error's sigma)."""

import pytest

from semvps.priors import GnssPrior, gnss_from_nmea, gst_altitude_sigma_m, nmea_checksum
from semvps.query import QueryError

# u-blox's protocol specification: GST with sigma lat 1.7, lon 1.3, alt 2.2 m (checksum 7E is the spec's).
GST_UBLOX = "$GPGST,082356.00,1.8,,,,1.7,1.3,2.2*7E"
GGA_UBLOX = "$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B"
RMC_UBLOX = "$GPRMC,083559.00,A,4717.11437,N,00833.91522,E,0.004,77.52,091202,,,A*57"


def _s(body: str) -> str:
    return f"${body}*{nmea_checksum(body):02X}"


def test_gst_altitude_sigma():
    assert gst_altitude_sigma_m(GST_UBLOX) == pytest.approx(2.2)
    assert gst_altitude_sigma_m(_s("GPGST,082356.00,1.8,,,,1.7,1.3,")) is None  # empty: not stated
    assert gst_altitude_sigma_m(_s("GPGST,082356.00,1.8,,,,1.7,1.3")) is None  # absent
    with pytest.raises(QueryError, match=r"field 8 \(altitude error sigma\) 'x'"):
        gst_altitude_sigma_m(_s("GPGST,082356.00,1.8,,,,1.7,1.3,x"))
    with pytest.raises(QueryError, match="must be > 0 m"):
        gst_altitude_sigma_m(_s("GPGST,082356.00,1.8,,,,1.7,1.3,0"))


def test_gga_with_gst_carries_the_altitude_accuracy():
    g = gnss_from_nmea([GGA_UBLOX, GST_UBLOX])
    assert g.h_m == pytest.approx(499.6) and g.altitude_accuracy_m == pytest.approx(2.2)
    assert gnss_from_nmea([GGA_UBLOX]).altitude_accuracy_m is None  # HDOP says nothing of the altitude
    r = gnss_from_nmea([RMC_UBLOX, GST_UBLOX])  # RMC has no altitude: no altitude accuracy either
    assert r.h_m is None and r.altitude_accuracy_m is None


def test_altitude_accuracy_validation():
    with pytest.raises(QueryError, match="needs an altitude"):
        GnssPrior(47.0, 8.0, None, 3.0, altitude_accuracy_m=1.0)
    with pytest.raises(QueryError, match="altitude accuracy must be > 0"):
        GnssPrior(47.0, 8.0, 400.0, 3.0, altitude_accuracy_m=0.0)
