"""Orientation priors from raw phone sensors (pure numpy; no web framework).

Tilt-compensated heading from an accelerometer and a magnetometer
------------------------------------------------------------------
Both readings are in the Android device frame (x right, y up along the screen, z out of
the screen; iOS ``CMDeviceMotion`` uses the same axes). At rest the accelerometer reads
+9.81 m/s² along the axis that points **up** (``a``), the magnetometer the local field
(``m``, µT), which points to magnetic north and, away from the equator, down or up. In the
device frame:

    up    = a / |a|
    east  = (m × a) / |m × a|        (the field's horizontal part, turned 90° by "up")
    north = up × east                 (magnetic north, horizontal)

which is the construction of Android's ``SensorManager.getRotationMatrix``; the tilt
drops out because both horizontal axes are built perpendicular to the measured "up". The
back camera looks along the device's -z axis, ``f = (0, 0, -1)``, so the heading of the
optical axis, clockwise from magnetic north, is

    heading = atan2(f · east, f · north) = atan2(-east_z, -north_z).

Pitch and roll come from ``a`` alone (:func:`semvps.priors.orientation_from_gravity_heading`).
The heading is **magnetic**: the service adds no declination model (it is within a few
degrees in most cities; steel and cars near the phone matter more), so the yaw prior of a
magnetometer heading gets a wide default accuracy (:data:`MAGNETOMETER_YAW_ACCURACY_DEG`,
i.e. the ``auto`` region searches ±60°). It is undefined when the camera looks straight up
or down, and when the field is parallel to gravity (magnetic poles); both raise
:class:`SensorError`.
"""

from __future__ import annotations

import math

import numpy as np

#: 68 % accuracy given to a heading computed from a magnetometer (magnetic, uncorrected).
MAGNETOMETER_YAW_ACCURACY_DEG = 20.0
#: Below this share of the optical axis in the horizontal plane the heading is undefined.
_MIN_HORIZONTAL = math.sin(math.radians(5.0))


class SensorError(ValueError):
    """Sensor readings that give no orientation (zero vectors, degenerate geometry)."""


def _vec(v, what: str) -> np.ndarray:
    a = np.asarray([float(x) for x in v], dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise SensorError(f"{what} must be three finite numbers (x, y, z), got {v!r}")
    return a


def tilt_compensated_heading_deg(accelerometer_xyz, magnetometer_xyz) -> float:
    """Heading of the back camera's optical axis, degrees clockwise from magnetic north, in [0, 360).

    >>> round(tilt_compensated_heading_deg((0, 9.81, 0), (0, -40, -20)), 6)   # upright, facing north
    0.0
    >>> round(tilt_compensated_heading_deg((0, 9.81, 0), (-20, -40, 0)), 6)   # upright, facing east
    90.0
    """
    a = _vec(accelerometer_xyz, "accelerometer reading")
    m = _vec(magnetometer_xyz, "magnetometer reading")
    na, nm = float(np.linalg.norm(a)), float(np.linalg.norm(m))
    if na < 1e-6:
        raise SensorError(f"accelerometer reading {a.tolist()} has no length (gravity in m/s² expected)")
    if nm < 1e-9:
        raise SensorError(f"magnetometer reading {m.tolist()} has no length (the field in µT expected)")
    up = a / na
    east = np.cross(m, up)
    ne = float(np.linalg.norm(east))
    if ne < 1e-3 * nm:
        raise SensorError("the magnetic field is parallel to gravity: no heading (near a magnetic pole, or a magnet "
                          "next to the phone)")
    east /= ne
    north = np.cross(up, east)
    f = np.array([0.0, 0.0, -1.0])  # the back camera's optical axis in the device frame
    fe, fn = float(f @ east), float(f @ north)
    if math.hypot(fe, fn) < _MIN_HORIZONTAL:
        raise SensorError("the camera looks straight up or down: its heading is undefined")
    return math.degrees(math.atan2(fe, fn)) % 360.0


def device_readings_for_camera(yaw_deg: float, pitch_deg: float, roll_deg: float,
                               field_enu=(0.0, 20.0, -40.0), g: float = 9.81) -> tuple[np.ndarray, np.ndarray]:
    """The (accelerometer, magnetometer) a phone would read with its back camera at this
    orientation (yaw from magnetic north): the inverse of the above, for tests and clients."""
    from ..frames import world_from_camera_rotation

    R_cam = world_from_camera_rotation(yaw_deg, pitch_deg, roll_deg)  # camera -> ENU
    R_dev = R_cam @ np.diag([1.0, -1.0, -1.0])  # device (x, y, z) = camera (x, -y, -z)
    acc = R_dev.T @ np.array([0.0, 0.0, g])
    mag = R_dev.T @ np.asarray(field_enu, dtype=float)
    return acc, mag
