"""``priorPoses`` as a motion prior: where the phone is now, from where it recently was.

An OSCP GeoPose request may carry ``priorPoses``: earlier answers (``GeoPoseResp``: a
``timestamp`` in ms since the Unix epoch, a ``geopose`` and an ``accuracy``). This module
predicts the current horizontal position from them and decides whether that prediction or
the GNSS reading centres the search. Pure functions on local-frame metres and seconds; the
engine converts lat/lon and timestamps and builds the :class:`semvps.api.Prior`.

The model (stated once, tested analytically in ``tests/test_service_priorposes.py``)
------------------------------------------------------------------------------------
Poses ``(t_i, p_i, A_i)``, ``A_i`` their 68 % horizontal radius (unknown: 5 m), the request
at time ``t``. Only poses at most :data:`VELOCITY_WINDOW_S` before the latest one count.

* **Constant velocity.** ``x(t)`` and ``y(t)`` are fitted by unweighted least squares to a
  straight line, ``p(t) = p̄ + v (t - t̄)``; the prediction is that line at ``t``. For an
  unweighted fit with equal per-axis noise σ, ``var p(t) = σ² (1/n + (t - t̄)² / S)``,
  ``S = Σ (t_i - t̄)²``; a 68 % radius scales with σ, so the prediction's 68 % radius is
  ``A_rms sqrt(1/n + (t - t̄)² / S)`` (``A_rms`` the root mean square of the ``A_i``).
* **One pose** (or poses spanning under :data:`MIN_BASELINE_S`): no velocity; the phone
  stays put with an unknown walk, ``A = sqrt(A_n² + (WALK_SPEED_MPS · dt)²)``, ``dt = t - t_n``.
* **Pedestrian limits.** A fitted speed above :data:`MAX_SPEED_MPS` is clamped to it (the
  direction kept); a change of velocity since the poses adds ``½ a dt²`` in quadrature,
  ``a`` = :data:`ACCEL_68_MPS2` (68 %, turning a corner at walking pace).
* The radius is floored at :data:`MIN_ACCURACY_M` (the poses' own claims are not better than
  the grid a search can resolve).

The decision (:func:`choose_prior`)
-----------------------------------
The prediction replaces the GNSS reading as the search centre, with accuracy
``min(A_pred, A_gnss)``, unless

* the latest pose is more than :data:`STALE_S` old (or more than :data:`FUTURE_TOLERANCE_S`
  after the request: a clock problem);
* the prediction and the GNSS reading are farther apart than both accuracies explain:
  ``d > 2.01 sqrt(A_pred² + A_gnss²)`` (the 99 % radius of the difference of two circular
  Gaussians); with no stated GNSS accuracy, ``d`` > the radius the GNSS prior would search;
* the prediction lies outside the model.

It never widens the search: the accuracy it returns is at most the GNSS one (or, unstated,
the one whose ``auto`` radius is what the GNSS prior would search), and a fixed preset keeps
its radius, only its centre moves. Which prior was used, and why, is the result's ``reason``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np

from ..search.region import RADIUS_99_PER_68

#: A latest prior pose older than this (seconds before the request) is ignored.
STALE_S = 10.0
#: A prior pose this much after the request (seconds) is a clock problem: ignored.
FUTURE_TOLERANCE_S = 1.0
#: Poses up to this long before the latest one enter the velocity fit.
VELOCITY_WINDOW_S = 5.0
#: The poses must span at least this long to give a velocity.
MIN_BASELINE_S = 0.2
#: Pedestrian limits: the fastest speed believed (a jog), the 68 % change of velocity per second,
#: and the walking speed standing in for an unknown velocity.
MAX_SPEED_MPS = 3.0
ACCEL_68_MPS2 = 1.0
WALK_SPEED_MPS = 1.4
#: The 68 % radius assumed for a prior pose that states none (OSCP accuracy 0 or absent).
DEFAULT_POSE_ACCURACY_M = 5.0
MIN_ACCURACY_M = 1.0


class MotionError(ValueError):
    """A malformed prior pose (the message names the field)."""


@dataclass(frozen=True)
class PastPose:
    """One prior pose: time (seconds, any origin shared with the request), local xy, 68 % radius."""

    t_s: float
    xy_m: tuple[float, float]
    accuracy_m: float | None = None


@dataclass(frozen=True)
class Prediction:
    xy_m: tuple[float, float]
    accuracy_m: float  # 68 % horizontal radius
    velocity_mps: tuple[float, float]
    age_s: float  # request time - the latest pose's time
    n_poses: int  # poses in the fit
    speed_clamped: bool = False

    def to_json(self) -> dict:
        return {"position_local": [float(v) for v in self.xy_m], "accuracy_m": float(self.accuracy_m),
                "velocity_mps": [float(v) for v in self.velocity_mps], "age_s": float(self.age_s),
                "n_poses": int(self.n_poses), "speed_clamped": bool(self.speed_clamped)}


@dataclass(frozen=True)
class PriorChoice:
    """What centres the search: ``source`` "priorPoses" (the prediction) or "gnss"."""

    source: str
    xy_m: tuple[float, float]
    accuracy_m: float | None
    reason: str
    prediction: Prediction | None = None
    gnss_distance_m: float | None = None

    def to_json(self) -> dict:
        return {"source": self.source, "reason": self.reason,
                "prediction": None if self.prediction is None else self.prediction.to_json(),
                "gnss_distance_m": self.gnss_distance_m}


def timestamp_s(value, field: str) -> float:
    """An OSCP timestamp (ms since the Unix epoch, or an ISO 8601 string) in seconds."""
    if isinstance(value, bool):
        raise MotionError(f"{field} must be milliseconds since the Unix epoch or an ISO 8601 time, got {value!r}")
    if isinstance(value, (int, float)):
        v = float(value)
    else:
        s = str(value).strip()
        try:
            v = float(s)
        except ValueError:
            try:
                d = datetime.fromisoformat(s.replace("Z", "+00:00").replace("z", "+00:00"))
            except ValueError:
                raise MotionError(f"{field} = {value!r} is neither milliseconds since the Unix epoch nor an ISO 8601 "
                                  "time") from None
            if d.tzinfo is None:
                d = d.replace(tzinfo=timezone.utc)
            return d.timestamp()
    if not math.isfinite(v) or v < 0:
        raise MotionError(f"{field} = {value!r} must be a finite, non-negative number of ms since the Unix epoch")
    return v / 1000.0


def _acc(a: float | None) -> float:
    return DEFAULT_POSE_ACCURACY_M if a is None or not a > 0 else float(a)


def predict(poses: list[PastPose], t_s: float) -> Prediction:
    """The constant-velocity prediction at ``t_s`` (see the module docstring). ``poses`` in any order."""
    if not poses:
        raise ValueError("predict() needs at least one pose")
    ps = sorted(poses, key=lambda p: p.t_s)
    last = ps[-1]
    used = [p for p in ps if p.t_s >= last.t_s - VELOCITY_WINDOW_S]
    age = float(t_s - last.t_s)
    dt = max(age, 0.0)
    t = np.array([p.t_s for p in used], float)
    xy = np.array([p.xy_m for p in used], float)
    a = np.array([_acc(p.accuracy_m) for p in used], float)
    S = float(((t - t.mean()) ** 2).sum())
    if len(used) < 2 or t.max() - t.min() < MIN_BASELINE_S:
        acc = math.hypot(_acc(last.accuracy_m), WALK_SPEED_MPS * dt)
        return Prediction(tuple(float(v) for v in last.xy_m), max(acc, MIN_ACCURACY_M), (0.0, 0.0), age, 1)
    tbar, pbar = float(t.mean()), xy.mean(axis=0)
    v = ((t - tbar)[:, None] * (xy - pbar)).sum(axis=0) / S
    speed = float(np.hypot(*v))
    clamped = speed > MAX_SPEED_MPS
    if clamped:
        v = v * (MAX_SPEED_MPS / speed)
    tq = max(float(t_s), last.t_s)
    p = pbar + v * (tq - tbar)
    a_rms = float(np.sqrt((a**2).mean()))
    acc = math.hypot(a_rms * math.sqrt(1.0 / len(used) + (tq - tbar) ** 2 / S), 0.5 * ACCEL_68_MPS2 * dt * dt)
    return Prediction((float(p[0]), float(p[1])), max(acc, MIN_ACCURACY_M), (float(v[0]), float(v[1])), age,
                      len(used), clamped)


def gnss_search_accuracy_m(gnss_accuracy_m: float | None, gnss_radius_m: float) -> float:
    """The largest accuracy the motion prior may state: the GNSS one, or (unstated) the one
    whose ``auto`` radius is what the GNSS prior would search."""
    if gnss_accuracy_m is not None and gnss_accuracy_m > 0:
        return float(gnss_accuracy_m)
    return float(gnss_radius_m) / RADIUS_99_PER_68


def choose_prior(poses: list[PastPose], t_s: float, gnss_xy_m, gnss_accuracy_m: float | None, gnss_radius_m: float,
                 bounds_xy: tuple[float, float, float, float] | None = None) -> PriorChoice:
    """The prediction from ``poses`` or the GNSS reading as the search centre (module docstring)."""
    g = (float(gnss_xy_m[0]), float(gnss_xy_m[1]))
    if not poses:
        return PriorChoice("gnss", g, gnss_accuracy_m, "no priorPoses")
    pred = predict(poses, t_s)

    def fallback(why: str, d: float | None = None) -> PriorChoice:
        return PriorChoice("gnss", g, gnss_accuracy_m, why, pred, d)

    if pred.age_s > STALE_S:
        return fallback(f"priorPoses are stale: the latest is {pred.age_s:.1f} s before the request (over {STALE_S:g} s)")
    if pred.age_s < -FUTURE_TOLERANCE_S:
        return fallback(f"priorPoses lie in the future: the latest is {-pred.age_s:.1f} s after the request's timestamp "
                        "(a clock problem)")
    d = float(math.hypot(pred.xy_m[0] - g[0], pred.xy_m[1] - g[1]))
    if gnss_accuracy_m is not None and gnss_accuracy_m > 0:
        limit = RADIUS_99_PER_68 * math.hypot(pred.accuracy_m, gnss_accuracy_m)
        explained = f"the 99 % radius of both accuracies ({pred.accuracy_m:.1f} m, {gnss_accuracy_m:g} m) is {limit:.1f} m"
    else:
        limit = float(gnss_radius_m)
        explained = f"the GNSS prior (no stated accuracy) searches {limit:g} m"
    if d > limit:
        return fallback(f"priorPoses are inconsistent with the GNSS reading: their prediction is {d:.1f} m from it and "
                        f"{explained}", d)
    if bounds_xy is not None:
        x0, y0, x1, y1 = bounds_xy
        if not (x0 <= pred.xy_m[0] <= x1 and y0 <= pred.xy_m[1] <= y1):
            return fallback("the priorPoses' prediction lies outside the model", d)
    acc = min(pred.accuracy_m, gnss_search_accuracy_m(gnss_accuracy_m, gnss_radius_m))
    return PriorChoice("priorPoses", pred.xy_m, acc,
                       f"the search is centred on the priorPoses' constant-velocity prediction ({pred.n_poses} poses, "
                       f"latest {pred.age_s:.1f} s old, {math.hypot(*pred.velocity_mps):.2f} m/s; 68 % {acc:.1f} m), "
                       f"{d:.1f} m from the GNSS reading", pred, d)


def poses_from_request(prior_poses, local_from_latlon, warnings: list[str]) -> list[PastPose]:
    """The request's ``priorPoses`` (schema objects) with a timestamp, as local-frame
    :class:`PastPose`; those without one are skipped (a warning says so). A timestamp or
    position that cannot be read raises :class:`MotionError` naming the field."""
    out, untimed = [], []
    for i, pp in enumerate(prior_poses):
        if pp.timestamp is None:
            untimed.append(i)
            continue
        t = timestamp_s(pp.timestamp, f"priorPoses[{i}].timestamp")
        pos = pp.geopose.position
        try:
            p = np.asarray(local_from_latlon(pos.lat, pos.lon, None), float)
        except ValueError as e:
            raise MotionError(f"priorPoses[{i}].geopose.position ({pos.lat}, {pos.lon}): {e}") from None
        if p.shape[0] < 2 or not np.all(np.isfinite(p[:2])):
            raise MotionError(f"priorPoses[{i}].geopose.position ({pos.lat}, {pos.lon}) cannot be placed in the model's frame")
        acc = None if pp.accuracy is None else pp.accuracy.position
        out.append(PastPose(t, (float(p[0]), float(p[1])), acc if acc else None))
    if untimed:
        warnings.append(f"priorPoses {untimed} carry no timestamp: not used as a motion prior (their orientation may "
                        "still be)")
    return out


def motion_prior(req, gnss_xy_m, gnss_accuracy_m: float | None, fixed_radius_m: float | None, bounds_xy,
                 local_from_latlon, warnings: list[str], now_s: float) -> PriorChoice | None:
    """The engine's entry: None without timed priorPoses; else :func:`choose_prior`'s answer,
    its reason appended to ``warnings``. ``fixed_radius_m`` is a fixed preset's radius (None:
    ``auto``, the radius from the GNSS accuracy); ``now_s`` stands in for a request without a
    ``timestamp``."""
    from ..search.region import region_from_accuracy

    poses = poses_from_request(req.priorPoses, local_from_latlon, warnings)
    if not poses:
        return None
    t = now_s if req.timestamp is None else timestamp_s(req.timestamp, "timestamp")
    radius = fixed_radius_m if fixed_radius_m is not None else region_from_accuracy(gnss_accuracy_m, None).radius_m
    c = choose_prior(poses, t, gnss_xy_m, gnss_accuracy_m, radius, bounds_xy)
    warnings.append(c.reason + ("" if c.source == "priorPoses" else ": the GNSS prior centres the search"))
    return c
