"""semvps.track.fuse: the continuous fusion of a track's frames, against known truth.

Synthetic tracks whose frames' answers are drawn from their stated Gaussians and whose odometry
is drawn from its stated noise: the fused track must not be worse than its frames, its 68 %
radius must hold the truth ~68 % of the time, and a frame the motion model contradicts must be
dropped (and so keep its own answer) instead of pulling its neighbours."""

from __future__ import annotations

import math

import numpy as np
import pytest

from semvps.track.filter import FrameObservation
from semvps.track.fuse import (GATE_CHI2, UNINFORMATIVE_VAR_M2, Measurement, kalman_chain, motion_noise,
                               odometry_jacobians, radius68_m, vision_measurement)
from semvps.track.motion import MotionParams, Step, rotate_cw


def test_radius68_is_the_gaussian_circle():
    assert abs(radius68_m(np.eye(2) * 4.0) - 2.0 * math.sqrt(-2.0 * math.log(0.32))) < 1e-6
    rng = np.random.default_rng(1)
    c = np.array([[9.0, 1.0], [1.0, 0.3]])
    x = rng.multivariate_normal([0, 0], c, 100_000)
    r = radius68_m(c)
    assert abs(float((np.linalg.norm(x, axis=1) <= r).mean()) - 0.68) < 0.01
    # a very elongated Gaussian: the radius tends to the long axis' 1-D 68 % (0.994 sigma)
    assert abs(radius68_m(np.diag([100.0, 1e-6])) - 10.0 * 0.9945) < 0.05


def _walk(rng, T=12, step_m=4.0, sigma_frame=(0.5, 0.5), odom_sigma=0.1, gnss_sigma=8.0):
    truth = np.cumsum(np.tile([step_m, 0.0], (T, 1)), axis=0) + rng.normal(0, 0.2, (T, 2))
    cov = np.diag(np.square(sigma_frame))
    meas = [Measurement(truth[t] + rng.multivariate_normal([0, 0], cov), cov, truth[t] + rng.normal(0, gnss_sigma, 2),
                        gnss_sigma**2, "refined") for t in range(T)]
    disp = np.zeros((T, 2))
    disp[1:] = np.diff(truth, axis=0) + rng.normal(0, odom_sigma, (T - 1, 2))
    Q = np.tile(np.eye(2) * odom_sigma**2, (T, 1, 1))
    return truth, meas, disp, Q


def test_a_track_of_good_frames_is_better_than_its_frames_and_honest():
    rng = np.random.default_rng(0)
    e_single, e_on, e_sm, inside = [], [], [], []
    for _ in range(150):
        truth, meas, disp, Q = _walk(rng)
        ch = kalman_chain(meas, disp, Q)
        z = np.array([m.xy for m in meas])
        e_single.append(np.linalg.norm(z - truth, axis=1))
        e_on.append(np.linalg.norm(ch.filtered_xy - truth, axis=1))
        e = np.linalg.norm(ch.smoothed_xy - truth, axis=1)
        e_sm.append(e)
        inside.append([e[t] <= radius68_m(ch.smoothed_cov[t]) for t in range(len(e))])
    s, on, sm = np.concatenate(e_single), np.concatenate(e_on), np.concatenate(e_sm)
    # every frame position (first, middle, last) is better on average, not just the mean over the track
    per_frame = np.array(e_sm).mean(axis=0) / np.array(e_single).mean(axis=0)
    assert per_frame.max() < 0.95, per_frame
    assert on.mean() < s.mean() and sm.mean() < 0.6 * s.mean()  # 0.1 m odometry vs 0.5 m frames: strong fusion
    cov = float(np.mean(inside))
    assert 0.64 <= cov <= 0.72, cov  # 1800 frames: the binomial sd is 1.1 %


def test_a_frame_the_motion_model_contradicts_keeps_its_own_answer():
    rng = np.random.default_rng(3)
    truth, meas, disp, Q = _walk(rng, T=10)
    bad = 5
    meas[bad] = Measurement(meas[bad].xy + np.array([0.0, 12.0]), meas[bad].cov, meas[bad].gnss_xy, meas[bad].gnss_var_m2)
    ch = kalman_chain(meas, disp, Q)
    assert not ch.used[bad] and ch.used.sum() == 9
    # the neighbours are not pulled by it
    e = np.linalg.norm(ch.smoothed_xy - truth, axis=1)
    assert e[bad - 1] < 1.0 and e[bad + 1] < 1.0 and e[bad] < 1.0
    assert ch.gate_d2[bad] > GATE_CHI2
    # without the gate the bad frame drags the track (the 0.1 m odometry holds it to ~2 m of its 12)
    ng = kalman_chain(meas, disp, Q, gate=False)
    assert np.linalg.norm(ng.smoothed_xy[bad] - truth[bad]) > 1.5 > 1.0 > e[bad]
    # online: the forward filter drops it against its prediction too
    on = kalman_chain(meas, disp, Q, smooth=False)
    assert not on.used[bad]


def test_the_odometry_carries_along_street_information():
    """Frames know only their cross-street position, except the first and the last: the fused
    track's along-street error stays near those two frames' accuracy, the single frames' is GNSS's."""
    rng = np.random.default_rng(5)
    errs = []
    for _ in range(40):
        truth, meas, disp, Q = _walk(rng, T=12, step_m=10.0, sigma_frame=(1.0, 0.3), odom_sigma=0.2)
        for t in range(1, 11):
            c = np.diag([UNINFORMATIVE_VAR_M2, 0.09])
            meas[t] = Measurement(np.array([truth[t, 0] + rng.normal(0, 100.0), meas[t].xy[1]]), c, meas[t].gnss_xy,
                                  meas[t].gnss_var_m2)
        ch = kalman_chain(meas, disp, Q)
        errs.append(np.abs(ch.smoothed_xy[:, 0] - truth[:, 0]))
    assert float(np.median(errs)) < 1.0  # GNSS alone: 8 m sigma


def test_vision_measurement_flat_direction_and_refined_centre():
    xs, ys = np.meshgrid(np.arange(-10, 11, 1.0), np.arange(-5, 6, 1.0), indexing="ij")
    pos = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 1.5)])
    # sharp across (y), flat along (x): the likelihood of a forward camera in a canyon
    lv = (-0.5 * (pos[:, 1] - 0.4) ** 2 / 0.5**2 / 16.0)[:, None]
    o = FrameObservation(0, pos, np.array([0.0]), lv * 4.0, 1.0, 1.0, None, {"loglik_vision": lv})
    xy, cov, src = vision_measurement(o, [0.0, 0.0], refined_xy=[0.3, 0.35, 1.5], refined_ok=True)
    ev, evec = np.linalg.eigh(cov)
    assert ev[1] == UNINFORMATIVE_VAR_M2 and abs(abs(evec[0, 1]) - 1.0) < 1e-9  # along x: none
    assert 0.2 < ev[0] < 0.5 and src == "refined" and np.allclose(xy, [0.3, 0.35])
    # not ok, or outside the window: the likelihood's own mean, on the grid
    xy2, _, src2 = vision_measurement(o, [0.0, 0.0], refined_xy=[0.3, 0.35, 1.5], refined_ok=False)
    assert src2 == "grid" and abs(xy2[1] - 0.4) < 0.1
    assert vision_measurement(FrameObservation(0, pos, np.array([0.0]), lv, 1.0, 1.0), [0, 0]) is None


def test_the_odometry_scale_and_yaw_offset_are_estimated_by_the_chain():
    """The odometry over-reads by 3 % and is turned by 2°; the chain starts from scale 1 and the
    wrong offset: its scale / yaw-offset states recover them, and the straight drive's along
    error does not ramp up with the distance as it does with the input's scale frozen."""
    rng = np.random.default_rng(7)
    T = 15
    truth = np.column_stack([np.arange(T) * 10.0, 0.3 * np.sin(np.arange(T))])
    scale, dtheta = 1.0 / 1.03, 2.0  # world = scale * R(dtheta) @ input displacement
    odom = rotate_cw(truth / scale, -dtheta) + rng.normal(0, 0.02, (T, 2))
    cov = np.diag([1.5, 0.5]) ** 2
    meas = [Measurement(truth[t] + rng.multivariate_normal([0, 0], cov), cov, None, None, "refined") for t in range(T)]
    disp = np.zeros((T, 2))
    disp[1:] = np.diff(odom, axis=0)
    Q = np.tile(np.eye(2) * 0.05**2, (T, 1, 1))
    js, jy = odometry_jacobians(disp, np.arange(T) > 0)
    ch = kalman_chain(meas, disp, Q, scale_jacobian=js, yaw_jacobian=jy, scale_sd=0.03, yaw_offset_sd_deg=3.0)
    assert abs((1 + ch.scale_correction) - scale) < 2.5 * ch.scale_sd and ch.scale_sd < 0.01, (ch.scale_correction, ch.scale_sd)
    assert abs(ch.yaw_offset_correction_deg - dtheta) < 2.5 * ch.yaw_offset_sd_deg < 1.0
    frozen = kalman_chain(meas, disp, Q)
    e_states = np.abs(ch.smoothed_xy - truth).max()
    e_frozen = np.abs(frozen.smoothed_xy - truth).max()
    assert e_states < 0.5 * e_frozen, (e_states, e_frozen)


def test_motion_noise_along_and_across_the_step():
    mp = MotionParams()
    q = motion_noise(Step(np.array([10.0, 0.0]), 1.0, 0.0, 1.0, "odometry"), mp, 0.02, 2.0)
    assert abs(q[0, 0] - (mp.odom_sigma_m**2 + 0.2**2)) < 1e-12
    assert abs(q[1, 1] - (mp.odom_sigma_m**2 + (math.radians(2.0) * 10) ** 2)) < 1e-12 and abs(q[0, 1]) < 1e-12
    assert np.allclose(motion_noise(Step(np.zeros(2), 3.0, 0.0, 1.0, "imu"), mp, 0.02, 2.0), np.eye(2) * 9.0)


def test_heavy_tailed_frames_are_down_weighted_below_the_gate():
    """One frame in four is 3.5 sigma off (near the gate, as a model's errors against reality
    are, not all beyond it): the robust smoother (ROBUST_D2) is closer to the truth than the plain one."""
    from semvps.track.fuse import ROBUST_D2

    rng = np.random.default_rng(11)
    plain, robust = [], []
    for _ in range(60):
        truth, meas, disp, Q = _walk(rng, T=12, odom_sigma=0.3)
        for t in range(0, 12, 4):
            m = meas[t]
            off = rng.normal(0, 1, 2)
            meas[t] = Measurement(truth[t] + 3.5 * 0.5 * off / np.linalg.norm(off), m.cov, m.gnss_xy, m.gnss_var_m2)
        plain.append(np.linalg.norm(kalman_chain(meas, disp, Q).smoothed_xy - truth, axis=1).mean())
        robust.append(np.linalg.norm(kalman_chain(meas, disp, Q, robust_d2=ROBUST_D2).smoothed_xy - truth, axis=1).mean())
    assert np.mean(robust) < 0.95 * np.mean(plain), (np.mean(robust), np.mean(plain))


def test_study_markdown_pools_the_coverage_over_frames():
    from semvps.evaluate.sequences import sequences_markdown

    def method(errors, cov):
        e = np.asarray(errors, float)
        return {"mean_m": float(e.mean()), "median_m": float(np.median(e)), "along_median_m": 0.0, "cross_median_m": 0.0,
                "yaw_mean_deg": 0.0, "coverage68": cov, "errors_m": list(e)}

    def case(n, cov_sm, single_mean, sm_mean):
        return {"what": "w", "vio_yaw_offset_true_deg": 0.0, "filter": {"odometry": {}},
                "cost_s": {"single_median": 1.0, "sequence_median": 1.0, "ratio": 1.0},
                "methods": {"gnss": method([5.0] * n, None), "single": method([single_mean] * n, 0.5),
                            "online": method([sm_mean] * n, cov_sm), "smoothed": method([sm_mean] * n, cov_sm)}}

    md = sequences_markdown({"a": case(10, 0.5, 1.0, 0.5), "b": case(30, 0.9, 1.0, 0.5)})
    # (0.5 * 10 + 0.9 * 30) / 40 = 80 %, not the mean of the two cases (70 %)
    assert "smoothed 80 % of 40 frames" in md and "<= the single frames' on every case" in md
    md = sequences_markdown({"a": case(10, 0.5, 1.0, 2.0)})
    assert "above the single frames' on: a" in md


def _grid_dict(second_xy, share):
    """A frame's grid estimate as :func:`semvps.track.run.grid_estimate` gives it, its grid's
    second mode at ``second_xy`` holding ``share`` of the mass."""
    return {"position_local_m": [0.0, 0.0, 1.5], "yaw_deg": 10.0, "refined": True, "horizontal_accuracy_m": 0.8,
            "yaw_accuracy_deg": 0.5, "status": "ok", "reason": "", "second_mode_share": share,
            "second_mode_distance_m": None if second_xy is None else float(np.hypot(*second_xy)),
            "second_mode_position_local_m": None if second_xy is None else list(second_xy)}


@pytest.mark.parametrize("second_xy, share, status", [
    ((3.0, 0.0), 0.3, "ok"),  # 3 m from the fused position: within the 5 m promise either way
    ((4.0, 3.0), 0.3, "ok"),  # 5 m: still within it
    ((6.0, 0.0), 0.3, "low_confidence"),  # 6 m: the second mode may be the truth
    ((0.0, 9.0), 0.3, "low_confidence"),
    ((9.0, 0.0), 0.1, "ok"),  # far but small (<= 20 %)
    (None, 0.0, "ok"),
])
def test_fused_status_counts_the_grid_second_mode_beyond_the_ok_radius_only(second_xy, share, status):
    """The track's fused status follows the single photo's rule: the grid's second mode counts only
    farther than ``ok_max_accuracy_m`` from the reported (fused) position."""
    from semvps.track.fused import fused_estimate
    from semvps.track.run import TrackOptions

    answer = {"position_local_m": [0.0, 0.0, 1.5], "yaw_deg": 10.0, "horizontal_accuracy_m": 0.8, "status": "ok",
              "disagreement": 0.1}
    m = Measurement(np.zeros(2), np.eye(2) * 0.25, None, None, "refined")
    cov = np.eye(2) * 0.25  # a 68 % radius of 0.75 m: the spread does not decide
    out = fused_estimate(_grid_dict(second_xy, share), answer, m, np.zeros(2), cov, True, TrackOptions(), 5.0)
    assert out["fused"] == "kalman" and out["status"] == status, out
    if second_xy is not None:
        assert out["second_mode_distance_m"] == pytest.approx(math.hypot(*second_xy))
        assert ("second mode" in out["reason"]) == (status != "ok")
    # the same grid mode seen from a fused position 4 m nearer it is within the promise
    if second_xy == (6.0, 0.0):
        out = fused_estimate(_grid_dict(second_xy, share), answer, m, np.array([4.0, 0.0]), cov, True, TrackOptions(), 5.0)
        assert out["status"] == "ok" and out["second_mode_distance_m"] == pytest.approx(2.0)


@pytest.mark.parametrize("yaw_acc, bound, status", [(0.5, 15.0, "ok"), (14.0, 15.0, "ok"), (40.0, 15.0, "low_confidence"),
                                                    (40.0, 45.0, "ok")])
def test_fused_status_reads_the_yaw_accuracy_as_the_single_photos_rule(yaw_acc, bound, status):
    """The fusion moves the position only: the fused estimate's yaw and yaw accuracy are the grid's,
    and its status reads that accuracy against ``ok_max_yaw_accuracy_deg`` (``Config``'s, 15° by
    default) as a single photo's status does: a tight position with a yaw uncertain by 40° is not ok."""
    from semvps.track.fused import fused_estimate
    from semvps.track.run import TrackOptions

    answer = {"position_local_m": [0.0, 0.0, 1.5], "yaw_deg": 10.0, "horizontal_accuracy_m": 0.8, "status": "ok",
              "disagreement": 0.1}
    m = Measurement(np.zeros(2), np.eye(2) * 0.25, None, None, "refined")
    grid = {**_grid_dict(None, 0.0), "yaw_accuracy_deg": yaw_acc}
    out = fused_estimate(grid, answer, m, np.zeros(2), np.eye(2) * 0.25, True, TrackOptions(), 5.0, ok_max_yaw_accuracy_deg=bound)
    assert out["fused"] == "kalman" and out["status"] == status, out
    assert out["yaw_accuracy_deg"] == yaw_acc
    assert ("yaw accuracy" in out["reason"]) == (status != "ok")
    if status != "ok":
        assert f"yaw accuracy {yaw_acc:.1f}° is above {bound:g}°" in out["reason"]


def test_grid_estimate_of_a_yaw_spread_marginal_is_low_confidence():
    """A frame's grid estimate (:func:`semvps.track.run.grid_estimate`, what the online filter and the
    smoother report before the fusion) from a marginal concentrated at one position but spread evenly
    over ±40° of yaw: a circular std of ~23°, so ``low_confidence`` naming the yaw; the same
    position with the yaw at one node is ``ok``."""
    from semvps.track.run import grid_estimate

    xs = np.arange(-5.0, 6.0)
    pos = np.array([(x, y, 1.5) for x in xs for y in xs])
    ij = np.array([(int(x), int(y)) for x in xs for y in xs])
    yaws = np.arange(-90.0, 91.0, 1.0)
    o = FrameObservation(0, pos, yaws, np.zeros((len(pos), len(yaws))), 1.0, 1.0, ij, {"disagreement": 0.05})
    at = int(np.flatnonzero((pos[:, 0] == 0) & (pos[:, 1] == 0))[0])
    spread = np.zeros((len(pos), len(yaws)))
    spread[at, np.abs(yaws) <= 40.0] = 1.0
    g = grid_estimate(spread / spread.sum(), o, 1.0)
    # the uniform distribution's circular std over ±40°, with the 1° grid's quantisation
    assert g["yaw_accuracy_deg"] == pytest.approx(23.4, abs=1.0)
    assert g["status"] == "low_confidence" and "yaw accuracy" in g["reason"], g
    assert grid_estimate(spread / spread.sum(), o, 1.0, ok_max_yaw_accuracy_deg=30.0)["status"] == "ok"
    sharp = np.zeros_like(spread)
    sharp[at, int(np.flatnonzero(yaws == 0.0)[0])] = 1.0
    g = grid_estimate(sharp, o, 1.0)
    assert g["status"] == "ok" and g["yaw_accuracy_deg"] < 1.0, g
