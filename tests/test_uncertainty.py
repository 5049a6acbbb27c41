"""Posterior, 68 % radius, yaw accuracy and status rule (semvps.uncertainty) against simulated posteriors."""

import json
import math

import numpy as np
import pytest

from semvps import uncertainty as unc


def _grid(n: int = 20, spacing: float = 1.0):
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    return ij, ij * spacing


def test_r68_of_2d_gaussian():
    assert unc.R68_PER_SIGMA == pytest.approx(1.5096, abs=1e-4)
    assert unc.sigma_from_accuracy(3.0191) == pytest.approx(2.0, abs=1e-3)
    with pytest.raises(ValueError):
        unc.sigma_from_accuracy(0.0)


def test_68_radius_covers_the_truth_68_percent_of_the_time():
    """Gaussian likelihood field with known sigma around a noisy observation of the truth:
    the flat-prior posterior's 68 % radius around the argmax holds the truth ~68 % of the time."""
    rng = np.random.default_rng(1)
    ij, pos = _grid(20)
    sigma = 3.0
    inside = []
    for _ in range(200):  # a fixed sample (seeded): 200 keeps it fast; the 68 % radius itself is pinned analytically below
        truth = rng.uniform(-3, 3, 2)
        c = truth + rng.normal(0, sigma, 2)
        lik = np.exp(-((pos - c) ** 2).sum(axis=1) / (2 * sigma**2))[:, None]
        post = unc.posterior(lik, pos, [0.0], temperature=1.0, grid_ij=ij, spacing_m=1.0)
        est = pos[int(np.argmax(post.position_weights))]
        r = unc.radius_containing(post, est)
        inside.append(np.hypot(*(truth - est)) <= r)
    cov = float(np.mean(inside))
    assert 0.60 <= cov <= 0.76, cov


def test_single_cell_posterior_radius_is_about_half_a_step():
    ij, pos = _grid(3, spacing=2.0)
    lik = np.full((len(pos), 1), 1e-300)
    lik[len(pos) // 2] = 1.0
    post = unc.posterior(lik, pos, [0.0], temperature=1.0, grid_ij=ij, spacing_m=2.0)
    r = unc.radius_containing(post, [0.0, 0.0])
    assert 0.3 * 2.0 < r < 0.7 * 2.0


def test_temperature_sharpens_and_prior_pulls():
    ij, pos = _grid(10)
    lik = np.exp(-((pos - [3.0, 0.0]) ** 2).sum(axis=1) / (2 * 4.0**2))[:, None]
    r1 = unc.radius_containing(unc.posterior(lik, pos, [0.0], temperature=1.0, grid_ij=ij), [3.0, 0.0])
    r4 = unc.radius_containing(unc.posterior(lik, pos, [0.0], temperature=4.0, grid_ij=ij), [3.0, 0.0])
    assert r4 < r1
    flat = unc.posterior(lik, pos, [0.0], temperature=1.0, grid_ij=ij)
    pulled = unc.posterior(lik, pos, [0.0], temperature=1.0, grid_ij=ij, prior_xy_m=[-3.0, 0.0], prior_sigma_m=4.0)
    assert pulled.mean_m()[0] < flat.mean_m()[0]
    # Gaussian x Gaussian: posterior mean half-way (equal sigmas), up to the grid's truncation
    assert pulled.mean_m()[0] == pytest.approx(0.0, abs=0.2)
    cov = flat.covariance_m2()
    assert cov[0, 0] == pytest.approx(16.0 + 1 / 12, rel=0.2)


def test_yaw_accuracy_is_the_circular_std():
    ij, pos = _grid(2)
    yaws = np.arange(-30.0, 31.0, 1.0)
    lik = np.exp(-((yaws - 4.0) ** 2) / (2 * 5.0**2))[None, :].repeat(len(pos), axis=0)
    post = unc.posterior(lik, pos, yaws, temperature=1.0, grid_ij=ij)
    u = unc.estimate_uncertainty(post, [0.0, 0.0])
    assert u.yaw_accuracy_deg == pytest.approx(math.hypot(5.0, 1 / math.sqrt(12)), rel=0.05)
    assert unc.circular_std_deg([10.0, 10.0], [1.0, 1.0]) == pytest.approx(0.0, abs=1e-6)
    # wraps around +-180
    assert unc.circular_std_deg([179.0, -179.0], [1.0, 1.0]) == pytest.approx(1.0, abs=0.01)


def test_status_rule_multimodal_disagreement_failed():
    ij, pos = _grid(10)
    one = np.exp(-((pos - [0.0, 0.0]) ** 2).sum(axis=1) / 2.0)
    two = one + np.exp(-((pos - [8.0, 0.0]) ** 2).sum(axis=1) / 2.0)
    u1 = unc.estimate_uncertainty(unc.posterior(one[:, None], pos, [0.0], temperature=1.0, grid_ij=ij), [0, 0], disagreement=0.05)
    u2 = unc.estimate_uncertainty(unc.posterior(two[:, None], pos, [0.0], temperature=1.0, grid_ij=ij), [0, 0], disagreement=0.05)
    assert u1.status == "ok" and u1.second_mode_share < 0.01
    assert u2.status == "low_confidence" and "multi-modal" in u2.reason
    assert u2.second_mode_offset_m == pytest.approx([8.0, 0.0])
    u3 = unc.estimate_uncertainty(unc.posterior(one[:, None], pos, [0.0], temperature=1.0, grid_ij=ij), [0, 0], disagreement=0.4)
    assert u3.status == "low_confidence" and "disagrees" in u3.reason
    assert unc.status_rule(has_candidates=False, valid_pixels=10, disagreement=0.0, second_mode_share=0.0)[0] == "failed"
    assert unc.status_rule(has_candidates=True, valid_pixels=0, disagreement=0.0, second_mode_share=0.0)[0] == "failed"
    js = u2.to_json()
    assert set(js) >= {"horizontal_accuracy_m", "yaw_accuracy_deg", "posterior", "status", "reason"}
    json.dumps(js)


def test_posterior_input_checks():
    ij, pos = _grid(1)
    with pytest.raises(ValueError):
        unc.posterior(np.ones((len(pos) + 1, 1)), pos, [0.0])
    with pytest.raises(ValueError):
        unc.posterior(np.ones((len(pos), 1)), pos, [0.0], temperature=0.0)
    # all-zero likelihood: uniform, not NaN
    post = unc.posterior(np.zeros((len(pos), 2)), pos, [0.0, 1.0])
    assert np.allclose(post.weights, 1.0 / post.weights.size)


def test_load_temperature(tmp_path):
    p = tmp_path / "params.json"
    p.write_text(json.dumps({"posterior_temperature": 7.5}))
    assert unc.load_temperature(p) == 7.5
    p.write_text(json.dumps({}))
    assert unc.load_temperature(p) is None
    p.write_text(json.dumps({"posterior_temperature": -1}))
    with pytest.raises(ValueError):
        unc.load_temperature(p)


# ----------------------------------------------------------------------------- what an app trusts, pinned
# Each rule an app reads (the status, the 68 % radius) is checked just below and just above its value, so
# that moving a threshold (0.25 -> 0.35), changing a '>' into '>=' or computing another quantile fails here.


def _gaussian_posterior(sigma_m: float, *, spacing_m: float = 0.25, half_width_m: float | None = None,
                        temperature: float = 1.0, lik_sigma_m: float | None = None, **kw):
    """A flat-prior posterior whose position marginal is a sampled circular Gaussian of ``sigma_m``
    (the likelihood ``exp(-d²/2 s²)`` with ``s = lik_sigma_m``, tempered by ``temperature``)."""
    h = half_width_m or 6.0 * sigma_m
    n = int(round(h / spacing_m))
    ij, pos = _grid(n, spacing_m)
    s = lik_sigma_m or sigma_m
    lik = np.exp(-(pos**2).sum(axis=1) / (2 * s**2))[:, None]
    return unc.posterior(lik, pos, [0.0], temperature=temperature, grid_ij=ij, spacing_m=spacing_m, **kw)


@pytest.mark.parametrize("sigma_m", [1.0, 3.0])
def test_68_radius_of_an_analytic_gaussian_to_2_percent(sigma_m):
    """A circular Gaussian of per-axis sigma holds 68 % of its mass within sqrt(-2 ln 0.32) sigma =
    1.5096 sigma (Rayleigh).  On a 0.25 m grid the cell spreading adds 0.25²/12 m² per axis (< 0.1 %).
    2 % separates it from the neighbouring quantiles: the 65 % radius is 3.3 % smaller, the 70 % radius
    3.0 % larger, the 75 % radius 10 % larger, the mean distance (1.2533 sigma) 17 % smaller."""
    post = _gaussian_posterior(sigma_m)
    expected = unc.R68_PER_SIGMA * math.sqrt(sigma_m**2 + 0.25**2 / 12)
    assert unc.radius_containing(post, [0.0, 0.0]) == pytest.approx(expected, rel=0.02)
    for p in (0.5, 0.9):  # the mass argument is honoured: other quantiles of the same Rayleigh law
        assert unc.radius_containing(post, [0.0, 0.0], mass=p) == pytest.approx(
            sigma_m * math.sqrt(-2 * math.log(1 - p)), rel=0.02)
    u = unc.estimate_uncertainty(post, [0.0, 0.0], disagreement=0.0)
    assert u.horizontal_accuracy_m == pytest.approx(expected, rel=0.02)


def test_68_radius_follows_the_temperature_and_the_prior():
    """Tempering a Gaussian likelihood of sigma s by beta gives sigma s / sqrt(beta); a Gaussian GNSS prior
    of sigma p on the same centre combines as 1 / sigma² = beta / s² + 1 / p²."""
    tempered = _gaussian_posterior(3.0, lik_sigma_m=6.0, temperature=4.0)
    assert unc.radius_containing(tempered, [0, 0]) == pytest.approx(unc.R68_PER_SIGMA * 3.0, rel=0.02)
    s, p = 4.0, 3.0
    combined = 1 / math.sqrt(1 / s**2 + 1 / p**2)  # 2.4 m
    post = _gaussian_posterior(combined, half_width_m=20.0, lik_sigma_m=s, prior_xy_m=[0.0, 0.0], prior_sigma_m=p)
    assert unc.radius_containing(post, [0, 0]) == pytest.approx(unc.R68_PER_SIGMA * combined, rel=0.02)
    # the stated accuracy -> sigma conversion the search uses for the prior (68 % radius / 1.5096)
    assert unc.sigma_from_accuracy(unc.R68_PER_SIGMA * p) == pytest.approx(p, rel=1e-12)


def test_68_radius_is_measured_around_the_reported_position():
    """Around a point 2 sigma off the centre the radius holding 68 % is larger (the truth is not where the
    mass is): for sigma 1 the 68 % radius around (2, 0) is the 68 % quantile of a Rice law (|X - c|² / sigma²
    is non-central chi² with 2 degrees of freedom and non-centrality |c|² / sigma² = 4): 2.69 m, not 1.51 m."""
    from scipy.stats import ncx2

    post = _gaussian_posterior(1.0)
    assert unc.radius_containing(post, [2.0, 0.0]) == pytest.approx(math.sqrt(ncx2.ppf(0.68, 2, 4.0)), rel=0.02)


def _status(**kw):
    base = dict(has_candidates=True, valid_pixels=100, disagreement=0.1, second_mode_share=0.0, horizontal_accuracy_m=1.0)
    return unc.status_rule(**(base | kw))


def test_status_thresholds_are_the_documented_values():
    assert unc.DISAGREEMENT_THRESHOLD == 0.25 and unc.MULTIMODAL_SHARE == 0.2 and unc.MODE_SEPARATION_STEPS == 3
    assert unc.OK_MAX_ACCURACY_M == 5.0
    import semvps

    assert semvps.Config().ok_max_accuracy_m == unc.OK_MAX_ACCURACY_M  # the default an app gets


@pytest.mark.parametrize("value,status", [(0.24, "ok"), (0.25, "ok"), (0.26, "low_confidence"), (0.34, "low_confidence")])
def test_disagreement_threshold_at_its_value(value, status):
    s, reason = _status(disagreement=value)
    assert s == status, reason
    assert ("disagrees" in reason) == (status != "ok")


@pytest.mark.parametrize("value,status", [(0.19, "ok"), (0.2, "ok"), (0.21, "low_confidence"), (0.34, "low_confidence")])
def test_multimodal_share_at_its_value(value, status):
    s, reason = _status(second_mode_share=value)
    assert s == status, reason
    assert ("multi-modal" in reason) == (status != "ok")


@pytest.mark.parametrize("value,status", [(4.9, "ok"), (5.0, "ok"), (5.1, "low_confidence"), (float("nan"), "low_confidence")])
def test_ok_needs_the_68_radius_within_5_m(value, status):
    s, reason = _status(horizontal_accuracy_m=value)
    assert s == status, reason
    assert ("68 % radius" in reason) == (status != "ok")


def test_status_rule_overrides_and_failures():
    assert _status(disagreement=0.3, disagreement_threshold=0.35)[0] == "ok"
    assert _status(second_mode_share=0.3, multimodal_share=0.35)[0] == "ok"
    assert _status(horizontal_accuracy_m=8.0, ok_max_accuracy_m=10.0)[0] == "ok"
    assert _status(horizontal_accuracy_m=80.0, ok_max_accuracy_m=None)[0] == "ok"
    assert _status(disagreement=None, second_mode_share=None, horizontal_accuracy_m=None) == ("ok", "")
    s, reason = _status(disagreement=0.3, second_mode_share=0.3, horizontal_accuracy_m=6.0)
    assert s == "low_confidence" and reason.count(";") == 2  # every reason, not only the first
    assert _status(has_candidates=False)[0] == "failed" and "no candidate" in _status(has_candidates=False)[1]
    assert _status(valid_pixels=0) == ("failed", "query has no labelled pixels")
    assert _status(valid_pixels=1)[0] == "ok"


def _two_peaks(share2: float, offset_steps: int, n: int = 8):
    """Position weights with all the mass on two grid cells: (0, 0) and (offset, 0) holding ``share2``."""
    ij, pos = _grid(n)
    lik = np.full(len(pos), 1e-300)
    lik[np.flatnonzero((ij == [0, 0]).all(axis=1))[0]] = 1.0 - share2
    lik[np.flatnonzero((ij == [offset_steps, 0]).all(axis=1))[0]] = share2
    return unc.posterior(lik[:, None], pos, [0.0], temperature=1.0, grid_ij=ij, spacing_m=1.0)


@pytest.mark.parametrize("share2,status", [(0.19, "ok"), (0.21, "low_confidence")])
def test_second_mode_share_threshold_through_the_posterior(share2, status):
    """The share is the mass within one grid step of the second maximum: here exactly ``share2``."""
    u = unc.estimate_uncertainty(_two_peaks(share2, 4), [0.0, 0.0], disagreement=0.0)
    assert u.second_mode_share == pytest.approx(share2, abs=1e-9)
    assert u.second_mode_offset_m == pytest.approx([4.0, 0.0])
    assert u.status == status, u.reason
    assert u.map_share == pytest.approx(1 - share2, abs=1e-9)


@pytest.mark.parametrize("steps,counted", [(3, False), (4, True)])
def test_second_mode_must_lie_more_than_3_steps_away(steps, counted):
    u = unc.estimate_uncertainty(_two_peaks(0.4, steps), [0.0, 0.0], disagreement=0.0)
    assert (u.second_mode_share > 0.2) == counted
    assert u.status == ("low_confidence" if counted else "ok"), u.reason
    sm = unc.second_mode(_two_peaks(0.4, steps), separation_steps=steps - 1)
    assert sm["share"] == pytest.approx(0.4) and sm["offset_m"] == pytest.approx([float(steps), 0.0])


@pytest.mark.parametrize("d,status", [(0.24, "ok"), (0.26, "low_confidence")])
def test_disagreement_threshold_through_estimate_uncertainty(d, status):
    u = unc.estimate_uncertainty(_gaussian_posterior(1.0), [0.0, 0.0], disagreement=d)
    assert u.status == status and u.disagreement == d


@pytest.mark.parametrize("sigma_m,status", [(3.2, "ok"), (3.4, "low_confidence")])
def test_68_radius_threshold_through_estimate_uncertainty(sigma_m, status):
    """sigma 3.2 m -> 68 % radius 4.83 m (ok); 3.4 m -> 5.13 m (above the 5 m an app trusts)."""
    u = unc.estimate_uncertainty(_gaussian_posterior(sigma_m, spacing_m=0.5), [0.0, 0.0], disagreement=0.0)
    assert u.horizontal_accuracy_m == pytest.approx(unc.R68_PER_SIGMA * sigma_m, rel=0.02)
    assert u.status == status, u.reason
    assert unc.estimate_uncertainty(_gaussian_posterior(sigma_m, spacing_m=0.5), [0.0, 0.0], disagreement=0.0,
                                    ok_max_accuracy_m=None).status == "ok"
