"""The README tells the truth: its Python example runs as written, and the defaults it states are the code's."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _section(title: str) -> str:
    text = README.read_text()
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## )", text, re.S | re.M)
    assert m, f"README has no section {title!r}"
    return m.group(1)


def _blocks(section: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", section, re.S)


def test_python_api_example_runs_as_written(tmp_path):
    sec = _section("Python API")
    (bash,) = _blocks(sec, "bash")
    (py,) = _blocks(sec, "python")
    args = shlex.split(bash.strip())
    assert args[0] == "semvps"
    exe = Path(sys.executable).with_name("semvps")
    subprocess.run([str(exe), *args[1:]], cwd=tmp_path, check=True, capture_output=True, timeout=300)
    r = subprocess.run([sys.executable, "-c", py], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    first = r.stdout.splitlines()[0]
    assert first.startswith("ok "), r.stdout
    # the answer is the rendered pose (835955.1, 818403.8) in local coordinates (origin 836000, 818500)
    xy = [float(v) for v in re.findall(r"-?\d+\.\d+", first)[:2]]
    assert abs(xy[0] - (-44.9)) < 1.0 and abs(xy[1] - (-96.2)) < 1.0, first
    assert "'radius_m': 16.08" in r.stdout and "'yaw_range_deg': 30.0" in r.stdout, r.stdout


def test_auto_is_the_default_the_readme_states():
    import inspect as ins

    import semvps
    from semvps import cli
    from semvps.search import region as rg

    text = README.read_text()
    assert "The CLI, the Python API, the service and `semvps evaluate` search, by default" in text
    assert semvps.DEFAULT_CONFIG.region == "auto" and semvps.CONFIGS["auto"] is semvps.DEFAULT_CONFIG
    for fn in (cli.localize, cli.demo, cli.evaluate):
        assert ins.signature(fn).parameters["preset"].default.default == "auto", fn.__name__
    from semvps.evaluate.run import evaluate

    assert ins.signature(evaluate).parameters["preset"].default == "auto"
    # the figures the README states
    assert "2.01·A" in text and "[10 m, 150 m]" in text and "±min(180°, 3·Y)" in text and "40 m" in text
    assert rg.radius_from_accuracy_m(10.0)[0] == pytest.approx(20.10, abs=0.01)
    assert rg.MIN_RADIUS_M == 10.0 and rg.MAX_RADIUS_M == 150.0 and rg.YAW_SIGMAS == 3.0
    assert rg.PAPER_RADIUS_M == 40.0 and rg.PAPER_YAW_RANGE_DEG == 30.0
