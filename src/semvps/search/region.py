"""The search region from the prior's stated accuracy (the ``auto`` preset).

A phone states its horizontal accuracy as a 68 % radius (Android ``Location.getAccuracy()``,
iOS ``horizontalAccuracy``, an NMEA GST sentence) and its compass accuracy as a 68 %
half-width (Android ``getBearingAccuracyDegrees()``).  For an honest circular 2-D Gaussian
the radius holding a share ``p`` of the mass is ``sigma * sqrt(-2 ln(1 - p))``, so the 99 %
radius is ``A * sqrt(ln 0.01 / ln 0.32) = 2.01 A``; the disc is that, clamped to
[10 m, 150 m].  Yaw: ``±min(180°, 3 Y)`` (3 sigma of a 1-D Gaussian, 99.7 %); 180° is
compass-free.  Unknown accuracies give the paper's fixed 40 m / ±30° (§3.6).

Escalation (:func:`escalated`): the next ring is ``min(150 m, max(1.6 r, r + 10 m))`` and the
full circle of yaw: 1.6x the radius, at least 10 m more (a 10.05 m disc, the floor, escalates
to 20.05 m, not 16.08 m: a ring 6 m wider would rarely reach a truth the first disc missed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: 99 % radius / 68 % radius of a circular 2-D Gaussian (Rayleigh): sqrt(ln 0.01 / ln 0.32).
RADIUS_99_PER_68 = math.sqrt(math.log(0.01) / math.log(0.32))
MIN_RADIUS_M = 10.0
MAX_RADIUS_M = 150.0
#: Yaw half-width per 68 % yaw accuracy (3 sigma: 99.7 % of a Gaussian compass error).
YAW_SIGMAS = 3.0
#: The paper's fixed search space (§3.6), used when the prior states no accuracy.
PAPER_RADIUS_M = 40.0
PAPER_YAW_RANGE_DEG = 30.0
#: The escalated radius: ``max(ESCALATION_FACTOR r, r + ESCALATION_MIN_STEP_M)``, at most MAX_RADIUS_M.
ESCALATION_FACTOR = 1.6
ESCALATION_MIN_STEP_M = 10.0
#: Accuracies above this are taken as input errors, not as a phone's statement.
MAX_ACCURACY_M = 10_000.0


class RegionError(ValueError):
    """A stated accuracy that no phone reports (<= 0, NaN, > 10 km)."""


def check_accuracy(value: float | None, name: str, *, max_value: float, unit: str) -> float | None:
    """``value`` as a float, or None; raise :class:`RegionError` naming ``name`` when it is absurd."""
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise RegionError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise RegionError(f"{name} must be a finite number > 0 {unit}, got {value!r}")
    if v > max_value:
        raise RegionError(f"{name} = {v:g} {unit} is absurd (more than {max_value:g} {unit})")
    return v


@dataclass(frozen=True)
class Region:
    """A disc and a yaw range around the prior, and why."""

    radius_m: float
    yaw_range_deg: float  # half-width; 180 = the full circle
    source: str  # "stated accuracy" | "paper default" | ...
    capped: bool = False  # the accuracy asked for more than MAX_RADIUS_M
    uncapped_radius_m: float | None = None

    @property
    def compass_free(self) -> bool:
        return self.yaw_range_deg >= 180.0

    def to_json(self) -> dict:
        return {"radius_m": self.radius_m, "yaw_range_deg": self.yaw_range_deg, "source": self.source,
                "capped": self.capped, "uncapped_radius_m": self.uncapped_radius_m, "compass_free": self.compass_free}


def radius_from_accuracy_m(accuracy_m: float) -> tuple[float, bool, float]:
    """(radius clamped to [10, 150] m, whether the cap applied, the radius before clamping)."""
    r = RADIUS_99_PER_68 * float(accuracy_m)
    return float(min(max(r, MIN_RADIUS_M), MAX_RADIUS_M)), r > MAX_RADIUS_M, r


def yaw_range_from_accuracy_deg(yaw_accuracy_deg: float) -> float:
    return float(min(180.0, YAW_SIGMAS * float(yaw_accuracy_deg)))


def region_from_accuracy(accuracy_m: float | None, yaw_accuracy_deg: float | None, *, compass_free: bool = False,
                         names: tuple[str, str] = ("accuracy_m", "yaw_accuracy_deg")) -> Region:
    """The ``auto`` region.  ``compass_free`` (no yaw prior at all) forces ±180°."""
    a = check_accuracy(accuracy_m, names[0], max_value=MAX_ACCURACY_M, unit="m")
    y = check_accuracy(yaw_accuracy_deg, names[1], max_value=1e6, unit="deg")
    if a is None:
        radius, capped, raw = PAPER_RADIUS_M, False, None
    else:
        radius, capped, raw = radius_from_accuracy_m(a)
    yaw = 180.0 if compass_free else (PAPER_YAW_RANGE_DEG if y is None else yaw_range_from_accuracy_deg(y))
    parts = ["horizontal: " + ("paper default 40 m" if a is None else f"2.01 x stated {a:.1f} m"),
             "yaw: " + ("no compass" if compass_free else "paper default ±30°" if y is None else f"3 x stated {y:.1f}°")]
    return Region(radius, yaw, "; ".join(parts), capped, raw)


def escalated(region: Region, factor: float = ESCALATION_FACTOR) -> Region:
    """The next ring: the radius x ``factor``, at least ``ESCALATION_MIN_STEP_M`` more, at most
    ``MAX_RADIUS_M``, and the full circle of yaw."""
    r = float(min(MAX_RADIUS_M, max(region.radius_m * factor, region.radius_m + ESCALATION_MIN_STEP_M)))
    return Region(r, 180.0, region.source + f"; escalated to {r:g} m, ±180°", region.capped or r >= MAX_RADIUS_M,
                  region.uncapped_radius_m)
