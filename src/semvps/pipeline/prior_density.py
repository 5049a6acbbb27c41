"""The prior's density over candidate poses: GNSS x compass, heavy-tailed.

* GNSS: a circular 2-D Gaussian whose 68 % radius is the stated horizontal accuracy
  (``sigma = A / 1.5096``), mixed with a share ``floor`` of a Gaussian ``broad`` times as
  wide, so that a fix stated 2x too optimistically (common in canyons) still leaves a clear
  match 2-3 sigma away its chance; flat when no accuracy is stated.
* Compass: a von Mises density around the prior's yaw with ``kappa = 1 / sigma²`` (sigma the
  stated 68 % half-width in radians), mixed with a share ``floor`` of the uniform circle;
  flat without a compass or without a stated accuracy.

Written by hand: two closed-form log densities (scipy.stats' mixtures would need the same
log-sum-exp on top).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import i0e

from ..frames import wrap_deg
from ..uncertainty import sigma_from_accuracy

__all__ = ["PriorDensity", "prior_density"]


@dataclass(frozen=True)
class PriorDensity:
    """Log densities of the GNSS fix (per position) and of the compass (per yaw)."""

    xy_m: tuple[float, float]
    sigma_m: float | None  # None: flat in position
    yaw_deg: float | None
    yaw_sigma_deg: float | None  # None: flat in yaw
    floor: float = 0.1
    broad: float = 3.0

    def log_position(self, xy_m: np.ndarray) -> np.ndarray:
        """(N,) log density (up to a constant) at (N, 2+) positions."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, np.asarray(xy_m).shape[-1])[:, :2]
        if self.sigma_m is None:
            return np.zeros(len(xy))
        d2 = ((xy - np.asarray(self.xy_m, dtype=np.float64)) ** 2).sum(axis=1)
        s1, s2 = float(self.sigma_m), float(self.sigma_m) * self.broad
        l1 = math.log(1.0 - self.floor) - math.log(2 * math.pi * s1 * s1) - 0.5 * d2 / (s1 * s1)
        l2 = math.log(self.floor) - math.log(2 * math.pi * s2 * s2) - 0.5 * d2 / (s2 * s2)
        return np.logaddexp(l1, l2)

    def log_yaw(self, yaw_deg: np.ndarray) -> np.ndarray:
        """(M,) log density (up to a constant) at yaws in degrees."""
        y = np.atleast_1d(np.asarray(yaw_deg, dtype=np.float64))
        if self.yaw_deg is None or self.yaw_sigma_deg is None:
            return np.zeros(len(y))
        kappa = 1.0 / math.radians(float(self.yaw_sigma_deg)) ** 2
        d = np.radians(np.asarray(wrap_deg(y - float(self.yaw_deg)), dtype=np.float64))
        l1 = math.log(1.0 - self.floor) + kappa * (np.cos(d) - 1.0) - math.log(2 * math.pi * float(i0e(kappa)))
        l2 = math.log(self.floor) - math.log(2 * math.pi)
        return np.logaddexp(l1, l2)

    def log_pose(self, xy_m, yaw_deg: float) -> float:
        return float(self.log_position(np.asarray(xy_m, dtype=np.float64)[None, :2])[0] + self.log_yaw(np.array([yaw_deg]))[0])

    def to_json(self) -> dict:
        return {"sigma_m": self.sigma_m, "yaw_sigma_deg": self.yaw_sigma_deg, "floor": self.floor, "broad": self.broad}


def prior_density(prior_pose, accuracy_m: float | None, yaw_accuracy_deg: float | None, *, has_compass: bool,
                  floor: float = 0.1) -> PriorDensity:
    """The density of a prior pose (local frame) with its stated 68 % accuracies."""
    sigma = None if accuracy_m is None else sigma_from_accuracy(accuracy_m)
    yaw = float(prior_pose.yaw_deg) if has_compass else None
    ysig = None if (yaw is None or yaw_accuracy_deg is None) else float(yaw_accuracy_deg)
    return PriorDensity((float(prior_pose.position_m[0]), float(prior_pose.position_m[1])), sigma, yaw, ysig, float(floor))
