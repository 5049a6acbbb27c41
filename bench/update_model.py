"""Model-update benchmark (issue 15 item 4): change detection from localized queries.

A thin wrapper of :func:`semvps.evaluate.updates.update_study` (the study and its measures
are documented there): on the synthetic street city (``--city-seed``), ``--n-queries``
phone-like queries along one street go through :func:`semvps.update.update_model`; precision
and recall of the changed faces against the reality's truth, wrong facade pixels at
``--n-heldout`` held-out views before / after, and ``--n-new`` new queries on the original
vs the updated model.

Run: ``.venv/bin/python bench/update_model.py [--city-seed 0] [--n-queries 40] [--n-heldout 20]
[--n-new 15] [--config auto] [--seed 0] [--out-dir out/evaluation] [--overwrite]``; the study's
result is OUT_DIR/updates/<scenario>-<city seed>.json (kept on a rerun with the same parameters
unless --overwrite; its plot in OUT_DIR/updates/img/, or --plots DIR), and the same JSON
with the machine's description goes to bench/results/<--out>.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

from semvps.evaluate.updates import result_path, update_study  # noqa: E402


def _progress(done: int, total: int, msg: str) -> None:
    print(f"[{done}/{total}] {msg}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-queries", type=int, default=40)
    ap.add_argument("--n-heldout", type=int, default=20)
    ap.add_argument("--n-new", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", default="street", help="street | foliage | alley")
    ap.add_argument("--city-seed", type=int, default=None, help="default: the scenario's (semvps.evaluate.updates.DEFAULT_CITY_SEED)")
    ap.add_argument("--config", default="auto")
    ap.add_argument("--street", default="auto", help="auto (most changed facades) or AXIS:CENTER_M, e.g. 0:-42")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--fov-deg", type=float, default=120.0)
    ap.add_argument("--plots", type=Path, default=None, help="plot folder (default OUT_DIR/updates/img)")
    ap.add_argument("--out", default="update_model", help="name of the JSON in bench/results/")
    ap.add_argument("--out-dir", default="out/evaluation", help="the evaluation run folder the study writes into")
    ap.add_argument("--overwrite", action="store_true", help="redo the study even when OUT_DIR holds its result")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    ap.add_argument("--dump", type=Path, default=None, help="pickle the queries and localizations here (for re-running the evidence stage)")
    a = ap.parse_args(argv)
    try:
        out = update_study(a.city_seed, a.n_queries, a.n_heldout, a.n_new, a.seed, a.out_dir, config=a.config,
                           scenario=a.scenario, overwrite=a.overwrite, progress=None if a.quiet else _progress,
                           plots=a.plots if a.plots is not None else True, street=a.street, width_px=a.width,
                           fov_deg=a.fov_deg, dump=a.dump)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    p = write_json(a.out, {k: v for k, v in out.items() if k != "machine"})
    det, held, nq = out["detection"], out["heldout"], out["new_queries"]

    def f(v, nd=3):
        return "nan" if v is None else f"{v:.{nd}f}"

    print(f"frames used {out['frames_used']}/{out['queries']}; train loc. error median {out['train_localization_error_m']}")
    print(f"detection: {det['predicted']} predicted, precision {f(det['precision'])} (right class {f(det['precision_right_class'])}), "
          f"recall(seen) {f(det['recall_seen'])}, recall(seen by 2+) {f(det['recall_seen_2_views'])}; "
          f"area: P {f(det['precision_area'])} R {f(det['recall_seen_area'])}; changed seen {det['changed_seen']} "
          f"FP {det['false_positives_by_pair']}")
    print(f"held-out facade pixels wrong: before {f(held['wrong_share_before'], 4)} after {f(held['wrong_share_after'], 4)} "
          f"(ratio {f(held['after_over_before'])}); unchanged faces wrong after {f(held['unchanged_wrong_share_after'], 5)}")
    print(f"new queries: original {nq['original']}\n             updated  {nq['updated']}")
    print(f"timing {out['timing_s']}; wrote {p} and {result_path(a.out_dir, out['city_seed'], a.scenario)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
