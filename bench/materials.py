"""What materials buy (issue 13 item 4), measured on the same queries.

The material-labelled synthetic model with paper-palette queries, the same model with its
materials stripped (LoD2-like) with queries from a generic (Cityscapes) segmenter, and
skyline matching, all with ``CONFIGS["auto"]`` and the prior's stated accuracies; plus the
foliage scenario with the class-compatibility rule on vs off. See
:mod:`semvps.evaluate.materials`.

Run: ``.venv/bin/python bench/materials.py [--queries N] [--scenarios street,foliage,alley] [--out DIR]``
-> DIR (default out/materials: one JSON record per query, resumable), bench/results/materials.json
and the Markdown table on stdout (DIR/materials.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

from semvps.evaluate.materials import materials_markdown, materials_study  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=6, help="queries per scenario (default 6)")
    ap.add_argument("--scenarios", default="street,foliage,alley")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/materials", help="run folder (records are kept between runs)")
    ap.add_argument("--overwrite", action="store_true", help="redo every query")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()

    def progress(done, total, msg):
        print(f"[{done}/{total}] {time.perf_counter() - t0:6.0f} s  {msg}", file=sys.stderr, flush=True)

    res = materials_study(tuple(s.strip() for s in a.scenarios.split(",") if s.strip()), n_queries=a.queries, seed=a.seed,
                          out_dir=a.out, overwrite=a.overwrite, progress=progress)
    md = materials_markdown(res)
    p = write_json("materials", {"command": "bench/materials.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                                 "config": res["config"], "summary": res["summary"], "timing_s": res["timing_s"],
                                 "markdown": md})
    print(md)
    print(f"(records in {a.out}; summary in {p})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
