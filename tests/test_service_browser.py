"""The viewer in a real browser: Debian's headless Chromium driven by Playwright (the system
browser as executable; nothing is downloaded) loads /, submits a query and sees the result.
The screenshot goes to out/test-artifacts/viewer.png.

Skips only when Chromium (or the playwright package) is missing and we are not in CI; with
CI=true a missing browser fails the test, since .ci/run installs it."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from urllib.parse import urlparse

import pytest

from test_service_common import png_bytes, query_case, shared_server

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "out" / "test-artifacts"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]


def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def _chromium() -> str:
    in_ci = os.environ.get("CI", "").lower() == "true"
    exe = (os.environ.get("SEMVPS_CHROMIUM") or shutil.which("chromium")
           or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None))
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        if in_ci:
            pytest.fail("the playwright package is missing (pip install playwright; no browser download needed)")
        pytest.skip("the playwright package is not installed")
    if exe is None:
        if in_ci:
            pytest.fail("chromium is missing: .ci/run installs Debian's chromium (apt-get install -y chromium)")
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)")
    return exe


@pytest.fixture
def browser_page(tmp_path):
    exe = _chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"),  # a fresh --user-data-dir
            executable_path=exe, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1480, "height": 1080}, device_scale_factor=1,
        )
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            yield page
        finally:
            ctx.close()


def test_viewer_submits_a_query_and_shows_the_result(browser_page, tmp_path):
    s = shared_server()
    page = browser_page
    labels, k, truth, (lat, lon), heading = query_case()
    qfile = tmp_path / "query.png"
    qfile.write_bytes(png_bytes(labels))
    errors, foreign = [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))

    def only_loopback(route):
        host = urlparse(route.request.url).hostname
        if host not in ("127.0.0.1", "localhost") and not route.request.url.startswith("data:"):
            foreign.append(route.request.url)
            return route.abort()
        return route.continue_()

    page.route("**/*", only_loopback)
    page.goto(s.url + "/")
    page.wait_for_function("document.body.dataset.state === 'ready'", timeout=20_000)
    assert "synthetic-street-2-model" in page.inner_text("#scene-info")
    assert page.locator("#preset option").count() == 2
    # nothing broken before the first query: the image slots and legends are hidden, not empty <img>s
    for img in ("img-query", "img-candidate", "img-disagreement"):
        assert page.evaluate(f"document.getElementById('{img}').hidden") is True
    assert page.evaluate("document.getElementById('heat-legend').hidden") is True
    page.set_input_files("#image", str(qfile))
    page.fill("#lat", f"{lat:.8f}")
    page.fill("#lon", f"{lon:.8f}")
    page.fill("#heading", f"{heading:.3f}")
    page.fill("#accuracy", "1.5")
    page.select_option("#preset", "tiny")
    page.click("#submit")
    page.wait_for_function("['done', 'error'].includes(document.body.dataset.state)", timeout=60_000)
    status = page.inner_text("#status")
    assert page.evaluate("document.body.dataset.state") == "done", status
    assert page.get_attribute("#result", "data-status") == "ok", status
    assert status.startswith("ok:")
    table = page.inner_text("#result")
    assert "lat, lon" in table and "quaternion" in table and "accuracy (68 %)" in table
    for img in ("img-query", "img-candidate", "img-disagreement"):
        assert page.evaluate(f"document.getElementById('{img}').naturalWidth") == labels.shape[1]
    # the map drew the prior / estimate and the heatmap has its colours
    painted = page.evaluate("""() => {
        const c = document.getElementById('heatmap'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] + d[i+1] + d[i+2] < 600) n++; return n; }""")
    assert painted > 1000
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "viewer.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 20_000
    # one colour map with a legend on both views
    assert page.evaluate("document.getElementById('map-legend').hidden") is False
    assert page.evaluate("getComputedStyle(document.getElementById('map-legend')).backgroundImage") == \
        page.evaluate("getComputedStyle(document.getElementById('heat-legend')).backgroundImage")
    # an error replaces the result: no stale table, images or estimate beside the red message
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"GIF89a" + b"\0" * 64)
    page.set_input_files("#image", str(bad))
    page.click("#submit")
    page.wait_for_function("document.body.dataset.state === 'error'", timeout=30_000)
    assert "415" in page.inner_text("#status")
    assert page.inner_text("#result").strip() == ""
    assert page.get_attribute("#result", "data-status") is None
    for img in ("img-query", "img-candidate", "img-disagreement"):
        assert page.evaluate(f"document.getElementById('{img}').hidden") is True
    # clicking the map sets the prior
    before = page.input_value("#lat")
    box = page.locator("#map").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.3)
    assert page.input_value("#lat") != before
    # the API docs render offline (Swagger UI from the fastapi-offline package)
    if _has("fastapi_offline") or os.environ.get("CI", "").lower() == "true":
        page.goto(s.url + "/docs")
        page.wait_for_selector(".swagger-ui .info .title", timeout=20_000)
        assert "semvps" in page.inner_text(".swagger-ui .info .title")
        page.screenshot(path=str(ARTIFACTS / "docs.png"))
    assert not foreign, f"the pages asked for non-loopback resources: {foreign}"
    # the one console error allowed is the browser's note on the deliberate 415 above
    assert [e for e in errors if "status of 415" not in e] == [], errors
