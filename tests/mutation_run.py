"""`make mutation`: mutmut on the core decision modules, each against its own fast unit tests.

Not a test (pytest collects ``test_*.py`` only) and not in ``make test`` (minutes per module).
For each module of :data:`MODULES` a scratch project is made under ``out/mutation/<name>/``
(a copy of ``src/`` and ``tests/`` and a ``pyproject.toml`` holding only ``[tool.mutmut]``:
mutate that one file, run those tests), mutmut runs there, and its verdicts are collected into
``out/mutation/summary.json`` and printed as a table: killed / total and every survivor.

    python tests/mutation_run.py [NAME ...]      # all modules, or the named ones

To add a module (the posterior pick, the escalation plan, ...), add a line to MODULES: its
source file and the pytest arguments selecting its fast tests (seconds, no scenes rendered).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "out" / "mutation"

#: name -> (file to mutate, pytest arguments selecting its fast unit tests)
MODULES: dict[str, tuple[str, list[str]]] = {
    "uncertainty": ("src/semvps/uncertainty.py", ["tests/test_uncertainty.py"]),
    "region": ("src/semvps/search/region.py",
               ["tests/test_region.py", "-k", "not compass_free_finds and not inside_a_building"]),
    "likelihood": ("src/semvps/likelihood.py",
                   ["tests/test_likelihood_params.py", "tests/test_candidates_likelihood.py", "-k", "likelihood"]),
    "metrics": ("src/semvps/metrics.py", ["tests/test_metrics.py"]),
    "prior_density": ("src/semvps/pipeline/prior_density.py", ["tests/test_pipeline.py"]),
    "basins": ("src/semvps/pipeline/basins.py", ["tests/test_pipeline.py"]),
}


def _toml_list(xs: list[str]) -> str:
    return "[" + ", ".join(json.dumps(x) for x in xs) + "]"


def prepare(name: str) -> Path:
    """The scratch project of one module (fresh each run: mutmut caches by file content)."""
    path, tests = MODULES[name]
    work = OUT / name
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", ".pytest_cache")
    shutil.copytree(REPO / "src", work / "src", ignore=ignore)
    shutil.copytree(REPO / "tests", work / "tests", ignore=ignore)
    shutil.copy2(REPO / "README.md", work / "README.md")  # tests/test_region.py reads the README's figures
    (work / "pyproject.toml").write_text(
        "[tool.mutmut]\n"
        'source_paths = ["src/"]\n'
        'also_copy = ["README.md"]\n'
        f"only_mutate = {_toml_list([path])}\n"
        f"pytest_add_cli_args_test_selection = {_toml_list(tests)}\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-p", "no:randomly", "-q"]\n'
        "timeout_multiplier = 15.0\n")
    return work


def _diffs(mutated: Path, names: list[str]) -> dict[str, str]:
    """Each mutant's changed lines, from mutmut's mutated copy (one ``x_<function>__mutmut_<n>`` per mutant
    beside ``..._orig``); ``mutmut show`` does the same, one process per mutant."""
    import ast
    import difflib

    src = mutated.read_text()
    funcs = {n.name: ast.get_source_segment(src, n) for n in ast.walk(ast.parse(src))
             if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    out = {}
    for k in names:
        fn = k.rsplit(".", 1)[-1]
        orig, mut = funcs.get(fn.rsplit("__mutmut_", 1)[0] + "__mutmut_orig"), funcs.get(fn)
        if orig is None or mut is None:
            out[k] = "?"
            continue
        d = difflib.unified_diff(orig.splitlines()[1:], mut.splitlines()[1:], lineterm="", n=0)
        out[k] = "\n".join(ln for ln in d if ln[:1] in "+-" and not ln.startswith(("+++", "---")))
    return out


def run(name: str, max_children: int) -> dict:
    work = prepare(name)
    mutmut = Path(sys.executable).with_name("mutmut")
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    t0 = time.monotonic()
    r = subprocess.run([str(mutmut), "run", "--max-children", str(max_children)], cwd=work, env=env,
                       capture_output=True, text=True)
    seconds = time.monotonic() - t0
    (work / "run.log").write_text(r.stdout + r.stderr)
    if r.returncode != 0:
        raise SystemExit(f"mutmut failed on {name} (exit {r.returncode}); see {work / 'run.log'}:\n{r.stderr[-2000:]}")
    res = subprocess.run([str(mutmut), "results", "--all", "true"], cwd=work, env=env, capture_output=True, text=True)
    verdicts = dict(re.findall(r"^\s+(\S+): (.+)$", res.stdout, re.M))
    counts: dict[str, int] = {}
    for v in verdicts.values():
        counts[v] = counts.get(v, 0) + 1
    # "no tests" (no selected test runs the function) counts as a survivor: the ratio is killed / all
    killed = counts.get("killed", 0) + counts.get("timeout", 0)
    tested = len(verdicts) - counts.get("skipped", 0)
    survivors = sorted(k for k, v in verdicts.items() if v not in ("killed", "timeout"))
    diffs = _diffs(work / "mutants" / MODULES[name][0], survivors)
    return {"module": MODULES[name][0], "tests": MODULES[name][1], "seconds": round(seconds, 1), "counts": counts,
            "mutants": len(verdicts), "killed": killed, "kill_ratio": round(killed / tested, 4) if tested else None,
            "survivors": {k: {"status": verdicts[k], "diff": diffs[k]} for k in survivors}}


def main(argv: list[str]) -> int:
    names = argv or list(MODULES)
    unknown = [n for n in names if n not in MODULES]
    if unknown:
        raise SystemExit(f"unknown module(s) {unknown}: known {', '.join(MODULES)}")
    max_children = int(os.environ.get("MUTATION_CHILDREN", "2"))
    OUT.mkdir(parents=True, exist_ok=True)
    summary_path = OUT / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    for n in names:
        summary[n] = run(n, max_children)
        tmp = summary_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(summary, indent=1))
        os.replace(tmp, summary_path)
        s = summary[n]
        print(f"{n:12s} {s['killed']:4d} / {s['mutants']:4d} killed  ({s['kill_ratio']:.1%})  {s['seconds']:.0f} s  "
              f"{s['counts']}", flush=True)
        for k, v in s["survivors"].items():
            print(f"    {v['status']:10s} {k}\n        " + v["diff"].replace("\n", "\n        "))
    print(f"summary: {summary_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
