"""Table I per class set and the single-metric baselines (semvps.likelihood), against scipy's
normal CDF and the shipped files; fast (the mutation run's unit tests of the module)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import norm

from semvps import likelihood as lk
from semvps.classes import COARSE, MATERIALS


def test_table_i_is_the_papers():
    p = lk.PAPER_TABLE_I
    assert (p.dice.mean, p.dice.std, p.jaccard.mean, p.jaccard.std, p.bf.mean, p.bf.std) == (
        0.6686, 0.1813, 0.5399, 0.1567, 0.4275, 0.1387)
    assert p.source == "paper Table I"
    assert p.to_dict() == {"dice": {"mean": 0.6686, "std": 0.1813}, "jaccard": {"mean": 0.5399, "std": 0.1567},
                           "bf": {"mean": 0.4275, "std": 0.1387}, "source": "paper Table I"}


@pytest.mark.parametrize("mean,std", [(0.5, 0.0), (0.5, -0.1), (float("nan"), 0.1), (0.5, float("inf"))])
def test_a_gaussian_needs_a_finite_mean_and_positive_std(mean, std):
    with pytest.raises(ValueError, match="finite mean and a std > 0"):
        lk.Gaussian(mean, std)


def test_each_metric_goes_through_its_own_cdf():
    s = np.array([[0.9, 0.2, 0.5]])
    p = lk.metric_probabilities(s)
    np.testing.assert_allclose(p[0], [norm.cdf(0.9, 0.6686, 0.1813), norm.cdf(0.2, 0.5399, 0.1567),
                                      norm.cdf(0.5, 0.4275, 0.1387)], rtol=1e-12)
    np.testing.assert_allclose(lk.likelihood(s, metrics=("jaccard", "bf")), p[:, 1] * p[:, 2], rtol=1e-12)
    np.testing.assert_allclose(lk.likelihood(s, metrics=("bf",)), p[:, 2], rtol=1e-12)
    with pytest.raises(ValueError, match="unknown metrics"):
        lk.likelihood(s, metrics=())


def test_from_dict_and_load(tmp_path):
    d = {"dice": {"mean": 0.7, "std": 0.1}, "jaccard": {"mean": 0.6, "std": 0.2}, "bf": {"mean": 0.5, "std": 0.3}}
    p = lk.LikelihoodParams.from_dict(d, source="mine")
    assert (p.dice, p.jaccard, p.bf, p.source) == (lk.Gaussian(0.7, 0.1), lk.Gaussian(0.6, 0.2), lk.Gaussian(0.5, 0.3), "mine")
    assert lk.LikelihoodParams.from_dict(d | {"source": "calibrate"}).source == "calibrate"
    f = tmp_path / "p.json"
    f.write_text(json.dumps(d))
    assert lk.LikelihoodParams.load(f).source == str(f)  # a file without its own source is named by its path
    with pytest.raises(ValueError, match="dice/jaccard/bf each with mean and std"):
        lk.LikelihoodParams.from_dict({"dice": {"mean": 0.7}, "jaccard": d["jaccard"], "bf": d["bf"]})
    f.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read likelihood parameters"):
        lk.LikelihoodParams.load(f)
    with pytest.raises(ValueError, match="cannot read likelihood parameters"):
        lk.LikelihoodParams.load(tmp_path / "missing.json")


def test_params_per_class_set():
    assert lk.params_for_class_set("materials") is lk.PAPER_TABLE_I
    assert lk.params_for_class_set(MATERIALS) is lk.PAPER_TABLE_I
    assert lk.shipped_params_path(COARSE) == lk.shipped_params_path("coarse")
    assert lk.shipped_params_path("coarse").name == "likelihood_coarse.json"
    assert lk.shipped_params_path("coarse").parent.name == "data"
    fitted = lk.shipped_params_path("coarse_fitted")
    assert fitted.is_file()  # shipped with the package
    got = lk.params_for_class_set("coarse_fitted")
    assert got == lk.LikelihoodParams.load(fitted) and got is lk.params_for_class_set("coarse_fitted")  # cached
    assert lk.params_for_class_set("no-such-set") is lk.PAPER_TABLE_I  # no shipped fit: the paper's


@pytest.mark.parametrize("metric,col", [("dice", 0), ("jaccard", 1), ("bf", 2)])
def test_single_metric_params_give_that_metrics_cdf(metric, col):
    one = lk.single_metric_params(lk.PAPER_TABLE_I, metric)
    s = np.array([[0.9, 0.2, 0.5], [0.1, 0.8, 0.3]])
    np.testing.assert_allclose(lk.likelihood(s, one), lk.metric_probabilities(s)[:, col], rtol=1e-12)
    assert one.source == f"paper Table I ({metric} only)"
    assert getattr(one, metric) == getattr(lk.PAPER_TABLE_I, metric)
    assert lk.metric_probabilities(np.zeros((1, 3)), lk.LikelihoodParams(lk.SATURATED, lk.SATURATED, lk.SATURATED))[0] == \
        pytest.approx([1.0, 1.0, 1.0], abs=0.0)
    with pytest.raises(ValueError, match="unknown metric"):
        lk.single_metric_params(lk.PAPER_TABLE_I, "iou")


def test_a_shipped_file_is_loaded_once_and_a_missing_one_falls_back(tmp_path, monkeypatch):
    """The per-set rule on a data folder of our own (the cache emptied: a warm one would hide the loading)."""
    f = tmp_path / "likelihood_mine.json"
    d = {"dice": {"mean": 0.7, "std": 0.1}, "jaccard": {"mean": 0.6, "std": 0.2}, "bf": {"mean": 0.5, "std": 0.3},
         "source": "semvps calibrate"}
    f.write_text(json.dumps(d))
    monkeypatch.setattr(lk, "_DATA", tmp_path)
    monkeypatch.setattr(lk, "_PER_SET", {})
    p = lk.params_for_class_set("mine")
    assert p == lk.LikelihoodParams.from_dict(d) and p.source == "semvps calibrate"
    f.unlink()
    assert lk.params_for_class_set("mine") is p  # loaded once
    assert lk.params_for_class_set("other") is lk.PAPER_TABLE_I
    assert lk.LikelihoodParams.from_dict({k: v for k, v in d.items() if k != "source"}).source == "file"
