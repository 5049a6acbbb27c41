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
    for _ in range(500):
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
