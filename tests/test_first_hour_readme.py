"""Issue 24, items 8-10 of the README: the service example runs as written against a real
server on 127.0.0.1 (a free port instead of 8000), the OpenAPI page carries a request example,
the coordinates printed are named, grid vs true north is stated, no link leaves the clone."""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BIN = Path(sys.executable).parent


def _section(title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## )", README.read_text(), re.S | re.M)
    assert m, f"README has no section {title!r}"
    return m.group(1)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(url: str, proc: subprocess.Popen, timeout_s: float = 240.0) -> None:
    import httpx

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            raise RuntimeError(f"semvps serve exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
        try:
            if httpx.get(url + "/v1/info", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError("semvps serve did not answer in time")


def test_service_example_runs_as_written(tmp_path):
    pytest.importorskip("httpx")
    pytest.importorskip("uvicorn")
    sec = _section("Service example")
    (bash,) = re.findall(r"```bash\n(.*?)```", sec, re.S)
    (req,) = re.findall(r"```json\n(.*?)```", sec, re.S)
    (py,) = re.findall(r"```python\n(.*?)```", sec, re.S)
    port = str(_free_port())
    bash, py = bash.replace("8000", port), py.replace("8000", port)
    (tmp_path / "request.json").write_text(req)
    json.loads(req)  # the file shown is valid JSON
    lines = [ln for ln in bash.strip().splitlines() if ln.strip()]
    serve = shlex.split(lines[0].split("&")[0])
    assert serve[:2] == ["semvps", "serve"]
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}
    proc = subprocess.Popen([str(BIN / "semvps"), *serve[1:]], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        _wait_ready(f"http://127.0.0.1:{port}", proc)
        r = subprocess.run(["bash", "-euo", "pipefail", "-c", "\n".join(lines[1:])], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        ans = json.loads((tmp_path / "answer.json").read_text())
        assert ans["semvps"]["status"] in ("ok", "low_confidence"), ans["semvps"]
        from semvps.geo import GeoFrame

        lat, lon, _ = GeoFrame("EPSG:2326", (836000.0, 818500.0, 0.0)).latlon_from_local(np.array([-44.9, -96.2, 0.0]))
        pos = ans["geopose"]["position"]
        assert abs(pos["lat"] - lat) * 111e3 < 3.0 and abs(pos["lon"] - lon) * 103e3 < 3.0, pos
        e, n = ans["semvps"]["pose"]["position_model"][:2]
        assert abs(e - 835955.1) < 3.0 and abs(n - 818403.8) < 3.0
        out = subprocess.run([sys.executable, "-c", py], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        words = out.stdout.split()
        assert words[0] in ("ok", "low_confidence") and abs(float(words[1]) - lat) * 111e3 < 3.0, out.stdout
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_openapi_has_a_request_example_that_validates():
    pytest.importorskip("fastapi")
    from semvps.service import schemas as S

    schema = S.GeoPoseRequest.model_json_schema()
    (ex,) = schema["examples"]
    req = S.GeoPoseRequest.model_validate(ex)
    import base64
    import io

    from PIL import Image

    im = Image.open(io.BytesIO(base64.b64decode(req.sensorReadings.cameraReadings[0].imageBytes)))
    assert im.size == (40, 30) and set(np.unique(np.asarray(im)).tolist()) == {0, 1, 2, 5}
    # the README's request is the same shape as the example (same top-level keys and readings)
    readme = json.loads(re.findall(r"```json\n(.*?)```", _section("Service example"), re.S)[0])
    assert set(readme["sensorReadings"]) == set(ex["sensorReadings"])
    S.GeoPoseRequest.model_validate(readme)


def test_readme_names_its_coordinates_and_north_and_links_nothing_outside():
    text = README.read_text()
    py = _section("Python API")
    assert "position_m)  # local frame" in py and "position_model (model CRS)" in py
    conv = text.split("\n## Conventions\n", 1)[1]
    assert "grid north" in conv and "true north" in conv and "grid_convergence_deg" in conv
    for link in re.findall(r"\]\(([^)#]+)\)", text):  # every relative link resolves inside the clone
        if not link.startswith(("http://", "https://")):
            target = (ROOT / link).resolve()
            assert target.is_relative_to(ROOT.resolve()) and target.exists(), link
