"""Frames, rotations and the one pose type.

Conventions (the whole project keeps them):

* World frame: the model's projected CRS shifted by the scene origin; axes east, north,
  up (ENU), metres.
* Camera frame: OpenCV, x right, y down, z forward (optical axis).
* yaw_deg: heading of the optical axis, clockwise from grid north (0 = north, 90 = east).
* pitch_deg: elevation of the optical axis above the horizon (positive = looking up).
* roll_deg: rotation about the optical axis, positive clockwise as the photographer
  (behind the camera) sees it: at +90° the camera's right edge points down.
* Transforms carry their frames in their names: ``world_from_camera`` maps camera
  coordinates to world coordinates, ``p_world = R @ p_camera + t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose:
    """A 6-DoF camera pose: position in the scene's local ENU frame + yaw/pitch/roll (deg)."""

    position_m: tuple[float, float, float]
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def __post_init__(self) -> None:
        vals = (*self.position_m, self.yaw_deg, self.pitch_deg, self.roll_deg)
        if len(self.position_m) != 3 or not all(math.isfinite(float(v)) for v in vals):
            raise ValueError(f"Pose needs a finite 3-D position and finite angles, got {vals}")

    @property
    def world_from_camera(self) -> np.ndarray:
        return world_from_camera_rotation(self.yaw_deg, self.pitch_deg, self.roll_deg)

    def with_(self, **kw) -> "Pose":
        d = dict(position_m=self.position_m, yaw_deg=self.yaw_deg, pitch_deg=self.pitch_deg, roll_deg=self.roll_deg)
        d.update(kw)
        return Pose(**d)


def world_from_camera_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """3x3 rotation whose columns are the camera's x (right), y (down), z (forward) in ENU."""
    y, p, r = np.deg2rad([yaw_deg, pitch_deg, roll_deg])
    forward = np.array([math.sin(y) * math.cos(p), math.cos(y) * math.cos(p), math.sin(p)])
    right0 = np.array([math.cos(y), -math.sin(y), 0.0])
    down0 = np.cross(forward, right0)
    right = math.cos(r) * right0 + math.sin(r) * down0
    down = -math.sin(r) * right0 + math.cos(r) * down0
    return np.stack([right, down, forward], axis=1)


def yaw_pitch_roll_from_rotation(world_from_camera: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`world_from_camera_rotation` (degrees; yaw in [-180, 180))."""
    R = np.asarray(world_from_camera, dtype=float)
    right, forward = R[:, 0], R[:, 2]
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, forward[2]))))
    yaw = math.degrees(math.atan2(forward[0], forward[1]))
    yr = math.radians(yaw)
    right0 = np.array([math.cos(yr), -math.sin(yr), 0.0])
    down0 = np.cross(forward, right0)
    roll = math.degrees(math.atan2(float(right @ down0), float(right @ right0)))
    return wrap_deg(yaw), pitch, roll


def wrap_deg(angle_deg):
    """Wrap angles to [-180, 180)."""
    return (np.asarray(angle_deg) + 180.0) % 360.0 - 180.0 if np.ndim(angle_deg) else (float(angle_deg) + 180.0) % 360.0 - 180.0


def azimuth_elevation_from_dirs(dirs_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit ENU directions (..., 3) -> azimuth (clockwise from north) and elevation, degrees."""
    d = np.asarray(dirs_world, dtype=float)
    az = np.degrees(np.arctan2(d[..., 0], d[..., 1]))
    el = np.degrees(np.arcsin(np.clip(d[..., 2] / np.linalg.norm(d, axis=-1), -1.0, 1.0)))
    return az, el


def dirs_from_azimuth_elevation(az_deg: np.ndarray, el_deg: np.ndarray) -> np.ndarray:
    """Azimuth (clockwise from north) and elevation in degrees -> unit ENU directions (..., 3)."""
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)], axis=-1)
