"""Monte-Carlo study of segmentation error vs positioning error (paper §4.4, Fig. 6).

Each draw: a query location (truth and a GNSS/IMU prior as in :mod:`.scenarios`), its
*ideal* image (the candidate image rendered from the model at the exact truth: no
reality/model discrepancy, as the paper takes it), an elastic distortion of it
(:mod:`.noise`) with a random strength ``alpha = alpha_max * u²`` (u uniform; sigma
fixed), and the combined method's position from the distorted image.  Recorded per draw:

* ``regional`` error = 1 - mean(Dice, Jaccard) of the distorted image against the ideal
  one (eq. 9-14 with the paper's weighting; the ideal image in the candidate's role);
* ``contour`` error = 1 - BF (eq. 15-18, default threshold);
* ``pixel``: the plain share of differing pixels (for reference);
* the horizontal and yaw errors of the estimate.

To study segmentation alone, the prior is redrawn until the truth lies inside the search
disc and yaw range (the evaluation itself never does this).  Several draws share a
location (``draws_per_location``), so the candidate set and the panorama cache are reused.

:func:`breakdown` finds the segmentation error at which positioning breaks down: a
logistic fit of success (error <= ``threshold_m``, default 5 m) against the error level,
at 50 % success, plus the first binned level (5 % bins) whose success rate is below 50 %.
The paper finds 20 % (contour) and 25 % (regional).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import atomic_write_json, atomic_write_text
from ..likelihood import PAPER_TABLE_I, LikelihoodParams
from ..search.candidates import SearchPreset, get_preset, make_candidates
from ..search.panoramas import RenderedPanoramas
from .methods import resolve_search
from .noise import DEFAULT_SIGMA_PX, elastic_distort, segmentation_errors
from .scenarios import SCENARIOS, draw_query, query_rng

__all__ = ["DEFAULT_ALPHA_MAX_PX", "MonteCarloResult", "montecarlo", "breakdown", "load_montecarlo", "plot_fig6"]

#: alpha = DEFAULT_ALPHA_MAX_PX * u² spans regional errors of ~0-50 % at 250x188 (sigma 6 px).
DEFAULT_ALPHA_MAX_PX = 2400.0
#: Query indices of Monte-Carlo locations start here (disjoint from the evaluation's).
_INDEX_BASE = 10_000
_FIELDS = ("scenario", "location", "draw", "alpha_px", "sigma_px", "regional", "contour", "pixel", "dice", "jaccard", "bf",
           "horizontal_error_m", "yaw_error_deg", "gnss_error_m", "time_s")


@dataclass
class MonteCarloResult:
    out_dir: Path
    config: dict
    draws: list[dict]
    breakdown: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"config": self.config, "breakdown": self.breakdown, "n_draws": len(self.draws), "files": self.files}


def _logistic_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float] | None:
    """Maximum-likelihood p(success) = 1 / (1 + exp(-(a + b x))); None when degenerate."""
    from scipy.optimize import minimize

    if len(x) < 5 or y.all() or not y.any():
        return None

    def nll(p):
        z = p[0] + p[1] * x
        return float(np.sum(np.logaddexp(0.0, z) - y * z))

    r = minimize(nll, np.array([2.0, -10.0]), method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000})
    return float(r.x[0]), float(r.x[1])


def breakdown(draws: list[dict], key: str = "regional", threshold_m: float = 5.0, bin_width: float = 0.05,
              min_per_bin: int = 5) -> dict:
    """Where positioning breaks down along segmentation error ``key`` (see the module docs)."""
    x = np.array([d[key] for d in draws], float)
    e = np.array([d["horizontal_error_m"] for d in draws], float)
    ok = e <= threshold_m
    out: dict = {"key": key, "threshold_m": threshold_m, "n": int(len(x))}
    fit = _logistic_fit(x, ok.astype(float))
    x50 = None
    if fit is not None and fit[1] < 0:
        x50 = -fit[0] / fit[1]
    out["logistic"] = None if fit is None else {"a": fit[0], "b": fit[1], "level_50": x50}
    bins = []
    first_below = None
    if len(x):
        edges = np.arange(0.0, max(float(x.max()), bin_width) + bin_width, bin_width)
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (x >= lo) & (x < hi)
            if sel.sum() == 0:
                continue
            b = {"lo": float(lo), "hi": float(hi), "n": int(sel.sum()), "median_error_m": float(np.median(e[sel])),
                 "p90_error_m": float(np.percentile(e[sel], 90)), "success": float(ok[sel].mean())}
            bins.append(b)
            if first_below is None and b["n"] >= min_per_bin and b["success"] < 0.5:
                first_below = b["lo"]
    out["bins"] = bins
    out["first_bin_below_half"] = first_below
    out["level"] = x50 if x50 is not None and 0 <= x50 <= 1 else first_below
    return out


def _csv(draws: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_FIELDS, extrasaction="ignore")
    w.writeheader()
    for d in draws:
        w.writerow({k: (f"{d[k]:.6g}" if isinstance(d.get(k), float) else d.get(k)) for k in _FIELDS})
    return buf.getvalue()


def montecarlo(
    n_draws: int = 1000,
    scenarios=SCENARIOS,
    *,
    draws_per_location: int = 10,
    alpha_max_px: float = DEFAULT_ALPHA_MAX_PX,
    sigma_px: float = DEFAULT_SIGMA_PX,
    seed: int = 0,
    preset: str | SearchPreset = "paper-imu",
    out_dir: str | Path = "out/montecarlo",
    search="auto",
    params: LikelihoodParams = PAPER_TABLE_I,
    working_width_px: int = 250,
    pano_res_deg: float = 0.25,
    threshold_m: float = 5.0,
    plots: bool = True,
    overwrite: bool = False,
    progress=None,
) -> MonteCarloResult:
    """``n_draws`` distorted queries (see the module docs); writes draws.csv, montecarlo.json and fig6.png."""
    from ..citymodel import synthetic
    from ..render import RayCaster

    scenarios = tuple(scenarios)
    bad = [s for s in scenarios if s not in SCENARIOS]
    if bad or not scenarios:
        raise ValueError(f"unknown scenarios {bad} (choose from {', '.join(SCENARIOS)})")
    if int(n_draws) < 1 or int(draws_per_location) < 1:
        raise ValueError("n_draws and draws_per_location must be >= 1")
    if not (alpha_max_px >= 0 and sigma_px > 0):
        raise ValueError("alpha_max_px must be >= 0 and sigma_px > 0")
    preset = get_preset(preset) if isinstance(preset, str) else preset
    fn = resolve_search(search, pano_res_deg)
    out = Path(out_dir)
    cfg = {"n_draws": int(n_draws), "scenarios": list(scenarios), "draws_per_location": int(draws_per_location),
           "alpha_max_px": float(alpha_max_px), "sigma_px": float(sigma_px), "alpha_law": "alpha_max * u^2, u ~ U(0, 1)",
           "seed": int(seed), "preset": str(preset.name), "search": fn.name, "params": params.to_dict(),
           "working_width_px": working_width_px, "pano_res_deg": pano_res_deg, "threshold_m": threshold_m,
           "ideal_image": "model rendered at the exact truth", "prior": "as the evaluation, redrawn until the truth is in the search space"}
    jl = out / "draws.jsonl"
    done: dict[tuple, dict] = {}
    cfg_path = out / "config.json"
    if cfg_path.exists() and not overwrite:
        old = json.loads(cfg_path.read_text())
        same = {k: v for k, v in old.items() if k != "n_draws"} == {k: v for k, v in cfg.items() if k != "n_draws"}
        if not same:
            raise ValueError(f"{out} holds a Monte-Carlo run with a different configuration; use another folder or overwrite=True")
        if jl.exists():
            for line in jl.read_text().splitlines():
                if line.strip():
                    d = json.loads(line)
                    done[(d["location"], d["draw"])] = d
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(cfg_path, cfg)
    if overwrite and jl.exists():
        jl.unlink()
    n_loc = math.ceil(int(n_draws) / int(draws_per_location))
    cities: dict = {}
    casters: dict = {}
    draws: list[dict] = []
    t_all = time.perf_counter()
    try:
        with open(jl, "a") as fh:
            k_draw = 0
            for loc in range(n_loc):
                sc = scenarios[loc % len(scenarios)]
                n_here = min(int(draws_per_location), int(n_draws) - loc * int(draws_per_location))
                keys = [(loc, j) for j in range(n_here)]
                if all(k in done for k in keys):
                    draws.extend(done[k] for k in keys)
                    k_draw += n_here
                    if progress:
                        progress(k_draw, int(n_draws), f"location {loc} (kept)")
                    continue
                if sc not in cities:
                    cities[sc] = synthetic.make_city(sc, int(seed))
                    casters[sc] = RayCaster(cities[sc].model)
                city, rc = cities[sc], casters[sc]
                idx = _INDEX_BASE + loc
                q = draw_query(city, sc, idx, seed=int(seed), model_caster=rc, reality_caster=None,
                               working_width_px=working_width_px, source="model", within=preset)
                cands = make_candidates(rc, q.prior, preset)
                cache = RenderedPanoramas(rc, cache_size=16384)
                rng = query_rng(int(seed), sc, idx, stream=2)
                n = city.model.class_set.n
                for j in range(n_here):
                    u = float(rng.random())
                    alpha = float(alpha_max_px) * u * u
                    dist = elastic_distort(q.query, alpha, sigma_px, rng)
                    if (loc, j) in done:
                        d = done[(loc, j)]
                    else:
                        se = segmentation_errors(dist, q.query, n)
                        t0 = time.perf_counter()
                        if len(cands.positions_m):
                            res = fn(dist, q.intrinsics, cands, cache, n_classes=n, params=params, caster=rc)
                            best = res.best_pose
                        else:
                            best = q.prior
                        dt = time.perf_counter() - t0
                        err = math.hypot(best.position_m[0] - q.truth.position_m[0], best.position_m[1] - q.truth.position_m[1])
                        yerr = float((best.yaw_deg - q.truth.yaw_deg + 180.0) % 360.0 - 180.0)
                        d = {"scenario": sc, "location": loc, "draw": j, "alpha_px": alpha, "sigma_px": float(sigma_px), **se,
                             "horizontal_error_m": float(err), "yaw_error_deg": yerr, "gnss_error_m": q.gnss_error_m,
                             "time_s": dt}
                        fh.write(json.dumps(d) + "\n")
                        fh.flush()
                    draws.append(d)
                    k_draw += 1
                    if progress:
                        progress(k_draw, int(n_draws), f"{sc} location {loc}: alpha {alpha:.0f}, regional {d['regional']:.0%}, "
                                                       f"error {d['horizontal_error_m']:.1f} m")
    finally:
        for rc in casters.values():
            rc.close()
    bd = {"regional": breakdown(draws, "regional", threshold_m), "contour": breakdown(draws, "contour", threshold_m),
          "pixel": breakdown(draws, "pixel", threshold_m)}
    res = MonteCarloResult(out, cfg, draws, bd)
    res.files["csv"] = str(atomic_write_text(out / "draws.csv", _csv(draws)))
    if plots:
        res.files["fig6"] = str(plot_fig6(out / "fig6.png", draws, bd))
    res.config["wall_s"] = time.perf_counter() - t_all
    res.files["json"] = str(atomic_write_json(out / "montecarlo.json", res.to_json()))
    return res


def load_montecarlo(out_dir: str | Path) -> MonteCarloResult:
    d = Path(out_dir)
    cfg = json.loads((d / "config.json").read_text())
    draws = [json.loads(x) for x in (d / "draws.jsonl").read_text().splitlines() if x.strip()]
    js = d / "montecarlo.json"
    meta = json.loads(js.read_text()) if js.exists() else {}
    thr = cfg.get("threshold_m", 5.0)
    bd = {k: breakdown(draws, k, thr) for k in ("regional", "contour", "pixel")}
    cfg["wall_s"] = meta.get("config", {}).get("wall_s")
    return MonteCarloResult(d, cfg, draws, bd, meta.get("files", {}))


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (imported only when plotting)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_fig6(path, draws: list[dict], bd: dict) -> Path:
    """Fig. 6: positioning error against contour-based and regional-based segmentation error."""
    from ..io import atomic_write

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    e = np.array([d["horizontal_error_m"] for d in draws], float)
    sc = np.array([d["scenario"] for d in draws])
    colors = {"street": "#2b83ba", "foliage": "#1a9641", "alley": "#d7191c"}
    top = max(45.0, float(np.percentile(e, 99)) if len(e) else 45.0)
    for ax, key, title, paper in ((axes[0], "contour", "contour-based error (1 - BF)", 0.20),
                                  (axes[1], "regional", "regional-based error (1 - mean(Dice, Jaccard))", 0.25)):
        x = np.array([d[key] for d in draws], float)
        for s, c in colors.items():
            m = sc == s
            if m.any():
                ax.scatter(x[m] * 100, np.minimum(e[m], top), s=10, alpha=0.6, color=c, label=s, linewidths=0)
        b = bd[key]["bins"]
        if b:
            ax.plot([100 * (q["lo"] + q["hi"]) / 2 for q in b], [q["median_error_m"] for q in b], "k-", lw=2, label="median per 5 % bin")
        ax.axvspan(20, 25, color="orange", alpha=0.15, label="paper: breakdown 20-25 %")
        lvl = bd[key].get("level")
        if lvl is not None:
            ax.axvline(100 * lvl, color="k", ls="--", lw=1.2, label=f"ours: 50 % success at {100 * lvl:.0f} %")
        ax.axhline(5.0, color="grey", ls=":", lw=1)
        ax.set_xlabel(f"{title} (%)")
        ax.set_title(title, fontsize=10)
        ax.set_ylim(0, top * 1.03)
    axes[0].set_ylabel("horizontal positioning error (m)")
    axes[1].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"Monte-Carlo: positioning error vs segmentation error ({len(draws)} elastic distortions; Fig. 6)", fontsize=11)
    p = atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
    plt.close(fig)
    return p
