"""Initial pose priors from a phone: GNSS position (NMEA) and IMU orientation (paper §3.6).

* :class:`GnssPrior` - WGS84 latitude/longitude, optional height, horizontal accuracy.
* :func:`parse_nmea` - GGA and RMC sentences (checksum verified).
* :class:`OrientationPrior` - yaw/pitch/roll in the project's convention (see
  :mod:`semvps.frames`) with accuracies.
* :func:`orientation_from_gravity_heading` - Android gravity vector + compass heading.
* :func:`default_search_radius_m` - search radius from a horizontal accuracy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .query import QueryError

#: Search radius of the paper (§3.6): candidates within 40 m of the GNSS position, 1 m apart.
PAPER_SEARCH_RADIUS_M = 40.0
#: User-equivalent range error used to turn HDOP into metres (rough; a phone in an urban
#: canyon is often worse - multipath - which is why the search radius is generous).
UERE_M = 5.0


def _finite(x, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise QueryError(f"{what} must be a number, got {x!r}") from None
    if not math.isfinite(v):
        raise QueryError(f"{what} must be finite, got {v}")
    return v


@dataclass(frozen=True)
class GnssPrior:
    """A GNSS fix: WGS84 degrees, height in metres (or None), horizontal accuracy in metres
    (1-sigma-like radius; None = unknown). ``h_m`` from NMEA is the altitude above mean sea
    level (GGA field 9), the usual vertical datum of city models; check yours.
    ``altitude_accuracy_m``: the stated 1-sigma (68 %) vertical error of ``h_m`` (GST field 8;
    None = not stated), what :class:`semvps.Prior`'s ``altitude_accuracy_m`` takes."""

    lat_deg: float
    lon_deg: float
    h_m: float | None = None
    horizontal_accuracy_m: float | None = None
    source: str = ""
    altitude_accuracy_m: float | None = None

    def __post_init__(self) -> None:
        lat = _finite(self.lat_deg, "latitude")
        lon = _finite(self.lon_deg, "longitude")
        if not -90.0 <= lat <= 90.0:
            raise QueryError(f"latitude must be in [-90, 90], got {lat}")
        if not -180.0 <= lon <= 180.0:
            raise QueryError(f"longitude must be in [-180, 180], got {lon}")
        if self.h_m is not None:
            _finite(self.h_m, "height")
        if self.horizontal_accuracy_m is not None:
            a = _finite(self.horizontal_accuracy_m, "horizontal accuracy")
            if a <= 0:
                raise QueryError(f"horizontal accuracy must be > 0 m, got {a}")
        if self.altitude_accuracy_m is not None:
            if self.h_m is None:
                raise QueryError("an altitude accuracy needs an altitude (h_m)")
            a = _finite(self.altitude_accuracy_m, "altitude accuracy")
            if a <= 0:
                raise QueryError(f"altitude accuracy must be > 0 m, got {a}")

    @property
    def search_radius_m(self) -> float:
        return default_search_radius_m(self.horizontal_accuracy_m)


def default_search_radius_m(accuracy_m: float | None) -> float:
    """The ``auto`` search radius for a stated 68 % horizontal accuracy (one rule for every
    front end, :func:`semvps.search.region.radius_from_accuracy_m`): the 99 % radius of an
    honest circular Gaussian, 2.01 x accuracy, clamped to [10 m, 150 m].  An unknown
    accuracy (None, e.g. an RMC sentence) gives the paper's 40 m."""
    from .search.region import radius_from_accuracy_m

    if accuracy_m is None:
        return PAPER_SEARCH_RADIUS_M
    a = _finite(accuracy_m, "accuracy")
    if a <= 0:
        raise QueryError(f"accuracy must be > 0 m, got {a}")
    return radius_from_accuracy_m(a)[0]


# --- NMEA --------------------------------------------------------------------------------


def nmea_checksum(body: str) -> int:
    """XOR of the characters between '$' and '*'."""
    c = 0
    for ch in body:
        c ^= ord(ch)
    return c


def _split_nmea(sentence: str) -> tuple[str, list[str]]:
    s = sentence.strip()
    if not s.startswith(("$", "!")):
        raise QueryError(f"NMEA sentence must start with '$', got {sentence[:20]!r}")
    if "*" not in s:
        raise QueryError(f"NMEA sentence has no checksum ('*hh' at the end): {s!r}")
    body, _, cs = s[1:].rpartition("*")
    cs = cs.strip()
    try:
        given = int(cs, 16)
    except ValueError:
        raise QueryError(f"NMEA checksum {cs!r} is not two hex digits: {s!r}") from None
    if len(cs) != 2:
        raise QueryError(f"NMEA checksum {cs!r} is not two hex digits: {s!r}")
    want = nmea_checksum(body)
    if given != want:
        raise QueryError(f"NMEA checksum mismatch: sentence says {given:02X}, content gives {want:02X}: {s!r}")
    fields = body.split(",")
    tag = fields[0]
    if len(tag) < 5 or not tag.isalnum():
        raise QueryError(f"NMEA sentence type {tag!r} is not a talker + type (e.g. GPGGA)")
    return tag[-3:].upper(), fields


def _field(fields: list[str], i: int, what: str, kind: str) -> str:
    if i >= len(fields):
        raise QueryError(f"NMEA {kind} field {i} ({what}) is missing (sentence has {len(fields) - 1} fields)")
    return fields[i].strip()


def _coord(fields: list[str], i: int, kind: str, lat: bool) -> float:
    what = "latitude" if lat else "longitude"
    v = _field(fields, i, what, kind)
    hemi = _field(fields, i + 1, f"{what} hemisphere", kind).upper()
    if not v:
        raise QueryError(f"NMEA {kind} field {i} ({what}) is empty (no fix)")
    deg_digits = 2 if lat else 3
    try:
        if "." in v:
            intpart = v.split(".")[0]
        else:
            intpart = v
        if len(intpart) < deg_digits + 2 or not intpart.isdigit():
            raise ValueError
        deg = int(v[:deg_digits])
        minutes = float(v[deg_digits:])
    except ValueError:
        raise QueryError(f"NMEA {kind} field {i} ({what}) {v!r} is not {'ddmm.mmmm' if lat else 'dddmm.mmmm'}") from None
    if not 0 <= minutes < 60:
        raise QueryError(f"NMEA {kind} field {i} ({what}) {v!r} has minutes {minutes} outside [0, 60)")
    val = deg + minutes / 60.0
    ok = {"N": 1, "S": -1} if lat else {"E": 1, "W": -1}
    if hemi not in ok:
        raise QueryError(f"NMEA {kind} field {i + 1} ({what} hemisphere) {hemi!r} is not {' or '.join(ok)}")
    val *= ok[hemi]
    if abs(val) > (90 if lat else 180):
        raise QueryError(f"NMEA {kind} field {i} ({what}) {v!r} is out of range")
    return val


def parse_nmea(sentence: str) -> GnssPrior:
    """A GNSS prior from one NMEA 0183 GGA or RMC sentence (any talker: GP, GN, GL, GA, BD).

    The checksum is required and verified. GGA: fix quality 0 is refused; ``h_m`` is the
    altitude above mean sea level (field 9); accuracy = HDOP x 5 m (a rough UERE: HDOP
    only scales the geometry, the 5 m is a typical smartphone range error, optimistic in
    urban canyons). RMC: status must be 'A' (valid); it carries no height and no accuracy
    (both None; the search then uses the paper's 40 m radius).
    """
    kind, f = _split_nmea(sentence)
    if kind == "GGA":
        lat = _coord(f, 2, "GGA", True)
        lon = _coord(f, 4, "GGA", False)
        q = _field(f, 6, "fix quality", "GGA")
        if not q.isdigit():
            raise QueryError(f"NMEA GGA field 6 (fix quality) {q!r} is not a number")
        if int(q) == 0:
            raise QueryError("NMEA GGA field 6 (fix quality) is 0: no fix")
        hdop_s = _field(f, 8, "HDOP", "GGA")
        acc = None
        if hdop_s:
            try:
                hdop = float(hdop_s)
            except ValueError:
                raise QueryError(f"NMEA GGA field 8 (HDOP) {hdop_s!r} is not a number") from None
            if not (math.isfinite(hdop) and hdop > 0):
                raise QueryError(f"NMEA GGA field 8 (HDOP) {hdop_s!r} must be > 0")
            acc = hdop * UERE_M
        alt_s = _field(f, 9, "altitude", "GGA")
        h = None
        if alt_s:
            try:
                h = float(alt_s)
            except ValueError:
                raise QueryError(f"NMEA GGA field 9 (altitude) {alt_s!r} is not a number") from None
            unit = _field(f, 10, "altitude unit", "GGA").upper()
            if unit not in ("M", ""):
                raise QueryError(f"NMEA GGA field 10 (altitude unit) {unit!r} is not M")
        return GnssPrior(lat, lon, h, acc, source=f"NMEA {f[0]}")
    if kind == "RMC":
        status = _field(f, 2, "status", "RMC").upper()
        if status != "A":
            raise QueryError(f"NMEA RMC field 2 (status) is {status!r}, not 'A' (valid): no fix")
        lat = _coord(f, 3, "RMC", True)
        lon = _coord(f, 5, "RMC", False)
        return GnssPrior(lat, lon, None, None, source=f"NMEA {f[0]}")
    raise QueryError(f"NMEA sentence type {f[0]!r} is not supported (GGA or RMC; GST with gnss_from_nmea)")


#: 68 % radius of a circular 2-D Gaussian per sigma: sqrt(-2 ln 0.32).
RADIUS_68_PER_SIGMA = math.sqrt(-2.0 * math.log(0.32))


def gst_accuracy_m(sentence: str) -> float:
    """The 68 % horizontal radius from an NMEA GST sentence (fields 6 and 7: 1-sigma latitude
    and longitude errors in metres): ``1.51 * sqrt((s_lat² + s_lon²) / 2)``."""
    kind, f = _split_nmea(sentence)
    if kind != "GST":
        raise QueryError(f"expected an NMEA GST sentence, got {f[0]!r}")
    vals = []
    for i, what in ((6, "latitude error sigma"), (7, "longitude error sigma")):
        t = _field(f, i, what, "GST")
        try:
            v = float(t)
        except ValueError:
            raise QueryError(f"NMEA GST field {i} ({what}) {t!r} is not a number") from None
        if not (math.isfinite(v) and v > 0):
            raise QueryError(f"NMEA GST field {i} ({what}) {t!r} must be > 0 m")
        vals.append(v)
    return RADIUS_68_PER_SIGMA * math.sqrt((vals[0] ** 2 + vals[1] ** 2) / 2.0)


def gst_altitude_sigma_m(sentence: str) -> float | None:
    """The 1-sigma altitude error (m) of an NMEA GST sentence (field 8), None when the
    receiver leaves it empty; the vertical 68 % accuracy (a 1-D Gaussian's 68 % is 1 sigma)."""
    kind, f = _split_nmea(sentence)
    if kind != "GST":
        raise QueryError(f"expected an NMEA GST sentence, got {f[0]!r}")
    t = f[8].strip() if len(f) > 8 else ""
    if not t:
        return None
    try:
        v = float(t)
    except ValueError:
        raise QueryError(f"NMEA GST field 8 (altitude error sigma) {t!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise QueryError(f"NMEA GST field 8 (altitude error sigma) {t!r} must be > 0 m")
    return v


def gnss_from_nmea(sentences) -> GnssPrior:
    """A GNSS prior from NMEA sentences (a string with one per line, or a list): the position
    from the last GGA (else RMC); the accuracy from a GST when present (its stated error),
    else the GGA's HDOP x 5 m; the altitude accuracy from the GST's altitude sigma (field 8)
    when the fix has an altitude (GGA), else None."""
    lines = [ln.strip() for ln in (sentences.splitlines() if isinstance(sentences, str) else sentences) if ln and ln.strip()]
    if not lines:
        raise QueryError("no NMEA sentence given")
    fix: GnssPrior | None = None
    gst: float | None = None
    gst_alt: float | None = None
    for ln in lines:
        kind, _ = _split_nmea(ln)
        if kind == "GST":
            gst, gst_alt = gst_accuracy_m(ln), gst_altitude_sigma_m(ln)
        elif kind in ("GGA", "RMC") and (fix is None or kind == "GGA" or fix.source.endswith("RMC")):
            fix = parse_nmea(ln)
    if fix is None:
        raise QueryError("the NMEA sentences hold no GGA or RMC fix")
    if gst is not None:
        fix = GnssPrior(fix.lat_deg, fix.lon_deg, fix.h_m, gst, source=fix.source + " + GST",
                        altitude_accuracy_m=gst_alt if fix.h_m is not None else None)
    return fix


# --- orientation -------------------------------------------------------------------------


@dataclass(frozen=True)
class OrientationPrior:
    """Camera orientation in the project's convention (:mod:`semvps.frames`): yaw clockwise
    from north (of the optical axis), pitch up, roll clockwise as the photographer sees it;
    degrees, with 1-sigma-like accuracies. Defaults are the paper's calibrated maximum
    IMU errors (§3.6: 30° yaw, 3° pitch and roll)."""

    yaw_deg: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    yaw_accuracy_deg: float = 30.0
    tilt_accuracy_deg: float = 3.0

    def __post_init__(self) -> None:
        _finite(self.yaw_deg, "yaw_deg")
        p = _finite(self.pitch_deg, "pitch_deg")
        r = _finite(self.roll_deg, "roll_deg")
        if not -90.0 <= p <= 90.0:
            raise QueryError(f"pitch_deg must be in [-90, 90], got {p}")
        if not -180.0 <= r <= 180.0:
            raise QueryError(f"roll_deg must be in [-180, 180], got {r}")
        for k in ("yaw_accuracy_deg", "tilt_accuracy_deg"):
            a = _finite(getattr(self, k), k)
            if not 0 < a <= 180:
                raise QueryError(f"{k} must be in (0, 180], got {a}")


def orientation_from_gravity_heading(
    gravity_xyz_device,
    heading_deg: float,
    yaw_accuracy_deg: float = 30.0,
    tilt_accuracy_deg: float = 3.0,
) -> OrientationPrior:
    """Pitch and roll of the back camera from Android's gravity vector, yaw from a heading.

    Android device frame: x right, y up along the screen, z out of the screen. The gravity
    vector (``TYPE_GRAVITY``, or the accelerometer at rest) reads +9.81 m/s² along the axis
    that points up. The back camera looks along -z with the device in portrait, so our
    camera frame (x right, y down, z forward) is (x, -y, -z) of the device, and "up" in
    camera coordinates is ``u = (gx, -gy, -gz) / |g|``. In :mod:`semvps.frames` "up" in
    camera coordinates is (-sin roll cos pitch, -cos roll cos pitch, sin pitch), hence

        pitch = asin(-gz / |g|),   roll = atan2(-gx, gy).

    Upright portrait, g = (0, 9.81, 0): pitch 0, roll 0. Camera aimed 30° above the horizon
    (top edge tilted towards the photographer), g = (0, g cos30°, -g sin30°): pitch +30.
    Turned clockwise by θ in the screen plane, g = (-g sin θ, g cos θ, 0): roll +θ. Roll is
    undefined when looking straight up or down (|pitch| = 90°); it is then 0.

    ``heading_deg`` is the compass azimuth of the camera's optical axis, clockwise from
    north (e.g. from Android's rotation vector after remapping to the camera axis). Correct
    it for magnetic declination (true north) and for grid convergence
    (:meth:`semvps.geo.GeoFrame.grid_convergence_deg`) before use: our yaw is from grid north.
    """
    try:
        g = [float(v) for v in gravity_xyz_device]
    except (TypeError, ValueError):
        raise QueryError(f"gravity must be three numbers (x, y, z), got {gravity_xyz_device!r}") from None
    if len(g) != 3 or not all(math.isfinite(v) for v in g):
        raise QueryError(f"gravity must be three finite numbers (x, y, z), got {gravity_xyz_device!r}")
    n = math.sqrt(sum(v * v for v in g))
    if n < 1e-6:
        raise QueryError(f"gravity vector {g} has no length; the phone must report gravity (m/s²)")
    gx, gy, gz = (v / n for v in g)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -gz))))
    horiz = math.hypot(gx, gy)
    roll = math.degrees(math.atan2(-gx, gy)) if horiz > 1e-9 else 0.0
    yaw = _finite(heading_deg, "heading_deg") % 360.0
    return OrientationPrior(yaw, pitch, roll, yaw_accuracy_deg, tilt_accuracy_deg)
