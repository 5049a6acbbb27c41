"""Synthetic sequences for the evaluation: walks and drives along a straight street of a
synthetic city (reality != model), with VIO drift, a slowly varying GNSS canyon bias and an
IMU yaw bias; the query of each frame is rendered from the reality with pedestrians and
vehicles void (as :func:`semvps.demo.dynamic_as_void`), the search runs on the model.

Error models (per sequence, seeded):

* GNSS: a bias per axis as a first-order Gauss-Markov process (``gnss_bias_sigma_m``,
  correlation ``gnss_tau_s``: tens of metres in canyons, changing over tens of seconds)
  plus white noise ``gnss_white_m``; the stated ``accuracy_m`` is the honest 68 % radius of
  the total.
* IMU yaw: a constant bias ~ N(0, ``imu_yaw_bias_deg``) plus white noise 2°.
* VIO: an unknown frame (random origin, yaw offset uniform in [-180, 180)), scale error
  ``vio_scale``, heading drift a random walk of ``vio_drift_deg`` per step, 3 cm noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..frames import Pose, wrap_deg
from ..render import RayCaster
from ..search.candidates import ground_below
from ..uncertainty import R68_PER_SIGMA
from .frames import Frame
from .motion import rotate_cw

__all__ = ["NARROW_CAMERA", "SequenceSpec", "SyntheticSequence", "make_sequence", "along_cross_errors", "write_frames_csv"]

#: The issue's narrow forward camera (fx = fy = 2380 px at 2464x2056, ~55° horizontal) at a
#: quarter of the size, same field of view.
NARROW_CAMERA = Intrinsics(595.0, 595.0, 308.0, 257.0, 616, 514)


@dataclass(frozen=True)
class SequenceSpec:
    scenario: str = "street"
    n_frames: int = 15
    spacing_m: float = 5.0  # distance between frames along the street
    dt_s: float = 1.0
    street_index: int = 0
    lateral_offset_m: float = 3.0
    start_m: float = -60.0  # along-street coordinate of the first frame
    heading_jitter_deg: float = 5.0
    burst: bool = False  # a photo burst at one spot: the user turns around
    burst_yaw_step_deg: float = 30.0
    gnss_bias_sigma_m: float = 8.0
    gnss_tau_s: float = 30.0
    gnss_white_m: float = 2.0
    imu_yaw_bias_deg: float = 15.0
    vio_scale: float = 1.03
    vio_drift_deg: float = 0.3
    with_odometry: bool = True
    motion_mode: str = "pedestrian"  # the track's motion model without odometry (MotionParams.mode)


@dataclass
class SyntheticSequence:
    spec: SequenceSpec
    frames: list[Frame]
    truths: list[Pose]
    queries: list[tuple[np.ndarray, Intrinsics]]
    direction: np.ndarray  # (2,) unit vector along the street
    vio_yaw_offset_deg: float


def make_sequence(city, model_caster: RayCaster, reality_caster: RayCaster, spec: SequenceSpec = SequenceSpec(),
                  seed: int = 0, camera: Intrinsics = NARROW_CAMERA) -> SyntheticSequence:
    """A walk/drive (or a burst) along ``city.street_axes[spec.street_index]``; ``reality_caster``
    should render the reality with dynamic objects void."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1414, spec.n_frames]))
    st = city.street_axes[spec.street_index]
    u = st.direction.astype(float)
    nrm = np.array([-u[1], u[0]])
    if st.axis == 0:
        base = np.array([spec.start_m, st.center_m + spec.lateral_offset_m])
    else:
        base = np.array([st.center_m + spec.lateral_offset_m, spec.start_m])
    heading = float(np.degrees(np.arctan2(u[0], u[1])))  # clockwise from north
    n = spec.n_frames
    truths, frames, queries = [], [], []
    o = city.model.origin_m
    # GNSS bias: Gauss-Markov per axis
    a = math.exp(-spec.dt_s / spec.gnss_tau_s)
    bias = rng.normal(0, spec.gnss_bias_sigma_m, 2)
    sig_tot = math.hypot(spec.gnss_bias_sigma_m, spec.gnss_white_m)
    acc = sig_tot * R68_PER_SIGMA
    yaw_bias = float(rng.normal(0, spec.imu_yaw_bias_deg))
    theta_vio = float(rng.uniform(-180, 180))  # world yaw - odom yaw
    vio_origin = rng.normal(0, 50, 2)
    drift = 0.0
    odom_xy = np.zeros(2)
    prev_xy = None
    for i in range(n):
        if spec.burst:
            xy = base + rng.normal(0, 0.15, 2)
            yaw = float(wrap_deg(heading + i * spec.burst_yaw_step_deg + rng.normal(0, 3)))
        else:
            xy = base + i * spec.spacing_m * u + rng.normal(0, 0.3) * nrm
            yaw = float(wrap_deg(heading + rng.normal(0, spec.heading_jitter_deg)))
        zg, ok = ground_below(model_caster, xy[None])
        truth = Pose((float(xy[0]), float(xy[1]), (float(zg[0]) if ok[0] else 0.0) + 1.5), yaw,
                     float(rng.normal(0, 1.0)), float(rng.normal(0, 0.5)))
        truths.append(truth)
        queries.append((reality_caster.perspective(truth, camera).labels, camera))
        if i:
            bias = a * bias + math.sqrt(1 - a * a) * rng.normal(0, spec.gnss_bias_sigma_m, 2)
        g = xy + bias + rng.normal(0, spec.gnss_white_m, 2)
        # VIO: the world step in the odometry frame (rotate by -theta - drift), scaled, noisy
        if prev_xy is None:
            odom_xy = vio_origin.copy()
        else:
            drift += float(rng.normal(0, spec.vio_drift_deg))
            odom_xy = odom_xy + spec.vio_scale * rotate_cw(xy - prev_xy, -(theta_vio + drift)) + rng.normal(0, 0.03, 2)
        prev_xy = xy
        odom_yaw = float(wrap_deg(yaw - theta_vio - drift + rng.normal(0, 0.2)))
        gm = (g[0] + o[0], g[1] + o[1], truth.position_m[2] + o[2])
        frames.append(Frame(i, Path(f"frame_{i:03d}.png"), i * spec.dt_s, tuple(float(v) for v in gm), None, float(acc),
                            float(wrap_deg(yaw + yaw_bias + rng.normal(0, 2.0))), truth.pitch_deg + float(rng.normal(0, 0.5)),
                            truth.roll_deg + float(rng.normal(0, 0.5)), 10.0,
                            (float(odom_xy[0]), float(odom_xy[1]), 0.0, odom_yaw) if spec.with_odometry else None,
                            f"frame_{i:03d}.png"))
    return SyntheticSequence(spec, frames, truths, queries, u, theta_vio)


def along_cross_errors(est_xy: np.ndarray, truth_xy: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|along-track| and |cross-track| error (m) for a straight street of unit ``direction``."""
    d = np.asarray(est_xy, float) - np.asarray(truth_xy, float)
    u = np.asarray(direction, float)
    return np.abs(d @ u), np.abs(d @ np.array([-u[1], u[0]]))


def write_frames_csv(path: str | Path, seq: SyntheticSequence, class_ids_png: bool = True) -> Path:
    """Write the sequence as FRAMES.csv + 8-bit class-id PNGs next to it (for ``semvps track``)."""
    from PIL import Image

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    lines = ["image,t_s,E,N,U,accuracy_m,yaw_deg,pitch_deg,roll_deg,yaw_accuracy_deg,odom_x,odom_y,odom_z,odom_yaw_deg"]
    for f, (lab, _) in zip(seq.frames, seq.queries):
        Image.fromarray(np.asarray(lab, np.uint8)).save(p.parent / f.image_text)
        od = ",".join(f"{v:.4f}" for v in f.odom) if f.odom else ",,,"
        e, n_, u_ = f.position_model
        lines.append(f"{f.image_text},{f.t_s:.3f},{e:.3f},{n_:.3f},{u_:.3f},{f.accuracy_m:.2f},{f.yaw_deg:.2f},"
                     f"{f.pitch_deg:.2f},{f.roll_deg:.2f},{f.yaw_accuracy_deg:.1f},{od}")
    p.write_text("\n".join(lines) + "\n")
    return p


def evaluate_sequence(localizer, seq: SyntheticSequence, config=None, options=None) -> dict:
    """Single-frame vs online vs smoothed per-frame errors on the same frames, the along/cross
    split, the 68 % coverage and the per-frame cost (single-frame vs in the sequence)."""
    import time

    from ..api import get_config
    from .run import TrackOptions, _prior, track

    cfg = get_config(config)
    t_single = []
    single = []
    for f, q in zip(seq.frames, seq.queries):
        t0 = time.perf_counter()
        try:
            single.append(localizer.localize(q, _prior(f), cfg))
        except ValueError:  # e.g. a frame that sees nothing the model has: failed, the app keeps its GNSS
            single.append(None)
        t_single.append(time.perf_counter() - t0)
    if options is None:
        from .motion import MotionParams

        options = TrackOptions(motion=MotionParams(mode=seq.spec.motion_mode))
    res = track(localizer, seq.frames, queries=seq.queries, config=cfg, options=options)
    T = np.array([p.position_m[:2] for p in seq.truths])
    yt = np.array([p.yaw_deg for p in seq.truths])
    o = localizer.scene.origin_m
    gxy = np.array([[f.position_model[0] - o[0], f.position_model[1] - o[1]] for f in seq.frames])
    gyaw = np.array([f.yaw_deg for f in seq.frames])
    gacc = np.array([f.accuracy_m for f in seq.frames], float)
    # a failed frame (no answer) counts with its GNSS fix and the fix's stated accuracy
    est = {"gnss": (gxy, gyaw, None, None),
           "single": (np.array([gxy[i] if s is None else s.pose.position_m[:2] for i, s in enumerate(single)]),
                      np.array([gyaw[i] if s is None else s.pose.yaw_deg for i, s in enumerate(single)]),
                      np.array([gacc[i] if s is None else s.uncertainty.horizontal_accuracy_m for i, s in enumerate(single)]),
                      [("failed" if s is None else s.status) for s in single])}
    for w in ("online", "smoothed"):
        rows = [getattr(f, w) for f in res.frames]
        est[w] = (np.array([gxy[i] if r is None else r["position_local_m"][:2] for i, r in enumerate(rows)]),
                  np.array([gyaw[i] if r is None else r["yaw_deg"] for i, r in enumerate(rows)]),
                  np.array([gacc[i] if r is None else r["horizontal_accuracy_m"] for i, r in enumerate(rows)]),
                  [("failed" if r is None else r["status"]) for r in rows])
    out = {"spec": {k: getattr(seq.spec, k) for k in seq.spec.__dataclass_fields__}, "methods": {}}
    for name, (xy, yaw, acc, status) in est.items():
        e = np.linalg.norm(xy - T, axis=1)
        a, c = along_cross_errors(xy, T, seq.direction)
        ye = np.abs(np.asarray(wrap_deg(yaw - yt), float))
        out["methods"][name] = {"mean_m": float(e.mean()), "median_m": float(np.median(e)), "max_m": float(e.max()),
                                "along_median_m": float(np.median(a)), "cross_median_m": float(np.median(c)),
                                "along_mean_m": float(a.mean()), "cross_mean_m": float(c.mean()),
                                "yaw_mean_deg": float(ye.mean()), "yaw_median_deg": float(np.median(ye)),
                                "coverage68": None if acc is None else float((e <= acc).mean()),
                                "ok": None if status is None else int(sum(x == "ok" for x in status)),
                                "ok_over_5m": None if status is None else int(sum(x == "ok" and v > 5.0 for x, v in zip(status, e))),
                                "failed": None if status is None else int(sum(x == "failed" for x in status)),
                                "errors_m": [round(float(v), 2) for v in e]}
    out["cost_s"] = {"single_median": float(np.median(t_single)), "sequence_median": res.timing_s["per_frame_median_s"],
                     "ratio": res.timing_s["per_frame_median_s"] / float(np.median(t_single)),
                     "smoother_s": res.timing_s["smoother_s"]}
    out["filter"] = res.filter
    out["vio_yaw_offset_true_deg"] = seq.vio_yaw_offset_deg
    return out
