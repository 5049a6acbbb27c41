"""The basin's precision and the 68 % radius of the Laplace + grid mixture (semvps.local_accuracy),
against analytic cases: a known quadratic, a Gaussian's mass in a disc (closed form and a seeded
sample), and mixtures whose radius follows from the Gaussian's quantiles."""

import math

import numpy as np
import pytest

from semvps import uncertainty as unc
from semvps.local_accuracy import (
    BASIN_RADIUS_M,
    disc_probability,
    fit_curvature,
    local_covariance_m2,
    mixture_radius,
    stencil_offsets,
)


def test_the_stencil_fits_a_full_quadratic_exactly():
    d = stencil_offsets(0.5, 0.5)
    assert d.shape == (19, 3) and np.allclose(d[0], 0) and len(np.unique(np.round(d, 9), axis=0)) == 19
    A = np.array([[3.0, 0.4, -0.2], [0.4, 0.5, 0.3], [-0.2, 0.3, 1.2]])
    g = np.array([0.1, -0.2, 0.05])
    f = -1.7 + d @ g - 0.5 * np.einsum("ni,ij,nj->n", d, A, d)
    np.testing.assert_allclose(fit_curvature(d, f), A, atol=1e-9)
    with pytest.raises(ValueError, match="offsets"):
        fit_curvature(d[:5], f[:5])


def test_covariance_is_the_tempered_inverse_marginalised_over_yaw():
    H = np.array([[4.0, 0.0, 1.0], [0.0, 0.25, 0.0], [1.0, 0.0, 2.0]])
    C = local_covariance_m2(H, temperature=10.0, footprint_sigma_m=0.1)
    np.testing.assert_allclose(C, np.linalg.inv(10.0 * H)[:2, :2] + 0.01 * np.eye(2), atol=1e-12)
    # x and yaw trade off: the marginal is wider than the conditional 1 / (beta H_xx)
    assert C[0, 0] - 0.01 > 1.0 / 40.0
    # a flat or upside-down direction is clipped, not infinite or negative
    flat = local_covariance_m2(np.diag([1.0, -2.0, 1.0]), temperature=1.0)
    assert np.all(np.isfinite(flat)) and np.all(np.linalg.eigvalsh(flat) > 0) and flat[1, 1] == pytest.approx(1e3)


def test_disc_probability_closed_form_and_elongated():
    r = np.array([0.5, 1.0, 1.5096, 3.0])
    np.testing.assert_allclose(disc_probability(np.eye(2) * 0.25, r * 0.5), 1 - np.exp(-r ** 2 / 2), atol=1e-6)
    C = np.array([[4.0, 0.9], [0.9, 0.5]])
    z = np.random.default_rng(7).multivariate_normal([0, 0], C, 400_000)
    mc = [(np.hypot(*z.T) <= v).mean() for v in (0.5, 1.0, 2.0, 4.0)]
    np.testing.assert_allclose(disc_probability(C, np.array([0.5, 1.0, 2.0, 4.0])), mc, atol=3e-3)
    # 10^5 x longer than wide (a clipped along-street direction against a sharp across one): still a
    # distribution (the polar quadrature this replaced reached only ~0.2 and the radius search never ended)
    C = np.diag([2.6, 1e-5])
    z = np.random.default_rng(1).multivariate_normal([0, 0], C, 400_000)
    v = np.array([0.01, 0.5, 1.0, 2.0, 4.0])
    np.testing.assert_allclose(disc_probability(C, v), [(np.hypot(*z.T) <= x).mean() for x in v], atol=3e-3)
    assert disc_probability(C, np.array(1e3)) == pytest.approx(1.0, abs=1e-9)
    r, share = mixture_radius(np.zeros((1, 2)), np.ones(1), 1.0, [0.0, 0.0], C)
    assert share == 1.0 and float(disc_probability(C, np.array(r))) == pytest.approx(0.68, abs=1e-9)


def test_mixture_radius_is_the_gaussians_quantile_or_reaches_the_far_mass():
    grid = np.array([[0.0, 0.0], [0.5, 0.0], [10.0, 0.0]])
    sig = 0.2
    cov = np.eye(2) * sig ** 2
    # the whole mass in the basin: the 68 % radius of a circular Gaussian, 1.5096 sigma
    r, share = mixture_radius(grid, np.array([0.7, 0.3, 0.0]), 1.0, [0.0, 0.0], cov)
    assert share == pytest.approx(1.0) and r == pytest.approx(unc.R68_PER_SIGMA * sig, rel=1e-6)
    # 20 % at 10 m: the basin's 80 % must hold 68 %, so P(r) = 0.85, r = sigma sqrt(-2 ln 0.15)
    r, share = mixture_radius(grid, np.array([0.5, 0.3, 0.2]), 1.0, [0.0, 0.0], cov)
    assert share == pytest.approx(0.8) and r == pytest.approx(sig * math.sqrt(-2 * math.log(0.15)), rel=1e-6)
    # 40 % at 10 m: no radius inside the basin holds 68 %, so it reaches into the far cell (9.5-10.5 m)
    r, _ = mixture_radius(grid, np.array([0.3, 0.3, 0.4]), 1.0, [0.0, 0.0], cov)
    assert 9.5 <= r <= 10.5
    assert BASIN_RADIUS_M == 1.0
    with pytest.raises(ValueError, match="mass"):
        mixture_radius(grid, np.zeros(3), 1.0, [0.0, 0.0], cov)


def test_the_status_reads_the_spread_not_the_basins_radius():
    """A tight basin in a spread posterior: the radius an app reads is small, the status stays
    ``low_confidence`` because the posterior itself is spread over 10 m."""
    xs = np.arange(-10, 11, dtype=float)
    pos = np.array([[x, 0.0, 0.0] for x in xs])
    w = np.exp(-0.5 * (xs / 6.0) ** 2)
    post = unc.posterior(np.log(w)[:, None], pos, [0.0], temperature=1.0, spacing_m=1.0, log_likelihood=True,
                         grid_ij=np.column_stack([xs.astype(int), np.zeros(len(xs), int)]))
    # the accuracy's posterior: the same likelihood at a 100x temperature (sigma 0.6 m), its basin holds ~90 %
    sharp = unc.posterior(np.log(w)[:, None], pos, [0.0], temperature=100.0, spacing_m=1.0, log_likelihood=True,
                          grid_ij=post.grid_ij)
    cov = np.eye(2) * 0.1 ** 2
    u = unc.estimate_uncertainty(post, [0.0, 0.0], disagreement=0.0, basin_covariance_m2=cov, accuracy_post=sharp)
    assert u.spread_m > 5.0 and u.spread_m == pytest.approx(unc.radius_containing(post, [0.0, 0.0]))
    assert u.horizontal_accuracy_m < 0.5
    r, share = mixture_radius(sharp.positions_m, sharp.position_weights, 1.0, [0.0, 0.0], cov)
    assert share > 0.8
    assert u.horizontal_accuracy_m == pytest.approx(r) and u.basin["share"] == pytest.approx(share)
    assert u.status == "low_confidence" and "posterior spread" in u.reason and "68 % radius" in u.reason
    js = u.to_json()
    assert js["spread_m"] == u.spread_m and js["basin"]["share"] == pytest.approx(share)
