"""Are the status's weights of the refined basins calibrated?  Temperature scaling on evaluation runs.

The status (``pipeline.judge.basins_second``) weighs each refined basin ``j`` of an answer by
``T log L_j + log prior_j`` and calls the answer ``low_confidence`` when a basin more than 5 m away
holds over 20 % of the mass.  Whether ``T`` makes those shares probabilities is a question the
evaluation's ground truth answers: a basin within ``radius_m`` of the truth is *right*, and the
temperature that makes the right basins most probable (the mean negative log-likelihood of the
right set, minimised over ``T``) is the calibrated one, as temperature scaling calibrates a
classifier's softmax (Guo et al., "On calibration of modern neural networks", ICML 2017).  Answers
with no right basin (the truth was not among the refined basins) cannot inform ``T`` and are
counted apart.

Read from the stored records only (``LocalizationResult.basins``: each basin's refined pose and
exact likelihood), with the prior density the engine's judge used (``run.record_density``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BasinSample", "samples_from_records", "mean_nll", "fit_temperature", "temperature_grid"]


def temperature_grid() -> tuple[float, ...]:
    """The temperatures a fit tries: 41 log-spaced from 3 to 960, with the status's 24 and the pick's 120."""
    return tuple(sorted(set(np.round(np.geomspace(3.0, 960.0, 41), 1).tolist()) | {24.0, 120.0}))


@dataclass(frozen=True)
class BasinSample:
    """One answer's refined basins: ``log L`` and ``log prior`` of each, and which are right."""

    log_likelihood: np.ndarray
    log_prior: np.ndarray
    right: np.ndarray  # bool: within radius_m of the truth


def samples_from_records(recs: list[dict], *, method: str = "combined", radius_m: float = 5.0,
                         prior_floor: float = 0.1) -> tuple[list[BasinSample], int]:
    """The :class:`BasinSample` of every record whose ``method`` answer has refined basins, and the
    number of such answers left out because none of their basins is within ``radius_m`` of the truth."""
    from .run import record_density

    out, missed = [], 0
    for r in recs:
        m = (r.get("methods") or {}).get(method) or {}
        bs = m.get("basins") or []
        if m.get("failed") or not bs:
            continue
        dens = record_density(r, prior_floor)
        xy = np.array([b["position_local_m"][:2] for b in bs], dtype=float)
        truth = np.asarray(r["truth"]["position_local_m"][:2], dtype=float)
        right = np.hypot(*(xy - truth).T) <= float(radius_m)
        if not right.any():
            missed += 1
            continue
        lnl = np.log(np.clip(np.array([float(b["likelihood"]) for b in bs]), 1e-300, None))
        lp = np.array([dens.log_pose(np.asarray(b["position_local_m"], float), float(b["yaw_deg"])) for b in bs])
        out.append(BasinSample(lnl, lp, right))
    return out, missed


def _log_right(s: BasinSample, temperature: float) -> float:
    w = float(temperature) * s.log_likelihood + s.log_prior
    return float(np.logaddexp.reduce(w[s.right]) - np.logaddexp.reduce(w))


def mean_nll(samples: list[BasinSample], temperature: float) -> float:
    """The mean of ``-log P(right basins)`` over ``samples`` at ``temperature`` (nats; NaN without samples)."""
    if not samples:
        return float("nan")
    return float(-np.mean([_log_right(s, temperature) for s in samples]))


def fit_temperature(samples: list[BasinSample], grid=None) -> tuple[float, dict[float, float]]:
    """The temperature of ``grid`` (default :func:`temperature_grid`) with the lowest :func:`mean_nll`,
    and the NLL at every one."""
    if not samples:
        raise ValueError("fit_temperature: no answer with a refined basin near the truth")
    table = {float(t): mean_nll(samples, t) for t in sorted(set(grid or temperature_grid()))}
    return min(table, key=table.get), table
