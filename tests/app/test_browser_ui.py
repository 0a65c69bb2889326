"""Chromium (Debian's, via Playwright) drives /ui: upload a pair, move the mask slider, run."""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import urlparse

import pytest
from apphelpers import REPO, TOKEN, free_port, start_server, stop_server, wait_http_ready

pytestmark = [pytest.mark.e2e, pytest.mark.browser]
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--no-first-run",
]
SCREENSHOT_DIR = Path(os.environ.get("UNITT_SCREENSHOT_DIR", "/tmp"))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = free_port()
    root = tmp_path_factory.mktemp("browser")
    # one tile per sample pair; jobs enabled with a token
    proc = start_server(root, port, UNITT_TILE_SIZE="[256, 512]", UNITT_API_TOKEN=TOKEN)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_http_ready(base, proc)
        yield base
    finally:
        stop_server(proc)


def _playwright():
    playwright = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is not installed")
    return playwright


def test_ui_runs_a_pair(server):
    playwright = _playwright()
    left = REPO / "static" / "examples" / "pair1_left.png"
    right = REPO / "static" / "examples" / "pair1_right.png"
    outside: list[str] = []
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 2200})
        page.on(
            "request",
            lambda req: (
                outside.append(req.url)
                if urlparse(req.url).scheme in ("http", "https", "ws", "wss")
                and not req.url.startswith(server.replace("http", "ws", 1))
                and not req.url.startswith(server)
                else None
            ),
        )
        page.goto(f"{server}/ui/", wait_until="load")
        page.locator("#left").wait_for(timeout=60_000)
        page.locator("#left input[type=file]").set_input_files(str(left))
        page.locator("#right input[type=file]").set_input_files(str(right))
        page.locator("#left img").wait_for(timeout=30_000)
        page.locator("#right img").wait_for(timeout=30_000)
        slider = page.locator("#mask-ratio input[type=range]")
        slider.fill("0.5")
        assert float(slider.input_value()) == pytest.approx(0.5)
        refine = page.locator("#refine input[type=checkbox]")
        assert not refine.is_checked()  # the server default: off
        refine.check()
        page.locator("#run").click()
        for elem in ("disparity", "uncertainty", "masked", "reconstruction"):
            page.locator(f"#{elem} img").wait_for(timeout=120_000)
        page.wait_for_function(
            "document.querySelector('#timing').innerText.includes('tokens masked')", timeout=30_000
        )
        timing = page.locator("#timing").inner_text()
        disparity_label = page.locator("#disparity").inner_text()
        page.screenshot(path=str(SCREENSHOT_DIR / "unitt-ui.png"), full_page=True)
        browser.close()
    assert "ratio 0.50" in timing and "px refined" in timing, timing
    assert "px" in disparity_label
    assert outside == [], f"the UI fetched from outside the server: {outside}"


def test_training_tab_starts_a_job_and_shows_progress(server):
    playwright = _playwright()
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1000})
        page.goto(f"{server}/ui/", wait_until="load")
        page.get_by_role("tab", name="Training").click()
        page.locator("#token input").fill(TOKEN)
        page.locator("#steps input[type=range]").fill("8")
        page.locator("#start-job").click()
        status = page.locator("#job-status")
        status.get_by_text("running").wait_for(timeout=120_000)
        status.get_by_text("succeeded").wait_for(timeout=300_000)
        text = status.inner_text()
        page.screenshot(path=str(SCREENSHOT_DIR / "unitt-ui-training.png"), full_page=True)
        browser.close()
    assert "step 8 of 8" in text and "job:" in text, text


def test_api_docs_render_offline(server):
    """/docs draws every operation with no request leaving the server (no CDN)."""
    playwright = _playwright()
    outside: list[str] = []
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page()
        page.on("request", lambda req: None if req.url.startswith(server)
                or not req.url.startswith("http") else outside.append(req.url))
        page.goto(f"{server}/docs", wait_until="load")
        page.locator(".opblock-summary-path", has_text="/disparity").first.wait_for(timeout=30_000)
        count = page.locator(".opblock").count()
        browser.close()
    assert not outside, outside
    assert count >= 8, count
