"""Tracking sessions answer like ``semvps track --online``: the same frames' search results, fed
one by one to the service's :class:`OnlineTrack`, give the poses :func:`semvps.track.run.finish`
(online) gives -- the grid estimate snapped to each frame's refined answer, then the continuous
fusion's forward filter -- and on frames whose own answer is ``ok`` the session is no worse than
the frame by more than the frame's stated accuracy (issue 23: tracks never worse than their frames)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import semvps
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.demo import dynamic_as_void
from semvps.render import RayCaster
from semvps.service.sessions import OnlineTrack, measured_bytes
from semvps.track.run import TrackOptions, finish, observe
from semvps.track.sequences import SequenceSpec, make_sequence

SMALL_CAM = Intrinsics(155.0, 155.0, 80.0, 67.0, 160, 134)  # the narrow ~55° camera at 160 px
FAST = semvps.Config(name="test", region="auto", working_width_px=96, pano_res_deg=0.5, escalate=False, top_k=8)
#: GNSS correlation of 1 s at 1 s frames: no variance inflation in either (semvps track inflates by the
#: whole sequence's frame count, which a session cannot know; with 1 s both inflate by 1)
OPT = TrackOptions(gnss_correlation_s=1.0)


@pytest.fixture(scope="module")
def walks():
    city = synthetic.make_city("street", 0)
    loc = semvps.Localizer(city.model)
    rc = RayCaster(dynamic_as_void(city.reality))
    out = {}
    for odo in (True, False):  # without odometry a 1.5 m/s walk (the pedestrian model's constant velocity)
        spec = SequenceSpec(n_frames=6, spacing_m=4.0 if odo else 1.5, gnss_bias_sigma_m=3.0, gnss_white_m=1.0,
                            imu_yaw_bias_deg=5.0, with_odometry=odo)
        seq = make_sequence(city, loc.caster, rc, spec, seed=3, camera=SMALL_CAM)
        state = observe(loc, seq.frames, queries=seq.queries, config=FAST, options=OPT)
        gnss = {o.frame_index: o.extras["gnss_xy"] for o in state.obs}
        res = finish(state, OPT, online=True)
        out[odo] = (city, seq, res, gnss)
    yield out
    rc.close()
    loc.close()


def _replay(seq, res, gnss, window: int = 20):
    tr = OnlineTrack(window=window, gnss_correlation_s=OPT.gnss_correlation_s)
    answers = []
    for f, fo in zip(seq.frames, res.frames):
        assert fo.single is not None, "every frame of the walk was searched"
        answers.append(tr.update(fo.single, f.t_s, odometry=f.odom, yaw_deg=f.yaw_deg, gnss_xy=gnss[f.index],
                                 gnss_accuracy_m=f.accuracy_m, ok_max_accuracy_m=FAST.ok_max_accuracy_m))
    return tr, answers


@pytest.mark.parametrize("odometry", [True, False], ids=["odometry", "constant-velocity"])
def test_a_session_answers_as_semvps_track_online(walks, odometry):
    city, seq, res, gnss = walks[odometry]
    tr, answers = _replay(seq, res, gnss)
    fused = 0
    for i, (a, fo) in enumerate(zip(answers, res.frames)):
        want = fo.online
        # the GNSS the run used is the frame's own fix in the local frame
        g = np.asarray(seq.frames[i].position_model[:2]) - city.model.origin_m[:2]
        assert np.allclose(gnss[i], g, atol=1e-6)
        assert a["from"] == "filter" and a["restart"] is None and fo.online["fused"] != "kalman-unobserved"
        assert np.abs(np.subtract(a["position_local_m"], want["position_local_m"])).max() <= 1e-9, (i, a, want)
        assert abs(a["yaw_deg"] - want["yaw_deg"]) <= 1e-9
        assert abs(a["horizontal_accuracy_m"] - want["horizontal_accuracy_m"]) <= 1e-9
        assert (a["status"], a["fused"], a["refined"]) == (want["status"], want["fused"], want["refined"]), (i, a, want)
        fused += a["fused"] == "kalman"
    assert fused >= 3  # the fusion, not a fallback, made most answers


_PULLED = pytest.mark.xfail(strict=True, reason="semvps track --online itself (the shared rule) puts frame 5 of this "
                            "walk 2.0 m off although its own ok answer is 0.2 m off (0.63 m stated): the constant-velocity "
                            "chain outweighs a frame whose vision measurement is flat along the street (track/fuse.py)")


@pytest.mark.parametrize("odometry", [True, pytest.param(False, marks=_PULLED)], ids=["odometry", "constant-velocity"])
def test_a_session_is_not_worse_than_its_good_frames(walks, odometry):
    city, seq, res, gnss = walks[odometry]
    _, answers = _replay(seq, res, gnss)
    truth = np.array([p.position_m[:2] for p in seq.truths])
    n_ok = 0
    for i, (a, fo) in enumerate(zip(answers, res.frames)):
        own = fo.single
        if own.status != "ok":
            continue
        n_ok += 1
        e_session = math.hypot(*(np.asarray(a["position_local_m"][:2]) - truth[i]))
        e_frame = math.hypot(*(np.asarray(own.pose.position_m[:2]) - truth[i]))
        # no worse than a good frame by more than the frame's own stated accuracy
        assert e_session <= e_frame + own.uncertainty.horizontal_accuracy_m, (i, e_session, e_frame, a["fused"])
    assert n_ok >= 3  # the bound was tested on real frames


def test_a_short_window_keeps_memory_bounded_and_counted(walks):
    city, seq, res, gnss = walks[True]
    tr, answers = _replay(seq, res, gnss, window=3)
    assert len(tr._chain) == 3 and sum(k.obs is not None for k in tr.frames) == 3
    # the first `window` frames are the full run's (the chain starts where semvps track's does)
    for a, fo in zip(answers[:3], res.frames[:3]):
        assert np.abs(np.subtract(a["position_local_m"], fo.online["position_local_m"])).max() <= 1e-9
    truth = np.array([p.position_m[:2] for p in seq.truths])
    err = [math.hypot(*(np.asarray(a["position_local_m"][:2]) - truth[i])) for i, a in enumerate(answers)]
    full = [math.hypot(*(np.asarray(fo.online["position_local_m"][:2]) - truth[i])) for i, fo in enumerate(res.frames)]
    assert max(err) < 2.0 and np.mean(err) <= np.mean(full) + 0.25, (err, full)
    # the filter's state (alpha over the last grid, that grid, the fused chain) is in memory_bytes
    state = measured_bytes([tr._alpha, tr._last_obs_full, tr._chain, tr._pairs])
    assert state > tr._alpha.nbytes and tr.state_bytes == state
    assert tr.nbytes() == sum(k.nbytes for k in tr.frames) + tr.smoother_bytes + state
    need = tr.smoother_work_bytes()
    rows = tr.track()
    assert tr.smoother_bytes <= need
    assert [r["smoothed"]["from"] for r in rows[-3:]] == ["smoother"] * 3
    e_sm = [math.hypot(*(np.asarray(r["smoothed"]["position_local_m"][:2]) - truth[i])) for i, r in enumerate(rows)]
    assert max(e_sm) < 1.5, e_sm


def test_the_redis_state_carries_the_fused_chain(walks):
    """A replica that decodes the session's state continues the fused filter bit for bit."""
    pytest.importorskip("redis")
    from semvps.service.session_store import decode_state, encode_state

    city, seq, res, gnss = walks[True]
    n = len(seq.frames)
    a_ref, b_ref = _replay(seq, res, gnss)[1], OnlineTrack(gnss_correlation_s=OPT.gnss_correlation_s)
    got = []
    for f, fo in zip(seq.frames, res.frames):
        b_ref = decode_state(encode_state(b_ref))
        got.append(b_ref.update(fo.single, f.t_s, odometry=f.odom, yaw_deg=f.yaw_deg, gnss_xy=gnss[f.index],
                                gnss_accuracy_m=f.accuracy_m, ok_max_accuracy_m=FAST.ok_max_accuracy_m))
    assert len(got) == n
    for a, b in zip(a_ref, got):
        assert a["position_local_m"] == b["position_local_m"] and a["status"] == b["status"]


def test_a_session_status_reads_the_yaw_bound_it_was_given(walks):
    """The session's status is the single photo's rule, yaw accuracy included: under a yaw bound no
    grid can meet (0.001°) no answer is ``ok`` and each names the yaw; the bound given with the first
    frame holds for the later ones (the route passes the search config's with every frame)."""
    city, seq, res, gnss = walks[True]
    tr = OnlineTrack(gnss_correlation_s=OPT.gnss_correlation_s)
    answers = []
    for n, (f, fo) in enumerate(zip(seq.frames, res.frames)):
        bound = {"ok_max_yaw_accuracy_deg": 1e-3} if n == 0 else {}
        answers.append(tr.update(fo.single, f.t_s, odometry=f.odom, yaw_deg=f.yaw_deg, gnss_xy=gnss[f.index],
                                 gnss_accuracy_m=f.accuracy_m, ok_max_accuracy_m=FAST.ok_max_accuracy_m, **bound))
    fused = [a for a in answers if a.get("fused") in ("kalman", "kalman-without-frame")]
    assert len(fused) >= 3
    for a in fused:
        assert a["status"] == "low_confidence" and "yaw accuracy" in a["reason"] and "above 0.001°" in a["reason"], a
    assert all(a["status"] != "ok" for a in answers if a.get("fused") != "single")
    for k in tr.track():
        if k["smoothed"].get("fused") in ("kalman", "kalman-without-frame"):
            assert k["smoothed"]["status"] == "low_confidence" and "yaw accuracy" in k["smoothed"]["reason"]
    # the default bound (15°) leaves the same walk's fused answers as semvps track --online gives them
    _, plain = _replay(seq, res, gnss)
    assert [a["status"] for a in plain] == [fo.online["status"] for fo in res.frames]
