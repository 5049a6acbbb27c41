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
    u = unc.estimate_uncertainty(_two_peaks(share2, 6), [0.0, 0.0], disagreement=0.0, ok_max_accuracy_m=None)
    assert u.second_mode_share == pytest.approx(share2, abs=1e-9)
    assert u.second_mode_offset_m == pytest.approx([6.0, 0.0])
    assert u.status == status, u.reason
    assert u.map_share == pytest.approx(1 - share2, abs=1e-9)


@pytest.mark.parametrize("steps,counted", [(3, False), (4, True)])
def test_second_mode_must_lie_more_than_3_steps_away(steps, counted):
    u = unc.estimate_uncertainty(_two_peaks(0.4, steps), [0.0, 0.0], disagreement=0.0, ok_max_accuracy_m=None)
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


# ----------------------------------------------------------------------------- pieces the mutation run found loose


def test_small_accuracies_and_temperatures_are_valid():
    assert unc.sigma_from_accuracy(0.5) == pytest.approx(0.5 / unc.R68_PER_SIGMA)


def test_covariance_of_two_cells_is_exact():
    """Half the mass at (0, 0) and half at (2, 0) on a 2 m grid: variance 1 m² in x plus each cell's own
    spread 2² / 12 on both axes."""
    pos = np.array([[0.0, 0.0], [2.0, 0.0]])
    post = unc.posterior([1.0, 1.0], pos, [0.0], temperature=1.0, spacing_m=3.0)
    np.testing.assert_allclose(post.covariance_m2(), [[1.0 + 9 / 12, 0.0], [0.0, 9 / 12]], atol=1e-12)
    assert post.map_index() == (0, 0)
    two = unc.posterior(np.array([[0.1, 0.2], [0.3, 0.9]]), pos, [10.0, 20.0], temperature=1.0)
    assert two.map_index() == (1, 1) and two.yaw_deg.dtype == np.float64 and two.yaw_step_deg == 10.0


def test_extra_log_priors_weight_positions_and_yaws():
    """log_prior_position / log_prior_rotation multiply the posterior by exp(prior): a Gaussian log prior on
    position gives the same posterior as prior_xy_m / prior_sigma_m; one on yaw shifts the yaw marginal."""
    ij, pos = _grid(6)
    lik = np.exp(-((pos - [2.0, 0.0]) ** 2).sum(axis=1) / 8.0)[:, None].repeat(3, axis=1)
    yaws = [-10.0, 0.0, 10.0]
    a = unc.posterior(lik, pos, yaws, temperature=1.0, prior_xy_m=[-2.0, 1.0], prior_sigma_m=3.0)
    logp = (-0.5 * ((pos - [-2.0, 1.0]) ** 2).sum(axis=1) / 9.0)[:, None]  # (P, 1): any shape with P values
    b = unc.posterior(lik, pos, yaws, temperature=1.0, log_prior_position=logp)
    np.testing.assert_allclose(b.weights, a.weights, rtol=1e-12)
    c = unc.posterior(lik, pos, yaws, temperature=1.0, log_prior_rotation=np.log([[1.0, 2.0, 5.0]]))
    np.testing.assert_allclose(c.yaw_weights[1], [1 / 8, 2 / 8, 5 / 8], rtol=1e-12)


def test_radius_quantile_edges():
    """One cell's mass spread over 4 x 4 sub-samples (1/16 each): the radius holding exactly 4/16 is the inner
    ring's (0.125 sqrt 2 m), not the next; mass 1 is the farthest sub-sample; mass > 1 is an error."""
    ij, pos = _grid(0)
    one = unc.posterior([1.0], pos, [0.0], temperature=1.0, grid_ij=ij, spacing_m=1.0)
    assert unc.radius_containing(one, [0.0, 0.0], mass=0.25) == pytest.approx(0.125 * math.sqrt(2))
    assert unc.radius_containing(one, [0.05, 0.1], mass=1.0) == pytest.approx(math.hypot(0.425, 0.475))  # unique
    assert unc.radius_containing(one, [0.0, 0.0, 7.0], mass=0.25) == pytest.approx(0.125 * math.sqrt(2))  # x, y, z
    with pytest.raises(ValueError, match="mass"):
        unc.radius_containing(one, [0.0, 0.0], mass=1.5)
    with pytest.raises(ValueError, match="mass"):
        unc.radius_containing(one, [0.0, 0.0], mass=0.0)


def test_circular_std_edges():
    assert math.isnan(unc.circular_std_deg([1.0, 2.0], [0.0, 0.0]))  # no mass: undefined, not 0
    assert unc.circular_std_deg([5.0, 5.0], [0.5, 0.5]) == pytest.approx(0.0, abs=1e-6)
    # two yaws 20° apart, equal weights: R = cos(10°), sqrt(-2 ln R) = 10.05°
    assert unc.circular_std_deg([10, 30], [1, 1]) == pytest.approx(math.degrees(math.sqrt(-2 * math.log(math.cos(math.radians(10))))))


def test_yaw_accuracy_of_a_single_yaw_is_the_grid_quantisation():
    ij, pos = _grid(1)
    lik = np.full((len(pos), 3), 1e-300)
    lik[len(pos) // 2, 1] = 1.0
    post = unc.posterior(lik, pos, [0.0, 2.0, 4.0], temperature=1.0, grid_ij=ij)
    u = unc.estimate_uncertainty(post, [0.0, 0.0], disagreement=0.0)
    assert u.yaw_accuracy_deg == pytest.approx(2.0 / math.sqrt(12.0), rel=1e-6)


def _peaks(cells: dict, n: int = 8):
    """Position weights on a (2n+1)² grid: ``{(i, j): mass}``, the rest underflowing to exactly 0."""
    ij, pos = _grid(n)
    loglik = np.full(len(pos), -1e4)
    for (i, j), m in cells.items():
        loglik[np.flatnonzero((ij == [i, j]).all(axis=1))[0]] = math.log(m)
    return ij, pos, unc.posterior(loglik[:, None], pos, [0.0], temperature=1.0, grid_ij=ij, log_likelihood=True)


def test_second_mode_off_the_diagonal_and_its_keys():
    """First mode at (2, -3), second at (-3, 4) (7 steps away): indices, offset and shares exactly."""
    ij, pos, post = _peaks({(2, -3): 0.7, (-3, 4): 0.3})
    sm = unc.second_mode(post)
    i1 = int(np.flatnonzero((ij == [2, -3]).all(axis=1))[0])
    i2 = int(np.flatnonzero((ij == [-3, 4]).all(axis=1))[0])
    assert sm["first"] == {"index": i1, "share": pytest.approx(0.7)}
    assert sm["index"] == i2 and sm["share"] == pytest.approx(0.3) and sm["offset_m"] == pytest.approx([-5.0, 7.0])
    u = unc.estimate_uncertainty(post, pos[i1], disagreement=0.0)
    assert u.map_share == pytest.approx(0.7) and u.second_mode_share == pytest.approx(0.3)
    # the same without grid indices: the grid is recovered from the positions and the spacing
    nogrid = unc.posterior(np.log(post.weights), pos * 2.0, [0.0], temperature=1.0, spacing_m=2.0, log_likelihood=True)
    sm2 = unc.second_mode(nogrid)
    assert (sm2["index"], sm2["first"]["index"]) == (i2, i1) and sm2["offset_m"] == pytest.approx([-10.0, 14.0])


def test_a_single_mode_has_no_second_one():
    """One broad Gaussian (sigma 2.5): its shoulder beyond 3 steps is not a local maximum, and the far cells
    whose weight underflows to 0 are not modes either."""
    ij, pos = _grid(10)
    lik = np.exp(-(pos**2).sum(axis=1) / (2 * 2.5**2))[:, None]
    sm = unc.second_mode(unc.posterior(lik, pos, [0.0], temperature=4.0, grid_ij=ij))
    assert sm["share"] == 0.0 and sm["index"] is None and sm["offset_m"] is None
    u = unc.estimate_uncertainty(unc.posterior(lik, pos, [0.0], temperature=4.0, grid_ij=ij), [0, 0], disagreement=0.0)
    assert u.second_mode_share == 0.0 and u.second_mode_offset_m is None
    _, _, lone = _peaks({(0, 0): 1.0})  # every other weight exactly 0: no mode there
    assert unc.second_mode(lone)["index"] is None


def test_a_second_mode_at_the_edge_of_the_grid_counts_its_neighbours():
    """The second mode on the grid's last row: 0.15 there and 0.1 next to it make a share of 0.25 (its 3 x 3
    neighbourhood, nothing reflected or wrapped around from the other edge) -> low_confidence."""
    ij, pos, post = _peaks({(0, 0): 0.75, (8, 0): 0.15, (7, 0): 0.10})
    u = unc.estimate_uncertainty(post, [0.0, 0.0], disagreement=0.0)
    assert u.second_mode_share == pytest.approx(0.25) and u.second_mode_offset_m == pytest.approx([8.0, 0.0])
    assert u.status == "low_confidence"


def test_estimate_uncertainty_passes_its_thresholds_and_fills_every_field():
    ij, pos, post = _peaks({(0, 0): 0.6, (5, 0): 0.4})
    u = unc.estimate_uncertainty(post, [0.0, 0.0], disagreement=0.3, disagreement_threshold=0.35, multimodal_share=0.5,
                                 ok_max_accuracy_m=None)
    assert u.status == "ok", u.reason
    np.testing.assert_allclose(u.mean_position_m, post.mean_m(), atol=1e-12)
    np.testing.assert_allclose(u.covariance_m2, post.covariance_m2(), atol=1e-12)
    assert u.temperature == post.temperature == 1.0
    g = _gaussian_posterior(1.0)
    half = unc.estimate_uncertainty(g, [0.0, 0.0], mass=0.5)
    assert half.horizontal_accuracy_m == pytest.approx(math.sqrt(-2 * math.log(0.5)), rel=0.02)


def test_reasons_and_json_exactly():
    assert _status(has_candidates=False) == ("failed", "no candidate positions (inside buildings or off the model)")
    s, reason = _status(disagreement=0.3, second_mode_share=0.3)
    assert reason == ("best candidate disagrees with the query on 30% of pixels (> 25%); "
                      "multi-modal posterior: a second mode holds 30% of the mass (> 20%)")
    ij, pos, post = _peaks({(0, 0): 0.7, (5, 0): 0.3})
    u = unc.estimate_uncertainty(post, [0.0, 0.0], disagreement=0.1)
    js = u.to_json()
    assert u.spread_m == u.horizontal_accuracy_m  # no basin measured: the radius is the spread
    assert js == {"horizontal_accuracy_m": u.horizontal_accuracy_m, "spread_m": u.spread_m, "yaw_accuracy_deg": u.yaw_accuracy_deg,
                  "posterior": {"mean_position_local_m": u.mean_position_m, "covariance_m2": u.covariance_m2,
                                "map_share": u.map_share, "second_mode_share": u.second_mode_share,
                                "second_mode_offset_m": u.second_mode_offset_m, "second_mode_distance_m": 5.0,
                                "temperature": u.temperature},
                  "status": u.status, "reason": u.reason, "disagreement": 0.1}


def test_failed_uncertainty():
    f = unc.failed_uncertainty("no pose", temperature=7.0)
    assert f.status == "failed" and f.reason == "no pose" and f.temperature == 7.0
    assert math.isnan(f.horizontal_accuracy_m) and math.isnan(f.yaw_accuracy_deg)
    assert f.map_share == 0.0 and f.second_mode_share == 0.0 and f.second_mode_offset_m is None
    assert all(math.isnan(v) for v in f.mean_position_m) and len(f.mean_position_m) == 3
    assert np.isnan(f.covariance_m2).all() and np.shape(f.covariance_m2) == (2, 2)
    assert unc.failed_uncertainty("x").temperature == unc.DEFAULT_TEMPERATURE


@pytest.mark.parametrize("t,ok", [(0.5, True), (0.0, False), (float("inf"), False)])
def test_load_temperature_bounds(tmp_path, t, ok):
    p = tmp_path / "params.json"
    p.write_text(json.dumps({"posterior_temperature": t}))
    if ok:
        assert unc.load_temperature(p) == t
    else:
        with pytest.raises(ValueError, match="posterior_temperature must be > 0"):
            unc.load_temperature(p)


def test_posterior_from_search_is_the_posterior_of_its_candidates():
    """A search result over a 9 x 9 grid (2 m) and 3 yaws holding an analytic likelihood: its posterior is the
    one built from the same arrays, with the GNSS prior's sigma from the stated 68 % accuracy."""
    from semvps.frames import Pose
    from semvps.search.candidates import CandidateSet
    from semvps.search.exact import SearchResult

    ij, _ = _grid(4)
    pos = np.column_stack([ij * 2.0 + [10.0, -4.0], np.full(len(ij), 1.5)])
    yaws = np.array([-20.0, -10.0, 0.0])
    c = CandidateSet(pos, ij, yaws, np.array([0.0]), np.array([0.0]), 2.0, 0)
    lik = np.exp(-((pos[:, :2] - [12.0, -4.0]) ** 2).sum(axis=1) / 8.0)[:, None] * np.array([0.2, 1.0, 0.5])
    res = SearchResult(c, np.zeros((*lik.shape, 3)), lik, int(np.argmax(lik.max(axis=1))), 1)
    prior = Pose((8.0, -2.0, 1.5), -10.0)
    got = unc.posterior_from_search(res, temperature=3.0, prior=prior, prior_accuracy_m=4.0)
    ref = unc.posterior(lik, pos, yaws, temperature=3.0, prior_xy_m=[8.0, -2.0], prior_sigma_m=4.0 / unc.R68_PER_SIGMA,
                        grid_ij=ij, spacing_m=2.0, yaw_step_deg=10.0)
    np.testing.assert_allclose(got.weights, ref.weights, rtol=1e-12)
    np.testing.assert_array_equal(got.yaw_deg, yaws)  # the rotations' yaws, not their pitch
    assert (got.spacing_m, got.yaw_step_deg, got.temperature) == (2.0, 10.0, 3.0)
    two = SearchResult(CandidateSet(pos, ij, yaws[:2], np.array([0.0]), np.array([0.0]), 2.0, 0), np.zeros((len(pos), 2, 3)),
                       lik[:, :2], 0, 0)
    assert unc.posterior_from_search(two).yaw_step_deg == 10.0
    np.testing.assert_array_equal(got.grid_ij, ij)
    flat = unc.posterior_from_search(res, temperature=3.0)  # no prior: the likelihood alone
    np.testing.assert_allclose(flat.weights, unc.posterior(lik, pos, yaws, temperature=3.0).weights, rtol=1e-12)
    assert unc.posterior_from_search(res, prior=prior).temperature == unc.DEFAULT_TEMPERATURE
    np.testing.assert_allclose(unc.posterior_from_search(res, prior=prior).weights,  # an accuracy is needed for the prior
                               unc.posterior(lik, pos, yaws).weights, rtol=1e-12)
    one_yaw = SearchResult(CandidateSet(pos, ij, yaws[:1], np.array([0.0]), np.array([0.0]), 2.0, 0), np.zeros((len(pos), 1, 3)),
                           lik[:, :1], 0, 0)
    assert unc.posterior_from_search(one_yaw).yaw_step_deg == 0.0


def test_posterior_arguments_and_errors():
    ij, pos = _grid(2)
    lik = np.linspace(0.1, 1.0, len(pos))
    p = unc.posterior(lik, pos, [0.0])
    assert p.spacing_m == 1.0 and p.grid_ij is None and p.yaw_step_deg == 0.0 and p.positions_m.shape == (len(pos), 3)
    assert np.array_equal(unc.posterior(lik, pos, [0.0], grid_ij=ij).grid_ij, ij)
    p3 = unc.posterior(lik, np.column_stack([pos, np.full(len(pos), 1.5)]), [0.0])
    assert p3.positions_m.shape == (len(pos), 3) and p3.mean_m()[2] == pytest.approx(1.5)
    three = unc.posterior(np.ones((len(pos), 3)), pos, [0.0, 0.5, 1.0])
    assert three.yaw_step_deg == 0.5
    # a prior position without its sigma (or the reverse) is no prior
    flat = unc.posterior(lik, pos, [0.0], temperature=1.0)
    for kw in ({"prior_xy_m": [1.0, 1.0]}, {"prior_sigma_m": 2.0}):
        np.testing.assert_allclose(unc.posterior(lik, pos, [0.0], temperature=1.0, **kw).weights, flat.weights)
    a = unc.posterior(lik, pos, [0.0], temperature=1.0, prior_xy_m=[1.0, 1.0, 9.0], prior_sigma_m=0.5)  # xyz: z ignored
    b = unc.posterior(lik, pos, [0.0], temperature=1.0, prior_xy_m=[1.0, 1.0], prior_sigma_m=0.5)
    np.testing.assert_allclose(a.weights, b.weights)
    for bad in (0.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="prior_sigma_m must be > 0"):
            unc.posterior(lik, pos, [0.0], prior_xy_m=[0.0, 0.0], prior_sigma_m=bad)
    with pytest.raises(ValueError, match=r"likelihood must be \(P, NR\) = \(25, 1\), got \(26, 1\)"):
        unc.posterior(np.ones((26, 1)), pos, [0.0])
    with pytest.raises(ValueError, match="no candidates: the posterior is undefined"):
        unc.posterior(np.ones((0, 1)), np.zeros((0, 2)), [0.0])
    with pytest.raises(ValueError, match="temperature must be > 0"):
        unc.posterior(lik, pos, [0.0], temperature=-1.0)
    with pytest.raises(ValueError, match="horizontal accuracy must be a positive number of metres"):
        unc.sigma_from_accuracy(-1.0)
    # log-likelihoods all -inf: no information, a uniform posterior
    u = unc.posterior(np.full((len(pos), 2), -np.inf), pos, [0.0, 1.0], log_likelihood=True)
    np.testing.assert_allclose(u.weights, 1.0 / (2 * len(pos)))


def test_load_temperature_unreadable(tmp_path):
    p = tmp_path / "params.json"
    p.write_text("{broken")
    with pytest.raises(ValueError, match="cannot read"):
        unc.load_temperature(p)


@pytest.mark.parametrize("value,status", [(14.9, "ok"), (15.0, "ok"), (15.1, "low_confidence"), (60.0, "low_confidence")])
def test_ok_needs_the_yaw_accuracy_within_15_deg(value, status):
    s, reason = _status(yaw_accuracy_deg=value, ok_max_yaw_accuracy_deg=unc.OK_MAX_YAW_ACCURACY_DEG)
    assert s == status, reason
    assert ("yaw accuracy" in reason) == (status != "ok")
    assert _status(yaw_accuracy_deg=value)[0] == "ok"  # without the bound (the track's grid estimates) it is not read
    import semvps

    assert semvps.Config().ok_max_yaw_accuracy_deg == unc.OK_MAX_YAW_ACCURACY_DEG == 15.0  # the default an app gets
    with pytest.raises(semvps.LocalizeError, match="ok_max_yaw_accuracy_deg"):
        semvps.Config().with_(ok_max_yaw_accuracy_deg=0.0)


def test_two_headings_at_one_place_are_not_ok():
    """One position, its two headings 180° apart holding 60 % and 40 % of the mass: the position is
    unimodal and its 68 % radius half a cell, but the yaw's circular std is sqrt(-2 ln 0.2) = 102.8°
    (the mean resultant length |0.6 - 0.4|): not ok where the bound is read."""
    post = unc.posterior(np.array([[0.6, 0.4]]), np.zeros((1, 3)), np.array([0.0, 180.0]), temperature=1.0, yaw_step_deg=1.0)
    u = unc.estimate_uncertainty(post, [0.0, 0.0], ok_max_yaw_accuracy_deg=15.0)
    assert u.yaw_accuracy_deg == pytest.approx(math.hypot(math.degrees(math.sqrt(-2 * math.log(0.2))), 1 / math.sqrt(12)), rel=1e-9)
    assert u.horizontal_accuracy_m < 1.0 and u.status == "low_confidence" and "yaw accuracy 102.8°" in u.reason, u.reason
    assert unc.estimate_uncertainty(post, [0.0, 0.0]).status == "ok"
