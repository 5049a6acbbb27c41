"""The search region from the prior's stated accuracy (issue: search where the phone can be)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import semvps
from semvps.camera import Intrinsics
from semvps.frames import Pose
from semvps.search import region as rg
from semvps.search.candidates import SearchPreset, free_space, ground_below


def test_radius_holds_99_percent_of_an_honest_gaussian():
    # A is the 68 % radius of a circular 2-D Gaussian: A = sigma * sqrt(-2 ln 0.32)
    for a in (6.0, 12.0, 30.0):
        r, capped, raw = rg.radius_from_accuracy_m(a)
        sigma = a / math.sqrt(-2 * math.log(0.32))
        assert 1 - math.exp(-(r**2) / (2 * sigma**2)) == pytest.approx(0.99, abs=1e-9)
        assert r == pytest.approx(2.0104 * a, rel=1e-4) and not capped and raw == r
    assert rg.radius_from_accuracy_m(2.0)[0] == 10.0  # floor
    r, capped, raw = rg.radius_from_accuracy_m(100.0)
    assert r == 150.0 and capped and raw == pytest.approx(201.04, abs=0.01)


def test_monte_carlo_coverage_of_the_region():
    rng = np.random.default_rng(0)
    a = 20.0
    sigma = a / math.sqrt(-2 * math.log(0.32))
    err = np.hypot(*rng.normal(0, sigma, (2, 200_000)))
    assert np.mean(err <= a) == pytest.approx(0.68, abs=0.005)
    assert np.mean(err <= rg.radius_from_accuracy_m(a)[0]) == pytest.approx(0.99, abs=0.002)


def test_yaw_range_and_defaults():
    assert rg.region_from_accuracy(None, None).radius_m == 40.0
    assert rg.region_from_accuracy(None, None).yaw_range_deg == 30.0
    assert rg.region_from_accuracy(None, 20.0).yaw_range_deg == 60.0
    assert rg.region_from_accuracy(None, 90.0).yaw_range_deg == 180.0
    assert rg.region_from_accuracy(10.0, 5.0, compass_free=True).compass_free


@pytest.mark.parametrize("bad", [0.0, -3.0, float("nan"), float("inf"), 20_000.0])
def test_absurd_accuracy_is_an_error_naming_the_parameter(bad):
    with pytest.raises(ValueError, match="accuracy_m"):
        semvps.Prior(position_model=(0.0, 0.0), yaw_deg=0.0, accuracy_m=bad)


@pytest.mark.parametrize("r,expected", [(10.05, 20.05), (16.0, 26.0), (17.0, 27.2), (20.0, 32.0), (50.0, 80.0),
                                         (93.0, 148.8), (94.0, 150.0), (120.0, 150.0), (150.0, 150.0)])
def test_escalated_ring_is_1_6_times_at_least_10_m_more_at_most_150(r, expected):
    """The next ring: max(1.6 r, r + 10 m), capped at 150 m (the README's sentence, below); yaw: the full circle."""
    reg = rg.Region(r, 12.0, "stated accuracy")
    e = rg.escalated(reg)
    assert e.radius_m == pytest.approx(expected, abs=1e-6)
    assert e.yaw_range_deg == 180.0 and e.compass_free
    assert e.capped == (expected >= 150.0)
    assert e.source.startswith("stated accuracy; escalated to") and f"{expected:g} m" in e.source
    assert rg.escalated(e).radius_m == min(150.0, max(1.6 * e.radius_m, e.radius_m + 10.0))


def test_escalated_keeps_what_the_first_region_said():
    capped = rg.region_from_accuracy(100.0, 5.0)
    e = rg.escalated(capped)
    assert capped.capped and e.capped and e.uncapped_radius_m == pytest.approx(201.04, abs=0.01) and e.radius_m == 150.0
    assert rg.escalated(rg.Region(10.0, 30.0, "x"), factor=3.0).radius_m == 30.0
    js = e.to_json()
    assert js == {"radius_m": 150.0, "yaw_range_deg": 180.0, "source": e.source, "capped": True,
                  "uncapped_radius_m": e.uncapped_radius_m, "compass_free": True}


def test_readme_states_the_escalated_radius_the_code_uses():
    """The README's sentence gives the factor, the minimum step and the cap; the code must apply those numbers."""
    import re
    from pathlib import Path

    text = " ".join((Path(__file__).resolve().parents[1] / "README.md").read_text().split())
    m = re.search(r"next ring \((\d+(?:\.\d+)?)x the radius and at least (\d+) m more, at most (\d+) m\)", text)
    assert m, "README: the escalation sentence ('next ring (1.6x the radius and at least 10 m more, at most 150 m)') is gone"
    factor, step, cap = (float(v) for v in m.groups())
    assert (factor, step, cap) == (rg.ESCALATION_FACTOR, rg.ESCALATION_MIN_STEP_M, rg.MAX_RADIUS_M)
    for r in (10.05, 12.0, 20.0, 40.0, 100.0, 150.0):
        assert rg.escalated(rg.Region(r, 30.0, "")).radius_m == pytest.approx(min(cap, max(factor * r, r + step)))
    # the README's own example: the floor disc of a 5 m accuracy escalates to 20.05 m, not 16.08 m
    assert rg.escalated(rg.region_from_accuracy(5.0, 5.0)).radius_m == pytest.approx(20.05, abs=0.01)


def test_region_clamps_and_reports_its_source():
    r = rg.region_from_accuracy(4.0, 2.0)
    assert (r.radius_m, r.yaw_range_deg, r.capped) == (10.0, 6.0, False)
    assert r.uncapped_radius_m == pytest.approx(8.04, abs=0.01)
    assert r.source == "horizontal: 2.01 x stated 4.0 m; yaw: 3 x stated 2.0°"
    assert rg.region_from_accuracy(None, None).source == "horizontal: paper default 40 m; yaw: paper default ±30°"
    assert "no compass" in rg.region_from_accuracy(5.0, None, compass_free=True).source
    assert rg.radius_from_accuracy_m(150.0 / rg.RADIUS_99_PER_68) == (pytest.approx(150.0), False, pytest.approx(150.0))
    assert rg.radius_from_accuracy_m(10.0 / rg.RADIUS_99_PER_68)[0] == pytest.approx(10.0)
    assert rg.yaw_range_from_accuracy_deg(60.0) == 180.0 and rg.yaw_range_from_accuracy_deg(59.0) == 177.0
    assert rg.region_from_accuracy(None, 1e5).yaw_range_deg == 180.0


def test_region_errors_name_the_callers_parameter_and_unit():
    names = ("Prior.accuracy_m", "Prior.yaw_accuracy_deg")
    with pytest.raises(rg.RegionError) as e:
        rg.region_from_accuracy(-1.0, 5.0, names=names)
    assert str(e.value) == "Prior.accuracy_m must be a finite number > 0 m, got -1.0"
    with pytest.raises(rg.RegionError) as e:
        rg.region_from_accuracy(5.0, -2.0, names=names)
    assert str(e.value) == "Prior.yaw_accuracy_deg must be a finite number > 0 deg, got -2.0"
    with pytest.raises(rg.RegionError) as e:
        rg.region_from_accuracy(20_000.0, None, names=names)
    assert str(e.value) == "Prior.accuracy_m = 20000 m is absurd (more than 10000 m)"
    with pytest.raises(rg.RegionError) as e:
        rg.region_from_accuracy(None, 1e6 + 0.5, names=names)
    assert str(e.value) == "Prior.yaw_accuracy_deg = 1e+06 deg is absurd (more than 1e+06 deg)"
    assert rg.region_from_accuracy(None, 1e6).yaw_range_deg == 180.0  # the largest accepted


def test_defaults_and_compass_free_are_exact():
    d = rg.region_from_accuracy(None, None)
    assert (d.radius_m, d.yaw_range_deg, d.capped, d.uncapped_radius_m) == (40.0, 30.0, False, None)
    free = rg.region_from_accuracy(12.0, 5.0, compass_free=True)
    assert free.yaw_range_deg == 180.0 and free.source == "horizontal: 2.01 x stated 12.0 m; yaw: no compass"


@pytest.mark.parametrize("value,ok", [(None, True), (0.5, True), (5, True), ("7.5", True), (10_000.0, True), (10_000.5, False),
                                      ("abc", False), (0.0, False), (-1.0, False), (float("nan"), False)])
def test_check_accuracy_bounds(value, ok):
    if ok:
        v = rg.check_accuracy(value, "accuracy_m", max_value=rg.MAX_ACCURACY_M, unit="m")
        assert v is None if value is None else v == float(value)
    else:
        with pytest.raises(rg.RegionError, match="accuracy_m"):
            rg.check_accuracy(value, "accuracy_m", max_value=rg.MAX_ACCURACY_M, unit="m")


@pytest.fixture(scope="module")
def street():
    from semvps.citymodel import synthetic

    city = synthetic.make_city("street", 0)
    loc = semvps.Localizer(city.model)
    yield city, loc
    loc.close()


K = Intrinsics.from_fov(120.0, 320, 240)


def _truth(city, loc, seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    xy = np.asarray(city.sample_street_position(rng, margin_m=2.0), float)
    zg, _ = ground_below(loc.caster, xy[None])
    return Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), float(rng.uniform(-180, 180)), 0.0, 0.0)


def _prior(loc, xy, yaw, **kw):
    pm = loc.scene.to_model(np.array([xy[0], xy[1], 0.0]))
    return semvps.Prior(position_model=(float(pm[0]), float(pm[1])), yaw_deg=yaw, **kw)


def _free_offset(loc, truth, dist_m):
    """A prior position ``dist_m`` from the truth (any direction with a free street point)."""
    for a in np.linspace(0, 2 * np.pi, 72, endpoint=False):
        xy = np.array(truth.position_m[:2]) + dist_m * np.array([np.sin(a), np.cos(a)])
        zg, ok = ground_below(loc.caster, xy[None])
        if ok[0] and free_space(loc.caster, np.array([[xy[0], xy[1], zg[0] + 1.5]]))[0]:
            return xy
    raise AssertionError("no free prior position")


def test_compass_free_finds_a_query_whose_yaw_is_unknown(street):
    city, loc = street
    truth = _truth(city, loc, 3)
    q = loc.caster.perspective(truth, K).labels
    res = loc.localize((q, K), _prior(loc, truth.position_m[:2], None, accuracy_m=3.0),
                       semvps.CONFIGS["auto"].with_(escalate=False, working_width_px=None))
    rep = res.search_report.to_json()
    assert rep["region"]["yaw_range_deg"] == 180.0
    assert math.hypot(*(np.array(res.pose.position_m[:2]) - truth.position_m[:2])) < 1.0
    assert abs((res.pose.yaw_deg - truth.yaw_deg + 180) % 360 - 180) < 2.0


def test_prior_inside_a_building_is_searched_around(street):
    """A prior inside a building is normal in a canyon; only a region with no free position is an error."""
    city, loc = street
    lo, hi = loc.scene.bounds_m()
    g = np.stack(np.meshgrid(np.linspace(lo[0] + 30, hi[0] - 30, 40), np.linspace(lo[1] + 30, hi[1] - 30, 40)), -1).reshape(-1, 2)
    zg, ok = ground_below(loc.caster, g)
    inside = ~free_space(loc.caster, np.column_stack([g, zg + 1.5]))
    xy = g[np.flatnonzero(inside & ok)[0]]
    q = np.zeros((K.height, K.width), np.uint8)
    q[K.height // 2:] = 1
    tiny = SearchPreset("one-node", 0.5, 1.0, 0.0, 1.0)
    with pytest.raises(semvps.LocalizeError, match=r"no free camera position within 0.5 m of the prior \(1 grid nodes at 1 m"):
        loc.localize((q, K), _prior(loc, xy, 0.0), semvps.Config(name="x", region=tiny, escalate=False))
    res = loc.localize((q, K), _prior(loc, xy, 0.0, accuracy_m=8.0, yaw_accuracy_deg=5.0),
                       semvps.CONFIGS["auto"].with_(escalate=False, refine=False))
    assert res.candidates_evaluated > 0
