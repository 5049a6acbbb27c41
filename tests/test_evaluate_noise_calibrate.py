"""Elastic distortion, Monte-Carlo breakdown and calibration (semvps.evaluate.noise / montecarlo / calibrate)."""

import json

import numpy as np
import pytest

from semvps.classes import VOID
from semvps.likelihood import LikelihoodParams
from semvps.evaluate.calibrate import calibrate_runs, fit_table_i, fit_temperature
from semvps.evaluate.montecarlo import breakdown
from semvps.evaluate.noise import NoiseSpec, displacement_rms_px, elastic_distort, parse_noise, segmentation_errors


def _labels(h=188, w=250, seed=0):
    """Blocky 6-class label image with a sky band and some void (like a rendered street)."""
    rng = np.random.default_rng(seed)
    lab = np.zeros((h, w), np.uint8)
    x = 0
    while x < w:
        bw = int(rng.integers(15, 50))
        top = int(rng.integers(20, 80))
        lab[top:, x:x + bw] = rng.integers(1, 4)
        for y in range(top + 10, h - 40, 18):  # windows
            for xx in range(x + 3, min(w, x + bw) - 6, 10):
                lab[y:y + 8, xx:xx + 5] = 2
        x += bw
    lab[h - 40:] = 5
    lab[h - 30:h - 20, 100:130] = VOID
    return lab


def test_elastic_level_zero_is_identity_and_error_grows_with_alpha():
    lab = _labels()
    rng = np.random.default_rng(0)
    assert np.array_equal(elastic_distort(lab, 0.0, 6.0, rng), lab)
    assert np.array_equal(NoiseSpec().apply(lab, rng), lab)
    means = []
    for alpha in (0.0, 100.0, 400.0, 1600.0):
        e = [segmentation_errors(elastic_distort(lab, alpha, 6.0, np.random.default_rng(s)), lab, 6) for s in range(6)]
        means.append([np.mean([x[k] for x in e]) for k in ("regional", "contour", "pixel")])
    means = np.array(means)
    assert np.all(means[0] == 0.0)
    assert np.all(np.diff(means, axis=0) > 0), means
    out = elastic_distort(lab, 400.0, 6.0, rng)
    assert out.dtype == np.uint8 and set(np.unique(out)) <= set(np.unique(lab))  # labels are moved, never blended
    assert displacement_rms_px(400.0, 6.0) == pytest.approx(400 * (1 / 3) ** 0.5 / (2 * np.pi**0.5 * 6))


def test_displacement_rms_matches_the_field():
    from semvps.evaluate.noise import displacement_field

    dy, dx = displacement_field((400, 400), 300.0, 6.0, np.random.default_rng(3))
    inner = dx[50:-50, 50:-50]
    assert inner.std() == pytest.approx(displacement_rms_px(300.0, 6.0), rel=0.15)


def test_parse_noise():
    assert parse_noise("ideal") == NoiseSpec()
    assert parse_noise("elastic:200") == NoiseSpec("elastic", 200.0, 6.0)
    assert parse_noise("elastic:200:4") == NoiseSpec("elastic", 200.0, 4.0)
    assert str(parse_noise("elastic:200:4")) == "elastic:200:4"
    for bad in ("gauss:1", "elastic", "elastic:x", "elastic:-1", "elastic:1:0"):
        with pytest.raises(ValueError):
            parse_noise(bad)


def test_breakdown_finds_the_level():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 0.6, 400)
    err = np.where(x < 0.3, rng.uniform(0, 3, 400), rng.uniform(8, 30, 400))
    b = breakdown([{"regional": a, "horizontal_error_m": e} for a, e in zip(x, err)], "regional")
    assert b["level"] == pytest.approx(0.3, abs=0.03)
    assert b["first_bin_below_half"] == pytest.approx(0.30, abs=1e-9)
    assert all(q["success"] == 1.0 for q in b["bins"] if q["hi"] <= 0.3 + 1e-9)


def test_fit_table_i_recovers_normal_scores():
    rng = np.random.default_rng(0)
    mu, sd = np.array([0.70, 0.55, 0.43]), np.array([0.18, 0.16, 0.14])
    p = fit_table_i(rng.normal(mu, sd, (4000, 3)))
    for g, m, s in zip((p.dice, p.jaccard, p.bf), mu, sd):
        assert g.mean == pytest.approx(m, abs=0.01)
        assert g.std == pytest.approx(s, abs=0.01)
    with pytest.raises(ValueError):
        fit_table_i(np.zeros((1, 3)))


def _fake_run(d, scores, arrays=None):
    (d / "records").mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"seed": 0}))
    for i, s in enumerate(scores):
        rec = {"scenario": "street", "index": i, "truth_scores": dict(zip(("dice", "jaccard", "bf"), map(float, s)))}
        (d / "records" / f"street-{i:03d}.json").write_text(json.dumps(rec))
    if arrays:
        (d / "arrays").mkdir()
        for i, a in enumerate(arrays):
            np.savez_compressed(d / "arrays" / f"street-{i:03d}.npz", **a)


def _sim_arrays(n, beta_true, rng, sigma=2.0):
    """Queries whose log-likelihood is a Gaussian log-density tempered by 1/beta_true."""
    k = 12
    i, j = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    pos = np.column_stack([ij.astype(float), np.zeros(len(ij))])
    out = []
    for _ in range(n):
        truth = rng.uniform(-2, 2, 2)
        c = truth + rng.normal(0, sigma, 2)
        ll = (-((pos[:, :2] - c) ** 2).sum(axis=1) / (2 * sigma**2) / beta_true)[:, None]
        est = pos[int(np.argmax(ll[:, 0])), :2]
        out.append(dict(log_likelihood=ll.astype(np.float32), positions_m=pos, grid_ij=ij, yaw_deg=np.zeros(1),
                        spacing_m=np.float64(1.0), yaw_step_deg=np.float64(0.0), prior_xy_m=np.zeros(2),
                        prior_sigma_m=np.float64(1e6), truth_xy_m=truth, estimate_xy_m=est))
    return out


def test_fit_temperature_recovers_a_tempered_likelihood():
    arrays = _sim_arrays(120, 5.0, np.random.default_rng(2))
    fit = fit_temperature(arrays)
    assert 2.5 <= fit["temperature"] <= 10.0, fit["temperature"]
    assert 0.60 <= fit["coverage"] <= 0.76
    assert fit["heldout_coverage"] is not None and 0.5 <= fit["heldout_coverage"] <= 0.85


def test_calibrate_writes_params_that_load(tmp_path):
    rng = np.random.default_rng(1)
    scores = rng.normal([0.9, 0.85, 0.6], [0.05, 0.06, 0.1], (30, 3))
    _fake_run(tmp_path / "run", scores, _sim_arrays(30, 3.0, rng))
    cal = calibrate_runs([tmp_path / "run"], tmp_path / "params.json")
    p = LikelihoodParams.load(tmp_path / "params.json")
    assert p == cal.params
    assert p.dice.mean == pytest.approx(scores[:, 0].mean())
    assert p.bf.std == pytest.approx(scores[:, 2].std(ddof=1))
    d = json.loads((tmp_path / "params.json").read_text())
    assert d["posterior_temperature"] == cal.temperature > 0
    assert d["calibration"]["paper_table_i"]["dice"]["mean"] == 0.6686
    from semvps.uncertainty import load_temperature

    assert load_temperature(tmp_path / "params.json") == cal.temperature
