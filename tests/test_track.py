"""semvps.track: the frame table, the filter/smoother and `track` on short synthetic walks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import semvps
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.demo import dynamic_as_void
from semvps.render import RayCaster
from semvps.track import FramesError, read_frames, track
from semvps.track.filter import FrameObservation, forward_backward
from semvps.track.motion import MotionParams, Step, rotate_cw, step_between, yaw_offset_from_pairs
from semvps.track.sequences import SequenceSpec, make_sequence, write_frames_csv

MotionParamsDefault = MotionParams()
SMALL_CAM = Intrinsics(155.0, 155.0, 80.0, 67.0, 160, 134)  # the narrow ~55° camera at 160 px
FAST = semvps.Config(name="test", region="auto", working_width_px=96, pano_res_deg=0.5, escalate=False, top_k=8)


# ----------------------------------------------------------------------------- frame table


def _csv(tmp_path, text):
    p = tmp_path / "FRAMES.csv"
    p.write_text(text)
    return p


def test_missing_columns_is_one_line_naming_them(tmp_path):
    p = _csv(tmp_path, "image,E,yaw_deg\na.png,1,2\n")
    with pytest.raises(FramesError) as e:
        read_frames(p)
    msg = str(e.value)
    assert "\n" not in msg and "t_s" in msg and "E,N (or lat,lon)" in msg and "FRAMES.csv" in msg


def test_partial_odometry_columns_and_bad_cells(tmp_path):
    with pytest.raises(FramesError, match="odom_yaw_deg"):
        read_frames(_csv(tmp_path, "image,t_s,E,N,odom_x,odom_y,odom_z\na.png,0,1,2,0,0,0\n"))
    with pytest.raises(FramesError, match=r"row 2: column 't_s'"):
        read_frames(_csv(tmp_path, "image,t_s,E,N\na.png,zero,1,2\n"))


def test_frames_parse_relative_paths_and_missing_odometry(tmp_path):
    p = _csv(tmp_path, "image,t_s,lat,lon,h,accuracy_m,yaw_deg,odom_x,odom_y,odom_z,odom_yaw_deg,extra\n"
                       "a.png,0,22.3,114.1,5,0,10,1,2,0,30,x\n/abs/b.png,1,22.3,114.1,,8,,,,,,y\n")
    f = read_frames(p)
    assert f[0].image == tmp_path / "a.png" and str(f[1].image) == "/abs/b.png"
    assert f[0].accuracy_m is None and f[1].accuracy_m == 8.0  # 0 = not stated
    assert f[0].odom == (1.0, 2.0, 0.0, 30.0) and f[1].odom is None and f[1].latlon == (22.3, 114.1)


# ----------------------------------------------------------------------------- motion and filter


def test_rotate_cw_and_yaw_offset():
    assert np.allclose(rotate_cw(np.array([0.0, 1.0]), 90.0), [1.0, 0.0])  # north -> east
    d = np.array([10.0, 12.0, 11.0, 200.0, 9.0])  # one outlier
    assert abs(yaw_offset_from_pairs(d + 40.0, np.zeros(5)) - 50.5) < 1.0


def _obs(i, xs, centre, sigma=1.0, peak=0.0):
    pos = np.array([[x, 0.0, 1.5] for x in xs])
    yaw = np.array([0.0])
    ll = -0.5 * ((pos[:, 0] - centre) / sigma) ** 2 + peak
    return FrameObservation(i, pos, yaw, ll[:, None], 1.0, 1.0)


def test_smoother_uses_later_frames():
    """A flat frame between two sharp ones, 1 m steps: the smoother puts it in between."""
    xs = np.arange(-10, 11, 1.0)
    obs = [_obs(0, xs, 0.0, 0.5), _obs(1, xs, 0.0, 1e3), _obs(2, xs, 2.0, 0.5)]
    st = Step(np.array([1.0, 0.0]), 0.4, 0.0, 1.0, "odometry")
    out = forward_backward(obs, [None, st, st], kidnap=1e-3)
    g = out.smoothed[1].sum(axis=1)
    assert abs(float(g @ xs) - 1.0) < 0.1
    assert np.allclose([a.sum() for a in out.filtered], 1.0) and np.isfinite(out.log_evidence)


def test_step_between_models():
    from semvps.track.frames import Frame
    from pathlib import Path

    a = Frame(0, Path("a"), 0.0, (0.0, 0.0), None, None, 10.0, 0, 0, None, (0.0, 0.0, 0.0, 0.0))
    b = Frame(1, Path("b"), 2.0, (0.0, 0.0), None, None, 20.0, 0, 0, None, (0.0, 5.0, 0.0, 3.0))
    s = step_between(a, b, MotionParams(), theta_deg=90.0)
    assert s.source == "odometry" and np.allclose(s.displacement_m, [5.0, 0.0]) and s.yaw_change_deg == 3.0
    w = step_between(a, b, MotionParams(mode="vehicle"), theta_deg=None)
    assert w.source == "imu" and np.allclose(w.displacement_m, 0) and w.sigma_m > 10 and w.yaw_change_deg == 10.0


# ----------------------------------------------------------------------------- real behaviour


@pytest.fixture(scope="module")
def walk():
    city = synthetic.make_city("street", 0)
    loc = semvps.Localizer(city.model)
    rc = RayCaster(dynamic_as_void(city.reality))
    spec = SequenceSpec(n_frames=5, spacing_m=4.0, gnss_bias_sigma_m=3.0, gnss_white_m=1.0, imu_yaw_bias_deg=5.0)
    seq = make_sequence(city, loc.caster, rc, spec, seed=3, camera=SMALL_CAM)
    yield city, loc, seq
    rc.close()
    loc.close()


def _errors(res, seq, which):
    t = np.array([p.position_m[:2] for p in seq.truths])
    e = np.array([getattr(f, which)["position_local_m"][:2] for f in res.frames])
    return np.linalg.norm(e - t, axis=1)


def test_track_smoothing_beats_gnss_and_runs_with_unknown_yaw_offset(walk, tmp_path):
    city, loc, seq = walk
    res = track(loc, seq.frames, queries=seq.queries, config=FAST)
    t = np.array([p.position_m[:2] for p in seq.truths])
    g = np.array([np.asarray(f.position_model[:2]) - city.model.origin_m[:2] for f in seq.frames])
    e_sm, e_gnss = _errors(res, seq, "smoothed"), np.linalg.norm(g - t, axis=1)
    single = np.array([np.hypot(*(np.asarray(f.single.pose.position_m[:2]) - t[i])) for i, f in enumerate(res.frames)])
    # GNSS is only ~1.5 m off in this short walk (bias sigma 3 m): the track must still beat it clearly
    assert e_sm.mean() < 0.75 * e_gnss.mean()
    assert e_sm.mean() <= single.mean()  # the track is not worse than its frames
    odo = res.filter["odometry"]
    # the scale maps odometry metres to world metres: the walk's VIO over-reads by vio_scale (1.03), so the truth is
    # 1 / 1.03 = 0.971.  The fusion's chain carries the scale as a state (prior sd: the motion model's 3 %): over a
    # 16 m walk the frames barely narrow it, and the estimate must hold the truth within 2 of its stated sds
    truth_scale = 1.0 / SequenceSpec().vio_scale
    assert 0 < odo["scale_sd"] <= MotionParamsDefault.odom_scale_sigma + 1e-9, odo
    assert abs(odo["scale"] - truth_scale) <= 2.0 * odo["scale_sd"], odo
    assert odo["used"] and abs(((odo["yaw_offset_deg"] - seq.vio_yaw_offset_deg) + 180) % 360 - 180) < 6.0
    assert res.filter["frames_predicted_region"] >= 2
    # each fused pose's status is the single-photo rule on its own numbers (radius, modes, agreement, yaw accuracy)
    from semvps.uncertainty import status_rule

    for f in res.frames:
        sm = f.smoothed
        assert sm["fused"] in ("kalman", "kalman-without-frame", "single"), sm
        if sm["fused"] != "single":
            want = status_rule(has_candidates=True, valid_pixels=1, disagreement=f.single.disagreement,
                               second_mode_share=sm["second_mode_share"], horizontal_accuracy_m=sm["horizontal_accuracy_m"],
                               second_mode_distance_m=sm["second_mode_distance_m"], yaw_accuracy_deg=sm["yaw_accuracy_deg"],
                               ok_max_yaw_accuracy_deg=semvps.Config().ok_max_yaw_accuracy_deg)
            mode_xy = sm["second_mode_position_local_m"]  # the distance is the fused position's own
            assert (mode_xy is None) == (sm["second_mode_distance_m"] is None)
            if mode_xy is not None:
                assert sm["second_mode_distance_m"] == pytest.approx(
                    math.hypot(mode_xy[0] - sm["position_local_m"][0], mode_xy[1] - sm["position_local_m"][1]))
            assert (f.status, sm["status"]) == (want[0], want[0]), (sm, want)
    js = res.to_json()
    assert js["mode"] == "smoothed" and len(js["frames"]) == 5 and json.dumps(js)
    fr = js["frames"][0]
    assert {"image", "t_s", "pose", "status", "horizontal_accuracy_m", "yaw_accuracy_deg"} <= set(fr)
    assert fr["pose"]["crs"] == "EPSG:2326" and fr["pose"]["lat"] is not None
    # the map's odometry path, aligned by the filter's yaw offset and scale, follows the truth's shape
    from semvps.track.plots import odometry_path, plot_track

    od = odometry_path(res)
    assert od is not None and od.shape == t.shape
    steps_od, steps_t = np.diff(od, axis=0), np.diff(t, axis=0)
    assert np.abs(steps_od - steps_t).max() < 0.25 * np.linalg.norm(steps_t, axis=1).min()
    assert plot_track(tmp_path / "track.png", res, seq.truths).stat().st_size > 10_000


def test_missing_image_is_failed_row_and_rest_runs(walk, tmp_path):
    city, loc, seq = walk
    csv = write_frames_csv(tmp_path / "seq" / "FRAMES.csv", seq)
    (csv.parent / seq.frames[2].image_text).unlink()
    rows = read_frames(csv)
    res = track(loc, rows, SMALL_CAM, palette="ids", config=FAST, online=True)
    js = res.to_json()
    assert js["mode"] == "online"
    assert js["frames"][2]["status"] == "failed" and "not found" in js["frames"][2]["reason"] and js["frames"][2]["pose"] is None
    assert all(js["frames"][i]["pose"] is not None for i in (0, 1, 3, 4))


def test_cli_track_command(walk, tmp_path):
    from typer.testing import CliRunner
    import typer

    city, loc, seq = walk
    app = typer.Typer()
    from semvps.track.cli import track_command

    app.command("track")(track_command)
    app.command("noop")(lambda: None)
    r = CliRunner().invoke(app, ["track", "--model", "synthetic:street:0", "--frames", str(tmp_path / "nope.csv"),
                                 "--camera", "fov_deg=60", "--json", str(tmp_path / "o.json")])
    assert r.exit_code == 2 and "error:" in r.output and "nope.csv" in r.output


def test_semvps_track_end_to_end_with_plots(walk, tmp_path):
    """`semvps track` as a user runs it: FRAMES.csv with id PNGs, smoothed JSON in input order, a map PNG."""
    from typer.testing import CliRunner

    from semvps.cli import app

    city, loc, seq = walk
    csv = write_frames_csv(tmp_path / "seq" / "FRAMES.csv", seq)
    cam = f"fx={SMALL_CAM.fx},fy={SMALL_CAM.fy},cx={SMALL_CAM.cx},cy={SMALL_CAM.cy},width={SMALL_CAM.width},height={SMALL_CAM.height}"
    out = tmp_path / "track.json"
    r = CliRunner().invoke(app, ["track", "--model", "synthetic:street:0", "--frames", str(csv), "--camera", cam, "--palette", "ids",
                                 "--json", str(out), "--plots", str(tmp_path / "plots")])
    assert r.exit_code == 0, r.output
    js = json.loads(out.read_text())
    assert [f["image"] for f in js["frames"]] == [f.image_text for f in seq.frames]
    t = np.array([p.position_m[:2] for p in seq.truths]) + city.model.origin_m[:2]
    e = np.array([f["pose"]["position_model"][:2] for f in js["frames"]]) - t
    g = np.array([np.asarray(f.position_model[:2]) for f in seq.frames]) - t
    assert np.linalg.norm(e, axis=1).mean() < 0.5 * np.linalg.norm(g, axis=1).mean()
    assert (tmp_path / "plots" / "track.png").stat().st_size > 10_000


def test_a_bad_row_is_reported_in_its_place(walk, tmp_path):
    """One unreadable cell fails that frame only (status failed, the reason names row and column)."""
    city, loc, seq = walk
    csv = write_frames_csv(tmp_path / "seq" / "FRAMES.csv", seq)
    lines = csv.read_text().splitlines()
    cells = lines[2].split(",")
    cells[2] = "east"  # row 3 (the 2nd frame): column E
    lines[2] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(FramesError, match="row 3: column 'E' = 'east' is not a number"):
        read_frames(csv)
    rows = read_frames(csv, bad_rows="report")
    assert rows[1].error and not rows[0].error and len(rows) == len(seq.frames)
    res = track(loc, rows, SMALL_CAM, palette="ids", config=FAST, online=True)
    js = res.to_json()
    assert js["frames"][1]["status"] == "failed" and "column 'E'" in js["frames"][1]["reason"]
    assert sum(f["pose"] is not None for f in js["frames"]) == len(seq.frames) - 1


def test_constant_velocity_from_recent_estimates():
    """Least-squares velocity of the last three estimates in the window, speed-clamped."""
    from semvps.track.motion import VELOCITY_WINDOW_S, velocity_from, velocity_point

    walk = [(t, (1.2 * t + 5.0, -0.5 * t)) for t in range(6)]  # 1.2 m/s east, 0.5 m/s south
    assert velocity_from(walk, 5.0) == pytest.approx([1.2, -0.5])
    # only the last three count: a reversal shows at once
    back = walk[:4] + [(4, (1.2 * 2 + 5.0, -1.0)), (5, (1.2 * 1 + 5.0, -0.5))]
    v = velocity_from(back, 5.0)
    assert v[0] == pytest.approx(((1.2 * 1) - (1.2 * 3)) / 2)
    # too few, too close in time, or too old: no velocity
    assert velocity_from(walk[:1], 0.0) is None
    assert velocity_from([(0.0, (0, 0)), (0.1, (1, 0))], 0.1) is None
    assert velocity_from(walk[:2], 1.0 + VELOCITY_WINDOW_S + 0.5) is None
    # a car's speed from a pedestrian: clamped to the pedestrian limit, direction kept
    fast = [(t, (10.0 * t, 0.0)) for t in range(3)]
    assert velocity_from(fast, 2.0, "pedestrian") == pytest.approx([2.0, 0.0])
    assert velocity_from(fast, 2.0, "vehicle") == pytest.approx([10.0, 0.0])
    # an ok answer near the filter's estimate stands in for it; a far or untrusted one does not
    assert velocity_point((0, 0), (1.0, 1.0), "ok") == pytest.approx([1.0, 1.0])
    assert velocity_point((0, 0), (30.0, 0.0), "ok") == pytest.approx([0.0, 0.0])
    assert velocity_point((0, 0), (1.0, 1.0), "low_confidence") == pytest.approx([0.0, 0.0])


def test_step_without_odometry_moves_by_the_velocity():
    from semvps.track.frames import Frame

    def fr(t):
        return Frame(0, None, float(t), (0.0, 0.0), None, None, 10.0, 0.0, 0.0, None, None)

    p = MotionParams()
    s0 = step_between(fr(0), fr(2), p, None)
    s1 = step_between(fr(0), fr(2), p, None, velocity_m_s=(1.5, 0.0))
    assert np.allclose(s0.displacement_m, 0) and s1.displacement_m == pytest.approx([3.0, 0.0])
    assert s1.sigma_m == s0.sigma_m  # the spread stays the speed limit's: a stop is still predicted
