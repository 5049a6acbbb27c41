"""The compared methods (paper §4.2) and the search functions that run them.

Methods, all on the same queries and candidate sets:

* ``combined``: the proposed method, eq. 20 (Dice x Jaccard x BF CDFs), argmax (eq. 21).
* ``dice`` / ``jaccard`` / ``bf``: one metric only.  The fast search ranks every stage
  (coarse, fine, final and the exact top-K re-ranking) by ``likelihood(scores, params)``
  and has no ``metrics=`` argument, so a single-metric method runs its *own* search with
  parameters whose other two Gaussians are saturated (mean -1e6, std 1: their CDF is
  exactly 1.0 for every score in [0, 1]); the likelihood is then that metric's CDF alone,
  and its argmax is that metric's argmax.  This is a separate search per metric, not a
  re-ranking of the combined method's top-K.
* ``skyline``: the paper's baseline [21], matching on sky / non-sky only: the query is
  mapped by :func:`semvps.classes.to_skyline`, the candidate panoramas through
  :class:`SkylinePanoramas`, and scored with 2 classes by the same combined likelihood
  with Table I's parameters (the ranking of eq. 20 on the 2-class scores).
* ``gnss``: the GNSS/IMU prior itself (estimate = prior; the paper's NMEA column).

Search functions (:data:`SearchFn`) take ``(query, intrinsics, candidates, panoramas, *,
n_classes, params, caster)`` and return a :class:`~semvps.search.exact.SearchResult`;
:func:`resolve_search` picks the fast matcher when it can be imported, else the exact one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from ..likelihood import PAPER_TABLE_I, SATURATED, LikelihoodParams, single_metric_params  # noqa: F401 (re-exported)
from ..search.panoramas import SkylinePanoramas  # noqa: F401 (re-exported)
from ..search.exact import SearchResult

__all__ = ["METHODS", "VPS_METHODS", "ALL_METHODS", "DEFAULT_METHODS", "Method", "SearchFn", "SkylinePanoramas", "single_metric_params",
           "fast_available", "resolve_search", "fast_search_fn", "exact_search_fn", "check_methods"]

@dataclass(frozen=True)
class Method:
    name: str
    label: str
    metrics: tuple[str, ...] | None  # None: not a VPS search (the prior)
    skyline: bool = False
    #: the configuration of :data:`semvps.CONFIGS` it runs (None: the evaluation's own, ``auto`` by default)
    config: str | None = None
    #: the stated accuracies the prior carries, as a share of the honest ones (0.5: 2x too optimistic)
    accuracy_scale: float = 1.0


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("combined", "VPS combined (eq. 20)", ("dice", "jaccard", "bf")),
    Method("paper-likelihood", "combined, the paper's pick (likelihood argmax)", ("dice", "jaccard", "bf"),
           config="paper-likelihood"),
    Method("paper-imu", "combined, paper's fixed space (40 m, ±30°)", ("dice", "jaccard", "bf"), config="paper-imu"),
    Method("optimistic", "combined, stated accuracy 2x too optimistic", ("dice", "jaccard", "bf"), accuracy_scale=0.5),
    Method("optimistic-likelihood", "the paper's pick, stated accuracy 2x too optimistic", ("dice", "jaccard", "bf"),
           config="paper-likelihood", accuracy_scale=0.5),
    Method("dice", "Dice only", ("dice",), config="dice"),
    Method("jaccard", "Jaccard only", ("jaccard",), config="jaccard"),
    Method("bf", "BF only", ("bf",), config="bf"),
    Method("skyline", "Skyline matching [21]", ("dice", "jaccard", "bf"), skyline=True, config="skyline"),
    Method("gnss", "GNSS/IMU prior (NMEA)", None),
)}
ALL_METHODS: tuple[str, ...] = tuple(METHODS)
#: what ``semvps evaluate --methods all`` (the default) runs: every method but
#: ``optimistic-likelihood``, the trust report's comparison for the optimistic prior (named to run it)
DEFAULT_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m != "optimistic-likelihood")
VPS_METHODS: tuple[str, ...] = ("combined", "paper-likelihood", "paper-imu", "optimistic", "dice", "jaccard", "bf", "skyline")


def check_methods(methods) -> tuple[str, ...]:
    ms = tuple(methods)
    bad = [m for m in ms if m not in METHODS]
    if bad or not ms:
        raise ValueError(f"unknown methods {bad} (choose from {', '.join(METHODS)})")
    if "combined" not in ms:
        ms = ("combined", *ms)  # the posterior, status and calibration need it
    return ms


class SearchFn(Protocol):
    name: str

    def __call__(self, query: np.ndarray, intrinsics, candidates, panoramas, *, n_classes: int,
                 params: LikelihoodParams, caster) -> SearchResult: ...


def fast_available() -> bool:
    try:
        from ..search.fast import fast_search  # noqa: F401
    except Exception:  # an unfinished module may fail in any way at import
        return False
    return True


@dataclass
class _Fn:
    name: str
    fn: Callable

    def __call__(self, query, intrinsics, candidates, panoramas, *, n_classes, params, caster):
        return self.fn(query, intrinsics, candidates, panoramas, n_classes=n_classes, params=params, caster=caster)


def fast_search_fn(pano_res_deg: float = 0.25, top_k: int = 32, **kw) -> SearchFn:
    """The fast matcher (:func:`semvps.search.fast.fast_search`) over the candidate set's own
    pitch/roll grid (for ``paper-imu`` the IMU's single value)."""
    from ..search.fast import fast_search

    def run(query, intrinsics, candidates, panoramas, *, n_classes, params, caster):
        return fast_search(query, intrinsics, candidates, panoramas, n_classes=n_classes, params=params, top_k=top_k,
                           pano_res_deg=pano_res_deg, caster=caster, **kw)

    return _Fn("fast", run)


def exact_search_fn(pano_res_deg: float = 0.25) -> SearchFn:
    """The exhaustive reference (:func:`semvps.search.exact.exact_search`); hours on paper-imu."""
    from ..search.exact import exact_search

    def run(query, intrinsics, candidates, panoramas, *, n_classes, params, caster):
        return exact_search(caster, query, intrinsics, candidates, n_classes=n_classes, params=params,
                            pano_res_deg=pano_res_deg, panoramas=panoramas)

    return _Fn("exact", run)


def resolve_search(search="auto", pano_res_deg: float = 0.25) -> SearchFn:
    """``"auto"`` (fast if importable, else exact) | ``"fast"`` | ``"exact"`` | a callable."""
    if callable(search):
        if not hasattr(search, "name"):
            return _Fn(getattr(search, "__name__", "custom"), search)
        return search
    if search == "auto":
        search = "fast" if fast_available() else "exact"
    if search == "fast":
        if not fast_available():
            raise ValueError("the fast matcher (semvps.search.fast) cannot be imported; use search='exact' on a small preset")
        return fast_search_fn(pano_res_deg)
    if search == "exact":
        return exact_search_fn(pano_res_deg)
    raise ValueError(f"search must be 'auto', 'fast', 'exact' or a callable, got {search!r}")
