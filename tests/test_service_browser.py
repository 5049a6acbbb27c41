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


def test_viewer_session_draws_a_walk_frame_by_frame(browser_page, tmp_path):
    """The sessions panel: start a session, send three frames of a walk (each with its own GNSS
    prior and t_s), and the page lists them with their status and draws the filtered poses
    where the walker was (read back from the page's state and its canvas)."""
    import math

    import numpy as np

    from test_service_common import walk_case

    s = shared_server()
    page = browser_page
    frames = walk_case(3)
    errors = []
    page.on("console", lambda m: errors.append(f"{m.text} {m.location.get('url', '')}") if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(s.url + "/")
    page.wait_for_function("document.body.dataset.state === 'ready'", timeout=20_000)
    assert page.is_disabled("#frame-submit")  # no session yet
    page.click("#session-start")
    page.wait_for_function("document.getElementById('session-form').dataset.state === 'ready'", timeout=20_000)
    sid = page.get_attribute("#session-id", "data-id")
    assert sid and sid in page.inner_text("#session-id")
    page.select_option("#preset", "tiny")
    for i, (labels, _k, _truth, (lat, lon), heading) in enumerate(frames):
        f = tmp_path / f"frame{i}.png"
        f.write_bytes(png_bytes(labels))
        page.set_input_files("#frame-image", str(f))
        page.fill("#lat", f"{lat:.8f}")
        page.fill("#lon", f"{lon:.8f}")
        page.fill("#heading", f"{heading:.3f}")
        page.fill("#accuracy", "3")
        page.fill("#frame-t", f"{float(i):g}")
        page.click("#frame-submit")
        page.wait_for_function(f"document.querySelectorAll('#session-frames li').length === {i + 1} && "
                               "document.getElementById('session-form').dataset.state === 'ready'", timeout=60_000)
        assert page.get_attribute(f"#session-frames li:nth-child({i + 1})", "data-status") in ("ok", "low_confidence"), \
            page.inner_text("#session-status")
    # the DOM lists three frames with their status; the last frame's table is shown
    items = page.locator("#session-frames li")
    assert items.count() == 3
    for i in range(3):
        assert items.nth(i).get_attribute("data-t") == f"{float(i):g}"
        assert items.nth(i).inner_text().split()[0] in ("ok", "low_confidence")
    assert page.get_attribute("#session-result", "data-status") in ("ok", "low_confidence")
    assert page.input_value("#frame-t") == "3"  # t_s moved on by Δt
    track = page.evaluate("window.semvpsViewer.session()")
    assert track["id"] == sid and len(track["frames"]) == 3 and len(track["smoothed"]) == 3
    bg = page.evaluate("""() => { const c = document.getElementById('map'); const d = c.getContext('2d').getImageData(2, 2, 1, 1).data;
                                  return [d[0], d[1], d[2]]; }""")
    for f, (_, _, truth, _, _) in zip(track["frames"], frames):
        t = np.asarray(truth.position_m[:2])
        # the filtered pose and the smoothed track where the walker was; the GNSS prior where it was sent (1 m off)
        assert math.hypot(*(np.array(f["filtered"]) - t)) < 2.0, f
        assert math.hypot(*(np.array(f["smoothed"]) - t)) < 2.0, f
        assert np.array(f["gnss"]) - t == pytest.approx([0.7, -0.5], abs=0.1)
        assert 0 < f["accuracy_m"] < 5 and math.isfinite(f["likelihood"])
        # the canvas holds a likelihood-coloured dot at each filtered pose (not the background there)
        x, y = (int(round(v)) for v in f["filtered_px"])
        assert 0 <= x < 560 and 0 <= y < 560
        rgb = page.evaluate(f"Array.from(document.getElementById('map').getContext('2d').getImageData({x}, {y}, 1, 1).data.slice(0, 3))")
        assert rgb != bg and max(abs(a - b) for a, b in zip(rgb, bg)) > 40, (rgb, bg)
    assert page.evaluate("document.getElementById('map-legend').hidden") is False
    shot = tmp_path / "viewer-session.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 20_000
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(shot, ARTIFACTS / "viewer-session.png")
    # an error replaces the last result: a frame back in time is refused (422), listed as such, the table empties
    page.fill("#frame-t", "0.5")
    page.click("#frame-submit")
    page.wait_for_function("document.querySelectorAll('#session-frames li').length === 4 && "
                           "document.getElementById('session-form').dataset.state === 'ready'", timeout=60_000)
    assert page.get_attribute("#session-frames li:nth-child(4)", "data-status") == "error"
    assert "invalid_t_s" in page.inner_text("#session-status")
    assert page.inner_text("#session-result").strip() == ""
    assert page.get_attribute("#session-result", "data-status") is None
    # the server's track still has the three accepted frames; ending the session deletes it
    with s.client() as c:
        assert len(c.get(f"/v1/sessions/{sid}").json()["frames"]) == 3
        page.click("#session-end")
        page.wait_for_function("document.getElementById('session-form').dataset.state === 'ended'", timeout=20_000)
        assert c.get(f"/v1/sessions/{sid}").status_code == 404
    assert page.is_disabled("#frame-submit")
    assert [e for e in errors if "status of 422" not in e] == [], errors
