"""Scores -> likelihood (paper §3.10, eq. 19-20) and the pose solution (eq. 21).

Each metric's score goes through the CDF of a Gaussian fitted to scores at the true pose
(Table I); the likelihood is the product of the three probabilities.

Table I is per class set (:func:`params_for_class_set`): ``materials`` (and every set
without a shipped fit) uses the paper's Table I; a set with a file
``semvps/data/likelihood_<set>.json`` (written by ``semvps calibrate --class-set <set>``,
its ``source`` names the command) uses that fit: scores over four coarse classes are not
distributed like scores over the paper's six.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.special import ndtr


@dataclass(frozen=True)
class Gaussian:
    mean: float
    std: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mean) and math.isfinite(self.std) and self.std > 0):
            raise ValueError(f"Gaussian needs a finite mean and a std > 0, got mean={self.mean}, std={self.std}")


@dataclass(frozen=True)
class LikelihoodParams:
    """Per-metric Gaussians of eq. 19. Default: the paper's Table I."""

    dice: Gaussian = Gaussian(0.6686, 0.1813)
    jaccard: Gaussian = Gaussian(0.5399, 0.1567)
    bf: Gaussian = Gaussian(0.4275, 0.1387)
    source: str = "paper Table I"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "file") -> "LikelihoodParams":
        try:
            return cls(
                Gaussian(float(d["dice"]["mean"]), float(d["dice"]["std"])),
                Gaussian(float(d["jaccard"]["mean"]), float(d["jaccard"]["std"])),
                Gaussian(float(d["bf"]["mean"]), float(d["bf"]["std"])),
                d.get("source", source),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"likelihood parameters need dice/jaccard/bf each with mean and std: missing {e}") from None

    @classmethod
    def load(cls, path: str | Path) -> "LikelihoodParams":
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read likelihood parameters {p}: {e}") from None
        return cls.from_dict(d, source=str(p))


PAPER_TABLE_I = LikelihoodParams()

_DATA = Path(__file__).resolve().parent / "data"
_PER_SET: dict[str, LikelihoodParams] = {}


def shipped_params_path(class_set: str) -> Path:
    """Where the shipped Table I of a class set lives (it may not exist: then the paper's applies)."""
    name = getattr(class_set, "name", class_set)
    return _DATA / f"likelihood_{name}.json"


def params_for_class_set(class_set) -> LikelihoodParams:
    """Table I of a class set (a name or ClassSet): the shipped fit
    (``semvps/data/likelihood_<set>.json``) where there is one, else the paper's Table I
    (``materials``: always the paper's)."""
    name = str(getattr(class_set, "name", class_set))
    if name == "materials":
        return PAPER_TABLE_I
    if name not in _PER_SET:
        p = shipped_params_path(name)
        _PER_SET[name] = LikelihoodParams.load(p) if p.is_file() else PAPER_TABLE_I
    return _PER_SET[name]


def metric_probabilities(scores: np.ndarray, params: LikelihoodParams = PAPER_TABLE_I) -> np.ndarray:
    """(N, 3) [dice, jaccard, bf] scores -> (N, 3) Gaussian CDF values (eq. 19)."""
    s = np.asarray(scores, dtype=np.float64)
    mu = np.array([params.dice.mean, params.jaccard.mean, params.bf.mean])
    sd = np.array([params.dice.std, params.jaccard.std, params.bf.std])
    return ndtr((s - mu) / sd)


def likelihood(scores: np.ndarray, params: LikelihoodParams = PAPER_TABLE_I,
               metrics: tuple[str, ...] = ("dice", "jaccard", "bf")) -> np.ndarray:
    """(N, 3) scores -> (N,) likelihood = product of the chosen metrics' CDFs (eq. 20)."""
    idx = {"dice": 0, "jaccard": 1, "bf": 2}
    bad = [m for m in metrics if m not in idx]
    if bad or not metrics:
        raise ValueError(f"unknown metrics {bad} (choose from dice, jaccard, bf)")
    p = metric_probabilities(scores, params)
    return np.prod(p[:, [idx[m] for m in metrics]], axis=1)


#: A CDF that is 1 for every score in [0, 1]: multiplying by it leaves eq. 20 unchanged.
SATURATED = Gaussian(-1.0e6, 1.0)


def single_metric_params(params: LikelihoodParams, metric: str) -> LikelihoodParams:
    """``params`` with every metric but ``metric`` saturated (its CDF = 1): eq. 20 becomes that metric's CDF."""
    keep = {"dice", "jaccard", "bf"}
    if metric not in keep:
        raise ValueError(f"unknown metric {metric!r} (one of dice, jaccard, bf)")
    return replace(params, **{m: SATURATED for m in keep - {metric}}, source=f"{params.source} ({metric} only)")
