"""The browser viewer, in a real headless Chromium: the page served on the WebSocket port
subscribes, receives the poses of a replayed Recording and draws the body."""

from __future__ import annotations

import asyncio
import os
import shutil
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest
from live_helpers import server_thread

from diffcap.data.recording import Recording
from diffcap.live.replay import replay

CHROMIUM = os.environ.get("DIFFCAP_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _need_browser():
    """Skip where no browser is installed, except in CI (``DIFFCAP_REQUIRE_BROWSER=1``)."""
    missing = None
    try:
        from playwright.sync_api import sync_playwright  # noqa: F401
    except ImportError:
        missing = "playwright is not installed"
    if missing is None and not (os.path.exists(CHROMIUM) or shutil.which(CHROMIUM)):
        missing = f"no Chromium at {CHROMIUM}"
    if missing:
        if os.environ.get("DIFFCAP_REQUIRE_BROWSER") == "1":
            pytest.fail(missing)
        pytest.skip(missing)


def test_viewer_page_is_served_and_other_paths_are_404(model):
    with server_thread(model, ws_port=0) as server:
        base = f"http://127.0.0.1:{server.ws_port}"
        with urllib.request.urlopen(base + "/", timeout=10) as r:
            assert r.headers["Content-Type"].startswith("text/html")
            page = r.read().decode()
        assert "viewerStats" in page and "role: \"subscriber\"" in page
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + "/secret", timeout=10)
        e.value.close()
        assert e.value.code == 404


def _color_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> int:
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(img - np.array(rgb)).max(axis=-1) < tol).sum())


def test_headless_chromium_draws_the_replayed_body(model, rec_path, tmp_path):
    _need_browser()
    from playwright.sync_api import sync_playwright

    rec = Recording.load(rec_path)
    with server_thread(model, ws_port=0) as server, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 640, "height": 480})
            page.goto(f"http://127.0.0.1:{server.ws_port}/")
            page.wait_for_function("window.viewerStats.connected", timeout=15000)
            before = page.screenshot()
            done = threading.Event()

            def source() -> None:
                try:
                    asyncio.run(replay(rec, "127.0.0.1", server.port, speed=1.0))
                finally:
                    done.set()

            threading.Thread(target=source, daemon=True).start()
            page.wait_for_function("window.viewerStats.poses >= 30", timeout=30000)
            page.wait_for_function("window.viewerStats.drawnBones === 23", timeout=15000)
            shot = page.screenshot()
            (tmp_path / "viewer.png").write_bytes(shot)
            stats = page.evaluate("window.viewerStats")
            done.wait(30)
        finally:
            browser.close()
    assert stats["errors"] == 0 and stats["sources"]
    # Left limbs are drawn blue, right limbs orange: neither is on the page before a pose comes.
    blue, orange = (0x4D, 0xA3, 0xFF), (0xFF, 0x9F, 0x43)
    assert _color_pixels(before, blue) == 0 and _color_pixels(before, orange) == 0
    assert _color_pixels(shot, blue) > 100, "no left-side bones on the screenshot"
    assert _color_pixels(shot, orange) > 100, "no right-side bones on the screenshot"


def test_a_page_of_another_origin_cannot_open_the_websocket(model):
    """The attack: any web page the user has open connects to ws://127.0.0.1:PORT. A page
    served from another origin (here http://evil.test, answered by the browser's router) is
    refused; the same script on the viewer's own loopback page connects."""
    _need_browser()
    from playwright.sync_api import sync_playwright

    probe = """url => new Promise(done => {
        const ws = new WebSocket(url);
        ws.onopen = () => { ws.close(); done("open"); };
        ws.onerror = () => done("error");
        setTimeout(() => done("timeout"), 10000);
    })"""
    with server_thread(model, ws_port=0) as server, sync_playwright() as pw:
        # Chromium's own local-network checks would also stop this page (newer versions only):
        # off, to test the server's check, as an older or another browser would reach it.
        lna_off = "--disable-features=LocalNetworkAccessChecks,BlockInsecurePrivateNetworkRequests," \
                  "PrivateNetworkAccessSendPreflights,PrivateNetworkAccessRespectPreflightResults"
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=[*CHROMIUM_ARGS, lna_off])
        try:
            page = browser.new_page()
            page.route("http://evil.test/**", lambda route: route.fulfill(
                status=200, content_type="text/html", body="<html><body>elsewhere</body></html>"))
            page.goto("http://evil.test/")
            foreign = page.evaluate(probe, f"ws://127.0.0.1:{server.ws_port}")
            page.goto(f"http://127.0.0.1:{server.ws_port}/")
            own = page.evaluate(probe, f"ws://127.0.0.1:{server.ws_port}")
        finally:
            browser.close()
    assert foreign == "error" and own == "open"
