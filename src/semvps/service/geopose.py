"""GeoPose orientation and accuracy for the HTTP service (pure numpy; no web framework).

Quaternion convention (the one the service documents and tests)
----------------------------------------------------------------
``geopose.quaternion = {x, y, z, w}`` is a unit Hamilton quaternion, scalar last, that
rotates vectors given in the **camera frame** into the **local tangent plane ENU frame**
(x east, y north, z up, true north) at ``geopose.position``:

    v_enu = q ⊗ v_cam ⊗ q*          i.e.   R(q) = world_from_camera

with the camera frame of the whole project (OpenCV: x right, y down, z forward along the
optical axis; :mod:`semvps.frames`). So ``R(q)`` equals
:func:`semvps.frames.world_from_camera_rotation` (yaw, pitch, roll) once the yaw is
turned from grid north (the model CRS) to true north: ``yaw_true = yaw_grid - γ``, where
γ = :meth:`semvps.geo.GeoFrame.grid_convergence_deg` is the grid azimuth of true north at
the position (``R_true = Rz(γ) · R_grid``). The sign of ``w`` is fixed to ``w >= 0``.

WebXR / three.js / OpenGL cameras look down -z with y up (x right, y up, z backward); the
response also carries that orientation, ``q_gl = q ⊗ (1, 0, 0, 0)`` (a half turn about the
camera's x axis), as ``pose.quaternion_opengl``.

Accuracy (until a calibrated posterior exists)
----------------------------------------------
ARCore-style 68th-percentile figures derived from the likelihood surface of the search:
take the likelihood of every candidate (eq. 20) as an unnormalised posterior under a flat
prior over the candidate grid; ``horizontal_m`` is the radius around the estimate that holds
68 % of its position marginal, ``yaw_deg`` the half-width around the estimated yaw that holds
68 % of its yaw marginal. Both are floored at half the grid step (the grid's own
quantisation) and can never exceed the searched extent: ``bounded_by_search`` says when a
spread is at least 80 % of what equal weights over the same candidates would give, i.e. the
likelihood hardly singles out a pose and the figure mostly measures the search area. This
is a spread, not a calibrated confidence.
"""

from __future__ import annotations

import math

import numpy as np

from ..frames import wrap_deg, yaw_pitch_roll_from_rotation

#: 68th percentile, as ARCore's horizontal and yaw accuracies.
CONFIDENCE = 0.68
#: ``bounded_by_search`` when a spread is at least this share of the spread of equal weights.
BOUNDED_SHARE = 0.8
QUATERNION_FRAME = ("Hamilton unit quaternion (x, y, z, w), scalar last, w >= 0, rotating camera-frame vectors "
                    "(OpenCV camera: x right, y down, z forward/optical axis) into the local tangent plane "
                    "ENU frame (x east, y north, z up, true north) at geopose.position: v_enu = R(q) v_cam")
QUATERNION_GL_FRAME = ("same, for an OpenGL/WebXR camera (x right, y up, z backward; looks down -z): "
                       "q_gl = q * (1, 0, 0, 0)")


def quaternion_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3x3 rotation matrix (Shepperd's method), with w >= 0."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2.0
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)


def matrix_from_quaternion(q) -> np.ndarray:
    """3x3 rotation of a (x, y, z, w) quaternion (normalised first)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(q)} has no usable length")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_multiply(a, b) -> tuple[float, float, float, float]:
    """Hamilton product a ⊗ b of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def rot_z(angle_deg: float) -> np.ndarray:
    """Counter-clockwise rotation about the up axis (as seen from above)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def enu_rotation(world_from_camera_grid: np.ndarray, convergence_deg: float) -> np.ndarray:
    """Camera -> true-north ENU rotation from camera -> grid ENU (the model CRS's axes)."""
    return rot_z(convergence_deg) @ np.asarray(world_from_camera_grid, dtype=float)


def geopose_quaternions(world_from_camera_grid: np.ndarray, convergence_deg: float):
    """(q, q_gl): the GeoPose quaternion (OpenCV camera) and the OpenGL-camera one."""
    q = quaternion_from_matrix(enu_rotation(world_from_camera_grid, convergence_deg))
    q_gl = quaternion_multiply(q, (1.0, 0.0, 0.0, 0.0))
    if q_gl[3] < 0:
        q_gl = tuple(-v for v in q_gl)
    return q, tuple(float(v) for v in q_gl)


def grid_angles_from_quaternion(q, convergence_deg: float) -> tuple[float, float, float]:
    """Inverse: a GeoPose quaternion (OpenCV camera, true ENU) -> grid yaw, pitch, roll (deg)."""
    R_grid = rot_z(-convergence_deg) @ matrix_from_quaternion(q)
    yaw, pitch, roll = yaw_pitch_roll_from_rotation(R_grid)
    return float(yaw), float(pitch), float(roll)


def _weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    order = np.argsort(values, kind="stable")
    v, w = values[order], weights[order]
    c = np.cumsum(w)
    if c[-1] <= 0:
        return float(v[-1])
    i = int(np.searchsorted(c, q * c[-1], side="left"))
    return float(v[min(i, len(v) - 1)])


def likelihood_spread(search, confidence: float = CONFIDENCE) -> dict:
    """68 % horizontal radius (m) and yaw half-width (deg) of the likelihood over the candidates.

    ``search`` is a :class:`semvps.search.exact.SearchResult` (or anything with
    ``candidates``, ``likelihood`` (P, NR) and the best indices). See the module docstring.
    """
    c = search.candidates
    lik = np.asarray(search.likelihood, dtype=float)
    lik = np.where(np.isfinite(lik) & (lik > 0), lik, 0.0)
    if lik.sum() <= 0:
        lik = np.ones_like(lik)
    pos = np.asarray(c.positions_m, dtype=float)
    best = pos[search.best_position_index]
    # position marginal (sum over rotations) vs distance from the estimate
    wp = lik.sum(axis=1)
    d = np.hypot(pos[:, 0] - best[0], pos[:, 1] - best[1])
    floor_h = 0.5 * float(c.spacing_m)
    h = max(_weighted_quantile(d, wp, confidence), floor_h)
    h_flat = max(_weighted_quantile(d, np.ones_like(d), confidence), floor_h)
    # yaw marginal (sum over positions, pitches and rolls) vs yaw offset from the estimate
    ny = len(c.yaw_deg)
    per_yaw = lik.sum(axis=0).reshape(ny, -1).sum(axis=1)
    best_yaw = float(c.yaw_deg[search.best_rotation_index // (lik.shape[1] // ny)])
    dy = np.abs(np.asarray(wrap_deg(np.asarray(c.yaw_deg, dtype=float) - best_yaw), dtype=float))
    yaw_step = float(np.min(np.abs(np.diff(np.sort(c.yaw_deg))))) if ny > 1 else 0.0
    floor_y = 0.5 * yaw_step if yaw_step > 0 else 0.5
    y = max(_weighted_quantile(dy, per_yaw, confidence), floor_y)
    y_flat = max(_weighted_quantile(dy, np.ones_like(dy), confidence), floor_y)
    bounded = (len(d) > 1 and h > floor_h and h >= BOUNDED_SHARE * h_flat) or \
              (ny > 1 and y > floor_y and y >= BOUNDED_SHARE * y_flat)
    return {
        "horizontal_m": float(h),
        "yaw_deg": float(y),
        "confidence": float(confidence),
        "bounded_by_search": bool(bounded),
        "method": "likelihood-spread",
    }
