"""How the synthetic scenarios' phones see and err: the reality as an ideal segmenter sees it,
and GNSS / IMU errors of the paper's sizes (Tables III and VI) with the accuracies an honest
phone would state for them.  Shared by the demo, the evaluation and the sequence studies."""

from __future__ import annotations

import math

from ..classes import VOID
from .scene import Scene

#: Mean horizontal error of the phone's GNSS (NMEA) per scenario, paper Table III.
GNSS_MEAN_ERROR_M = {"street": 8.0, "foliage": 36.0, "alley": 19.0}
#: IMU errors, paper Table VI: mean |yaw error| ~20°, pitch/roll ~1°.
IMU_YAW_MEAN_ABS_ERROR_DEG = 20.0
IMU_TILT_STD_DEG = 1.0
CAMERA_HEIGHT_M = 1.5
#: 68 % radius per mean of a Rayleigh (circular 2-D Gaussian) error: sqrt(-2 ln 0.32) / sqrt(pi / 2).
RADIUS_68_PER_MEAN = math.sqrt(-2 * math.log(0.32)) / math.sqrt(math.pi / 2)
#: 68 % half-width per mean |error| of a zero-mean Gaussian: 0.9945 / sqrt(2 / pi).
HALFWIDTH_68_PER_MEAN_ABS = 0.9945 / math.sqrt(2 / math.pi)


def stated_accuracy_m(scenario: str) -> float:
    """The honest 68 % horizontal accuracy a phone would state in ``scenario`` (Table III's NMEA error)."""
    try:
        return GNSS_MEAN_ERROR_M[scenario] * RADIUS_68_PER_MEAN
    except KeyError:
        raise ValueError(f"unknown scenario {scenario!r} (choose from {', '.join(GNSS_MEAN_ERROR_M)})") from None


def stated_yaw_accuracy_deg() -> float:
    """The honest 68 % compass accuracy of the drawn IMU yaw error (Table VI's ~20° mean)."""
    return IMU_YAW_MEAN_ABS_ERROR_DEG * HALFWIDTH_68_PER_MEAN_ABS


def dynamic_as_void(reality: Scene) -> Scene:
    """Copy of a reality scene whose pedestrians/vehicles render as VOID (ideal segmentation drops them)."""
    from .synthetic import DYNAMIC_ID_MIN

    cls = reality.face_class.copy()
    cls[reality.face_object >= DYNAMIC_ID_MIN] = VOID
    return Scene(reality.vertices_m, reality.faces, cls, reality.origin_m, reality.crs, reality.class_set,
                 reality.face_object, reality.face_uv, reality.face_texture, reality.label_textures, reality.name + "-dynvoid")
