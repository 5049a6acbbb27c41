"""WGS84 <-> model CRS with pyproj, and the per-scene local origin.

Transformers are built once per CRS pair and cached (pyproj's are thread-safe when each
thread owns one; we build with ``always_xy=True``: x = lon/east, y = lat/north).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from .errors import GeoError  # defined there, re-exported here

WGS84 = "EPSG:4326"


def parse_crs(crs: str) -> CRS:
    try:
        return CRS.from_user_input(crs)
    except CRSError as e:
        raise GeoError(f"unknown CRS {crs!r}: {e}") from None


_EPSG_STRICT = re.compile(r"^\s*EPSG:(\d+)\s*$", re.IGNORECASE)
_LOOKS_EPSG = re.compile(r"^\s*(EPSG|ESRI|IGNF)\b|^\s*[\w.-]+\s*$", re.IGNORECASE)


def validate_crs(text: str, flag: str = "--crs") -> str:
    """A CRS a user typed, checked strictly: ``EPSG:N`` with N an integer code pyproj knows
    (-> ``"EPSG:N"``), or a WKT / PROJ string pyproj accepts (returned as given). Anything
    else (``EPSG:28991x``, ``EPSG:999999``, ``28992``) raises :class:`GeoError` naming
    ``flag`` in one line -- never the nearest code a lenient parser would read into it.
    ``"local"`` (no geo-reference, the model loaders' word) is kept."""
    s = str(text).strip()
    if s.lower() == "local":  # a purely local scene (no geo-reference): the loaders' own word
        return "local"
    m = _EPSG_STRICT.match(s)
    if m:
        try:
            CRS.from_epsg(int(m.group(1)))
        except (CRSError, ValueError, OverflowError):
            raise GeoError(f"{flag} {s}: EPSG:{m.group(1)} is not a CRS pyproj knows") from None
        return f"EPSG:{int(m.group(1))}"
    if not s or _LOOKS_EPSG.match(s):  # a single token that is not EPSG:N (a typo of one)
        raise GeoError(f"{flag} {s!r}: expected EPSG:N (N an integer, e.g. EPSG:2326) or a WKT / PROJ string")
    try:
        CRS.from_user_input(s)
    except (CRSError, ValueError, TypeError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise GeoError(f"{flag} {s!r}: not a CRS pyproj accepts ({first})") from None
    return s


@lru_cache(maxsize=32)
def _transformer(src: str, dst: str) -> Transformer:
    return Transformer.from_crs(parse_crs(src), parse_crs(dst), always_xy=True)


def lonlat_to_model(lon_deg, lat_deg, crs: str) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 lon/lat (degrees) -> model CRS easting/northing (metres)."""
    lon, lat = np.asarray(lon_deg, dtype=float), np.asarray(lat_deg, dtype=float)
    if not (np.all(np.isfinite(lon)) and np.all(np.isfinite(lat))):
        raise GeoError(f"latitude/longitude must be finite, got lat={lat_deg}, lon={lon_deg}")
    if np.any(np.abs(lat) > 90) or np.any(np.abs(lon) > 180):
        raise GeoError(f"latitude must be in [-90, 90] and longitude in [-180, 180], got lat={lat_deg}, lon={lon_deg}")
    e, n = _transformer(WGS84, crs).transform(lon, lat)
    return np.asarray(e), np.asarray(n)


def model_to_lonlat(e_m, n_m, crs: str) -> tuple[np.ndarray, np.ndarray]:
    """Model CRS easting/northing (metres) -> WGS84 lon/lat (degrees)."""
    lon, lat = _transformer(crs, WGS84).transform(np.asarray(e_m, dtype=float), np.asarray(n_m, dtype=float))
    return np.asarray(lon), np.asarray(lat)


@dataclass(frozen=True)
class GeoFrame:
    """A model CRS plus the local origin of a scene: local ENU <-> model CRS <-> WGS84.

    Heights are passed through unchanged (the model's vertical datum); a synthetic scene
    with no CRS is placed at ``default_crs`` around ``default_origin`` so that it still
    has lat/lon.
    """

    crs: str
    origin_m: tuple[float, float, float]

    def local_from_latlon(self, lat_deg: float, lon_deg: float, h_m: float | None = None) -> np.ndarray:
        e, n = lonlat_to_model(lon_deg, lat_deg, self.crs)
        up = 0.0 if h_m is None else float(h_m) - self.origin_m[2]
        return np.array([float(e) - self.origin_m[0], float(n) - self.origin_m[1], up])

    def latlon_from_local(self, p_local_m) -> tuple[float, float, float]:
        p = np.asarray(p_local_m, dtype=float)
        lon, lat = model_to_lonlat(p[0] + self.origin_m[0], p[1] + self.origin_m[1], self.crs)
        return float(lat), float(lon), float(p[2] + self.origin_m[2])

    def grid_convergence_deg(self, p_local_m) -> float:
        """Grid azimuth of true north at a point (degrees): true heading = grid yaw − this; grid yaw = compass heading + this."""
        p = np.asarray(p_local_m, dtype=float)
        lat, lon, _ = self.latlon_from_local(p)
        e2, n2 = lonlat_to_model(lon, lat + 1e-4, self.crs)
        de, dn = float(e2) - (p[0] + self.origin_m[0]), float(n2) - (p[1] + self.origin_m[1])
        return math.degrees(math.atan2(de, dn))


#: Where synthetic scenes are placed: Hong Kong 1980 Grid, near Tsim Sha Tsui (paper §4).
SYNTHETIC_CRS = "EPSG:2326"
SYNTHETIC_ORIGIN_M = (836000.0, 818500.0, 0.0)
