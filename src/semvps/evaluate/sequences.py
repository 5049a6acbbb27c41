"""Sequences in the evaluation (``semvps evaluate --sequences``): single-frame vs online vs
smoothed localization on the same frames of synthetic walks and a photo burst, reality ≠
model, with VIO drift, a slowly varying GNSS canyon bias and an IMU yaw bias
(:mod:`semvps.track.sequences`).  Every frame goes through :meth:`semvps.Localizer.localize`
with the ``auto`` configuration; the sequence through :func:`semvps.track.track`.

Resumable: each case's result is ``RUN/sequences/<case>.json`` (atomic), kept on a rerun.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..io import atomic_write_json
from ..track.sequences import NARROW_CAMERA, SequenceSpec

__all__ = ["SEQUENCE_CASES", "sequence_study", "sequences_markdown", "load_sequences"]

#: name -> (scenario, spec, what it shows)
SEQUENCE_CASES: dict[str, tuple[str, SequenceSpec, str]] = {
    "street": ("street", SequenceSpec(scenario="street", n_frames=15, spacing_m=5.0, dt_s=3.0),
               "narrow forward camera (~55°), straight canyon, frames 5 m apart"),
    "alley": ("alley", SequenceSpec(scenario="alley", n_frames=15, spacing_m=3.0, dt_s=2.0, street_index=8, lateral_offset_m=0.0,
                                    start_m=-40.0, gnss_bias_sigma_m=15.0),
              "narrow camera, repetitive alley facades, frames 3 m apart, GNSS bias σ 15 m"),
    "burst": ("street", SequenceSpec(scenario="street", n_frames=12, burst=True, dt_s=1.0, burst_yaw_step_deg=30.0),
              "a photo burst at one spot: the user turns around, 30° per photo"),
    # issue 23: a forward-facing vehicle camera on a straight street gives little along-street
    # information per frame; the odometry must carry it
    "street_drive": ("street", SequenceSpec(scenario="street", n_frames=12, spacing_m=10.0, dt_s=1.0, lateral_offset_m=-3.0,
                                            heading_jitter_deg=1.0, motion_mode="vehicle"),
                     "vehicle drive, narrow forward camera, straight street, frames 10 m apart (1 s), odometry"),
    "alley_drive": ("alley", SequenceSpec(scenario="alley", n_frames=10, spacing_m=10.0, dt_s=1.5, street_index=8,
                                          lateral_offset_m=0.0, start_m=-50.0, heading_jitter_deg=1.0,
                                          gnss_bias_sigma_m=15.0, motion_mode="vehicle"),
                    "vehicle drive, narrow forward camera, alley, frames 10 m apart, odometry, GNSS bias σ 15 m"),
}


def sequence_study(cases=tuple(SEQUENCE_CASES), seed: int = 0, out_dir: str | Path = "out/evaluation", *,
                   overwrite: bool = False, progress=None) -> dict:
    """Run each case (or keep its stored result) and return ``{case: result}``."""
    import semvps
    from ..citymodel import synthetic
    from ..citymodel.phone import dynamic_as_void
    from ..render import RayCaster
    from ..track.sequences import evaluate_sequence, make_sequence

    bad = [c for c in cases if c not in SEQUENCE_CASES]
    if bad:
        raise ValueError(f"unknown sequence cases {bad} (choose from {', '.join(SEQUENCE_CASES)})")
    d = Path(out_dir) / "sequences"
    out: dict = {}
    for k, name in enumerate(cases):
        path = d / f"{name}.json"
        if path.exists() and not overwrite:
            out[name] = json.loads(path.read_text())
            continue
        scen, spec, what = SEQUENCE_CASES[name]
        city = synthetic.make_city(scen, int(seed))
        t0 = time.perf_counter()
        with semvps.Localizer(city.model) as loc, RayCaster(dynamic_as_void(city.reality)) as rc:
            seq = make_sequence(city, loc.caster, rc, spec, seed=int(seed), camera=NARROW_CAMERA)
            r = evaluate_sequence(loc, seq, semvps.CONFIGS["auto"])
        r.update(case=name, scenario=scen, what=what, seed=int(seed), wall_s=time.perf_counter() - t0,
                 camera={"fx": NARROW_CAMERA.fx, "width": NARROW_CAMERA.width, "height": NARROW_CAMERA.height})
        atomic_write_json(path, r)
        out[name] = r
        if progress:
            progress(k + 1, len(cases), f"sequence {name}: smoothed {r['methods']['smoothed']['mean_m']:.2f} m")
    return out


def load_sequences(run_dir: str | Path) -> dict:
    d = Path(run_dir) / "sequences"
    return {p.stem: json.loads(p.read_text()) for p in sorted(d.glob("*.json"))} if d.exists() else {}


def sequences_markdown(res: dict) -> str:
    """Per-frame errors, single vs online vs smoothed on the same frames, and the along/cross split."""
    if not res:
        return ""
    L = ["| case | frames | method | mean (m) | median (m) | along-track median (m) | cross-track median (m) | "
         "yaw mean (°) | 68 % radius holds truth | cost / frame (s, median) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in res.items():
        n = len(r["methods"]["single"]["errors_m"])
        for m in ("gnss", "single", "online", "smoothed"):
            v = r["methods"][m]
            cov = "" if v.get("coverage68") is None else f"{100 * v['coverage68']:.0f} %"
            cost = {"single": r["cost_s"]["single_median"], "online": r["cost_s"]["sequence_median"]}.get(m)
            L.append(f"| {name} | {n} | {m} | {v['mean_m']:.2f} | {v['median_m']:.2f} | {v['along_median_m']:.2f} | "
                     f"{v['cross_median_m']:.2f} | {v['yaw_mean_deg']:.2f} | {cov} | {'' if cost is None else f'{cost:.2f}'} |")
    L.append("")
    for name, r in res.items():
        o = r["filter"].get("odometry", {})
        th = o.get("yaw_offset_deg")
        sc = o.get("scale")
        L.append(f"- **{name}** ({r['what']}): smoothed / single-frame mean error = "
                 f"{r['methods']['smoothed']['mean_m'] / max(r['methods']['single']['mean_m'], 1e-9):.2f}; cost per frame in the "
                 f"sequence / single-frame = {r['cost_s']['ratio']:.2f}; odometry yaw offset estimated "
                 f"{float('nan') if th is None else th:.1f}° (true {r['vio_yaw_offset_true_deg']:.1f}°), scale "
                 f"{float('nan') if sc is None else sc:.3f}.")
    # the 68 % radius' coverage pooled over every frame of the study (one track's frames are
    # correlated: a case alone says little), and what the sequences are for, per case
    pooled = []
    for m in ("online", "smoothed"):
        n = sum(len(r["methods"][m]["errors_m"]) for r in res.values())
        k = sum((r["methods"][m]["coverage68"] or 0.0) * len(r["methods"][m]["errors_m"]) for r in res.values())
        pooled.append(f"{m} {100 * k / max(n, 1):.0f} % of {n} frames")
    L.append(f"- 68 % radius holds the truth, pooled over the cases: {'; '.join(pooled)}.")
    worse = [name for name, r in res.items() if r["methods"]["smoothed"]["mean_m"] > r["methods"]["single"]["mean_m"]]
    L.append("- smoothed mean error <= the single frames' on every case" if not worse else
             f"- smoothed mean error above the single frames' on: {', '.join(worse)}")
    return "\n".join(L)
